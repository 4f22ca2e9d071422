"""Policy screening (issue #16): a BC policy's robot behaviour on recorded human streams, before
any participant meets it.

Every recorded human pose stream of a study (by default the Wizard-of-Oz episodes of an
evaluation study; the natural demonstrations of an HBF collection study) is replayed through
each policy in the simulated Pepper by the live control loop
(:func:`app.controller.screening.replay_policy`: same loop, clamps and speed limits). The RBFs
of each simulated run are computed with the analyses' own feature extraction and settings, and
set beside the RBFs of the robot that met that person in the recording.

Storage. The simulated runs are episodes of a *screening study* of their own, never of the
source study: a session's flow is derived from the episodes of its trials, and the source
study's results and exports read only its own episodes, so a simulated run can never be taken
for a real one. The screening study is marked read-only (``source = "screening:…"``, as
imported data is), its ``config["screening"]`` says what was screened against what and holds
the profile, and every episode is flagged ``simulated`` with ``source = "screening"``.
"""

from __future__ import annotations

import math
import secrets
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from sqlalchemy import insert, select

from app.controller.screening import RUN_ARRAYS, ScreenedRun, replay_policy
from app.domain.study import episode_hash
from app.domain.tasks import get_task
from app.services import bc_jobs, job_queue
from app.services.analyses import (
    AnalysisSettings,
    LoadedEpisode,
    _clean_dict,
    _paired,
    _short,
    _task_params,
    load_study,
)
from app.services.errors import Invalid, NotFound
from app.storage import audit, repo
from app.storage.db import Database
from app.storage.models import (
    STEP_ARRAYS,
    BCModel,
    Episode,
    Section,
    Step,
    Study,
    StudyMember,
    StudySession,
    Trial,
    utcnow,
)

SOURCE_PREFIX = "screening:"
SIMULATED_FLAG = "simulated"
EPISODE_SOURCE = "screening"
# Which recorded streams a study offers by default: the human who met the Wizard-of-Oz robot in
# an evaluation study, the natural demonstrations of an HBF collection study.
DEFAULT_STREAMS = {"evaluation": "wizard_of_oz", "hbf_collection": "natural"}
REFERENCE = "wizard_of_oz"  # the profile's reference column: the robot that met the person


def is_screening(study: Study) -> bool:
    """A screening study carries ``config["screening"]`` (and, of published data, the source
    prefix)."""
    return bool((study.config or {}).get("screening")) or str(study.source or "").startswith(
        SOURCE_PREFIX
    )


@dataclass
class Screened:
    """One model's simulated run on one stream."""

    model_id: int
    stream: LoadedEpisode
    run: ScreenedRun


# -- checks ----------------------------------------------------------------------------------


def human_streams(
    db: Database,
    study_id: int,
    condition: str | None = None,
    settings: AnalysisSettings | None = None,
) -> tuple[dict[str, Any], str, list[LoadedEpisode]]:
    """The study, the condition screened against and its usable episodes with a pose stream."""
    settings = settings or AnalysisSettings()
    try:
        data = load_study(db, study_id, settings)
    except LookupError:
        raise NotFound(f"study {study_id} not found") from None
    with db.read() as s:
        screened = is_screening(cast(Study, s.get(Study, study_id)))  # load_study found it
    if screened:
        raise Invalid(f"study {study_id} is a screening (simulated runs): screen against a study")
    cond = condition or DEFAULT_STREAMS.get(data.study["kind"])
    if cond is None:
        raise Invalid(
            f"study {study_id} ({data.study['kind']}) has no default human streams: name a "
            "condition (wizard_of_oz of an evaluation study, natural of an HBF study)"
        )
    streams = [
        e
        for e in data.episodes
        if e.info.condition == cond and e.arrays.get("observation") is not None
    ]
    if not streams:
        raise Invalid(
            f"study {study_id} has no human streams to replay: no complete {cond} episode "
            "with a pose recorded at every step"
        )
    return data.study, cond, streams


