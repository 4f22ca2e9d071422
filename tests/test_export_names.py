"""Issue 24, item 7: the exports of a study download under distinct names that say which study,
format, whether demographics are in and the day, in safe characters only."""

from __future__ import annotations

import re
from datetime import UTC, datetime

from sqlalchemy import select

from app.storage.models import Study
from app.web.api import export_filename

SAFE = re.compile(r"^[a-z0-9-]+\.zip$")


def _filename(response) -> str:
    disposition = response.headers["content-disposition"]
    m = re.fullmatch(r'attachment; filename="([^"]+)"', disposition)
    assert m, disposition
    return m.group(1)


def test_the_name_says_study_format_demographics_and_day():
    when = datetime(2026, 12, 22, 23, 59, tzinfo=UTC)
    assert export_filename(12, "RBF pilot", "csv", True, when) == (
        "study-12-rbf-pilot-csv-with-demographics-20261222.zip"
    )
    assert (
        export_filename(12, "RBF pilot", "csv", False, when)
        == "study-12-rbf-pilot-csv-20261222.zip"
    )
    odd = export_filename(3, 'Ünïcode / "quotes"; ../../etc (copy)', "published", False, when)
    assert SAFE.match(odd) and odd == "study-3-n-code-quotes-etc-copy-published-20261222.zip"
    long = export_filename(4, "x" * 300, "csv", False, when)
    assert SAFE.match(long) and len(long) < 80
    assert export_filename(5, "+++", "csv", False, when) == "study-5-csv-20261222.zip"


def test_the_three_downloads_of_a_study_have_three_names(imported_db, client_for):
    client = client_for(imported_db, role="admin")
    with imported_db.read() as s:
        sid, name = s.execute(
            select(Study.id, Study.name).where(Study.kind == "rbf_interpretation")
        ).one()
    day = datetime.now(UTC).strftime("%Y%m%d")
    names = {}
    for key, params in {
        "published": {"format": "published"},
        "csv": {"format": "csv"},
        "csv+demographics": {"format": "csv", "demographics": "true"},
    }.items():
        r = client.get(f"/api/studies/{sid}/export", params=params)
        assert r.status_code == 200, r.text
        names[key] = _filename(r)
        assert SAFE.match(names[key]), names[key]
    assert len(set(names.values())) == 3
    slug = "fist-bump-rbf-interpretation-published"
    assert name.lower().startswith("fist-bump rbf interpretation")
    assert names == {
        "published": f"study-{sid}-{slug}-published-{day}.zip",
        "csv": f"study-{sid}-{slug}-csv-{day}.zip",
        "csv+demographics": f"study-{sid}-{slug}-csv-with-demographics-{day}.zip",
    }
