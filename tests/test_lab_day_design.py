"""Issue #15 items 2 and 3: a study's design is checked against its template before it is saved,
editable until the first session starts and frozen after (clone instead), archived and cloned;
and what the participant is shown (consent text, rating question and anchors, questionnaire,
trials per evaluation section) is part of the design, shown on the tablet, with the design and
consent versions stored per session.

Service and API tests first (fast), then Playwright driving Debian's Chromium against one real
server per module: the console at 1280×900, the tablet at 390×844.
"""

from __future__ import annotations

import contextlib
import csv
import io
import re
import zipfile
from collections.abc import Iterator
from typing import Any

import pytest
from pydantic import ValidationError
from sqlalchemy import select

from app.domain import session_flow as flow
from app.domain.study import DEFAULT_RATING_ANCHORS, DEFAULT_RATING_QUESTION, StudyConfig
from app.services import runner
from app.services.errors import Conflict
from app.services.ratings import LIKERT_ANCHORS
from app.storage import ledger
from app.storage.models import AuditEvent, BCModel, Study, StudyMember, StudySession
from tests.harness.browser import api_client, chromium, logged_in_page
from tests.harness.members import user_id

CUSTOM_ANCHORS = ["not at all", "a little", "somewhat", "mostly", "completely"]
CUSTOM_QUESTION = "How natural did the robot's greeting feel?"


def _model(db, dataset: str, archived: bool = False, task_study: int = 1) -> int:
    """A BC model row (no file: nothing here loads it) trained on ``task_study``'s data."""
    with db.write() as s:
        m = BCModel(
            study_id=task_study,
            name=f"{dataset} for design tests",
            dataset=dataset,
            seed=0,
            path="models/none.pt",
            file_sha256="0" * 64,
            archived=archived,
        )
        s.add(m)
        s.flush()
        return m.id


def _events(db, action: str) -> list[AuditEvent]:
    with db.read() as s:
        return list(s.scalars(select(AuditEvent).where(AuditEvent.action == action)))


# -- the design's fields ------------------------------------------------------------------------


def test_a_config_stored_before_the_new_fields_loads_with_the_defaults(db):
    old = {"task": "fistbump", "r_div": 0.5, "order_design": "williams", "master_seed": 3,
           "models": {}, "natural_trials": 1, "questionnaires": []}  # fmt: skip
    cfg = StudyConfig.model_validate(old)
    assert cfg.rating_question == DEFAULT_RATING_QUESTION
    assert cfg.anchors_by_value() == LIKERT_ANCHORS  # the scale the ratings are stored on
    assert (cfg.consent_text, cfg.evaluation_trials, cfg.consent_version()) == ("", 1, "v1")
    # A study row of that age reads the same through the runner and the tablet.
    with db.write() as s:
        st = Study(name="from before 0011", kind="rbf_interpretation", config=old)
        s.add(st)
        s.flush()
        sid = st.id
    design = runner.design(db, sid)
    assert design["config"]["rating_anchors"] == list(DEFAULT_RATING_ANCHORS)
    assert design["design_version"] == 1 and design["archived"] is False
    session = runner.add_participant(db, sid, None, "test")["session_id"]
    assert runner.session_view(db, session)["consent_version"] == runner.CONSENT_VERSION


def test_anchors_are_one_label_per_point_and_a_changed_consent_text_is_a_new_version():
    with pytest.raises(ValidationError, match="one label per point of the 1..5 scale"):
        StudyConfig(rating_anchors=["bad", "ok", "good"])
    with pytest.raises(ValidationError, match="point 3 is empty"):
        StudyConfig(rating_anchors=["a", "b", " ", "d", "e"])
    with pytest.raises(ValidationError, match="rating question is empty"):
        StudyConfig(rating_question="   ")
    a = StudyConfig(consent_text="I agree to be recorded.").consent_version()
    b = StudyConfig(consent_text="I agree to be recorded and filmed.").consent_version()
    assert a.startswith("text-") and b.startswith("text-") and a != b
    assert StudyConfig(consent_text="I agree to be recorded.  ").consent_version() == a


def test_trials_per_evaluation_section_are_planned():
    plan = flow.plan_session("evaluation", StudyConfig(evaluation_trials=3), 0)
    assert [len(s.trials) for s in plan.sections] == [3, 3, 3]
    assert all(t.needs_rating for s in plan.sections for t in s.trials)
    with pytest.raises(ValidationError):
        StudyConfig(evaluation_trials=0)


