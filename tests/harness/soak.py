"""A lab-day soak: a whole simulated day on the real server and controller processes, then every
export, ``verify`` and every study's results, with the server's memory over the day.

``python scripts/soak.py [--participants 16] [--db sqlite|postgres|both] [--json OUT]``
(``make soak``; tests/test_soak.py runs a short form with 4 participants in the suite).

What runs: ``python -m app serve`` and ``python -m app controller --robot sim --pose replay``
(tests/harness/crash_loop.py's :class:`Stack`) on one prepared database (``migrate``,
``import-published``, ``create-user``). Three studies, one per template (HBF collection, RBF
interpretation, evaluation, the latter with two BC models trained quickly from the published HBF
data), each created, edited, cloned and edited again as in tests/harness/messy.py, with a
questionnaire block and episodes of 60 steps at 20 Hz. ``--participants`` participants go
through each study, one after another on the one controller (one robot), the templates taking
turns (participant 1 of each, then participant 2 of each, ...). Each participant is walked by
messy.py's :class:`Walker` over httpx clients: consent, a tablet paired, every trial recorded
and (where rated) rated on the tablet after a think time drawn from ``[--think-min,
--think-max]`` while the tablet polls its state; the questionnaire on the tablet; finish.

The irregular events of a real day are spread over the participants from ``--seed``
(:func:`plan_day`): each of a changed answer (rated templates), an e-stop mid-recording and its
release, a redo, a pause, a ``kill -9`` of the controller mid-recording and its restart on the
same port, a re-pair of the tablet, a skipped trial and an excluded episode goes to a quarter of
a template's participants (at least one), stacked over their trials; one in eight participants
(at least one) ends early, and one in eight is excluded and ended early. Meanwhile two
dashboards poll the controller state, every study page and a session view (tests/harness/load.py)
and the server's RSS is sampled every second.

At the end of the day: each study's results (``GET /api/studies/{id}/results``) and both
exports (``csv`` and ``published``, over HTTP), each zip opened and its manifest read; the csv
export is checked against what the tablets were told (every acknowledged answer's
``client_request_id`` once in ratings.csv or questionnaires.csv, every episode once in
episodes.csv, its steps in steps.csv ``t = 0..n-1``); then ``python -m app verify`` over the
audit chain, every episode's content hash and every export's manifest.

Checks (a problem each, exit status 1): a participant's walk that failed; a request answered
5xx (but a dashboard's 502 for the controller state while the controller was down); an
acknowledged answer not stored exactly once as acknowledged, a stored answer nobody was told
of, two standing answers for one (episode, item); an episode whose steps are not ``t =
0..n-1`` or whose ``n_steps`` disagrees, a complete episode without all steps, an incomplete
episode other than those e-stopped or killed; an export that is not a valid zip or disagrees
with the database; ``verify`` failing; integrity (``PRAGMA integrity_check``, ``pg_amcheck``);
an error line in the logs (a traceback, ``ERROR``, ``CRITICAL``, ``database is locked``, an
access-log 5xx other than 502); and the server's memory not flat: over the second half of the
day its fitted growth (least squares) above ``--rss-growth-mib`` MiB.
"""

from __future__ import annotations

import csv
import io
import json
import math
import random
import re
import subprocess
import sys
import threading
import time
import zipfile
from collections import Counter
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from app.domain.tasks.fistbump import FISTBUMP
from tests.harness.crash_loop import (
    DEFAULT_DATA,
    LOCKED,
    ROOT,
    Stack,
    Traffic,
    check_episodes,
    integrity,
    login,
    new_postgres_database,
    postgres_server,
    prepare_database,
    sqlite_path,
)
from tests.harness.load import Failures, LoadReport, _dashboard, _stats
from tests.harness.messy import MessyStudy, Walker, _act, _idle, _ok, create_messy_study

KINDS = ("hbf_collection", "rbf_interpretation", "evaluation")
# Events within a session, each stacked onto one of its trials in this order (see _walk): a
# skip first, so that the events that need a recording move on to the trials after it.
EVENTS = (
    "skip",
    "changed answer",
    "e-stop",
    "redo",
    "pause",
    "controller restart",
    "re-pair",
    "excluded episode",
)
ENDINGS = ("ended early", "excluded participant")
# Error lines in a log: what each pattern means.
ERROR_LINES = {
    "traceback": re.compile(r"^Traceback \(most recent call last\)"),
    "ERROR": re.compile(r"\bERROR\b"),
    "CRITICAL": re.compile(r"\bCRITICAL\b"),
    LOCKED: re.compile(re.escape(LOCKED)),
    "HTTP 5xx (not 502)": re.compile(r'HTTP/1\.[01]" 5(?!02)\d\d\b'),
}
MIB = 1024 * 1024


