"""Crash loop: ``kill -9`` the web server or the controller mid-session, restart it, and check
that nothing acknowledged was lost, nothing was doubled, and the session resumes where it was.

``python scripts/crash_loop.py --rounds 20 [--db sqlite|postgres] [--seed N] [--json OUT]``

What runs: the real processes, ``python -m app serve`` and ``python -m app controller --robot sim
--pose replay``, on one database (a fresh SQLite file, or a fresh database on a PostgreSQL server:
``APP_TEST_POSTGRES_URL`` or one started here as ``tests/conftest.py`` does), prepared with the
real commands (``migrate``, ``import-published`` for the replayed poses, ``create-user``). Two bots
drive an RBF-interpretation session over HTTP, as the experimenter's browser and the participant's
tablet would:

* the experimenter bot derives what to do from ``GET /api/sessions/{id}`` alone (consent, record
  when the controller is idle, open the rating, start the next participant when a session is
  done), so it resumes after a crash exactly as a reloaded browser page does;
* the tablet bot polls its token's state, answers each open rating once, and retries an
  unanswered submit with the same ``client_request_id`` until the server answers, as the tablet
  page does. It keeps a ledger of every rating the server acknowledged (200/201).

Each round lets the bots run for a random time (uniform in ``[--kill-min, --kill-max]`` seconds,
from ``--seed``), kills the server or the controller with SIGKILL (``--target alternate`` by
default, so both are killed equally often; ``random`` draws it from the seed), leaves it dead for
``--down`` seconds (the bots meet refused connections and 502s meanwhile), restarts it, pauses the
bots once the restarted process answers, waits for the controller to be idle, and checks the
points below. Some kills are aimed rather than random, so that the two cases that matter most
are met in every run, not only when a random moment happens to fall on them: every
``--aim-submit-every``-th server kill lands while a rating submit is in flight (a random instant
within one median submit time after it was sent, so some kills fall before the commit and some
after it, when the answer is lost and only the retry's 200 tells the tablet), and every
``--aim-recording-every``-th controller kill lands mid-episode (at a step drawn from
1..steps-1). The checks:

* ratings: each acknowledged ``client_request_id`` is in the database exactly once with the
  acknowledged value and episode, and no episode has two ratings (a doubled submit);
* episodes: every episode of the harness's studies, and every episode id a bot was told, is
  either complete (``--steps`` steps, content hash set) or marked incomplete; its stored steps are
  ``t = 0..n-1`` with no gap and no duplicate, and ``n_steps`` says ``n``;
* the session resumes: the step the server reports is the one this script derives on its own
  from the stored facts (first unfinished trial in plan order: "rating" of its latest usable
  episode, else "record"/"instructions"), and the number of finished trials never goes back;
* SQLite: ``PRAGMA integrity_check`` answers ``ok``;
* the server never answered 5xx other than 502 (the controller is unreachable, which is the
  documented answer while it is down), and neither log holds "database is locked".

After the last round the bots walk until one more trial is finished, then ``python -m app verify``
checks the audit chain and every episode's content hash. A table row is printed per round, then a
summary; ``--json OUT`` writes them. The exit status is 0 only if every check held.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import re
import secrets
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx

from app.domain.tasks.fistbump import FISTBUMP
from tests.harness.logs import log_file

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DATA = ROOT.parent / "shared" / "datasets" / "process-oriented-framework" / "data"
PG_BIN = Path("/usr/lib/postgresql/15/bin")
USERNAME = "crash-bot"
PASSWORD = "crash loop password"
LOCKED = "database is locked"
SUBMIT_ROUTE = "POST /api/tablet/{token}/ratings"


# ---------------------------------------------------------------------------------------------
# Processes


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def app_env(database_url: str, data_dir: Path, controller_url: str, secret: str) -> dict[str, str]:
    """The environment every ``python -m app`` process of one harness run gets."""
    return {
        **os.environ,
        "APP_DATABASE_URL": database_url,
        "APP_CONTROLLER_URL": controller_url,
        "APP_ENV": "test",
        "APP_DATA_DIR": str(data_dir),
        # Fixed for the run, so login cookies stay valid across server restarts.
        "APP_SECRET_KEY": secret,
        "PYTHONUNBUFFERED": "1",
    }


def run_cli(args: list[str], env: dict[str, str], stdin: str | None = None) -> str:
    r = subprocess.run(
        [sys.executable, "-m", "app", *args],
        cwd=ROOT,
        env=env,
        input=stdin,
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        raise RuntimeError(f"python -m app {' '.join(args)} failed: {r.stderr or r.stdout}")
    return r.stdout


class AppProcess:
    """One long-running ``python -m app`` process, logging to a file kept across restarts."""

    def __init__(
        self, name: str, args: list[str], env: dict[str, str], log: Path, ready_url: str
    ) -> None:
        self.name, self.args, self.env, self.log, self.ready_url = name, args, env, log, ready_url
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def start(self, timeout_s: float = 60.0) -> float:
        """Start it and wait until it answers; returns the seconds that took."""
        self.starts += 1
        t0 = time.monotonic()
        with self.log.open("a") as f:
            f.write(f"\n=== harness: start #{self.starts} of {self.name} ===\n")
            f.flush()
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "app", *self.args],
                cwd=ROOT,
                env=self.env,
                stdout=f,
                stderr=subprocess.STDOUT,
            )
        while True:
            try:
                if httpx.get(self.ready_url, timeout=1).status_code < 500:
                    return time.monotonic() - t0
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None or time.monotonic() - t0 > timeout_s:
                self.kill9()
                raise RuntimeError(f"{self.name} did not start; see {self.log}")
            time.sleep(0.05)

    def kill9(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.kill9()


class Stack:
    """The web server and the controller on one database, on free loopback ports. Their logs:
    ``var/test-logs/<test>-server.log`` and ``-controller.log`` under pytest (kept by CI,
    tests/harness/logs.py), else ``workdir/server.log`` and ``workdir/controller.log``."""

    def __init__(self, database_url: str, workdir: Path) -> None:
        self.database_url = database_url
        self.workdir = workdir
        self.server_port, self.controller_port = free_port(), free_port()
        self.base_url = f"http://127.0.0.1:{self.server_port}"
        self.controller_url = f"http://127.0.0.1:{self.controller_port}"
        self.env = app_env(
            database_url, workdir / "var", self.controller_url, secrets.token_hex(16)
        )
        self.server = AppProcess(
            "server",
            ["serve", "--port", str(self.server_port)],
            self.env,
            log_file("server", workdir / "server.log"),
            self.base_url + "/login",
        )
        self.controller = AppProcess(
            "controller",
            [
                "controller",
                "--port",
                str(self.controller_port),
                "--robot",
                "sim",
                "--pose",
                "replay",
            ],
            self.env,
            log_file("controller", workdir / "controller.log"),
            self.controller_url + "/state",
        )

    def start(self) -> None:
        self.controller.start()
        self.server.start()

    def stop(self) -> None:
        self.server.stop()
        self.controller.stop()

    def log_count(self, needle: str) -> dict[str, int]:
        out = {}
        for p in (self.server, self.controller):
            text = p.log.read_text(errors="replace") if p.log.exists() else ""
            out[p.name] = text.count(needle)
        return out


def prepare_database(
    database_url: str,
    workdir: Path,
    published_dir: Path | None,
    migrate: bool = True,
    import_data: bool = True,
) -> None:
    """Migrate, import the published data (the replayed poses come from it), add the bot user.

    A copy of an already imported database needs only the user (``migrate=import_data=False``).
    """
    env = app_env(database_url, workdir / "var", "http://127.0.0.1:9", "prepare")
    if migrate:
        run_cli(["migrate"], env)
    if import_data:
        if published_dir is None or not published_dir.is_dir():
            raise RuntimeError(f"published data set not found at {published_dir}")
        run_cli(["import-published", str(published_dir)], env)
    run_cli(["create-user", USERNAME, "--role", "experimenter", "--password-stdin"], env, PASSWORD)


@contextlib.contextmanager
def postgres_server() -> Iterator[str]:
    """URL prefix of a PostgreSQL server: APP_TEST_POSTGRES_URL, or one started here."""
    url = os.environ.get("APP_TEST_POSTGRES_URL")
    if url:
        yield url.rstrip("/")
        return
    if not (PG_BIN / "initdb").exists():
        raise RuntimeError(
            f"PostgreSQL 15 not installed at {PG_BIN} (or set APP_TEST_POSTGRES_URL)"
        )
    d = Path(tempfile.mkdtemp(prefix="pg-crash-"))
    port = free_port()
    as_pg = ["su", "postgres", "-c"] if os.geteuid() == 0 else ["bash", "-c"]
    if os.geteuid() == 0:
        shutil.chown(d, "postgres", "postgres")
    init = f"{PG_BIN}/initdb -D {d}/data -U postgres --auth=trust -E UTF8 --locale=C.UTF-8"
    subprocess.run([*as_pg, init], check=True, capture_output=True)
    opts = f"-c listen_addresses=127.0.0.1 -p {port} -k {d}"
    subprocess.run(
        [*as_pg, f"{PG_BIN}/pg_ctl -D {d}/data -l {d}/log -w -o '{opts}' start"],
        check=True,
        capture_output=True,
    )
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:{port}"
    finally:
        subprocess.run(
            [*as_pg, f"{PG_BIN}/pg_ctl -D {d}/data -m fast -w stop"], capture_output=True
        )
        shutil.rmtree(d, ignore_errors=True)


def new_postgres_database(server: str) -> str:
    import psycopg

    name = "crash_" + secrets.token_hex(6)
    dsn = server.replace("postgresql+psycopg://", "postgresql://") + "/postgres"
    with psycopg.connect(dsn, autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}")
    return f"{server}/{name}"


def sqlite_path(database_url: str) -> Path | None:
    from sqlalchemy.engine import make_url

    u = make_url(database_url)
    return Path(u.database) if u.get_backend_name() == "sqlite" and u.database else None


# ---------------------------------------------------------------------------------------------
# HTTP


class Traffic:
    """Status codes and transport errors per route, from every bot (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.codes: Counter[tuple[str, int]] = Counter()
        self.transport: Counter[str] = Counter()
        self.latency: dict[str, list[float]] = {}

    @staticmethod
    def route(method: str, url: str) -> str:
        path = re.sub(r"^https?://[^/]+", "", url).split("?")[0]
        path = re.sub(r"/api/tablet/[^/]+", "/api/tablet/{token}", path)
        return f"{method} " + re.sub(r"/\d+", "/{id}", path)

    def call(self, client: httpx.Client, method: str, url: str, **kw: Any) -> httpx.Response | None:
        route = self.route(method, url)
        t0 = time.perf_counter()
        try:
            r = client.request(method, url, **kw)
        except httpx.TransportError:
            with self._lock:
                self.transport[route] += 1
            return None
        ms = (time.perf_counter() - t0) * 1e3
        with self._lock:
            self.codes[(route, r.status_code)] += 1
            self.latency.setdefault(route, []).append(ms)
        return r

    def median_ms(self, route: str, default: float) -> float:
        with self._lock:
            v = sorted(self.latency.get(route, []))
        return v[len(v) // 2] if v else default

    def server_errors(self) -> dict[str, int]:
        """5xx answers other than 502 (502: the server could not reach the controller)."""
        with self._lock:
            return {
                f"{route} {code}": n
                for (route, code), n in self.codes.items()
                if code >= 500 and code != 502
            }

    def count(self, code: int) -> int:
        with self._lock:
            return sum(n for (_, c), n in self.codes.items() if c == code)


def login(base_url: str, username: str = USERNAME, password: str = PASSWORD) -> httpx.Client:
    """An httpx client logged in through the real login form (cookie + CSRF header)."""
    c = httpx.Client(base_url=base_url, timeout=10)
    page = c.get("/login")
    token = re.search(r'name="login_csrf" value="([^"]+)"', page.text)
    if token is None:
        raise RuntimeError("login page without login_csrf field")
    r = c.post(
        "/login",
        data={
            "username": username,
            "password": password,
            "login_csrf": token.group(1),
            "next": "/",
        },
    )
    if r.status_code not in (200, 303) or "csrf_token" not in c.cookies:
        raise RuntimeError(f"login failed: {r.status_code} {r.text[:200]}")
    c.headers["X-CSRF-Token"] = c.cookies["csrf_token"]
    return c


# ---------------------------------------------------------------------------------------------
# The ledger and the bots


@dataclass
class Acked:
    client_request_id: str
    session_id: int
    episode_id: int
    value: int
    status: int  # 201 new, 200 repeat
    attempts: int


@dataclass
class Pending:
    client_request_id: str
    session_id: int
    episode_id: int
    value: int
    token: str
    attempts: int = 0


class Ledger:
    """What the server acknowledged and what the bots were told (thread-safe)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.acked: dict[str, Acked] = {}
        self.pending: dict[str, Pending] = {}
        self.refused: list[dict[str, Any]] = []  # submits answered 4xx (none expected)
        self.episodes_told: set[int] = set()
        self.by_episode: dict[int, str] = {}  # episode id -> the client_request_id used for it
        self.sessions: list[int] = []
        self.studies: list[int] = []

    def told(self, episode_id: int) -> None:
        with self.lock:
            self.episodes_told.add(int(episode_id))


class Gate:
    """Lets the bots act (run) or holds them at their next step (pause)."""

    def __init__(self) -> None:
        self.run = threading.Event()
        self.stop = threading.Event()


class TabletBot(threading.Thread):
    """The participant's tablet: one answer per open rating, retried until acknowledged."""

    def __init__(
        self, base_url: str, ledger: Ledger, traffic: Traffic, gate: Gate, seed: int
    ) -> None:
        super().__init__(name="tablet-bot", daemon=True)
        self.client = httpx.Client(base_url=base_url, timeout=5)
        self.ledger, self.traffic, self.gate = ledger, traffic, gate
        self.rng = random.Random(seed)
        self.token: str | None = None
        self.session_id: int | None = None
        self.idle = threading.Event()
        self.in_flight: str | None = None
        self.submitting = threading.Event()  # set as each submit is sent (for aimed kills)
        self.sent_at = 0.0  # time.perf_counter() of that moment
        self.poll_s = 0.05

    def pair(self, session_id: int, token: str) -> None:
        self.session_id, self.token = session_id, token

    def _submit(self, p: Pending) -> None:
        p.attempts += 1
        body = {
            "value": p.value,
            "client_request_id": p.client_request_id,
            "episode_id": p.episode_id,
        }
        self.in_flight = f"rating submit for episode {p.episode_id} (try {p.attempts})"
        self.sent_at = time.perf_counter()
        self.submitting.set()
        r = self.traffic.call(self.client, "POST", f"/api/tablet/{p.token}/ratings", json=body)
        self.in_flight = None
        if r is None or r.status_code >= 500:
            return  # no answer: the tablet retries the same request id
        with self.ledger.lock:
            self.ledger.pending.pop(p.client_request_id, None)
            if r.status_code in (200, 201):
                self.ledger.acked[p.client_request_id] = Acked(
                    p.client_request_id, p.session_id, p.episode_id, p.value, r.status_code,
                    p.attempts,
                )  # fmt: skip
            else:
                self.ledger.refused.append(
                    {**asdict(p), "status": r.status_code, "body": r.text[:300]}
                )

    def run(self) -> None:
        while not self.gate.stop.is_set():
            with self.ledger.lock:
                pending = list(self.ledger.pending.values())
            if not self.gate.run.is_set() and not pending:
                self.idle.set()
                time.sleep(self.poll_s)
                continue
            self.idle.clear()
            for p in pending:
                self._submit(p)
            if self.token is None or not self.gate.run.is_set():
                time.sleep(self.poll_s)
                continue
            token, sid = self.token, self.session_id
            r = self.traffic.call(self.client, "GET", f"/api/tablet/{token}/state")
            if r is not None and r.status_code == 200 and r.json().get("open"):
                eid = int(r.json()["episode_id"])
                self.ledger.told(eid)
                with self.ledger.lock:
                    known = eid in self.ledger.by_episode
                    if not known:
                        crid = uuid.uuid4().hex
                        p = Pending(crid, sid, eid, self.rng.randint(1, 5), token)
                        self.ledger.pending[crid] = p
                        self.ledger.by_episode[eid] = crid
                if not known:
                    self._submit(p)
            time.sleep(self.poll_s)


class ExperimenterBot(threading.Thread):
    """The experimenter's browser: each action derived from the session view alone."""

    def __init__(
        self,
        base_url: str,
        ledger: Ledger,
        traffic: Traffic,
        gate: Gate,
        tablet: TabletBot,
        study_config: dict[str, Any],
        study_name: str = "crash loop",
    ) -> None:
        super().__init__(name="experimenter-bot", daemon=True)
        self.base_url = base_url
        self.client: httpx.Client | None = None
        self.ledger, self.traffic, self.gate, self.tablet = ledger, traffic, gate, tablet
        self.study_config = study_config
        self.study_name = study_name
        self.study_id: int | None = None
        self.session_id: int | None = None
        self.idle = threading.Event()
        self.activity = "starting"
        self.recording: int | None = None
        self.anomalies: list[str] = []
        self.poll_s = 0.05
        self.started: list[tuple[int, float]] = []  # (episode id, time.monotonic() at start)

    # Each helper returns None when the server did not answer; the loop then tries again.
    def _call(self, method: str, url: str, **kw: Any) -> httpx.Response | None:
        if self.client is None:
            try:
                self.client = login(self.base_url)
            except (httpx.TransportError, RuntimeError):
                return None
        return self.traffic.call(self.client, method, url, **kw)

    def _new_session(self) -> bool:
        if self.study_id is None:
            r = self._call(
                "POST",
                "/api/studies",
                json={
                    "name": self.study_name,
                    "kind": "rbf_interpretation",
                    "config": self.study_config,
                },
            )
            if r is not None and r.status_code == 422 and "already exists" in r.text:
                # Created before a crash cut the answer off: names are unique, so find it.
                listed = self._call("GET", "/api/studies")
                if listed is None or listed.status_code != 200:
                    return False
                found = [st["id"] for st in listed.json() if st["name"] == self.study_name]
                if not found:
                    return False
                self.study_id = found[0]
            elif r is None or r.status_code != 201:
                return False
            else:
                self.study_id = r.json()["id"]
            with self.ledger.lock:
                self.ledger.studies.append(self.study_id)
        r = self._call("POST", f"/api/studies/{self.study_id}/participants", json={})
        if r is None or r.status_code != 201:
            return False
        sid = r.json()["session_id"]
        with self.ledger.lock:
            self.ledger.sessions.append(sid)
        self.session_id = sid
        return True

    def _pair(self) -> bool:
        r = self._call("POST", f"/api/sessions/{self.session_id}/tablet")
        if r is None or r.status_code != 201:
            return False
        self.tablet.pair(self.session_id, r.json()["token"])
        return True

    def step_once(self) -> None:
        if self.session_id is None:
            if self._new_session():
                self._pair()
            return
        if self.tablet.session_id != self.session_id:
            self._pair()
            return
        sid = self.session_id
        r = self._call("GET", f"/api/sessions/{sid}")
        if r is None or r.status_code != 200:
            self.activity = "waiting for the server"
            return
        v = r.json()
        step = v["step"]
        kind = step["kind"]
        if kind == "consent":
            self.activity = "consent"
            self._call(
                "POST",
                f"/api/sessions/{sid}/actions",
                json={"kind": "consent", "consent_version": "v1"},
            )
        elif kind in ("instructions", "record"):
            c = self._call("GET", "/api/controller/state")
            if c is None or c.status_code != 200:
                self.activity = "waiting for the controller"
                return
            if c.json().get("running"):
                self.activity = f"recording episode {c.json().get('episode_id')}"
                return
            t = step["trial"]
            self.activity = f"record trial {t['section_position']}.{t['trial_position']}"
            rr = self._call("POST", f"/api/sessions/{sid}/record")
            if rr is not None and rr.status_code == 200:
                self.ledger.told(rr.json()["episode_id"])
                self.recording = rr.json()["episode_id"]
                self.started.append((rr.json()["episode_id"], time.monotonic()))
        elif kind == "rating":
            eid = step["episode_id"]
            self.ledger.told(eid)
            self.activity = f"rating of episode {eid} open"
            if (v.get("open_rating") or {}).get("episode_id") != eid:
                self._call("POST", f"/api/sessions/{sid}/open-rating", json={"episode_id": eid})
        elif kind == "break":
            self._call(
                "POST",
                f"/api/sessions/{sid}/actions",
                json={"kind": "continue_after_break", "section_position": step["section_position"]},
            )
        elif kind == "done":
            self.activity = "finishing the session"
            rr = self._call("POST", f"/api/sessions/{sid}/actions", json={"kind": "finish"})
            if rr is not None and rr.status_code == 200:
                self.session_id = None
        else:
            self.anomalies.append(f"session {sid} at unexpected step {step}")
            self.activity = f"stuck at {kind}"

    def run(self) -> None:
        while not self.gate.stop.is_set():
            if not self.gate.run.is_set():
                self.idle.set()
                time.sleep(self.poll_s)
                continue
            self.idle.clear()
            try:
                self.step_once()
            except (ValueError, KeyError) as e:  # a body that is not what the API documents
                self.anomalies.append(f"{type(e).__name__}: {e}")
            time.sleep(self.poll_s)


def pause(gate: Gate, bots: list[Any], timeout_s: float = 30.0) -> bool:
    gate.run.clear()
    deadline = time.monotonic() + timeout_s
    for b in bots:
        b.idle.clear()
    return all(b.idle.wait(max(0.0, deadline - time.monotonic())) for b in bots)


# ---------------------------------------------------------------------------------------------
# Checks


def expected_step(s: Any, session_id: int, plan: dict[str, Any]) -> dict[str, Any]:
    """The step a session is at, derived here from the stored rows and its plan (an oracle
    written from the documented flow, independent of app.domain.session_flow)."""
    from sqlalchemy import select

    from app.storage.models import Episode, Rating, Section, StudySession, Trial

    sess = s.get(StudySession, session_id)
    if sess.status == "ended_early":
        return {"kind": "ended"}
    if sess.status == "completed":
        return {"kind": "done"}
    if sess.consented_at is None:
        return {"kind": "consent"}
    rows = s.execute(
        select(Section.position, Trial.position, Trial.id, Trial.status)
        .join(Trial, Trial.section_id == Section.id)
        .where(Section.session_id == session_id)
    ).all()
    trials = {(sp, tp): (tid, status) for sp, tp, tid, status in rows}
    rated = set(
        s.scalars(
            select(Rating.episode_id).where(
                Rating.session_id == session_id, Rating.item == "performance"
            )
        )
    )
    breaks = set((sess.state or {}).get("breaks_taken", []))
    for section in plan["sections"]:
        for t in section["trials"]:
            key = (t["section_position"], t["trial_position"])
            tid, status = trials[key]
            if status == "skipped":
                continue
            eps = s.execute(
                select(Episode.id, Episode.excluded, Episode.incomplete)
                .where(Episode.trial_id == tid)
                .order_by(Episode.id)
            ).all()
            usable = [e.id for e in eps if not e.excluded and not e.incomplete]
            if usable and (not t["needs_rating"] or usable[-1] in rated):
                continue
            out: dict[str, Any] = {"trial": list(key)}
            if usable:
                out |= {"kind": "rating", "episode_id": usable[-1]}
            else:
                out["kind"] = "record" if eps else "instructions"
            if sess.status == "paused":
                out["kind"] = "paused"
            return out
        if section.get("break_after") and section["position"] not in breaks:
            return {"kind": "break", "section_position": section["position"]}
    return {"kind": "done"}


def reported_step(view: dict[str, Any]) -> dict[str, Any]:
    step = view["step"]
    out: dict[str, Any] = {"kind": step["kind"]}
    if step.get("trial"):
        out["trial"] = [step["trial"]["section_position"], step["trial"]["trial_position"]]
    if step["kind"] == "rating":
        out["episode_id"] = step["episode_id"]
    if step["kind"] == "break":
        out["section_position"] = step["section_position"]
    return out


@dataclass
class DbCheck:
    acked: int = 0
    lost: list[str] = field(default_factory=list)  # acknowledged, not stored as acknowledged
    doubled: list[int] = field(default_factory=list)  # episodes with more than one rating
    episodes: int = 0
    complete: int = 0
    incomplete: int = 0
    bad_episodes: list[str] = field(default_factory=list)
    missing_episodes: list[int] = field(default_factory=list)  # told about, not in the db
    integrity: str = "n/a"
    step_problems: list[str] = field(default_factory=list)
    done_trials: int = 0

    @property
    def ok(self) -> bool:
        return not (
            self.lost
            or self.doubled
            or self.bad_episodes
            or self.missing_episodes
            or self.step_problems
            or self.integrity not in ("ok", "n/a")
        )


def check_episodes(db: Any, episode_ids: list[int], steps: int) -> tuple[int, int, list[str]]:
    """(complete, incomplete, problems) of these episodes' stored steps."""
    from sqlalchemy import select

    from app.storage.models import Episode, Step

    complete = incomplete = 0
    problems = []
    with db.read() as s:
        for eid in episode_ids:
            ep = s.get(Episode, eid)
            ts = list(s.scalars(select(Step.t).where(Step.episode_id == eid).order_by(Step.t)))
            if len(set(ts)) != len(ts):
                problems.append(f"episode {eid}: duplicate t")
            if ts != list(range(len(ts))):
                problems.append(f"episode {eid}: steps not contiguous from t=0 ({ts[:3]}…)")
            if ep.n_steps != len(ts):
                problems.append(f"episode {eid}: n_steps {ep.n_steps} but {len(ts)} steps stored")
            if ep.incomplete:
                incomplete += 1
            else:
                complete += 1
                if len(ts) != steps or not ep.content_hash:
                    problems.append(
                        f"episode {eid}: complete with {len(ts)}/{steps} steps, "
                        f"hash {'set' if ep.content_hash else 'missing'}"
                    )
    return complete, incomplete, problems


def integrity_check(path: Path) -> str:
    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=30)
    try:
        rows = conn.execute("PRAGMA integrity_check").fetchall()
    finally:
        conn.close()
    return "; ".join(str(r[0]) for r in rows)


def pg_integrity(database_url: str) -> str:
    """``pg_amcheck`` over every table and B-tree index ("ok", or what it found); "n/a" when
    the binary is not installed here (an APP_TEST_POSTGRES_URL server elsewhere)."""
    from sqlalchemy.engine import make_url

    exe = shutil.which("pg_amcheck") or str(PG_BIN / "pg_amcheck")
    if not Path(exe).exists():
        return "n/a"
    u = make_url(database_url)
    cmd = [exe, "--install-missing", "-h", u.host or "127.0.0.1", "-p", str(u.port or 5432)]
    cmd += ["-U", u.username or "postgres", u.database]
    r = subprocess.run(
        cmd, capture_output=True, text=True, env={**os.environ, "PGPASSWORD": u.password or ""}
    )
    if r.returncode == 0:
        return "ok"  # stderr may hold NOTICEs (the extension exists already): not findings
    return ((r.stdout + r.stderr).strip().splitlines() or [f"pg_amcheck exit {r.returncode}"])[0]


def integrity(database_url: str) -> str:
    path = sqlite_path(database_url)
    return integrity_check(path) if path is not None else pg_integrity(database_url)


def check_database(
    db: Any, ledger: Ledger, session_views: dict[int, dict[str, Any]], steps: int
) -> DbCheck:
    from sqlalchemy import select

    from app.storage.models import Episode, Rating

    out = DbCheck()
    with ledger.lock:
        acked = list(ledger.acked.values())
        told = set(ledger.episodes_told)
        sessions, studies = list(ledger.sessions), list(ledger.studies)
    out.acked = len(acked)
    with db.read() as s:
        rows = s.execute(
            select(Rating.client_request_id, Rating.session_id, Rating.episode_id, Rating.value)
            .where(Rating.session_id.in_(sessions))
        ).all()  # fmt: skip
        by_crid: dict[str, list[tuple[int, int, int]]] = {}
        per_episode: Counter[int] = Counter()
        for crid, sid, eid, value in rows:
            by_crid.setdefault(crid, []).append((sid, eid, value))
            per_episode[eid] += 1
        for a in acked:
            got = by_crid.get(a.client_request_id, [])
            if got != [(a.session_id, a.episode_id, a.value)]:
                out.lost.append(f"{a.client_request_id} (episode {a.episode_id}): stored {got}")
        out.doubled = sorted(e for e, n in per_episode.items() if n > 1)
        eids = list(
            s.scalars(select(Episode.id).where(Episode.study_id.in_(studies)).order_by(Episode.id))
        )
        out.missing_episodes = sorted(told - set(eids))
        for sid in sessions:
            view = session_views.get(sid)
            if view is None:
                continue
            exp = expected_step(s, sid, view["plan"])
            got = reported_step(view)
            if got != exp:
                out.step_problems.append(f"session {sid}: server says {got}, facts say {exp}")
            out.done_trials += int(view["progress"]["done"])
    out.episodes = len(eids)
    out.complete, out.incomplete, out.bad_episodes = check_episodes(db, eids, steps)
    return out


# ---------------------------------------------------------------------------------------------
# The loop


@dataclass
class CrashConfig:
    rounds: int = 20
    seed: int = 0
    target: str = "alternate"  # alternate | random | server | controller
    kill_min_s: float = 0.3
    kill_max_s: float = 4.5
    # Every n-th server kill lands while a rating submit is in flight (0: never), so the lost-
    # answer case (stored, but the tablet never heard) is met for sure, not only by chance.
    aim_submit_every: int = 3
    # Likewise every n-th controller kill lands while an episode is being recorded, at a step
    # drawn uniformly from 1..steps-1, so a half-recorded episode is met in every run.
    aim_recording_every: int = 2
    down_s: float = 0.5
    settle_timeout_s: float = 30.0
    steps: int = FISTBUMP.steps
    step_period: float = FISTBUMP.step_period


@dataclass
class RoundResult:
    round: int
    target: str
    kill_at_s: float
    phase: str
    restart_s: float
    step: str
    acked: int
    lost: int
    doubled: int
    episodes: str
    bad_episodes: int
    integrity: str
    server_5xx: int
    locked: int
    ok: bool
    retried_acks: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)


