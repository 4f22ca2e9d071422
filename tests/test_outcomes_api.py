"""A study's outcome data: the ratings and questionnaire REST endpoints (JSON pages and CSV)
and the Ratings section of the study page.

One RBF-interpretation study (two candidate RBFs: a normal and a diversion run each) is built
through the real HTTP API: two participants consent, each trial is recorded and rated, one
rating is entered by the experimenter, one participant answers a questionnaire block on the
tablet. Episodes are recorded by the controller's own ``EpisodeRecorder`` in this process
(a few steps each), so no controller process is needed.
"""

from __future__ import annotations

import csv
import io
import os
import re
import subprocess
import sys
import uuid
from dataclasses import fields

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from app.controller.recorder import EpisodeRecorder
from app.domain.questionnaires import BLOCKS
from app.services import runner
from app.services.outcomes import AnswerRow, RatingRow
from app.storage.models import TabletToken
from tests.conftest import (
    CHROMIUM,
    CHROMIUM_ARGS,
    ROOT,
    TEST_PASSWORD,
    _free_port,
    _migrated,
    login,
    stop_process,
    wait_until_serving,
)

BLOCK = "godspeed_likeability"
EXPERIMENTER = "test-experimenter"


def _record(db, sid: int) -> int:
    """Record the session's current trial as the controller would (a short episode)."""
    req = runner.recording_request(db, sid, None)
    rec = EpisodeRecorder(db, req["trial_id"], req["step_period"], flush_interval_s=0.01)
    eid = rec.start()
    for t in range(3):
        rec.add(
            {
                "t": t, "timestamp": t * req["step_period"], "observation": [0.1 * t] * 6,
                "human_hand": [0.4, 0.0, 1.0], "performer_joints": None, "command": [0.0] * 6,
                "joints": [0.0] * 6, "robot_hand": [0.3, 0.0, 0.9], "robot_ori": [1, 0, 0, 0],
                "timings": {},
            }
        )  # fmt: skip
    rec.complete({"mode": req["mode"]})
    return eid


def _walk(exp, tab, db, sid: int, values: list[int], by_experimenter: set[int]) -> dict:
    """Consent, then record and rate every trial; returns {episode_id: value}."""
    r = exp.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"})
    assert r.status_code == 200, r.text
    token = exp.post(f"/api/sessions/{sid}/tablet").json()["token"]
    given: dict[int, int] = {}
    i = 0
    while True:
        step = exp.get(f"/api/sessions/{sid}").json()["step"]
        if step["kind"] == "done":
            return {"token": token, "ratings": given}
        if step["kind"] in ("instructions", "record"):
            _record(db, sid)
            continue
        assert step["kind"] == "rating", step
        eid = step["episode_id"]
        body = {"value": values[i], "client_request_id": uuid.uuid4().hex, "episode_id": eid}
        if i in by_experimenter:
            r = exp.post(f"/api/sessions/{sid}/ratings", json=body)
        else:
            assert exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": eid}).is_success
            r = tab.post(f"/api/tablet/{token}/ratings", json=body)
        assert r.status_code == 201, r.text
        given[eid] = values[i]
        i += 1


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The study, built once for the module's tests (which only read it)."""
    from app.config import Settings
    from app.main import create_app

    d = tmp_path_factory.mktemp("outcomes")
    db = _migrated(f"sqlite:///{d / 'outcomes.db'}")
    app = create_app(Settings(env="test", database_url=db.url, data_dir=d / "var"), db)
    with TestClient(app) as exp, TestClient(app) as tab:
        login(exp, db, username=EXPERIMENTER)
        config = {"master_seed": 7, "candidate_rbfs": ["RBF-1", "RBF-2"], "questionnaires": [BLOCK]}
        r = exp.post("/api/studies", json={"name": "outcomes", "kind": "rbf_interpretation", "config": config})  # fmt: skip
        assert r.status_code == 201, r.text
        study = r.json()["id"]
        people = []
        for values, by_exp in (([1, 2, 3, 4], set()), ([5, 4, 2, 2], {0})):
            p = exp.post(f"/api/studies/{study}/participants", json={}).json()
            walked = _walk(exp, tab, db, p["session_id"], values, by_exp)
            with db.read() as s:
                token_id = s.scalar(
                    select(TabletToken.id).where(
                        TabletToken.session_id == p["session_id"], TabletToken.revoked_at.is_(None)
                    )
                )
            people.append({**p, **walked, "token_id": token_id})
        # The first participant answers the questionnaire block on the tablet.
        sid, token = people[0]["session_id"], people[0]["token"]
        assert exp.post(f"/api/sessions/{sid}/open-questionnaire").status_code == 200
        for i, it in enumerate(BLOCKS[BLOCK].items):
            body = {"item": it.id, "value": 1 + i, "client_request_id": f"qa-{i:08d}"}
            assert tab.post(f"/api/tablet/{token}/answers", json=body).status_code == 201
        # An empty study: nothing rated yet.
        empty = exp.post("/api/studies", json={"name": "empty", "kind": "evaluation", "config": {}})
        conditions = {
            eid: exp.get(f"/api/episodes/{eid}").json()["condition"]
            for p in people
            for eid in p["ratings"]
        }
    yield {
        "db": db,
        "app": app,
        "study": study,
        "empty": empty.json()["id"],
        "people": people,
        "conditions": conditions,
        "dir": d,
    }
    db.dispose()


