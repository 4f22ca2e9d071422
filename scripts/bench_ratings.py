"""Ratings at lab load, like for like (issue #17 item 3).

``python scripts/bench_ratings.py [--tablets 1,4,16,64] [--min-ratings 50] [--json OUT]``

What runs: the real server and controller (``python -m app serve`` / ``controller --robot sim
--pose replay``, as tests/harness/load.py starts them) on one SQLite file, and beside them a
minimal FastAPI app written here (one route: one INSERT and one commit, through the same engine
factory, so the same pragmas, ``BEGIN IMMEDIATE`` and one-writer lock, served by uvicorn with
the server's settings) on a file of its own. Both servers and the controller are pinned to the
server cores; the load generator is its own process pinned to the other cores (default: the
last core for the generator, the rest for the servers).

Load, per N tablets (one phase each, the controller recording at 20 Hz throughout):

* each tablet has its own session and token, set up through the real API; it polls
  ``GET /api/tablet/{t}/state`` 700 ms after each answer (static/tablet.js's POLL_MS, and, as
  there, not while a submit is in flight), and submits one rating every 5–10 s (uniform,
  seeded): the experimenter opens it (``POST /api/sessions/{id}/open-rating``) 1 s before;
* the same tablets hit the minimal endpoint on independent schedules at the same pace, in the
  same phase, so both figures meet the same machine, the same background and the same noise;
* two dashboards poll what the session page polls (static/runner.js, static/tablet_pairing.js:
  ``GET /api/sessions/{id}`` and ``GET /api/sessions/{id}/tablet`` every 1.5 s) and keep the
  live view's stream (``/api/controller/live``) open;
* a recording chain (the crash loop's experimenter and tablet bots, polling every 0.5 s)
  records 3 s episodes back to back and rates each, so the controller's 20 Hz writes share the
  database with the ratings.

Before the load, ``--solo`` requests of each kind one at a time (a rating submit, the poll
after it, a minimal insert) give each one's latency and the CPU its server spent on it
(``/proc/PID/task/*/schedstat``): the work itself, which a busy machine inflates far less than
it inflates latency. During each phase the servers' and the controller's CPU use and the
machine's load average are kept beside the figures.

Latency is open loop: each submit has a scheduled time and its latency runs from then, not
from when the generator got round to sending it, so a stall is counted in full for every
request it delays (no coordinated omission). Afterwards every acknowledged rating is checked
to be stored once with its value, and the logs for "database is locked" and tracebacks.

``--json`` writes the figures with the ``rows`` contract of scripts/bench.py.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from functools import partial
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
from pydantic import BaseModel, Field  # noqa: E402

TABLET_POLL_S = 0.7  # static/tablet.js POLL_MS
DASHBOARD_POLL_S = 1.5  # static/runner.js and static/tablet_pairing.js setInterval
PACE_S = (5.0, 10.0)  # a participant's pace: one rating every 5–10 s
OPEN_BEFORE_S = 1.0  # the experimenter opens the rating this long before the participant taps
CHAIN_POLL_S = 0.5
TARGET_N = 16
TARGET_MS = 50.0
TARGET_RATIO = 3.0


# -- the minimal endpoint -------------------------------------------------------------------------


class MinimalRating(BaseModel):
    """The tablet's rating body, validated as app/web/tablet.py's TabletRating is."""

    value: int = Field(strict=True, ge=1, le=5)
    client_request_id: str = Field(min_length=8, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")
    episode_id: int = Field(strict=True)


def minimal_app(database_url: str) -> Any:
    """One route, one INSERT, one commit: the floor a FastAPI + SQLite write costs here.

    The engine comes from app.storage.db.make_engine (WAL, synchronous=FULL, busy timeout,
    ``BEGIN IMMEDIATE``) and writes queue on one lock as Database.write does; the route is a
    plain ``def``, so it runs on the thread pool as the real routes do."""
    from fastapi import FastAPI
    from fastapi.responses import JSONResponse
    from sqlalchemy import text

    from app.storage.db import make_engine

    engine = make_engine(database_url)
    with engine.begin() as c:
        c.exec_driver_sql(
            "CREATE TABLE IF NOT EXISTS rating (id INTEGER PRIMARY KEY, client_request_id "
            "VARCHAR(64) NOT NULL UNIQUE, episode_id INTEGER NOT NULL, value INTEGER NOT NULL, "
            "created_at VARCHAR(32) NOT NULL)"
        )
    lock = threading.Lock()
    app = FastAPI()

    @app.post("/ratings", status_code=201)
    def rate(body: MinimalRating) -> JSONResponse:
        at = time.strftime("%Y-%m-%dT%H:%M:%S")
        with lock, engine.begin() as c:
            rid = c.execute(
                text(
                    "INSERT INTO rating (client_request_id, episode_id, value, created_at) "
                    "VALUES (:c, :e, :v, :a) RETURNING id"
                ),
                {"c": body.client_request_id, "e": body.episode_id, "v": body.value, "a": at},
            ).scalar_one()
        return JSONResponse({"id": rid, **body.model_dump(), "created_at": at}, status_code=201)

    return app


def serve_minimal(database_url: str, port: int) -> None:
    import uvicorn

    # The settings app/cli.py's ``serve`` gives uvicorn (no proxies configured).
    config = uvicorn.Config(
        minimal_app(database_url),
        host="127.0.0.1",
        port=port,
        proxy_headers=False,
        forwarded_allow_ips="",
    )
    uvicorn.Server(config).run()


# -- the load generator (its own process) ---------------------------------------------------------


class Recorder:
    def __init__(self) -> None:
        self.ms: dict[str, list[float]] = {}
        self.failures: dict[str, int] = {}
        self.examples: list[str] = []

    def add(self, route: str, ms: float) -> None:
        self.ms.setdefault(route, []).append(ms)

    def fail(self, route: str, what: str) -> None:
        self.failures[route] = self.failures.get(route, 0) + 1
        if len(self.examples) < 20:
            self.examples.append(f"{route}: {what}")


async def _until(t: float) -> None:
    delay = t - time.monotonic()
    if delay > 0:
        await asyncio.sleep(delay)


async def _post(
    rec: Recorder, route: str, c: httpx.AsyncClient, url: str, body: dict[str, Any]
) -> httpx.Response | None:
    """POST an answer as a browser does: a kept-alive connection the server closed while idle
    (uvicorn closes them after 5 s; the submits come 5–10 s apart) is retried at once on a new
    one, with the same ``client_request_id``. Counted under "<route> retried"; the latency
    still runs from the scheduled time."""
    return await _request(rec, route, c, "POST", url, json=body)


async def _request(
    rec: Recorder, route: str, c: httpx.AsyncClient, method: str, url: str, **kw: Any
) -> httpx.Response | None:
    """One request, retried once at once when the server had closed its kept-alive
    connection; None (and a failure recorded) when it cannot be sent."""
    for attempt in range(2):
        try:
            return await c.request(method, url, **kw)
        except (httpx.ReadError, httpx.RemoteProtocolError, httpx.WriteError) as e:
            if attempt == 1:
                rec.fail(route, f"{type(e).__name__}: {e}")
                return None
            rec.add(f"{route} retried", 0.0)
        except httpx.HTTPError as e:
            rec.fail(route, f"{type(e).__name__}: {e}")
            return None
    return None


async def _timed(
    rec: Recorder, route: str, c: httpx.AsyncClient, method: str, url: str, code: int, **kw: Any
) -> httpx.Response | None:
    t0 = time.monotonic()
    # Retried as a browser does (opening a rating again is harmless: it is already open).
    r = await _request(rec, route, c, method, url, **kw)
    if r is None:
        return None
    rec.add(route, (time.monotonic() - t0) * 1e3)
    if r.status_code != code:
        rec.fail(route, f"{r.status_code}: {r.text[:160]}")
        return None
    return r


def _clients(plan: dict[str, Any]) -> list[httpx.AsyncClient]:
    """The experimenter's, the tablet page's (polls, submits) and the minimal endpoint's
    clients of one tablet. Made before the clock starts: each costs milliseconds (its TLS
    context), which would otherwise stall the first scheduled requests."""
    return [
        httpx.AsyncClient(
            base_url=plan["base_url"], cookies=plan["cookies"],
            headers={"X-CSRF-Token": plan["csrf"]}, timeout=30,
        ),
        httpx.AsyncClient(base_url=plan["base_url"], timeout=30),
        httpx.AsyncClient(base_url=plan["base_url"], timeout=30),
        httpx.AsyncClient(base_url=plan["minimal_url"], timeout=30),
    ]  # fmt: skip


async def _tablet(
    plan: dict[str, Any],
    i: int,
    clients: list[httpx.AsyncClient],
    rec: Recorder,
    acked: list[list[Any]],
    t0: float,
    end: float,
) -> None:
    ts = plan["tablets"][i]
    rng = random.Random(plan["seed"] * 100_003 + i)
    busy = asyncio.Event()  # a submit in flight: the page skips its polls meanwhile
    exp, tab, tab_submit, mini = clients

    async def poll() -> None:
        # Tablets opened their page at different moments: their polls are not in step.
        await _until(t0 + rng.uniform(0, TABLET_POLL_S))
        while time.monotonic() < end:
            if not busy.is_set():
                await _timed(
                    rec, "tablet state", tab, "GET", f"/api/tablet/{ts['token']}/state", 200
                )
            await asyncio.sleep(TABLET_POLL_S)

    async def ratings() -> None:
        t = t0 + rng.uniform(OPEN_BEFORE_S, OPEN_BEFORE_S + PACE_S[1])
        k = 0
        while t < end:
            k += 1
            await _until(t - OPEN_BEFORE_S)
            body = {"episode_id": ts["episode_id"], "item": f"bench-{plan['phase']}-{k}"}
            r = await _timed(
                rec, "open rating", exp, "POST", f"/api/sessions/{ts['session_id']}/open-rating",
                200, json=body,
            )  # fmt: skip
            if r is not None:
                if time.monotonic() > t:
                    rec.fail("late open", f"open-rating answered {time.monotonic() - t:.3f} s late")
                await _until(t)
                crid, value = uuid.uuid4().hex, rng.randint(1, 5)
                busy.set()
                sent = time.monotonic()
                body = {"value": value, "client_request_id": crid, "episode_id": ts["episode_id"]}
                try:
                    r = await _post(rec, "rating submit", tab_submit,
                                    f"/api/tablet/{ts['token']}/ratings", body)  # fmt: skip
                finally:
                    busy.clear()
                done = time.monotonic()
                rec.add("send lag", (sent - t) * 1e3)
                # 200: the retry found the first attempt stored (the answer is acknowledged).
                if r is not None and r.status_code in (200, 201):
                    rec.add("rating submit", (done - t) * 1e3)
                    acked.append([crid, ts["session_id"], ts["episode_id"], value])
                elif r is not None:
                    rec.fail("rating submit", f"{r.status_code}: {r.text[:160]}")
            t += rng.uniform(*PACE_S)

    async def minimal() -> None:
        mrng = random.Random(plan["seed"] * 100_003 + i + 50_000)
        t = t0 + mrng.uniform(OPEN_BEFORE_S, OPEN_BEFORE_S + PACE_S[1])
        async with mini as c:
            while t < end:
                await _until(t)
                body = {"value": mrng.randint(1, 5), "client_request_id": uuid.uuid4().hex,
                        "episode_id": ts["episode_id"]}  # fmt: skip
                r = await _post(rec, "minimal submit", c, "/ratings", body)
                if r is not None:
                    if r.status_code == 201:
                        rec.add("minimal submit", (time.monotonic() - t) * 1e3)
                    else:
                        rec.fail("minimal submit", f"{r.status_code}: {r.text[:160]}")
                t += mrng.uniform(*PACE_S)

    async with exp, tab, tab_submit:
        await asyncio.gather(poll(), ratings(), minimal())


async def _dashboard(plan: dict[str, Any], sid: int, rec: Recorder, end: float) -> None:
    async with httpx.AsyncClient(
        base_url=plan["base_url"], cookies=plan["cookies"], timeout=httpx.Timeout(30, read=10)
    ) as c:

        async def every(path: str, route: str, phase: float) -> None:
            # setInterval: a tick fires on time whether or not the previous one has answered.
            t = time.monotonic() + phase
            pending: set[asyncio.Task[Any]] = set()
            while t < end:
                await _until(t)
                task = asyncio.create_task(_timed(rec, route, c, "GET", path, 200))
                pending.add(task)
                task.add_done_callback(pending.discard)
                t += DASHBOARD_POLL_S
            if pending:
                await asyncio.gather(*pending)

        async def live() -> None:
            try:
                async with c.stream("GET", "/api/controller/live") as r:
                    if r.status_code != 200:
                        rec.fail("live stream", str(r.status_code))
                        return
                    async for _ in r.aiter_lines():
                        if time.monotonic() >= end:
                            return
            except httpx.HTTPError as e:
                rec.fail("live stream", f"{type(e).__name__}: {e}")

        await asyncio.gather(
            every(f"/api/sessions/{sid}", "dashboard session", 0.0),
            every(f"/api/sessions/{sid}/tablet", "dashboard tablet", 0.1),
            live(),
        )


async def _generate(plan: dict[str, Any]) -> dict[str, Any]:
    rec = Recorder()
    acked: list[list[Any]] = []
    clients = [_clients(plan) for _ in plan["tablets"]]
    t0 = time.monotonic() + 0.5
    end = t0 + plan["seconds"]
    await asyncio.gather(
        *(_tablet(plan, i, c, rec, acked, t0, end) for i, c in enumerate(clients)),
        *(_dashboard(plan, sid, rec, end) for sid in plan["dashboards"]),
    )
    return {
        "seconds": round(time.monotonic() - t0, 2),
        "ms": rec.ms,
        "failures": rec.failures,
        "failure_examples": rec.examples,
        "acked": acked,
    }


def generate(plan_path: Path, out_path: Path) -> None:
    plan = json.loads(plan_path.read_text())
    out_path.write_text(json.dumps(asyncio.run(_generate(plan))))


# -- orchestration --------------------------------------------------------------------------------


def _stats(values: list[float]) -> dict[str, float]:
    from tests.harness.load import _stats as load_stats  # the load test's percentiles

    return load_stats(values)


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (all its threads) so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cpu_ns(pid: int) -> int:
    """CPU nanoseconds of a process, summed over its threads (schedstat: exact, not ticks)."""
    total = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(OSError):
            total += int((task / "schedstat").read_text().split()[0])
    return total


def solo(
    base_url: str,
    minimal_url: str,
    server_pid: int,
    minimal_pid: int,
    exp: httpx.Client,
    ts: Any,
    n: int,
) -> dict[str, Any]:
    """One request at a time, nothing else asked of the servers (the controller idle): each
    request's latency and the CPU its server spent on it. CPU is the figure that survives a
    busy machine: it counts the work, not the wait for a core."""
    cpu: dict[str, list[float]] = {"rating submit": [], "tablet state": [], "minimal submit": []}
    lat: dict[str, list[float]] = {k: [] for k in cpu}

    def timed(route: str, pid: int, fn: Any, code: int) -> httpx.Response:
        c0, t0 = _cpu_ns(pid), time.perf_counter()
        r = fn()
        lat[route].append((time.perf_counter() - t0) * 1e3)
        cpu[route].append((_cpu_ns(pid) - c0) / 1e6)
        if r.status_code != code:
            raise RuntimeError(f"solo {route}: {r.status_code} {r.text[:200]}")
        return r

    with (
        httpx.Client(base_url=base_url, timeout=30) as tab,
        httpx.Client(base_url=minimal_url, timeout=30) as mini,
    ):
        for k in range(n):
            exp.post(
                f"/api/sessions/{ts.session_id}/open-rating",
                json={"episode_id": ts.episode_id, "item": f"solo-{k}"},
            ).raise_for_status()
            body = {"value": 1 + k % 5, "client_request_id": uuid.uuid4().hex,
                    "episode_id": ts.episode_id}  # fmt: skip
            url = f"/api/tablet/{ts.token}/ratings"
            timed("rating submit", server_pid, partial(tab.post, url, json=body), 201)
            # The poll after an answer: the changeable answer's path.
            url = f"/api/tablet/{ts.token}/state"
            timed("tablet state", server_pid, partial(tab.get, url), 200)
            body = {**body, "client_request_id": uuid.uuid4().hex}
            timed("minimal submit", minimal_pid, partial(mini.post, "/ratings", json=body), 201)
    return {
        route: {"latency_ms": _stats(lat[route]), "server_cpu_ms": _stats(cpu[route])}
        for route in cpu
    }


def _cpus(spec: str | None, default: set[int]) -> set[int]:
    if not spec:
        return default
    out: set[int] = set()
    for part in spec.split(","):
        lo, _, hi = part.partition("-")
        out |= set(range(int(lo), int(hi or lo) + 1))
    return out


def phase_seconds(n: int, min_ratings: int, min_seconds: float, max_seconds: float) -> float:
    """Long enough for ``min_ratings`` ratings at the honest pace (mean 7.5 s per tablet), with
    a margin for the draws (the first rating comes up to 11 s in, the gaps vary)."""
    mean = sum(PACE_S) / 2
    need = (min_ratings + 5) * mean / n + PACE_S[1]
    return min(max_seconds, max(min_seconds, need))


def _check_stored(db: Any, acked: list[list[Any]]) -> int:
    """How many acknowledged ratings are not stored exactly once with their value."""
    from sqlalchemy import select

    from app.storage.models import Rating

    crids = [a[0] for a in acked]
    stored: dict[str, list[tuple[int, int | None, int]]] = {}
    with db.read() as s:
        for i in range(0, len(crids), 500):
            rows = s.execute(
                select(Rating.client_request_id, Rating.session_id, Rating.episode_id, Rating.value)
                .where(Rating.client_request_id.in_(crids[i : i + 500]))
            ).all()  # fmt: skip
            for crid, sid, eid, v in rows:
                stored.setdefault(crid, []).append((sid, eid, v))
    return sum(stored.get(c) != [(sid, eid, v)] for c, sid, eid, v in acked)


def _rows(phases: list[dict[str, Any]], solo_figures: dict[str, Any]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    mini = solo_figures["minimal submit"]
    for route, label in (("rating submit", "rating submit"), ("tablet state", "tablet poll")):
        for what, key in (("server CPU", "server_cpu_ms"), ("latency", "latency_ms")):
            value, floor = solo_figures[route][key].get("p50"), mini[key].get("p50")
            rows.append({
                "figure": f"{label} alone: {what} p50",
                "value": value,
                "unit": "ms",
                "baseline": floor,
                "baseline_label": f"minimal insert alone: {what} p50",
                "ratio": round(value / floor, 2) if value is not None and floor else None,
                "target": "",
                "met": None,
            })  # fmt: skip
    for ph in phases:
        n, sub, base = ph["tablets"], ph["rating_submit_ms"], ph["minimal_submit_ms"]
        for q in ("p99", "p50"):
            value, floor = sub.get(q), base.get(q)
            ratio = round(value / floor, 2) if value is not None and floor else None
            row: dict[str, Any] = {
                "figure": f"rating submit {q}, {n} tablets",
                "value": value,
                "unit": "ms",
                "baseline": floor,
                "baseline_label": f"minimal FastAPI + SQLite insert {q}, same run",
                "ratio": ratio,
                "target": "",
                "met": None,
            }
            if q == "p99":
                row["target"] = f"≤ {TARGET_RATIO:g}× minimal and ≤ {TARGET_MS:g} ms" + (
                    "" if n == TARGET_N else f" (the issue's target is at {TARGET_N})"
                )
                row["met"] = (
                    value is not None
                    and ratio is not None
                    and value <= TARGET_MS
                    and ratio <= TARGET_RATIO
                )
            rows.append(row)
    return rows


def run(args: argparse.Namespace) -> dict[str, Any]:
    from app.domain.tasks.fistbump import FISTBUMP
    from app.storage.db import Database
    from tests.harness.crash_loop import (
        DEFAULT_DATA,
        LOCKED,
        ExperimenterBot,
        Gate,
        Ledger,
        Stack,
        TabletBot,
        Traffic,
        free_port,
        integrity,
        login,
        pause,
        prepare_database,
    )
    from tests.harness.load import _setup_tablets, step_jitter

    counts = sorted({int(x) for x in args.tablets.split(",")})
    all_cpus = set(os.sched_getaffinity(0))
    gen_default = {max(all_cpus)} if len(all_cpus) > 1 else set(all_cpus)
    gen_cpus = _cpus(args.gen_cpus, gen_default)
    server_cpus = _cpus(args.server_cpus, (all_cpus - gen_cpus) or set(all_cpus))
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="bench-ratings-"))
    workdir.mkdir(parents=True, exist_ok=True)
    url = f"sqlite:///{workdir / 'app.db'}"
    minimal_url = f"sqlite:///{workdir / 'minimal.db'}"
    print(f"workdir {workdir}; servers on cpus {sorted(server_cpus)}, generator on "
          f"{sorted(gen_cpus)}", flush=True)  # fmt: skip
    if args.template:
        shutil.copy(args.template, workdir / "app.db")
        prepare_database(url, workdir, None, migrate=True, import_data=False)
    else:
        prepare_database(url, workdir, args.data or DEFAULT_DATA)

    # Children inherit the affinity of the thread that starts them: servers first, on their
    # cores, then this process (the bots, the generator) moves to the generator's.
    os.sched_setaffinity(0, server_cpus)
    stack = Stack(url, workdir)
    minimal_port = free_port()
    minimal_log = (workdir / "minimal.log").open("w")
    stack.start()
    minimal = subprocess.Popen(
        [sys.executable, __file__, "--minimal-server", str(minimal_port), "--database",
         minimal_url], cwd=ROOT, stdout=minimal_log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    os.sched_setaffinity(0, gen_cpus)
    minimal_base = f"http://127.0.0.1:{minimal_port}"
    db = Database(url)
    gate = Gate()
    phases: list[dict[str, Any]] = []
    problems: list[str] = []
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                httpx.post(minimal_base + "/ratings", json={}, timeout=1)
                break
            except httpx.TransportError:
                if time.monotonic() > deadline or minimal.poll() is not None:
                    raise RuntimeError(
                        f"minimal server did not start; see {minimal_log.name}"
                    ) from None
                time.sleep(0.05)
        affinity = {
            "server": sorted(os.sched_getaffinity(stack.server.pid or 0)),
            "controller": sorted(os.sched_getaffinity(stack.controller.pid or 0)),
            "minimal": sorted(os.sched_getaffinity(minimal.pid)),
        }
        exp = login(stack.base_url)
        t = time.monotonic()
        tablet_study, sessions = _setup_tablets(
            exp, stack.controller_url, max(counts), 2, FISTBUMP.step_period
        )
        print(f"set-up: {len(sessions)} sessions at a rating in {time.monotonic() - t:.1f} s",
              flush=True)  # fmt: skip
        solo_figures = solo(
            stack.base_url, minimal_base, stack.server.pid or 0, minimal.pid, exp, sessions[0],
            args.solo,
        )  # fmt: skip
        for route, v in solo_figures.items():
            print(f"solo {route}: latency p50 {v['latency_ms'].get('p50')} ms, server CPU p50 "
                  f"{v['server_cpu_ms'].get('p50')} ms", flush=True)  # fmt: skip
        chain_ledger, chain_traffic = Ledger(), Traffic()
        chain_tablet = TabletBot(stack.base_url, chain_ledger, chain_traffic, gate, args.seed)
        chain = ExperimenterBot(
            stack.base_url, chain_ledger, chain_traffic, gate, chain_tablet,
            {"master_seed": 5, "steps": FISTBUMP.steps, "step_period": FISTBUMP.step_period},
            study_name="bench: recording chain",
        )  # fmt: skip
        chain.poll_s = chain_tablet.poll_s = CHAIN_POLL_S
        chain_tablet.start()
        chain.start()
        gate.run.set()
        while not chain.started:
            time.sleep(0.05)
        for phase, n in enumerate(counts):
            seconds = phase_seconds(n, args.min_ratings, args.min_seconds, args.max_seconds)
            plan = {
                "phase": phase,
                "seed": args.seed * 1000 + phase,
                "seconds": seconds,
                "base_url": stack.base_url,
                "minimal_url": minimal_base,
                "cookies": dict(exp.cookies),
                "csrf": exp.headers["X-CSRF-Token"],
                "tablets": [
                    {"session_id": s.session_id, "token": s.token, "episode_id": s.episode_id}
                    for s in sessions[:n]
                ],
                "dashboards": [sessions[i % n].session_id for i in range(args.dashboards)],
            }
            plan_path, out_path = workdir / f"plan-{n}.json", workdir / f"gen-{n}.json"
            plan_path.write_text(json.dumps(plan))
            print(f"{n} tablets: {seconds:.0f} s …", flush=True)
            started_before = len(chain.started)
            spy = None
            if args.py_spy:
                # Sampled without pausing the server, from the generator's cores.
                args.py_spy.mkdir(parents=True, exist_ok=True)
                spy = subprocess.Popen(
                    [str(Path(sys.executable).with_name("py-spy")), "record", "--pid", str(stack.server.pid), "--nonblocking",
                     "--idle", "--threads", "--format", "raw", "--duration", str(int(seconds)),
                     "-o", str(args.py_spy / f"server-{n}.txt")],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                )  # fmt: skip
            pids = {"server": stack.server.pid, "controller": stack.controller.pid,
                    "minimal": minimal.pid}  # fmt: skip
            cpu0 = {k: _cpu_s(p) for k, p in pids.items() if p}
            load0 = os.getloadavg()[0]
            load_start = time.monotonic()
            gen = subprocess.run(
                [sys.executable, __file__, "--generate", str(plan_path), "--out", str(out_path)],
                cwd=ROOT,
            )  # fmt: skip
            load_end = time.monotonic()
            # Over the whole phase: how busy the server cores were with these processes, and
            # the machine's load beside them (other work on the same cores colours the figures).
            cpu_busy = {
                k: round((_cpu_s(p) - cpu0[k]) / (load_end - load_start), 3)
                for k, p in pids.items()
                if p and k in cpu0
            }
            load1 = os.getloadavg()[0]
            if spy is not None:
                spy.wait(timeout=60)
            if gen.returncode != 0:
                raise RuntimeError(f"the load generator failed ({gen.returncode})")
            out = json.loads(out_path.read_text())
            ms = out["ms"]
            loaded_eps = [e for e, st in chain.started[started_before:] if st < load_end]
            recorded = len(loaded_eps) * FISTBUMP.steps * FISTBUMP.step_period
            ph = {
                "tablets": n,
                "seconds": out["seconds"],
                "rating_submit_ms": _stats(ms.get("rating submit", [])),
                "minimal_submit_ms": _stats(ms.get("minimal submit", [])),
                "send_lag_ms": _stats(ms.get("send lag", [])),
                "open_rating_ms": _stats(ms.get("open rating", [])),
                "tablet_state_ms": _stats(ms.get("tablet state", [])),
                "dashboard_session_ms": _stats(ms.get("dashboard session", [])),
                "dashboard_tablet_ms": _stats(ms.get("dashboard tablet", [])),
                "cpu_cores_busy": cpu_busy,
                "loadavg_1min": [round(load0, 2), round(load1, 2)],
                "stale_connection_retries": {
                    k: len(v) for k, v in ms.items() if k.endswith(" retried")
                },
                "failures": out["failures"],
                "failure_examples": out["failure_examples"],
                "ratings_acknowledged": len(out["acked"]),
                "ratings_lost": _check_stored(db, out["acked"]),
                "chain_episodes": len(loaded_eps),
                "recording_duty_cycle": round(min(1.0, recorded / (load_end - load_start)), 2),
                "jitter": step_jitter(db, loaded_eps, FISTBUMP.step_period),
            }
            phases.append(ph)
            sub, mini = ph["rating_submit_ms"], ph["minimal_submit_ms"]
            print(
                f"  rating submit n={sub['n']} p50 {sub.get('p50')} p99 {sub.get('p99')} ms; "
                f"minimal n={mini['n']} p50 {mini.get('p50')} p99 {mini.get('p99')} ms; "
                f"state p50/p99 {ph['tablet_state_ms'].get('p50')}/"
                f"{ph['tablet_state_ms'].get('p99')} ms; failures {ph['failures']}; lost "
                f"{ph['ratings_lost']}; recording duty {ph['recording_duty_cycle']:.0%}; cores "
                f"busy {cpu_busy}; load average {ph['loadavg_1min']}",
                flush=True,
            )
            if ph["failures"]:
                problems.append(f"{n} tablets: failures {ph['failures']}: "
                                f"{ph['failure_examples'][:3]}")  # fmt: skip
            if ph["ratings_lost"]:
                problems.append(f"{n} tablets: {ph['ratings_lost']} acknowledged ratings lost")
        if not pause(gate, [chain, chain_tablet], 30):
            problems.append("the recording chain did not settle")
        problems += chain.anomalies
        locked = stack.log_count(LOCKED)
        tracebacks = stack.log_count("Traceback")
        if any(locked.values()):
            problems.append(f"'{LOCKED}' in logs: {locked}")
        if any(tracebacks.values()):
            problems.append(f"tracebacks in logs: {tracebacks}")
        chk = integrity(url)
        if chk != "ok":
            problems.append(f"integrity: {chk}")
    finally:
        gate.stop.set()
        gate.run.clear()
        minimal.terminate()
        minimal.wait(timeout=10)
        minimal_log.close()
        stack.stop()
        db.dispose()
    return {
        "benchmark": "ratings at lab load (issue #17 item 3)",
        "backend": "sqlite",
        "cpus": {"server": sorted(server_cpus), "generator": sorted(gen_cpus), **affinity},
        "pace_s": list(PACE_S),
        "tablet_poll_s": TABLET_POLL_S,
        "dashboard_poll_s": DASHBOARD_POLL_S,
        "dashboards": args.dashboards,
        "solo": solo_figures,
        "phases": phases,
        "rows": _rows(phases, solo_figures),
        "problems": problems,
        "workdir": str(workdir),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tablets", default="1,4,16,64", help="comma-separated tablet counts")
    ap.add_argument("--min-ratings", type=int, default=50, help="ratings per phase at least")
    ap.add_argument("--min-seconds", type=float, default=60.0)
    ap.add_argument("--max-seconds", type=float, default=480.0)
    ap.add_argument("--dashboards", type=int, default=2)
    ap.add_argument("--solo", type=int, default=100, help="requests one at a time, per route")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--server-cpus", help="e.g. 0 or 0-2 (default: all but the last)")
    ap.add_argument("--gen-cpus", help="e.g. 3 (default: the last)")
    ap.add_argument("--data", type=Path, help="published data set folder")
    ap.add_argument("--template", type=Path, help="an already imported SQLite file to copy")
    ap.add_argument("--workdir", type=Path)
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--py-spy", type=Path, help="record the server's stacks per phase here")
    # Internal: the generator and the minimal server are this file run again.
    ap.add_argument("--generate", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--minimal-server", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--database", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.generate:
        generate(args.generate, args.out)
        return 0
    if args.minimal_server:
        serve_minimal(args.database, args.minimal_server)
        return 0
    result = run(args)
    print()
    print(f"{'figure':<36} {'value':>9} {'minimal':>9} {'ratio':>7}  target")
    for r in result["rows"]:
        met = "" if r["met"] is None else ("  met" if r["met"] else "  NOT met")
        ratio = f"{r['ratio']:.2f}" if r["ratio"] is not None else "-"
        print(f"{r['figure']:<36} {r['value']!s:>9} {r['baseline']!s:>9} {ratio:>7}  "
              f"{r['target']}{met}")  # fmt: skip
    for p in result["problems"]:
        print(f"problem: {p}")
    if args.json:
        args.json.write_text(json.dumps(result, indent=2))
    return 0 if not result["problems"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
