"""Who may do what in a study: the one check every study-scoped route makes.

A study's members (``study_member``) each have one role; each role may do what the one below
it may, and more:

* ``viewer``: read the study: its episodes, sessions, ratings, results, exports.
* ``experimenter``: also run sessions (actions, recording, tablet pairing, open ratings and
  questionnaires), rate, add participants, exclude and include participants and episodes,
  train BC models on it.
* ``owner``: also manage the members (deleting or archiving a study, which no route offers
  yet, would be the owner's too). Whoever creates a study becomes its owner.

Admins see and do everything without being members. Published studies (imported data:
``Study.source`` set) have no members: every logged-in user reads them, and nobody changes
them, admins included (no sessions, no exclusions, no edits).

Refusals are :class:`Forbidden` (403); a study, session, episode, participant or job that does
not exist is :class:`NotFound` (404), checked first, with the message the services use.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any, Literal, Protocol

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.services import job_queue
from app.services.errors import Conflict, Forbidden, Invalid, NotFound
from app.storage import audit
from app.storage.db import Database
from app.storage.models import (
    STUDY_ROLES,
    Episode,
    Job,
    Participant,
    Study,
    StudyMember,
    StudySession,
    User,
)

Need = Literal["viewer", "experimenter", "owner"]
RANK = {"viewer": 1, "experimenter": 2, "owner": 3}
READ_ONLY = "published data is read-only"


class Actor(Protocol):
    """The logged-in user as the web layer knows it (``auth.CurrentUser``)."""

    @property
    def id(self) -> int: ...

    @property
    def username(self) -> str: ...

    @property
    def role(self) -> str: ...


@contextmanager
def _reading(db: Database | Session) -> Iterator[Session]:
    """The caller's session, or a read transaction of the database."""
    if isinstance(db, Session):
        yield db
    else:
        with db.read() as s:
            yield s


def _member_role(s: Session, study_id: int, user_id: int) -> str | None:
    return s.scalar(
        select(StudyMember.role).where(
            StudyMember.study_id == study_id, StudyMember.user_id == user_id
        )
    )


def _check(s: Session, user: Actor, study: Study, need: Need) -> str:
    if study.source is not None:
        if need != "viewer":
            raise Forbidden(
                f"{READ_ONLY}: study {study.id} is imported ({study.source}); "
                "create a study of your own to run sessions in"
            )
        return "admin" if user.role == "admin" else "viewer"
    if user.role == "admin":
        return "admin"
    role = _member_role(s, study.id, user.id)
    if role is None:
        raise Forbidden(f"you are not a member of study {study.id}: ask its owner to add you")
    if RANK[role] < RANK[need]:
        raise Forbidden(f"study {study.id}: your role is {role}; this needs {need} or above")
    return role


def require(db: Database | Session, user: Actor, study_id: int, need: Need = "viewer") -> str:
    """Refuse unless ``user`` may act at level ``need`` in the study; the role it acts with
    ("owner", "experimenter", "viewer" or "admin")."""
    with _reading(db) as s:
        study = s.get(Study, study_id)
        if study is None:
            raise NotFound(f"study {study_id} not found")
        return _check(s, user, study, need)


# -- the same check for what lives inside a study ------------------------------------------------


def require_session(
    db: Database | Session, user: Actor, session_id: int, need: Need = "viewer"
) -> int:
    """:func:`require` for the session's study; the study id."""
    with _reading(db) as s:
        study_id = s.scalar(select(StudySession.study_id).where(StudySession.id == session_id))
        if study_id is None:
            raise NotFound(f"session {session_id} not found")
        require(s, user, study_id, need)
        return study_id


def require_episode(
    db: Database | Session, user: Actor, episode_id: int, need: Need = "viewer"
) -> int:
    """:func:`require` for the episode's study; the study id."""
    with _reading(db) as s:
        study_id = s.scalar(select(Episode.study_id).where(Episode.id == episode_id))
        if study_id is None:
            raise NotFound(f"episode {episode_id} not found")
        require(s, user, study_id, need)
        return study_id


def require_participant(
    db: Database | Session, user: Actor, participant_id: int, need: Need = "viewer"
) -> list[int]:
    """:func:`require` for every study the participant has a session in (changing a
    participant changes each of them); the study ids. A participant in no study is an
    admin's to change."""
    with _reading(db) as s:
        if s.get(Participant, participant_id) is None:
            raise NotFound(f"participant {participant_id} not found")
        ids = sorted(
            set(
                s.scalars(
                    select(StudySession.study_id).where(
                        StudySession.participant_id == participant_id
                    )
                )
            )
        )
        if not ids and user.role != "admin":
            raise Forbidden(f"participant {participant_id} is in no study: only an admin may")
        for study_id in ids:
            require(s, user, study_id, need)
        return ids


def require_training(db: Database | Session, user: Actor, study_id: int) -> str:
    """Training a BC model on a study reads it and writes nothing into it: an experimenter
    of the study may, and on published data every logged-in user may."""
    with _reading(db) as s:
        study = s.get(Study, study_id)
        if study is None:
            raise NotFound(f"study {study_id} not found")
        return _check(s, user, study, "viewer" if study.source is not None else "experimenter")