def check_models(db: Database, model_ids: Sequence[int], task_name: str) -> list[Any]:
    """Each model loaded, refused unless it was trained for ``task_name``'s state and joints."""
    if not model_ids:
        raise Invalid("name at least one model to screen")
    if len(set(model_ids)) != len(model_ids):
        raise Invalid("each model once: a model is named twice")
    task = get_task(task_name)
    policies = []
    for mid in model_ids:
        with db.read() as s:
            row = s.get(BCModel, mid)
            if row is None:
                raise NotFound(f"model {mid} not found")
            trained_on = s.scalar(select(Study.task).where(Study.id == row.study_id))
        if trained_on != task_name:
            raise Invalid(
                f"model {mid} was trained for the task {trained_on!r}, the study's is {task_name!r}"
            )
        try:
            policy = bc_jobs.load_model(db, mid)
        except bc_jobs.BCError as e:
            raise Invalid(str(e)) from None
        cfg = policy.config
        if tuple(cfg.joint_names) != tuple(task.joint_names) or cfg.act_dim != task.action_dim:
            raise Invalid(
                f"model {mid} drives the joints {', '.join(cfg.joint_names)}; the task "
                f"{task_name} needs {', '.join(task.joint_names)}"
            )
        if cfg.obs_dim != task.state_dim:
            raise Invalid(
                f"model {mid} takes a state of {cfg.obs_dim} numbers; the task {task_name} "
                f"gives {task.state_dim}"
            )
        policies.append(policy)
    return policies


# -- running ---------------------------------------------------------------------------------


def replay_all(
    policies: Sequence[Any],
    model_ids: Sequence[int],
    streams: Sequence[LoadedEpisode],
    tracking_speed: float = 1.0,
) -> list[Screened]:
    out = []
    for mid, policy in zip(model_ids, policies, strict=True):
        for e in streams:
            obs = cast(np.ndarray, e.arrays["observation"])  # human_streams kept only these
            run = replay_policy(policy, obs, e.info.step_period, mid, tracking_speed=tracking_speed)
            out.append(Screened(mid, e, run))
    return out


def check_tracking_speed(value: float) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise Invalid(f"tracking_speed must be a number in (0, 1], got {value!r}") from None
    if not (math.isfinite(f) and 0.0 < f <= 1.0):
        raise Invalid(
            f"tracking_speed must be in (0, 1] (a fraction of the joint speed limits), got {value}"
        )
    return f


def screen(
    db: Database,
    model_ids: Sequence[int],
    study_id: int,
    condition: str | None = None,
    actor: str = "cli",
    settings: AnalysisSettings | None = None,
    job_id: int | None = None,
    tracking_speed: float = 1.0,
) -> dict[str, Any]:
    """Screen ``model_ids`` against ``study_id``'s human streams; store; return the profile.

    ``tracking_speed``: the simulated arm follows its commands at this fraction of its joint
    speed limits (1, the default, is the controller's robot; :func:`calibrate_tracking` fits
    the fraction at which the recorded BC runs of a published study were tracked).
    Every check runs before anything is written: a bad request stores nothing.
    """
    settings = settings or AnalysisSettings()
    model_ids = [int(m) for m in model_ids]
    tracking_speed = check_tracking_speed(tracking_speed)
    study, cond, streams = human_streams(db, study_id, condition, settings)
    policies = check_models(db, model_ids, study["task"])
    runs = replay_all(policies, model_ids, streams, tracking_speed)
    screening_id, episodes = _store(db, study, cond, model_ids, runs, actor, job_id, tracking_speed)
    profile = build_profile(
        db, study, cond, model_ids, policies, streams, episodes, settings, screening_id
    )
    profile["tracking_speed"] = tracking_speed
    with db.write() as s:
        st = cast(Study, s.get(Study, screening_id))  # just stored
        st.config = {**st.config, "screening": {**st.config["screening"], "profile": profile}}
    return profile


