"""Read-side queries shared by the API, the exports and the analyses."""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from sqlalchemy import Select, func, select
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

    @property
    def subject_number(self) -> int | None:
        """N of ``subject_N`` for published participants."""
        m = re.search(r"subject_(\d+)$", self.participant_ref or "")
        return int(m.group(1)) if m else None

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def episode_query() -> Select:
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


def _info(row) -> EpisodeInfo:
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
    )


def list_episodes(
    s: Session,
    study_id: int | None = None,
    participant: str | None = None,
    condition: str | None = None,
    offset: int = 0,
    limit: int | None = None,
) -> tuple[list[EpisodeInfo], int]:
    q = episode_query()
    if study_id is not None:
        q = q.where(Episode.study_id == study_id)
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
    return steps_to_arrays(
        list(s.scalars(select(Step).where(Step.episode_id == episode_id).order_by(Step.t))), fields
    )


def steps_to_arrays(steps: list[Step], fields: Sequence[str] = STEP_ARRAYS) -> dict:
    out: dict[str, np.ndarray | None] = {}
    for f in fields:
        vals = [getattr(st, f) for st in steps]
        out[f] = None if not vals or any(v is None for v in vals) else np.asarray(vals, float)
    out["t"] = np.asarray([st.t for st in steps], dtype=int)
    out["timestamp"] = (
        np.asarray([st.timestamp for st in steps], float)
        if steps and all(st.timestamp is not None for st in steps)
        else None
    )
    return out


def iter_study_episodes(
    s: Session, study_id: int, batch: int = 50
) -> Iterator[tuple[EpisodeInfo, dict[str, np.ndarray | None]]]:
    """Episodes of a study with their arrays, a batch at a time (bounded memory)."""
    infos, _ = list_episodes(s, study_id=study_id)
    for i in range(0, len(infos), batch):
        chunk = infos[i : i + batch]
        ids = [x.id for x in chunk]
        by_ep: dict[int, list[Step]] = {x: [] for x in ids}
        for st in s.scalars(
            select(Step).where(Step.episode_id.in_(ids)).order_by(Step.episode_id, Step.t)
        ):
            by_ep[st.episode_id].append(st)
        for info in chunk:
            yield info, steps_to_arrays(by_ep[info.id])
        s.expunge_all()


def study_counts(s: Session) -> list[dict]:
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
        }
        for st in studies
    ]