# -- item 2: the template's protocol is checked before saving ------------------------------------


def test_an_evaluation_study_without_models_is_refused_with_each_fields_message(imported_db):
    with pytest.raises(runner.DesignInvalid) as e:
        runner.create_study(imported_db, "no models", "evaluation", StudyConfig(), "t",
                            complete=True)  # fmt: skip
    assert e.value.fields == {
        "natural_model": "Choose the natural BC model: the natural BC section runs it.",
        "guided_model": "Choose the guided BC model: the guided BC section runs it.",
    }
    natural, guided = _model(imported_db, "natural"), _model(imported_db, "guided")
    gone = _model(imported_db, "guided", archived=True)
    cases = {
        "missing": ({"natural": 99999, "guided": guided}, "natural_model", "does not exist"),
        "archived": ({"natural": natural, "guided": gone}, "guided_model", "is archived"),
        "swapped": ({"natural": guided, "guided": natural}, "natural_model", "guided demonstr"),
    }
    for what, (models, field, words) in cases.items():
        with pytest.raises(runner.DesignInvalid) as e:
            runner.create_study(imported_db, f"bad {what}", "evaluation",
                                StudyConfig(models=models), "t", complete=True)  # fmt: skip
        assert words in e.value.fields[field], (what, e.value.fields)
    # Models are an evaluation study's only.
    with pytest.raises(runner.DesignInvalid) as e:
        runner.create_study(imported_db, "hbf with models", "hbf_collection",
                            StudyConfig(models={"natural": natural}), "t")  # fmt: skip
    assert "Only an evaluation study" in e.value.fields["natural_model"]
    ok = runner.create_study(imported_db, "good", "evaluation",
                             StudyConfig(models={"natural": natural, "guided": guided}), "t",
                             complete=True)  # fmt: skip
    assert runner.design(imported_db, ok)["problems"] == []


def test_the_api_refuses_a_model_that_cannot_run_and_says_which(imported_db, client_for):
    exp = client_for(imported_db)
    gone = _model(imported_db, "natural", archived=True)
    r = exp.post("/api/studies", json={"name": "api eval", "kind": "evaluation",
                                       "config": {"models": {"natural": gone}}})  # fmt: skip
    assert r.status_code == 422 and f"BC model #{gone} is archived" in r.json()["detail"]
    # Left out, the models may be chosen later (PATCH) before the first session: the design
    # says what is missing.
    sid = exp.post("/api/studies", json={"name": "api eval", "kind": "evaluation"}).json()["id"]
    problems = exp.get(f"/api/studies/{sid}/design").json()["problems"]
    assert any("natural BC model" in p for p in problems)
    # …and the study page says so before a participant comes.
    page = exp.get(f"/studies/{sid}").text
    assert "The design cannot run yet: Choose the natural BC model" in page
    assert "Choose the guided BC model" in page


# -- item 2: editable until the first session, frozen after; clone; archive ----------------------