def _store(
    db: Database,
    study: dict[str, Any],
    condition: str,
    model_ids: Sequence[int],
    runs: Sequence[Screened],
    actor: str,
    job_id: int | None,
    tracking_speed: float = 1.0,
) -> tuple[int, dict[tuple[int, int], int]]:
    """The screening study with one session per participant, one section per model and one
    trial per stream; the episode id per (model, stream episode)."""
    with db.read() as s:
        datasets = {
            m.id: m.dataset for m in s.scalars(select(BCModel).where(BCModel.id.in_(model_ids)))
        }
    meta = {
        "source_study_id": study["id"],
        "source_study_name": study["name"],
        "condition": condition,
        "model_ids": list(model_ids),
        "job_id": job_id,
        "tracking_speed": tracking_speed,
        "created_by": actor,
        "note": "simulated runs: each recorded human stream replayed through each policy in "
        "the simulated Pepper by the live control loop; not a participant's data",
    }
    out: dict[tuple[int, int], int] = {}
    with db.write() as s:
        src = cast(Study, s.get(Study, study["id"]))  # human_streams found it
        # Published streams: a read-only study every user may read, as its source. A lab
        # study's streams stay its members' (viewers here; nobody but an admin may change it),
        # since a source of any kind would make the study readable by every user.
        published = src.source is not None
        st = Study(
            name=f"Screening of model{'s' if len(model_ids) > 1 else ''} "
            f"{', '.join(f'#{m}' for m in model_ids)} on {study['name']}",
            kind="evaluation",
            task=study["task"],
            source=f"{SOURCE_PREFIX}{secrets.token_hex(8)}" if published else None,
            config={"screening": meta},
        )
        s.add(st)
        s.flush()
        if not published:
            for m in s.scalars(select(StudyMember).where(StudyMember.study_id == src.id)):
                s.add(StudyMember(study_id=st.id, user_id=m.user_id, role="viewer"))
        sessions: dict[int, int] = {}
        sections: dict[tuple[int, int], int] = {}
        trials: dict[int, int] = defaultdict(int)
        for run in runs:
            pid = run.stream.info.participant_id
            if pid not in sessions:
                sess = StudySession(
                    study_id=st.id, participant_id=pid, status="completed", state={}
                )
                s.add(sess)
                s.flush()
                sessions[pid] = sess.id
            key = (pid, run.model_id)
            if key not in sections:
                sec = Section(
                    session_id=sessions[pid],
                    position=list(model_ids).index(run.model_id) + 1,
                    condition="natural_bc"
                    if datasets.get(run.model_id) == "natural"
                    else "guided_bc",
                )
                s.add(sec)
                s.flush()
                sections[key] = sec.id
            trials[sections[key]] += 1
            tr = Trial(section_id=sections[key], position=trials[sections[key]], status="done")
            s.add(tr)
            s.flush()
            ep = Episode(
                trial_id=tr.id,
                study_id=st.id,
                n_steps=len(run.run.rows),
                step_period=run.stream.info.step_period,
                incomplete=False,
                flags=[SIMULATED_FLAG, f"model:{run.model_id}", f"stream:{run.stream.info.id}"],
                source=EPISODE_SOURCE,
                mode_info={
                    **run.run.result.mode_info,
                    "screened_stream": run.stream.info.id,
                    "no_pose_steps": run.run.result.no_pose_steps,
                    "watchdog_steps": run.run.result.watchdog_steps,
                },
                ended_at=utcnow(),
            )
            s.add(ep)
            s.flush()
            rows = [
                {
                    "episode_id": ep.id,
                    "t": r["t"],
                    "timestamp": r["timestamp"],
                    **{k: r[k] for k in RUN_ARRAYS},
                    "performer_joints": None,
                }
                for r in run.run.rows
            ]
            if rows:
                s.execute(insert(Step), rows)
            arrays = repo.episode_arrays(s, ep.id)
            ep.content_hash = episode_hash({k: arrays[k] for k in STEP_ARRAYS})
            out[(run.model_id, run.stream.info.id)] = ep.id
        audit.record(
            s,
            actor,
            "screening_created",
            f"study:{st.id}",
            {**meta, "episodes": len(out)},
        )
        return st.id, out


# -- the profile -----------------------------------------------------------------------------


def _mean_by_person(values: dict[str, list[float | None]]) -> dict[str, float | None]:
    out: dict[str, float | None] = {}
    for who, vals in values.items():
        ok = [v for v in vals if v is not None and math.isfinite(v)]
        out[who] = float(np.mean(ok)) if ok else None
    return out


def _order(who: Iterable[str]) -> list[str]:
    return sorted(who, key=lambda w: (len(w), w))


