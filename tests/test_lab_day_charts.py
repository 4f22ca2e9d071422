"""What the pages show about finished, skipped, excluded and incomplete data, and charts that
can be read (issue #15, items 4 and 11): a skipped trial reads "skipped" (not "done") in the
plan, the progress line and data health; the episode page says in a box whether the episode is
excluded (why, by whom, when) or incomplete (how it ended, how many steps); legends sit outside
the plot and are not cut, titles wrap, each condition has its own colour, a chart without data
is a sentence, and a paired test below its minimum n is replaced by the reason.

The unit tests parse the SVG; the page tests drive Debian's Chromium against one real server and
controller per module (on a copy of the imported published data) and measure what it drew.
"""

from __future__ import annotations

import contextlib
import re
import sys
import xml.etree.ElementTree as ET
from collections.abc import Iterator

import httpx
import pytest
from sqlalchemy import select

from app.services import exclusions
from app.storage.models import Episode, Participant, Rating, Section, Step, Study, StudySession
from app.web import svg
from app.web.results import MIN_PAIRS, paired_gate
from tests.conftest import (
    ROOT,
    _copy_of,
    make_trial,
    start_controller,
    start_server,
)
from tests.harness.browser import api_client, chromium, logged_in_page
from tests.harness.episodes import make_episode
from tests.harness.members import add_member, own_copy_of_published

USERNAME = "charts-experimenter"
DESKTOP = {"width": 1280, "height": 900}
NS = {"s": "http://www.w3.org/2000/svg"}
# Pepper's 17 joints (NAOqi's body joint names), the longest legend a robot chart could have.
PEPPER_JOINTS = (
    "HeadYaw", "HeadPitch", "LShoulderPitch", "LShoulderRoll", "LElbowYaw", "LElbowRoll",
    "LWristYaw", "LHand", "RShoulderPitch", "RShoulderRoll", "RElbowYaw", "RElbowRoll",
    "RWristYaw", "RHand", "HipRoll", "HipPitch", "KneePitch",
)  # fmt: skip

browser_test = pytest.mark.browser


# -- SVG geometry (estimated text widths, as the layout uses) ----------------------------------


def _root(markup: str) -> ET.Element:
    return ET.fromstring(markup)


def _plot_box(root: ET.Element) -> tuple[float, float, float, float]:
    r = root.find(".//s:rect[@class='plot']", NS)
    assert r is not None
    x, y = float(r.get("x", 0)), float(r.get("y", 0))
    return x, y, x + float(r.get("width", 0)), y + float(r.get("height", 0))


def _legend_boxes(root: ET.Element) -> list[tuple[str, tuple[float, float, float, float]]]:
    out = []
    for item in root.findall(".//s:g[@class='legend-item']", NS):
        rect, text = item.find("s:rect", NS), item.find("s:text", NS)
        assert rect is not None and text is not None and text.text
        size = float(text.get("font-size", 10))
        x0 = float(rect.get("x", 0))
        x1 = float(text.get("x", 0)) + svg.text_width(text.text, size)
        y1 = float(text.get("y", 0)) + 3
        out.append((text.text, (x0, y1 - size - 2, x1, y1)))
    return out