@pytest.fixture
def exp(built):
    with TestClient(built["app"]) as c:
        login(c, built["db"], username=EXPERIMENTER)
        yield c


def _all(exp, url: str, **params) -> list[dict]:
    r = exp.get(url, params={**params, "page_size": 500})
    assert r.status_code == 200, r.text
    return r.json()["items"]


def test_ratings_pages_and_totals(built, exp):
    url = f"/api/studies/{built['study']}/ratings"
    everything = _all(exp, url)
    assert len(everything) == 8
    pages = [exp.get(url, params={"page": p, "page_size": 3}).json() for p in (1, 2, 3, 4)]
    assert [p["total"] for p in pages] == [8] * 4
    assert [len(p["items"]) for p in pages] == [3, 3, 2, 0]
    assert [p["page"] for p in pages] == [1, 2, 3, 4] and pages[0]["page_size"] == 3
    assert [x for p in pages for x in p["items"]] == everything
    assert set(everything[0]) == {f.name for f in fields(RatingRow)}
    by_episode = {x["episode_id"]: x["value"] for x in everything}
    assert by_episode == {**built["people"][0]["ratings"], **built["people"][1]["ratings"]}


def test_ratings_filters(built, exp):
    url = f"/api/studies/{built['study']}/ratings"
    p1, p2 = built["people"]
    mine = _all(exp, url, participant=p1["code"])
    assert len(mine) == 4 and {x["participant"] for x in mine} == {p1["code"]}
    assert _all(exp, url, participant="P-NOBODY") == []
    div = _all(exp, url, condition="diversion")
    assert len(div) == 4 and all(re.fullmatch(r"diversion:RBF-[12]", x["condition"]) for x in div)
    one = _all(exp, url, condition="diversion:RBF-2")
    assert len(one) == 2 and {x["condition"] for x in one} == {"diversion:RBF-2"}
    assert _all(exp, url, condition="diversion:RBF-2", participant=p2["code"]) == [
        x for x in one if x["participant"] == p2["code"]
    ]
    assert len(_all(exp, url, item="performance")) == 8
    assert _all(exp, url, item="likeability") == []
    r = exp.get(url, params={"condition": "normal", "page_size": 1})
    assert r.json()["total"] == 4 and len(r.json()["items"]) == 1


def test_rating_sources(built, exp):
    rows = _all(exp, f"/api/studies/{built['study']}/ratings")
    p1, p2 = built["people"]
    by_hand = [x for x in rows if x["source"] == "experimenter"]
    assert len(by_hand) == 1 and by_hand[0]["participant"] == p2["code"]
    assert by_hand[0]["source_ref"] == EXPERIMENTER
    for x in rows:
        if x is not by_hand[0]:
            p = p1 if x["participant"] == p1["code"] else p2
            assert x["source"] == "tablet" and x["source_ref"] == f"tablet_token:{p['token_id']}"