def build_profile(
    db: Database,
    study: dict[str, Any],
    condition: str,
    model_ids: Sequence[int],
    policies: Sequence[Any],
    streams: Sequence[LoadedEpisode],
    episodes: dict[tuple[int, int], int],
    settings: AnalysisSettings,
    screening_id: int,
) -> dict[str, Any]:
    """Per RBF: the recorded robot's value beside each policy's on the same human streams, per
    participant, with the paired test (policy vs recorded) and e_imit per model.

    The simulated runs are read back from the database, so the profile is of what was stored.
    """
    task, params = _task_params(study["task"], settings)
    with db.read() as s:
        sim = repo.load_step_arrays(s, list(episodes.values()))
        names = {m.id: m.name for m in s.scalars(select(BCModel).where(BCModel.id.in_(model_ids)))}
    who = _order({e.label for e in streams})
    rbfs: dict[str, Any] = {}
    for f in task.rbfs:
        ref: dict[str, list[float | None]] = defaultdict(list)
        per_model: dict[int, dict[str, list[float | None]]] = {
            m: defaultdict(list) for m in model_ids
        }
        undefined: list[dict[str, Any]] = []
        for e in streams:
            v = f.compute(e.feature_arrays, params)
            ref[e.label].append(v.value)
            for mid in model_ids:
                eid = episodes[(mid, e.info.id)]
                fv = f.compute(cast(Any, sim[eid]), params)
                per_model[mid][e.label].append(fv.value)
                if fv.value is None:
                    undefined.append({"model_id": mid, "episode_id": eid, "reason": fv.reason})
        ref_mean = _mean_by_person(ref)
        ref_vals = [ref_mean.get(w) for w in who]
        models_out: dict[str, Any] = {}
        for mid in model_ids:
            m_mean = _mean_by_person(per_model[mid])
            vals = [m_mean.get(w) for w in who]
            test = _paired(ref_vals, vals, who, (condition, f"model {mid}"), settings)
            gaps = [
                b - a
                for a, b in zip(ref_vals, vals, strict=True)
                if a is not None and b is not None
            ]
            models_out[str(mid)] = {
                "values": dict(zip(who, vals, strict=True)),
                "mean": _mean(vals),
                "sd": _sd(vals),
                "gap_mean": float(np.mean(gaps)) if gaps else None,
                "test": _short(test),
                "significant": test.get("significant"),
            }
        rbfs[f.id] = {
            "name": f.name,
            "unit": f.unit,
            "reference": {
                "values": dict(zip(who, ref_vals, strict=True)),
                "mean": _mean(ref_vals),
                "sd": _sd(ref_vals),
            },
            "models": models_out,
            "undefined": undefined,
        }
    e_imit = {}
    for mid, policy in zip(model_ids, policies, strict=True):
        try:
            e_imit[str(mid)] = bc_jobs.summarise(bc_jobs.imitation_error_table(policy, streams))
        except (ValueError, KeyError, TypeError) as e:  # streams without robot joints
            e_imit[str(mid)] = {"e_imit_mean": None, "note": f"not computable: {e}"}
    return _clean_dict(
        {
            "screening_id": screening_id,
            "source_study": {"id": study["id"], "name": study["name"], "kind": study["kind"]},
            "condition": condition,
            "reference": condition,
            "models": [{"id": m, "name": names.get(m, f"model {m}")} for m in model_ids],
            "participants": who,
            "n_streams": len(streams),
            "rbf": rbfs,
            "e_imit": e_imit,
            "episodes": {f"{m}:{s}": eid for (m, s), eid in episodes.items()},
            "settings": {
                **settings.to_dict(),
                "task_params": params.to_dict() if hasattr(params, "to_dict") else None,
            },
            "note": (
                "predicted from replayed human streams: the person in the recording reacted to "
                "the robot they met, not to this policy, so a replay cannot show how they would "
                "have moved with it"
            ),
        }
    )


def _mean(vals: Sequence[float | None]) -> float | None:
    ok = [v for v in vals if v is not None]
    return float(np.mean(ok)) if ok else None


def _sd(vals: Sequence[float | None]) -> float | None:
    ok = [v for v in vals if v is not None]
    return float(np.std(ok, ddof=1)) if len(ok) > 1 else None


# -- the background job ----------------------------------------------------------------------


