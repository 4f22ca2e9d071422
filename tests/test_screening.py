"""Policy screening (issue #16, items 1, 2, 4): a BC policy replayed over recorded human streams
in the simulator, by the live loop, stored as simulated runs of a screening study of its own.

A *planted* policy, a known linear map from the state to the joints built into the Gaussian
MLP's own layers, gives a trajectory the test computes by hand (with the live loop's clamps and
speed limit applied to the expectation). The page test drives Debian's Chromium against the real
server (desktop viewport): the Screen form, the background job and the policy profile.
"""

from __future__ import annotations

import hashlib
import io
import re
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from sqlalchemy import func, select

from app.bc.policy import LoadedPolicy, PolicyConfig, StackedGaussianMLP, save_policy
from app.controller.screening import replay_policy
from app.domain.robots import pepper as kin
from app.domain.tasks import FISTBUMP
from app.services import screening
from app.services.analyses import AnalysisSettings, evaluation
from app.services.errors import Invalid, NotFound
from app.storage.db import Database
from app.storage.models import BCModel, Episode, Job, Study
from tests.conftest import (
    ROOT,
    TEST_PASSWORD,
    start_controller,
    start_server,
)

EVALUATION = 3  # the published evaluation study
HBF = 1  # the published HBF collection study
WINDOW = FISTBUMP.window
DESKTOP = {"width": 1280, "height": 900}
USERNAME = "screening-experimenter"
STEP_TIMEOUT_MS = 30_000


# -- a planted policy ---------------------------------------------------------------------------