def test_questionnaire_rows_and_filters(built, exp):
    url = f"/api/studies/{built['study']}/questionnaires"
    p1, p2 = built["people"]
    rows = _all(exp, url)
    assert len(rows) == 5 and set(rows[0]) == {f.name for f in fields(AnswerRow)}
    assert [x["value"] for x in rows] == [1, 2, 3, 4, 5]
    assert rows[0]["item_left"] == "Dislike" and rows[0]["block"] == BLOCK
    assert {x["participant"] for x in rows} == {p1["code"]}
    assert all(x["source"] == "tablet" for x in rows)
    assert _all(exp, url, participant=p2["code"]) == []
    assert len(_all(exp, url, item=BLOCK)) == 5
    assert [x["item"] for x in _all(exp, url, item=f"{BLOCK}.3")] == [f"{BLOCK}.3"]
    page = exp.get(url, params={"page": 2, "page_size": 2}).json()
    assert page["total"] == 5 and [x["value"] for x in page["items"]] == [3, 4]


def _csv(r) -> list[dict]:
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "text/csv; charset=utf-8"
    return list(csv.DictReader(io.StringIO(r.text)))


def _as_csv(row: dict) -> dict:
    return {
        k: "" if v is None else str(int(v)) if isinstance(v, bool) else str(v)
        for k, v in row.items()
    }


@pytest.mark.parametrize(
    ("kind", "params"),
    [
        ("ratings", {}),
        ("ratings", {"condition": "diversion"}),
        ("questionnaires", {}),
        ("questionnaires", {"item": f"{BLOCK}.2"}),
    ],
)
def test_csv_has_the_same_rows_as_the_json(built, exp, kind, params):
    url = f"/api/studies/{built['study']}/{kind}"
    rows = _all(exp, url, **params)
    # All pages at once: page_size does not cut the CSV.
    by_header = _csv(
        exp.get(url, params={**params, "page_size": 1}, headers={"Accept": "text/csv"})
    )
    by_format = _csv(exp.get(url, params={**params, "format": "csv"}))
    assert by_header == by_format == [_as_csv(x) for x in rows]
    cls = RatingRow if kind == "ratings" else AnswerRow
    header = exp.get(url, params={"format": "csv"}).text.splitlines()[0]
    assert header.split(",") == [f.name for f in fields(cls)]
    # A browser's Accept header (no text/csv) still gets JSON.
    html_accept = "text/html,application/xhtml+xml,application/xml;q=0.9,*/*;q=0.8"
    assert exp.get(url, headers={"Accept": html_accept}).json()["total"] == len(_all(exp, url))


def test_csv_cells(built, exp):
    r = exp.get(f"/api/studies/{built['study']}/ratings", params={"format": "csv"})
    assert 'filename="study-' in r.headers["content-disposition"]
    rows = _csv(r)
    assert {x["episode_excluded"] for x in rows} == {"0"}
    assert {x["block"] for x in rows} <= {"1", "2", ""}
    assert all(x["submitted_at"] for x in rows)


def test_csv_neutralises_formula_cells(built, exp):
    """A text cell a spreadsheet would run as a formula is defused."""
    from app.storage.models import Rating

    db = built["db"]
    with db.write() as s:
        r = s.scalars(select(Rating).where(Rating.source == "experimenter")).one()
        old = r.source_ref
        r.source_ref = "=HYPERLINK(1)"
    try:
        rows = _csv(exp.get(f"/api/studies/{built['study']}/ratings", params={"format": "csv"}))
        assert [x["source_ref"] for x in rows if x["source"] == "experimenter"] == [
            "'=HYPERLINK(1)"
        ]
    finally:
        with db.write() as s:
            s.scalars(select(Rating).where(Rating.source == "experimenter")).one().source_ref = old


