"""Results pages (HTML) and their JSON twins under /api/studies/{id}/results."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import HTMLResponse
from markupsafe import Markup

from app.domain.design import design_view
from app.services import access
from app.services.analyses import POLICIES, AnalysisSettings, study_results
from app.storage.db import Database
from app.storage.models import Study
from app.web.deps import DbDep, UserDep
from app.web.errors import INVALID, NOT_FOUND
from app.web.pages import templates
from app.web.schemas import AnalysisQuery, StudyResults
from app.web.svg import bar_chart, condition_bars, condition_colour

router = APIRouter()


def analysis_settings(query: Annotated[AnalysisQuery, Query()]) -> AnalysisSettings:
    """The settings a results request chose: the query's fields are AnalysisSettings' own."""
    settings = AnalysisSettings(**query.model_dump())
    if settings.selection == "fixed" and settings.n_rep is None:
        raise HTTPException(422, "n_rep: required when selection is 'fixed'")
    if settings.selection == "largest_gap" and settings.n_rep is not None:
        # largest_gap chooses the count itself; accepting n_rep here made the analysis raise (500).
        raise HTTPException(422, "n_rep: only with selection 'fixed' (largest_gap chooses it)")
    return settings


SettingsDep = Annotated[AnalysisSettings, Depends(analysis_settings)]


def _results(db: Database, study_id: int, settings: AnalysisSettings) -> dict[str, Any]:
    try:
        return study_results(db, study_id, settings)
    except LookupError as e:
        raise HTTPException(404, str(e)) from None


@router.get(
    "/api/studies/{study_id}/results",
    tags=["api"],
    response_model=StudyResults,
    responses={**NOT_FOUND, **INVALID},
)
def results_json(study_id: int, db: DbDep, user: UserDep, settings: SettingsDep) -> dict[str, Any]:
    access.require(db, user, study_id, "viewer")
    return _results(db, study_id, settings)


# The fewest pairs for which a paired test is shown. The exact two-sided Wilcoxon signed-rank
# test's smallest p is 2 / 2**n (every difference with the same sign): 0.0625 at n = 5, 0.031 at
# n = 6, so below 6 pairs it cannot reach p < .05 whatever the data. The t-test can, but only by
# leaning wholly on the normality of differences too few to check (Shapiro–Wilk needs n >= 3
# and has almost no power below 6), so both tests, and the effect size and power built on them,
# share the one minimum: a "p = 1" at n = 1 is not a finding.
MIN_PAIRS = 6


def paired_gate(n: int | None) -> str | None:
    """Why a paired test is not shown (None: it is)."""
    if n is not None and n >= MIN_PAIRS:
        return None
    return f"not computed: n = {n or 0}, needs at least {MIN_PAIRS} pairs"


templates.env.globals["paired_gate"] = paired_gate
templates.env.globals["MIN_PAIRS"] = MIN_PAIRS

NO_RATINGS = "No ratings yet"


def charts_for(r: dict[str, Any]) -> list[Markup]:
    kind = r["kind"]
    out: list[str] = []
    if kind == "hbf_collection":
        rep = set(r["representative"])
        out.append(
            bar_chart(
                [(h, r["laplacian_scores"].get(h)) for h in r["laplacian_scores"]],
                "Laplacian Score (lower = better; red = kept)",
                "score",
                highlight=rep,
                empty="no demonstration could be scored",
            )
        )
    elif kind == "rbf_interpretation":
        groups = []
        for rid, v in r["rbfs"].items():
            d = v["likert"]["descriptives"]
            groups.append(
                (rid, [("normal", d["normal"]["mean"]), ("diversion", d["diversion"]["mean"])])
            )
        out.append(
            condition_bars(
                groups, "Likert mean: normal vs diversion", "score", width=720, empty=NO_RATINGS
            )
        )
        out.append(
            bar_chart(
                [(rid, v["median_change"]) for rid, v in r["manipulation_check"].items()],
                "Manipulation check: median change (diversion − normal)",
                "own unit",
                colours=[condition_colour("diversion")] * len(r["manipulation_check"]),
                empty="no normal and diversion runs to compare",
            )
        )
    else:
        out.append(
            condition_bars(
                [("", [(p, r["likert"][p]["mean"]) for p in POLICIES])],
                "Likert mean by policy",
                "score",
                empty=NO_RATINGS,
            )
        )
        for rid, v in r["rbf"].items():
            out.append(
                condition_bars(
                    [("", [(p, v[p]["mean"]) for p in POLICIES])],
                    f"{rid} {v['name']} by policy",
                    v["unit"],
                    width=360,
                    height=200,
                    empty="no episode of any policy has this value",
                )
            )
    return [Markup(c) for c in out]


@router.get("/studies/{study_id}/results", response_class=HTMLResponse, include_in_schema=False)
def results_page(
    request: Request, study_id: int, db: DbDep, user: UserDep, settings: SettingsDep
) -> HTMLResponse:
    access.require(db, user, study_id, "viewer")
    r = _results(db, study_id, settings)
    with db.read() as s:
        st = s.get(Study, study_id)
        design = design_view(st.kind, st.config) if st is not None else None
    return templates.TemplateResponse(
        request,
        "results.html",
        {
            "r": r,
            "charts": charts_for(r),
            "policies": POLICIES,
            "query": request.url.query,
            "design": design,
        },
    )