@dataclass
class SoakConfig:
    participants: int = 16
    think_min_s: float = 0.5
    think_max_s: float = 2.0
    tablet_poll_s: float = 0.5  # the tablet page's state poll while the participant thinks
    dashboards: int = 2
    dashboard_period_s: float = 1.0
    rss_period_s: float = 1.0
    # The server's fitted RSS growth over the second half of the day that still counts as flat.
    rss_growth_mib: float = 10.0
    hbfs: int = 2  # candidate HBFs of the HBF collection study (one guided section each)
    rbfs: int = 2  # candidate RBFs of the RBF interpretation study (two rated runs each)
    event_share: float = 0.25  # of a template's participants that meet each event
    ending_share: float = 0.125  # that end early, and that are excluded
    steps: int = FISTBUMP.steps
    step_period: float = FISTBUMP.step_period  # 20 Hz
    bc_epochs: int = 1
    seed: int = 0


@dataclass
class ParticipantPlan:
    index: int  # 1-based within the template
    events: list[str] = field(default_factory=list)
    ending: str | None = None
    end_after: int = 1  # trials done before the ending


def plan_day(config: SoakConfig) -> dict[str, list[ParticipantPlan]]:
    """Which participant of each template meets which event (reproducible from the seed)."""
    rng = random.Random(config.seed)
    n = config.participants
    out: dict[str, list[ParticipantPlan]] = {}
    for kind in KINDS:
        plans = [ParticipantPlan(i + 1) for i in range(n)]
        order = list(range(n))
        rng.shuffle(order)
        k_end = max(1, round(n * config.ending_share)) if n >= 3 else 0
        enders = order[: 2 * k_end]
        for j, i in enumerate(enders):
            plans[i].ending = ENDINGS[j % 2]
            plans[i].end_after = rng.randint(1, 2)
        others = order[2 * k_end :] or order
        k_ev = max(1, round(len(others) * config.event_share))
        for ev in EVENTS:
            if ev == "changed answer" and kind == "hbf_collection":
                continue  # HBF trials are not rated
            for i in rng.sample(others, min(k_ev, len(others))):
                plans[i].events.append(ev)
        for p in plans:
            p.events.sort(key=EVENTS.index)
        out[kind] = plans
    return out


def rss_bytes(pid: int | None) -> int | None:
    """Resident set size of a process (Linux /proc), None when it is gone."""
    if pid is None:
        return None
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


