"""One participant's session as a timeline: what happened when, and for how long.

Built from the rows and the audit trail, never from a log of its own: the runner already
audits every action (``session_<kind>`` events on ``session:<id>``), the recorder stamps each
episode's start and end, and every rating row has its time. So the timeline of a session run
before this module existed is as complete as a new one.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import select

from app.services import incidents
from app.services.errors import NotFound
from app.storage.audit import as_utc
from app.storage.db import Database
from app.storage.models import AuditEvent, Episode, Rating, Section, StudySession, Trial

# The audit actions of the runner in the experimenter's words; the episodes and ratings come
# from their own rows (which hold their times and lengths), so their audit twins are skipped.
ACTION_LABELS = {
    "participant_added": "participant added",
    "session_consent": "consent recorded",
    "session_pause": "paused",
    "session_resume": "resumed",
    "session_continue_after_break": "break over",
    "session_open_rating": "rating opened on the tablet",
    "session_open_questionnaire": "questionnaire opened on the tablet",
    "session_close_questionnaire": "questionnaire closed",
    "session_redo": "trial to be redone",
    "session_skip": "trial skipped",
    "session_end_early": "session ended early",
    "session_finish": "session finished",
    "tablet_paired": "tablet paired",
    "tablet_revoked": "tablet link revoked",
    # The interruptions (app.services.incidents, the controller's own for its live page).
    "estop": "e-stop pressed",
    "estop_release": "e-stop released",
    "controller_lost": "controller not reachable",
    "controller_back": "controller reachable again",
    "controller_restarted": "controller restarted",
}
# An interruption's end, and the event that began it: its "lasted" is the time between.
_ENDS = {"estop_release": "estop", "controller_back": "controller_lost"}


def _incident(action: str, actor: str, details: dict[str, Any]) -> tuple[str, str]:
    """An interruption's label and its details in words: who, from where, what it cut."""
    what = ACTION_LABELS[action]
    if action == "controller_back" and details.get("restarted"):
        what = "controller restarted"
    notes: list[str] = []
    if action in ("estop", "estop_release"):
        where = details.get("client") or ""
        if details.get("page"):
            where = f"{where} ({details['page']})".strip()
        notes.append(f"by {actor}" + (f" from {where}" if where else ""))
        if details.get("via") and details["via"] != "web app":
            notes.append(f"on the {details['via']}")
        if details.get("trial"):
            notes.append(f"during trial {details['trial']}")
        if details.get("episode_id") is not None:
            notes.append(f"episode #{details['episode_id']} stopped (incomplete)")
    elif action == "controller_lost" and details.get("error"):
        notes.append(str(details["error"]))
    elif action == "controller_restarted":
        cut = details.get("episodes_cut_off") or []
        notes += [f"episode #{e} cut off (incomplete)" for e in cut]
    return what, ", ".join(notes)


@dataclass(frozen=True)
class TimelineEvent:
    at: datetime
    what: str
    detail: str
    # How long the thing itself lasted (an episode's recording, a pause, a break); None for
    # an instant.
    duration_s: float | None = None
    # Time since the event before it: the gaps an experimenter asks about ("how long did the
    # participant take to rate?").
    since_previous_s: float | None = None


@dataclass(frozen=True)
class Timeline:
    session_id: int
    study_id: int
    status: str
    events: list[TimelineEvent]
    # From the first event to the last (or to the finish): the session's wall-clock length.
    total_s: float | None


def _detail(action: str, details: dict[str, Any]) -> str:
    if action == "tablet_revoked":
        n = int(details.get("n") or 0)
        return f"{n} link{'s' if n != 1 else ''} revoked: that tablet can no longer rate"
    # Every action carries the rating item's default; it means something only when opening one.
    keep = {
        k: v
        for k, v in details.items()
        if k not in ("kind", "trial") and (k != "item" or action == "session_open_rating")
    }
    return ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in keep.items())


def _episode_item(
    ep: Episode, sec_pos: int, condition: str, trial_pos: int, cut_off: set[int]
) -> tuple[datetime, str, str, float | None]:
    start = as_utc(ep.created_at)
    end = as_utc(ep.ended_at) if ep.ended_at else None
    notes = [f"#{ep.id}", f"section {sec_pos} ({condition})", f"trial {trial_pos}"]
    flags = ep.flags or []
    if ep.incomplete and end is not None:
        notes.append("incomplete: stopped by the e-stop" if "estopped" in flags else "incomplete")
    if ep.excluded:
        notes.append(f"excluded: {ep.excluded_reason or 'no reason given'}")
    if end is None:
        # Imported episodes were recorded elsewhere and carry no end time; the controller's
        # own ones have none while recording, or when the controller was lost meanwhile.
        if ep.source and not ep.source.startswith("controller"):
            notes.append("imported")
        elif ep.id in cut_off:
            notes.append("cut off: the controller was lost (incomplete)")
        elif ep.incomplete:
            notes.append("still recording, or cut off (incomplete)")
    length = (end - start).total_seconds() if end else ep.n_steps * ep.step_period or None
    return start, "episode recorded", ", ".join(notes), length


