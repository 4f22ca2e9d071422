"""Server-rendered pages (Jinja). Everything they need is vendored under static/."""

from __future__ import annotations

from typing import Any
from urllib.parse import urlencode

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import HTMLResponse
from fastapi.templating import Jinja2Templates
from markupsafe import Markup

from app.config import ROOT
from app.domain.design import design_view
from app.domain.tasks import get_task
from app.domain.timing import DESCRIPTIONS as TIMING_DESCRIPTIONS
from app.domain.timing import timing_summary
from app.services import access
from app.services.analyses import episode_segmentation
from app.services.outcomes import outcomes_summary
from app.storage import repo
from app.storage.models import Study
from app.web.deps import DbDep, ReadSessionDep, UserDep
from app.web.svg import condition_colour, line_chart, strip_chart

templates = Jinja2Templates(directory=str(ROOT / "templates"))


def fmt_num(v: object, digits: int = 3) -> str:
    """Numbers for tables: 3 significant digits, p-values readable, undefined as n/a."""
    if v is None:
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != 0 and abs(v) < 10**-(digits):
            return f"{v:.{digits - 1}e}"
        return f"{v:.{digits}g}"
    return str(v)


templates.env.filters["num"] = fmt_num


def study_label(name: object, study_id: int) -> str:
    """A study's name for a link; one of spaces (made before names were checked) would be an
    empty, unclickable link."""
    text = str(name or "").strip()
    return text or f"(unnamed study #{study_id})"


templates.env.filters["study_label"] = study_label
router = APIRouter(include_in_schema=False)


PHASE_COLOURS = {"reach": "#1f77b4", "hold": "#2ca02c", "withdraw": "#ff7f0e", "away": "#d62728"}


def _with_charts(summary: dict[str, Any]) -> dict[str, Any]:
    for col in summary["columns"]:
        col["chart"] = Markup(
            strip_chart(
                col["label"],
                col["values"],
                *col["scale"],
                colour=condition_colour(col["condition"]),
            )
        )
    return summary


@router.get("/", response_class=HTMLResponse)
def index(request: Request, s: ReadSessionDep, user: UserDep) -> HTMLResponse:
    studies = access.only_visible(s, user, repo.study_counts(s))
    return templates.TemplateResponse(request, "index.html", {"studies": studies})


EPISODES_PAGE_SIZE = 60
# The study page's episode filters: GET parameters, kept in the paging links.
EPISODE_FILTERS = ("condition", "participant", "state", "flag")
EPISODE_STATES = {
    "included": "included only",
    "excluded": "excluded only",
    "incomplete": "incomplete only",
}


def bounded_page(raw: str | None, pages: int) -> tuple[int, str | None]:
    """The page to show for ``?page=raw`` among ``pages``, and a sentence when that is not
    the page asked for (past the end, below 1, not a number)."""
    if raw is None or raw.strip() == "":
        return 1, None
    try:
        n = int(raw)
    except ValueError:
        return 1, f"“{raw[:40]}” is not a page number: showing page 1."
    if n < 1:
        return 1, f"There is no page {n}: pages start at 1. Showing page 1."
    if n > pages:
        return (
            pages,
            f"There is no page {n}: there {'is' if pages == 1 else 'are'} {pages}. Showing the last page.",
        )
    return n, None


def filter_episodes(
    episodes: list[repo.EpisodeInfo], filters: dict[str, str]
) -> list[repo.EpisodeInfo]:
    """The episodes the study page's filters keep (an empty filter keeps everything)."""
    cond, code = filters.get("condition", ""), filters.get("participant", "")
    state, flag = filters.get("state", ""), filters.get("flag", "")
    out = []
    for e in episodes:
        if cond and e.condition != cond:
            continue
        if code and e.participant_code != code:
            continue
        if state == "included" and (e.excluded or e.incomplete or e.participant_excluded):
            continue
        if state == "excluded" and not (e.excluded or e.participant_excluded):
            continue
        if state == "incomplete" and not e.incomplete:
            continue
        if flag and flag not in (e.flags or []):
            continue
        out.append(e)
    return out