@pytest.mark.parametrize("kind", ["ratings", "questionnaires"])
def test_errors(built, exp, kind):
    r = exp.get(f"/api/studies/999999/{kind}")
    assert r.status_code == 404 and r.json() == {"detail": "study 999999 not found"}
    assert exp.get(f"/api/studies/999999/{kind}", params={"format": "csv"}).status_code == 404
    limit = built["app"].state.settings.page_size_max
    r = exp.get(f"/api/studies/{built['study']}/{kind}", params={"page_size": limit + 1})
    assert r.status_code == 422
    assert r.json()["detail"] == f"page_size: at most {limit}, got {limit + 1}"
    assert exp.get(f"/api/studies/{built['study']}/{kind}", params={"page": 0}).status_code == 422
    empty = exp.get(f"/api/studies/{built['empty']}/{kind}").json()
    assert empty == {"items": [], "total": 0, "page": 1, "page_size": 50}
    with TestClient(built["app"]) as anonymous:
        r = anonymous.get(f"/api/studies/{built['study']}/{kind}", follow_redirects=False)
        assert r.status_code in (303, 401)


def test_routes_are_documented(built, exp):
    paths = exp.get("/openapi.json").json()["paths"]
    for kind in ("ratings", "questionnaires"):
        op = paths[f"/api/studies/{{study_id}}/{kind}"]["get"]
        assert {"200", "404", "422"} <= set(op["responses"])
        assert "text/csv" in op["responses"]["200"]["content"]
        assert "application/json" in op["responses"]["200"]["content"]
        assert op["responses"]["404"]["content"]["application/json"]["schema"] == {
            "$ref": "#/components/schemas/ErrorOut"
        }
        assert {"participant", "item", "page", "page_size", "format"} <= {
            p["name"] for p in op["parameters"]
        }
    assert "condition" in {
        p["name"] for p in paths["/api/studies/{study_id}/ratings"]["get"]["parameters"]
    }


def _cell_means(built) -> dict[tuple[str, str], float]:
    """participant × condition mean, from the values the test itself submitted."""
    cells: dict[tuple[str, str], list[int]] = {}
    for p in built["people"]:
        for eid, v in p["ratings"].items():
            cells.setdefault((p["code"], built["conditions"][eid]), []).append(v)
    return {k: sum(v) / len(v) for k, v in cells.items()}


def test_study_page_ratings_table(built, exp):
    html = exp.get(f"/studies/{built['study']}").text
    assert '<h2 id="ratings">Ratings</h2>' in html and "No ratings yet" not in html
    table = re.search(r'<table class="grid" id="ratings-table">(.*?)</table>', html, re.S).group(1)
    head = re.findall(r'<th class="num">([^<]+)</th>', table.split("</thead>")[0])
    assert sorted(head) == sorted(set(built["conditions"].values()))
    body = table.split("<tbody>")[1].split("</tbody>")[0]
    rows = {
        m.group(1): re.findall(r'<td class="num"[^>]*>([^<]+)</td>', m.group(2))
        for m in re.finditer(r"<tr><td>([^<]+)</td>(.*?)</tr>", body, re.S)
    }
    means = _cell_means(built)
    assert set(rows) == {p["code"] for p in built["people"]}
    for (code, condition), mean in means.items():
        assert rows[code][head.index(condition)] == f"{mean:.3g}"
    foot = table.split("<tfoot>")[1]
    col_means = re.search(r'<tr class="mean">(.*?)</tr>', foot, re.S).group(1)
    col_n = re.search(r'<tr class="n">(.*?)</tr>', foot, re.S).group(1)
    for i, condition in enumerate(head):
        vals = [m for (_, c), m in means.items() if c == condition]
        assert re.findall(r">([^<]+)</td>", col_means)[i] == f"{sum(vals) / len(vals):.3g}"
        assert re.findall(r">([^<]+)</td>", col_n)[i] == str(len(vals))
    charts = re.search(r'<div class="charts" id="ratings-charts">(.*?)</div>', html, re.S).group(1)
    assert charts.count("<svg") == len(head) and charts.count('class="dot"') == len(means)
    # The questionnaire block: the first participant's mean over five answers 1..5.
    q = re.search(r'<table class="grid" id="questionnaire-table">(.*?)</table>', html, re.S)
    assert q and f'<td>{built["people"][0]["code"]}</td><td class="num">3 (5)</td>' in q.group(1)
    assert f'href="/api/studies/{built["study"]}/ratings?format=csv"' in html
    assert f'href="/api/studies/{built["study"]}/questionnaires?format=csv"' in html
    # The CSV links work as plain links.
    assert exp.get(f"/api/studies/{built['study']}/ratings?format=csv").status_code == 200


