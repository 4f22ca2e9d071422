"""Running a study: studies from templates, participants, and sessions driven by the pure
state machine of app.domain.session_flow.

The session's state is never stored as "current step": it is derived each time from the rows
(consent, episodes with their flags, ratings, skipped trials, breaks taken), so a browser
reload, a server restart or a controller crash resumes at the next unfinished step. Every
action is validated and applied inside one write transaction (the write lock orders two taps).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any, cast

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.domain import session_flow as flow
from app.domain.questionnaires import get_block
from app.domain.study import (
    CONDITIONS_BY_KIND,
    PAPER_CONSENT_VERSION,
    STORED,
    StudyConfig,
    StudyKind,
    validate_condition,
)
from app.services.errors import Conflict, Invalid, NotFound, ServiceError
from app.services.importer import new_participant_code
from app.services.ratings import check_episode_in_session
from app.storage import audit
from app.storage.audit import as_utc
from app.storage.db import Database
from app.storage.estop import RESTARTED
from app.storage.models import (
    AuditEvent,
    BCModel,
    Demographics,
    Episode,
    Participant,
    Rating,
    Section,
    Study,
    StudyMember,
    StudySession,
    TabletToken,
    Trial,
    utcnow,
)

# The version of consent recorded in a study without a consent text of its own (the paper form);
# a study with one records StudyConfig.consent_version(), which changes with the text.
CONSENT_VERSION = PAPER_CONSENT_VERSION


# The runner's refusals are the services' kinds (app.services.errors); the name stays for callers.
RunnerError = ServiceError


class DesignInvalid(Invalid):
    """A design its template cannot run; ``fields`` maps each wrong field (the form's names:
    kind, natural_model, guided_model, …) to what is wrong with it."""

    def __init__(self, fields: dict[str, str]) -> None:
        super().__init__("study design: " + "; ".join(fields.values()))
        self.fields = fields


POLICY_SLOTS = ("natural", "guided")


def design_problems(
    s: Session, kind: str, config: StudyConfig, complete: bool = True
) -> dict[str, str]:
    """What keeps ``config`` from running as a ``kind`` study, by field; empty when it can.

    ``complete``: an evaluation study must name both BC models. The API may leave them out
    (to be chosen by PATCH before the first session); the console's form may not."""
    if kind not in CONDITIONS_BY_KIND:
        return {"kind": f"unknown study kind {kind!r}"}
    out: dict[str, str] = {}
    if kind == "evaluation":
        for slot in POLICY_SLOTS:
            field = f"{slot}_model"
            mid = config.models.get(slot)
            if mid is None:
                if complete:
                    out[field] = f"Choose the {slot} BC model: the {slot} BC section runs it."
                continue
            m = s.get(BCModel, mid)
            if m is None:
                out[field] = f"BC model #{mid} does not exist."
            elif m.archived:
                out[field] = f"BC model #{mid} is archived: choose a current one."
            elif m.dataset in POLICY_SLOTS and m.dataset != slot:
                out[field] = (
                    f"BC model #{mid} was trained on the {m.dataset} demonstrations, "
                    f"not the {slot} ones."
                )
            else:
                trained_on = s.get(Study, m.study_id)
                if trained_on is not None and trained_on.task != config.task:
                    out[field] = (
                        f"BC model #{mid} was trained for the {trained_on.task} task, "
                        f"not {config.task}."
                    )
        extra = sorted(set(config.models) - set(POLICY_SLOTS))
        if extra:
            out["models"] = f"unknown BC model slots {extra}: use natural and guided"
    elif config.models:
        out["natural_model"] = "Only an evaluation study runs BC models: choose none."
    if not out:
        # Plan one participant, so an impossible configuration fails now, not with a participant.
        try:
            flow.plan_session(
                cast(StudyKind, kind), config, 0, natural_trials=config.natural_trials
            )  # a kind of CONDITIONS_BY_KIND: checked above
        except (ValueError, KeyError) as e:
            out["kind"] = f"study configuration: {e}"
    return out


