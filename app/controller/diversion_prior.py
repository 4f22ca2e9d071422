"""The prior RBF-1/RBF-6 diversions need, from a study's earlier normal-mode episodes.

A delay diversion is sized from the episode's own φ_nor when the human's event is seen before the
robot's; when the robot leads it must be sized before φ_nor exists, from the expected |φ_nor| in
that state (:func:`app.domain.diversion.phi_prior_steps`). That expectation comes from the
study's recorded normal-mode and Wizard-of-Oz episodes: the performer stream of each is replayed
through the transform to see whether it would have waited, and its φ_nor is computed as the
analyses compute it. Excluded and incomplete episodes are left out.
"""

from __future__ import annotations

from dataclasses import dataclass

from app.domain.diversion import DiversionParams, phi_prior_steps, reference_phi
from app.domain.robots.pepper import hand_pose
from app.storage.db import Database
from app.storage.repo import list_episodes, load_step_arrays

WAITING_RBFS = ("RBF-1", "RBF-6")


@dataclass(frozen=True)
class StudyPrior:
    phi_prior_steps: float | None
    reference_episodes: int  # normal-mode episodes with both streams
    waited: int  # of those, the ones in which the transform would have waited


def is_reference(condition: str) -> bool:
    return condition == "wizard_of_oz" or condition == "normal" or condition.startswith("normal:")


Entry = tuple[bool | None, float | None]


def study_prior(
    db: Database,
    study_id: int,
    rbf: str,
    params: DiversionParams | None = None,
    cache: dict[tuple[str, int, str], Entry | None] | None = None,
) -> StudyPrior:
    """The prior for ``rbf`` from the study's complete, included normal-mode episodes.

    ``cache`` maps (rbf, episode id, content hash) to that episode's entry: a complete episode
    never changes under its hash, so a long-running controller replays each episode once.
    """
    if rbf not in WAITING_RBFS:
        raise ValueError(f"{rbf} needs no prior; only {', '.join(WAITING_RBFS)} do")
    cache = {} if cache is None else cache
    ref: list[Entry] = []
    with db.read() as s:
        infos, _ = list_episodes(s, study_id=study_id)
        wanted = [
            i for i in infos
            if is_reference(i.condition) and not i.excluded and not i.incomplete
        ]  # fmt: skip
        todo = [i.id for i in wanted if (rbf, i.id, i.content_hash or "") not in cache]
        for start in range(0, len(todo), 50):
            chunk = todo[start : start + 50]
            for eid, arrays in load_step_arrays(s, chunk).items():
                info = next(i for i in wanted if i.id == eid)
                cache[(rbf, eid, info.content_hash or "")] = _entry(rbf, arrays, params)
    for i in wanted:
        entry = cache[(rbf, i.id, i.content_hash or "")]
        if entry is not None:
            ref.append(entry)
    waited = sum(1 for pending, phi in ref if pending and phi is not None)
    return StudyPrior(phi_prior_steps(ref), len(ref), waited)


def _entry(rbf: str, arrays: dict, params: DiversionParams | None) -> Entry | None:
    performer = arrays.get("performer_joints")
    performer = arrays.get("joints") if performer is None else performer
    human = arrays.get("human_hand")
    if performer is None or human is None or len(performer) < 3:
        return None
    return reference_phi(rbf, performer, human, hand_pose, params)
