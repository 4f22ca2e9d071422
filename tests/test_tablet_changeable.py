"""The tablet's "may this answer still be changed" check, and the rating path around it, among
many audit events: the check reads one session's events through an index now
(``ix_audit_event_target``); it must answer what a plain walk over the whole trail answers,
with the same window (the last 1000 events) as before.
"""

from __future__ import annotations

import random
import uuid

from sqlalchemy import select

from app.services import tablet as tablets
from app.storage import audit
from app.storage.models import AuditEvent, Rating, StudySession


def _walk(db, session_id: int) -> int | None:
    """The answer the check gave before the index, worked out in Python from every event: the
    id of the changeable rating (the tablet's latest answer to its last rating), or None."""
    with db.read() as s:
        events = s.execute(
            select(AuditEvent.id, AuditEvent.actor, AuditEvent.action, AuditEvent.target,
                   AuditEvent.details).order_by(AuditEvent.id)
        ).all()  # fmt: skip
        last = events[-1].id if events else 0
        for ev in reversed(events):
            if ev.id <= last - 1000 or ev.target != f"session:{session_id}":
                continue
            tablet = ev.actor.startswith("tablet:")
            if ev.action in ("tablet_paired", "tablet_revoked") or (
                tablet and ev.action != "rating"
            ):
                continue
            if not tablet:
                return None
            r = s.get(Rating, (ev.details or {}).get("rating_id"))
            if r is None or r.episode_id is None:
                return None
            latest = s.scalar(
                select(Rating.id)
                .where(Rating.session_id == session_id, Rating.episode_id == r.episode_id,
                       Rating.item == r.item)
                .order_by(Rating.id.desc())
                .limit(1)
            )  # fmt: skip
            return latest
        return None


def _checked(db, session_id: int) -> int | None:
    r = tablets.changeable_rating(db, session_id)
    return r.id if r is not None else None


def _noise(db, n: int, rng: random.Random) -> None:
    """``n`` audit events of other targets (other sessions, studies, accounts), as a busy lab
    day writes them between one participant's answers."""
    with db.write() as s:
        for _ in range(n):
            target = rng.choice(["session:99999", "study:1", "user:someone", None])
            audit.record(s, "someone", rng.choice(["rating", "session_record", "login"]), target)


def _sessions(imported_db, client_for, n: int):
    from app.storage import repo
    from tests.harness.members import own_copy_of_published

    exp = client_for(imported_db)
    tab = client_for(imported_db, role=None)
    own_copy_of_published(imported_db, 3)  # published data takes no ratings
    with imported_db.read() as s:
        infos = repo.list_episodes(s, 3)[0]
    by_session: dict[int, list[int]] = {}
    for i in infos:
        by_session.setdefault(i.session_id, []).append(i.id)
    out = []
    for sid, eids in list(by_session.items())[:n]:
        tok = exp.post(f"/api/sessions/{sid}/tablet").json()["token"]
        out.append((sid, eids[:3], tok))
    return exp, tab, out


def test_the_indexed_check_answers_as_a_walk_over_the_whole_trail(imported_db, client_for):
    exp, tab, sessions = _sessions(imported_db, client_for, 3)
    rng = random.Random(17)
    _noise(imported_db, 1200, rng)
    seen_changeable = seen_none = 0
    for step in range(60):
        sid, eids, tok = rng.choice(sessions)
        eid = rng.choice(eids)
        op = rng.choice(["open", "rate", "rate", "noise", "pause_resume"])
        if op == "open":
            exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": eid,
                                                               "item": f"q{step}"})  # fmt: skip
        elif op == "rate":
            st = tab.get(f"/api/tablet/{tok}/state").json()
            target = st.get("episode_id") or eid
            body = {"value": rng.randint(1, 5), "client_request_id": uuid.uuid4().hex,
                    "episode_id": target}  # fmt: skip
            assert tab.post(f"/api/tablet/{tok}/ratings", json=body).status_code in (200, 201, 409)
        elif op == "noise":
            _noise(imported_db, rng.choice([5, 400, 1001]), rng)
        else:
            exp.post(f"/api/sessions/{sid}/actions", json={"kind": "pause"})
            exp.post(f"/api/sessions/{sid}/actions", json={"kind": "resume"})
        for other, _, _ in sessions:
            want = _walk(imported_db, other)
            assert _checked(imported_db, other) == want, (step, op, other)
            seen_changeable += want is not None
            seen_none += want is None
    # Both answers were met, so the comparison says something.
    assert seen_changeable and seen_none