def require_job(
    db: Database | Session, user: Actor, job_id: int, need: Literal["viewer", "train"]
) -> None:
    """Read a job (``viewer`` of its study) or change it (``train``: cancel, retry). A lab
    study's experimenters change its jobs; on published data, where anyone may train, a job
    is its requester's (and an admin's). A job of no study is an admin's."""
    with _reading(db) as s:
        job = s.get(Job, job_id)
        if job is None:
            raise NotFound(f"job {job_id} not found")
        study_id = (job.params or {}).get("study_id")
        study = s.get(Study, study_id) if isinstance(study_id, int) else None
        if study is None:  # a job of no study, or its study was deleted
            if user.role != "admin":
                raise Forbidden(f"job {job_id} belongs to no study: only an admin may")
            return
        if need == "viewer":
            _check(s, user, study, "viewer")
        elif study.source is None:
            _check(s, user, study, "experimenter")
        else:
            owner = job_queue.owner_of(job.params)
            if user.role != "admin" and owner != user.username:
                raise Forbidden(
                    f"job {job_id} is {owner or 'no one'}'s: on published data only its "
                    "requester or an admin may change it"
                )


# -- lists ----------------------------------------------------------------------------------------


def visible_study_ids(db: Database | Session, user: Actor) -> set[int] | None:
    """The studies ``user`` may read: those they are a member of and the published ones;
    None for an admin (every study)."""
    if user.role == "admin":
        return None
    with _reading(db) as s:
        published = set(s.scalars(select(Study.id).where(Study.source.is_not(None))))
        mine = set(s.scalars(select(StudyMember.study_id).where(StudyMember.user_id == user.id)))
        return published | mine


def only_visible(
    db: Database | Session,
    user: Actor,
    rows: Iterable[dict[str, Any]],
    key: str | Callable[[dict[str, Any]], Any] = "id",
) -> list[dict[str, Any]]:
    """The rows whose study id (the field ``key``, or what ``key`` finds in the row) ``user``
    may read; a row without one only for an admin."""
    ids = visible_study_ids(db, user)
    if ids is None:
        return list(rows)
    study_of = key if callable(key) else (lambda r: r.get(key))
    return [r for r in rows if study_of(r) in ids]


def job_row_study(job: dict[str, Any]) -> Any:
    """The study id in a job's dict (its parameters), for :func:`only_visible`."""
    return (job.get("params") or {}).get("study_id")


# -- members ---------------------------------------------------------------------------------------


def _member_out(m: StudyMember, username: str) -> dict[str, Any]:
    return {
        "study_id": m.study_id,
        "user_id": m.user_id,
        "username": username,
        "role": m.role,
        "added_at": m.added_at.isoformat() if m.added_at else None,
    }


def list_members(db: Database, study_id: int) -> list[dict[str, Any]]:
    """The study's members, owners first."""
    with db.read() as s:
        rows = s.execute(
            select(StudyMember, User.username)
            .join(User, User.id == StudyMember.user_id)
            .where(StudyMember.study_id == study_id)
        ).all()
        out = [_member_out(m, name) for m, name in rows]
    return sorted(out, key=lambda m: (-RANK[m["role"]], m["username"]))


def _owners(s: Session, study_id: int) -> int:
    return int(
        s.scalar(
            select(func.count())
            .select_from(StudyMember)
            .where(StudyMember.study_id == study_id, StudyMember.role == "owner")
        )
        or 0
    )


def set_member(
    db: Database, study_id: int, username: str, role: str, actor: str
) -> tuple[dict[str, Any], bool]:
    """Add ``username`` to the study with ``role``, or change their role; (member, created).
    The last owner cannot step down (a study keeps someone who manages it)."""
    if role not in STUDY_ROLES:
        raise Invalid(f"role: one of {', '.join(STUDY_ROLES)}, got {role!r}")
    with db.write() as s:
        if s.get(Study, study_id) is None:
            raise NotFound(f"study {study_id} not found")
        user = s.scalar(select(User).where(User.username == username))
        if user is None:
            raise NotFound(f"user {username!r} not found")
        m = s.get(StudyMember, (study_id, user.id))
        created = m is None
        if m is None:
            m = StudyMember(study_id=study_id, user_id=user.id, role=role)
            s.add(m)
            action, details = "member_added", {"user": username, "role": role}
        else:
            if m.role == "owner" and role != "owner" and _owners(s, study_id) == 1:
                raise Conflict(f"{username} is the last owner of study {study_id}: add another")
            action, details = "member_role_changed", {"user": username, "was": m.role, "role": role}
            m.role = role
        s.flush()
        audit.record(s, actor, action, f"study:{study_id}", details)
        return _member_out(m, username), created


def remove_member(db: Database, study_id: int, user_id: int, actor: str) -> None:
    with db.write() as s:
        m = s.get(StudyMember, (study_id, user_id))
        if m is None:
            raise NotFound(f"user {user_id} is not a member of study {study_id}")
        if m.role == "owner" and _owners(s, study_id) == 1:
            raise Conflict(f"user {user_id} is the last owner of study {study_id}: add another")
        user = s.get(User, user_id)
        s.delete(m)
        audit.record(
            s,
            actor,
            "member_removed",
            f"study:{study_id}",
            {"user": user.username if user else user_id, "was": m.role},
        )
