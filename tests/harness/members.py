"""Study membership for tests that act on a study as someone other than its creator
(app.services.access: members own, run or view a study; published studies are read-only)."""

from __future__ import annotations

from sqlalchemy import select

from app.storage.db import Database
from app.storage.models import Study, StudyMember, User

TEST_PASSWORD = "correct horse battery"  # tests/conftest.py's


def user_id(db: Database, username: str, role: str = "experimenter") -> int:
    """The account's id (created with the tests' password if missing)."""
    from app.services.accounts import create_user

    with db.read() as s:
        uid = s.scalar(select(User.id).where(User.username == username))
    if uid is None:
        create_user(db, username, TEST_PASSWORD, role, actor="test")
        with db.read() as s:
            uid = s.scalar(select(User.id).where(User.username == username))
    assert uid is not None
    return uid


def add_member(
    db: Database, study_id: int, username: str = "test-experimenter", role: str = "owner"
) -> None:
    """Make ``username`` (created if missing) a member of the study with ``role``."""
    uid = user_id(db, username)
    with db.write() as s:
        m = s.get(StudyMember, (study_id, uid))
        if m is None:
            s.add(StudyMember(study_id=study_id, user_id=uid, role=role))
        else:
            m.role = role


def own_copy_of_published(
    db: Database, study_id: int, username: str = "test-experimenter", role: str = "owner"
) -> None:
    """Turn an imported (published, read-only) study into a lab study of ``username``'s: for
    tests that run sessions, rate or exclude on recorded data (published data refuses it)."""
    with db.write() as s:
        st = s.get(Study, study_id)
        assert st is not None
        st.source = None
    add_member(db, study_id, username, role)