def _check_design(s: Session, kind: str, config: StudyConfig, complete: bool) -> None:
    problems = design_problems(s, kind, config, complete)
    if problems:
        raise DesignInvalid(problems)


def create_study(
    db: Database,
    name: str,
    kind: str,
    config: StudyConfig,
    actor: str,
    owner_id: int | None = None,
    complete: bool = False,
) -> int:
    """The new study's id; ``owner_id`` (the creating account) becomes its owner.
    ``complete``: see :func:`design_problems`."""
    # A name of spaces made an empty, unclickable row in the study list; two studies of one
    # name cannot be told apart there.
    name = name.strip()
    if not name:
        raise DesignInvalid({"name": "Give the study a name."})
    with db.write() as s:
        if s.scalar(select(Study.id).where(func.lower(Study.name) == name.lower())) is not None:
            raise DesignInvalid({"name": f"A study named “{name}” already exists: choose another."})
        _check_design(s, kind, config, complete)
        st = Study(name=name, kind=kind, task=config.task, config=config.model_dump())
        s.add(st)
        s.flush()
        if owner_id is not None:
            s.add(StudyMember(study_id=st.id, user_id=owner_id, role="owner"))
        audit.record(s, actor, "study_created", f"study:{st.id}", {"kind": kind, "name": name})
        return st.id


def design_started(s: Session, study_id: int) -> datetime | None:
    """When the study's first session started, or None: the design is editable until then.

    A session has started once its consent is recorded (the participant agreed to this design)
    or it has left "planned"; any episode or rating stored for the study counts too (imported
    or recorded outside a session's plan). The earliest such time is the answer."""
    times: list[datetime] = []
    for consented, started, created, status in s.execute(
        select(
            StudySession.consented_at,
            StudySession.started_at,
            StudySession.created_at,
            StudySession.status,
        ).where(StudySession.study_id == study_id)
    ):
        if consented is not None or started is not None or status != "planned":
            times.append(as_utc(consented or started or created))
    first_episode = s.scalar(
        select(func.min(Episode.created_at)).where(Episode.study_id == study_id)
    )
    if first_episode is not None:
        times.append(as_utc(first_episode))
    first_rating = s.scalar(
        select(func.min(Rating.created_at))
        .join(StudySession, StudySession.id == Rating.session_id)
        .where(StudySession.study_id == study_id)
    )
    if first_rating is not None:
        times.append(as_utc(first_rating))
    return min(times) if times else None


def _study(s: Session, study_id: int) -> Study:
    study = s.get(Study, study_id)
    if study is None:
        raise NotFound(f"study {study_id} not found")
    return study


def _frozen(s: Session, study: Study) -> None:
    if study.source:
        raise Invalid("published studies are read-only: clone it as a new study")
    since = design_started(s, study.id)
    if since is not None:
        raise Conflict(
            f"the design of study {study.id} is frozen: its first session started "
            f"{since:%Y-%m-%d %H:%M} UTC; clone it as a new study to change the design"
        )


def design(db: Database, study_id: int) -> dict[str, Any]:
    """The study's design as the edit form and the API show it."""
    with db.read() as s:
        st = _study(s, study_id)
        since = design_started(s, study_id)
        cfg = _config(st)
        return {
            "id": st.id,
            "name": st.name,
            "kind": st.kind,
            "source": st.source,
            "design_version": st.design_version,
            "archived": st.archived,
            "frozen": since is not None or st.source is not None,
            "started_at": since,
            "config": cfg.model_dump(),
            "problems": list(design_problems(s, st.kind, cfg).values()),
        }


