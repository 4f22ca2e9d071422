"""SQLAlchemy models of a study: study → session (participant × study) → section → trial →
episode → steps, plus ratings and the append-only audit trail.

Per-step arrays are stored as JSON lists of floats. Python writes floats with ``repr``, which
round-trips exactly, so an exported episode re-imports to the same numbers.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
    text,
)
from sqlalchemy import false as sa_false
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from app.domain.tasks import FISTBUMP


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    pass


STUDY_KINDS = ("hbf_collection", "rbf_interpretation", "evaluation")
SESSION_STATUSES = ("planned", "running", "paused", "completed", "ended_early")


class Study(Base):
    __tablename__ = "study"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    kind: Mapped[str] = mapped_column(String(40))
    task: Mapped[str] = mapped_column(String(40), default=FISTBUMP.name)
    config: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # "published:<experiment folder>" for imported studies: makes a re-import find its study.
    source: Mapped[str | None] = mapped_column(String(200), unique=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # Counts the design's saved versions (1: as created); each edit before the first session
    # adds one, and a session stores the version it ran under.
    design_version: Mapped[int] = mapped_column(Integer, default=1, server_default=text("1"))
    # Hidden from the study list and closed to new participants; its data stays as it is.
    archived: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sa_false())
    sessions: Mapped[list[StudySession]] = relationship(back_populates="study")
    __table_args__ = (CheckConstraint(f"kind IN {STUDY_KINDS}", name="ck_study_kind"),)


class Participant(Base):
    __tablename__ = "participant"
    id: Mapped[int] = mapped_column(primary_key=True)
    code: Mapped[str] = mapped_column(String(32), unique=True)
    # Where the participant came from, e.g. "evaluation_experiment/subject_3"; never a name.
    external_ref: Mapped[str | None] = mapped_column(String(200))
    excluded: Mapped[bool] = mapped_column(Boolean, default=False)
    excluded_reason: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Demographics(Base):
    """Kept apart from trajectories so that no export carries it unless asked."""

    __tablename__ = "demographics"
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participant.id", ondelete="CASCADE"), primary_key=True
    )
    age_band: Mapped[str | None] = mapped_column(String(20))
    gender: Mapped[str | None] = mapped_column(String(40))
    robot_experience: Mapped[str | None] = mapped_column(String(40))


class StudySession(Base):
    __tablename__ = "session"
    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("study.id", ondelete="CASCADE"))
    participant_id: Mapped[int] = mapped_column(ForeignKey("participant.id"))
    status: Mapped[str] = mapped_column(String(20), default="planned")
    consent_version: Mapped[str | None] = mapped_column(String(40))
    consented_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    ended_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # Position of the participant in the study's counterbalancing table (re-derives orders).
    participant_index: Mapped[int | None] = mapped_column(Integer)
    # The study's design version (Study.design_version) when consent was recorded: the design
    # is frozen from then on, so it is the version the whole session ran under.
    design_version: Mapped[int | None] = mapped_column(Integer)
    # Runner facts that are not rows elsewhere: breaks taken, the rating currently open on
    # the tablet, why the session ended early.
    state: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    study: Mapped[Study] = relationship(back_populates="sessions")
    participant: Mapped[Participant] = relationship()
    sections: Mapped[list[Section]] = relationship(
        back_populates="session", order_by="Section.position"
    )
    __table_args__ = (
        UniqueConstraint("study_id", "participant_id", name="uq_session_participant"),
        CheckConstraint(f"status IN {SESSION_STATUSES}", name="ck_session_status"),
    )


class Section(Base):
    __tablename__ = "section"
    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("session.id", ondelete="CASCADE"))
    position: Mapped[int] = mapped_column(Integer)
    # natural | guided | guided:HBF-k | normal:RBF-k | diversion:RBF-k | wizard_of_oz |
    # natural_bc | guided_bc  (validated in app.domain.conditions)
    condition: Mapped[str] = mapped_column(String(40))
    # The RBF trial a normal/diversion run belongs to (its two runs share a block).
    block: Mapped[int | None] = mapped_column(Integer)
    session: Mapped[StudySession] = relationship(back_populates="sections")
    trials: Mapped[list[Trial]] = relationship(back_populates="section", order_by="Trial.position")
    __table_args__ = (UniqueConstraint("session_id", "position", name="uq_section_position"),)


class Trial(Base):
    __tablename__ = "trial"
    id: Mapped[int] = mapped_column(primary_key=True)
    section_id: Mapped[int] = mapped_column(ForeignKey("section.id", ondelete="CASCADE"))
    position: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(20), default="planned")
    skipped_reason: Mapped[str | None] = mapped_column(Text)
    section: Mapped[Section] = relationship(back_populates="trials")
    episodes: Mapped[list[Episode]] = relationship(back_populates="trial", order_by="Episode.id")
    __table_args__ = (UniqueConstraint("section_id", "position", name="uq_trial_position"),)


class Episode(Base):
    __tablename__ = "episode"
    id: Mapped[int] = mapped_column(primary_key=True)
    trial_id: Mapped[int] = mapped_column(ForeignKey("trial.id", ondelete="CASCADE"))
    # Denormalised for the list filters and exports.
    study_id: Mapped[int] = mapped_column(ForeignKey("study.id", ondelete="CASCADE"), index=True)
    n_steps: Mapped[int] = mapped_column(Integer, default=0)
    step_period: Mapped[float] = mapped_column(Float, default=FISTBUMP.step_period)
    content_hash: Mapped[str | None] = mapped_column(String(64), index=True)
    incomplete: Mapped[bool] = mapped_column(Boolean, default=False)
    excluded: Mapped[bool] = mapped_column(Boolean, default=False)
    excluded_reason: Mapped[str | None] = mapped_column(Text)
    flags: Mapped[list[str]] = mapped_column(JSON, default=list)
    source: Mapped[str | None] = mapped_column(String(300))
    # What the controller's mode chose for this episode (a diversion's sizes and prior, the BC
    # model): the record a manipulation check needs. None for imported episodes.
    mode_info: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # When the recording stopped (completed or aborted); None for imported episodes.
    ended_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    trial: Mapped[Trial] = relationship(back_populates="episodes")
    steps: Mapped[list[Step]] = relationship(
        back_populates="episode", order_by="Step.t", cascade="all, delete-orphan"
    )


STEP_ARRAYS = (
    "observation",  # human pose (task layout; fist-bump: wrist xyz, elbow xyz)
    "human_hand",  # human hand in the robot base frame
    "performer_joints",  # the expert-moved robot (WoZ) or None
    "command",  # what was sent to the robot the participant meets
    "joints",  # measured joints of the robot the participant meets
    "robot_hand",  # its hand position
    "robot_ori",  # its hand orientation
)


class Step(Base):
    __tablename__ = "step"
    id: Mapped[int] = mapped_column(primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episode.id", ondelete="CASCADE"))
    t: Mapped[int] = mapped_column(Integer)
    timestamp: Mapped[float | None] = mapped_column(Float)
    observation: Mapped[list[float] | None] = mapped_column(JSON)
    human_hand: Mapped[list[float] | None] = mapped_column(JSON)
    performer_joints: Mapped[list[float] | None] = mapped_column(JSON)
    command: Mapped[list[float] | None] = mapped_column(JSON)
    joints: Mapped[list[float] | None] = mapped_column(JSON)
    robot_hand: Mapped[list[float] | None] = mapped_column(JSON)
    robot_ori: Mapped[list[float] | None] = mapped_column(JSON)
    timings: Mapped[dict[str, float] | None] = mapped_column(JSON)
    episode: Mapped[Episode] = relationship(back_populates="steps")
    # One row per step: a resent step can never be stored twice.
    __table_args__ = (UniqueConstraint("episode_id", "t", name="uq_step_t"),)


class Rating(Base):
    __tablename__ = "rating"
    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("session.id", ondelete="CASCADE"))
    episode_id: Mapped[int | None] = mapped_column(ForeignKey("episode.id", ondelete="SET NULL"))
    item: Mapped[str] = mapped_column(String(80), default="performance")
    value: Mapped[int] = mapped_column(Integer)
    scale_min: Mapped[int] = mapped_column(Integer, default=1)
    scale_max: Mapped[int] = mapped_column(Integer, default=5)
    # Made by the tablet once per answer; a retried submit carries the same id.
    client_request_id: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # Who gave it: "tablet" (source_ref "tablet_token:ID", the paired link it came through),
    # "experimenter" (source_ref the account name) or "import" (source_ref the file).
    source: Mapped[str] = mapped_column(String(20), default="tablet", server_default="tablet")
    source_ref: Mapped[str | None] = mapped_column(String(120))
    # A changed answer is a new row naming the one it replaces; both are kept, and the
    # effective answer of an (episode, item) is the row nothing supersedes. Unique: a row is
    # superseded at most once, so two concurrent changes cannot both replace it.
    supersedes_id: Mapped[int | None] = mapped_column(
        ForeignKey("rating.id", ondelete="SET NULL"), unique=True
    )
    __table_args__ = (
        CheckConstraint("value >= scale_min AND value <= scale_max", name="ck_rating_range"),
        Index("ix_rating_session", "session_id"),
    )


class AuditEvent(Base):
    """Append-only. Each event stores the hash of the previous one, so an edit breaks the chain."""

    __tablename__ = "audit_event"
    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    actor: Mapped[str] = mapped_column(String(120))
    action: Mapped[str] = mapped_column(String(80))
    target: Mapped[str | None] = mapped_column(String(200))
    details: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    prev_hash: Mapped[str] = mapped_column(String(64))
    hash: Mapped[str] = mapped_column(String(64))
    # The tablet's polls walk one session's newest events back (services.tablet._changeable).
    __table_args__ = (Index("ix_audit_event_target", "target", "id"),)


JOB_STATUSES = ("queued", "running", "done", "failed", "cancelled")


class Job(Base):
    """A background job (BC training): its state lives here so a page reload or a server
    restart finds it where it is."""

    __tablename__ = "job"
    id: Mapped[int] = mapped_column(primary_key=True)
    kind: Mapped[str] = mapped_column(String(40))
    status: Mapped[str] = mapped_column(String(20), default="queued")
    params: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    progress: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    result: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    error: Mapped[str | None] = mapped_column(Text)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    pid: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    finished_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    heartbeat_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    __table_args__ = (CheckConstraint(f"status IN {JOB_STATUSES}", name="ck_job_status"),)


class BCModel(Base):
    """A trained behavioural-cloning policy: the file plus everything needed to trust it."""

    __tablename__ = "bc_model"
    id: Mapped[int] = mapped_column(primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("study.id", ondelete="CASCADE"))
    job_id: Mapped[int | None] = mapped_column(ForeignKey("job.id", ondelete="SET NULL"))
    name: Mapped[str] = mapped_column(String(120))
    dataset: Mapped[str] = mapped_column(String(40))  # natural | guided | selection
    seed: Mapped[int] = mapped_column(Integer)
    path: Mapped[str] = mapped_column(String(300))  # relative to APP_DATA_DIR
    file_sha256: Mapped[str] = mapped_column(String(64))
    hyperparameters: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    # Episode ids and their content hashes at training time.
    dataset_snapshot: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    loss_curve: Mapped[list[float]] = mapped_column(JSON, default=list)
    # e_imit on the Wizard-of-Oz test demonstrations at training time (None: no test set).
    evaluation: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    train_seconds: Mapped[float] = mapped_column(Float, default=0.0)
    code_version: Mapped[str] = mapped_column(String(64), default="unknown")
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # The experimenter's own words about the model, and whether the lists hide it (an archived
    # model stays loadable: studies that used it keep their record).
    note: Mapped[str | None] = mapped_column(Text)
    archived: Mapped[bool] = mapped_column(Boolean, default=False, server_default=sa_false())


ROLES = ("admin", "experimenter")


class User(Base):
    __tablename__ = "user_account"
    id: Mapped[int] = mapped_column(primary_key=True)
    username: Mapped[str] = mapped_column(String(80), unique=True)
    password_hash: Mapped[str] = mapped_column(String(200))
    role: Mapped[str] = mapped_column(String(20))
    disabled: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    __table_args__ = (CheckConstraint(f"role IN {ROLES}", name="ck_user_role"),)


class LoginSession(Base):
    """A login, kept on the server so that logout, a password change or an admin ends it
    (a copied cookie then stops working). Only the token's sha256 is stored."""

    __tablename__ = "login_session"
    id: Mapped[int] = mapped_column(primary_key=True)
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    user_id: Mapped[int] = mapped_column(
        ForeignKey("user_account.id", ondelete="CASCADE"), index=True
    )
    csrf: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    last_seen_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    revoked_reason: Mapped[str | None] = mapped_column(String(40))


