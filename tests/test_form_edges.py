"""Issue 24, item 7 (the edges of the study form): r_div is held to the range in which the
diversions realise it, with the reason in the form's help and in the error; a form names every
error at once, each in words beside its field; a study stored before the range still loads.

TestClient against a real SQLite file for the HTTP answers, and one Chromium walk of the
new-study form against a real server.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select

from app.domain.study import R_DIV_MAX, R_DIV_MIN, StudyConfig
from app.storage.models import Study
from tests.conftest import TEST_PASSWORD

# Pydantic's own phrases and error types, which a person reading the form must never see.
RAW = ("Input should", "Value error", "String should", "List should", "greater_than",
       "less_than", "string_too_short", "validation error", "[type=")  # fmt: skip


def _form(**over: Any) -> dict[str, Any]:
    """A valid new-study form for an RBF interpretation study, with ``over`` changed."""
    data: dict[str, Any] = {
        "name": "Edge study", "kind": "rbf_interpretation", "r_div": "0.4",
        "order_design": "williams", "master_seed": "3", "natural_trials": "1",
        "evaluation_trials": "1", "natural_model": "", "guided_model": "", "consent_text": "",
        "rating_question": "How natural did it feel?",
        **{f"rating_anchor_{i}": a for i, a in enumerate(["a", "b", "c", "d", "e"], start=1)},
    }  # fmt: skip
    data.update(over)
    return data


def _error_beside(html: str, field: str, form: str | None = None) -> str:
    """The error text of ``field``, asserted to sit inside the label that holds its input (in
    the form of id ``form``, when given)."""
    if form is not None:
        html = html[html.index(f'id="{form}"') :]
    label = re.search(
        rf'<label[^>]*>(?:(?!</label>).)*?name="{field}"(?:(?!</label>).)*?</label>', html, re.S
    )
    assert label, f"no label holds the {field} field"
    err = re.search(rf'<span class="field-error" id="error-{field}"[^>]*>([^<]+)</span>',
                    label.group(0))  # fmt: skip
    assert err, f"no error beside {field} in {label.group(0)[:400]}"
    return err.group(1)


def _no_raw_phrases(text: str) -> None:
    for phrase in RAW:
        assert phrase not in text, phrase


# -- r_div's range ----------------------------------------------------------------------------


def test_the_range_is_the_one_the_model_states():
    assert (R_DIV_MIN, R_DIV_MAX) == (0.2, 0.8)
    assert StudyConfig().r_div == 0.5  # the published design, inside the range
    for ok in (R_DIV_MIN, 0.5, R_DIV_MAX):
        assert StudyConfig(r_div=ok).r_div == ok
    schema = StudyConfig.model_json_schema()["properties"]["r_div"]
    assert (schema["minimum"], schema["maximum"]) == (R_DIV_MIN, R_DIV_MAX)
    assert "divergence" not in schema["description"]


@pytest.mark.parametrize("value", [5, 1.0, 0.9, 0.1, 0.19])
def test_the_api_refuses_an_implausible_r_div_in_words(db, client_for, value):
    client = client_for(db)
    r = client.post(
        "/api/studies",
        json={"name": f"r {value}", "kind": "rbf_interpretation", "config": {"r_div": value}},
    )
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert detail.startswith("config.r_div: the diversion ratio r_div must be between 0.2 and 0.8")
    assert "below 0.2" in detail and "RBF-2" in detail
    _no_raw_phrases(detail)
    with db.read() as s:
        assert s.scalar(select(Study.id).where(Study.name == f"r {value}")) is None


def test_the_api_takes_the_ends_of_the_range_and_a_patch_is_held_to_it(db, client_for):
    client = client_for(db)
    ids = []
    for value in (R_DIV_MIN, R_DIV_MAX):
        r = client.post(
            "/api/studies",
            json={"name": f"edge {value}", "kind": "rbf_interpretation",
                  "config": {"r_div": value}},
        )  # fmt: skip
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    design = client.get(f"/api/studies/{ids[0]}/design").json()
    r = client.patch(f"/api/studies/{ids[0]}", json={"config": {**design["config"], "r_div": 5}})
    assert r.status_code == 422 and "between 0.2 and 0.8" in r.json()["detail"]
    assert client.get(f"/api/studies/{ids[0]}/design").json()["config"]["r_div"] == R_DIV_MIN


def test_the_form_says_why_and_refuses_r_div_5_beside_its_field(db, client_for):
    client = client_for(db)
    page = client.get("/studies/new").text
    assert "Diversion ratio r_div" in page
    help_ = re.search(r'<small id="help-r_div">([^<]+)</small>', page).group(1)
    assert "From 0.2 to 0.8" in help_ and "RBF-1, RBF-6" in help_ and "RBF-2" in help_
    assert "The published design uses 0.5" in help_
    assert re.search(r'name="r_div"[^>]*min="0.2" max="0.8"', page)

    r = client.post("/studies/new", data=_form(r_div="5"), follow_redirects=False)
    assert r.status_code == 422
    message = _error_beside(r.text, "r_div")
    assert message.startswith("The diversion ratio r_div must be between 0.2 and 0.8, not 5:")
    _no_raw_phrases(r.text)
    assert 'value="5"' in r.text  # what was typed stays
    r = client.post("/studies/new", data=_form(r_div="0.4"), follow_redirects=False)
    assert r.status_code == 303


def test_a_study_stored_outside_the_range_still_loads_and_is_corrected_when_edited(db, client_for):
    """A design saved before the range existed (r_div 5 was accepted then) still shows; its
    edit form asks for a ratio in the range."""
    client = client_for(db)
    r = client.post("/api/studies", json={"name": "old", "kind": "rbf_interpretation"})
    sid = r.json()["id"]
    with db.write() as s:
        st = s.get(Study, sid)
        st.config = {**st.config, "r_div": 5.0}
    assert client.get(f"/api/studies/{sid}/design").json()["config"]["r_div"] == 5.0
    for path in (f"/studies/{sid}", f"/studies/{sid}/edit", f"/studies/{sid}/results",
                 f"/api/studies/{sid}/overview"):  # fmt: skip
        assert client.get(path).status_code == 200, path
    r = client.post(f"/api/studies/{sid}/participants", json={})
    assert r.status_code == 201, r.text
    assert client.get(f"/sessions/{r.json()['session_id']}").status_code == 200
    form = _form(name="old", r_div="5")
    r = client.post(f"/studies/{sid}/edit", data=form, follow_redirects=False)
    assert r.status_code == 422 and "between 0.2 and 0.8" in _error_beside(r.text, "r_div")
    form["r_div"] = "0.4"
    assert client.post(f"/studies/{sid}/edit", data=form, follow_redirects=False).status_code == 303
    assert client.get(f"/api/studies/{sid}/design").json()["config"]["r_div"] == 0.4


def test_the_published_studies_still_load(imported_db, client_for):
    client = client_for(imported_db)
    with imported_db.read() as s:
        ids = {st.kind: st.id for st in s.scalars(select(Study))}
    design = client.get(f"/api/studies/{ids['rbf_interpretation']}/design").json()
    assert design["config"]["r_div"] == 0.5
    for sid in ids.values():
        assert client.get(f"/studies/{sid}").status_code == 200


def test_an_hbf_study_saved_with_r_div_outside_the_range_can_still_be_edited(db, client_for):
    """r_div is hidden for a template that never reads it, so it cannot stop that edit."""
    client = client_for(db)
    sid = client.post("/api/studies", json={"name": "hbf old", "kind": "hbf_collection"}).json()
    with db.write() as s:
        st = s.get(Study, sid["id"])
        st.config = {**st.config, "r_div": 7.0}
    form = _form(name="hbf old", kind="hbf_collection", r_div="7")
    r = client.post(f"/studies/{sid['id']}/edit", data=form, follow_redirects=False)
    assert r.status_code == 303, r.text


# -- every error at once ----------------------------------------------------------------------


def test_every_error_of_the_study_form_at_once_each_beside_its_field(db, client_for):
    client = client_for(db)
    bad = _form(name="  ", r_div="5", master_seed="x", rating_anchor_3=" ",
                rating_anchor_5="y" * 41, rating_question="   ")  # fmt: skip
    r = client.post("/studies/new", data=bad, follow_redirects=False)
    assert r.status_code == 422
    html = r.text
    assert _error_beside(html, "name") == "Give the study a name."
    assert _error_beside(html, "r_div").startswith("The diversion ratio r_div must be between")
    assert _error_beside(html, "master_seed") == "“x” is not a whole number."
    assert _error_beside(html, "rating_anchor_3") == "Give this point of the scale a label."
    assert _error_beside(html, "rating_anchor_5").startswith(
        "The label of point 5 is longer than 40 characters"
    )
    assert _error_beside(html, "rating_question") == "The rating question is empty."
    assert "correct the 6 fields marked below" in html
    _no_raw_phrases(html)
    with db.read() as s:
        assert s.scalar(select(Study.id)) is None


def test_numbers_out_of_their_range_are_said_with_the_range(db, client_for):
    client = client_for(db)
    r = client.post(
        "/studies/new",
        data=_form(kind="hbf_collection", natural_trials="0", master_seed="-1"),
        follow_redirects=False,
    )
    assert r.status_code == 422
    assert _error_beside(r.text, "natural_trials") == (
        "The number of natural trials must be 1 or more, not 0."
    )
    assert _error_beside(r.text, "master_seed") == "The seed must be 0 or more."
    r = client.post(
        "/studies/new",
        data=_form(kind="evaluation", evaluation_trials="21", name=""),
        follow_redirects=False,
    )
    assert _error_beside(r.text, "evaluation_trials") == (
        "The number of trials per section must be 20 or less, not 21."
    )
    assert _error_beside(r.text, "name") == "Give the study a name."
    # What saving would refuse is said at the same time: the evaluation's BC models.
    assert _error_beside(r.text, "natural_model").startswith("Choose the natural BC model")
    assert _error_beside(r.text, "guided_model").startswith("Choose the guided BC model")
    _no_raw_phrases(r.text)


def test_a_name_in_use_is_said_beside_the_other_errors(db, client_for):
    client = client_for(db)
    assert client.post("/studies/new", data=_form(), follow_redirects=False).status_code == 303
    r = client.post("/studies/new", data=_form(name="edge STUDY", r_div="9"),
                    follow_redirects=False)  # fmt: skip
    assert r.status_code == 422
    assert "already exists" in _error_beside(r.text, "name")
    assert "between 0.2 and 0.8" in _error_beside(r.text, "r_div")


def test_the_edit_form_names_every_error_at_once(db, client_for):
    client = client_for(db)
    sid = client.post("/api/studies", json={"name": "to edit", "kind": "rbf_interpretation"})
    sid = sid.json()["id"]
    r = client.post(f"/studies/{sid}/edit", data=_form(name="", r_div="0.05", rating_anchor_1=""),
                    follow_redirects=False)  # fmt: skip
    assert r.status_code == 422
    assert _error_beside(r.text, "name") == "Give the study a name."
    assert "not 0.05" in _error_beside(r.text, "r_div")
    assert _error_beside(r.text, "rating_anchor_1") == "Give this point of the scale a label."
    _no_raw_phrases(r.text)


def test_the_error_page_of_a_form_route_speaks_in_words(db, client_for):
    """A route that takes its form fields typed (FastAPI checks them): the error page."""
    client = client_for(db)
    sid = client.post("/api/studies", json={"name": "p", "kind": "rbf_interpretation"})
    r = client.post(
        f"/studies/{sid.json()['id']}/participants",
        data={"gender": "x" * 41},
        headers={"Accept": "text/html"},
        follow_redirects=False,
    )
    assert r.status_code == 422, r.text
    assert "Gender is longer than 40 characters" in r.text
    _no_raw_phrases(r.text)


def test_the_new_user_form_names_every_error_at_once(db, client_for):
    client = client_for(db, role="admin")
    r = client.post(
        "/admin/users",
        data={"username": "bad name!", "role": "wizard", "password": "short"},
        follow_redirects=False,
    )
    assert r.status_code == 422
    assert _error_beside(r.text, "username", "new-user").startswith("Username: 1-80 ASCII")
    assert _error_beside(r.text, "role", "new-user").startswith("Choose one of")
    assert _error_beside(r.text, "password", "new-user") == "Password: at least 10 characters."
    assert "correct the 3 fields marked below" in r.text
    _no_raw_phrases(r.text)


def test_a_json_error_carries_a_sentence_the_bc_form_shows(imported_db, client_for):
    """The BC train form posts JSON and shows each error's ``message`` beside its field."""
    client = client_for(imported_db)
    r = client.post("/api/bc/jobs", json={"study_id": 1, "epochs": 0, "seeds": []})
    assert r.status_code == 422
    by_field = {e["loc"][-1]: e["message"] for e in r.json()["errors"]}
    assert by_field["epochs"] == "Epochs must be 1 or more, not 0."
    assert by_field["seeds"] == "Seeds: give at least 1 value(s)."
    for message in by_field.values():
        _no_raw_phrases(message)