def test_an_answer_further_back_than_the_window_is_not_changeable(imported_db, client_for):
    exp, tab, sessions = _sessions(imported_db, client_for, 1)
    sid, (e1, *_), tok = sessions[0]
    assert exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": e1}).status_code == 200
    body = {"value": 4, "client_request_id": uuid.uuid4().hex, "episode_id": e1}
    first = tab.post(f"/api/tablet/{tok}/ratings", json=body)
    assert first.status_code == 201
    assert tab.get(f"/api/tablet/{tok}/state").json()["answer"]["changeable"] is True
    _noise(imported_db, 998, random.Random(1))  # the rating's own two events are still inside
    assert _checked(imported_db, sid) == first.json()["id"] == _walk(imported_db, sid)
    _noise(imported_db, 2, random.Random(2))
    assert _checked(imported_db, sid) is None and _walk(imported_db, sid) is None
    st = tab.get(f"/api/tablet/{tok}/state").json()
    assert st["open"] is False and st["answer"] is None


def test_the_check_reads_the_sessions_events_through_the_index(imported_db):
    from sqlalchemy.dialects import sqlite

    last = 10_000
    q = (
        select(AuditEvent.actor, AuditEvent.action, AuditEvent.details)
        .where(AuditEvent.id > last - 1000, AuditEvent.target == "session:1")
        .order_by(AuditEvent.id.desc())
    )
    sql = str(q.compile(dialect=sqlite.dialect(), compile_kwargs={"literal_binds": True}))
    with imported_db.engine.connect() as c:
        plan = " ".join(str(r[-1]) for r in c.exec_driver_sql("EXPLAIN QUERY PLAN " + sql))
    assert "ix_audit_event_target" in plan, plan


def test_a_tablet_rating_closes_the_open_rating_in_its_transaction(imported_db, client_for):
    exp, tab, sessions = _sessions(imported_db, client_for, 1)
    sid, (e1, e2, *_), tok = sessions[0]
    exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": e1})
    with imported_db.read() as s:
        before = dict(s.get(StudySession, sid).state or {})
    assert before["open_rating"]["episode_id"] == e1
    body = {"value": 3, "client_request_id": uuid.uuid4().hex, "episode_id": e1}
    r = tab.post(f"/api/tablet/{tok}/ratings", json=body)
    assert r.status_code == 201
    with imported_db.read() as s:
        after = dict(s.get(StudySession, sid).state or {})
        # One rows event vouches for the rating and the session's new state together.
        rows = s.scalars(
            select(AuditEvent.details).where(AuditEvent.action == "rows")
            .order_by(AuditEvent.id.desc()).limit(1)
        ).one()  # fmt: skip
    assert after == {**before, "open_rating": None}
    assert {f"rating:{r.json()['id']}", f"session:{sid}"} <= set(rows["rows"])
    # The retry of the same request is the same stored answer, not a second one.
    again = tab.post(f"/api/tablet/{tok}/ratings", json=body)
    assert again.status_code == 200 and again.json()["id"] == r.json()["id"]
    # A rating of another episode than the open one leaves the open rating alone.
    exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": e2})
    refused = tab.post(f"/api/tablet/{tok}/ratings", json={**body, "episode_id": e1,
                       "client_request_id": uuid.uuid4().hex})  # fmt: skip
    assert refused.status_code == 409
    with imported_db.read() as s:
        assert (s.get(StudySession, sid).state or {})["open_rating"]["episode_id"] == e2
    with imported_db.read() as s:
        ok, msg = audit.verify_chain(s)
    assert ok, msg
