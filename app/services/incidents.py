"""What interrupts a session besides the runner's own actions: the emergency stop and its
release (who, from which address and page), the controller out of reach while a session runs
and the controller coming back (restarted or not). Each is audited on ``session:<id>``, so the
session's timeline (app.services.timeline) and its row in sessions.csv tell it.

Which session an e-stop concerns and what its release must confirm: app.storage.estop (the
controller audits the e-stops pressed on its own live page by the same rules).
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.services import runner
from app.services.errors import Conflict, ServiceError
from app.storage import audit
from app.storage import estop as estops
from app.storage.audit import as_utc
from app.storage.db import Database
from app.storage.models import AuditEvent, StudySession

LOST = "controller_lost"
BACK = "controller_back"
# Session statuses during which a controller out of reach is part of the session's story.
LIVE_STATUSES = ("running", "paused")
# Every action this module (and the controller) audits on a session.
ACTIONS = (estops.ESTOP, estops.RELEASE, LOST, BACK, estops.RESTARTED)


def _where(client: str | None, page: str | None, via: str) -> dict[str, Any]:
    out: dict[str, Any] = {"via": via}
    if client:
        out["client"] = client
    if page:
        out["page"] = page
    return out


def _current_trial(db: Database, session_id: int) -> str | None:
    """The trial the session's runner is at ("1.2 (normal:RBF-1)"), or None."""
    try:
        step = runner.session_view(db, session_id)["step"]
    except ServiceError:
        return None
    t = step.get("trial")
    if not t:
        return None
    return f"{t['section_position']}.{t['trial_position']} ({t['condition']})"


def estop_pressed(
    db: Database,
    actor: str,
    episode_id: int | None,
    page_session_id: int | None,
    client: str | None = None,
    page: str | None = None,
) -> int | None:
    """Audit an e-stop the web server forwarded (after forwarding it: stopping comes first).
    It concerns the session of the episode it stopped, else the session whose page sent it;
    returns that session's id (None: no session known)."""
    with db.read() as s:
        place = estops.episode_place(s, episode_id) if episode_id is not None else None
        if (
            place is None
            and page_session_id is not None
            and s.get(StudySession, page_session_id) is None
        ):
            page_session_id = None
    if place is not None:
        sid: int | None = place[0]
        trial: str | None = place[1]
    else:
        sid = page_session_id
        trial = _current_trial(db, sid) if sid is not None else None
    details = _where(client, page, "web app")
    if episode_id is not None:
        details["episode_id"] = episode_id
    if trial:
        details["trial"] = trial
    with db.write() as s:
        audit.record(s, actor, estops.ESTOP, estops.session_target(sid), details)
    return sid


def concerned(db: Database) -> dict[str, Any] | None:
    """The session the engaged e-stop was pressed during (participant, study, trial, who
    pressed it and when), or None."""
    with db.read() as s:
        return estops.concerned_session(s)


def check_release(db: Database, confirm_session_id: int | None) -> None:
    """Conflict (in words) unless the release confirms the session the e-stop concerns."""
    with db.read() as s:
        why = estops.release_refusal(s, confirm_session_id)
    if why:
        raise Conflict(why)


def estop_released(
    db: Database,
    actor: str,
    client: str | None = None,
    page: str | None = None,
    confirmed: int | None = None,
) -> int | None:
    """Audit a release the web server forwarded, on the session the e-stop concerned."""
    with db.write() as s:
        label = estops.concerned_session(s)
        sid = label["session_id"] if label else None
        details = _where(client, page, "web app")
        if confirmed is not None:
            details["confirmed_session"] = confirmed
        audit.record(s, actor, estops.RELEASE, estops.session_target(sid), details)
    return sid


def _last_reach(s: Session, session_id: int) -> AuditEvent | None:
    return s.scalar(
        select(AuditEvent)
        .where(AuditEvent.target == f"session:{session_id}", AuditEvent.action.in_((LOST, BACK)))
        .order_by(AuditEvent.id.desc())
        .limit(1)
    )


# The controller process each session's page last reached, per database: a loss is told with
# it, so that coming back as another process reads as a restart. (A page's stream that starts
# while the controller is down has not reached it: this server's memory has.)
_seen_boot: dict[tuple[str, int], str] = {}