def _overlap(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def test_a_legend_of_17_joints_lies_below_the_plot_uncut_and_unoverlapped():
    t = [i * 0.05 for i in range(60)]
    series = [(n, [0.1 * i + 0.01 * k for k in range(60)]) for i, n in enumerate(PEPPER_JOINTS)]
    markup = svg.line_chart(series, t, "Robot joints", "time (s, nominal)", "rad", height=300)
    root = _root(markup)
    width, height = float(root.get("width", 0)), float(root.get("height", 0))
    plot = _plot_box(root)
    boxes = _legend_boxes(root)
    assert [name for name, _ in boxes] == list(PEPPER_JOINTS)
    for name, box in boxes:
        assert not _overlap(box, plot), f"{name} overlaps the plot area"
        assert box[0] >= 0 and box[2] <= width and box[3] <= height, f"{name} is cut off"
    for i, (a, ba) in enumerate(boxes):
        for b, bb in boxes[i + 1 :]:
            assert not _overlap(ba, bb), f"{a} overlaps {b}"
    # The lines keep their own colours, and the legend says which is which.
    strokes = [p.get("stroke") for p in root.findall(".//s:path[@class='series']", NS)]
    fills = [
        i.find("s:rect", NS).get("fill") for i in root.findall(".//s:g[@class='legend-item']", NS)
    ]  # type: ignore[union-attr]
    assert strokes == fills and len(set(strokes)) == len(PEPPER_JOINTS)


def test_a_single_legend_entry_wider_than_the_chart_widens_it():
    name = "X (toward robot: lower), the human wrist in the robot base frame " * 3
    root = _root(svg.line_chart([(name, [0.0, 1.0])], [0, 1], "t", width=300))
    ((_, box),) = _legend_boxes(root)
    assert box[2] <= float(root.get("width", 0))


def _title_lines(root: ET.Element) -> list[str]:
    title = root.find(".//s:text[@class='title']", NS)
    assert title is not None
    return [span.text or "" for span in title.findall("s:tspan", NS)]


def test_titles_wrap_inside_the_chart_instead_of_being_cut():
    from app.domain.tasks import get_task

    longest = max((f"{f.id} {f.name} by policy" for f in get_task("fistbump").rbfs), key=len)
    markup = svg.condition_bars(
        [("", [("wizard_of_oz", 1.0), ("natural_bc", 2.0), ("guided_bc", 1.5)])],
        longest, "s", width=360, height=200,
    )  # fmt: skip
    root = _root(markup)
    lines = _title_lines(root)
    assert " ".join(lines) == longest  # every word, in order
    x = float(root.find(".//s:text[@class='title']", NS).get("x", 0))  # type: ignore[union-attr]
    for line in lines:
        assert x + svg.text_width(line, svg.TITLE_SIZE) <= float(root.get("width", 0))
    assert _plot_box(root)[1] >= len(lines) * svg.TITLE_SIZE  # the plot starts below it


def test_each_condition_has_its_own_colour_in_every_chart():
    conditions = [
        "normal",
        "diversion",
        "wizard_of_oz",
        "natural_bc",
        "guided_bc",
        "natural",
        "guided",
    ]
    colours = [svg.condition_colour(c) for c in conditions]
    assert len(set(colours)) == len(conditions)
    assert svg.condition_colour("diversion:RBF-2") == svg.condition_colour("diversion")
    one = _root(svg.condition_bars([("RBF-1", [("normal", 3.0), ("diversion", 4.0)])], "a"))
    two = _root(svg.condition_bars([("", [("diversion", 2.0), ("normal", 1.0)])], "b"))
    fill = {
        r.find("s:title", NS).text.split(":")[0]: r.get("fill")  # type: ignore[union-attr]
        for root in (one, two)
        for r in root.findall(".//s:rect[@class='bar']", NS)
    }
    assert fill["RBF-1 normal"] == fill["normal"] != fill["RBF-1 diversion"] == fill["diversion"]


def test_a_chart_without_data_is_a_sentence():
    out = svg.condition_bars(
        [("RBF-1", [("normal", None), ("diversion", None)])], "Likert mean", empty="No ratings yet"
    )
    assert "<svg" not in out and "Likert mean" in out and "No ratings yet" in out
    assert "<svg" not in svg.line_chart([("a", [None, None])], [0, 1], "Hand heights")


def test_the_paired_minimum_is_where_the_exact_signed_rank_test_can_first_reach_05():
    # Smallest two-sided exact p: every difference of one sign, 2 / 2**n.
    assert 2 / 2 ** (MIN_PAIRS - 1) > 0.05 >= 2 / 2**MIN_PAIRS
    assert paired_gate(1) == f"not computed: n = 1, needs at least {MIN_PAIRS} pairs"
    assert paired_gate(MIN_PAIRS) is None and paired_gate(None) is not None


# -- the stack ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def charts_db(imported_sqlite_template, tmp_path_factory):
    """One copy of the imported published data for the module's server (its tests write to
    different studies and participants, so they do not see each other's changes)."""
    path = tmp_path_factory.mktemp("charts") / "published.db"
    d = _copy_of(imported_sqlite_template, f"sqlite:///{path}")
    for kind in ("rbf_interpretation", "evaluation"):
        add_member(d, _study_id(d, kind), USERNAME, "viewer")
    yield d
    d.dispose()


@pytest.fixture(scope="module")
def stack(charts_db, tmp_path_factory) -> Iterator[str]:
    with (
        start_controller(charts_db.url) as ctl,
        start_server(charts_db.url, ctl, tmp_path_factory.mktemp("var")) as base,
    ):
        yield base


@pytest.fixture(scope="module")
def browser(stack):
    with chromium() as b:
        yield b


@pytest.fixture
def page(stack, browser):
    with logged_in_page(browser, stack, USERNAME, DESKTOP) as pg:
        yield pg


def _expect():
    return pytest.importorskip("playwright.sync_api").expect


def _study_id(db, kind: str) -> int:
    with db.read() as s:
        sid = s.scalar(select(Study.id).where(Study.kind == kind, Study.source.is_not(None)))
    if sid is None:  # made a lab copy by an earlier test of this module
        with db.read() as s:
            sid = s.scalar(select(Study.id).where(Study.kind == kind).order_by(Study.id))
    assert sid is not None
    return sid


def _api(base: str) -> contextlib.AbstractContextManager[httpx.Client]:
    return api_client(base, USERNAME)


def _shot(page, name: str) -> None:
    (ROOT / "test-artifacts").mkdir(exist_ok=True)
    page.screenshot(path=str(ROOT / "test-artifacts" / f"charts-{name}.png"), full_page=True)


# -- item 4: skipped trials ---------------------------------------------------------------------


@browser_test
def test_a_skipped_trial_reads_skipped_in_the_plan_the_progress_and_data_health(stack, page):
    expect = _expect()
    with _api(stack) as c:
        study = c.post("/api/studies", json={"name": "skips", "kind": "rbf_interpretation"})
        assert study.status_code == 201, study.text
        study_id = study.json()["id"]
        sid = c.post(f"/api/studies/{study_id}/participants", json={}).json()["session_id"]
        c.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"})
        r = c.post(
            f"/api/sessions/{sid}/actions",
            json={"kind": "skip", "trial": [1, 1], "reason": "robot arm fault"},
        )
        assert r.status_code == 200, r.text
        total = r.json()["progress"]["total"]
        code = r.json()["participant"]
        nxt = r.json()["step"]["trial"]
    page.goto(f"{stack}/sessions/{sid}")
    expect(page.locator("#progress")).to_have_text(f"0 done, 1 skipped of {total} trials")
    row = page.locator('#plan tr[data-trial="1-1"]')
    expect(row.locator("td").nth(3)).to_have_text("skipped: robot arm fault")
    current = f"{nxt['section_position']}-{nxt['trial_position']}"
    expect(page.locator(f'#plan tr[data-trial="{current}"] td').nth(3)).to_have_text("current")
    assert page.locator("#plan td", has_text=re.compile(r"^done$")).count() == 0
    _shot(page, "skipped-plan")

    page.goto(f"{stack}/studies/{study_id}")
    expect(page.locator("#participants tbody td").nth(2)).to_have_text(f"0 / {total} (1 skipped)")
    expect(page.locator("#health-skipped")).to_contain_text("skipped trials: 1")
    cells = page.locator("#skipped-trials tbody tr").first.locator("td")
    expect(cells).to_have_text([code, "1", re.compile(r"^normal"), "1", "robot arm fault"])
    _shot(page, "skipped-health")


# -- item 4: the episode's status ---------------------------------------------------------------


@browser_test
def test_an_excluded_episode_says_why_by_whom_and_when(stack, charts_db, page):
    expect = _expect()
    study_id = _study_id(charts_db, "hbf_collection")
    own_copy_of_published(charts_db, study_id, USERNAME)
    with charts_db.read() as s:
        eid = s.scalar(select(Episode.id).where(Episode.study_id == study_id).order_by(Episode.id))
    exclusions.exclude(charts_db, "episode", eid, "participant misunderstood the task", "dr-lee")
    page.goto(f"{stack}/episodes/{eid}")
    box = page.locator("#episode-status")
    expect(box).to_be_visible()
    expect(page.locator("#status-excluded")).to_contain_text(
        re.compile(
            r"Excluded from training and statistics: participant misunderstood the task"
            r" — by dr-lee, \d{4}-\d\d-\d\d \d\d:\d\d UTC"
        )
    )
    expect(page.locator("#content-hash")).to_have_text(re.compile(r"^[0-9a-f]{64}$"))
    _shot(page, "episode-excluded")
    with _api(stack) as c:
        st = c.get(f"/api/episodes/{eid}").json()["status"]
    assert st["excluded"]["reason"] == "participant misunderstood the task"
    assert st["excluded"]["by"] == "dr-lee" and st["incomplete"] is None


def _estopped_episode(db, steps: int) -> int:
    """A recording the e-stop ended after ``steps`` of the task's steps (as the controller
    leaves one: flushed steps, n_steps 0, no hash, flagged)."""
    study_id, trial_id = make_trial(db, "P-ESTOP01")
    add_member(db, study_id, USERNAME, "viewer")
    arrays = make_episode()
    with db.write() as s:
        ep = Episode(trial_id=trial_id, study_id=study_id, n_steps=0, incomplete=True,
                     flags=["estopped"], source="controller:test")  # fmt: skip
        s.add(ep)
        s.flush()
        for t in range(steps):
            s.add(Step(episode_id=ep.id, t=t, **{k: v[t].tolist() for k, v in arrays.items()}))
        return ep.id


@browser_test
def test_an_estopped_episode_says_it_is_incomplete_and_unhashed(stack, charts_db, page):
    from app.domain.tasks import get_task

    expect = _expect()
    eid = _estopped_episode(charts_db, 23)
    expected = get_task("fistbump").steps
    page.goto(f"{stack}/episodes/{eid}")
    expect(page.locator("#status-incomplete")).to_have_text(
        f"Incomplete: emergency stop — 23 of {expected} steps recorded."
    )
    expect(page.locator("#content-hash")).to_have_text("not hashed: incomplete recording")
    expect(page.get_by_text("sha256 None")).to_have_count(0)
    _shot(page, "episode-estopped")
    with _api(stack) as c:
        st = c.get(f"/api/episodes/{eid}").json()["status"]
    assert st["incomplete"] == {"reason": "emergency stop", "steps": 23, "expected_steps": expected}
    assert st["content_hash"] is None and st["hash_note"] == "not hashed: incomplete recording"


# -- item 11: charts ----------------------------------------------------------------------------

_GEOMETRY = """svg => {
  const r = (b) => ({x0: b.left, y0: b.top, x1: b.right, y1: b.bottom});
  const box = r(svg.getBoundingClientRect());
  const paths = [...svg.querySelectorAll('path.series')].map((p) => r(p.getBoundingClientRect()));
  const plot = r(svg.querySelector('rect.plot').getBoundingClientRect());
  const legend = [...svg.querySelectorAll('.legend-item text')].map((t) => ({
    name: t.textContent, ...r(t.getBoundingClientRect())}));
  return {box, paths, plot, legend};
}"""


def _hits(a: dict, b: dict) -> bool:
    return a["x0"] < b["x1"] and b["x0"] < a["x1"] and a["y0"] < b["y1"] and b["y0"] < a["y1"]


def _check_legend(geo: dict, names: list[str]) -> None:
    assert [x["name"] for x in geo["legend"]] == names
    for item in geo["legend"]:
        assert not _hits(item, geo["plot"]), f"{item['name']} is over the plot"
        for line in geo["paths"]:
            assert not _hits(item, line), f"{item['name']} covers a line"
        inside = geo["box"]
        assert inside["x0"] <= item["x0"] and item["x1"] <= inside["x1"] + 0.5, (
            f"{item['name']} cut"
        )
        assert item["y1"] <= inside["y1"] + 0.5, f"{item['name']} cut at the bottom"


@browser_test
def test_episode_charts_keep_every_legend_entry_visible_and_off_the_lines(stack, charts_db, page):
    from app.domain.tasks import get_task

    study_id = _study_id(charts_db, "evaluation")
    with charts_db.read() as s:
        eid = s.scalar(select(Episode.id).where(Episode.study_id == study_id).order_by(Episode.id))
    page.goto(f"{stack}/episodes/{eid}")
    charts = {c.get_attribute("aria-label"): c for c in page.locator("svg.chart").all()}
    _check_legend(
        charts["Human hand, robot base frame"].evaluate(_GEOMETRY), ["X (toward robot: lower)", "Y"]
    )
    _check_legend(
        charts["Robot joints"].evaluate(_GEOMETRY), list(get_task("fistbump").joint_names)
    )
    _shot(page, "episode-charts")
    # All 17 of Pepper's joints, as Chromium lays the chart out (real font metrics, not the
    # server's estimate).
    t = [i * 0.05 for i in range(60)]
    series = [(n, [0.05 * i + 0.002 * k for k in range(60)]) for i, n in enumerate(PEPPER_JOINTS)]
    page.set_content(
        svg.line_chart(series, t, "Robot joints", "time (s, nominal)", "rad", height=300)
    )
    _check_legend(page.locator("svg.chart").evaluate(_GEOMETRY), list(PEPPER_JOINTS))
    title = page.locator("svg.chart text.title").bounding_box()
    assert title is not None


def _rate_one_participant(db, study_id: int) -> str:
    """Likert ratings of one participant's normal and diversion runs of one RBF: n = 1 pair."""
    with db.read() as s:
        rows = s.execute(
            select(Episode.id, Section.condition, StudySession.id, Participant.code)
            .join(Episode.trial)
            .join(Section)
            .join(StudySession, Section.session_id == StudySession.id)
            .join(Participant, StudySession.participant_id == Participant.id)
            .where(Episode.study_id == study_id)
            .order_by(Participant.id, Episode.id)
        ).all()
    by: dict[tuple[str, str], tuple[int, int]] = {}
    for eid, cond, sess, code in rows:
        mode, _, rbf = cond.partition(":")
        by.setdefault((code, cond), (eid, sess))
        if mode == "diversion" and (code, f"normal:{rbf}") in by:
            (n_eid, n_sess), (d_eid, d_sess) = by[(code, f"normal:{rbf}")], (eid, sess)
            with db.write() as w:
                for e, sess_id, v in ((n_eid, n_sess, 4), (d_eid, d_sess, 2)):
                    w.add(Rating(session_id=sess_id, episode_id=e, item="performance", value=v,
                                 client_request_id=f"charts-{e}", source="import"))  # fmt: skip
            return rbf
    raise AssertionError("no participant with a normal and a diversion run of one RBF")


@browser_test
def test_results_charts_colour_conditions_word_empty_charts_and_hide_tests_below_min_n(
    stack, charts_db, page
):
    expect = _expect()
    rbf_study = _study_id(charts_db, "rbf_interpretation")
    # The published data has no ratings: the Likert chart is a sentence, the rest are drawn.
    page.goto(f"{stack}/studies/{rbf_study}/results")
    expect(page.locator(".chart-empty")).to_have_text(
        "Likert mean: normal vs diversion: No ratings yet"
    )
    expect(page.locator("svg.chart")).to_have_count(1)

    rbf = _rate_one_participant(charts_db, rbf_study)
    page.goto(f"{stack}/studies/{rbf_study}/results")
    chart = page.locator('svg.chart[aria-label="Likert mean: normal vs diversion"]')
    expect(chart).to_be_visible()
    fills = chart.locator("rect.bar").evaluate_all(
        "rs => rs.map(r => [r.querySelector('title').textContent.split(':')[0], r.getAttribute('fill')])"
    )
    fill = dict(fills)
    assert fill[f"{rbf} normal"] == svg.condition_colour("normal")
    assert fill[f"{rbf} diversion"] == svg.condition_colour("diversion") != fill[f"{rbf} normal"]
    legend = chart.locator(".legend-item text")
    expect(legend).to_have_text(["normal", "diversion"])
    # n = 1: no "Wilcoxon p = 1", the reason instead.
    row = page.locator("table.grid tbody tr", has=page.locator(f"td:text-is('{rbf}')")).first
    expect(row.locator(".stat-hidden")).to_have_text(
        f"not computed: n = 1, needs at least {MIN_PAIRS} pairs"
    )
    # n and the two means (SD undefined at n = 1); no t, p, d_z, Wilcoxon or power cells.
    expect(row.locator("td.num")).to_have_text(["1", "4 (n/a)", "2 (n/a)"])
    _shot(page, "results-rbf")

    # Evaluation: one colour per policy, the same in every chart; titles whole on the page.
    page.goto(f"{stack}/studies/{_study_id(charts_db, 'evaluation')}/results")
    policy_fill: dict[str, set[str]] = {}
    for c in page.locator("svg.chart").all():
        for label, colour in c.locator("rect.bar").evaluate_all(
            "rs => rs.map(r => [r.querySelector('title').textContent.split(':')[0], r.getAttribute('fill')])"
        ):
            policy_fill.setdefault(label, set()).add(colour)
        box, title = c.bounding_box(), c.locator("text.title").bounding_box()
        assert box and title and title["x"] + title["width"] <= box["x"] + box["width"] + 0.5
    assert set(policy_fill) == {"Wizard-of-Oz", "natural BC", "guided BC"}
    assert all(len(v) == 1 for v in policy_fill.values())
    assert len({next(iter(v)) for v in policy_fill.values()}) == 3
    expect(page.locator(".chart-empty")).to_have_text(["Likert mean by policy: No ratings yet"])
    _shot(page, "results-evaluation")


# -- make screenshots: its page timing ----------------------------------------------------------


def _screenshots_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "screenshots", ROOT / "scripts" / "screenshots.py"
    )
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_the_screenshot_script_times_pages_to_their_first_byte(stack, charts_db):
    script = _screenshots_script()
    study_id = _study_id(charts_db, "evaluation")
    with charts_db.read() as s:
        eid = s.scalar(select(Episode.id).where(Episode.study_id == study_id).order_by(Episode.id))
    paths = ["/", f"/episodes/{eid}"]
    with _api(stack) as c:
        timed = script.time_pages(c, paths, repeat=2)
    assert [(t.path, t.status) for t in timed] == [(p, 200) for p in paths]
    assert all(t.first_ms > 0 and t.warm_ms > 0 for t in timed)
    report = script.table(timed)
    over = [t.path for t in timed if t.warm_ms > script.BUDGET_MS or t.first_ms > script.BUDGET_MS]
    assert report.splitlines()[-1] == (
        f"over {script.BUDGET_MS:.0f} ms server time: " + (", ".join(over) or "none")
    )
    for t in timed:
        assert re.search(
            rf"^{re.escape(t.path)}\s+200\s+{t.first_ms:.0f}\s+{t.warm_ms:.0f}", report, re.M
        )
