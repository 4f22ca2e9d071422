"""Engine and sessions. SQLite gets WAL, synchronous=FULL, foreign keys, and one writer at a
time: every write transaction starts with ``BEGIN IMMEDIATE`` so that a second writer waits
(up to the busy timeout) for the write lock instead of failing with "database is locked"
half-way through its transaction. Read transactions start with a plain ``BEGIN`` and never
block writers (WAL).
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy import Connection, Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker

from app.config import ROOT, Settings, get_settings
from app.storage import ledger

if TYPE_CHECKING:
    from alembic.config import Config


def is_sqlite(url: str) -> bool:
    return make_url(url).get_backend_name() == "sqlite"


# A link that drops mid-transaction (the controller on the robot-side machine) must not leave
# a server backend holding row locks that block the retries for ever: the server ends a
# transaction left idle for 30 s, a statement waits at most 15 s for a lock (then fails, and
# the caller's retry loop tries again), and TCP keepalives find a dead peer within ~25 s.
PG_CONNECT_ARGS = {
    "options": "-c idle_in_transaction_session_timeout=30000 -c lock_timeout=15000",
    "connect_timeout": 10,
    "keepalives": 1,
    "keepalives_idle": 10,
    "keepalives_interval": 5,
    "keepalives_count": 3,
}


def make_engine(url: str, busy_timeout_ms: int = 30000) -> Engine:
    if not is_sqlite(url):
        return create_engine(
            url, pool_pre_ping=True, pool_size=10, max_overflow=20, connect_args=PG_CONNECT_ARGS
        )
    db_path = make_url(url).database
    if db_path and db_path != ":memory:":
        Path(db_path).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(
        url,
        connect_args={"check_same_thread": False, "timeout": busy_timeout_ms / 1000},
        pool_size=10,
        max_overflow=20,
    )

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:  # a DB-API connection
        # Take transaction control from the driver so that BEGIN IMMEDIATE is ours to emit.
        dbapi_conn.isolation_level = None
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=FULL")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection) -> None:
        readonly = conn.get_execution_options().get("readonly", False)
        conn.exec_driver_sql("BEGIN" if readonly else "BEGIN IMMEDIATE")

    return engine


class Database:
    """One engine per database URL, with write and read session factories."""

    def __init__(self, url: str, busy_timeout_ms: int = 30000) -> None:
        self.url = url
        self.engine = make_engine(url, busy_timeout_ms)
        self._write = sessionmaker(self.engine, expire_on_commit=False)
        ledger.install(self._write)
        self._read = sessionmaker(self.engine.execution_options(readonly=True))
        # Threads of one process queue here, in order, instead of polling SQLite's busy
        # handler (whose back-off sleeps give a long latency tail); other processes (the
        # controller) still wait on BEGIN IMMEDIATE with the busy timeout.
        self._write_lock = threading.Lock() if is_sqlite(url) else nullcontext()

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A write transaction: committed on success, rolled back on any exception."""
        with self._write_lock, self._write() as s, s.begin():
            yield s

    @contextmanager
    def read(self) -> Iterator[Session]:
        with self._read() as s:
            yield s

    def dispose(self) -> None:
        self.engine.dispose()


def alembic_config(url: str) -> Config:
    from alembic.config import Config

    cfg = Config(str(ROOT / "alembic.ini"))
    cfg.set_main_option("script_location", str(ROOT / "migrations"))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def migrate(url: str, revision: str = "head") -> None:
    from alembic import command

    if is_sqlite(url):
        db_path = make_url(url).database
        if db_path and db_path != ":memory:":
            Path(db_path).parent.mkdir(parents=True, exist_ok=True)
    command.upgrade(alembic_config(url), revision)
    if revision == "head":
        # A database written before the row ledger existed gets its rows recorded once.
        db = Database(url)
        try:
            with db.write() as s:
                ledger.baseline(s)
        finally:
            db.dispose()


_db: Database | None = None


def get_database(settings: Settings | None = None) -> Database:
    global _db
    settings = settings or get_settings()
    if _db is None or _db.url != settings.database_url:
        _db = Database(settings.database_url, settings.sqlite_busy_timeout_ms)
    return _db


def schema_problem(db: Database) -> str | None:
    """None when the schema is at the latest revision, else what to do about it."""
    from alembic.runtime.migration import MigrationContext
    from alembic.script import ScriptDirectory

    head = ScriptDirectory.from_config(alembic_config(db.url)).get_current_head()
    with db.engine.connect() as conn:
        current = MigrationContext.configure(conn).get_current_revision()
    if current != head:
        return (
            f"database schema is at revision {current or 'none'}, not {head}: "
            "run `python -m app migrate`"
        )
    return None