def start_job(
    db: Database,
    model_ids: Sequence[int],
    study_id: int,
    queue: job_queue.QueueConfig,
    condition: str | None = None,
    *,
    owner: str | None,
    actor: str = "web",
    spawn: job_queue.Spawn | None = None,
    tracking_speed: float = 1.0,
) -> dict[str, Any]:
    """Queue a screening job once every check passed (a bad request queues nothing) and start
    it if a training slot is free; the job's state."""
    model_ids = [int(m) for m in model_ids]
    tracking_speed = check_tracking_speed(tracking_speed)
    study, cond, _ = human_streams(db, study_id, condition)
    check_models(db, model_ids, study["task"])
    params = {
        "study_id": study_id,
        "model_ids": model_ids,
        "condition": cond,
        "tracking_speed": tracking_speed,
    }
    job_id = job_queue.enqueue(
        db, bc_jobs.SCREEN_JOB, params, owner=owner, max_per_user=queue.max_per_user, actor=actor
    )
    dispatch(db, queue, spawn)
    return bc_jobs.get_job(db, job_id)


def dispatch(
    db: Database, queue: job_queue.QueueConfig, spawn: job_queue.Spawn | None = None
) -> list[int]:
    """Start queued jobs (screening among them) while slots are free; the started ids."""
    return job_queue.dispatch(db, queue, spawn)


# -- reading ---------------------------------------------------------------------------------


def get_profile(db: Database, screening_id: int) -> dict[str, Any]:
    with db.read() as s:
        st = s.get(Study, screening_id)
        if st is None or not is_screening(st):
            raise NotFound(f"screening {screening_id} not found")
        meta = dict((st.config or {}).get("screening") or {})
    profile = meta.get("profile")
    if profile is None:
        raise NotFound(f"screening {screening_id} has no profile (it did not finish)")
    return cast(dict[str, Any], profile)


def screening_source_study(db: Database, screening_id: int) -> int:
    """The study whose human streams a screening replayed (its access decides who reads it)."""
    with db.read() as s:
        st = s.get(Study, screening_id)
        if st is None or not is_screening(st):
            raise NotFound(f"screening {screening_id} not found")
        return int((st.config or {}).get("screening", {}).get("source_study_id"))


def list_screenings(db: Database) -> list[dict[str, Any]]:
    with db.read() as s:
        out = []
        for st in s.scalars(select(Study).order_by(Study.id)):
            if not is_screening(st):
                continue
            meta = (st.config or {}).get("screening") or {}
            out.append(
                {
                    "id": st.id,
                    "name": st.name,
                    "study_id": meta.get("source_study_id"),
                    "model_ids": meta.get("model_ids", []),
                    "done": meta.get("profile") is not None,
                }
            )
        return out


# -- validation on the published evaluation study (``reproduce``) ----------------------------

RECORDED_BC = {"natural": "natural_bc", "guided": "guided_bc"}


def _defined_pairs(
    a: dict[str, float | None], b: dict[str, float | None]
) -> tuple[list[float], list[float]]:
    keys = [k for k in a if k in b and a[k] is not None and b[k] is not None]
    return [cast(float, a[k]) for k in keys], [cast(float, b[k]) for k in keys]


def _agreement(pred: dict[str, float | None], rec: dict[str, float | None]) -> dict[str, Any]:
    p, r = _defined_pairs(pred, rec)
    n = len(p)
    corr = None
    if n >= 3 and np.std(p) > 0 and np.std(r) > 0:
        corr = float(np.corrcoef(p, r)[0, 1])
    recorded = [v for v in rec.values() if v is not None]
    return {
        "n": n,
        "correlation": corr,
        "mae": float(np.mean(np.abs(np.subtract(p, r)))) if n else None,
        "between_sd": float(np.std(recorded, ddof=1)) if len(recorded) > 1 else None,
    }


def _conclusion(test: dict[str, Any], alpha: float) -> tuple[int, bool] | None:
    """(sign of the mean difference, p < alpha) of a paired test's short form."""
    t, p = test.get("t"), test.get("p")
    if t is None or p is None:
        return None
    return int(np.sign(t)), bool(p < alpha)