def update_design(
    db: Database,
    study_id: int,
    actor: str,
    name: str | None = None,
    kind: str | None = None,
    config: StudyConfig | None = None,
    complete: bool = False,
) -> dict[str, Any]:
    """Change a study's name, template or configuration while no session has started
    (Conflict after: :func:`design_started`). The sessions planned so far are planned again
    under the new design, and the design version goes up by one."""
    with db.write() as s:
        st = _study(s, study_id)
        _frozen(s, st)
        new_kind = kind if kind is not None else st.kind
        cfg = config if config is not None else _config(st)
        if name is not None:
            name = name.strip()
            if not name:
                raise DesignInvalid({"name": "Give the study a name."})
            other = s.scalar(
                select(Study.id).where(func.lower(Study.name) == name.lower(), Study.id != st.id)
            )
            if other is not None:
                raise DesignInvalid(
                    {"name": f"A study named “{name}” already exists: choose another."}
                )
        _check_design(s, new_kind, cfg, complete)
        # Against the stored config as it loads (defaults filled in): an old config that only
        # lacks the newer fields is no change.
        before = {"name": st.name, "kind": st.kind, **_config(st).model_dump()}
        after = {"name": name if name is not None else st.name, "kind": new_kind,
                 **cfg.model_dump()}  # fmt: skip
        changed = sorted(k for k in after if before.get(k) != after[k])
        if changed:
            st.name, st.kind, st.task = after["name"], new_kind, cfg.task
            st.config = cfg.model_dump()
            st.design_version += 1
            _replan(s, st)
            audit.record(
                s,
                actor,
                "study_design_edited",
                f"study:{st.id}",
                {"changed": changed, "design_version": st.design_version},
            )
    return design(db, study_id)


def _replan(s: Session, study: Study) -> None:
    """Plan the study's (not yet started) sessions again: their sections and trials as the
    edited design has them."""
    for sess in s.scalars(select(StudySession).where(StudySession.study_id == study.id)):
        if sess.participant_index is None:
            continue
        for sec in list(s.scalars(select(Section).where(Section.session_id == sess.id))):
            for tr in list(s.scalars(select(Trial).where(Trial.section_id == sec.id))):
                s.delete(tr)
            s.delete(sec)
        s.flush()
        _plan_rows(s, study, sess)


def _plan_rows(s: Session, study: Study, sess: StudySession) -> None:
    cfg = _config(study)
    index = cast(int, sess.participant_index)  # only planned sessions come here
    plan = flow.plan_session(_kind(study), cfg, index, natural_trials=cfg.natural_trials)
    for sec in plan.sections:
        row = Section(
            session_id=sess.id,
            position=sec.position,
            condition=validate_condition(sec.condition, study.kind),
            block=sec.block,
        )
        s.add(row)
        s.flush()
        for t in sec.trials:
            s.add(Trial(section_id=row.id, position=t.trial_position, status="planned"))


def clone_study(
    db: Database, study_id: int, actor: str, owner_id: int | None = None, name: str | None = None
) -> int:
    """A new study with the same template and configuration (no participants, no data), owned
    by ``owner_id``: how a frozen or published design is changed."""
    with db.read() as s:
        st = _study(s, study_id)
        kind, cfg = st.kind, _config(st)
        new_name = name or _free_name(s, st.name)
    new_id = create_study(db, new_name, kind, cfg, actor, owner_id=owner_id)
    with db.write() as s:
        audit.record(s, actor, "study_cloned", f"study:{new_id}", {"from_study": study_id})
    return new_id


def _free_name(s: Session, name: str) -> str:
    """“name (copy)”, or “name (copy 2)”… when that is taken (study names are unique)."""
    taken = {n.lower() for n in s.scalars(select(Study.name))}
    for i in range(1, len(taken) + 2):
        suffix = " (copy)" if i == 1 else f" (copy {i})"
        candidate = name[: 200 - len(suffix)] + suffix
        if candidate.lower() not in taken:
            return candidate
    raise AssertionError("unreachable: more candidates than taken names")


