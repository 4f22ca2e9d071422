"""Load test: 16 tablets rating, 2 dashboards watching, the controller recording at 20 Hz, all at
once on loopback, against the real server and controller processes.

``python scripts/load_test.py --seconds 60 [--db sqlite|postgres] [--json OUT]``

Set-up (not measured): the processes and the database are prepared as in scripts/crash_loop.py
(``migrate``, ``import-published`` for the replayed poses, ``create-user``). One study holds one
session per tablet; each session is consented, paired with its own tablet token, and has one
short episode recorded (``--setup-steps`` steps, so the set-up takes seconds), which makes its
current step a rating. A second study is walked by the crash loop's experimenter and tablet bots:
record a full episode (``--steps`` at ``--step-period``), rate it, record the next, so the
controller records back to back for the whole run. With ``--baseline`` the first of those
episodes is recorded before the load starts, as the jitter figure without load.

Load (``--seconds``), each client a thread with its own ``httpx.Client`` (keep-alive):

* each tablet, in a closed loop: the experimenter opens its rating (``POST
  /api/sessions/{id}/open-rating``), the tablet reads its state (``GET /api/tablet/{t}/state``) and
  submits a rating with a fresh ``client_request_id`` (``POST /api/tablet/{t}/ratings``, 201
  expected), then waits ``--think`` seconds. The rate is closed-loop on purpose: it is whatever the
  server sustains, so the latency figures are those of a saturated server, not of an idle one
  answering a trickle; ``--think`` adds a participant's pause where a gentler load is wanted;
* each dashboard, every ``--dashboard-period`` seconds: ``GET /api/controller/state``, the two
  study pages (``/studies/{id}``, which build the progress overview of every session), and one
  session view (``/api/sessions/{id}``); and it keeps the live view's SSE stream
  (``/api/controller/live``) open, counting the gaps between its messages.

Figures: requests and failures (a transport error or any status but the one the API documents
for that call), p50/p99/max latency per call, the ratings' throughput; from the database: every
acknowledged rating stored exactly once, every episode's steps contiguous (``t = 0..n-1``, no
duplicate, complete episodes with all ``--steps``); the controller's period jitter under load
(consecutive step ``timestamp`` differences minus ``--step-period``, from the stored steps of the
episodes recorded during the load, and its own late-step count); "database is locked" and
tracebacks in the server and controller logs; SQLite ``PRAGMA integrity_check`` (``pg_amcheck`` on
PostgreSQL); and ``python -m app verify`` (audit chain and content hashes). Exit status 0 only
with zero failures, zero lost ratings, zero lost steps and no "database is locked".
"""

from __future__ import annotations

import argparse
import contextlib
import json
import random
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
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
    Acked,
    ExperimenterBot,
    Gate,
    Ledger,
    Stack,
    TabletBot,
    Traffic,
    check_episodes,
    integrity,
    login,
    new_postgres_database,
    pause,
    postgres_server,
    prepare_database,
    sqlite_path,
)

SUBMIT = "POST /api/tablet/{token}/ratings"
OPEN = "POST /api/sessions/{id}/open-rating"
TABLET_STATE = "GET /api/tablet/{token}/state"
DASHBOARD = (
    "GET /api/controller/state",
    "GET /studies/{id}",
    "GET /api/sessions/{id}",
)


@dataclass
class LoadConfig:
    seconds: float = 60.0
    tablets: int = 16
    dashboards: int = 2
    think_s: float = 0.0
    dashboard_period_s: float = 0.5
    sse: bool = True
    baseline: bool = True
    setup_steps: int = 2
    steps: int = FISTBUMP.steps
    step_period: float = FISTBUMP.step_period
    seed: int = 0