def test_a_design_is_editable_until_the_first_session_then_frozen(imported_db, client_for):
    exp = client_for(imported_db)
    sid = exp.post("/api/studies", json={"name": "editable", "kind": "rbf_interpretation",
                                         "config": {"candidate_rbfs": ["RBF-1", "RBF-2"]}},
                   ).json()["id"]  # fmt: skip
    session = exp.post(f"/api/studies/{sid}/participants", json={}).json()["session_id"]
    before = exp.get(f"/api/sessions/{session}").json()["plan"]["sections"]
    assert len(before) == 4  # a normal and a diversion run per RBF

    cfg = exp.get(f"/api/studies/{sid}/design").json()["config"]
    cfg |= {"candidate_rbfs": ["RBF-1", "RBF-2", "RBF-3"], "rating_question": CUSTOM_QUESTION,
            "consent_text": "I agree to take part."}  # fmt: skip
    r = exp.patch(f"/api/studies/{sid}", json={"name": "edited", "config": cfg})
    assert r.status_code == 200, r.text
    assert (r.json()["name"], r.json()["design_version"], r.json()["frozen"]) == (
        "edited",
        2,
        False,
    )
    # The participant added before is planned again under the edited design.
    view = exp.get(f"/api/sessions/{session}").json()
    assert len(view["plan"]["sections"]) == 6
    with imported_db.read() as s:
        rows = s.get(StudySession, session).sections
        assert [r.condition for r in rows] == [sec["condition"] for sec in view["plan"]["sections"]]
    edited = _events(imported_db, "study_design_edited")[-1]
    assert edited.target == f"study:{sid}" and "candidate_rbfs" in edited.details["changed"]

    # Consent to the old text is refused; to the study's own it starts the session.
    wrong = exp.post(f"/api/sessions/{session}/actions",
                     json={"kind": "consent", "consent_version": "v1"})  # fmt: skip
    assert wrong.status_code == 409 and "reload the page" in wrong.json()["detail"]
    version = view["consent_version"]
    assert version == StudyConfig(consent_text="I agree to take part.").consent_version()
    ok = exp.post(f"/api/sessions/{session}/actions",
                  json={"kind": "consent", "consent_version": version})  # fmt: skip
    assert ok.status_code == 200, ok.text
    with imported_db.read() as s:
        row = s.get(StudySession, session)
        assert (row.consent_version, row.design_version) == (version, 2)

    # Frozen now: the API answers 409 and says why; the service refuses alike.
    frozen = exp.patch(f"/api/studies/{sid}", json={"name": "too late"})
    assert frozen.status_code == 409 and "frozen" in frozen.json()["detail"]
    assert "clone it as a new study" in frozen.json()["detail"]
    with pytest.raises(Conflict):
        runner.update_design(imported_db, sid, "t", name="still too late")
    d = exp.get(f"/api/studies/{sid}/design").json()
    assert d["frozen"] is True and d["started_at"] and d["name"] == "edited"

    # The session's versions are in the csv export.
    blob = exp.get(f"/api/studies/{sid}/export", params={"format": "csv"}).content
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        sessions = list(csv.DictReader(io.StringIO(z.read("sessions.csv").decode())))
        study_json = z.read("study.json").decode()
    mine = next(r for r in sessions if r["session_id"] == str(session))
    assert (mine["consent_version"], mine["design_version"]) == (version, "2")
    assert '"design_version": 2' in study_json and CUSTOM_QUESTION in study_json
    # Every edit went through the ledger: verify vouches for every row.
    with imported_db.read() as s:
        assert ledger.check(s) == []


def test_clone_copies_the_design_for_the_caller(imported_db, client_for):
    owner = client_for(imported_db)
    sid = owner.post("/api/studies", json={"name": "original", "kind": "hbf_collection",
                                           "config": {"natural_trials": 3, "master_seed": 9,
                                                      "questionnaires": ["godspeed_likeability"]}},
                     ).json()["id"]  # fmt: skip
    owner.post(f"/api/studies/{sid}/participants", json={})
    first = owner.post(f"/api/studies/{sid}/clone")
    second = owner.post(f"/api/studies/{sid}/clone", json={"name": "second try"})
    third = owner.post(f"/api/studies/{sid}/clone")
    assert {first.status_code, second.status_code, third.status_code} == {201}
    designs = [owner.get(f"/api/studies/{r.json()['id']}/design").json()
               for r in (first, second, third)]  # fmt: skip
    assert [d["name"] for d in designs] == ["original (copy)", "second try", "original (copy 2)"]
    source = owner.get(f"/api/studies/{sid}/design").json()
    for d in designs:
        assert d["config"] == source["config"] and d["kind"] == "hbf_collection"
        assert (d["design_version"], d["frozen"], d["archived"]) == (1, False, False)
    with imported_db.read() as s:
        new = designs[0]["id"]
        assert not list(s.scalars(select(StudySession.id).where(StudySession.study_id == new)))
        owners = list(s.scalars(select(StudyMember.user_id).where(
            StudyMember.study_id == new, StudyMember.role == "owner")))  # fmt: skip
    assert owners == [user_id(imported_db, "test-experimenter")]
    cloned = _events(imported_db, "study_cloned")
    assert {(e.target, e.details["from_study"]) for e in cloned} >= {(f"study:{new}", sid)}