def validate_published(
    db: Database,
    evaluation_study_id: int,
    model_ids: Sequence[int],
    settings: AnalysisSettings | None = None,
    actor: str = "reproduce",
) -> dict[str, Any]:
    """Screen natural and guided BC on each participant's Wizard-of-Oz stream and compare the
    predicted RBFs with those of the BC runs recorded live with the same participant.

    Several seeds of one dataset are averaged per participant (as ``reproduce``'s e_imit is).
    The floor replays each recorded BC run's own human stream through a model of its dataset
    and gives the joint RMSE to the robot recorded in that run.

    Twice: with the controller's own simulated arm (tracking at full speed), and in
    ``calibrated`` with the tracking speed that :func:`calibrate_tracking` fits to the
    recorded BC runs' joints, so that what the simulator gets wrong about the recorded robot
    can be told apart from what the policy gets wrong.
    """
    settings = settings or AnalysisSettings()
    with db.read() as s:
        dataset_of = {
            m.id: m.dataset for m in s.scalars(select(BCModel).where(BCModel.id.in_(model_ids)))
        }
    by_dataset: dict[str, list[int]] = defaultdict(list)
    for mid in model_ids:
        if dataset_of.get(mid) in RECORDED_BC:
            by_dataset[dataset_of[mid]].append(mid)
    used = [m for ids in by_dataset.values() for m in ids]
    if not used:
        raise Invalid("validation needs natural or guided BC models")
    study = load_study(db, evaluation_study_id, settings)
    recorded_runs: dict[str, dict[str, LoadedEpisode]] = defaultdict(dict)
    for e in study.episodes:
        if e.info.condition in RECORDED_BC.values():
            recorded_runs[e.info.condition][e.label] = e
    profile, out_rbf = _predicted_vs_recorded(
        db, evaluation_study_id, study, by_dataset, recorded_runs, settings, actor, 1.0
    )
    tracking = calibrate_tracking(db, by_dataset, recorded_runs)
    cal_profile, cal_rbf = _predicted_vs_recorded(
        db, evaluation_study_id, study, by_dataset, recorded_runs, settings, actor,
        tracking["tracking_speed"],
    )  # fmt: skip
    return _clean_dict(
        {
            "screening_id": profile["screening_id"],
            "model_ids": used,
            "n_participants": len(profile["participants"]),
            "rbf": out_rbf,
            "floor_joint_rmse": _floor(db, by_dataset, recorded_runs),
            "e_imit": profile["e_imit"],
            "note": profile["note"],
            "calibrated": {
                "screening_id": cal_profile["screening_id"],
                "tracking": tracking,
                "rbf": cal_rbf,
            },
        }
    )