class Failures:
    """Requests answered otherwise than documented (thread-safe), with the first few kept."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.n = 0
        self.examples: list[str] = []

    def add(self, what: str) -> None:
        with self._lock:
            self.n += 1
            if len(self.examples) < 20:
                self.examples.append(what)


def _expect(r: httpx.Response | None, code: int, what: str, failures: Failures) -> bool:
    if r is None:
        failures.add(f"{what}: no answer (transport error)")
        return False
    if r.status_code != code:
        failures.add(f"{what}: {r.status_code} (expected {code}): {r.text[:200]}")
        return False
    return True


@dataclass
class TabletSession:
    session_id: int
    token: str
    episode_id: int


def _tablet_client(
    base_url: str,
    cookies: httpx.Cookies,
    csrf: str,
    ts: TabletSession,
    traffic: Traffic,
    failures: Failures,
    ledger: Ledger,
    stop: threading.Event,
    think_s: float,
    seed: int,
) -> None:
    rng = random.Random(seed)
    exp = httpx.Client(
        base_url=base_url, cookies=cookies, headers={"X-CSRF-Token": csrf}, timeout=30
    )
    tab = httpx.Client(base_url=base_url, timeout=30)
    with exp, tab:
        n = 0
        while not stop.is_set():
            # One answer per (episode, item) is all the app accepts, so each loop rates the
            # same episode under a new item.
            n += 1
            r = traffic.call(
                exp, "POST", f"/api/sessions/{ts.session_id}/open-rating",
                json={"episode_id": ts.episode_id, "item": f"load-{n}"},
            )  # fmt: skip
            if not _expect(r, 200, f"open-rating s{ts.session_id}", failures):
                continue
            r = traffic.call(tab, "GET", f"/api/tablet/{ts.token}/state")
            if not _expect(r, 200, f"tablet state s{ts.session_id}", failures):
                continue
            if not r.json().get("open") or r.json().get("episode_id") != ts.episode_id:
                failures.add(f"tablet state s{ts.session_id}: not open for its episode: {r.text}")
                continue
            crid, value = uuid.uuid4().hex, rng.randint(1, 5)
            body = {"value": value, "client_request_id": crid, "episode_id": ts.episode_id}
            r = traffic.call(tab, "POST", f"/api/tablet/{ts.token}/ratings", json=body)
            if _expect(r, 201, f"rating s{ts.session_id}", failures):
                with ledger.lock:
                    ledger.acked[crid] = Acked(crid, ts.session_id, ts.episode_id, value, 201, 1)
            if think_s:
                stop.wait(think_s)


def _dashboard(
    base_url: str,
    cookies: httpx.Cookies,
    study_ids: list[int],
    session_ids: list[int],
    traffic: Traffic,
    failures: Failures,
    stop: threading.Event,
    period_s: float,
    seed: int,
) -> None:
    rng = random.Random(seed)
    with httpx.Client(base_url=base_url, cookies=cookies, timeout=30) as c:
        while not stop.is_set():
            t0 = time.monotonic()
            _expect(
                traffic.call(c, "GET", "/api/controller/state"), 200, "controller state", failures
            )
            for sid in study_ids:
                _expect(
                    traffic.call(c, "GET", f"/studies/{sid}"), 200, f"study page {sid}", failures
                )
            sess = rng.choice(session_ids)
            _expect(
                traffic.call(c, "GET", f"/api/sessions/{sess}"), 200, f"session {sess}", failures
            )
            stop.wait(max(0.0, period_s - (time.monotonic() - t0)))


def _sse(
    base_url: str,
    cookies: httpx.Cookies,
    gaps: list[float],
    failures: Failures,
    stop: threading.Event,
) -> None:
    """Listen to the live view's stream; ``gaps`` gets the seconds between its messages."""
    with httpx.Client(base_url=base_url, cookies=cookies, timeout=httpx.Timeout(30, read=10)) as c:
        try:
            with c.stream("GET", "/api/controller/live") as r:
                if r.status_code != 200:
                    failures.add(f"live stream: {r.status_code}")
                    return
                last = None
                for line in r.iter_lines():
                    if line.startswith("event: error"):
                        failures.add(f"live stream: {line}")
                    if line.startswith("data:"):
                        now = time.monotonic()
                        if last is not None:
                            gaps.append(now - last)
                        last = now
                    if stop.is_set():
                        return
        except httpx.HTTPError as e:
            failures.add(f"live stream: {type(e).__name__}: {e}")


def _stats(values_ms: list[float]) -> dict[str, float]:
    if not values_ms:
        return {"n": 0}
    v = np.asarray(values_ms, dtype=np.float64)
    return {
        "n": int(v.size),
        "p50": round(float(np.percentile(v, 50)), 2),
        "p99": round(float(np.percentile(v, 99)), 2),
        "max": round(float(v.max()), 2),
    }