def test_an_archived_study_refuses_participants_and_leaves_the_list(imported_db, client_for):
    exp = client_for(imported_db)
    sid = exp.post("/api/studies", json={"name": "to archive", "kind": "rbf_interpretation"}
                   ).json()["id"]  # fmt: skip
    r = exp.post(f"/api/studies/{sid}/archive")
    assert r.status_code == 200 and r.json()["archived"] is True
    refused = exp.post(f"/api/studies/{sid}/participants", json={})
    assert refused.status_code == 409
    assert "is archived: it takes no new participants" in refused.json()["detail"]
    assert f'href="/studies/{sid}"' not in exp.get("/").text
    listed = exp.get("/?archived=1").text
    assert f'href="/studies/{sid}"' in listed and "Hide the archived studies" in listed
    assert exp.delete(f"/api/studies/{sid}/archive").json()["archived"] is False
    assert exp.post(f"/api/studies/{sid}/participants", json={}).status_code == 201
    assert [e.action for e in _events(imported_db, "study_archived")] == ["study_archived"]
    assert len(_events(imported_db, "study_unarchived")) == 1
    # Only the owner archives: an experimenter member may run sessions, not archive.
    from fastapi.testclient import TestClient

    from tests.conftest import login
    from tests.harness.members import add_member

    member = TestClient(exp.app)
    login(member, imported_db, username="design-member")
    add_member(imported_db, sid, "design-member", "experimenter")
    refused = member.post(f"/api/studies/{sid}/archive")
    assert refused.status_code == 403 and "needs owner" in refused.json()["detail"]
    member.close()


# -- the browser ------------------------------------------------------------------------------

try:
    from playwright import sync_api

    expect = sync_api.expect
except ImportError:  # the tests above still run
    sync_api = None  # type: ignore[assignment]

USERNAME = "design-experimenter"
DESKTOP = {"viewport": {"width": 1280, "height": 900}}
PHONE = {"viewport": {"width": 390, "height": 844}, "is_mobile": True, "has_touch": True}
STEP_TIMEOUT_MS = 30_000


@pytest.fixture(scope="module")
def stack(module_imported_db, tmp_path_factory) -> Iterator[tuple[str, object]]:
    from tests.conftest import start_controller, start_server

    db = module_imported_db
    user_id(db, USERNAME)
    with (
        start_controller(db.url) as ctl,
        start_server(db.url, ctl, tmp_path_factory.mktemp("design") / "var") as base,
    ):
        yield base, db


@pytest.fixture(scope="module")
def browser(stack):
    with chromium() as b:
        yield b


@pytest.fixture
def page(stack, browser):
    base, _ = stack
    with logged_in_page(browser, base, USERNAME, DESKTOP["viewport"]) as pg:
        yield pg


def _api(base: str) -> contextlib.AbstractContextManager[Any]:
    """An httpx client logged in as the experimenter (for setting a session up)."""
    return api_client(base, USERNAME)


def _wait_step(c, sid: int, kinds: tuple[str, ...], timeout: float = 30) -> dict:
    import time

    t0 = time.monotonic()
    v: dict = {}
    while time.monotonic() - t0 < timeout:
        v = c.get(f"/api/sessions/{sid}").json()
        if v["step"]["kind"] in kinds:
            return v
        time.sleep(0.2)
    raise AssertionError(f"session {sid} stuck at {v.get('step')}")


@pytest.mark.browser
def test_browser_evaluation_without_models_is_refused_next_to_the_model_field(stack, page):
    base, db = stack
    natural, guided = _model(db, "natural"), _model(db, "guided")
    page.goto(base + "/studies/new")
    page.get_by_label("Name").fill("Evaluation pilot")
    page.get_by_label("Template").select_option("evaluation")
    # Fields of the other templates are hidden; the evaluation's own show.
    expect(page.get_by_label("Natural trials (HBF collection)")).to_be_hidden()
    expect(page.get_by_label("Trials per section (evaluation)")).to_be_visible()
    page.get_by_label("Trials per section (evaluation)").fill("2")
    page.get_by_role("button", name="Create study").click()
    expect(page).to_have_url(base + "/studies/new")
    label = page.locator("label", has=page.locator("select[name=natural_model]"))
    expect(label.locator(".field-error")).to_have_text(
        "Choose the natural BC model: the natural BC section runs it."
    )
    expect(page.locator("#error-guided_model")).to_have_text(
        "Choose the guided BC model: the guided BC section runs it."
    )
    expect(page.get_by_label("Name")).to_have_value("Evaluation pilot")
    expect(page.get_by_label("Trials per section (evaluation)")).to_have_value("2")
    # A guided model in the natural slot is said there too.
    page.get_by_label("Natural BC model (evaluation)").select_option(str(guided))
    page.get_by_label("Guided BC model (evaluation)").select_option(str(guided))
    page.get_by_role("button", name="Create study").click()
    expect(page.locator("#error-natural_model")).to_contain_text("guided demonstrations")
    expect(page.locator("#error-guided_model")).to_have_count(0)
    page.get_by_label("Natural BC model (evaluation)").select_option(str(natural))
    page.get_by_role("button", name="Create study").click()
    expect(page).to_have_url(re.compile(r"/studies/\d+$"))
    sid = int(page.url.rsplit("/", 1)[1])
    with db.read() as s:
        cfg = StudyConfig.model_validate(s.get(Study, sid).config)
    assert cfg.models == {"natural": natural, "guided": guided} and cfg.evaluation_trials == 2