def _phase(bot: ExperimenterBot, tablet: TabletBot, controller_url: str) -> str:
    """What was going on at the kill (read just before it)."""
    parts = [bot.activity]
    try:
        st = httpx.get(controller_url + "/state", timeout=0.3).json()
        if st.get("running"):
            parts.append(f"controller at step {st.get('step')} of episode {st.get('episode_id')}")
    except (httpx.HTTPError, ValueError):
        parts.append("controller not answering")
    if tablet.in_flight:
        parts.append(tablet.in_flight + " in flight")
    return "; ".join(parts)


def _wait_recording(controller_url: str, at_step: int, timeout_s: float) -> dict[str, Any]:
    """The controller's state once it is recording at or past ``at_step`` ({} on timeout)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            st = httpx.get(controller_url + "/state", timeout=1).json()
            if st.get("running") and st.get("status") == "running" and st.get("step", 0) >= at_step:
                return st
        except (httpx.HTTPError, ValueError):
            pass
        time.sleep(0.01)
    return {}


def _wait_controller_idle(controller_url: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if not httpx.get(controller_url + "/state", timeout=2).json().get("running"):
                return True
        except (httpx.HTTPError, ValueError):
            pass
        time.sleep(0.1)
    return False


def _views(client: httpx.Client, sessions: list[int]) -> dict[int, dict[str, Any]]:
    out = {}
    for sid in sessions:
        for attempt in range(3):
            try:
                r = client.get(f"/api/sessions/{sid}")
                break
            except httpx.TransportError:
                # A keep-alive connection to the killed server: the next try opens a new one.
                if attempt == 2:
                    raise
        if r.status_code == 200:
            out[sid] = r.json()
    return out


@dataclass
class CrashReport:
    backend: str
    config: dict[str, Any]
    rounds: list[RoundResult]
    summary: dict[str, Any]

    @property
    def ok(self) -> bool:
        return bool(self.summary["ok"])


def run_crash_loop(
    database_url: str,
    workdir: Path,
    config: CrashConfig,
    log: Callable[[str], None] = print,
) -> CrashReport:
    """Run the loop on a prepared database (``prepare_database``); see the module docstring."""
    from app.storage.db import Database

    workdir.mkdir(parents=True, exist_ok=True)
    rng = random.Random(config.seed)
    stack = Stack(database_url, workdir)
    db = Database(database_url)
    sqlite_file = sqlite_path(database_url)
    ledger, traffic, gate = Ledger(), Traffic(), Gate()
    study_config = {
        "master_seed": config.seed,
        "steps": config.steps,
        "step_period": config.step_period,
    }
    results: list[RoundResult] = []
    kills = Counter()
    t_start = time.monotonic()
    # A short GIL switch interval in this process, so that an aimed kill wakes within a
    # fraction of a millisecond of the submit it aims at (the default is 5 ms).
    switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0002)
    stack.start()
    tablet = TabletBot(stack.base_url, ledger, traffic, gate, config.seed + 1)
    bot = ExperimenterBot(stack.base_url, ledger, traffic, gate, tablet, study_config)
    checker = login(stack.base_url)
    prev_done = 0
    try:
        tablet.start()
        bot.start()
        log(
            f"{'round':>5} {'killed':<10} {'at s':>5} {'up s':>5}  {'step after restart':<26} "
            f"{'acked':>5} {'lost':>4} {'dbl':>3} {'episodes c/i':>12} {'bad':>3} "
            f"{'integrity':>9} {'5xx':>3} {'lock':>4}  ok  phase at kill"
        )
        for k in range(1, config.rounds + 1):
            if config.target == "alternate":
                target = "server" if k % 2 else "controller"
            elif config.target == "random":
                target = rng.choice(["server", "controller"])
            else:
                target = config.target
            kills[target] += 1
            delay = rng.uniform(config.kill_min_s, config.kill_max_s)
            proc = stack.server if target == "server" else stack.controller
            every = config.aim_submit_every if target == "server" else config.aim_recording_every
            aimed = every > 0 and kills[target] % every == 0
            t_round = time.monotonic()
            with ledger.lock:
                acked_before = set(ledger.acked)
            if aimed and target == "controller":
                at_step = rng.randint(1, config.steps - 1)
                gate.run.set()
                st = _wait_recording(
                    stack.controller_url, at_step, 3 * config.steps * config.step_period + 10
                )
                proc.kill9()
                phase = (
                    f"aimed at a recording: controller at step {st.get('step')} of episode "
                    f"{st.get('episode_id')}"
                    if st
                    else "aimed at a recording: none came"
                )
                delay = time.monotonic() - t_round
            elif aimed:
                tablet.submitting.clear()
                gate.run.set()
                # A rating opens once per trial; wait for the next submit to be sent.
                tablet.submitting.wait(3 * config.steps * config.step_period + 10)
                # Anywhere within a typical submit's time on the server, counted from when it
                # was sent, so the kill falls before the commit in some rounds and after it
                # (answer lost) in others.
                u = rng.uniform(0, traffic.median_ms(SUBMIT_ROUTE, 20.0) / 1e3)
                while time.perf_counter() < tablet.sent_at + u:
                    pass
                in_flight = tablet.in_flight
                proc.kill9()
                phase = "aimed at a submit: " + (in_flight or "answered before the kill")
                delay = time.monotonic() - t_round
            else:
                gate.run.set()
                time.sleep(delay)
                phase = _phase(bot, tablet, stack.controller_url)
                proc.kill9()
            time.sleep(config.down_s)
            restart_s = proc.start()
            problems: list[str] = []
            if not pause(gate, [bot, tablet], config.settle_timeout_s):
                problems.append("bots did not settle (a rating never acknowledged?)")
            if not _wait_controller_idle(stack.controller_url, config.settle_timeout_s):
                problems.append("controller still recording after the settle timeout")
            with ledger.lock:
                sessions = list(ledger.sessions)
            views = _views(checker, sessions)
            chk = check_database(db, ledger, views, config.steps)
            chk.integrity = integrity(database_url)
            if chk.done_trials < prev_done:
                chk.step_problems.append(
                    f"finished trials went back: {prev_done} → {chk.done_trials}"
                )
            prev_done = max(prev_done, chk.done_trials)
            errors5 = traffic.server_errors()
            locked = sum(stack.log_count(LOCKED).values())
            problems += chk.lost + [f"doubled rating of episode {e}" for e in chk.doubled]
            problems += chk.bad_episodes + [
                f"episode {e} told but not stored" for e in chk.missing_episodes
            ]
            problems += chk.step_problems + [f"5xx: {k2} ×{n}" for k2, n in errors5.items()]
            problems += bot.anomalies + [f"rating refused: {x}" for x in ledger.refused]
            bot.anomalies.clear()
            if locked:
                problems.append(f"'{LOCKED}' in the logs ×{locked}")
            if chk.integrity not in ("ok", "n/a"):
                problems.append(f"integrity_check: {chk.integrity}")
            with ledger.lock:
                retried = [
                    f"episode {a.episode_id}: {a.status} after {a.attempts} tries"
                    for c, a in ledger.acked.items()
                    if c not in acked_before and a.attempts > 1
                ]
            view = views.get(bot.session_id) if bot.session_id else None
            step = reported_step(view) if view else {"kind": "new session"}
            where = ".".join(map(str, step.get("trial", [])))
            step_txt = f"{step['kind']} {where}" + (
                f" ep {step['episode_id']}" if "episode_id" in step else ""
            )
            res = RoundResult(
                round=k, target=target, kill_at_s=round(delay, 2), phase=phase,
                restart_s=round(restart_s, 2), step=step_txt, acked=chk.acked, lost=len(chk.lost),
                doubled=len(chk.doubled), episodes=f"{chk.complete}/{chk.incomplete}",
                bad_episodes=len(chk.bad_episodes), integrity=chk.integrity,
                server_5xx=sum(errors5.values()), locked=locked, ok=not problems, problems=problems,
                retried_acks=retried,
            )  # fmt: skip
            results.append(res)
            log(
                f"{k:>5} {target:<10} {delay:>5.2f} {restart_s:>5.2f}  {step_txt:<26} "
                f"{chk.acked:>5} {len(chk.lost):>4} {len(chk.doubled):>3} "
                f"{res.episodes:>12} {len(chk.bad_episodes):>3} {chk.integrity:>9} "
                f"{res.server_5xx:>3} {locked:>4}  {'ok' if res.ok else 'NO'}  {phase}"
                + (f" → acknowledged: {', '.join(retried)}" if retried else "")
            )
            for p in problems:
                log(f"        problem: {p}")
        # The session goes on after the last restart: walk until one more trial is finished.
        final_problems: list[str] = []
        target_done = prev_done + 1
        gate.run.set()
        deadline = time.monotonic() + 20 * config.steps * config.step_period + 30
        while time.monotonic() < deadline:
            with ledger.lock:
                sessions = list(ledger.sessions)
            done = sum(v["progress"]["done"] for v in _views(checker, sessions).values())
            if done >= target_done:
                break
            time.sleep(0.2)
        else:
            final_problems.append(f"the session did not go on: {prev_done} finished trials")
        pause(gate, [bot, tablet], config.settle_timeout_s)
        _wait_controller_idle(stack.controller_url, config.settle_timeout_s)
        with ledger.lock:
            sessions = list(ledger.sessions)
        chk = check_database(db, ledger, _views(checker, sessions), config.steps)
        chk.integrity = integrity(database_url)
        if not chk.ok:
            final_problems += chk.lost + chk.bad_episodes + chk.step_problems
            final_problems += [f"doubled rating of episode {e}" for e in chk.doubled]
            final_problems += [f"episode {e} told but not stored" for e in chk.missing_episodes]
            if chk.integrity not in ("ok", "n/a"):
                final_problems.append(f"integrity: {chk.integrity}")
        verify = subprocess.run(
            [sys.executable, "-m", "app", "verify"], cwd=ROOT, env=stack.env,
            capture_output=True, text=True,
        )  # fmt: skip
        verify_out = (verify.stdout + verify.stderr).strip()
        if verify.returncode != 0:
            final_problems.append(f"python -m app verify: {verify_out}")
        for p in final_problems:
            log(f"  final problem: {p}")
    finally:
        sys.setswitchinterval(switch)
        gate.stop.set()
        gate.run.clear()
        stack.stop()
        db.dispose()
    with ledger.lock:
        acked = list(ledger.acked.values())
    statuses = Counter(a.status for a in acked)
    summary = {
        "ok": all(r.ok for r in results) and not final_problems,
        "rounds": len(results),
        "rounds_ok": sum(r.ok for r in results),
        "kills": dict(kills),
        "wall_s": round(time.monotonic() - t_start, 1),
        "ratings_acknowledged": len(acked),
        "ratings_acknowledged_201": statuses.get(201, 0),
        "ratings_acknowledged_200_after_retry": statuses.get(200, 0),
        "ratings_retried": sum(a.attempts > 1 for a in acked),
        "ratings_lost": chk.lost,
        "ratings_doubled": chk.doubled,
        "episodes": chk.episodes,
        "episodes_complete": chk.complete,
        "episodes_incomplete": chk.incomplete,
        "episodes_bad": chk.bad_episodes,
        "sessions": len(sessions),
        "finished_trials": chk.done_trials,
        "integrity": chk.integrity,
        "server_5xx_not_502": traffic.server_errors(),
        "server_502": traffic.count(502),
        "transport_errors": sum(traffic.transport.values()),
        "database_is_locked_in_logs": stack.log_count(LOCKED),
        "tracebacks_in_logs": stack.log_count("Traceback"),
        "verify": verify_out,
        "final_problems": final_problems,
        "logs": str(stack.server.log.parent),
    }
    return CrashReport(
        backend="sqlite" if sqlite_file else "postgresql",
        config=asdict(config),
        rounds=results,
        summary=summary,
    )


def print_summary(report: CrashReport, log: Callable[[str], None] = print) -> None:
    s = report.summary
    log("")
    log(f"crash loop on {report.backend}: {s['rounds_ok']}/{s['rounds']} rounds ok, "
        f"kills {s['kills']}, {s['wall_s']} s")  # fmt: skip
    log(
        f"  ratings acknowledged {s['ratings_acknowledged']} (201: {s['ratings_acknowledged_201']}, "
        f"200 on a retry: {s['ratings_acknowledged_200_after_retry']}, retried "
        f"{s['ratings_retried']}); lost {len(s['ratings_lost'])}, doubled {len(s['ratings_doubled'])}"
    )
    log(
        f"  episodes {s['episodes']}: complete {s['episodes_complete']}, incomplete "
        f"{s['episodes_incomplete']}, bad {len(s['episodes_bad'])}; sessions {s['sessions']}, "
        f"finished trials {s['finished_trials']}"
    )
    log(
        f"  integrity {s['integrity']}; 5xx other than 502: {s['server_5xx_not_502'] or 0}; 502 "
        f"{s['server_502']}; refused connections {s['transport_errors']}"
    )
    log(f"  'database is locked' in logs: {s['database_is_locked_in_logs']}; "
        f"tracebacks: {s['tracebacks_in_logs']}")  # fmt: skip
    log(f"  verify: {s['verify']}")
    log(f"  logs in {s['logs']}")
    log("RESULT: " + ("all checks held" if report.ok else "FAILED"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--db", choices=["sqlite", "postgres"], default="sqlite")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--target", choices=["alternate", "random", "server", "controller"],
                    default="alternate")  # fmt: skip
    ap.add_argument("--kill-min", type=float, default=CrashConfig.kill_min_s)
    ap.add_argument("--kill-max", type=float, default=CrashConfig.kill_max_s)
    ap.add_argument("--down", type=float, default=CrashConfig.down_s, help="seconds left dead")
    ap.add_argument("--aim-submit-every", type=int, default=CrashConfig.aim_submit_every,
                    help="every n-th server kill lands during a rating submit (0: never)")  # fmt: skip
    ap.add_argument("--aim-recording-every", type=int, default=CrashConfig.aim_recording_every,
                    help="every n-th controller kill lands mid-episode (0: never)")  # fmt: skip
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="published data set folder")
    ap.add_argument("--workdir", type=Path, help="database and logs (default: a temp folder)")
    ap.add_argument("--json", type=Path, help="write the rounds and the summary here")
    args = ap.parse_args(argv)
    cfg = CrashConfig(
        rounds=args.rounds, seed=args.seed, target=args.target, kill_min_s=args.kill_min,
        kill_max_s=args.kill_max, down_s=args.down, aim_submit_every=args.aim_submit_every,
        aim_recording_every=args.aim_recording_every,
    )  # fmt: skip
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="crash-loop-"))
    workdir.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        if args.db == "sqlite":
            url = f"sqlite:///{workdir / 'crash.db'}"
        else:
            url = new_postgres_database(stack.enter_context(postgres_server()))
        print(f"preparing {url} (migrate, import-published, create-user) …", flush=True)
        prepare_database(url, workdir, args.data)
        report = run_crash_loop(url, workdir, cfg, log=lambda m: print(m, flush=True))
    print_summary(report)
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "backend": report.backend,
                    "config": report.config,
                    "rounds": [asdict(r) for r in report.rounds],
                    "summary": report.summary,
                },
                indent=2,
            )  # fmt: skip
        )
    return 0 if report.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
