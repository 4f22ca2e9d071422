"""Shared fixtures. The published data set is read from ../shared beside the repo (CI has it);
a unit test that needs some episode, not the published one, builds it with
tests/harness/episodes.py (``make_episode``) instead."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# One secret for this test process and every server and controller it starts (they inherit the
# environment), so the web server's signed commands are the controller's; never a fixed string.
os.environ.setdefault("APP_SECRET_KEY", __import__("secrets").token_urlsafe(36))
PUBLISHED_DIR = Path(
    os.environ.get(
        "APP_TEST_PUBLISHED_DIR",
        ROOT.parent / "shared" / "datasets" / "process-oriented-framework" / "data",
    )
)


@pytest.fixture(scope="session")
def published_dir() -> Path:
    if not PUBLISHED_DIR.is_dir():
        pytest.fail(f"published data set not found at {PUBLISHED_DIR} (set APP_TEST_PUBLISHED_DIR)")
    return PUBLISHED_DIR


@pytest.fixture(scope="session")
def published(published_dir):
    """The whole published data set read into memory (read-only: do not mutate arrays)."""
    from app.services.published_reader import read_published

    return read_published(published_dir)


# ---------------------------------------------------------------------------------------------
# Databases: a real SQLite file per test, and a real PostgreSQL server started for the session.

import contextlib  # noqa: E402
import secrets  # noqa: E402
import shutil  # noqa: E402
import socket  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

from tests.harness import logs as test_logs  # noqa: E402

PG_BIN = Path("/usr/lib/postgresql/15/bin")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def pg_server():
    """URL prefix of a PostgreSQL server: APP_TEST_POSTGRES_URL, or one started here."""
    url = os.environ.get("APP_TEST_POSTGRES_URL")
    if url:
        yield url.rstrip("/")
        return
    if not (PG_BIN / "initdb").exists():
        if os.environ.get("APP_TEST_REQUIRE_POSTGRES"):
            pytest.fail(f"PostgreSQL 15 not installed at {PG_BIN}")
        pytest.skip("PostgreSQL 15 not installed (CI installs it: .ci/run)")
    d = Path(tempfile.mkdtemp(prefix="pg-"))
    port = _free_port()
    as_pg = ["su", "postgres", "-c"] if os.geteuid() == 0 else ["bash", "-c"]
    if os.geteuid() == 0:
        shutil.chown(d, "postgres", "postgres")
    subprocess.run(
        [*as_pg, f"{PG_BIN}/initdb -D {d}/data -U postgres --auth=trust -E UTF8 --locale=C.UTF-8"],
        check=True,
        capture_output=True,
    )
    subprocess.run(
        [
            *as_pg,
            f"{PG_BIN}/pg_ctl -D {d}/data -l {d}/log -w -o "
            f"'-c listen_addresses=127.0.0.1 -p {port} -k {d} -c fsync=off' start",
        ],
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


def new_pg_database(server: str, template: str | None = None) -> str:
    """A new database on ``server``: empty, or a copy of the database named ``template``."""
    import psycopg

    name = "t_" + secrets.token_hex(6)
    dsn = server.replace("postgresql+psycopg://", "postgresql://") + "/postgres"
    with psycopg.connect(dsn, autocommit=True) as conn:
        conn.execute(f"CREATE DATABASE {name}" + (f" TEMPLATE {template}" if template else ""))
    return f"{server}/{name}"


def _migrated(url: str):
    from app.storage.db import Database, migrate

    migrate(url)
    return Database(url)


def _shared_template(tmp_path_factory, name: str, build) -> Path:
    """A SQLite file ``build(path)`` makes once per run: under xdist by the first worker to ask
    (the others wait for it on a lock, then copy the same file), else once in this process.
    Tests never open it, only copies of it (a file copy is the same database)."""
    import fcntl

    # Under xdist each worker's basetemp is popen-gwN inside this run's own folder.
    shared = os.environ.get("PYTEST_XDIST_WORKER") is not None
    root = tmp_path_factory.getbasetemp().parent if shared else tmp_path_factory.getbasetemp()
    path = root / "templates" / name
    path.parent.mkdir(exist_ok=True)
    with open(path.parent / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not path.is_file():
            part = path.parent / f"building-{name}"
            for left in part.parent.glob(f"{part.name}*"):  # a failed build's leftovers
                left.unlink()
            build(part)
            part.rename(path)
    return path


def _build_migrated(path: Path) -> None:
    _migrated(f"sqlite:///{path}").dispose()


@pytest.fixture(scope="session")
def migrated_sqlite_template(tmp_path_factory) -> Path:
    """An empty SQLite file migrated to head (Alembic), once per run; ``db`` and ``any_db``
    give each test a copy of it instead of running every migration again per test."""
    return _shared_template(tmp_path_factory, "migrated.db", _build_migrated)


def _copy_of(template: Path, url: str):
    from app.storage.db import Database

    shutil.copyfile(template, url.removeprefix("sqlite:///"))
    return Database(url)


@pytest.fixture
def sqlite_url(tmp_path) -> str:
    return f"sqlite:///{tmp_path / 'test.db'}"


@pytest.fixture
def db(sqlite_url, migrated_sqlite_template):
    """An empty, migrated SQLite database file (a copy of the migrated template)."""
    d = _copy_of(migrated_sqlite_template, sqlite_url)
    yield d
    d.dispose()


@pytest.fixture(scope="session")
def migrated_pg_template(pg_server) -> str:
    """The name of an empty PostgreSQL database migrated to head, once per session; ``any_db``
    makes each test's database from it (CREATE DATABASE ... TEMPLATE)."""
    url = new_pg_database(pg_server)
    _migrated(url).dispose()  # no connection may stay open to a template
    return url.rsplit("/", 1)[1]


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def any_db(request, tmp_path):
    """An empty, migrated database on each backend (a copy of the migrated template)."""
    if request.param == "sqlite":
        template = request.getfixturevalue("migrated_sqlite_template")
        d = _copy_of(template, f"sqlite:///{tmp_path / 'test.db'}")
    else:
        from app.storage.db import Database

        template = request.getfixturevalue("migrated_pg_template")
        d = Database(new_pg_database(request.getfixturevalue("pg_server"), template))
    yield d
    d.dispose()