def step_jitter(db: Any, episode_ids: list[int], period_s: float) -> dict[str, Any]:
    """The loop's timing over these episodes' stored steps, in ms.

    Two views, because the loop keeps an absolute schedule (deadline k = start + k * period): a
    step ``d`` ms late is followed by a period ``d`` ms short, so ``|Δt − period|`` (period
    jitter) counts one delay twice, while the lateness against the schedule (``timings.late``)
    counts it once. Late steps: lateness above the loop's own ``late_tolerance_s``.
    """
    from sqlalchemy import select

    from app.controller.loop import LoopConfig
    from app.storage.models import Step

    tolerance_ms = LoopConfig().late_tolerance_s * 1e3
    dev: list[float] = []
    lateness: list[float] = []
    steps = 0
    with db.read() as s:
        for eid in episode_ids:
            rows = s.execute(
                select(Step.timestamp, Step.timings).where(Step.episode_id == eid).order_by(Step.t)
            ).all()
            ts = np.array([r.timestamp for r in rows], dtype=np.float64)
            dev += list(np.abs(np.diff(ts) - period_s) * 1e3)
            lateness += [float((r.timings or {}).get("late", 0.0)) for r in rows]
            steps += len(rows)
    out: dict[str, Any] = {
        "episodes": len(episode_ids),
        "steps": steps,
        "late_steps": sum(x > tolerance_ms for x in lateness),
        "late_tolerance_ms": tolerance_ms,
    }
    out |= {f"period_dev_ms_{k}": v for k, v in _stats(dev).items() if k != "n"}
    return out | {f"lateness_ms_{k}": v for k, v in _stats(lateness).items() if k != "n"}


@dataclass
class LoadReport:
    backend: str
    config: dict[str, Any]
    figures: dict[str, Any]
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems


def _finished(db: Any, episode_id: int) -> bool:
    from app.storage.models import Episode

    with db.read() as s:
        ep = s.get(Episode, episode_id)
        return ep is not None and not ep.incomplete


def _setup_tablets(
    exp: httpx.Client, controller_url: str, n: int, steps: int, step_period: float
) -> tuple[int, list[TabletSession]]:
    """One study, ``n`` sessions at a rating step, each with its own tablet token."""
    r = exp.post(
        "/api/studies",
        json={"name": "load: tablets", "kind": "rbf_interpretation",
              "config": {"master_seed": 3, "steps": steps, "step_period": step_period}},
    )  # fmt: skip
    r.raise_for_status()
    study = r.json()["id"]
    out = []
    for _ in range(n):
        sid = exp.post(f"/api/studies/{study}/participants", json={}).json()["session_id"]
        exp.post(
            f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"}
        ).raise_for_status()
        token = exp.post(f"/api/sessions/{sid}/tablet").json()["token"]
        while httpx.get(controller_url + "/state", timeout=5).json().get("running"):
            time.sleep(0.02)
        exp.post(f"/api/sessions/{sid}/record").raise_for_status()
        deadline = time.monotonic() + 30
        while True:
            step = exp.get(f"/api/sessions/{sid}").json()["step"]
            if step["kind"] == "rating":
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"session {sid} never reached its rating: {step}")
            time.sleep(0.02)
        out.append(TabletSession(sid, token, step["episode_id"]))
    return study, out


