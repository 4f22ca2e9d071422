"""Import the published data set into the database, in one transaction.

The three experiments become three studies; each ``subject_N`` a participant with a session;
the published orders decide the section positions. Re-importing finds each study by its
``source`` and each episode by its content hash, so a second import changes nothing.
"""

from __future__ import annotations

import logging
import secrets
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import insert, select
from sqlalchemy.orm import Session

from app.domain import published as fmt
from app.domain.study import StudyConfig, episode_hash
from app.domain.tasks import FISTBUMP
from app.services.published_reader import PublishedDataset, PublishedEpisode, read_published
from app.storage import audit
from app.storage.db import Database
from app.storage.models import Episode, Participant, Section, Step, Study, StudySession, Trial

log = logging.getLogger(__name__)

STUDIES = {
    fmt.HUMAN_FEATURE: ("Fist-bump HBF collection (published)", "hbf_collection"),
    fmt.ROBOT_FACTOR: ("Fist-bump RBF interpretation (published)", "rbf_interpretation"),
    fmt.EVALUATION: ("Fist-bump BC evaluation (published)", "evaluation"),
}
STEP_FIELDS = ("observation", "human_hand", "joints", "robot_hand", "robot_ori")


class ImportConflict(ValueError):
    """The database already holds a different episode where the import would put one."""


@dataclass
class ImportSummary:
    # (study kind, condition) -> episodes
    created: Counter[tuple[str, str]] = field(default_factory=Counter)
    unchanged: int = 0
    warnings: list[str] = field(default_factory=list)
    study_ids: dict[str, int] = field(default_factory=dict)

    def lines(self) -> list[str]:
        out = [f"warning: {w}" for w in self.warnings]
        for (kind, cond), n in sorted(self.created.items()):
            out.append(f"{kind:20s} {cond:22s} {n:4d} episodes imported")
        out.append(f"{sum(self.created.values())} episodes imported, {self.unchanged} unchanged")
        return out


def new_participant_code() -> str:
    """Pseudonymous: random, so it tells nothing about the person or the order of arrival."""
    return "P-" + secrets.token_hex(4).upper()


def _study_config(experiment: str, data: PublishedDataset) -> StudyConfig:
    cfg = StudyConfig(order_design="published")
    if experiment == fmt.HUMAN_FEATURE:
        cfg.notes.append(
            "Guided trial → HBF mapping is not in the published data (DATA-FORMAT.md §7.2): "
            "the 5 guided trials per subject are one pool, condition 'guided'."
        )
    elif experiment == fmt.ROBOT_FACTOR:
        cfg.published_orders = {
            "factor_orders_list": data.factor_orders,
            "mode_orders_list": data.mode_orders,
        }
    else:
        cfg.published_orders = {"baseline_orders_list": data.baseline_orders}
        cfg.notes.append(
            "evaluation subject_1 wizard_of_oz has a frozen pose track (flag frozen_pose); "
            "its hand file is of unknown origin (DATA-FORMAT.md §6)."
        )
    return cfg


def import_dataset(db: Database, data: PublishedDataset, actor: str = "cli") -> ImportSummary:
    summary = ImportSummary(warnings=list(data.warnings))
    with db.write() as s:
        for experiment, (name, kind) in STUDIES.items():
            eps = data.by_experiment(experiment)
            source = f"published:{experiment}"
            study = s.scalar(select(Study).where(Study.source == source))
            if study is None:
                study = Study(
                    name=name,
                    kind=kind,
                    task=FISTBUMP.name,
                    config=_study_config(experiment, data).model_dump(),
                    source=source,
                )
                s.add(study)
                s.flush()
            summary.study_ids[kind] = study.id
            for ep in eps:
                if _import_episode(s, study, experiment, ep):
                    summary.created[(kind, ep.condition.split(":")[0])] += 1
                else:
                    summary.unchanged += 1
        log.info(
            "import of the published data by %s: %d episodes created, %d unchanged",
            actor, sum(summary.created.values()), summary.unchanged,
        )  # fmt: skip
        audit.record(
            s,
            actor,
            "import_published",
            None,
            {"created": sum(summary.created.values()), "unchanged": summary.unchanged},
        )
    return summary


def _import_episode(s: Session, study: Study, experiment: str, ep: PublishedEpisode) -> bool:
    ref = f"{experiment}/subject_{ep.subject}"
    participant = s.scalar(select(Participant).where(Participant.external_ref == ref))
    if participant is None:
        participant = Participant(code=new_participant_code(), external_ref=ref)
        s.add(participant)
        s.flush()
    sess = s.scalar(
        select(StudySession).where(
            StudySession.study_id == study.id, StudySession.participant_id == participant.id
        )
    )
    if sess is None:
        sess = StudySession(study_id=study.id, participant_id=participant.id, status="completed")
        s.add(sess)
        s.flush()
    section = s.scalar(
        select(Section).where(Section.session_id == sess.id, Section.position == ep.position)
    )
    if section is None:
        section = Section(
            session_id=sess.id, position=ep.position, condition=ep.condition, block=ep.block
        )
        s.add(section)
        s.flush()
    elif section.condition != ep.condition:
        raise ImportConflict(
            f"{ep.folder}: section {ep.position} of {ref} is {section.condition!r} in the "
            f"database but {ep.condition!r} in the files"
        )
    trial = s.scalar(
        select(Trial).where(Trial.section_id == section.id, Trial.position == ep.trial)
    )
    if trial is None:
        trial = Trial(section_id=section.id, position=ep.trial, status="done")
        s.add(trial)
        s.flush()
    digest = episode_hash({k: ep.arrays[k] for k in STEP_FIELDS})
    existing = list(s.scalars(select(Episode).where(Episode.trial_id == trial.id)))
    if any(e.content_hash == digest for e in existing):
        return False
    if existing:
        raise ImportConflict(
            f"{ep.folder} episode {ep.index_in_file + 1}: differs from the episode already "
            f"imported for {ref}, section {ep.position}, trial {ep.trial}"
        )
    n = ep.arrays["observation"].shape[0]
    episode = Episode(
        trial_id=trial.id,
        study_id=study.id,
        n_steps=n,
        step_period=FISTBUMP.step_period,
        content_hash=digest,
        flags=list(ep.flags),
        source=f"{ep.folder}#{ep.index_in_file + 1}",
    )
    s.add(episode)
    s.flush()
    rows = [
        {"episode_id": episode.id, "t": t, **{k: ep.arrays[k][t].tolist() for k in STEP_FIELDS}}
        for t in range(n)
    ]
    s.execute(insert(Step), rows)
    return True


def import_published(db: Database, data_dir: Path | str, actor: str = "cli") -> ImportSummary:
    """Read (validating every file first) and import; nothing is written if any file is bad."""
    return import_dataset(db, read_published(data_dir), actor)