@pytest.fixture(scope="session")
def imported_sqlite_template(tmp_path_factory, published_dir) -> Path:
    """A SQLite file holding the whole published data set, imported once per run (shared by
    the xdist workers). Copy it, never open it: tests that write need their own copy."""
    from app.services.importer import import_published

    def build(path: Path) -> None:
        d = _migrated(f"sqlite:///{path}")
        import_published(d, published_dir)
        d.dispose()

    return _shared_template(tmp_path_factory, "published.db", build)


@pytest.fixture
def imported_db(imported_sqlite_template, tmp_path):
    """A private copy of the imported published data set (SQLite), safe to write to."""
    d = _copy_of(imported_sqlite_template, f"sqlite:///{tmp_path / 'published.db'}")
    yield d
    d.dispose()


@pytest.fixture(scope="module")
def module_imported_db(imported_sqlite_template, tmp_path_factory):
    """One copy of the imported published data per test module, for modules whose tests share
    a server (starting one costs seconds): its tests must not depend on each other's rows."""
    d = _copy_of(
        imported_sqlite_template,
        f"sqlite:///{tmp_path_factory.mktemp('module-db') / 'published.db'}",
    )
    yield d
    d.dispose()


@pytest.fixture
def cli_env(db, monkeypatch):
    """`python -m app …` called in-process (app.cli.main) finds ``db``."""
    from app.config import get_settings

    monkeypatch.setenv("APP_DATABASE_URL", db.url)
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


TEST_PASSWORD = "correct horse battery"


def login(client, database, username: str = "tester", role: str = "experimenter") -> None:
    """Log a TestClient in through the real login form (user created if missing)."""
    import re

    from sqlalchemy import select

    from app.storage.models import User
    from app.web.auth import create_user

    with database.read() as s:
        exists = s.scalar(select(User.id).where(User.username == username))
    if exists is None:
        create_user(database, username, TEST_PASSWORD, role, actor="test")
    page = client.get("/login")
    token = re.search(r'name="login_csrf" value="([^"]+)"', page.text).group(1)
    r = client.post(
        "/login",
        data={"username": username, "password": TEST_PASSWORD, "login_csrf": token, "next": "/"},
        follow_redirects=False,
    )
    assert r.status_code == 303, r.text
    client.headers["X-CSRF-Token"] = client.cookies["csrf_token"]


@pytest.fixture
def client_for(tmp_path):
    """Make a TestClient for a Database, logged in as an experimenter unless role=None."""
    from fastapi.testclient import TestClient

    from app.config import Settings
    from app.main import create_app

    clients = []

    def make(database, role: str | None = "experimenter"):
        settings = Settings(env="test", database_url=database.url, data_dir=tmp_path / "var")
        c = TestClient(create_app(settings, database))
        if role is not None:
            login(c, database, username=f"test-{role}", role=role)
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.close()


def wait_until_serving(proc, url: str, output, timeout: float = 30) -> None:
    """Poll ``url`` until the process answers; its output is the error if it dies first.

    ``output`` is a callable giving that output, or the Path of the process's log file (the
    error then names the file and ends with its tail)."""
    import httpx

    deadline = time.monotonic() + timeout
    while True:
        try:
            httpx.get(url, timeout=1)
            return
        except httpx.TransportError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                if isinstance(output, Path):
                    why = "exited" if proc.poll() is not None else f"no answer in {timeout} s"
                    raise RuntimeError(
                        f"{url}: {why}; log {output}:\n{test_logs.tail(output)}"
                    ) from None
                raise RuntimeError(output()) from None
            time.sleep(0.1)