def set_archived(db: Database, study_id: int, archived: bool, actor: str) -> dict[str, Any]:
    """Archive (hide from the list, refuse new participants) or unarchive a study."""
    with db.write() as s:
        st = _study(s, study_id)
        if st.source:
            raise Invalid("published studies are read-only")
        if st.archived != archived:
            st.archived = archived
            audit.record(
                s, actor, "study_archived" if archived else "study_unarchived", f"study:{st.id}"
            )
    return design(db, study_id)


def _config(study: Study) -> StudyConfig:
    # STORED: a design saved before r_div's range existed still loads.
    return StudyConfig.model_validate(study.config or {}, context=STORED)


def _kind(study: Study) -> StudyKind:
    return cast(StudyKind, study.kind)  # create_study stores only the kinds StudyKind names


def add_participant(
    db: Database, study_id: int, demographics: dict[str, str | None] | None, actor: str
) -> dict[str, Any]:
    """A pseudonymous participant with a planned session: sections and trials as rows."""
    with db.write() as s:
        study = s.get(Study, study_id)
        if study is None:
            raise NotFound(f"study {study_id} not found")
        if study.source:
            raise Invalid("published studies are read-only: create a new study")
        if study.archived:
            raise Conflict(
                f"study {study_id} ({study.name}) is archived: it takes no new participants "
                "(unarchive it on its page first)"
            )
        index = len(
            list(s.scalars(select(StudySession.id).where(StudySession.study_id == study_id)))
        )
        p = Participant(code=new_participant_code())
        s.add(p)
        s.flush()
        if demographics and any(demographics.values()):
            s.add(Demographics(participant_id=p.id, **demographics))
        sess = StudySession(
            study_id=study_id,
            participant_id=p.id,
            status="planned",
            participant_index=index,
            state={},
        )
        s.add(sess)
        s.flush()
        _plan_rows(s, study, sess)
        audit.record(s, actor, "participant_added", f"session:{sess.id}", {"code": p.code})
        return {"participant_id": p.id, "code": p.code, "session_id": sess.id, "index": index}


@dataclass
class Loaded:
    study: Study
    session: StudySession
    plan: flow.SessionPlan
    facts: flow.SessionFacts
    trial_ids: dict[tuple[int, int], int]


# Actions an imported session (recorded elsewhere, no plan) may still take: its episodes can
# be rated and its participant can answer the questionnaire.
PLANLESS_ACTIONS = ("open_rating", "open_questionnaire", "close_questionnaire", "rate")