@router.get("/studies/{study_id}", response_class=HTMLResponse)
def study_page(
    request: Request, study_id: int, s: ReadSessionDep, db: DbDep, user: UserDep, page: str = ""
) -> HTMLResponse:
    access.require(s, user, study_id, "viewer")
    st = s.get(Study, study_id)
    if st is None:
        raise HTTPException(404, f"study {study_id} not found")
    # Filtered here, not in SQL: a study holds hundreds of episodes (light rows, no steps),
    # and the choices offered come from the same list.
    every, _ = repo.list_episodes(s, study_id)
    filters = {k: request.query_params.get(k, "").strip() for k in EPISODE_FILTERS}
    choices = {
        "condition": sorted({e.condition for e in every}),
        "participant": sorted({e.participant_code for e in every}),
        "flag": sorted({f for e in every for f in (e.flags or [])}),
    }
    notes = []
    if filters["state"] and filters["state"] not in EPISODE_STATES:
        notes.append(f"“{filters['state'][:40]}” is not an episode state: the filter is ignored.")
        filters["state"] = ""
    kept = filter_episodes(every, filters)
    size = EPISODES_PAGE_SIZE
    pages = max(1, -(-len(kept) // size))
    n, why = bounded_page(page, pages)
    if why:
        notes.append(why)
    overview = None
    if st.source is None:
        from app.services.runner import study_overview

        overview = study_overview(db, study_id)
    active = {k: v for k, v in filters.items() if v}
    return templates.TemplateResponse(
        request,
        "study.html",
        {
            "study": st,
            "episodes": kept[(n - 1) * size : n * size],
            "total": len(every),
            "shown": len(kept),
            "page": n,
            "pages": pages,
            "page_notes": notes,
            "filters": filters,
            "filter_query": urlencode(active),
            "choices": choices,
            "states": EPISODE_STATES,
            "overview": overview,
            "design": design_view(st.kind, st.config),
            "outcomes": _with_charts(outcomes_summary(s, study_id)),
            "csrf": request.state.user.csrf,
        },
    )


@router.get("/episodes/{episode_id}", response_class=HTMLResponse)
def episode_page(
    request: Request, episode_id: int, s: ReadSessionDep, user: UserDep
) -> HTMLResponse:
    access.require_episode(s, user, episode_id, "viewer")
    info = repo.get_episode_info(s, episode_id)
    if info is None:
        raise HTTPException(404, f"episode {episode_id} not found")
    a = repo.episode_arrays(s, episode_id)
    steps = a["t"]
    t = [] if steps is None else [float(x) * info.step_period for x in steps]
    charts = []
    study = s.get(Study, info.study_id)
    seg = episode_segmentation(a, study.task if study else "fistbump")
    for hand, h in seg["hands"].items():
        bands = [
            (b["start"] * info.step_period, b["end"] * info.step_period, b["phase"],
             PHASE_COLOURS[b["phase"]])
            for b in h["phases"]
        ]  # fmt: skip
        charts.append(
            line_chart(
                [(f"{hand} hand: distance from rest", h["distance_from_rest"])],
                t,
                f"{hand.capitalize()} hand phases ({h['status']})",
                "time (s, nominal)",
                "m",
                bands=bands,
            )
        )
    hh, rh = a["human_hand"], a["robot_hand"]
    if hh is not None or rh is not None:
        series = []
        if hh is not None:
            series.append(("human hand Z", hh[:, 2].tolist()))
        if rh is not None:
            series.append(("robot hand z", rh[:, 2].tolist()))
        charts.append(line_chart(series, t, "Hand heights", "time (s, nominal)", "m"))
    if hh is not None:
        charts.append(
            line_chart(
                [("X (toward robot: lower)", hh[:, 0].tolist()), ("Y", hh[:, 1].tolist())],
                t,
                "Human hand, robot base frame",
                "time (s, nominal)",
                "m",
            )
        )
    if rh is not None:
        d = rh - rh[0]
        charts.append(
            line_chart(
                [("dx", d[:, 0].tolist()), ("dy", d[:, 1].tolist()), ("dz", d[:, 2].tolist())],
                t,
                "Robot hand displacement from t=0 (session world frame)",
                "time (s, nominal)",
                "m",
            )
        )
    j = a["joints"]
    if j is not None:
        names = get_task(study.task if study else "fistbump").joint_names
        charts.append(
            line_chart(
                [(n, j[:, i].tolist()) for i, n in enumerate(names[: j.shape[1]])],
                t,
                "Robot joints",
                "time (s, nominal)",
                "rad",
                height=300,
            )
        )
    from app.services.episode_status import episode_status

    timings = repo.load_step_timings(s, [episode_id])[episode_id]
    timing_chart = None
    if any(timings):
        series = [
            (key, [None if not row else row.get(key) for row in timings])
            for key in ("total", "pose", "late", "frame_to_command", "age")
        ]
        timing_chart = Markup(
            line_chart(
                [(k, v) for k, v in series if any(x is not None for x in v)],
                [float(i) for i in range(len(timings))],
                "Control loop per step",
                "step",
                "ms",
            )
        )
    return templates.TemplateResponse(
        request,
        "episode.html",
        {
            "e": info,
            "charts": [Markup(c) for c in charts],
            "seg": seg,
            "status": episode_status(s, episode_id, info.session_id),
            "timing": timing_summary(timings),
            "timing_steps": sum(1 for row in timings if row),
            "timing_chart": timing_chart,
            "timing_desc": TIMING_DESCRIPTIONS,
        },
    )