def run_load_test(
    database_url: str, workdir: Path, config: LoadConfig, log: Callable[[str], None] = print
) -> LoadReport:
    """Run the load on a prepared database (``prepare_database``); see the module docstring."""
    from sqlalchemy import select

    from app.storage.db import Database
    from app.storage.models import Episode, Rating

    workdir.mkdir(parents=True, exist_ok=True)
    stack = Stack(database_url, workdir)
    db = Database(database_url)
    problems: list[str] = []
    traffic, chain_traffic, failures = Traffic(), Traffic(), Failures()
    ledger, chain_ledger, gate = Ledger(), Ledger(), Gate()
    stack.start()
    try:
        exp = login(stack.base_url)
        t0 = time.monotonic()
        tablet_study, sessions = _setup_tablets(
            exp, stack.controller_url, config.tablets, config.setup_steps, config.step_period
        )
        log(f"set-up: {len(sessions)} sessions at their rating in {time.monotonic() - t0:.1f} s")
        chain_cfg = {"master_seed": 5, "steps": config.steps, "step_period": config.step_period}
        chain_tablet = TabletBot(stack.base_url, chain_ledger, chain_traffic, gate, config.seed)
        chain = ExperimenterBot(
            stack.base_url, chain_ledger, chain_traffic, gate, chain_tablet, chain_cfg,
            study_name="load: recording chain",
        )  # fmt: skip
        chain_tablet.start()
        chain.start()
        gate.run.set()
        deadline = time.monotonic() + 4 * config.steps * config.step_period + 30
        # With a baseline: the chain's first episode, recorded alone and finished; else just
        # the first recording under way.
        while time.monotonic() < deadline:
            if chain.started and (not config.baseline or _finished(db, chain.started[0][0])):
                break
            time.sleep(0.02)
        else:
            raise RuntimeError("the recording chain did not start")
        while chain.study_id is None:
            time.sleep(0.02)
        stop = threading.Event()
        threads: list[threading.Thread] = []
        cookies, csrf = exp.cookies, exp.headers["X-CSRF-Token"]
        for i, ts in enumerate(sessions):
            threads.append(threading.Thread(
                target=_tablet_client, name=f"tablet-{i}", daemon=True,
                args=(stack.base_url, cookies, csrf, ts, traffic, failures, ledger, stop,
                      config.think_s, config.seed * 1000 + i),
            ))  # fmt: skip
        sse_gaps: list[list[float]] = []
        all_sessions = [ts.session_id for ts in sessions]
        for i in range(config.dashboards):
            threads.append(threading.Thread(
                target=_dashboard, name=f"dashboard-{i}", daemon=True,
                args=(stack.base_url, cookies, [tablet_study, chain.study_id], all_sessions,
                      traffic, failures, stop, config.dashboard_period_s, config.seed + i),
            ))  # fmt: skip
            if config.sse:
                sse_gaps.append([])
                threads.append(threading.Thread(
                    target=_sse, name=f"sse-{i}", daemon=True,
                    args=(stack.base_url, cookies, sse_gaps[-1], failures, stop),
                ))  # fmt: skip
        load_start = time.monotonic()
        for t in threads:
            t.start()
        time.sleep(config.seconds)
        stop.set()
        load_end = time.monotonic()
        for t in threads:
            t.join(timeout=30)
        ctl_state = httpx.get(stack.controller_url + "/state", timeout=5).json()
        if not pause(gate, [chain, chain_tablet], 30):
            problems.append("the recording chain did not settle")
        while httpx.get(stack.controller_url + "/state", timeout=5).json().get("running"):
            time.sleep(0.05)
        # Figures ---------------------------------------------------------------------------
        window = load_end - load_start
        lat = {route: _stats(v) for route, v in traffic.latency.items()}
        n_requests = sum(len(v) for v in traffic.latency.values()) + sum(traffic.transport.values())
        with ledger.lock:
            acked = dict(ledger.acked)
        baseline_eps = [chain.started[0][0]] if config.baseline else []
        loaded_eps = [e for e, t in chain.started if load_start <= t < load_end]
        with db.read() as s:
            stored = {
                crid: (sid, eid, value)
                for crid, sid, eid, value in s.execute(
                    select(Rating.client_request_id, Rating.session_id, Rating.episode_id, Rating.value)
                    .where(Rating.session_id.in_(all_sessions))
                ).all()
            }  # fmt: skip
            eids = list(
                s.scalars(
                    select(Episode.id)
                    .where(Episode.study_id.in_([tablet_study, chain.study_id]))
                    .order_by(Episode.id)
                )
            )
        lost = [
            c for c, a in acked.items() if stored.get(c) != (a.session_id, a.episode_id, a.value)
        ]
        unacked_stored = len(set(stored) - set(acked))
        complete, incomplete, bad = [], [], []
        setup_ids = {ts.episode_id for ts in sessions}
        c1, i1, b1 = check_episodes(db, sorted(setup_ids), config.setup_steps)
        c2, i2, b2 = check_episodes(db, [e for e in eids if e not in setup_ids], config.steps)
        complete, incomplete, bad = c1 + c2, i1 + i2, b1 + b2
        recorded_s = len(loaded_eps) * config.steps * config.step_period
        figures: dict[str, Any] = {
            "seconds": round(window, 2),
            "requests": n_requests,
            "failed_requests": failures.n + sum(traffic.transport.values()),
            "failure_examples": failures.examples,
            "ratings_acknowledged": len(acked),
            "ratings_per_s": round(len(acked) / window, 1),
            "ratings_lost": len(lost),
            "ratings_stored_unacknowledged": unacked_stored,
            "rating_submit_ms": lat.get(SUBMIT, {"n": 0}),
            "open_rating_ms": lat.get(OPEN, {"n": 0}),
            "tablet_state_ms": lat.get(TABLET_STATE, {"n": 0}),
            "dashboard_ms": {route: lat.get(route, {"n": 0}) for route in DASHBOARD},
            "sse_gap_ms": [_stats([g * 1e3 for g in gaps]) for gaps in sse_gaps],
            "episodes": len(eids),
            "episodes_complete": complete,
            "episodes_incomplete": incomplete,
            "episodes_bad": bad,
            "chain_episodes_under_load": len(loaded_eps),
            "recording_duty_cycle": round(min(1.0, recorded_s / window), 2),
            "jitter_under_load": step_jitter(db, loaded_eps, config.step_period),
            "jitter_baseline": step_jitter(db, baseline_eps, config.step_period),
            "controller_state_timing_ms": ctl_state.get("timing", {}),
            "chain_failures": {
                "server_5xx": chain_traffic.server_errors(),
                "transport_errors": sum(chain_traffic.transport.values()),
                "502": chain_traffic.count(502),
            },
            "database_is_locked_in_logs": stack.log_count(LOCKED),
            "tracebacks_in_logs": stack.log_count("Traceback"),
            "integrity": integrity(database_url),
        }
        verify = subprocess.run(
            [sys.executable, "-m", "app", "verify"], cwd=ROOT, env=stack.env,
            capture_output=True, text=True,
        )  # fmt: skip
        figures["verify"] = (verify.stdout + verify.stderr).strip()
        if verify.returncode != 0:
            problems.append(f"python -m app verify: {figures['verify']}")
    finally:
        gate.stop.set()
        gate.run.clear()
        stack.stop()
        db.dispose()
    if figures["failed_requests"]:
        problems.append(f"{figures['failed_requests']} failed requests: {failures.examples[:5]}")
    if lost:
        problems.append(f"{len(lost)} acknowledged ratings not stored as acknowledged")
    if bad:
        problems += bad
    if incomplete:
        problems.append(f"{incomplete} episodes incomplete (nothing was killed)")
    cf = figures["chain_failures"]
    if cf["server_5xx"] or cf["transport_errors"] or cf["502"]:
        problems.append(f"the recording chain met failures: {cf}")
    if chain.anomalies:
        problems += chain.anomalies
    if any(figures["database_is_locked_in_logs"].values()):
        problems.append(f"'{LOCKED}' in logs: {figures['database_is_locked_in_logs']}")
    if any(figures["tracebacks_in_logs"].values()):
        problems.append(f"tracebacks in logs: {figures['tracebacks_in_logs']}")
    if figures["integrity"] not in ("ok", "n/a"):
        problems.append(f"integrity: {figures['integrity']}")
    if not loaded_eps:
        problems.append("no episode was recorded under load")
    figures["logs"] = str(stack.server.log.parent)  # tests/harness/logs.py
    return LoadReport(
        backend="sqlite" if sqlite_path(database_url) else "postgresql",
        config=asdict(config),
        figures=figures,
        problems=problems,
    )


