"""SQLite settings, one writer at a time, migrations, and the audit chain."""

from __future__ import annotations

import threading

from sqlalchemy import func, select, text

from app.storage import audit
from app.storage.db import Database, alembic_config, migrate
from app.storage.models import AuditEvent, Participant, Study


def test_sqlite_pragmas(db):
    with db.engine.connect() as c:
        assert c.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert c.exec_driver_sql("PRAGMA synchronous").scalar() == 2  # FULL
        assert c.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1


def test_eight_concurrent_writers_never_see_database_is_locked(db):
    """Each thread runs read-then-write transactions; BEGIN IMMEDIATE serialises them."""
    errors: list[BaseException] = []
    per_thread = 25

    def work(k: int) -> None:
        try:
            for i in range(per_thread):
                with db.write() as s:
                    n = s.scalar(select(func.count(Participant.id)))
                    s.add(Participant(code=f"T{k}-{i}-{n}", external_ref=None))
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    with db.read() as s:
        assert s.scalar(select(func.count(Participant.id))) == 8 * per_thread


def test_a_failed_transaction_writes_nothing(db):
    try:
        with db.write() as s:
            s.add(Study(name="x", kind="evaluation", config={}))
            s.flush()
            raise RuntimeError("boom")
    except RuntimeError:
        pass
    with db.read() as s:
        assert s.scalar(select(func.count(Study.id))) == 0


def test_check_constraints_hold_in_the_database(any_db):
    import pytest
    from sqlalchemy.exc import IntegrityError

    with pytest.raises(IntegrityError), any_db.write() as s:
        s.add(Study(name="x", kind="not-a-kind", config={}))


def test_migrations_downgrade_and_upgrade(tmp_path):
    from alembic import command

    url = f"sqlite:///{tmp_path / 'm.db'}"
    migrate(url)
    command.downgrade(alembic_config(url), "base")
    d = Database(url)
    with d.engine.connect() as c:
        names = {r[0] for r in c.execute(text("select name from sqlite_master where type='table'"))}
    assert names <= {"alembic_version"}
    migrate(url)
    with d.engine.connect() as c:
        names = {r[0] for r in c.execute(text("select name from sqlite_master where type='table'"))}
    assert {"study", "episode", "step", "rating", "audit_event", "demographics"} <= names
    d.dispose()


def test_audit_chain_detects_an_edit(any_db):
    with any_db.write() as s:
        for i in range(3):
            audit.record(s, "tester", "did", f"thing:{i}", {"i": i})
    with any_db.read() as s:
        ok, msg = audit.verify_chain(s)
    assert ok, msg
    with any_db.write() as s:
        ev = s.scalars(select(AuditEvent).order_by(AuditEvent.id)).all()[1]
        ev.details = {"i": 99}
    with any_db.read() as s:
        ok, msg = audit.verify_chain(s)
    assert not ok and msg == "audit event 2: content does not match its hash"


def test_appends_in_one_transaction_chain_on_each_other_and_a_rolled_back_one_is_gone(any_db):
    """A transaction appends several events (its own and the ledger's rows event) chained on
    the one before; one appended inside a savepoint that rolls back is not the head for the
    next; and a transaction after another writer's append chains on that writer's event."""
    other = Database(any_db.url)
    try:
        with any_db.write() as s:
            a = audit.record(s, "tester", "did", "thing:a")
            try:
                with s.begin_nested():
                    audit.record(s, "tester", "did", "thing:gone")
                    raise RuntimeError("roll the savepoint back")
            except RuntimeError:
                pass
            c = audit.record(s, "tester", "did", "thing:c")
            assert c.prev_hash == a.hash
        with other.write() as s:
            d = audit.record(s, "someone else", "did", "thing:d")
        with any_db.write() as s:
            e = audit.record(s, "tester", "did", "thing:e")
            assert e.prev_hash == d.hash
        with any_db.read() as s:
            ok, msg = audit.verify_chain(s)
            targets = list(s.scalars(select(AuditEvent.target).order_by(AuditEvent.id)))
        assert ok, msg
        assert "thing:gone" not in targets and targets[-2:] == ["thing:d", "thing:e"]
    finally:
        other.dispose()


def test_step_arrays_with_a_missing_value_read_as_absent(any_db):
    """A step recorded with no pose (JSON null) makes the episode's observation absent, on
    both backends, while the other arrays still load."""
    from app.storage.models import Episode, Step
    from app.storage.repo import episode_arrays
    from tests.conftest import make_trial

    study_id, trial_id = make_trial(any_db, "P-NULLS01")
    with any_db.write() as s:
        ep = Episode(trial_id=trial_id, study_id=study_id)
        s.add(ep)
        s.flush()
        for t in range(3):
            s.add(
                Step(
                    episode_id=ep.id,
                    t=t,
                    observation=None if t == 1 else [0.1] * 6,
                    joints=[0.2 * t] * 6,
                )
            )
        eid = ep.id
    with any_db.read() as s:
        a = episode_arrays(s, eid)
    assert a["observation"] is None and a["command"] is None
    assert a["joints"].shape == (3, 6) and a["joints"][2, 0] == 0.4


def test_migrations_build_the_schema_the_models_declare(any_db):
    """Alembic's autogenerate finds nothing to add: every model change has its migration."""
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    from app.storage.models import Base

    with any_db.engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": False})
        diff = compare_metadata(ctx, Base.metadata)
    assert diff == [], diff
