"""Behavioural cloning in the product: datasets from the database, training as a background
job in its own process, stored models, and their evaluation on the Wizard-of-Oz runs.

A training job is a row in ``job``; the web server queues it and the queue
(``app.services.job_queue``) starts ``python -m app run-job ID`` as a separate process when a
slot is free, so training never blocks a request. The process writes its progress (epoch, loss
curve) to the row and a heartbeat every few seconds, polls the row's ``cancel_requested`` flag
between epochs, and on success stores one file + one ``bc_model`` row per trained (dataset,
seed). The CLI's ``train-bc`` runs its job in its own process, outside the queue.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import numpy as np
from sqlalchemy import select

from app.config import get_settings
from app.domain.tasks import get_task
from app.services import job_queue
from app.services.analyses import AnalysisSettings, LoadedEpisode, hbf_selection, load_study
from app.storage import audit
from app.storage.db import Database
from app.storage.models import BCModel, Job, Study, utcnow

if TYPE_CHECKING:  # torch is imported only where a model is trained or loaded
    from app.bc.dataset import BCDataset
    from app.bc.policy import LoadedPolicy
    from app.bc.train import TrainConfig, TrainedPolicy

log = logging.getLogger(__name__)

DATASETS = ("natural", "guided")


class BCError(ValueError):
    """A request that cannot be trained or evaluated; the message says why."""


@dataclass
class TrainingSet:
    name: str
    study_id: int
    episodes: list[LoadedEpisode]
    subsample_seed: int | None
    note: str

    def snapshot(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "study_id": self.study_id,
            "subsample_seed": self.subsample_seed,
            "note": self.note,
            "episodes": [
                {"id": e.info.id, "content_hash": e.info.content_hash} for e in self.episodes
            ],
        }


def training_set(
    db: Database,
    study_id: int,
    dataset: str,
    seed: int = 0,
    episode_ids: Sequence[int] | None = None,
    settings: AnalysisSettings | None = None,
) -> TrainingSet:
    """Γ_nat, Γ_guid^rep subsampled to |Γ_nat| with ``seed``, or an explicit selection.

    Excluded and incomplete episodes are never used (load_study leaves them out).
    """
    settings = settings or AnalysisSettings()
    data = load_study(db, study_id, settings)
    if data.study["kind"] != "hbf_collection" and dataset != "selection":
        raise BCError(f"study {study_id} is not an HBF collection study: use dataset 'selection'")
    natural = [e for e in data.episodes if e.info.condition == "natural"]
    if dataset == "natural":
        return TrainingSet("natural", study_id, natural, None, "every natural demonstration")
    if dataset == "guided":
        curated = set(hbf_selection(db, study_id, settings)["curation"]["episode_ids"])
        pool = [e for e in data.episodes if e.info.id in curated]
        if len(pool) < len(natural):
            raise BCError(
                f"guided set has {len(pool)} demonstrations, fewer than the {len(natural)} natural"
            )
        rng = np.random.default_rng(seed)
        pick = sorted(rng.choice(len(pool), size=len(natural), replace=False).tolist())
        return TrainingSet(
            "guided",
            study_id,
            [pool[i] for i in pick],
            seed,
            f"{len(natural)} of {len(pool)} curated guided demonstrations (random, seed {seed})",
        )
    if dataset == "selection":
        wanted = set(episode_ids or [])
        chosen = [e for e in data.episodes if e.info.id in wanted]
        missing = wanted - {e.info.id for e in chosen}
        if missing:
            raise BCError(
                f"episodes not usable for training (absent, excluded or incomplete): {sorted(missing)}"
            )
        if not chosen:
            raise BCError("dataset 'selection' needs episode ids")
        return TrainingSet("selection", study_id, chosen, None, f"{len(chosen)} chosen episodes")
    raise BCError(f"unknown dataset {dataset!r}: natural, guided or selection")


def _bc_dataset(ts: TrainingSet, window: int) -> BCDataset:
    from app.bc.dataset import build_dataset

    return build_dataset(
        # An array that is None (not recorded at every step) fails build_dataset's shape checks.
        [e.feature_arrays for e in ts.episodes],
        window=window,
        name=ts.name,
        episode_ids=[str(e.info.id) for e in ts.episodes],
    )


def train_config(epochs: int = 500, **kw: Any) -> TrainConfig:
    from app.bc.train import TrainConfig

    if epochs < 1:
        raise BCError("epochs must be at least 1")
    return TrainConfig(epochs=epochs, **kw)


def models_dir(data_dir: Path | str | None = None) -> Path:
    d = Path(data_dir or get_settings().data_dir) / "models"
    d.mkdir(parents=True, exist_ok=True)
    return d


# app.bc pulls in torch (seconds to import); the web server imports this module for every
# request path but needs torch only when a model is trained, loaded or scored.
def _sha256(path: Path) -> str:
    from app.bc import store

    return store.file_sha256(path)


def model_path(row: BCModel) -> Path:
    from app.bc import store

    return store.model_path(row)


def train_and_store(
    db: Database,
    study_id: int,
    datasets: Sequence[str],
    seeds: Sequence[int],
    epochs: int = 500,
    job_id: int | None = None,
    progress: Callable[[int, list[float]], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    out_dir: Path | None = None,
) -> list[int]:
    """Train every (dataset, seed) stacked in one run; store each as file + bc_model row."""
    from app.bc.train import train_policies
    from app.services.reproduce import code_version

    config = train_config(epochs)
    sets = [(ds, seed, training_set(db, study_id, ds, seed)) for ds in datasets for seed in seeds]
    # One BCDataset per distinct training set; train_policies trains each with every seed.
    with db.read() as s:
        task = get_task(cast(Study, s.get(Study, study_id)).task)  # training_set loaded it
    bc_sets = [_bc_dataset(ts, task.window) for _, _, ts in sets]
    # Each (dataset, seed) pair has its own subsample, so each is its own BCDataset trained
    # with its own seed; pairs sharing a seed are stacked in one run.
    trained_all = _train_pairs(
        train_policies, bc_sets, [seed for _, seed, _ in sets], config, progress, should_stop
    )
    out_dir = out_dir or models_dir()
    version = code_version()
    try:
        test_set = wizard_of_oz_episodes(db)
    except BCError:
        test_set = []
    evaluations = [
        {**summarise(imitation_error_table(tp.policy, test_set)), "test": "wizard_of_oz"}
        if test_set and not tp.cancelled
        else None
        for tp in trained_all
    ]
    ids = []
    with db.write() as s:
        for (ds, seed, ts), tp, ev in zip(sets, trained_all, evaluations, strict=True):
            if tp.cancelled:
                continue
            row = BCModel(
                study_id=study_id,
                job_id=job_id,
                name=f"{ds} BC (seed {seed})",
                dataset=ds,
                seed=seed,
                path="",
                file_sha256="",
                hyperparameters=dict(tp.policy.metadata.get("hyperparameters", {}))
                | {"epochs": epochs},
                dataset_snapshot=ts.snapshot(),
                loss_curve=[float(x) for x in tp.loss_curve],
                evaluation=ev,
                train_seconds=float(tp.train_seconds),
                code_version=version,
            )
            s.add(row)
            s.flush()
            path = out_dir / f"bc-{row.id}-{ds}-seed{seed}.pt"
            tp.save(path)
            row.path = str(path)
            row.file_sha256 = _sha256(path)
            ids.append(row.id)
        audit.record(s, "bc", "train_bc", f"study:{study_id}", {"models": ids, "job": job_id})
    return ids


def _train_pairs(
    train_policies: Callable[..., list[TrainedPolicy]],
    bc_sets: Sequence[BCDataset],
    seeds: Sequence[int],
    config: TrainConfig,
    progress: Callable[[int, list[float]], None] | None,
    should_stop: Callable[[], bool] | None,
) -> list[TrainedPolicy]:
    """train_policies trains the cross product datasets × seeds; here each dataset has its own
    seed, so group the datasets by seed and run one stacked call per distinct seed set."""
    by_seed: dict[int, list[int]] = {}
    for i, seed in enumerate(seeds):
        by_seed.setdefault(seed, []).append(i)
    out: list[Any] = [None] * len(bc_sets)  # every slot is filled below
    for seed, idx in by_seed.items():
        trained = train_policies(
            [bc_sets[i] for i in idx], [seed], config, progress=progress, should_stop=should_stop
        )
        for i, tp in zip(idx, trained, strict=True):
            out[i] = tp
    return out


def load_model(db: Database, model_id: int) -> LoadedPolicy:
    from app.bc import store

    try:
        return store.load_model(db, model_id)
    except store.ModelError as e:
        raise BCError(str(e)) from None


def wizard_of_oz_episodes(
    db: Database, settings: AnalysisSettings | None = None, study_id: int | None = None
) -> list[LoadedEpisode]:
    settings = settings or AnalysisSettings()
    with db.read() as s:
        if study_id is None:
            study_id = s.scalar(
                select(Study.id).where(Study.kind == "evaluation").order_by(Study.id)
            )
        if study_id is None:
            raise BCError("no evaluation study: nothing to test the models on")
    data = load_study(db, study_id, settings)
    return [e for e in data.episodes if e.info.condition == "wizard_of_oz"]


# Scoring and comparing models is app.bc.evaluate (the pipeline the tests check); results here
# name a participant by its label (the published subject number where there is one).
def _participant(episode: LoadedEpisode) -> str:
    return episode.label


def summarise(per: dict[Any, float]) -> dict[str, Any]:
    from app.bc import evaluate

    return evaluate.summarise(per)


def imitation_error_table(policy: Any, episodes: Sequence[LoadedEpisode]) -> dict[Any, float]:
    """Mean e_imit per participant, e_imit = (1/T) Σ_t ‖π(s_t) − a_t‖ on their WoZ runs.

    π is what the robot executes: a model refined with a run-time reach time-scale
    (app.bc.refine) is scored on the commands it sends, not on its μ alone."""
    from app.bc import evaluate
    from app.bc.refine import executed

    return evaluate.evaluate_policies(
        [executed(policy)], episodes, participant=_participant
    ).per_model[0]


def compare(
    per_a: dict[Any, float],
    per_b: dict[Any, float],
    labels: tuple[str, str] = ("natural", "guided"),
) -> dict[str, Any]:
    from app.bc import evaluate

    return evaluate.compare_errors(per_a, per_b, labels).test.to_dict()


def evaluate_models(
    db: Database, model_ids: Sequence[int], exclude_flags: Sequence[str] = ()
) -> dict[str, Any]:
    episodes = wizard_of_oz_episodes(db, AnalysisSettings(exclude_flags=tuple(exclude_flags)))
    out: dict[str, Any] = {"models": {}, "n_test_episodes": len(episodes)}
    if not model_ids:
        return out
    from app.bc import evaluate
    from app.bc.refine import executed

    policies = [executed(load_model(db, mid)) for mid in model_ids]
    labels = (f"model {model_ids[0]}", f"model {model_ids[-1]}")
    try:
        ev = evaluate.evaluate_policies(
            policies, episodes, exclude_flags, participant=_participant, labels=labels
        )
    except ValueError as e:  # models trained on different labels
        raise BCError(str(e)) from None
    for mid, per in zip(model_ids, ev.per_model, strict=True):
        out["models"][str(mid)] = summarise(per)
    if ev.comparison is not None:
        out["test"] = ev.comparison.test.to_dict()
    return out


def reproduce_hook(
    epochs: int = 500, seeds: Sequence[int] = (0,)
) -> Callable[[Database, dict[str, int], dict[str, Any]], dict[str, Any]]:
    """For ``reproduce``: train natural and guided BC for each seed, evaluate on the WoZ runs,
    and compare the seed-averaged per-participant errors."""

    def hook(db: Database, study_ids: dict[str, int], _context: dict[str, Any]) -> dict[str, Any]:
        t0 = time.perf_counter()
        out_dir = Path(db.url.removeprefix("sqlite:///")).parent / "models"
        out_dir.mkdir(parents=True, exist_ok=True)
        ids = train_and_store(
            db, study_ids["hbf_collection"], DATASETS, seeds, epochs, out_dir=out_dir
        )
        train_seconds = time.perf_counter() - t0
        from app.bc import evaluate
        from app.bc.policy import load_policy

        episodes = wizard_of_oz_episodes(db, study_id=study_ids["evaluation"])
        per: dict[str, list[dict[str, float]]] = {d: [] for d in DATASETS}
        with db.read() as s:
            rows = [cast(BCModel, s.get(BCModel, i)) for i in ids]  # just stored
        policies = [load_policy(row.path) for row in rows]
        # The seed-averaged natural and guided errors are compared: same labels for all.
        evaluate.common_label_offset(policies)
        for row, policy in zip(rows, policies, strict=True):
            per[row.dataset].append(imitation_error_table(policy, episodes))
        avg = {
            d: {w: float(np.mean([t[w] for t in tables])) for w in tables[0]}
            for d, tables in per.items()
        }
        test = compare(avg["natural"], avg["guided"])
        return {
            "natural": summarise(avg["natural"]),
            "guided": summarise(avg["guided"]),
            "test": {k: test[k] for k in ("t", "df", "p", "d_z", "n")},
            "seeds": list(seeds),
            "epochs": epochs,
            "train_seconds": round(train_seconds, 2),
            "model_ids": ids,
            "per_seed": {
                d: [summarise(t)["e_imit_mean"] for t in tables] for d, tables in per.items()
            },
        }

    return hook


# -- background jobs --------------------------------------------------------------------------


def create_job(
    db: Database, kind: str, params: dict[str, Any], actor: str = "cli", *, run_here: bool = False
) -> int:
    """A new job row: queued (for the queue to start), or with ``run_here`` already running in
    this process (the CLI trains in the foreground; the queue's dispatcher must not take it)."""
    with db.write() as s:
        job = Job(kind=kind, status="queued", params=params, progress={})
        if run_here:
            now = utcnow()
            job.status, job.started_at, job.heartbeat_at, job.pid = "running", now, now, os.getpid()
        s.add(job)
        s.flush()
        audit.record(s, actor, "job_created", f"job:{job.id}", {"kind": kind, "params": params})
        return job.id


def request_cancel(db: Database, job_id: int) -> dict[str, Any]:
    with db.write() as s:
        job = s.get(Job, job_id)
        if job is None:
            raise BCError(f"job {job_id} not found")
        if job.status in ("done", "failed", "cancelled"):
            return job_dict(job)
        job.cancel_requested = True
        if job.status == "queued":
            job.status = "cancelled"
            job.finished_at = utcnow()
        return job_dict(job)


def job_dict(job: Job, queue_position: int | None = None) -> dict[str, Any]:
    return {
        "id": job.id,
        "kind": job.kind,
        "status": job.status,
        "queue_position": queue_position if job.status == "queued" else None,
        "requested_by": job_queue.owner_of(job.params),
        "params": job.params,
        "progress": job.progress,
        "result": job.result,
        "error": job.error,
        "cancel_requested": job.cancel_requested,
        "created_at": job.created_at.isoformat() if job.created_at else None,
        "started_at": job.started_at.isoformat() if job.started_at else None,
        "finished_at": job.finished_at.isoformat() if job.finished_at else None,
        "heartbeat_at": job.heartbeat_at.isoformat() if job.heartbeat_at else None,
    }


def get_job(db: Database, job_id: int) -> dict[str, Any]:
    with db.read() as s:
        job = s.get(Job, job_id)
        if job is None:
            raise BCError(f"job {job_id} not found")
        return job_dict(job, job_queue.queue_position(s, job))


def _take(db: Database, job_id: int) -> dict[str, Any]:
    """Make the job this process's: a queued one is claimed here (``run-job ID`` by hand), one
    the queue claimed for this process (pid not yet written, or ours) is taken over."""
    me = os.getpid()
    with db.write() as s:
        job = s.get(Job, job_id)
        if job is None:
            raise BCError(f"job {job_id} not found")
        if job.status == "running" and job.pid not in (None, me):
            raise BCError(f"job {job_id} is running in process {job.pid}")
        if job.status not in ("queued", "running"):
            raise BCError(f"job {job_id} is {job.status}, not queued")
        now = utcnow()
        if job.status == "queued":
            job.started_at = now
        job.status, job.pid, job.heartbeat_at = "running", me, now
        return dict(job.params)


def run_job(
    db: Database, job_id: int, on_progress: Callable[[int, int, list[float]], None] | None = None
) -> dict[str, Any]:
    """Execute a train_bc job in this process: one queued, or claimed for this process by the
    queue. A heartbeat thread writes ``heartbeat_at`` while it runs; should the server have
    marked the job dead meanwhile (no heartbeat reached it), training stops and the row is
    left as the server wrote it."""
    params = _take(db, job_id)
    with db.read() as s:
        kind = cast(Job, s.get(Job, job_id)).kind  # _take found it
    with job_queue.Heartbeat(db, job_id) as heartbeat:
        if kind == SCREEN_JOB:
            return _run_screen(db, job_id, params)
        return _run_taken(db, job_id, params, heartbeat, on_progress)


SCREEN_JOB = "screen_bc"


def _run_screen(db: Database, job_id: int, params: dict[str, Any]) -> dict[str, Any]:
    """A screening job (app.services.screening): no epochs, so no progress to report."""
    from app.services import screening

    try:
        profile = screening.screen(
            db,
            [int(m) for m in params["model_ids"]],
            int(params["study_id"]),
            params.get("condition"),
            actor=str(job_queue.owner_of(params) or "bc"),
            job_id=job_id,
            tracking_speed=float(params.get("tracking_speed", 1.0)),
        )
        status, result, error = "done", {"screening_id": profile["screening_id"]}, None
    except Exception as e:  # noqa: BLE001 - any failure is recorded on the job row
        status, result, error = "failed", None, f"{type(e).__name__}: {e}"
        log.exception("job %s failed", job_id)
    with db.write() as s:
        j = cast(Job, s.get(Job, job_id))  # this process took the job: its row exists
        if j.status != "running":
            return job_dict(j)
        j.status, j.result, j.error, j.finished_at = status, result, error, utcnow()
        audit.record(s, "bc", f"job_{status}", f"job:{job_id}", {"result": result})
        return job_dict(j)


def _run_taken(
    db: Database,
    job_id: int,
    params: dict[str, Any],
    heartbeat: job_queue.Heartbeat,
    on_progress: Callable[[int, int, list[float]], None] | None,
) -> dict[str, Any]:
    epochs = int(params.get("epochs", 500))
    last = {"t": 0.0, "cancel": False, "checked": 0.0}

    def progress(epoch: int, losses: list[float]) -> None:
        losses = [float(x) for x in losses]
        if on_progress:
            on_progress(epoch, epochs, losses)
        now = time.monotonic()
        # Throttled: the dashboard polls twice a second; writing every epoch would be waste.
        if now - last["t"] >= 0.5 or epoch >= epochs:
            last["t"] = now
            with db.write() as s:
                j = cast(Job, s.get(Job, job_id))  # this process took the job: its row exists
                if j.status != "running":
                    heartbeat.lost.set()
                    return
                curve = list(j.progress.get("loss_curve", []))
                curve.append([epoch, losses])
                j.progress = {"epoch": epoch, "epochs": epochs, "loss_curve": curve[-600:]}
                j.heartbeat_at = utcnow()

    def should_stop() -> bool:
        if heartbeat.lost.is_set():
            return True
        now = time.monotonic()
        if now - last["checked"] >= 0.5:
            last["checked"] = now
            with db.read() as s:
                last["cancel"] = bool(cast(Job, s.get(Job, job_id)).cancel_requested)
        return bool(last["cancel"])  # only ever set to a bool

    try:
        ids = train_and_store(
            db,
            int(params["study_id"]),
            params.get("datasets", list(DATASETS)),
            [int(x) for x in params.get("seeds", [0])],
            epochs,
            job_id=job_id,
            progress=progress,
            should_stop=should_stop,
        )
        status = "cancelled" if last["cancel"] else "done"
        result = {"model_ids": ids}
        error = None
    except Exception as e:  # noqa: BLE001 - any failure is recorded on the job row
        status, result, error = "failed", None, f"{type(e).__name__}: {e}"
        log.exception("job %s failed", job_id)
    log.info("job %s: %s %s", job_id, status, result or error or "")
    with db.write() as s:
        j = cast(Job, s.get(Job, job_id))  # this process took the job: its row exists
        if j.status != "running":  # marked dead by the server while this process was silent
            log.warning("job %s: already %s (%s), not overwritten", job_id, j.status, j.error)
            return job_dict(j)
        j.status, j.result, j.error, j.finished_at = status, result, error, utcnow()
        audit.record(s, "bc", f"job_{status}", f"job:{job_id}", {"result": result})
        return job_dict(j)


def lopo_evaluate(
    db: Database,
    study_id: int,
    dataset: str = "natural",
    epochs: int = 500,
    seed: int = 0,
    progress: Callable[[int, list[float]], None] | None = None,
) -> dict[str, Any]:
    """Leave-one-participant-out: for each participant of the training set, a model trained on
    everyone else's demonstrations, scored (e_imit) on that participant's own demonstrations.

    It asks how well the recipe generalises to a person the policy has never seen; all the
    held-out models train stacked in one run (same recipe, one model per fold).
    """
    from app.bc.train import train_policies

    ts = training_set(db, study_id, dataset, seed)
    people = sorted({e.label for e in ts.episodes}, key=lambda w: (len(w), w))
    if len(people) < 2:
        raise BCError("leave-one-participant-out needs at least two participants")
    with db.read() as s:
        task = get_task(cast(Study, s.get(Study, study_id)).task)  # training_set loaded it
    folds = [
        TrainingSet(
            f"{dataset} without {p}",
            study_id,
            [e for e in ts.episodes if e.label != p],
            ts.subsample_seed,
            ts.note,
        )
        for p in people
    ]
    t0 = time.perf_counter()
    trained = train_policies(
        [_bc_dataset(f, task.window) for f in folds],
        [seed],
        train_config(epochs),
        progress=progress,
    )
    seconds = time.perf_counter() - t0
    per = {
        p: float(
            np.mean(
                list(
                    imitation_error_table(
                        tp.policy, [e for e in ts.episodes if e.label == p]
                    ).values()
                )
            )
        )
        for p, tp in zip(people, trained, strict=True)
    }
    return {
        "dataset": dataset,
        "epochs": epochs,
        "seed": seed,
        "folds": len(people),
        "train_seconds": round(seconds, 2),
        **summarise(per),
        "note": "each participant's demonstrations scored by a model trained without them",
    }