def planted_map(seed: int = 0, scale: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """μ(s) = A s + b: small enough that, from the rest pose, every command stays inside the
    joint limits."""
    rng = np.random.default_rng(seed)
    return rng.uniform(-scale, scale, size=(FISTBUMP.action_dim, FISTBUMP.state_dim)), (
        kin.HOME_POSE.copy()
    )


def planted_policy(
    a: np.ndarray, b: np.ndarray, joint_names: tuple[str, ...] = FISTBUMP.joint_names
) -> LoadedPolicy:
    """A Gaussian MLP computing exactly A s + b as its mean: one hidden layer [I, −I] (ReLU
    keeps s⁺ and s⁻), an output layer [Aᵀ; −Aᵀ] + b, unsquashed, unnormalised, float64."""
    n_obs, n_act = a.shape[1], a.shape[0]
    cfg = PolicyConfig.for_task(
        FISTBUMP, hidden=(2 * n_obs,), squash_means=False, joint_names=joint_names
    )
    eye = np.eye(n_obs)
    w1 = np.concatenate([eye, -eye], axis=1)
    w2 = np.zeros((2 * n_obs, 2 * n_act))
    w2[:n_obs, :n_act] = a.T
    w2[n_obs:, :n_act] = -a.T
    b2 = np.concatenate([b, np.zeros(n_act)])
    flat = np.concatenate([w1.ravel(), np.zeros(2 * n_obs), w2.ravel(), b2])
    model = StackedGaussianMLP(
        cfg,
        torch.tensor(flat[None], dtype=torch.float64),
        torch.zeros(1, n_obs, dtype=torch.float64),
        torch.ones(1, n_obs, dtype=torch.float64),
    )
    return LoadedPolicy(model, {"window": WINDOW, "pad": "repeat_first", "label_offset": 1})


def expected_commands(a: np.ndarray, b: np.ndarray, obs: np.ndarray, dt: float) -> np.ndarray:
    """What the live loop must send: A s + b from the first pose, s padded before the episode
    start by repeating the first pose (the training rule), each clamped into the joint limits
    and to what the joint speeds allow in one period."""
    prev = kin.clamp(kin.HOME_POSE)
    step = kin.SPEED * dt
    padded = np.concatenate([np.repeat(obs[:1], WINDOW - 1, axis=0), obs])
    out = []
    for k in range(len(obs)):
        raw = a @ padded[k : k + WINDOW].reshape(-1) + b
        prev = np.clip(kin.clamp(raw), prev - step, prev + step)
        out.append(prev)
    return np.asarray(out)


def register(
    db: Database,
    policy: LoadedPolicy,
    folder: Path,
    study_id: int = HBF,
    dataset: str = "selection",
) -> int:
    """A BC model row for a planted policy's file, as training stores one."""
    folder.mkdir(parents=True, exist_ok=True)
    with db.write() as s:
        row = BCModel(
            study_id=study_id, name="planted linear map", dataset=dataset, seed=0,
            path="", file_sha256="",
        )  # fmt: skip
        s.add(row)
        s.flush()
        path = save_policy(folder / f"planted-{row.id}.pt", policy)
        row.path = str(path)
        row.file_sha256 = hashlib.sha256(path.read_bytes()).hexdigest()
        return row.id


def counts(db: Database) -> tuple[int, int, int]:
    with db.read() as s:
        return (
            int(s.scalar(select(func.count(Study.id))) or 0),
            int(s.scalar(select(func.count(Episode.id))) or 0),
            int(s.scalar(select(func.count(Job.id))) or 0),
        )


@pytest.fixture(scope="module")
def db(module_imported_db):
    return module_imported_db


@pytest.fixture(scope="module")
def planted(db, tmp_path_factory) -> tuple[int, np.ndarray, np.ndarray]:
    a, b = planted_map()
    return register(db, planted_policy(a, b), tmp_path_factory.mktemp("models")), a, b


@pytest.fixture(scope="module")
def screened(db, planted) -> dict:
    return screening.screen(db, [planted[0]], EVALUATION, actor="test")


# -- the known trajectory ------------------------------------------------------------------------


def test_a_planted_policy_gives_its_known_trajectory(db, planted, screened):
    """The stored simulated run of every Wizard-of-Oz stream is the planted map's trajectory:
    the commands (after the loop's clamps) to float64 rounding, and the simulated robot reaches
    each command by the next step (the map moves the arm slower than the joints' speeds)."""
    model_id, a, b = planted
    _, _, streams = screening.human_streams(db, EVALUATION)
    assert screened["n_streams"] == len(streams) == 16
    from app.storage.repo import episode_arrays

    for e in streams:
        eid = screened["episodes"][f"{model_id}:{e.info.id}"]
        with db.read() as s:
            run = episode_arrays(s, eid)
        obs = e.arrays["observation"]
        want = expected_commands(a, b, obs, e.info.step_period)
        np.testing.assert_allclose(run["command"], want, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run["observation"], obs, rtol=0, atol=0)
        np.testing.assert_allclose(run["joints"][1:], want[:-1], rtol=0, atol=1e-12)
        assert run["performer_joints"] is None


def test_the_clamps_are_the_live_loops(db):
    """A map far outside the joint range: every command is inside the limits and no step moves
    a joint faster than its speed limit allows, as on the robot."""
    _, _, streams = screening.human_streams(db, EVALUATION)
    a, b = planted_map(scale=5.0)
    e = streams[0]
    run = replay_policy(planted_policy(a, b), e.arrays["observation"], e.info.step_period)
    cmd = run.arrays()["command"]
    np.testing.assert_allclose(cmd, expected_commands(a, b, e.arrays["observation"], 0.05))
    lo, hi = (
        np.array([j.lower for j in FISTBUMP.joints]),
        np.array([j.upper for j in FISTBUMP.joints]),
    )
    assert np.all(cmd >= lo) and np.all(cmd <= hi)
    steps = np.abs(np.diff(np.vstack([kin.HOME_POSE, cmd]), axis=0))
    assert np.all(steps <= kin.SPEED * e.info.step_period + 1e-12)
    assert np.any(np.isclose(cmd, lo) | np.isclose(cmd, hi))  # the limits did bind


def test_screening_is_deterministic(db, planted, screened):
    again = screening.screen(db, [planted[0]], EVALUATION, actor="test")
    assert again["screening_id"] != screened["screening_id"]
    with db.read() as s:

        def hashes(p: dict) -> list[str | None]:
            return [s.get(Episode, i).content_hash for i in p["episodes"].values()]

        assert hashes(again) == hashes(screened)

    def values(p: dict) -> dict:
        # The undefined runs are named by their episode, which differs between the two.
        return {
            rid: {k: v for k, v in r.items() if k != "undefined"}
            | {"undefined": [u["reason"] for u in r["undefined"]]}
            for rid, r in p["rbf"].items()
        }

    assert values(again) == values(screened)
    assert again["e_imit"] == screened["e_imit"]


# -- what is stored, and where -------------------------------------------------------------------


def test_simulated_runs_live_in_a_screening_study_of_their_own(db, screened):
    sid = screened["screening_id"]
    with db.read() as s:
        st = s.get(Study, sid)
        assert screening.is_screening(st) and st.source.startswith(screening.SOURCE_PREFIX)
        eps = list(s.scalars(select(Episode).where(Episode.study_id == sid)))
        assert len(eps) == 16
        assert all(screening.SIMULATED_FLAG in e.flags and not e.incomplete for e in eps)
        assert all(e.content_hash for e in eps)
    # Stored as the recorder stores a run: the audit chain vouches for every row, each
    # episode matches its content hash.
    from app.services.verify import verify_database

    assert verify_database(db) == []
    # Every RBF of the profile has the recorded robot and the policy for the same participants.
    for r in screened["rbf"].values():
        assert set(r["reference"]["values"]) == set(screened["participants"])
        assert set(next(iter(r["models"].values()))["values"]) == set(screened["participants"])
    assert len(screened["participants"]) == 16


def test_simulated_runs_are_not_in_the_source_studys_results_or_exports(db, screened, imported_db):
    """The source study's results and export are those of a database never screened."""
    simulated = set(screened["episodes"].values())
    with db.read() as s:
        in_study = set(s.scalars(select(Episode.id).where(Episode.study_id == EVALUATION)))
    assert in_study and not in_study & simulated
    after = evaluation(db, EVALUATION, AnalysisSettings())
    pristine = evaluation(imported_db, EVALUATION, AnalysisSettings())
    assert after["rbf"] == pristine["rbf"]
    assert after["participants"] == pristine["participants"]
    from app.services.exporter import export_study

    def csv_text(d: Database) -> dict[str, str]:
        with zipfile.ZipFile(io.BytesIO(b"".join(export_study(d, EVALUATION, "csv")))) as z:
            return {n: z.read(n).decode() for n in z.namelist() if n.endswith("episodes.csv")}

    exported = csv_text(db)
    assert exported and exported == csv_text(imported_db)
    assert screening.SIMULATED_FLAG not in "".join(exported.values())


def test_a_lab_studys_screening_is_read_by_its_members_only(imported_db, tmp_path, client_for):
    """A screening of a lab study's streams is not published data: its members read it (as
    viewers: nobody may change it), a user outside the study gets 403 and does not see it."""
    from tests.conftest import login
    from tests.harness.members import own_copy_of_published

    own_copy_of_published(imported_db, EVALUATION, "test-experimenter", "owner")
    model = register(imported_db, planted_policy(*planted_map()), tmp_path)
    sid = screening.screen(imported_db, [model], EVALUATION, actor="test")["screening_id"]
    member = client_for(imported_db)
    stranger = client_for(imported_db, role=None)
    login(stranger, imported_db, username="stranger")
    assert member.get(f"/api/bc/screenings/{sid}").status_code == 200
    assert member.get(f"/bc/screenings/{sid}").status_code == 200
    r = stranger.get(f"/api/bc/screenings/{sid}")
    assert r.status_code == 403 and "not a member" in r.json()["detail"]
    assert stranger.get(f"/api/studies/{sid}").status_code == 403
    assert sid not in {st["id"] for st in stranger.get("/api/studies").json()}
    link = f"/bc/screenings/{sid}"
    assert link not in stranger.get("/bc").text and link in member.get("/bc").text


# -- the validation reproduce writes -------------------------------------------------------------


def test_the_validation_against_the_recorded_bc_runs(db, tmp_path):
    """results.json["screening"]: per RBF the agreement of predicted with recorded, the recorded
    test being the evaluation analysis's own, and the floor over every recorded BC run."""
    models = [
        register(db, planted_policy(*planted_map(seed)), tmp_path, dataset=ds)
        for seed, ds in ((1, "natural"), (2, "guided"))
    ]
    out = screening.validate_published(db, EVALUATION, models)
    recorded = evaluation(db, EVALUATION, AnalysisSettings())["rbf"]
    assert set(out["rbf"]) == {f.id for f in FISTBUMP.rbfs}
    for rid, v in out["rbf"].items():
        assert {"correlation", "mae", "between_sd", "same_conclusion"} <= set(v)
        for cond in ("natural_bc", "guided_bc"):
            mine = v["recorded_test"][cond]
            theirs = recorded[rid]["tests"][f"wizard_of_oz_vs_{cond}"]
            assert mine["t"] == pytest.approx(theirs["t"]) and mine["n"] == theirs["n"]
            assert set(v["predicted_test"][cond]) == {"t", "df", "p", "d_z", "n"}
        assert v["between_sd"] > 0
    floor = out["floor_joint_rmse"]
    assert floor["natural_bc"]["n_runs"] == floor["guided_bc"]["n_runs"] == 16
    assert floor["all"]["rmse_mean"] > 0 and floor["unit"] == "rad"
    cal = out["calibrated"]
    tracking = cal["tracking"]
    assert set(cal["rbf"]) == set(out["rbf"])
    # Fitted on the calibration half alone: the chosen speed is that half's smallest RMSE.
    tried = {t["tracking_speed"]: t for t in tracking["tried"]}
    best = min(tried.values(), key=lambda t: t["calibration"])
    assert tracking["tracking_speed"] == best["tracking_speed"]
    assert tried[1.0]["calibration"] == pytest.approx(tracking["rmse_full_speed"]["calibration"])
    assert set(tracking["calibration_participants"]).isdisjoint(tracking["held_out_participants"])
    for rid, v in cal["rbf"].items():  # the recorded side does not depend on the simulator
        for c in ("natural_bc", "guided_bc"):
            assert v["recorded_test"][c] == out["rbf"][rid]["recorded_test"][c]
    with db.read() as s:
        sc = s.get(Study, cal["screening_id"]).config["screening"]
    assert sc["tracking_speed"] == tracking["tracking_speed"]


def test_tracking_calibration_recovers_a_planted_speed(db, tmp_path):
    """Recorded runs made by a planted policy in an arm tracking at 0.4 of its speed limits:
    the calibration finds 0.4, where the replay is the recorded run exactly, and the held-out
    half confirms it."""
    import dataclasses

    policy = planted_policy(*planted_map(3, scale=2.0))
    mid = register(db, policy, tmp_path, dataset="natural")
    _, _, streams = screening.human_streams(db, EVALUATION)
    runs = {}
    for e in streams:
        sim = replay_policy(policy, e.arrays["observation"], e.info.step_period, mid, None, 0.4)
        arrays = {**e.arrays, "joints": sim.arrays()["joints"]}
        runs[e.label] = dataclasses.replace(e, arrays=arrays)
    out = screening.calibrate_tracking(db, {"natural": [mid]}, {"natural_bc": runs})
    assert out["tracking_speed"] == 0.4
    assert out["rmse_fitted"]["calibration"] == pytest.approx(0, abs=1e-12)
    assert out["rmse_fitted"]["held_out"] == pytest.approx(0, abs=1e-12)
    assert out["rmse_full_speed"]["held_out"] > 0.01 and out["improves_held_out"]


def test_a_slower_tracking_arm_moves_no_joint_faster_than_it_allows(db):
    """tracking_speed f: no simulated joint moves more than f × its speed limit per period, and
    a far command is followed at exactly that rate while it is far."""
    _, _, streams = screening.human_streams(db, EVALUATION)
    e = streams[0]
    policy = planted_policy(*planted_map(scale=5.0))
    dt = e.info.step_period
    full = replay_policy(policy, e.arrays["observation"], dt).arrays()["joints"]
    for f in (0.5, 0.2):
        joints = replay_policy(policy, e.arrays["observation"], dt, tracking_speed=f).arrays()[
            "joints"
        ]
        steps = np.abs(np.diff(joints, axis=0))
        # The simulator ticks every 20 ms, so one 50-ms period holds 2 or 3 ticks.
        assert np.all(steps <= f * kin.SPEED * 0.06 + 1e-12)
        assert np.max(steps / kin.SPEED) >= f * 0.04 - 1e-12
        assert not np.allclose(joints, full)
    for bad in (0.0, 1.5, -1.0):
        with pytest.raises(ValueError, match="tracking_speed"):
            replay_policy(policy, e.arrays["observation"], dt, tracking_speed=bad)


# -- bad input: 4xx / exit 2, nothing stored -----------------------------------------------------


def _cli(capsys, *argv: str) -> tuple[int, str]:
    from app import cli

    rc = cli.main(["screen", *argv])
    return rc, capsys.readouterr().err.strip()


def wrong_models_and_empty_study(db, tmp_path) -> tuple[int, int, int]:
    """The bad inputs of the screening and refinement commands: a model driving another joint
    set, a model of another task, and an evaluation study with no human streams (their ids)."""
    other_joints = register(
        db,
        planted_policy(
            *planted_map(), joint_names=tuple(f"L{n[1:]}" for n in FISTBUMP.joint_names)
        ),
        tmp_path,
    )
    with db.write() as s:
        other = Study(name="a handshake study", kind="hbf_collection", task="handshake", config={})
        empty = Study(name="no streams yet", kind="evaluation", config={})
        s.add_all([other, empty])
        s.flush()
        other_id, empty_id = other.id, empty.id
    other_task = register(db, planted_policy(*planted_map()), tmp_path, study_id=other_id)
    return other_joints, other_task, empty_id


def test_bad_input_is_refused_and_nothing_is_stored(db, planted, tmp_path, capsys, cli_env):
    other_joints, other_task, empty_id = wrong_models_and_empty_study(db, tmp_path)
    before = counts(db)
    cases = [
        ((str(planted[0]), "--against", "999999"), "study 999999 not found"),
        (("999999", "--against", str(EVALUATION)), "model 999999 not found"),
        ((str(planted[0]), "--against", str(empty_id)), "no human streams"),
        ((str(other_joints), "--against", str(EVALUATION)), "drives the joints LShoulderPitch"),
        ((str(other_task), "--against", str(EVALUATION)), "trained for the task 'handshake'"),
    ]
    for argv, message in cases:
        rc, err = _cli(capsys, *argv)
        assert rc == 2, argv
        assert message in err and err.startswith("error:") and "\n" not in err, err
    for bad in ("0", "1.5", "x", "nan"):
        rc, err = _cli(
            capsys, str(planted[0]), "--against", str(EVALUATION), "--tracking-speed", bad
        )
        assert rc == 2 and "tracking-speed" in err.replace("_", "-") and "\n" not in err, err
    assert counts(db) == before
    with pytest.raises(NotFound):
        screening.screen(db, [planted[0]], 999999)
    with pytest.raises(Invalid, match="no human streams"):
        screening.screen(db, [planted[0]], empty_id)
    assert counts(db) == before


def test_the_cli_prints_the_profile(db, planted, capsys, cli_env):
    from app import cli

    before = counts(db)
    assert cli.main(["screen", str(planted[0]), "--against", str(EVALUATION)]) == 0
    out = capsys.readouterr().out
    assert "16 wizard_of_oz streams" in out
    for rbf in FISTBUMP.rbfs:
        assert re.search(rf"^{rbf.id}\s", out, re.M)
    assert counts(db)[0] == before[0] + 1


def test_the_api_refuses_bad_requests_before_queueing(db, planted, client_for):
    c = client_for(db)
    before = counts(db)
    r = c.post("/api/bc/screenings", json={"model_ids": [999999], "study_id": EVALUATION})
    assert r.status_code == 404 and "model 999999 not found" in r.json()["detail"]
    r = c.post("/api/bc/screenings", json={"model_ids": [planted[0]], "study_id": 2})
    assert r.status_code == 422 and "no default human streams" in r.json()["detail"]
    for bad in (0, 1.5, "x"):
        r = c.post(
            "/api/bc/screenings",
            json={"model_ids": [planted[0]], "study_id": EVALUATION, "tracking_speed": bad},
        )
        assert r.status_code == 422 and "tracking_speed" in str(r.json()["detail"]), r.json()
    assert counts(db) == before
    r = c.get("/api/bc/screenings/999999")
    assert r.status_code == 404


def test_the_screen_form_refuses_a_bad_tracking_speed(db, planted, client_for):
    """The BC page's form: a tracking speed outside (0, 1] comes back as a field error on the
    page, the other fields kept, and nothing is queued."""
    c = client_for(db)
    before = counts(db)
    for bad in ("0", "2", "fast"):
        r = c.post(
            "/bc/screen",
            data={
                "model_ids": [str(planted[0])],
                "study_id": str(EVALUATION),
                "tracking_speed": bad,
                "csrf_token": c.cookies["csrf_token"],
            },
            follow_redirects=False,
        )
        assert r.status_code == 422, r.status_code  # the page again, with the field's error
        assert 'id="error-tracking_speed"' in r.text and "tracking_speed must be" in r.text
        assert f'name="tracking_speed" inputmode="decimal" size="5" value="{bad}"' in r.text
    assert counts(db) == before


def test_the_json_twin(db, screened, client_for):
    c = client_for(db)
    r = c.get(f"/api/bc/screenings/{screened['screening_id']}")
    assert r.status_code == 200
    body = r.json()
    assert body["participants"] == screened["participants"]
    assert set(body["rbf"]) == {f.id for f in FISTBUMP.rbfs}


# -- the page, in Chromium -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def stack(db, planted, tmp_path_factory) -> Iterator[str]:
    from app.web.auth import create_user

    create_user(db, USERNAME, TEST_PASSWORD, "experimenter", actor="test")
    with (
        start_controller(db.url) as ctl,
        start_server(db.url, ctl, tmp_path_factory.mktemp("screening") / "var") as base,
    ):
        yield base


@pytest.fixture(scope="module")
def browser(stack):
    from tests.harness.browser import chromium

    with chromium() as b:
        yield b


@pytest.fixture
def page(stack, browser):
    from tests.harness.browser import logged_in_page

    with logged_in_page(browser, stack, USERNAME, DESKTOP, STEP_TIMEOUT_MS) as pg:
        yield pg


def _shot(page, name: str) -> None:
    (ROOT / "test-artifacts").mkdir(exist_ok=True)
    page.screenshot(path=str(ROOT / "test-artifacts" / f"screening-{name}.png"), full_page=True)


@pytest.mark.browser
def test_screen_from_the_bc_page_and_read_the_profile(stack, page, planted):
    expect = pytest.importorskip("playwright.sync_api").expect
    model_id = planted[0]
    page.goto(stack + "/bc")
    form = page.locator("#screen-form")
    # Nothing ticked: the error stands next to the models, the study choice is kept.
    form.get_by_role("button", name="Screen (background job)").click()
    expect(page.locator("#error-model_ids")).to_contain_text("Tick at least one model")
    _shot(page, "bc-form-error")
    form.locator(f'input[name="model_ids"][value="{model_id}"]').check()
    # An arm that tracks at half its speed limits, as a lab whose robot is slower would ask.
    form.locator('input[name="tracking_speed"]').fill("0.5")
    form.get_by_role("button", name="Screen (background job)").click()
    row = page.locator("#jobs tr", has=page.locator("small", has_text="screen")).first
    expect(row).to_contain_text(f"models {model_id} on study {EVALUATION}")
    # The worker process replays the streams; the page follows the job (static/bc.js reloads
    # it when the job ends) and the row then links the profile.
    link = page.locator("#jobs a", has_text="profile").first
    expect(link).to_be_visible(timeout=90_000)
    link.click()
    expect(page.locator("h1")).to_have_text("Policy profile")
    expect(page.locator("#screening-summary")).to_contain_text("16 recorded wizard of oz")
    expect(page.locator("#screening-caveat")).to_contain_text("reacted to the robot they met")
    expect(page.locator("#screening-tracking")).to_have_text("0.5")
    rows = page.locator("#profile-table tbody tr")
    expect(rows).to_have_count(len(FISTBUMP.rbfs))
    expect(page.locator("#profile-table thead")).to_contain_text(f"#{model_id} planted linear map")
    # Per participant: 16 dots per column (recorded robot and the model) where the RBF is defined.
    dots = page.locator('#profile-charts figure[data-rbf="RBF-4"] circle.dot')
    expect(dots).to_have_count(2 * 16)
    expect(page.locator("#profile-eimit tbody tr")).to_have_count(1)
    _shot(page, "profile")
    width = page.evaluate("document.documentElement.scrollWidth")
    assert width <= DESKTOP["width"], "the profile scrolls sideways at 1280 px"
    page.goto(stack + "/bc")
    expect(page.locator("#screenings a").first).to_be_visible()
