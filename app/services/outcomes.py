"""A study's outcome data as rows: Likert ratings of episodes and questionnaire answers.

One query each, shared by the REST API, the Ratings tab and every export, so a rating is
described the same way wherever it leaves the system. A rating with an episode is a trial's
rating; one without is an end-of-session questionnaire answer (``item`` = ``block.N``).

A changed answer is a new row superseding the earlier one (app.services.ratings). Both are
listed, each with ``supersedes_id`` and ``superseded_by``; every mean, table and test uses
only the effective rows (``superseded_by`` empty): one per (episode, item) or per item.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, aliased

from app.domain.questionnaires import item as questionnaire_item
from app.storage.audit import as_utc
from app.storage.models import Episode, Participant, Rating, Section, StudySession, Trial


@dataclass
class RatingRow:
    rating_id: int
    participant: str
    session_id: int
    episode_id: int
    section_position: int
    condition: str
    block: int | None
    trial: int
    item: str
    value: int
    scale_min: int
    scale_max: int
    submitted_at: str | None
    source: str
    source_ref: str | None
    client_request_id: str
    episode_excluded: bool
    episode_incomplete: bool
    participant_excluded: bool
    supersedes_id: int | None = None
    superseded_by: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class AnswerRow:
    rating_id: int
    participant: str
    session_id: int
    block: str
    item: str
    item_left: str | None
    item_right: str | None
    item_version: str | None
    reversed: bool | None
    value: int
    scale_min: int
    scale_max: int
    submitted_at: str | None
    source: str
    source_ref: str | None
    client_request_id: str
    participant_excluded: bool
    supersedes_id: int | None = None
    superseded_by: int | None = None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _iso(at: datetime | None) -> str | None:
    # Whole seconds in UTC with a Z: the exports' datetime convention (export_schema).
    return as_utc(at).strftime("%Y-%m-%dT%H:%M:%SZ") if at is not None else None


def _superseding(s: Session, ids: list[int]) -> dict[int, int]:
    """superseded rating id -> the id of the row replacing it, for ``ids``."""
    out: dict[int, int] = {}
    for i in range(0, len(ids), 500):
        chunk = ids[i : i + 500]
        for new, old in s.execute(
            select(Rating.id, Rating.supersedes_id).where(Rating.supersedes_id.in_(chunk))
        ):
            if old is not None:
                out[old] = new
    return out


def rating_counts(s: Session, study_id: int, item: str | None = None) -> dict[str, int]:
    """The count of a study's ratings that every page and the API state: the ratings of its
    episodes (``item`` only, when given), a changed answer counted once, as its latest answer
    (the one the analyses use). ``changed``: the earlier answers a change replaced, kept as
    history (in no count of ratings)."""
    q = (
        select(Rating.id, Rating.supersedes_id)
        .join(Episode, Episode.id == Rating.episode_id)
        .where(Episode.study_id == study_id)
    )
    if item is not None:
        q = q.where(Rating.item == item)
    rows = s.execute(q).all()
    ids = {rid for rid, _ in rows}
    replaced = {old for _, old in rows if old is not None and old in ids}
    return {"ratings": len(ids) - len(replaced), "changed": len(replaced)}


def effective(rows: list[Any]) -> list[Any]:
    """The rows no later answer supersedes (RatingRow or AnswerRow)."""
    return [r for r in rows if r.superseded_by is None]


def rating_rows(
    s: Session,
    study_id: int,
    participant: str | None = None,
    condition: str | None = None,
    item: str | None = None,
) -> list[RatingRow]:
    """Every episode rating of a study, in (participant, section, trial, rating) order."""
    q = (
        select(Rating, Participant.code, Participant.excluded, Section, Trial.position, Episode)
        .join(Episode, Episode.id == Rating.episode_id)
        .join(Trial, Trial.id == Episode.trial_id)
        .join(Section, Section.id == Trial.section_id)
        .join(StudySession, StudySession.id == Section.session_id)
        .join(Participant, Participant.id == StudySession.participant_id)
        .where(StudySession.study_id == study_id)
    )
    if participant is not None:
        q = q.where(Participant.code == participant)
    if condition is not None:
        q = q.where((Section.condition == condition) | Section.condition.like(f"{condition}:%"))
    if item is not None:
        q = q.where(Rating.item == item)
    q = q.order_by(Participant.id, Section.position, Trial.position, Rating.id)
    out = []
    for r, code, p_excl, sec, trial_pos, ep in s.execute(q):
        out.append(
            RatingRow(
                rating_id=r.id, participant=code, session_id=r.session_id,
                episode_id=ep.id, section_position=sec.position, condition=sec.condition,
                block=sec.block, trial=trial_pos, item=r.item, value=r.value,
                scale_min=r.scale_min, scale_max=r.scale_max, submitted_at=_iso(r.created_at),
                source=r.source, source_ref=r.source_ref,
                client_request_id=r.client_request_id, episode_excluded=bool(ep.excluded),
                episode_incomplete=bool(ep.incomplete), participant_excluded=bool(p_excl),
                supersedes_id=r.supersedes_id,
            )
        )  # fmt: skip
    by = _superseding(s, [r.rating_id for r in out])
    for row in out:
        row.superseded_by = by.get(row.rating_id)
    return out


def answer_rows(
    s: Session, study_id: int, participant: str | None = None, item: str | None = None
) -> list[AnswerRow]:
    """Every questionnaire answer of a study (ratings without an episode)."""
    sess = aliased(StudySession)
    q = (
        select(Rating, Participant.code, Participant.excluded)
        .join(sess, sess.id == Rating.session_id)
        .join(Participant, Participant.id == sess.participant_id)
        .where(sess.study_id == study_id, Rating.episode_id.is_(None))
    )
    if participant is not None:
        q = q.where(Participant.code == participant)
    if item is not None:
        q = q.where((Rating.item == item) | Rating.item.like(f"{item}.%"))
    q = q.order_by(Participant.id, Rating.id)
    out = []
    for r, code, p_excl in s.execute(q):
        meta: tuple[str, str | None, str | None, str | None, bool | None]
        try:
            block, it = questionnaire_item(r.item)
            meta = (block.id, it.left, it.right, block.version, it.reversed)
        except ValueError:
            # An item no block defines any more (or an imported one): kept, described as stored.
            meta = (r.item.rpartition(".")[0] or r.item, None, None, None, None)
        out.append(
            AnswerRow(
                rating_id=r.id, participant=code, session_id=r.session_id, block=meta[0],
                item=r.item, item_left=meta[1], item_right=meta[2], item_version=meta[3],
                reversed=meta[4], value=r.value, scale_min=r.scale_min, scale_max=r.scale_max,
                submitted_at=_iso(r.created_at), source=r.source, source_ref=r.source_ref,
                client_request_id=r.client_request_id, participant_excluded=bool(p_excl),
                supersedes_id=r.supersedes_id,
            )
        )  # fmt: skip
    by = _superseding(s, [a.rating_id for a in out])
    for row in out:
        row.superseded_by = by.get(row.rating_id)
    return out


def participant_condition_means(
    rows: list[RatingRow], include_excluded: bool = False
) -> dict[str, Any]:
    """participant × (condition, item) mean over that participant's rated trials.

    Excluded episodes and excluded participants are left out unless asked: the table feeds a
    paired test, which must see the same data as the results page. Superseded answers (an
    answer changed on the tablet) are always left out: the latest row of each stands.
    """
    cells: dict[str, dict[str, list[int]]] = defaultdict(lambda: defaultdict(list))
    columns: set[str] = set()
    for r in effective(rows):
        if not include_excluded and (
            r.episode_excluded or r.episode_incomplete or r.participant_excluded
        ):
            continue
        col = f"{r.condition}__{r.item}"
        cells[r.participant][col].append(r.value)
        columns.add(col)
    cols = sorted(columns)
    table = {
        p: {c: (sum(v) / len(v) if (v := by.get(c)) else None) for c in cols}
        for p, by in cells.items()
    }
    return {"columns": cols, "rows": table}


def _mean(values: Sequence[float]) -> float | None:
    return sum(values) / len(values) if values else None


def _column_order(key: tuple[str, str]) -> tuple[str, str, str]:
    # Conditions of one factor side by side: diversion:RBF-1, normal:RBF-1, diversion:RBF-2 …
    condition, item = key
    kind, _, factor = condition.partition(":")
    return (factor, kind, item)


def outcomes_summary(s: Session, study_id: int) -> dict[str, Any]:
    """The study page's Ratings section: participant × condition means of the ratings (the
    same table the paired tests use: excluded episodes and participants left out), a strip
    chart per column, and each questionnaire block's mean per participant."""
    rows = effective(rating_rows(s, study_id))
    table = participant_condition_means(rows)
    keys = {f"{r.condition}__{r.item}": (r.condition, r.item) for r in rows}
    scales = {f"{r.condition}__{r.item}": (r.scale_min, r.scale_max) for r in rows}
    columns = []
    for col in sorted(table["columns"], key=lambda c: _column_order(keys[c])):
        condition, item = keys[col]
        values = [(p, by[col]) for p, by in table["rows"].items() if by[col] is not None]
        lo, hi = scales[col]
        label = condition if len({k[1] for k in keys.values()}) == 1 else f"{condition} · {item}"
        columns.append(
            {
                "key": col,
                "condition": condition,
                "item": item,
                "label": label,
                "mean": _mean([v for _, v in values]),
                "n": len(values),
                "values": values,
                "scale": (lo, hi),
            }
        )
    answers = [a for a in effective(answer_rows(s, study_id)) if not a.participant_excluded]
    scored: dict[str, dict[str, list[int]]] = defaultdict(lambda: defaultdict(list))
    for a in answers:
        v = a.scale_min + a.scale_max - a.value if a.reversed else a.value
        scored[a.participant][a.block].append(v)
    blocks = sorted({a.block for a in answers})
    q_rows = {
        p: {b: {"mean": _mean(by.get(b, [])), "n": len(by.get(b, []))} for b in blocks}
        for p, by in scored.items()
    }
    q_means = {
        b: _mean([m for c in q_rows.values() if (m := c[b]["mean"]) is not None]) for b in blocks
    }
    counts = rating_counts(s, study_id)
    return {
        "n_ratings": counts["ratings"],
        "n_ratings_changed": counts["changed"],
        "rated_items": sorted({r.item for r in rows}),
        "columns": columns,
        "rows": table["rows"],
        "blocks": blocks,
        "q_rows": q_rows,
        "q_means": q_means,
        "q_n": {b: sum(1 for c in q_rows.values() if c[b]["n"]) for b in blocks},
        "n_answers": len(answers),
    }