class RssSampler(threading.Thread):
    """The server's and the controller's RSS every ``period_s`` (the pids read each time, so
    a restarted controller is followed)."""

    def __init__(self, stack: Stack, period_s: float) -> None:
        super().__init__(name="rss-sampler", daemon=True)
        self.stack, self.period_s = stack, period_s
        self.samples: list[tuple[float, int | None, int | None]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            self.samples.append(
                (
                    time.monotonic(),
                    rss_bytes(self.stack.server.pid),
                    rss_bytes(self.stack.controller.pid),
                )
            )
            self.stop.wait(self.period_s)


def memory_figures(
    samples: list[tuple[float, int | None, int | None]], t0: float, t1: float
) -> dict[str, Any]:
    """The server's RSS over the day ``[t0, t1]``: a curve (20 points), its range, and the
    least-squares slope over the second half with the growth it implies."""
    day = [(t - t0, s) for t, s, _ in samples if t0 <= t <= t1 and s is not None]
    if len(day) < 4:
        return {"samples": len(day)}
    ts = np.array([t for t, _ in day])
    mib = np.array([s for _, s in day], dtype=np.float64) / MIB
    half = ts >= ts[-1] / 2
    slope = float(np.polyfit(ts[half], mib[half], 1)[0]) if half.sum() >= 2 else 0.0
    idx = np.linspace(0, len(day) - 1, min(20, len(day))).round().astype(int)
    ctl = [c for t, _, c in samples if t0 <= t <= t1 and c is not None]
    return {
        "samples": len(day),
        "start_mib": round(float(mib[0]), 1),
        "end_mib": round(float(mib[-1]), 1),
        "min_mib": round(float(mib.min()), 1),
        "max_mib": round(float(mib.max()), 1),
        "second_half_slope_mib_per_h": round(slope * 3600, 2),
        "second_half_growth_mib": round(slope * float(ts[-1] - ts[half][0]), 2),
        "curve": [(round(float(ts[i]), 1), round(float(mib[i]), 1)) for i in idx],
        "controller_max_mib": round(max(ctl) / MIB, 1) if ctl else None,
    }


class StackController:
    """The stack's controller process as messy.py's Walker kills and restarts it: on the same
    port, since the server was given its URL (APP_CONTROLLER_URL) at start."""

    def __init__(self, stack: Stack) -> None:
        self.stack = stack
        self.restarts = 0
        self.windows: list[tuple[float, float]] = []  # (killed at, answering again at)
        self._killed_at: float | None = None

    def kill9(self) -> None:
        self._killed_at = time.monotonic()
        self.stack.controller.kill9()

    def restart(self) -> str:
        self.restarts += 1
        self.stack.controller.start()
        self.windows.append((self._killed_at or time.monotonic(), time.monotonic()))
        self._killed_at = None
        return self.stack.controller_url

    def was_down(self, t: float, grace_s: float = 3.0) -> bool:
        """Whether the controller was down at ``t`` (or until just before)."""
        if self._killed_at is not None and t >= self._killed_at:
            return True
        return any(a <= t <= b + grace_s for a, b in self.windows)


class DashboardFailures(Failures):
    """A dashboard's 502 for the controller state while the controller was killed is the
    documented answer, counted apart; any other failure is one."""

    def __init__(self, ctl: StackController) -> None:
        super().__init__()
        self.ctl = ctl
        self.while_down = 0

    def add(self, what: str) -> None:
        if what.startswith("controller state: 502") and self.ctl.was_down(time.monotonic()):
            with self._lock:
                self.while_down += 1
            return
        super().add(what)


class Statuses:
    """Every answer the walkers' clients got (an httpx response hook), and the 5xx ones."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.codes: Counter[tuple[str, int]] = Counter()
        self.server_errors: list[str] = []

    def hook(self, r: httpx.Response) -> None:
        route = Traffic.route(r.request.method, str(r.request.url))
        with self.lock:
            self.codes[(route, r.status_code)] += 1
            if r.status_code >= 500:
                r.read()
                self.server_errors.append(f"{route} {r.status_code}: {r.text[:300]}")

    @property
    def requests(self) -> int:
        with self.lock:
            return sum(self.codes.values())


def _pace(
    w: Walker, rng: random.Random, config: SoakConfig, traffic: Traffic, fails: Failures
) -> Callable[[], None]:
    """The participant's think time before a tablet answer, the tablet polling meanwhile."""

    def think() -> None:
        until = time.monotonic() + rng.uniform(config.think_min_s, config.think_max_s)
        while True:
            r = traffic.call(w.tablet, "GET", f"/api/tablet/{w.token}/state")
            if r is None or r.status_code != 200:
                fails.add(f"tablet state s{w.sid}: {None if r is None else r.status_code}")
            left = until - time.monotonic()
            if left <= 0:
                return
            time.sleep(min(config.tablet_poll_s, left))

    return think


@dataclass
class Day:
    """What the walks did, for the checks."""

    studies: dict[str, MessyStudy] = field(default_factory=dict)
    walkers: list[Walker] = field(default_factory=list)
    expected_incomplete: set[int] = field(default_factory=set)  # e-stopped or killed
    events: Counter[tuple[str, str]] = field(default_factory=Counter)  # (kind, event)
    sessions: dict[str, Counter[str]] = field(default_factory=dict)  # kind -> status counts
    failed_walks: list[str] = field(default_factory=list)


def _walk(w: Walker, plan: ParticipantPlan, day: Day) -> str:
    """One participant through their session; the session's end ("completed" or the ending)."""
    m, kind = w.m, w.m.kind
    name = f"P{plan.index}"
    w.consent()
    w.pair(name)
    pending = list(plan.events)
    trials = 0

    def note(ev: str) -> None:
        day.events[(kind, ev)] += 1
        m.events.append(f"{name}: {ev}")

    while (v := w.step())["step"]["kind"] != "done":
        assert v["step"]["kind"] in ("instructions", "record"), v["step"]
        # An ending comes before the last trial, so that the session does end early.
        if plan.ending and trials >= min(plan.end_after, v["progress"]["total"] - 1):
            if plan.ending == "excluded participant":
                _ok(w.exp.post(f"/api/participants/{w.pid}/exclude", json={"reason": "withdrew"}))
            _act(w.exp, w.sid, "end_early", reason=f"soak: {plan.ending}")
            note(plan.ending)
            return plan.ending
        # The events left, spread over the trials left.
        left = max(1, v["progress"]["total"] - v["progress"]["done"])
        take = math.ceil(len(pending) / left)
        evs, pending = pending[:take], pending[take:]
        if "skip" in evs and len(evs) > 1:
            # A skipped trial has no recording: the events that need one wait for the next
            # (on the last trial the skip gives way to them).
            need = [e for e in evs if e not in ("skip", "pause", "re-pair")]
            if left == 1:
                evs.remove("skip")
                note("skip (no trial left)")
            else:
                pending = need + pending
                evs = [e for e in evs if e not in need]
        trials += 1
        if "pause" in evs:
            _act(w.exp, w.sid, "pause")
            _act(w.exp, w.sid, "resume")
            note("pause")
        if "re-pair" in evs:
            w.repair(name)
            note("re-pair")
        recorded = False  # the trial's own recording done by an event's late start
        for ev, act in (
            ("e-stop", w.estop_during_recording),
            ("controller restart", w.kill_controller_during_recording),
        ):
            if ev in evs and not recorded:
                if (stopped := act()) is None:
                    # Its start answered so late that the recording had ended: that episode
                    # is the trial's (the 5xx it got is reported on its own).
                    note(f"{ev} missed")
                    recorded = True
                else:
                    day.expected_incomplete.add(stopped)
                    note(ev)
        if "skip" in evs and w.skip_current("soak: robot arm overheated") is not None:
            note("skip")
            continue
        if recorded:
            v = w.step()
            eid = w.rate(v) if v["step"]["kind"] == "rating" else w.last_episode()
        else:
            eid = w.trial()
        if "changed answer" in evs:  # (only rated templates have it)
            w.change_answer(eid, 1 + (w.n + 2) % 5)
            note("changed answer")
        if "redo" in evs:
            _act(w.exp, w.sid, "redo", episode_id=eid, reason="soak: participant sneezed")
            note("redo")
            w.trial()
        if "excluded episode" in evs:
            eid = w.last_episode()
            _ok(w.exp.post(f"/api/episodes/{eid}/exclude", json={"reason": "soak: tracker lost"}))
            note("excluded episode")
    w.questionnaire()
    note("questionnaire")
    _act(w.exp, w.sid, "finish")
    return "completed"


def _recover(exp: httpx.Client, sid: int) -> None:
    """After a failed walk: the controller released and idle, so the next participant starts."""
    try:
        exp.post("/api/controller/estop/release", json={"confirm_session_id": sid})
        _idle(exp)
    except Exception:  # noqa: BLE001 - best effort; the failure itself is already recorded
        pass


def train_models(database_url: str, out_dir: Path, epochs: int) -> dict[str, int]:
    """Two tiny BC models (natural, guided) from the published HBF study, for evaluation."""
    from sqlalchemy import select

    from app.services import bc_jobs
    from app.storage.db import Database
    from app.storage.models import Study

    db = Database(database_url)
    try:
        with db.read() as s:
            hbf = s.scalars(
                select(Study.id).where(Study.kind == "hbf_collection").order_by(Study.id)
            ).first()
        if hbf is None:
            raise RuntimeError("no HBF study in the database (import-published first)")
        out_dir.mkdir(parents=True, exist_ok=True)
        ids = bc_jobs.train_and_store(
            db, hbf, ["natural", "guided"], [0], epochs=epochs, out_dir=out_dir
        )
    finally:
        db.dispose()
    return {"natural": ids[0], "guided": ids[1]}


def _design(kind: str, config: SoakConfig) -> dict[str, Any]:
    base = {"step_period": config.step_period, "steps": config.steps, "master_seed": config.seed}
    if kind == "hbf_collection":
        hbfs = [f.id for f in FISTBUMP.hbfs][: config.hbfs]
        return base | {"natural_trials": 1, "candidate_hbfs": hbfs}
    if kind == "rbf_interpretation":
        return base | {"candidate_rbfs": [f.id for f in FISTBUMP.rbfs][: config.rbfs]}
    return base | {"evaluation_trials": 1}


# ---------------------------------------------------------------------------------------------
# End of the day


def _rows(z: zipfile.ZipFile, suffix: str) -> list[dict[str, str]]:
    names = [n for n in z.namelist() if n.endswith(suffix)]
    if not names:
        return []
    return list(csv.DictReader(io.TextIOWrapper(z.open(names[0]), encoding="utf-8")))


def check_csv_export(
    data: bytes, acked: dict[str, tuple[Any, ...]], episodes: dict[int, int]
) -> list[str]:
    """The csv export against what the tablets were told and the stored episodes
    (id -> n_steps): each acknowledged answer once, each episode once, its steps contiguous."""
    problems = []
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        answers = Counter(
            r["client_request_id"]
            for name in ("ratings.csv", "questionnaires.csv")
            for r in _rows(z, name)
        )
        for crid in acked:
            if answers[crid] != 1:
                problems.append(f"answer {crid}: {answers[crid]} rows in the export")
        told = set(acked)
        extra = [c for c in answers if c not in told]
        if extra:
            problems.append(f"{len(extra)} answers in the export that no tablet was told of")
        listed = Counter(int(r["episode_id"]) for r in _rows(z, "episodes.csv"))
        if set(listed) != set(episodes) or any(n != 1 for n in listed.values()):
            problems.append(f"episodes.csv lists {dict(listed)}, the database {sorted(episodes)}")
        ts: dict[int, list[int]] = {}
        for r in _rows(z, "steps.csv"):
            ts.setdefault(int(r["episode_id"]), []).append(int(r["t"]))
        for eid, n in episodes.items():
            if sorted(ts.get(eid, [])) != list(range(n)):
                problems.append(f"episode {eid}: steps.csv does not hold t = 0..{n - 1}")
    return problems


def check_answers(db: Any, walkers: list[Walker]) -> dict[str, Any]:
    """Every acknowledged answer stored exactly once as acknowledged; nothing else stored; at
    most one standing answer per (episode, item)."""
    from sqlalchemy import select

    from app.storage.models import Rating

    acked = {a[0]: a for w in walkers for a in w.acked}
    sessions = sorted({w.sid for w in walkers})
    with db.read() as s:
        rows = s.execute(
            select(Rating.id, Rating.client_request_id, Rating.session_id, Rating.episode_id,
                   Rating.item, Rating.value, Rating.supersedes_id)
            .where(Rating.session_id.in_(sessions))
        ).all()  # fmt: skip
    by_crid: dict[str, list[tuple[Any, ...]]] = {}
    for r in rows:
        by_crid.setdefault(r.client_request_id, []).append(
            (r.session_id, r.episode_id, r.item, r.value)
        )
    lost = [
        f"{crid} ({a[3]} of episode {a[2]}): stored {by_crid.get(crid, [])}"
        for crid, a in acked.items()
        if by_crid.get(crid) != [(a[1], a[2], a[3], a[4])]
    ]
    superseded = {r.supersedes_id for r in rows if r.supersedes_id is not None}
    standing = Counter((r.session_id, r.episode_id, r.item) for r in rows if r.id not in superseded)
    return {
        "acknowledged": len(acked),
        "acknowledged_repeat_200": sum(1 for w in walkers for a in w.acked if a[5] == 200),
        "stored": len(rows),
        "lost": lost,
        "stored_unacknowledged": sorted(set(by_crid) - set(acked)),
        "doubled": sorted(str(k) for k, n in standing.items() if n > 1),
        "changed": len(superseded),
    }


def scan_logs(paths: dict[str, Path]) -> dict[str, dict[str, Any]]:
    """Per log: its size and lines, and per error pattern the count and the first line."""
    out: dict[str, dict[str, Any]] = {}
    for name, p in paths.items():
        text = p.read_text(errors="replace") if p.exists() else ""
        lines = text.splitlines()
        found: dict[str, Any] = {}
        for label, rx in ERROR_LINES.items():
            hits = [ln for ln in lines if rx.search(ln)]
            found[label] = {"count": len(hits), "first": hits[0][:300] if hits else None}
        out[name] = {"bytes": len(text.encode()), "lines": len(lines), "errors": found}
    return out


def database_bytes(database_url: str) -> int:
    path = sqlite_path(database_url)
    if path is not None:
        return sum(
            q.stat().st_size for q in (path, Path(f"{path}-wal"), Path(f"{path}-shm")) if q.exists()
        )
    from sqlalchemy import text

    from app.storage.db import Database

    db = Database(database_url)
    try:
        with db.read() as s:
            return int(s.execute(text("SELECT pg_database_size(current_database())")).scalar_one())
    finally:
        db.dispose()


def run_verify(env: dict[str, str], exports: list[Path]) -> tuple[int, str]:
    r = subprocess.run(
        [sys.executable, "-m", "app", "verify", *map(str, exports)],
        cwd=ROOT, env=env, capture_output=True, text=True,
    )  # fmt: skip
    return r.returncode, (r.stdout + r.stderr).strip()


# ---------------------------------------------------------------------------------------------
# The run


# The same four fields as the load test's report: backend, config, figures, problems.
SoakReport = LoadReport


def run_soak(
    database_url: str, workdir: Path, config: SoakConfig, log: Callable[[str], None] = print
) -> SoakReport:
    """The day on a prepared database (``prepare_database``); see the module docstring."""
    from sqlalchemy import select

    from app.storage.db import Database
    from app.storage.models import Episode, StudySession

    workdir.mkdir(parents=True, exist_ok=True)
    t_begin = time.monotonic()
    models = train_models(database_url, workdir / "bc", config.bc_epochs)
    log(f"BC models {models} trained in {time.monotonic() - t_begin:.1f} s")
    stack = Stack(database_url, workdir)
    ctl = StackController(stack)
    statuses, traffic = Statuses(), Traffic()
    dash_failures, tablet_failures = DashboardFailures(ctl), Failures()
    plans = plan_day(config)
    day = Day()
    problems: list[str] = []
    figures: dict[str, Any] = {}
    rss = RssSampler(stack, config.rss_period_s)
    stop = threading.Event()
    threads: list[threading.Thread] = []
    db = Database(database_url)
    stack.start()
    try:
        exp = login(stack.base_url)
        exp.timeout = httpx.Timeout(30)
        tablet = httpx.Client(base_url=stack.base_url, timeout=30)
        for c in (exp, tablet):
            c.event_hooks = {"response": [statuses.hook]}
        for kind in KINDS:
            m = create_messy_study(exp, kind, models, **_design(kind, config))
            day.studies[kind] = m
        rss.start()
        session_ids: list[int] = []
        study_ids = [m.study_id for m in day.studies.values()]
        rng = random.Random(config.seed)
        t_day = time.monotonic()
        for i in range(config.participants):
            for kind in KINDS:
                m, plan = day.studies[kind], plans[kind][i]
                w = Walker(exp, tablet, ctl, m.study_id, m)
                w.think = _pace(w, rng, config, traffic, tablet_failures)
                m.sessions[f"P{plan.index}"] = w.sid
                m.participants[f"P{plan.index}"] = w.pid
                day.walkers.append(w)
                session_ids.append(w.sid)
                if not threads:  # the dashboards, once there is a session to look at
                    for j in range(config.dashboards):
                        threads.append(threading.Thread(
                            target=_dashboard, name=f"dashboard-{j}", daemon=True,
                            args=(stack.base_url, exp.cookies, study_ids, session_ids, traffic,
                                  dash_failures, stop, config.dashboard_period_s, config.seed + j),
                        ))  # fmt: skip
                        threads[-1].start()
                t0 = time.monotonic()
                try:
                    end = _walk(w, plan, day)
                except Exception as e:  # noqa: BLE001 - recorded; the day goes on
                    end = "failed"
                    day.failed_walks.append(f"{kind} P{plan.index} (session {w.sid}): {e!r}"[:600])
                    _recover(exp, w.sid)
                day.sessions.setdefault(kind, Counter())[end] += 1
                log(
                    f"{time.monotonic() - t_day:7.1f} s  {kind:<20} P{plan.index:<3} {end:<21} "
                    f"{time.monotonic() - t0:5.1f} s  {', '.join(plan.events) or '-'}  "
                    f"server RSS {(rss_bytes(stack.server.pid) or 0) / MIB:.0f} MiB"
                )
        t_day_end = time.monotonic()
        stop.set()
        for t in threads:
            t.join(timeout=30)
        figures["day_s"] = round(t_day_end - t_day, 1)
        figures["memory"] = memory_figures(rss.samples, t_day, t_day_end)
        # End of the day -------------------------------------------------------------------
        ends = {}
        with db.read() as s:
            for kind, m in day.studies.items():
                ends[kind] = Counter(
                    s.scalars(
                        select(StudySession.status).where(StudySession.study_id == m.study_id)
                    )
                )
        figures["sessions"] = {k: dict(v) for k, v in day.sessions.items()}
        figures["session_status_stored"] = {k: dict(v) for k, v in ends.items()}
        names = [*EVENTS, *ENDINGS, "questionnaire"]
        names += sorted({ev for _, ev in day.events} - set(names))  # missed ones
        figures["events"] = {kind: {ev: day.events[(kind, ev)] for ev in names} for kind in KINDS}
        answers = check_answers(db, day.walkers)
        figures["answers"] = {k: (len(v) if isinstance(v, list) else v) for k, v in answers.items()}
        problems += [f"answer lost or altered: {x}" for x in answers["lost"][:10]]
        if answers["stored_unacknowledged"]:
            problems.append(
                f"answers stored that no tablet was told of: {answers['stored_unacknowledged'][:5]}"
            )
        problems += [f"two standing answers for {x}" for x in answers["doubled"][:10]]
        with db.read() as s:
            episodes = {
                kind: dict(
                    s.execute(
                        select(Episode.id, Episode.n_steps).where(Episode.study_id == m.study_id)
                    ).all()
                )
                for kind, m in day.studies.items()
            }
            incomplete = set(
                s.scalars(
                    select(Episode.id).where(
                        Episode.study_id.in_(study_ids), Episode.incomplete.is_(True)
                    )
                )
            )
        all_eids = sorted(e for eps in episodes.values() for e in eps)
        complete, n_incomplete, bad = check_episodes(db, all_eids, config.steps)
        figures["episodes"] = {
            "total": len(all_eids), "complete": complete, "incomplete": n_incomplete,
            "e_stopped_or_killed": len(day.expected_incomplete), "bad": bad,
            "steps": sum(n for eps in episodes.values() for n in eps.values()),
        }  # fmt: skip
        problems += bad
        if incomplete != day.expected_incomplete:
            problems.append(
                f"incomplete episodes {sorted(incomplete)}, but only "
                f"{sorted(day.expected_incomplete)} were e-stopped or killed"
            )
        # Results and exports over HTTP.
        exp.timeout = httpx.Timeout(300)
        out_dir = workdir / "exports"
        out_dir.mkdir(exist_ok=True)
        zips: list[Path] = []
        per_study: dict[str, Any] = {}
        rss_before_end = rss_bytes(stack.server.pid)
        for kind, m in day.studies.items():
            row: dict[str, Any] = {"study_id": m.study_id}
            t0 = time.perf_counter()
            r = exp.get(f"/api/studies/{m.study_id}/results")
            row["results_ms"] = round((time.perf_counter() - t0) * 1e3, 1)
            row["results_status"] = r.status_code
            row["results_bytes"] = len(r.content)
            if r.status_code != 200:
                problems.append(
                    f"results of {kind} study {m.study_id}: {r.status_code} {r.text[:300]}"
                )
            mine = {w.sid for w in day.walkers if w.m is m}
            acked = {a[0]: a for w in day.walkers if w.sid in mine for a in w.acked}
            for fmt in ("csv", "published"):
                t0 = time.perf_counter()
                r = exp.get(f"/api/studies/{m.study_id}/export", params={"format": fmt})
                row[f"{fmt}_ms"] = round((time.perf_counter() - t0) * 1e3, 1)
                row[f"{fmt}_status"] = r.status_code
                row[f"{fmt}_bytes"] = len(r.content)
                if r.status_code != 200:
                    problems.append(
                        f"{fmt} export of {kind} study {m.study_id}: {r.status_code} {r.text[:300]}"
                    )
                    continue
                path = out_dir / f"study-{m.study_id}-{fmt}.zip"
                path.write_bytes(r.content)
                try:
                    with zipfile.ZipFile(path) as z:
                        bad_member = z.testzip()
                        manifest = json.loads(z.read("manifest.json"))
                    row[f"{fmt}_files"] = len(manifest.get("files", manifest))
                    if bad_member:
                        problems.append(f"{fmt} export of {kind}: {bad_member} corrupt")
                except (zipfile.BadZipFile, KeyError, ValueError) as e:
                    problems.append(f"{fmt} export of {kind} study {m.study_id}: {e!r}")
                    continue
                zips.append(path)
                if fmt == "csv":
                    problems += [
                        f"csv export of {kind}: {p}"
                        for p in check_csv_export(r.content, acked, episodes[kind])[:10]
                    ]
            per_study[kind] = row
        figures["studies"] = per_study
        rc, figures["verify"] = run_verify(stack.env, zips)
        if rc != 0:
            problems.append(f"python -m app verify: {figures['verify']}")
        figures["server_rss_before_end_mib"] = round((rss_before_end or 0) / MIB, 1)
        figures["server_rss_after_end_mib"] = round((rss_bytes(stack.server.pid) or 0) / MIB, 1)
        figures["integrity"] = integrity(database_url)
        if figures["integrity"] not in ("ok", "n/a"):
            problems.append(f"integrity: {figures['integrity']}")
        figures["database_bytes"] = database_bytes(database_url)
    finally:
        stop.set()
        rss.stop.set()
        stack.stop()
        db.dispose()
    figures["controller_restarts"] = ctl.restarts
    figures["requests"] = {
        "walkers": statuses.requests,
        "dashboards_and_tablet_polls": sum(len(v) for v in traffic.latency.values()),
        "dashboard_502_while_controller_down": dash_failures.while_down,
    }
    figures["latency_ms"] = {route: _stats(v) for route, v in sorted(traffic.latency.items())}
    figures["failed_walks"] = day.failed_walks
    problems += [f"walk failed: {x}" for x in day.failed_walks]
    if statuses.server_errors:
        problems.append(f"{len(statuses.server_errors)} answers 5xx: {statuses.server_errors[:5]}")
    for label, f in (("dashboard", dash_failures), ("tablet", tablet_failures)):
        if f.n:
            problems.append(f"{f.n} failed {label} requests: {f.examples[:5]}")
    figures["logs"] = scan_logs({"server": stack.server.log, "controller": stack.controller.log})
    figures["log_dir"] = str(stack.server.log.parent)
    for name, lg in figures["logs"].items():
        for label, hit in lg["errors"].items():
            if hit["count"]:
                problems.append(f"{name} log: {hit['count']} × {label}, first: {hit['first']}")
    mem = figures.get("memory", {})
    if mem.get("samples", 0) >= 4 and mem["second_half_growth_mib"] > config.rss_growth_mib:
        problems.append(
            f"server memory not flat: +{mem['second_half_growth_mib']} MiB over the second half "
            f"of the day ({mem['second_half_slope_mib_per_h']} MiB/h)"
        )
    figures["rss_samples_mib"] = [
        (round(t - t_day, 1), round((sv or 0) / MIB, 1), round((cv or 0) / MIB, 1))
        for t, sv, cv in rss.samples
    ]
    figures["wall_s"] = round(time.monotonic() - t_begin, 1)
    return SoakReport(
        backend="sqlite" if sqlite_path(database_url) else "postgresql",
        config=asdict(config),
        figures=figures,
        problems=problems,
    )


def print_report(report: SoakReport, log: Callable[[str], None] = print) -> None:
    f, c = report.figures, report.config
    log("")
    log(
        f"lab-day soak on {report.backend}: {c['participants']} participants per template, "
        f"day {f.get('day_s')} s, wall {f.get('wall_s')} s"
    )
    log(f"  {'template':<20} {'sessions (end: n)':<52} {'study':>8}")
    for kind in KINDS:
        sess = ", ".join(f"{k}: {v}" for k, v in f.get("sessions", {}).get(kind, {}).items())
        n = f.get("studies", {}).get(kind, {})
        log(f"  {kind:<20} {sess:<52} {n.get('study_id', '')!s:>8}")
    ev = f.get("events", {})
    if ev:
        names = list(next(iter(ev.values())))
        log("  events        " + " ".join(f"{k:>10}" for k in KINDS))
        for name in names:
            log(f"  {name:<22}" + " ".join(f"{ev[k][name]:>10}" for k in KINDS))
    a = f.get("answers", {})
    log(
        f"  answers acknowledged {a.get('acknowledged')} (repeat taps answered 200: "
        f"{a.get('acknowledged_repeat_200')}), stored {a.get('stored')}, lost {a.get('lost')}, "
        f"stored unacknowledged {a.get('stored_unacknowledged')}, doubled {a.get('doubled')}, "
        f"changed {a.get('changed')}"
    )
    e = f.get("episodes", {})
    log(
        f"  episodes {e.get('total')}: complete {e.get('complete')}, incomplete "
        f"{e.get('incomplete')} (e-stopped or killed {e.get('e_stopped_or_killed')}), steps "
        f"{e.get('steps')}, with step problems {len(e.get('bad', []))}"
    )
    log(f"  {'study':<20} {'results':>14} {'csv export':>22} {'published export':>22}")
    for kind, row in f.get("studies", {}).items():
        cells = [f"{row.get('results_status')} {row.get('results_ms', 0):>7.0f} ms"]
        for fmt in ("csv", "published"):
            kib = row.get(f"{fmt}_bytes", 0) / 1024
            cells.append(
                f"{row.get(f'{fmt}_status')} {kib:>7.0f} KiB {row.get(f'{fmt}_ms', 0):>6.0f} ms"
            )
        log(f"  {kind:<20} {cells[0]:>14} {cells[1]:>22} {cells[2]:>22}")
    log(f"  verify: {f.get('verify')}")
    mem = f.get("memory", {})
    if mem.get("samples", 0) >= 4:
        log(
            f"  server RSS over the day: {mem['start_mib']} → {mem['end_mib']} MiB (min "
            f"{mem['min_mib']}, max {mem['max_mib']}); second half slope "
            f"{mem['second_half_slope_mib_per_h']} MiB/h = {mem['second_half_growth_mib']:+} MiB; "
            f"after the exports {f.get('server_rss_after_end_mib')} MiB; controller max "
            f"{mem['controller_max_mib']} MiB"
        )
        log("  curve (s, MiB): " + " ".join(f"{t:.0f}:{v:.0f}" for t, v in mem["curve"]))
    log(
        f"  database {f.get('database_bytes', 0) / MIB:.1f} MiB; integrity {f.get('integrity')}; "
        f"controller restarts {f.get('controller_restarts')}; requests {f.get('requests')}"
    )
    log(f"  {'log':<11} {'MiB':>6} {'lines':>7}  " + " ".join(f"{k:>18}" for k in ERROR_LINES))
    for name, lg in f.get("logs", {}).items():
        counts = " ".join(f"{lg['errors'][k]['count']:>18}" for k in ERROR_LINES)
        log(f"  {name:<11} {lg['bytes'] / MIB:>6.2f} {lg['lines']:>7}  {counts}")
    log(f"  logs in {f.get('log_dir')}")
    for p in report.problems:
        log(f"  problem: {p}")
    log("RESULT: " + ("all checks held" if report.ok else "FAILED"))


def main(argv: list[str] | None = None) -> int:
    import argparse
    import tempfile

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    d = SoakConfig()
    ap.add_argument("--participants", type=int, default=d.participants, help="per template")
    ap.add_argument("--db", choices=["sqlite", "postgres", "both"], default="sqlite")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--think-min", type=float, default=d.think_min_s, help="seconds")
    ap.add_argument("--think-max", type=float, default=d.think_max_s, help="seconds")
    ap.add_argument("--hbfs", type=int, default=d.hbfs, help="candidate HBFs (4: all)")
    ap.add_argument("--rbfs", type=int, default=d.rbfs, help="candidate RBFs (6: all)")
    ap.add_argument("--rss-growth-mib", type=float, default=d.rss_growth_mib,
                    help="server RSS growth over the day's second half still flat")  # fmt: skip
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="published data set folder")
    ap.add_argument(
        "--workdir", type=Path, help="databases, logs, exports (default: a temp folder)"
    )
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)
    cfg = SoakConfig(
        participants=args.participants, seed=args.seed, think_min_s=args.think_min,
        think_max_s=args.think_max, hbfs=args.hbfs, rbfs=args.rbfs,
        rss_growth_mib=args.rss_growth_mib,
    )  # fmt: skip
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="soak-"))
    reports = []
    for backend in ("sqlite", "postgres") if args.db == "both" else (args.db,):
        wd = workdir / backend
        wd.mkdir(parents=True, exist_ok=True)
        with ExitStack() as es:
            if backend == "sqlite":
                url = f"sqlite:///{wd / 'soak.db'}"
            else:
                url = new_postgres_database(es.enter_context(postgres_server()))
            print(f"preparing {url} (migrate, import-published, create-user) …", flush=True)
            prepare_database(url, wd, args.data)
            report = run_soak(url, wd, cfg, log=lambda m: print(m, flush=True))
        print_report(report)
        reports.append(report)
        if args.json:
            args.json.write_text(json.dumps([asdict(r) for r in reports], indent=1))
    if len(reports) > 1:
        print(
            "RESULT (all backends): "
            + ("all checks held" if all(r.ok for r in reports) else "FAILED")
        )
    return 0 if all(r.ok for r in reports) else 1