def _predicted_vs_recorded(
    db: Database,
    study_id: int,
    study: Any,
    by_dataset: dict[str, list[int]],
    recorded_runs: dict[str, dict[str, LoadedEpisode]],
    settings: AnalysisSettings,
    actor: str,
    tracking_speed: float,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """One screening of the models at ``tracking_speed`` and, per RBF, its agreement with the
    recorded BC runs and both paired tests against the Wizard-of-Oz robot."""
    used = [m for ids in by_dataset.values() for m in ids]
    profile = screen(
        db, used, study_id, actor=actor, settings=settings, tracking_speed=tracking_speed
    )
    task, params = _task_params(study.study["task"], settings)
    out_rbf: dict[str, Any] = {}
    for f in task.rbfs:
        prof = profile["rbf"][f.id]
        woz = cast(dict[str, float | None], prof["reference"]["values"])
        per_policy: dict[str, Any] = {}
        pooled_pred: dict[str, float | None] = {}
        pooled_rec: dict[str, float | None] = {}
        for ds, ids in by_dataset.items():
            cond = RECORDED_BC[ds]
            pred = {
                w: _mean([prof["models"][str(m)]["values"].get(w) for m in ids])
                for w in profile["participants"]
            }
            rec = {
                w: f.compute(e.feature_arrays, params).value for w, e in recorded_runs[cond].items()
            }
            who = _order(set(woz) | set(rec))
            pred_test = _short(
                _paired(
                    [woz.get(w) for w in who],
                    [pred.get(w) for w in who],
                    who,
                    ("wizard_of_oz", f"predicted {cond}"),
                    settings,
                )  # fmt: skip
            )
            rec_test = _short(
                _paired(
                    [woz.get(w) for w in who],
                    [rec.get(w) for w in who],
                    who,
                    ("wizard_of_oz", f"recorded {cond}"),
                    settings,
                )  # fmt: skip
            )
            a, b = _conclusion(pred_test, settings.alpha), _conclusion(rec_test, settings.alpha)
            per_policy[cond] = {
                **_agreement(pred, rec),
                "same_conclusion": None if a is None or b is None else a == b,
                "predicted_test": pred_test,
                "recorded_test": rec_test,
                "predicted_mean": _mean(list(pred.values())),
                "recorded_mean": _mean(list(rec.values())),
            }
            pooled_pred |= {f"{cond}/{w}": v for w, v in pred.items()}
            pooled_rec |= {f"{cond}/{w}": v for w, v in rec.items()}
        conclusions = [p["same_conclusion"] for p in per_policy.values()]
        out_rbf[f.id] = {
            "name": f.name,
            "unit": f.unit,
            # Pooled over (participant, policy): one number per RBF, as the issue asks.
            **_agreement(pooled_pred, pooled_rec),
            "same_conclusion": None if None in conclusions else all(conclusions),
            "predicted_test": {c: p["predicted_test"] for c, p in per_policy.items()},
            "recorded_test": {c: p["recorded_test"] for c, p in per_policy.items()},
            "by_policy": per_policy,
        }
    return profile, out_rbf


# The tracking speeds tried, as fractions of the joint speed limits: a coarse grid over the
# whole range, then the neighbours of its best point at half the spacing.
TRACKING_GRID = tuple(round(0.1 * k, 2) for k in range(1, 11))
TRACKING_REFINE = 0.05


def _run_rmse(policy: Any, model_id: int, e: LoadedEpisode, tracking_speed: float) -> float | None:
    obs, joints = e.arrays.get("observation"), e.arrays.get("joints")
    if obs is None or joints is None:
        return None
    sim = replay_policy(
        policy, obs, e.info.step_period, model_id, tracking_speed=tracking_speed
    ).arrays()["joints"]
    if sim is None:
        return None
    n = min(len(sim), len(joints))
    return float(np.sqrt(np.mean((sim[:n] - joints[:n]) ** 2)))


def calibrate_tracking(
    db: Database,
    by_dataset: dict[str, list[int]],
    recorded_runs: dict[str, dict[str, LoadedEpisode]],
    grid: Sequence[float] = TRACKING_GRID,
) -> dict[str, Any]:
    """The speed at which the recorded robot followed its policy, fitted on the joints alone.

    Each recorded BC run's own human stream is replayed through a model of its dataset with the
    simulated arm tracking at a fraction f of its joint speed limits; f is the one that
    minimises the joint RMSE to the recorded robot over the calibration half of the
    participants (alternate participants, as refinement splits them), and the other half
    checks it. Joints, not RBFs, are fitted, so no RBF the validation then compares is tuned.
    What f absorbs is everything that made the recorded arm slower than ours at full speed:
    the authors' speed setting, the robot's tracking, a true sampling period other than the
    nominal one (DATA-FORMAT.md §2) and any difference between their model and ours.
    """
    who = _order({w for runs in recorded_runs.values() for w in runs})
    calibration, held_out = who[0::2], who[1::2]
    policies = {ds: bc_jobs.load_model(db, ids[0]) for ds, ids in by_dataset.items()}

    def rmse(f: float) -> dict[str, float | None]:
        part: dict[str, list[float]] = {"calibration": [], "held_out": []}
        for ds, ids in by_dataset.items():
            for w, e in recorded_runs[RECORDED_BC[ds]].items():
                r = _run_rmse(policies[ds], ids[0], e, f)
                if r is not None:
                    part["calibration" if w in calibration else "held_out"].append(r)
        return {k: float(np.mean(v)) if v else None for k, v in part.items()}

    return {
        **fit_tracking_grid(rmse, grid),
        "calibration_participants": calibration,
        "held_out_participants": held_out,
        "unit": "rad",
        "note": "fitted on the joint RMSE of the calibration half only; the held-out half "
        "checks it",
    }


def fit_tracking_grid(rmse: Any, grid: Sequence[float] = TRACKING_GRID) -> dict[str, Any]:
    """The tracking speed with the smallest calibration RMSE: ``rmse(f)`` gives
    ``{"calibration": x, "held_out": y}`` for a speed f; the grid, then the best point's
    neighbours at ``TRACKING_REFINE``. Every speed tried, the fitted and the full speed's
    RMSE, and whether the fit improves the held-out half."""
    cache: dict[float, dict[str, float | None]] = {}

    def at(f: float) -> dict[str, float | None]:
        if f not in cache:
            cache[f] = rmse(f)
        return cache[f]

    def fit_of(f: float) -> float:
        v = at(f)["calibration"]
        return math.inf if v is None else v

    # Equal fits (an arm that never needed its full speed fits every speed above what it
    # used) say only "at least this fast": the fastest of them is taken.
    best = min(grid, key=lambda f: (fit_of(f), -f))
    for f in (best - TRACKING_REFINE, best + TRACKING_REFINE):
        f = round(f, 3)
        if 0.0 < f <= 1.0:
            at(f)
    best = min(cache, key=lambda f: (fit_of(f), -f))
    full, fitted = at(1.0), at(best)
    return {
        "tracking_speed": best,
        "rmse_full_speed": full,
        "rmse_fitted": fitted,
        "improves_held_out": fitted["held_out"] is not None
        and full["held_out"] is not None
        and fitted["held_out"] < full["held_out"],
        "tried": [{"tracking_speed": f, **cache[f]} for f in sorted(cache)],
    }


def fit_tracking_to_commands(db: Database, study_id: int) -> dict[str, Any]:
    """The tracking speed of the robot that recorded ``study_id``'s episodes, from the commands
    each episode recorded and the joints the robot then measured
    (:func:`app.controller.screening.track_commands`): no policy is replayed, so nothing but the
    arm is fitted. Every episode recorded by this platform's controller carries both; a
    published import has no commands. The participants are split in alternate halves as
    refinement splits them: the calibration half fits, the held-out half checks."""
    from app.controller.screening import track_commands

    with db.read() as s:
        if s.get(Study, study_id) is None:
            raise NotFound(f"study {study_id} not found")
        infos, _ = repo.list_episodes(s, study_id=study_id)
        arrays = repo.load_step_arrays(s, [i.id for i in infos], ("command", "joints"))
    runs = [
        (i, a)
        for i in infos
        if (a := arrays[i.id])["command"] is not None
        and (joints := a["joints"]) is not None
        and len(joints) >= 2
    ]
    if not runs:
        raise Invalid(
            f"study {study_id} has no episode recorded with its commands (imported data has "
            "none): record episodes with this platform's controller first"
        )
    who = _order({i.participant_code for i, _ in runs})
    calibration, held_out = who[0::2], who[1::2]

    def rmse(f: float) -> dict[str, float | None]:
        part: dict[str, list[float]] = {"calibration": [], "held_out": []}
        for info, a in runs:
            joints = cast(np.ndarray, a["joints"])
            sim = track_commands(
                cast(np.ndarray, a["command"]), joints[0], info.step_period, f, a["timestamp"]
            )
            err = float(np.sqrt(np.mean((sim - joints) ** 2)))
            part["calibration" if info.participant_code in calibration else "held_out"].append(err)
        return {k: float(np.mean(v)) if v else None for k, v in part.items()}

    return _clean_dict(
        {
            "study_id": study_id,
            **fit_tracking_grid(rmse),
            "episodes": len(runs),
            "calibration_participants": calibration,
            "held_out_participants": held_out,
            "unit": "rad",
            "note": "the recorded commands replayed through the simulated arm tracking at each "
            "speed, against the joints the robot measured; fitted on the calibration half",
        }
    )


def _floor(
    db: Database,
    by_dataset: dict[str, list[int]],
    recorded_runs: dict[str, dict[str, LoadedEpisode]],
) -> dict[str, Any]:
    """Each recorded BC run's human stream through a model of its dataset, against the joints
    of the robot recorded in that run: RMSE over steps and joints, mean over runs."""
    out: dict[str, Any] = {}
    every: list[float] = []
    for ds, ids in by_dataset.items():
        policy = bc_jobs.load_model(db, ids[0])
        errs = [
            r
            for e in recorded_runs[RECORDED_BC[ds]].values()
            if (r := _run_rmse(policy, ids[0], e, 1.0)) is not None
        ]
        out[RECORDED_BC[ds]] = {
            "model_id": ids[0],
            "n_runs": len(errs),
            "rmse_mean": _mean(cast(list[float | None], errs)),
            "rmse_sd": _sd(cast(list[float | None], errs)),
        }
        every += errs
    out["all"] = {"n_runs": len(every), "rmse_mean": _mean(cast(list[float | None], every))}
    out["unit"] = "rad"
    return out