def print_report(report: LoadReport, log: Callable[[str], None] = print) -> None:
    f, c = report.figures, report.config
    log("")
    log(
        f"load test on {report.backend}: {c['tablets']} tablets, {c['dashboards']} dashboards, "
        f"{f['seconds']} s, think {c['think_s']} s"
    )
    log(f"  requests {f['requests']}, failed {f['failed_requests']}")
    log(
        f"  ratings acknowledged {f['ratings_acknowledged']} ({f['ratings_per_s']}/s), lost "
        f"{f['ratings_lost']}, stored without acknowledgement {f['ratings_stored_unacknowledged']}"
    )
    log(f"  {'call':<52} {'n':>6} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}")
    rows = [("rating submit  " + SUBMIT, f["rating_submit_ms"]),
            ("open rating    " + OPEN, f["open_rating_ms"]),
            ("tablet state   " + TABLET_STATE, f["tablet_state_ms"])]  # fmt: skip
    rows += [("dashboard      " + r, v) for r, v in f["dashboard_ms"].items()]
    rows += [(f"live SSE gap #{i}", v) for i, v in enumerate(f["sse_gap_ms"])]
    for name, v in rows:
        if v.get("n"):
            log(f"  {name:<52} {v['n']:>6} {v['p50']:>8.1f} {v['p99']:>8.1f} {v['max']:>8.1f}")
        else:
            log(f"  {name:<52} {0:>6}")
    for label in ("jitter_baseline", "jitter_under_load"):
        j = f[label]
        if j.get("steps"):
            log(
                f"  controller {label.split('_', 1)[1].replace('_', ' '):<10}: {j['episodes']} "
                f"episodes, {j['steps']} steps; |Δt − period| p50/p99/max "
                f"{j['period_dev_ms_p50']:.2f}/{j['period_dev_ms_p99']:.2f}/"
                f"{j['period_dev_ms_max']:.2f} ms; lateness p50/p99/max "
                f"{j['lateness_ms_p50']:.2f}/{j['lateness_ms_p99']:.2f}/{j['lateness_ms_max']:.2f}"
                f" ms; late (> {j['late_tolerance_ms']:.0f} ms) {j['late_steps']}"
            )
    log(f"  recording duty cycle under load {f['recording_duty_cycle']:.0%}")
    log(
        f"  episodes {f['episodes']}: complete {f['episodes_complete']}, incomplete "
        f"{f['episodes_incomplete']}, with step problems {len(f['episodes_bad'])}"
    )
    log(
        f"  'database is locked' in logs {f['database_is_locked_in_logs']}; tracebacks "
        f"{f['tracebacks_in_logs']}; integrity {f['integrity']}"
    )
    log(f"  verify: {f['verify']}")
    log(f"  logs in {f['logs']}")
    for p in report.problems:
        log(f"  problem: {p}")
    log("RESULT: " + ("all checks held" if report.ok else "FAILED"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    d = LoadConfig()
    ap.add_argument("--seconds", type=float, default=d.seconds)
    ap.add_argument("--db", choices=["sqlite", "postgres"], default="sqlite")
    ap.add_argument("--tablets", type=int, default=d.tablets)
    ap.add_argument("--dashboards", type=int, default=d.dashboards)
    ap.add_argument("--think", type=float, default=d.think_s, help="tablet pause per rating, s")
    ap.add_argument("--dashboard-period", type=float, default=d.dashboard_period_s)
    ap.add_argument("--no-sse", action="store_true", help="dashboards do not open the live stream")
    ap.add_argument("--no-baseline", action="store_true", help="no episode recorded before load")
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="published data set folder")
    ap.add_argument("--workdir", type=Path, help="database and logs (default: a temp folder)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)
    cfg = LoadConfig(
        seconds=args.seconds, tablets=args.tablets, dashboards=args.dashboards, think_s=args.think,
        dashboard_period_s=args.dashboard_period, sse=not args.no_sse,
        baseline=not args.no_baseline, seed=args.seed,
    )  # fmt: skip
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="load-test-"))
    workdir.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as es:
        if args.db == "sqlite":
            url = f"sqlite:///{workdir / 'load.db'}"
        else:
            url = new_postgres_database(es.enter_context(postgres_server()))
        print(f"preparing {url} (migrate, import-published, create-user) …", flush=True)
        prepare_database(url, workdir, args.data)
        report = run_load_test(url, workdir, cfg, log=lambda m: print(m, flush=True))
    print_report(report)
    if args.json:
        args.json.write_text(
            json.dumps({"backend": report.backend, "config": report.config,
                        "figures": report.figures, "problems": report.problems}, indent=2)
        )  # fmt: skip
    return 0 if report.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
