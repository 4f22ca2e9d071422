"""The csv export's tables, described once: the writer, ``datapackage.json`` (Frictionless
Data Package with a Table Schema per file) and ``CODEBOOK.md`` all come from here, so the
files, their schema and their documentation cannot drift apart.

Conventions of every table: UTF-8, comma-separated, LF line ends, a header row; booleans are
``1``/``0``; an empty cell is a missing value; times are UTC ISO 8601 (``…Z``); floats are
written with Python's ``repr`` (shortest round-trip form). A text cell that a spreadsheet would
run as a formula (starting with ``=``, ``+``, ``-``, ``@``) is prefixed with ``'``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from app.domain import timing
from app.domain.robots import pepper


@dataclass(frozen=True)
class Col:
    name: str
    type: str  # Table Schema type: integer, number, string, boolean, datetime
    description: str
    unit: str | None = None
    required: bool = False
    enum: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Table:
    name: str  # file name without .csv
    title: str
    description: str
    columns: tuple[Col, ...]
    primary_key: tuple[str, ...] = ()
    foreign_keys: tuple[tuple[tuple[str, ...], str, tuple[str, ...]], ...] = ()
    optional: bool = False  # written only when asked (demographics)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def path(self) -> str:
        return f"{self.name}.csv"

    @property
    def header(self) -> list[str]:
        return [c.name for c in self.columns]


P = Col("participant", "string", "pseudonymous participant code", required=True)
SESS = Col("session_id", "integer", "session id (one per participant and study)", required=True)
EP = Col("episode_id", "integer", "episode id (one recorded run)", required=True)
SECPOS = Col("section_position", "integer", "position of the section in the session (0-based)")
COND = Col(
    "condition",
    "string",
    "section condition: natural, guided[:HBF-k], normal:RBF-k, diversion:RBF-k, "
    "wizard_of_oz, natural_bc, guided_bc",
)
BLOCK = Col("block", "integer", "RBF trial block shared by a normal and a diversion run")
TRIAL = Col("trial", "integer", "position of the trial in its section (0-based)")
SUBMITTED = Col("submitted_at", "datetime", "when the server stored the answer (UTC)")
SOURCE = Col(
    "source",
    "string",
    "who gave the answer: the participant's paired tablet, an experimenter entering it, or "
    "an import",
    enum=("tablet", "experimenter", "import"),
)
SOURCE_REF = Col(
    "source_ref",
    "string",
    "tablet_token:ID for a tablet link, the account name for an experimenter",
)
CRID = Col(
    "client_request_id",
    "string",
    "id the client made once per answer; a retried submit carries the same id (stored once)",
)
P_EXCL = Col("participant_excluded", "boolean", "the participant is excluded from the analyses")
# A changed answer is a new row superseding the earlier one; both are exported, and the
# analyses use the effective rows only (superseded_by empty).
SUPERSEDES = Col("supersedes_id", "integer", "the earlier answer this one changed (empty: none)")
SUPERSEDED_BY = Col(
    "superseded_by", "integer", "the later answer that changed this one (empty: it stands)"
)

_JOINTS = pepper.JOINT_NAMES


def _step_columns() -> tuple[Col, ...]:
    cols = [
        Col("study_id", "integer", "study id", required=True),
        Col("study_kind", "string", "hbf_collection, rbf_interpretation or evaluation"),
        P,
        SESS,
        SECPOS,
        COND,
        BLOCK,
        TRIAL,
        EP,
        Col("episode_excluded", "boolean", "the episode is excluded (see episodes.csv)"),
        Col("episode_incomplete", "boolean", "the recording did not end normally"),
        Col("t", "integer", "control step index within the episode (0-based)", required=True),
        Col("timestamp", "number", "controller clock at the step, if recorded", unit="s"),
    ]
    for ax in "xyz":
        cols.append(
            Col(f"wrist_{ax}", "number", f"human right wrist {ax} (camera frame)", unit="m")
        )
    for ax in "xyz":
        cols.append(
            Col(f"elbow_{ax}", "number", f"human right elbow {ax} (camera frame)", unit="m")
        )
    for ax in "xyz":
        cols.append(
            Col(f"human_hand_{ax}", "number", f"human hand {ax} in the robot base frame", unit="m")
        )
    for j in _JOINTS:
        cols.append(
            Col(j, "number", f"measured joint {j} of the robot the participant met", unit="rad")
        )
    for ax in "xyz":
        cols.append(Col(f"robot_hand_{ax}", "number", f"robot hand position {ax}", unit="m"))
    for ax in "xyz":
        cols.append(Col(f"robot_hand_w{ax}", "number", f"robot hand orientation w{ax}", unit="rad"))
    for j in _JOINTS:
        cols.append(Col(f"command_{j}", "number", f"joint {j} commanded to the robot", unit="rad"))
    for j in _JOINTS:
        cols.append(
            Col(
                f"performer_joints_{j}",
                "number",
                f"joint {j} of the expert-moved robot (WoZ)",
                unit="rad",
            )
        )
    for key in timing.STEP_TIMINGS:
        cols.append(
            Col(
                timing_column(key),
                "number",
                f"control loop: {timing.DESCRIPTIONS[key]} (empty: not recorded at this step)",
                unit="ms",
            )
        )
    return tuple(cols)


def timing_column(key: str) -> str:
    """The steps.csv column of a control-loop timing (app.domain.timing)."""
    return f"timing_{key}_ms"


TABLES: tuple[Table, ...] = (
    Table(
        "steps",
        "Steps",
        "One row per control step of every episode (the trajectories).",
        _step_columns(),
        primary_key=("episode_id", "t"),
        foreign_keys=((("episode_id",), "episodes", ("episode_id",)),),
    ),
    Table(
        "episodes",
        "Episodes",
        "One row per recorded episode (run).",
        (
            EP,
            P,
            SESS,
            SECPOS,
            COND,
            BLOCK,
            TRIAL,
            Col(
                "mode",
                "string",
                "what drove the robot: natural, guided, normal, diversion, wizard_of_oz, "
                "natural_bc, guided_bc",
            ),
            Col("rbf", "string", "the RBF of a normal/diversion run (RBF-k)"),
            Col(
                "r_div",
                "number",
                "diversion ratio r_div = |φ_nor − φ_div| / |φ_nor| of the study, for diversion runs",
            ),
            Col(
                "mode_info",
                "string",
                "JSON: what the controller's mode chose (a diversion's sizes and prior, the BC "
                "model); empty for imported episodes",
            ),
            Col("n_steps", "integer", "steps stored"),
            Col("step_period", "number", "nominal control period", unit="s"),
            Col("started_at", "datetime", "when the episode row was created (UTC)"),
            Col("ended_at", "datetime", "when the recording stopped (UTC); empty if imported"),
            Col("complete", "boolean", "the recording ended normally and is hashed"),
            Col("excluded", "boolean", "excluded from training and statistics (kept)"),
            Col("excluded_reason", "string", "why it is excluded (a redo says redo: …)"),
            Col(
                "flags",
                "string",
                "flags separated by ';' (e.g. frozen_pose, estopped; a recorded "
                "episode's mode:MODE and pose:SOURCE:MODEL, e.g. pose:video:full)",
            ),
            Col("content_sha256", "string", "sha256 of the episode's step arrays"),
            Col("source", "string", "controller, or the published file it was imported from"),
        ),
        primary_key=("episode_id",),
        foreign_keys=((("session_id",), "sessions", ("session_id",)),),
    ),
    Table(
        "ratings",
        "Ratings",
        "One row per Likert rating of an episode (the primary outcome).",
        (
            Col("rating_id", "integer", "rating id", required=True),
            P,
            SESS,
            EP,
            SECPOS,
            COND,
            BLOCK,
            TRIAL,
            Col("item", "string", "rating item (performance: 'How well did the robot perform…')"),
            Col("value", "integer", "the answer", required=True),
            Col("scale_min", "integer", "lowest value of the scale (1 = very poor)"),
            Col("scale_max", "integer", "highest value of the scale (5 = excellent)"),
            SUBMITTED,
            SOURCE,
            SOURCE_REF,
            CRID,
            Col("episode_excluded", "boolean", "its episode is excluded (left out of the tests)"),
            Col("episode_incomplete", "boolean", "its episode is incomplete"),
            P_EXCL,
            SUPERSEDES,
            SUPERSEDED_BY,
        ),
        primary_key=("rating_id",),
        foreign_keys=((("episode_id",), "episodes", ("episode_id",)),),
    ),
    Table(
        "questionnaires",
        "Questionnaire answers",
        "One row per answered end-of-session questionnaire item.",
        (
            Col("rating_id", "integer", "answer id", required=True),
            P,
            SESS,
            Col("block", "string", "questionnaire block (e.g. godspeed_likeability)"),
            Col("item", "string", "item id (block.N)", required=True),
            Col("item_left", "string", "anchor at scale_min"),
            Col("item_right", "string", "anchor at scale_max"),
            Col("item_version", "string", "version of the block's wording and scale"),
            Col("reversed", "boolean", "scored in reverse"),
            Col("value", "integer", "the answer", required=True),
            Col("scale_min", "integer", "lowest value of the scale"),
            Col("scale_max", "integer", "highest value of the scale"),
            SUBMITTED,
            SOURCE,
            SOURCE_REF,
            CRID,
            P_EXCL,
            SUPERSEDES,
            SUPERSEDED_BY,
        ),
        primary_key=("rating_id",),
        foreign_keys=((("session_id",), "sessions", ("session_id",)),),
    ),
    Table(
        "sessions",
        "Sessions",
        "One row per participant's session: consent, timing and section order.",
        (
            SESS,
            P,
            Col(
                "participant_ref",
                "string",
                "where the participant came from (a published subject folder); never a name",
            ),
            Col("participant_index", "integer", "row of the counterbalancing table (0-based)"),
            Col("status", "string", "planned, running, paused, completed, ended_early"),
            Col(
                "consent_version",
                "string",
                "version of the consent text agreed to (v1: the paper form; text-<sha256 prefix>: "
                "the study's consent text, in study.json)",
            ),
            Col(
                "design_version",
                "integer",
                "the study's design version the session ran under (set when consent is recorded)",
            ),
            Col("consented_at", "datetime", "when consent was recorded (UTC)"),
            Col("started_at", "datetime", "when the session started (UTC)"),
            Col("ended_at", "datetime", "when it was finished or ended early (UTC)"),
            Col("pauses", "integer", "number of pauses"),
            Col("paused_seconds", "number", "time spent paused (closed pauses)", unit="s"),
            Col("ended_early_reason", "string", "why the session ended early"),
            Col("order_design", "string", "counterbalancing design (williams, latin, random)"),
            Col("master_seed", "integer", "the study's master seed for the orders"),
            Col("planned_order", "string", "section conditions in planned order, ' > '-separated"),
            Col(
                "actual_order",
                "string",
                "sections in the order their first episode was recorded, ' > '-separated",
            ),
            P_EXCL,
            Col("participant_excluded_reason", "string", "why the participant is excluded"),
            Col("estops", "integer", "emergency stops pressed during the session"),
            Col(
                "estop_releases",
                "string",
                "who released each e-stop, from which address, at what time (UTC), "
                "'; '-separated (e.g. 'alice from 10.0.0.5 at 14:03:12')",
            ),
            Col(
                "controller_losses",
                "integer",
                "times the controller could not be reached while the session ran",
            ),
            Col(
                "controller_restarts", "integer", "times the controller came back as a new process"
            ),
            Col(
                "questionnaire_skipped_reason",
                "string",
                "why the session was finished with its questionnaire (partly) unanswered "
                "(the experimenter's words; empty when it was answered)",
            ),
            Col(
                "episodes_cut_off",
                "string",
                "ids of episodes a controller restart found unfinished (incomplete), ';'-separated",
            ),
        ),
        primary_key=("session_id",),
    ),
    Table(
        "trials",
        "Trials",
        "One row per planned trial: done, skipped (with reason) or redone.",
        (
            Col("trial_id", "integer", "trial id", required=True),
            SESS,
            P,
            SECPOS,
            COND,
            BLOCK,
            TRIAL,
            Col(
                "status",
                "string",
                "planned, done, skipped, redone",
                enum=("planned", "done", "skipped", "redone"),
            ),
            Col("skipped_reason", "string", "why it was skipped"),
            Col("episodes", "integer", "episodes recorded for it (redos included)"),
            Col("redos", "integer", "episodes excluded by a redo"),
            Col(
                "kept_episode_id",
                "integer",
                "the episode that counts (last complete, not excluded)",
            ),
        ),
        primary_key=("trial_id",),
        foreign_keys=((("session_id",), "sessions", ("session_id",)),),
    ),
    Table(
        "features",
        "Features",
        "Every candidate HBF and RBF of the task per episode, with its status.",
        (
            EP,
            P,
            COND,
            Col("feature", "string", "HBF-k or RBF-k", required=True),
            Col("kind", "string", "HBF or RBF"),
            Col("name", "string", "what the feature measures"),
            Col("value", "number", "the value (empty when undefined)"),
            Col("unit", "string", "unit of value"),
            Col(
                "status",
                "string",
                "ok; censored (a velocity over the observed part of a phase the recording cuts); "
                "bound (a lower/upper bound); undefined (the phase is not in the recording)",
                enum=("ok", "censored", "bound", "undefined"),
            ),
            Col("bound", "string", "lower or upper, for a bound"),
            Col("censored", "string", "start, end or both: where the phase is cut off"),
            Col("reason", "string", "why undefined, or what the bound is"),
            Col("settings", "string", "JSON: the task parameters that produced it"),
        ),
        primary_key=("episode_id", "feature"),
        foreign_keys=((("episode_id",), "episodes", ("episode_id",)),),
    ),
    Table(
        "participants_wide",
        "Ratings, wide",
        "One row per participant, one column per condition × item: the mean of that "
        "participant's ratings over its trials (excluded and incomplete episodes and excluded "
        "participants left out), ready for a paired test in R, JASP or SPSS. Columns are "
        "named CONDITION__ITEM; they are listed in the schema per export.",
        (P,),
        primary_key=("participant",),
    ),
    Table(
        "demographics",
        "Demographics",
        "Only when an admin asked for it: one row per participant, apart from every other table.",
        (
            P,
            Col("age_band", "string", "age band"),
            Col("gender", "string", "gender as given"),
            Col("robot_experience", "string", "experience with robots"),
        ),
        primary_key=("participant",),
        optional=True,
    ),
)
BY_NAME = {t.name: t for t in TABLES}


def wide_columns(columns: list[str]) -> tuple[Col, ...]:
    return (P,) + tuple(
        Col(c, "number", f"mean rating of {c.replace('__', ', item ')}") for c in columns
    )


def table_schema(t: Table, columns: tuple[Col, ...] | None = None) -> dict[str, Any]:
    fields = []
    for c in columns or t.columns:
        f: dict[str, Any] = {"name": c.name, "type": c.type, "description": c.description}
        if c.type == "boolean":
            f["trueValues"], f["falseValues"] = ["1"], ["0"]
        if c.unit:
            f["unit"] = c.unit
        cons: dict[str, Any] = {}
        if c.required:
            cons["required"] = True
        if c.enum:
            cons["enum"] = list(c.enum)
        if cons:
            f["constraints"] = cons
        fields.append(f)
    schema: dict[str, Any] = {"fields": fields, "missingValues": [""]}
    if t.primary_key:
        schema["primaryKey"] = list(t.primary_key)
    if t.foreign_keys:
        schema["foreignKeys"] = [
            {"fields": list(src), "reference": {"resource": res, "fields": list(dst)}}
            for src, res, dst in t.foreign_keys
        ]
    return schema


def datapackage(
    study: dict[str, Any], tables: list[tuple[Table, tuple[Col, ...] | None]], created: str
) -> dict[str, Any]:
    """A Frictionless Data Package descriptor for the tables written."""
    names = {t.name for t, _ in tables}
    resources = []
    for t, cols in tables:
        schema = table_schema(t, cols)
        # A foreign key to a table this export does not hold would not validate.
        schema["foreignKeys"] = [
            fk for fk in schema.get("foreignKeys", []) if fk["reference"]["resource"] in names
        ]
        if not schema["foreignKeys"]:
            schema.pop("foreignKeys")
        resources.append(
            {
                "name": t.name,
                "path": t.path,
                "title": t.title,
                "description": t.description,
                "profile": "tabular-data-resource",
                "format": "csv",
                "mediatype": "text/csv",
                "encoding": "utf-8",
                "dialect": {"delimiter": ",", "header": True},
                "schema": schema,
            }
        )
    slug = "".join(ch if ch.isalnum() else "-" for ch in study["name"].lower()).strip("-")
    return {
        "profile": "tabular-data-package",
        "name": f"study-{study['id']}-{slug}"[:100].rstrip("-") or f"study-{study['id']}",
        "title": study["name"],
        "description": f"{study['kind']} study (task {study['task']}), exported by the lab platform",
        "created": created,
        "resources": resources,
    }


def codebook(package: dict[str, Any]) -> str:
    """CODEBOOK.md from the package descriptor (the same schema, for people)."""
    lines = [
        f"# Codebook: {package['title']}",
        "",
        package["description"] + ".",
        "",
        __doc__.split("\n\n", 1)[1].strip(),
        "",
        "`study.json` holds the study's design (kind, task, configuration: conditions, r_div, "
        "counterbalancing design and seed, BC models, questionnaires, consent text, rating question "
        "and anchors, trials per section; its design version and whether it is archived); "
        "`manifest.json` the row "
        "count and sha256 of every file and the audit-chain head at export time.",
        "",
    ]
    for r in package["resources"]:
        lines += [f"## `{r['path']}`: {r['title']}", "", r["description"], ""]
        pk = r["schema"].get("primaryKey")
        if pk:
            lines += [f"Primary key: {', '.join(pk)}.", ""]
        for fk in r["schema"].get("foreignKeys", []):
            ref = fk["reference"]
            lines += [
                f"Foreign key: {', '.join(fk['fields'])} → `{ref['resource']}.csv` "
                f"({', '.join(ref['fields'])}).",
                "",
            ]
        lines += ["| column | type | unit | description |", "|---|---|---|---|"]
        for f in r["schema"]["fields"]:
            desc = f["description"]
            enum = (f.get("constraints") or {}).get("enum")
            if enum:
                desc += f" (one of: {', '.join(enum)})"
            lines.append(f"| `{f['name']}` | {f['type']} | {f.get('unit', '')} | {desc} |")
        lines.append("")
    return "\n".join(lines)