@pytest.mark.browser
def test_browser_the_tablet_shows_the_studys_question_anchors_and_questionnaire(
    stack, page, browser
):
    base, db = stack
    page.goto(base + "/studies/new")
    page.get_by_label("Name").fill("Greeting feel")
    page.get_by_label("Template").select_option("rbf_interpretation")
    page.get_by_label("Consent text").fill("I agree to greet the robot.\nI may stop at any time.")
    page.get_by_label(re.compile("^Rating question")).fill(CUSTOM_QUESTION)
    for i, label in enumerate(CUSTOM_ANCHORS, start=1):
        page.locator(f"input[name=rating_anchor_{i}]").fill(label)
    page.get_by_label("Godspeed likeability").check()
    page.get_by_role("button", name="Create study").click()
    expect(page).to_have_url(re.compile(r"/studies/\d+$"))
    study = int(page.url.rsplit("/", 1)[1])
    page.get_by_role("button", name="Add participant").click()
    expect(page).to_have_url(re.compile(r"/sessions/\d+$"))
    sid = int(page.url.rsplit("/", 1)[1])
    # The consent step shows the study's text at the desk and on the tablet (paired before
    # consent); recording consent records its version and locks the tablet until a rating.
    expect(page.locator("#consent-text")).to_contain_text("I may stop at any time.")
    with _api(base) as c:
        url = c.post(f"/api/sessions/{sid}/tablet").json()["url"]
    pad = browser.new_context(**PHONE)
    tablet = pad.new_page()
    tablet.goto(url)
    shown = tablet.locator("#consent #consent-text")
    expect(shown).to_be_visible()
    expect(shown).to_have_text("I agree to greet the robot.\nI may stop at any time.")
    assert tablet.evaluate("document.documentElement.scrollWidth") <= 390
    version = StudyConfig(consent_text="I agree to greet the robot.\nI may stop at any time."
                          ).consent_version()  # fmt: skip
    page.get_by_role("button", name=f"Record consent ({version})").click()
    expect(page.locator("#consent-text")).to_be_hidden()
    expect(tablet.locator("#locked")).to_be_visible()
    expect(tablet.locator("#consent")).to_be_hidden()
    with _api(base) as c:
        assert c.post(f"/api/sessions/{sid}/record").status_code == 200
        _wait_step(c, sid, ("rating",))
    page.reload()
    expect(page.locator("#step-kind")).to_have_text("rating", timeout=STEP_TIMEOUT_MS)
    # The page's script is running (it fills the indicator in) before its button is used.
    expect(page.locator("#tablet-indicator")).to_have_text("tablet connected")
    page.locator('[data-act="open_rating"]').click()
    expect(tablet.locator("#form")).to_be_visible(timeout=STEP_TIMEOUT_MS)
    expect(tablet.locator("#question")).to_have_text(CUSTOM_QUESTION)
    labels = tablet.locator(".choice .label")
    expect(labels).to_have_text(CUSTOM_ANCHORS)
    tablet.locator('.choice[data-value="4"]').tap()
    expect(tablet.locator("#saved-value")).to_have_text("4")
    # The end-of-session questionnaire the form added is what the tablet asks.
    with _api(base) as c:
        r = c.post(f"/api/sessions/{sid}/open-questionnaire")
        assert r.status_code == 200, r.text
    expect(tablet.locator("#questionnaire")).to_be_visible()
    expect(tablet.locator("#q-progress")).to_have_text("1 / 5")
    expect(tablet.locator("#q-left")).to_have_text("Dislike")
    assert tablet.evaluate("document.documentElement.scrollWidth") <= 390
    with db.read() as s:
        row = s.get(StudySession, sid)
        assert (row.consent_version, row.design_version, row.study_id) == (version, 1, study)
    pad.close()


