"""Read-side queries shared by the API, the exports and the analyses."""

from __future__ import annotations

import json
import re
from collections.abc import Collection, Iterator, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import Select, String, func, select, type_coerce
from sqlalchemy.orm import Session

from app.storage.models import (
    STEP_ARRAYS,
    Episode,
    Participant,
    Section,
    Step,
    Study,
    StudySession,
    Trial,
)


@dataclass
class EpisodeInfo:
    id: int
    study_id: int
    participant_id: int
    participant_code: str
    participant_ref: str | None
    participant_excluded: bool
    session_id: int
    section_id: int
    section_position: int
    condition: str
    block: int | None
    trial_id: int
    trial_position: int
    n_steps: int
    step_period: float
    content_hash: str | None
    incomplete: bool
    excluded: bool
    excluded_reason: str | None
    flags: list[str]
    source: str | None
    mode_info: dict[str, Any] | None = None
    created_at: datetime | None = None
    ended_at: datetime | None = None

    @property
    def subject_number(self) -> int | None:
        """N of ``subject_N`` for published participants."""
        m = re.search(r"subject_(\d+)$", self.participant_ref or "")
        return int(m.group(1)) if m else None

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def episode_query() -> Select[*tuple[Any, ...]]:
    return (
        select(
            Episode,
            Participant.id,
            Participant.code,
            Participant.external_ref,
            Participant.excluded,
            StudySession.id,
            Section.id,
            Section.position,
            Section.condition,
            Section.block,
            Trial.id,
            Trial.position,
        )
        .join(Trial, Episode.trial_id == Trial.id)
        .join(Section, Trial.section_id == Section.id)
        .join(StudySession, Section.session_id == StudySession.id)
        .join(Participant, StudySession.participant_id == Participant.id)
    )


def _info(row: Sequence[Any]) -> EpisodeInfo:
    ep = row[0]
    return EpisodeInfo(
        id=ep.id,
        study_id=ep.study_id,
        participant_id=row[1],
        participant_code=row[2],
        participant_ref=row[3],
        participant_excluded=row[4],
        session_id=row[5],
        section_id=row[6],
        section_position=row[7],
        condition=row[8],
        block=row[9],
        trial_id=row[10],
        trial_position=row[11],
        n_steps=ep.n_steps,
        step_period=ep.step_period,
        content_hash=ep.content_hash,
        incomplete=ep.incomplete,
        excluded=ep.excluded,
        excluded_reason=ep.excluded_reason,
        flags=list(ep.flags or []),
        source=ep.source,
        mode_info=ep.mode_info,
        created_at=ep.created_at,
        ended_at=ep.ended_at,
    )


def list_episodes(
    s: Session,
    study_id: int | None = None,
    participant: str | None = None,
    condition: str | None = None,
    offset: int = 0,
    limit: int | None = None,
    study_ids: Collection[int] | None = None,
) -> tuple[list[EpisodeInfo], int]:
    """``study_ids``, when given, limits the list to those studies (the ones a user may see)."""
    q = episode_query()
    if study_id is not None:
        q = q.where(Episode.study_id == study_id)
    if study_ids is not None:
        q = q.where(Episode.study_id.in_(list(study_ids)))
    if participant is not None:
        q = q.where(Participant.code == participant)
    if condition is not None:
        # "diversion" matches every diversion:RBF-k; a full condition matches itself.
        q = q.where((Section.condition == condition) | Section.condition.like(f"{condition}:%"))
    total = s.scalar(select(func.count()).select_from(q.subquery()))
    q = q.order_by(Participant.id, Section.position, Trial.position, Episode.id).offset(offset)
    if limit is not None:
        q = q.limit(limit)
    return [_info(r) for r in s.execute(q)], int(total or 0)


def get_episode_info(s: Session, episode_id: int) -> EpisodeInfo | None:
    row = s.execute(episode_query().where(Episode.id == episode_id)).first()
    return _info(row) if row else None


def episode_arrays(
    s: Session, episode_id: int, fields: Sequence[str] = STEP_ARRAYS
) -> dict[str, np.ndarray | None]:
    """The step arrays of one episode, (n_steps, dim) float64; None where never recorded."""
    return load_step_arrays(s, [episode_id], fields)[episode_id]