def _load(s: Session, session_id: int, planless_ok: bool = False) -> Loaded:
    sess = s.get(StudySession, session_id)
    if sess is None:
        raise NotFound(f"session {session_id} not found")
    study = cast(Study, s.get(Study, sess.study_id))  # a session's study is never deleted
    cfg = _config(study)
    if sess.participant_index is None:
        if not planless_ok:
            raise Invalid("an imported session has no plan: it cannot be run")
        plan = flow.SessionPlan(_kind(study), 0, cfg.order_design, cfg.master_seed, 0.0, ())
    else:
        plan = flow.plan_session(
            _kind(study), cfg, sess.participant_index, natural_trials=cfg.natural_trials
        )
    rows = s.execute(
        select(Section.position, Trial.position, Trial.id, Trial.status, Trial.skipped_reason)
        .join(Trial, Trial.section_id == Section.id)
        .where(Section.session_id == session_id)
    ).all()
    trial_ids = {(sp, tp): tid for sp, tp, tid, _, _ in rows}
    by_trial: dict[int, list[flow.EpisodeFact]] = {tid: [] for tid in trial_ids.values()}
    episodes = list(
        s.scalars(
            select(Episode)
            .where(Episode.trial_id.in_(list(trial_ids.values())))
            .order_by(Episode.id)
        )
    )
    cut_off = _cut_off(s, session_id) if any(_unended(ep) for ep in episodes) else set()
    for ep in episodes:
        recording = _unended(ep) and ep.id not in cut_off and _within_recording(ep, cfg)
        by_trial[ep.trial_id].append(
            flow.EpisodeFact(ep.id, ep.excluded, ep.incomplete, recording=recording)
        )
    rated = set(
        s.scalars(
            select(Rating.episode_id).where(
                Rating.session_id == session_id, Rating.item == "performance"
            )
        )
    )
    trials = {}
    for sp, tp, tid, status, reason in rows:
        eps = tuple(by_trial[tid])
        trials[(sp, tp)] = flow.TrialFacts(
            episodes=eps,
            rated=frozenset(e.id for e in eps if e.id in rated),
            skipped=(reason or "skipped") if status == "skipped" else None,
        )
    state = sess.state or {}
    opened = state.get("open_rating")
    planned_items = {it.id for b in cfg.questionnaires for it in get_block(b).items}
    answered_items = (
        set(
            s.scalars(
                select(Rating.item).where(
                    Rating.session_id == session_id, Rating.episode_id.is_(None)
                )
            )
        )
        if planned_items
        else set()
    )
    facts = flow.SessionFacts(
        consented=sess.consented_at is not None,
        consent_version=sess.consent_version,
        status=cast(flow.SessionStatus, sess.status),  # only the flow's statuses are stored
        trials=trials,
        breaks_taken=frozenset(state.get("breaks_taken", [])),
        ended_reason=state.get("ended_reason"),
        open_rating=(opened["episode_id"], opened.get("item", "performance")) if opened else None,
        open_questionnaire=tuple(state.get("open_questionnaire") or ()),
        questionnaire_items=len(planned_items),
        questionnaire_answered=len(planned_items & answered_items),
        finish_reason=state.get("finish_reason"),
    )
    return Loaded(study, sess, plan, facts, trial_ids)


# How long after its nominal length an episode that never ended still counts as being
# recorded (a stalled loop, a slow last flush); later, the controller was lost meanwhile.
RECORDING_GRACE_S = 30.0


def _unended(ep: Episode) -> bool:
    """Started by the controller and not ended (yet): being recorded, or cut off."""
    return ep.incomplete and ep.ended_at is None and (ep.source or "").startswith("controller")


def _within_recording(ep: Episode, cfg: StudyConfig) -> bool:
    age = (utcnow() - as_utc(ep.created_at)).total_seconds()
    return age <= cfg.steps * cfg.step_period + RECORDING_GRACE_S


def _cut_off(s: Session, session_id: int) -> set[int]:
    """Episodes of the session a restarted controller reported unfinished (never recording)."""
    out: set[int] = set()
    for details in s.scalars(
        select(AuditEvent.details).where(
            AuditEvent.target == f"session:{session_id}", AuditEvent.action == RESTARTED
        )
    ):
        out.update(int(e) for e in (details or {}).get("episodes_cut_off", []))
    return out


def session_view(db: Database, session_id: int) -> dict[str, Any]:
    with db.read() as s:
        ld = _load(s, session_id)
        # A session's participant and study are never deleted: s.get finds them (also below).
        participant = cast(Participant, s.get(Participant, ld.session.participant_id))
        step = flow.next_step(ld.plan, ld.facts)
        return {
            "session_id": session_id,
            "study": {"id": ld.study.id, "name": ld.study.name, "kind": ld.study.kind},
            "participant": participant.code,
            "status": ld.session.status,
            "step": step.to_dict(),
            "message": step.message,
            "progress": progress_view(ld.plan, ld.facts, step),
            "plan": ld.plan.to_dict(),
            "open_rating": (ld.session.state or {}).get("open_rating"),
            "questionnaires": _config(ld.study).questionnaires,
            "consent_version": _config(ld.study).consent_version(),
            "consent_text": _config(ld.study).consent_text,
            "design_version": ld.session.design_version or ld.study.design_version,
            # Whether a tablet is paired; its link itself comes from GET /api/sessions/{id}/tablet
            # (experimenters only), pairing again issues a new link and revokes the old one.
            "tablet_paired": cast(  # a count is never None
                int,
                s.scalar(
                    select(func.count(TabletToken.id)).where(
                        TabletToken.session_id == session_id, TabletToken.revoked_at.is_(None)
                    )
                ),
            )
            > 0,
            "trial_id": ld.trial_ids.get(step.trial.key) if step.trial else None,
            "redo_target": _redo(ld),
            "questionnaire_status": {
                "items": ld.facts.questionnaire_items,
                "answered": ld.facts.questionnaire_answered,
                "open": bool(ld.facts.open_questionnaire),
                # Why "finish" asks for a reason now, in words (None: it does not).
                "unanswered": flow.questionnaire_unanswered(ld.facts),
                "finish_reason": ld.facts.finish_reason,
            },
        }