class TabletToken(Base):
    """Pairs a participant's tablet with one session: ratings in, nothing out. Only the
    token's sha256 is stored, so a database dump does not hand out working links."""

    __tablename__ = "tablet_token"
    id: Mapped[int] = mapped_column(primary_key=True)
    token_sha256: Mapped[str] = mapped_column(String(64), unique=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("session.id", ondelete="CASCADE"))
    created_by: Mapped[str] = mapped_column(String(80))
    created_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))
    # The link is the HMAC of this nonce under the server's secret key (app.services.tablet):
    # the experimenter's page can show it again, a database dump alone cannot rebuild it.
    # None for links issued before revision 0009 (their token is random: not shown again).
    link_nonce: Mapped[str | None] = mapped_column(String(64))
    # The tablet's last poll, written at most every few seconds (the "connected" indicator).
    last_seen_at: Mapped[datetime | None] = mapped_column(DateTime(timezone=True))


STUDY_ROLES = ("owner", "experimenter", "viewer")


class StudyMember(Base):
    """Who may work in a study, and how (app.services.access): an owner also manages the
    members, an experimenter runs sessions, rates and excludes, a viewer reads. The creator
    becomes its owner. Admins need no row; published studies have none (read-only to all)."""

    __tablename__ = "study_member"
    study_id: Mapped[int] = mapped_column(
        ForeignKey("study.id", ondelete="CASCADE"), primary_key=True
    )
    user_id: Mapped[int] = mapped_column(
        ForeignKey("user_account.id", ondelete="CASCADE"), primary_key=True, index=True
    )
    role: Mapped[str] = mapped_column(String(20))
    added_at: Mapped[datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    __table_args__ = (CheckConstraint(f"role IN {STUDY_ROLES}", name="ck_study_member_role"),)