@pytest.mark.browser
def test_browser_edit_before_the_first_session_then_frozen_and_clone(stack, page):
    base, db = stack
    with _api(base) as c:
        sid = c.post("/api/studies", json={"name": "Edit me", "kind": "rbf_interpretation"}
                     ).json()["id"]  # fmt: skip
        session = c.post(f"/api/studies/{sid}/participants", json={}).json()["session_id"]
    page.goto(f"{base}/studies/{sid}")
    expect(page.locator("#design-actions")).to_contain_text("(version 1)")
    page.get_by_role("link", name="Edit design").click()
    expect(page.locator("h1")).to_have_text("Edit the design of Edit me")
    expect(page.get_by_label("Template")).to_have_value("rbf_interpretation")
    page.get_by_label("Name").fill("Edited design")
    page.get_by_label(re.compile("^Rating question")).fill(CUSTOM_QUESTION)
    page.locator("input[name=rating_anchor_3]").fill("")
    page.get_by_role("button", name="Save design").click()
    expect(page.locator("#error-rating_anchor_3")).to_have_text(
        "Give this point of the scale a label."
    )
    expect(page.get_by_label("Name")).to_have_value("Edited design")
    page.locator("input[name=rating_anchor_3]").fill("middling")
    page.get_by_role("button", name="Save design").click()
    expect(page).to_have_url(f"{base}/studies/{sid}")
    expect(page.locator("h1")).to_have_text("Edited design")
    expect(page.locator("#design-actions")).to_contain_text("(version 2)")

    # The first session starts: the edit page says the design is frozen and offers a clone.
    with _api(base) as c:
        ok = c.post(f"/api/sessions/{session}/actions",
                    json={"kind": "consent", "consent_version": "v1"})  # fmt: skip
        assert ok.status_code == 200, ok.text
    page.get_by_role("link", name="Edit design").click()
    expect(page.locator("h1")).to_have_text("The design of Edited design is frozen")
    expect(page.locator("#frozen")).to_contain_text("design version 2")
    expect(page.get_by_role("button", name="Save design")).to_have_count(0)
    page.get_by_role("button", name="Clone as a new study").click()
    expect(page).to_have_url(re.compile(r"/studies/\d+/edit$"))
    clone = int(page.url.split("/")[-2])
    assert clone != sid
    expect(page.get_by_label("Name")).to_have_value("Edited design (copy)")
    expect(page.get_by_label(re.compile("^Rating question"))).to_have_value(CUSTOM_QUESTION)
    expect(page.locator("input[name=rating_anchor_3]")).to_have_value("middling")
    page.get_by_label("Name").fill("Edited design, second run")
    page.get_by_role("button", name="Save design").click()
    expect(page).to_have_url(f"{base}/studies/{clone}")
    expect(page.locator("h1")).to_have_text("Edited design, second run")
    with db.read() as s:
        assert s.get(StudySession, session).design_version == 2
        assert s.get(Study, sid).name == "Edited design"


@pytest.mark.browser
def test_browser_archive_hides_the_study_and_refuses_participants(stack, page):
    base, _ = stack
    with _api(base) as c:
        sid = c.post("/api/studies", json={"name": "Old pilot", "kind": "hbf_collection"}
                     ).json()["id"]  # fmt: skip
    page.goto(f"{base}/studies/{sid}")
    page.get_by_role("button", name="Archive").click()
    expect(page).to_have_url(f"{base}/studies/{sid}")
    expect(page.locator("#archived-note")).to_contain_text("closed to new participants")
    page.get_by_role("button", name="Add participant").click()
    expect(page.locator("#error-page")).to_contain_text("is archived: it takes no new participants")
    page.goto(base + "/")
    expect(page.locator(f'a[href="/studies/{sid}"]')).to_have_count(0)
    page.locator("#show-archived").click()
    expect(page.locator(f'a[href="/studies/{sid}"]')).to_have_text(re.compile("Old pilot"))
    row = page.locator("tr", has=page.locator(f'a[href="/studies/{sid}"]'))
    expect(row.locator(".archived-tag")).to_have_text("(archived)")
    page.locator(f'a[href="/studies/{sid}"]').click()
    page.get_by_role("button", name="Unarchive").click()
    expect(page.locator("#archived-note")).to_have_count(0)
    page.goto(base + "/")
    expect(page.locator(f'a[href="/studies/{sid}"]')).to_have_count(1)