def load_step_arrays(
    s: Session, episode_ids: Sequence[int], fields: Sequence[str] = STEP_ARRAYS
) -> dict[int, dict[str, np.ndarray | None]]:
    """Step arrays of several episodes in one query.

    The JSON cells are fetched as text (no ORM objects, no JSON decoding per cell) and each
    field of an episode is decoded with one ``json.loads`` of the joined cells: the analyses
    read tens of thousands of cells, and per-cell decoding dominated their time. PostgreSQL's
    driver may hand back decoded lists instead; both are handled.
    """
    cols = [type_coerce(getattr(Step, f), String) for f in fields]
    rows: dict[int, list[Any]] = {eid: [] for eid in episode_ids}
    q = (
        select(Step.episode_id, Step.t, Step.timestamp, *cols)
        .where(Step.episode_id.in_(list(episode_ids)))
        .order_by(Step.episode_id, Step.t)
    )
    for row in s.execute(q):
        rows[row[0]].append(row)
    out: dict[int, dict[str, np.ndarray | None]] = {}
    for eid, rs in rows.items():
        arrays: dict[str, np.ndarray | None] = {}
        for j, f in enumerate(fields, start=3):
            cells = [r[j] for r in rs]
            # A step without the array holds SQL NULL or JSON null, depending on how it was
            # written; either makes the episode's array absent.
            if not cells or any(c is None or c == "null" for c in cells):
                arrays[f] = None
            elif isinstance(cells[0], str):
                arrays[f] = np.asarray(json.loads("[" + ",".join(cells) + "]"), float)
            else:
                arrays[f] = np.asarray(cells, float)
        arrays["t"] = np.asarray([r[1] for r in rs], dtype=int)
        ts = [r[2] for r in rs]
        arrays["timestamp"] = (
            np.asarray(ts, float) if ts and all(v is not None for v in ts) else None
        )
        out[eid] = arrays
    return out


def load_step_timings(
    s: Session, episode_ids: Sequence[int]
) -> dict[int, list[dict[str, float] | None]]:
    """Per episode, each step's control-loop timings in step order (app.domain.timing; ms),
    None for a step recorded without them (an import, a screening)."""
    out: dict[int, list[dict[str, float] | None]] = {eid: [] for eid in episode_ids}
    q = (
        select(Step.episode_id, type_coerce(Step.timings, String))
        .where(Step.episode_id.in_(list(episode_ids)))
        .order_by(Step.episode_id, Step.t)
    )
    for eid, raw in s.execute(q):
        value = json.loads(raw) if isinstance(raw, str) else raw
        out[eid].append(value or None)
    return out


def iter_study_episodes(
    s: Session, study_id: int, batch: int = 50
) -> Iterator[tuple[EpisodeInfo, dict[str, np.ndarray | None]]]:
    """Episodes of a study with their arrays, a batch at a time (bounded memory)."""
    infos, _ = list_episodes(s, study_id=study_id)
    for i in range(0, len(infos), batch):
        chunk = infos[i : i + batch]
        arrays = load_step_arrays(s, [x.id for x in chunk])
        for info in chunk:
            yield info, arrays[info.id]


def study_counts(s: Session) -> list[dict[str, Any]]:
    studies = list(s.scalars(select(Study).order_by(Study.id)))
    n_part = dict(
        s.execute(
            select(StudySession.study_id, func.count(StudySession.id)).group_by(
                StudySession.study_id
            )
        ).all()
    )
    n_ep = dict(
        s.execute(select(Episode.study_id, func.count(Episode.id)).group_by(Episode.study_id)).all()
    )
    return [
        {
            "id": st.id,
            "name": st.name,
            "kind": st.kind,
            "task": st.task,
            "source": st.source,
            "participants": int(n_part.get(st.id, 0)),
            "episodes": int(n_ep.get(st.id, 0)),
            "created_at": st.created_at.isoformat() if st.created_at else None,
            "archived": st.archived,
        }
        for st in studies
    ]