def stop_process(proc) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()


# Debian's Chromium for the page tests (Playwright drives it, no downloaded browser).
CHROMIUM = Path(os.environ.get("APP_TEST_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def replay_and_trial(database, condition: str, study_id: int | None = None, pick=None):
    """A stored episode of ``condition`` to replay and a new trial in its section: (episode, trial).

    ``pick`` chooses among the episodes' infos (default: the first).
    """
    from sqlalchemy import func, select

    from app.storage.models import Trial
    from app.storage.repo import list_episodes

    with database.read() as s:
        infos, _ = list_episodes(s, study_id=study_id, condition=condition)
    src = pick(infos) if pick is not None else infos[0]
    with database.write() as s:
        last = s.scalar(select(func.max(Trial.position)).where(Trial.section_id == src.section_id))
        trial = Trial(section_id=src.section_id, position=(last or 0) + 1)
        s.add(trial)
        s.flush()
        return src, trial.id


def make_trial(database, code: str = "P-TRIAL01") -> tuple[int, int]:
    """A study with one participant, session, section and trial to record into; (study, trial)."""
    from app.storage.models import Participant, Section, Study, StudySession, Trial

    with database.write() as s:
        st = Study(name="fixture", kind="evaluation", config={})
        p = Participant(code=code)
        s.add_all([st, p])
        s.flush()
        sess = StudySession(study_id=st.id, participant_id=p.id, state={})
        s.add(sess)
        s.flush()
        sec = Section(session_id=sess.id, position=1, condition="wizard_of_oz")
        s.add(sec)
        s.flush()
        tr = Trial(section_id=sec.id, position=1)
        s.add(tr)
        s.flush()
        return st.id, tr.id


@contextlib.contextmanager
def start_controller(database_url: str, *options: str, procs: list | None = None):
    """The controller process (simulated robots, replayed poses) on a free loopback port.

    Its output goes to ``var/test-logs/<test>-controller.log`` (tests/harness/logs.py), which a
    failed test's report names and ends with. ``procs``, when given, gets its Popen."""

    port = _free_port()
    env = {**os.environ, "APP_DATABASE_URL": database_url, "APP_ENV": "test"}
    code = "import sys; from app.controller.service import main; sys.exit(main(sys.argv[1:]))"
    log = test_logs.log_file("controller")
    with log.open("w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-c", code, "--port", str(port), "--robot", "sim", "--pose", "replay", *options],
            cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    if procs is not None:
        procs.append(proc)
    base = f"http://127.0.0.1:{port}"
    wait_until_serving(proc, base + "/state", log)
    try:
        yield base
    finally:
        stop_process(proc)


@contextlib.contextmanager
def start_server(
    database_url: str,
    controller_url: str,
    data_dir: Path,
    *,
    host: str = "127.0.0.1",
    port: int | None = None,
    **env: str,
):
    """``python -m app serve`` on a free loopback port (its base URL); its output goes to
    ``var/test-logs/<test>-server.log``, which a failed test's report names and ends with.
    ``host``: another address of this machine (127.0.0.2 stands in for a lab network);
    ``port``: one chosen before (for an APP_PUBLIC_URL that names it)."""
    port = port or _free_port()
    env = {
        **os.environ,
        "APP_DATABASE_URL": database_url,
        "APP_CONTROLLER_URL": controller_url,
        "APP_ENV": "test",
        "APP_DATA_DIR": str(data_dir),
        **env,
    }
    log = test_logs.log_file("server")
    with log.open("w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "app", "serve", "--host", host, "--port", str(port)],
            cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    base = f"http://{host}:{port}"
    wait_until_serving(proc, base + "/login", log)
    try:
        yield base
    finally:
        stop_process(proc)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """A failed test's report ends with the logs of the processes it started (their paths and
    tails), so a red run says why."""
    outcome = yield
    rep = outcome.get_result()
    if rep.failed and (logs := test_logs.logs_of(item.nodeid)):
        test_logs.note_failed(logs)
        rep.sections.append(
            (
                "logs of the processes this test started",
                "\n\n".join(f"--- {p} (last lines) ---\n{test_logs.tail(p)}" for p in logs),
            )
        )


def pytest_collection_modifyitems(config, items):
    """A test that takes a Chromium fixture is a browser test, marked or not: `make test`
    leaves browser tests to `make test-rest` (both run in CI), so none may slip in unmarked."""
    for item in items:
        if {"page", "browser"} & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.browser)