def progress_view(
    plan: flow.SessionPlan, facts: flow.SessionFacts, step: flow.Step
) -> dict[str, Any]:
    """The domain's progress, plus ``completed`` (finished and not skipped: the domain's
    ``done`` counts a skipped trial as finished) and each trial's status for the plan table:
    done, skipped (with its reason), current or pending."""
    pr = flow.progress(plan, facts)
    trials = []
    for t in plan.trials:
        tf = facts.trial(t.key)
        if tf.skipped is not None:
            status = "skipped"
        elif flow.trial_finished(t, tf):
            status = "done"
        elif step.trial is not None and step.trial.key == t.key:
            status = "current"
        else:
            status = "pending"
        trials.append(
            {
                "section_position": t.section_position,
                "trial_position": t.trial_position,
                "status": status,
                "reason": tf.skipped,
            }
        )
    return pr | {"completed": pr["done"] - pr["skipped"], "trials": trials}


def _redo(ld: Loaded) -> dict[str, Any] | None:
    target = flow.redo_target(ld.plan, ld.facts)
    if target is None:
        return None
    trial, eid = target
    return {"trial": list(trial.key), "episode_id": eid}


def act(db: Database, session_id: int, action: flow.Action, actor: str) -> dict[str, Any]:
    """Validate and apply one action in one transaction: the domain's transition function
    gives the new facts, and :func:`_store` writes what changed."""
    with db.write() as s:
        apply_in(s, session_id, action, actor)
    return session_view(db, session_id)


def apply_in(s: Session, session_id: int, action: flow.Action, actor: str) -> bool:
    """:func:`act` inside the caller's transaction; True when something was stored."""
    ld = _load(s, session_id, planless_ok=action.kind in PLANLESS_ACTIONS)
    if action.kind == "consent" and not ld.facts.consented:
        wanted = _config(ld.study).consent_version()
        if action.consent_version != wanted:
            raise Conflict(
                f"consent version {action.consent_version!r} is not this study's consent text "
                f"({wanted}): reload the page and read the participant the current text"
            )
    try:
        after = flow.apply_action(ld.plan, ld.facts, action)
    except flow.FlowError as e:
        raise Conflict(str(e)) from None
    if after is ld.facts:
        return False
    _store(s, ld, after, action)
    audit.record(
        s,
        actor,
        f"session_{action.kind}",
        f"session:{session_id}",
        {k: v for k, v in vars(action).items() if v not in (None, False)}
        | ({"item": action.item} if action.kind == "open_rating" else {}),
    )
    return True


def close_rating_in(s: Session, session_id: int, episode_id: int) -> None:
    """A rating of ``episode_id`` was stored in this transaction: lock the tablet again if it
    showed that rating (the domain's close_rating)."""
    ld = _load(s, session_id, planless_ok=True)
    after = flow.close_rating(ld.facts, episode_id)
    if after is not ld.facts:
        _store(s, ld, after, flow.Action("rate", episode_id=episode_id))