# -- one name for diversion --------------------------------------------------------------------

ROOT = Path(__file__).resolve().parents[1]
# The one place a person reads FRAMEWORK.md's name for r_div: the form's help beside the field.
DIVERGENCE_HELP = "(FRAMEWORK.md calls it the divergence ratio)"


def _divergences(text: str) -> int:
    return text.lower().count("divergen")


def test_one_name_for_diversion_in_the_templates_and_scripts():
    files = [*ROOT.glob("templates/**/*.html"), *ROOT.glob("static/**/*.js"),
             *ROOT.glob("static/**/*.css")]  # fmt: skip
    files = [p for p in files if "swagger" not in p.parts]  # the vendored Swagger UI
    assert len(files) > 20
    found = {str(p.relative_to(ROOT)): _divergences(p.read_text()) for p in files}
    assert {p: n for p, n in found.items() if n} == {"templates/study_new.html": 1}
    assert DIVERGENCE_HELP in (ROOT / "templates/study_new.html").read_text()


def test_one_name_for_diversion_on_every_page_the_api_and_the_codebook(imported_db, client_for):
    import io
    import zipfile

    client = client_for(imported_db)
    with imported_db.read() as s:
        rbf = s.scalar(select(Study.id).where(Study.kind == "rbf_interpretation"))
    new = client.post("/api/studies", json={"name": "names", "kind": "rbf_interpretation"})
    new = new.json()["id"]
    session = client.post(f"/api/studies/{new}/participants", json={}).json()["session_id"]
    help_pages = ("/studies/new", f"/studies/{new}/edit")
    pages = ("/", f"/studies/{rbf}", f"/studies/{rbf}/results", f"/studies/{new}",
             f"/studies/{new}/results", f"/sessions/{session}", "/openapi.json",
             f"/api/studies/{rbf}/design", f"/api/studies/{new}/overview")  # fmt: skip
    for path in pages:
        r = client.get(path)
        assert r.status_code == 200, path
        assert _divergences(r.text) == 0, path
    for path in help_pages:
        text = client.get(path).text
        assert _divergences(text) == 1 and DIVERGENCE_HELP in text, path
        assert "Diversion ratio r_div" in text
    r = client.get(f"/api/studies/{rbf}/export", params={"format": "csv"})
    assert r.status_code == 200
    with zipfile.ZipFile(io.BytesIO(r.content)) as z:
        codebook = z.read("CODEBOOK.md").decode()
    assert "diversion ratio r_div" in codebook and _divergences(codebook) == 0


