"""The reproduction's report.html: the results pages' own templates and charts, as one file."""

from __future__ import annotations

from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from app.config import ROOT
from app.services.reproduce import code_version


def write_report(
    out_dir: Path,
    data_dir: Path,
    summary_lines: Sequence[str],
    hbf: dict[str, Any],
    rbf: dict[str, Any],
    ev: dict[str, Any],
    ev_clean: dict[str, Any],
    flags: Sequence[str],
    bc: dict[str, Any] | None,
    kinematics: dict[str, Any],
    screening: dict[str, Any] | None = None,
    refinement: dict[str, dict[str, Any] | None] | None = None,
) -> None:
    from app.domain.tasks.fistbump import FISTBUMP
    from app.web.pages import templates
    from app.web.results import charts_for

    tpl = templates.env.get_template("report.html")
    html = tpl.render(
        css=(ROOT / "static" / "style.css").read_text(),
        data_dir=str(data_dir),
        summary=[line for line in summary_lines if not line.startswith("warning")],
        generated=datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        version=code_version(),
        sections=[
            ("hbf", hbf, charts_for(hbf)),
            ("rbf", rbf, charts_for(rbf)),
            ("eval", ev, charts_for(ev)),
        ],
        policies=("wizard_of_oz", "natural_bc", "guided_bc"),
        sensitivity={"flags": list(flags), "rbf": ev_clean["rbf"], "all": ev["rbf"]},
        bc=bc,
        screening=screening,
        refinement={k: v for k, v in (refinement or {}).items() if v},
        kinematics=kinematics,
        step_period=FISTBUMP.step_period,
        query="",
    )
    (out_dir / "report.html").write_text(html)