def _store(s: Session, ld: Loaded, after: flow.SessionFacts, a: flow.Action) -> None:
    """Write the difference between the loaded facts and ``after``: the rows and runner state
    the next load turns back into ``after`` (plus the times, which facts do not hold)."""
    before, sess = ld.facts, ld.session
    state = dict(sess.state or {})
    now = utcnow()
    if after.consented and not before.consented:
        sess.consent_version, sess.consented_at = after.consent_version, now
        # Consent freezes the design: the version now is the one the session runs under.
        sess.design_version = ld.study.design_version
    if after.status != before.status:
        sess.status = after.status
        if after.status == "running" and sess.started_at is None:
            sess.started_at = now
        if after.status == "paused":
            # Each pause as [paused at, resumed at]: the export reports how long it paused.
            state["pauses"] = [*state.get("pauses", []), [now.isoformat(), None]]
        if before.status == "paused":
            pauses = [list(p) for p in state.get("pauses", [])]
            if pauses and pauses[-1][1] is None:
                pauses[-1][1] = now.isoformat()
            state["pauses"] = pauses
        if after.status in ("completed", "ended_early"):
            sess.ended_at = now
    for key, tf in after.trials.items():
        was = before.trial(key)
        if tf.skipped and not was.skipped:
            trial = cast(Trial, s.get(Trial, ld.trial_ids[key]))  # a trial of the loaded plan
            trial.status, trial.skipped_reason = "skipped", tf.skipped
        excluded_before = {e.id for e in was.episodes if e.excluded}
        for ep in tf.episodes:
            if ep.excluded and ep.id not in excluded_before:
                row = cast(Episode, s.get(Episode, ep.id))  # an episode of the loaded facts
                row.excluded, row.excluded_reason = True, f"redo: {a.reason}"
    if after.breaks_taken != before.breaks_taken:
        state["breaks_taken"] = sorted(after.breaks_taken)
    if after.ended_reason != before.ended_reason:
        state["ended_reason"] = after.ended_reason
    if after.open_rating != before.open_rating:
        state["open_rating"] = (
            {"episode_id": after.open_rating[0], "item": after.open_rating[1]}
            if after.open_rating
            else None
        )
    if after.open_questionnaire != before.open_questionnaire:
        state["open_questionnaire"] = list(after.open_questionnaire) or None
    if after.finish_reason != before.finish_reason:
        state["finish_reason"] = after.finish_reason
    # start_recording, episode_recorded and rate leave their trace elsewhere (the controller
    # writes the episode, the tablet the rating).
    sess.state = state


def open_rating(db: Database, session_id: int, episode_id: int, item: str, actor: str) -> None:
    """Show the rating of ``episode_id`` on the session's tablet (the domain's open_rating)."""
    with db.write() as s:
        check_episode_in_session(s, episode_id, session_id)
        rated = s.scalar(
            select(Rating.id).where(
                Rating.session_id == session_id,
                Rating.episode_id == episode_id,
                Rating.item == item,
            )
        )
        if rated is not None:
            raise Conflict(
                f"episode {episode_id} is already rated for {item!r}: redo the trial to rate again",
            )
        apply_in(s, session_id, flow.Action("open_rating", episode_id=episode_id, item=item), actor)


def open_questionnaire(db: Database, session_id: int, actor: str) -> list[str]:
    """Show the study's end-of-session questionnaire on the tablet."""
    with db.write() as s:
        sess = s.get(StudySession, session_id)
        if sess is None:
            raise NotFound(f"session {session_id} not found")
        blocks = _config(cast(Study, s.get(Study, sess.study_id))).questionnaires
        if not blocks:
            raise Invalid("this study has no questionnaire blocks")
        apply_in(s, session_id, flow.Action("open_questionnaire", blocks=tuple(blocks)), actor)
    return list(blocks)