def controller_lost(
    db: Database, session_id: int, boot_id: str | None, why: str, actor: str
) -> bool:
    """The controller could not be reached while ``session_id`` runs: audited once per loss
    (the page's stream retries every few seconds). True when this call recorded it."""
    boot_id = boot_id or _seen_boot.get((db.url, session_id))
    with db.read() as s:
        # The page's stream retries every few seconds while the controller is down: a read,
        # not a write (the database's write lock), answers all but the first.
        sess = s.get(StudySession, session_id)
        last = _last_reach(s, session_id)
        if sess is None or sess.status not in LIVE_STATUSES or (last and last.action == LOST):
            return False
    with db.write() as s:
        sess = s.get(StudySession, session_id)
        if sess is None or sess.status not in LIVE_STATUSES:
            return False
        last = _last_reach(s, session_id)
        if last is not None and last.action == LOST:
            return False
        details: dict[str, Any] = {"error": why[:200]}
        if boot_id:
            details["boot_id"] = boot_id
        audit.record(s, actor, LOST, f"session:{session_id}", details)
        return True


def controller_reached(db: Database, session_id: int, boot_id: str | None, actor: str) -> bool:
    """The controller answers again after a loss of ``session_id``: audited with whether it is
    another process now (restarted). True when this call recorded it."""
    if boot_id:
        _seen_boot[(db.url, session_id)] = boot_id
    with db.read() as s:
        last = _last_reach(s, session_id)
        if last is None or last.action != LOST:
            return False
    with db.write() as s:
        last = _last_reach(s, session_id)
        if last is None or last.action != LOST:
            return False
        before = (last.details or {}).get("boot_id")
        # A new process that found this session's episode cut off said so itself.
        reported = s.scalar(
            select(AuditEvent.id).where(
                AuditEvent.target == f"session:{session_id}",
                AuditEvent.action == estops.RESTARTED,
                AuditEvent.id > last.id,
            )
        )
        restarted = reported is not None or bool(boot_id and before and boot_id != before)
        audit.record(
            s, actor, BACK, f"session:{session_id}", {"restarted": restarted, "boot_id": boot_id}
        )
        return True


SESSION_COLUMNS = (
    "estops",
    "estop_releases",
    "controller_losses",
    "controller_restarts",
    "episodes_cut_off",
)


def session_incidents(s: Session, session_ids: list[int]) -> dict[int, dict[str, Any]]:
    """Per session, the sessions.csv columns of its interruptions (see export_schema)."""
    out: dict[int, dict[str, Any]] = {
        sid: {"estops": 0, "estop_releases": "", "controller_losses": 0, "controller_restarts": 0,
              "episodes_cut_off": ""}
        for sid in session_ids
    }  # fmt: skip
    if not session_ids:
        return out
    releases: dict[int, list[str]] = defaultdict(list)
    cut: dict[int, list[str]] = defaultdict(list)
    # The session page seeing the controller come back as another process and that process
    # reporting the episode it found cut off are one restart: counted by the process's id.
    restarts: dict[int, set[str]] = defaultdict(set)
    for ev in s.scalars(
        select(AuditEvent)
        .where(
            AuditEvent.target.in_([f"session:{sid}" for sid in session_ids]),
            AuditEvent.action.in_(ACTIONS),
        )
        .order_by(AuditEvent.id)
    ):
        sid = estops.target_session(ev.target)
        if sid is None:
            continue
        d = ev.details or {}
        row = out[sid]
        if ev.action == estops.ESTOP:
            row["estops"] += 1
        elif ev.action == estops.RELEASE:
            where = d.get("client") or d.get("via") or "?"
            releases[sid].append(f"{ev.actor} from {where} at {as_utc(ev.at):%H:%M:%S}")
        elif ev.action == LOST:
            row["controller_losses"] += 1
        elif ev.action == BACK and d.get("restarted"):
            restarts[sid].add(str(d.get("boot_id") or f"event {ev.id}"))
        elif ev.action == estops.RESTARTED:
            restarts[sid].add(str(d.get("boot_id") or f"event {ev.id}"))
            cut[sid] += [str(e) for e in d.get("episodes_cut_off", [])]
    for sid, xs in releases.items():
        out[sid]["estop_releases"] = "; ".join(xs)
    for sid, boots in restarts.items():
        out[sid]["controller_restarts"] = len(boots)
    for sid, xs in cut.items():
        out[sid]["episodes_cut_off"] = ";".join(xs)
    return out