def _rating_item(r: Rating) -> tuple[datetime, str, str, float | None]:
    # Questionnaire answers are rating rows without an episode.
    what = "rating" if r.episode_id is not None else "questionnaire answer"
    what = f"{what} changed" if r.supersedes_id else what
    detail = f"{r.item} {r.value} of {r.scale_max}"
    if r.episode_id is not None:
        detail += f" for episode #{r.episode_id}"
    return as_utc(r.created_at), what, f"{detail} ({r.source})", None


def session_timeline(db: Database, session_id: int) -> Timeline:
    """Every event of one session in order, with durations.

    The order is the audit trail's (its ids are the order things were written; its times have
    whole seconds only): an episode is placed at its ``recording_started`` event and a rating
    at its ``rating`` event, with their rows' own, finer times. Rows the trail does not name
    (imported data) are merged in by their time.
    """
    with db.read() as s:
        sess = s.get(StudySession, session_id)
        if sess is None:
            raise NotFound(f"session {session_id} not found")
        # The episodes a restarted controller reported unfinished (app.storage.estop).
        cut_off: set[int] = set()
        for d in s.scalars(
            select(AuditEvent.details).where(
                AuditEvent.target == f"session:{session_id}",
                AuditEvent.action == "controller_restarted",
            )
        ):
            cut_off.update(int(e) for e in (d or {}).get("episodes_cut_off", []))
        episodes = {
            ep.id: _episode_item(ep, sec_pos, condition, trial_pos, cut_off)
            for ep, sec_pos, condition, trial_pos in s.execute(
                select(Episode, Section.position, Section.condition, Trial.position)
                .join(Trial, Trial.id == Episode.trial_id)
                .join(Section, Section.id == Trial.section_id)
                .where(Section.session_id == session_id)
                .order_by(Episode.id)
            ).all()
        }
        ratings = {
            r.id: _rating_item(r)
            for r in s.scalars(
                select(Rating).where(Rating.session_id == session_id).order_by(Rating.id)
            )
        }
        anchored: list[tuple[datetime, str, str, float | None]] = []
        pause_start: datetime | None = None
        began: dict[str, datetime] = {}
        for ev in s.scalars(
            select(AuditEvent)
            .where(AuditEvent.target == f"session:{session_id}")
            .order_by(AuditEvent.id)
        ):
            details = dict(ev.details or {})
            if ev.action == "recording_started":
                item = episodes.pop(details.get("episode_id", -1), None)
                if item is not None:
                    anchored.append(item)
                continue
            if ev.action == "rating":
                item = ratings.pop(details.get("rating_id", -1), None)
                if item is not None:
                    anchored.append(item)
                continue
            label = ACTION_LABELS.get(ev.action)
            if label is None or (ev.action == "tablet_revoked" and not details.get("n")):
                continue  # (pairing revokes the links before it, often none)
            at = as_utc(ev.at)
            duration: float | None = None
            if ev.action in incidents.ACTIONS:
                if ev.action in _ENDS.values():
                    began.setdefault(ev.action, at)
                start = began.pop(_ENDS[ev.action], None) if ev.action in _ENDS else None
                if start is not None:
                    duration = max(0.0, (at - start).total_seconds())
                what, text = _incident(ev.action, ev.actor, details)
                anchored.append((at, what, text, duration))
                continue
            if ev.action == "session_pause":
                pause_start = at
            elif ev.action == "session_resume" and pause_start is not None:
                duration, pause_start = max(0.0, (at - pause_start).total_seconds()), None
            elif ev.action == "session_consent" and sess.consent_version:
                details = {"version": sess.consent_version}
            text = _detail(ev.action, details)
            if ev.action == "session_finish" and details.get("reason"):
                # The only reason a finish takes: the questionnaire was left unanswered.
                text = f"questionnaire not answered, reason: {details['reason']}"
            anchored.append((at, label, text, duration))
        finished = as_utc(sess.ended_at) if sess.ended_at else None
        study_id, status = sess.study_id, sess.status
    # The rows no event names go in by time, before the first later event.
    loose = sorted([*episodes.values(), *ratings.values()], key=lambda e: e[0])
    merged: list[tuple[datetime, str, str, float | None]] = []
    for item in anchored:
        while loose and loose[0][0] < item[0]:
            merged.append(loose.pop(0))
        merged.append(item)
    merged += loose
    events: list[TimelineEvent] = []
    prev: datetime | None = None
    for at, what, detail, duration in merged:
        # Audit times are cut to the second: a row a moment before can look later.
        gap = max(0.0, (at - prev).total_seconds()) if prev is not None else None
        if what == ACTION_LABELS["session_continue_after_break"]:
            # The break began with whatever came last before it (the section's last rating).
            duration = gap
        events.append(TimelineEvent(at, what, detail, duration, gap))
        prev = at
    total = None
    if events:
        last = finished or max(e.at for e in events)
        total = max(0.0, (last - events[0].at).total_seconds())
    return Timeline(session_id, study_id, status, events, total)


def fmt_duration(seconds: float | None) -> str:
    """``1 h 02 min``, ``3 min 07 s``, ``4.2 s``; empty for None."""
    if seconds is None:
        return ""
    if seconds < 60:
        return f"{seconds:.1f} s"
    m, sec = divmod(round(seconds), 60)
    if m < 60:
        return f"{m} min {sec:02d} s"
    h, m = divmod(m, 60)
    return f"{h} h {m:02d} min"