def recording_request(
    db: Database, session_id: int, replay_episode_id: int | None
) -> dict[str, Any]:
    """What the controller needs to record the current trial (validated as start_recording)."""
    with db.read() as s:
        ld = _load(s, session_id)
        step = flow.next_step(ld.plan, ld.facts)
        if step.trial is None:
            raise Conflict(f"nothing to record: {step.message}")
        try:
            flow.validate_action(
                ld.plan, ld.facts, flow.Action("start_recording", trial=step.trial.key)
            )
        except flow.FlowError as e:
            raise Conflict(str(e)) from None
        cfg = _config(ld.study)
        mode = step.trial.controller_mode
        if mode.startswith("bc:") and not mode[3:].isdigit():
            model_id = cfg.models.get(mode[3:])
            if model_id is None:
                raise Invalid(f"no {mode[3:]} BC model chosen for this study")
            mode = f"bc:{model_id}"
        return {
            "trial_id": ld.trial_ids[step.trial.key],
            "mode": mode,
            "study_id": ld.study.id,
            "r_div": cfg.r_div,
            "steps": cfg.steps,
            "step_period": cfg.step_period,
            "replay_episode_id": replay_episode_id,
        }


def study_overview(db: Database, study_id: int) -> dict[str, Any]:
    """Progress per participant, the counterbalancing table and data health."""
    with db.read() as s:
        study = s.get(Study, study_id)
        if study is None:
            raise NotFound(f"study {study_id} not found")
        sessions = list(
            s.scalars(
                select(StudySession)
                .where(StudySession.study_id == study_id)
                .order_by(StudySession.id)
            )
        )
        rows = []
        skipped: list[dict[str, Any]] = []
        for sess in sessions:
            p = cast(Participant, s.get(Participant, sess.participant_id))
            row = {
                "session_id": sess.id,
                "code": p.code,
                "status": sess.status,
                "excluded": p.excluded,
            }
            if sess.participant_index is not None:
                ld = _load(s, sess.id)
                pr = flow.progress(ld.plan, ld.facts)
                # A skipped trial is finished but not done: it has no recording to analyse.
                row |= {
                    "done": pr["done"] - pr["skipped"],
                    "skipped": pr["skipped"],
                    "total": pr["total"],
                    "step": flow.next_step(ld.plan, ld.facts).kind,
                }
                for (sp, tp), tf in sorted(ld.facts.trials.items()):
                    if tf.skipped is not None:
                        skipped.append(
                            {
                                "session_id": sess.id,
                                "participant": p.code,
                                "section": sp,
                                "condition": ld.plan.section(sp).condition,
                                "trial": tp,
                                "reason": tf.skipped,
                            }
                        )
            rows.append(row)
        eps = list(s.scalars(select(Episode).where(Episode.study_id == study_id)))
        rated = set(
            s.scalars(
                select(Rating.episode_id)
                .join(Episode, Episode.id == Rating.episode_id)
                .where(Episode.study_id == study_id)
            )
        )
        needs_rating = study.kind != "hbf_collection"
        health = {
            "episodes": len(eps),
            "incomplete": [e.id for e in eps if e.incomplete],
            "skipped": skipped,
            "excluded": [{"id": e.id, "reason": e.excluded_reason} for e in eps if e.excluded],
            "missing_ratings": [
                e.id
                for e in eps
                if needs_rating and not e.incomplete and not e.excluded and e.id not in rated
            ],
        }
        cfg = _config(study)
        try:
            table = flow.order_table(_kind(study), cfg, max(len(sessions), 1) + 3)
        except (ValueError, KeyError) as e:
            table, health["orders_note"] = [], str(e)
        return {
            "study": {
                "id": study.id,
                "name": study.name,
                "kind": study.kind,
                "source": study.source,
            },
            "config": cfg.model_dump(),
            "participants": rows,
            "order_table": table,
            "health": health,
            # Said on the study page before a participant comes (an API-made evaluation study
            # may still lack its models).
            "design_problems": list(design_problems(s, study.kind, cfg).values()),
        }
