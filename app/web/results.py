"""Results pages (HTML) and their JSON twins under /api/studies/{id}/results."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import HTMLResponse
from markupsafe import Markup

from app.services.analyses import POLICIES, AnalysisSettings, study_results
from app.web.deps import get_db
from app.web.errors import ErrorOut
from app.web.pages import templates
from app.web.svg import bar_chart

router = APIRouter()


def analysis_settings(
    k: int = Query(5, ge=1, le=100, description="Laplacian Score: neighbours in the kNN graph"),
    t: float | None = Query(
        None, gt=0, description="heat-kernel width; default: mean squared edge distance"
    ),
    scaling: Literal["zscore", "minmax", "none"] = Query("zscore"),
    hbf_missing: Literal["drop_rows", "impute_median"] = Query("drop_rows"),
    selection: Literal["fixed", "largest_gap"] = Query("largest_gap"),
    n_rep: int | None = Query(None, ge=1, le=50),
    guided_mapping: Literal["pool", "by_label"] = Query("pool"),
    censored: Literal["undefined", "bound"] = Query("bound"),
    zero_method: Literal["wilcox", "pratt", "zsplit"] = Query("zsplit"),
    exclude_flags: list[str] = Query([], description="leave out episodes with these flags"),
) -> AnalysisSettings:
    if selection == "fixed" and n_rep is None:
        raise HTTPException(422, "n_rep: required when selection is 'fixed'")
    if selection == "largest_gap" and n_rep is not None:
        # largest_gap chooses the count itself; accepting n_rep here made the analysis raise (500).
        raise HTTPException(422, "n_rep: only with selection 'fixed' (largest_gap chooses it)")
    return AnalysisSettings(
        k=k,
        t=t,
        scaling=scaling,
        hbf_missing=hbf_missing,
        selection=selection,
        n_rep=n_rep,
        guided_mapping=guided_mapping,
        censored=censored,
        zero_method=zero_method,
        exclude_flags=tuple(exclude_flags),
    )


def _results(request: Request, study_id: int, settings: AnalysisSettings) -> dict:
    try:
        return study_results(get_db(request), study_id, settings)
    except LookupError as e:
        raise HTTPException(404, str(e)) from None


@router.get(
    "/api/studies/{study_id}/results",
    tags=["api"],
    responses={404: {"model": ErrorOut}, 422: {"model": ErrorOut}},
)
def results_json(
    request: Request, study_id: int, settings: AnalysisSettings = Depends(analysis_settings)
) -> dict:
    return _results(request, study_id, settings)


def charts_for(r: dict) -> list[Markup]:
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
            )
        )
    elif kind == "rbf_interpretation":
        bars = []
        for rid, v in r["rbfs"].items():
            d = v["likert"]["descriptives"]
            bars += [(f"{rid} N", d["normal"]["mean"]), (f"{rid} D", d["diversion"]["mean"])]
        out.append(bar_chart(bars, "Likert mean: normal (N) vs diversion (D)", "score", width=720))
        out.append(
            bar_chart(
                [(rid, v["median_change"]) for rid, v in r["manipulation_check"].items()],
                "Manipulation check: median change (diversion − normal)",
                "own unit",
            )
        )
    else:
        out.append(
            bar_chart(
                [(p, r["likert"][p]["mean"]) for p in POLICIES], "Likert mean by policy", "score"
            )
        )
        for rid, v in r["rbf"].items():
            out.append(
                bar_chart(
                    [(p, v[p]["mean"]) for p in POLICIES],
                    f"{rid} {v['name']} by policy",
                    v["unit"],
                    width=360,
                    height=200,
                )
            )
    return [Markup(c) for c in out]


@router.get("/studies/{study_id}/results", response_class=HTMLResponse, include_in_schema=False)
def results_page(
    request: Request, study_id: int, settings: AnalysisSettings = Depends(analysis_settings)
) -> HTMLResponse:
    r = _results(request, study_id, settings)
    return templates.TemplateResponse(
        request,
        "results.html",
        {"r": r, "charts": charts_for(r), "policies": POLICIES, "query": request.url.query},
    )