# -- Chromium -----------------------------------------------------------------------------------


@pytest.mark.browser
def test_the_new_study_form_in_chromium_shows_every_error_beside_its_field(db, tmp_path):
    from app.web.auth import create_user
    from tests.conftest import start_server
    from tests.harness.browser import chromium, logged_in_page

    expect = pytest.importorskip("playwright.sync_api").expect
    create_user(db, "edges", TEST_PASSWORD, "experimenter", actor="test")
    # The form does not need the robot: the controller address answers nothing.
    with (
        start_server(db.url, "http://127.0.0.1:9", tmp_path / "var") as base,
        chromium() as browser,
        logged_in_page(browser, base, "edges") as page,
    ):
        page.goto(base + "/studies/new")
        page.get_by_label("Template").select_option("rbf_interpretation")
        help_ = page.locator("#help-r_div")
        expect(help_).to_be_visible()
        expect(help_).to_contain_text("From 0.2 to 0.8")
        page.get_by_label("Diversion ratio r_div (RBF interpretation)").fill("5")
        page.locator("input[name=rating_anchor_2]").fill("")
        # The name stays empty: the browser must not stop at it (the form is novalidate).
        page.get_by_role("button", name="Create study").click()
        expect(page).to_have_url(base + "/studies/new")
        for field, text in (
            ("name", "Give the study a name."),
            ("r_div", "The diversion ratio r_div must be between 0.2 and 0.8, not 5"),
            ("rating_anchor_2", "Give this point of the scale a label."),
        ):
            label = page.locator("label", has=page.locator(f"[name={field}]"))
            expect(label.locator(".field-error")).to_contain_text(text)
            expect(label.locator(".field-error")).to_be_visible()
        expect(page.locator("#form-errors")).to_contain_text("correct the 3 fields")
        content = page.content()
        _no_raw_phrases(content)
        page.get_by_label("Name").fill("Edges in Chromium")
        page.get_by_label("Diversion ratio r_div (RBF interpretation)").fill("0.4")
        page.locator("input[name=rating_anchor_2]").fill("poor")
        page.get_by_role("button", name="Create study").click()
        expect(page).to_have_url(re.compile(r"/studies/\d+$"))
    with db.read() as s:
        st = s.scalar(select(Study).where(Study.name == "Edges in Chromium"))
        assert st is not None and st.config["r_div"] == 0.4