def test_study_page_without_ratings(built, exp):
    html = exp.get(f"/studies/{built['empty']}").text
    assert '<h2 id="ratings">Ratings</h2>' in html and "No ratings yet" in html
    assert 'id="ratings-table"' not in html and 'id="questionnaire-table"' not in html


def test_published_studies_have_no_ratings(imported_db, client_for):
    """The published data set has no Likert scores: every imported study says so."""
    exp = client_for(imported_db)
    for study in exp.get("/api/studies").json():
        assert exp.get(f"/api/studies/{study['id']}/ratings").json()["total"] == 0
        html = exp.get(f"/studies/{study['id']}").text
        assert '<h2 id="ratings">Ratings</h2>' in html and "No ratings yet" in html


# -- the page in Chromium ---------------------------------------------------------------------


@pytest.mark.browser
@pytest.mark.slow
def test_ratings_section_in_the_browser(built):
    sync_api = pytest.importorskip("playwright.sync_api")
    if not CHROMIUM.exists():
        pytest.skip(f"Chromium not installed at {CHROMIUM} (set APP_TEST_CHROMIUM)")
    from app.web.auth import create_user

    db, d = built["db"], built["dir"]
    from tests.harness.members import add_member

    create_user(db, "ratings-browser", TEST_PASSWORD, "experimenter", actor="test")
    add_member(db, built["study"], "ratings-browser", "viewer")
    port = _free_port()
    env = {
        **os.environ,
        "APP_DATABASE_URL": db.url,
        "APP_ENV": "test",
        "APP_DATA_DIR": str(d / "var"),
    }
    from tests.harness import logs as test_logs

    log = test_logs.log_file("server")
    with log.open("w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "app", "serve", "--port", str(port)],
            cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    base = f"http://127.0.0.1:{port}"
    try:
        wait_until_serving(proc, base + "/login", log.read_text)
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(
                executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
            )
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on(
                "console",
                lambda m: errors.append(m.text)
                if m.type == "error" and not m.text.startswith("Failed to load resource")
                else None,
            )  # fmt: skip
            # The browser asks for a favicon by itself; the app has none.
            page.on(
                "response",
                lambda r: errors.append(f"{r.url}: {r.status}")
                if r.status >= 400 and not r.url.endswith("/favicon.ico")
                else None,
            )  # fmt: skip
            page.goto(f"{base}/studies/{built['study']}#ratings")
            page.get_by_label("Username").fill("ratings-browser")
            page.get_by_label("Password").fill(TEST_PASSWORD)
            page.get_by_role("button", name="Log in").click()
            sync_api.expect(page).to_have_url(re.compile(rf"/studies/{built['study']}"))
            page.goto(f"{base}/studies/{built['study']}#ratings")
            heading = page.locator("h2#ratings")
            sync_api.expect(heading).to_have_text("Ratings")
            table = page.locator("#ratings-table")
            sync_api.expect(table).to_be_visible()
            sync_api.expect(table.locator("tbody tr")).to_have_count(2)
            chart = page.locator("#ratings-charts svg").first
            sync_api.expect(chart).to_be_visible()
            box = chart.bounding_box()
            assert box and box["width"] > 100 and box["height"] > 40
            assert page.locator("#ratings-charts svg circle.dot").count() == 8
            heading.scroll_into_view_if_needed()
            page.screenshot(path="/tmp/ratings_tab.png", full_page=True)
            # The download link is a plain link that gives the CSV.
            href = page.locator("#ratings-csv").get_attribute("href")
            r = page.request.get(base + href)
            assert r.ok and r.headers["content-type"].startswith("text/csv")
            assert r.text().splitlines()[0].startswith("rating_id,participant,")
            assert errors == []
            browser.close()
    finally:
        stop_process(proc)
