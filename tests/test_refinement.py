"""RBF-aware refinement (issue #16, item 3): a BC policy refined toward the Wizard-of-Oz robot's
screened RBFs by a run-time time-scaling of its reach (``time_scale``) or by weighting its
demonstrations by their RBF distance to the target (``weighting``).

The parent is a natural BC model trained for a few epochs on the published HBF study: enough to
reach toward the person in the simulator (its screened RBF-2 is defined on most streams), and a
few seconds to train. Targets are *planted* (a fraction of the parent's own screened reach
velocity), so the test knows which way and how far the refinement must move.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import markupsafe
import numpy as np
import pytest
from sqlalchemy import func, select

from app.bc.refine import (
    REACH_TIME_SCALE,
    RUN_TIME,
    ReachTimeScale,
    apply_reach_time_scale,
    reach_time_scale,
)
from app.controller.modes import PolicyMode, make_mode
from app.controller.screening import replay_policy
from app.domain.robots import pepper as kin
from app.domain.tasks import FISTBUMP
from app.services import bc_jobs, refinement, screening
from app.services.analyses import AnalysisSettings
from app.services.errors import Invalid
from app.storage.db import Database
from app.storage.models import BCModel, Episode, Study
from tests.conftest import (
    ROOT,
    TEST_PASSWORD,
    start_controller,
    start_server,
)
from tests.test_screening import (
    wrong_models_and_empty_study,
)

EVALUATION = 3  # the published evaluation study
HBF = 1  # the published HBF collection study
RBF_IDS = [f.id for f in FISTBUMP.rbfs]
EPOCHS = 20  # enough for the policy to reach in the simulator; seconds to train
PLANTED_FRACTION = 0.6  # the planted target: 60 % of the parent's own screened reach velocity
SETTINGS = AnalysisSettings()


def counts(db: Database) -> tuple[int, int, int]:
    with db.read() as s:
        return (
            int(s.scalar(select(func.count(BCModel.id))) or 0),
            int(s.scalar(select(func.count(Study.id))) or 0),
            int(s.scalar(select(func.count(Episode.id))) or 0),
        )


@pytest.fixture(scope="module")
def db(module_imported_db):
    return module_imported_db


@pytest.fixture(scope="module")
def parent(db, tmp_path_factory) -> int:
    out = tmp_path_factory.mktemp("models")
    return bc_jobs.train_and_store(db, HBF, ["natural"], [0], epochs=EPOCHS, out_dir=out)[0]


@pytest.fixture(scope="module")
def streams(db):
    return screening.human_streams(db, EVALUATION)[2]


@pytest.fixture(scope="module")
def before(db, parent, streams) -> dict:
    policy = bc_jobs.load_model(db, parent)
    return refinement.simulated_values(policy, streams, "fistbump", RBF_IDS, SETTINGS)


def _mean_change(a: dict, b: dict) -> tuple[float, int]:
    d = [b[w] - a[w] for w in a if a[w] is not None and b.get(w) is not None]
    return float(np.mean(d)), len(d)


# -- the run-time time-scale -------------------------------------------------------------------


def test_scale_one_is_the_unrefined_policy(db, parent, streams):
    """s = 1 commands μ itself at every step: the live loop's run is the parent's, exactly."""
    policy = bc_jobs.load_model(db, parent)
    mus = np.random.default_rng(0).uniform(-0.5, 0.5, (40, 6)) + kin.HOME_POSE
    np.testing.assert_array_equal(apply_reach_time_scale(mus, 1.0), mus)
    obs = streams[0].arrays["observation"]
    a = replay_policy(policy, obs).arrays()
    b = replay_policy(refinement._with_run_time(policy, 1.0), obs).arrays()
    np.testing.assert_array_equal(a["command"], b["command"])


def test_a_slowed_reach_takes_longer_and_arrives_at_the_same_hold():
    """A jump from rest to a reach pose held still (the policy's first μ already out): with s
    the arm moves at s times its joint speed limit and the playback at s steps per step, so the
    commanded hand covers the same path in 1/s as many steps as the slower of the two needs,
    then sits exactly on the policy's hold."""
    reach = kin.HOME_POSE + np.array([-1.0, 0.0, 0.0, -0.3, 0.0, 0.0])
    mus = np.vstack([reach] * 60)
    dt = FISTBUMP.step_period
    for s in (0.5, 0.25):
        cmd = apply_reach_time_scale(mus, s, period_s=dt)
        d = np.linalg.norm(kin.hand_pose(cmd)[0] - kin.hand_pose(kin.HOME_POSE)[0], axis=1)
        far = np.linalg.norm(kin.hand_pose(reach)[0] - kin.hand_pose(kin.HOME_POSE)[0])
        arrive = int(np.argmax(d >= far - 1e-9))
        joint_steps = np.max(np.abs(reach - kin.HOME_POSE) / (s * kin.SPEED * dt))
        # Step 0 is already one step of the way.
        assert arrive == max(round(1 / s), int(np.ceil(joint_steps - 1e-9))) - 1
        unslowed = np.max(np.abs(reach - kin.HOME_POSE) / (kin.SPEED * dt))
        assert arrive >= int(np.ceil(unslowed / s - 1e-9)) - 1  # the arm's speed, scaled by s
        assert np.all(np.diff(d[: arrive + 1]) > 0)  # a steady reach, no jump
        np.testing.assert_allclose(cmd[arrive:], mus[arrive:])


def test_bad_scales_are_refused():
    for bad in (0.0, -0.5, 1.5):
        with pytest.raises(ValueError, match="reach_time_scale"):
            ReachTimeScale(bad)
        with pytest.raises(ValueError, match="reach_time_scale"):
            reach_time_scale({RUN_TIME: {REACH_TIME_SCALE: bad}})
    assert reach_time_scale({}) is None


def _on_timeline(cmd: np.ndarray, timeline: np.ndarray) -> float:
    """The largest joint distance (rad) from ``cmd`` to the nearest point of the polyline
    through ``timeline``'s poses in order: 0 when ``cmd`` is one of them or lies between two
    consecutive ones."""
    best = np.inf
    for a, b in zip(timeline[:-1], timeline[1:], strict=True):
        d = b - a
        nn = float(d @ d)
        f = 0.0 if nn == 0.0 else float(np.clip((cmd - a) @ d / nn, 0.0, 1.0))
        best = min(best, float(np.abs(a + f * d - cmd).max()))
    return best


@pytest.mark.slow
def test_time_scaling_toward_a_planted_target_moves_rbf2(db, parent, streams, before):
    """Target: 60 % of the parent's own screened RBF-2 per participant. Calibrated on half the
    participants, the refined policy's RBF-2 moves down by at least half the planted change on
    the mean, and its held-out gap is smaller than the parent's.

    What the time-scale keeps, checked on every stream with the controller's BC mode: its μ are
    the parent's (the state is the human's poses only); after the step the reach ends in, every
    command is one of the parent's own poses or lies between two consecutive ones (the hold is
    played back, never invented), and the lag the slowed reach built up is won back at 1/s steps per step,
    so the run is on μ_t itself again within lag / (1/s - 1) steps.

    What is not asserted, and why: the hold-based RBFs (RBF-3 hold offset, RBF-5 fist
    orientation) average over the steps the segmentation calls the robot's hold, and a reach
    slowed below the robot hand's still speed (1 cm per step) is partly segmented as hold, so
    they can move with s (by 0.08 rad on the mean for RBF-5 with one machine's 20-epoch
    parent, within 0.05 rad with another's); the timing RBFs move because a slower reach
    arrives later."""
    policy = bc_jobs.load_model(db, parent)
    target = {w: None if v is None else PLANTED_FRACTION * v for w, v in before["RBF-2"].items()}
    calib, held = refinement.split_participants(list(target))
    assert set(calib).isdisjoint(held) and len(calib) == len(held) == 8
    cal = refinement.calibrate_time_scale(policy, streams, "fistbump", target, calib, SETTINGS)
    s = cal["reach_time_scale"]
    assert 0 < s < 1 and abs(cal["calibration_gap"]) < abs(cal["tried"][0]["gap"])
    refined = refinement._with_run_time(policy, s)
    after = refinement.simulated_values(refined, streams, "fistbump", RBF_IDS, SETTINGS)
    change, n = _mean_change(before["RBF-2"], after["RBF-2"])
    planted = float(np.mean([v * (PLANTED_FRACTION - 1) for v in before["RBF-2"].values() if v]))
    assert n >= 12 and change < planted / 2 < 0
    gap_before = refinement._gap(before["RBF-2"], target, held)
    gap_after = refinement._gap(after["RBF-2"], target, held)
    assert abs(gap_after) < abs(gap_before)

    caught_up = 0
    for e in streams:
        obs = e.arrays["observation"]
        window = policy.state_window()
        mu = np.asarray([policy.act(window.push(pose)) for pose in obs], dtype=np.float64)
        live = PolicyMode(refined)  # what the controller's bc mode runs
        ts = ReachTimeScale(s, period_s=e.info.step_period)
        timeline = np.vstack([kin.HOME_POSE, mu])
        over_at = lag = None
        for t, (pose, m) in enumerate(zip(obs, mu, strict=True)):
            cmd = ts.step(m)
            np.testing.assert_allclose(live.command(pose, None, None), cmd, rtol=0, atol=1e-12)
            assert ts.tau <= t + 1  # never ahead of the policy
            if not ts.reach_over:
                continue
            if over_at is None:
                # This step's command was still the reach's (clamped to the slowed speed).
                over_at, lag = t, (t + 1) - ts.tau
                continue
            assert _on_timeline(cmd, timeline[: t + 2]) < 1e-9, (e.label, t)
            if ts.tau == t + 1:
                np.testing.assert_array_equal(cmd, m)
        if over_at is not None and over_at + np.ceil(lag / (1 / s - 1)) + 1 < len(mu):
            assert ts.tau == len(mu), e.label
            caught_up += 1
    assert caught_up >= len(streams) // 2  # most streams have a reach that ends


def test_a_reach_already_slower_than_the_target_is_not_slowed(db, parent, streams, before):
    """A target reliably faster than the policy (its own RBF-2 doubled): time-scaling can only
    slow a reach, so s stays 1 and the card says so; nothing but s = 1 is simulated."""
    policy = bc_jobs.load_model(db, parent)
    fast = {w: None if v is None else 2.0 * v for w, v in before["RBF-2"].items()}
    calib, _ = refinement.split_participants(list(fast))
    cal = refinement.calibrate_time_scale(policy, streams, "fistbump", fast, calib, SETTINGS)
    assert cal["reach_time_scale"] == 1.0 and cal["gap_test"]["reliable"]
    assert cal["calibration_gap"] < 0 and "already slower than the target" in cal["not_refined"]
    assert len(cal["tried"]) == 1


def test_the_tracking_speed_is_the_simulated_arms(db, parent, streams):
    """Calibration and screening of a refinement run in the arm the request names: at a lower
    tracking speed the same policy's screened reach is slower, per participant on average."""
    policy = bc_jobs.load_model(db, parent)
    full = refinement.simulated_values(policy, streams, "fistbump", ["RBF-2"], SETTINGS)
    slow = refinement.simulated_values(policy, streams, "fistbump", ["RBF-2"], SETTINGS, 0.2)
    change, n = _mean_change(full["RBF-2"], slow["RBF-2"])
    assert n >= 8 and change < 0


def test_no_reliable_gap_is_not_refined(db, parent, streams, before):
    """A target the calibration half cannot tell from the policy (its own values, and the same
    plus a zero-mean jitter) leaves the reach at its own speed (s = 1) and says why; the
    significance is scipy's paired t-test on the same pairs."""
    from scipy import stats

    policy = bc_jobs.load_model(db, parent)
    own = dict(before["RBF-2"])
    calib, _ = refinement.split_participants(list(own))
    cal = refinement.calibrate_time_scale(policy, streams, "fistbump", own, calib, SETTINGS)
    assert cal["reach_time_scale"] == 1.0 and "no reliable RBF-2 gap" in cal["not_refined"]
    assert len(cal["tried"]) == 1  # nothing else was simulated
    rng = np.random.default_rng(1)
    jitter = {w: None if v is None else v + rng.normal(0, 0.01) for w, v in own.items()}
    test = refinement.gap_test(own, jitter, calib, 0.05)
    pairs = [(own[w], jitter[w]) for w in calib if own[w] is not None]
    want = stats.ttest_rel(*np.asarray(pairs).T)
    assert test["p"] == pytest.approx(want.pvalue) and test["reliable"] is bool(want.pvalue < 0.05)
    far = {w: None if v is None else 0.5 * v for w, v in own.items()}
    assert refinement.gap_test(own, far, calib, 0.05)["reliable"] is True


@pytest.fixture(scope="module")
def time_scaled(db, parent) -> dict:
    return refinement.refine(db, parent, EVALUATION, "time_scale", ["RBF-2"], actor="test")


def test_a_refined_model_is_a_model_like_the_others(db, parent, time_scaled):
    """File + row + card (parent, method, parameters, target); the file's metadata carries the
    run-time parameter; a screening of parent and refined model is stored."""
    mid = time_scaled["model_id"]
    with db.read() as s:
        row, p = s.get(BCModel, mid), s.get(BCModel, parent)
        card = row.hyperparameters["refinement"]
        assert row.study_id == p.study_id and row.dataset == p.dataset and row.seed == p.seed
    assert card["parent_model_id"] == parent and card["method"] == "time_scale"
    assert card["target"]["rbfs"] == ["RBF-2"] and card["target"]["study_id"] == EVALUATION
    assert card["target"]["condition"] == "wizard_of_oz"
    s_ = card["parameters"]["reach_time_scale"]
    assert s_ == time_scaled["parameters"]["reach_time_scale"]
    loaded = bc_jobs.load_model(db, mid)  # checks the file against its sha256
    assert reach_time_scale(loaded.metadata) == s_
    assert loaded.metadata["refinement"]["parent_model_id"] == parent
    assert Path(row.path).is_file()
    for key in ("rbf_gap_before", "rbf_gap_after"):
        assert set(time_scaled[key]) == set(RBF_IDS)
    assert time_scaled["e_imit_before"] > 0 and time_scaled["e_imit_after"] > 0
    assert time_scaled["train_seconds"] > 0
    profile = screening.get_profile(db, time_scaled["screening_id"])
    assert [m["id"] for m in profile["models"]] == [parent, mid]
    # The gap reported is the stored profile's: policy minus Wizard-of-Oz, over participants.
    assert time_scaled["rbf_gap_after"]["RBF-2"] == pytest.approx(
        profile["rbf"]["RBF-2"]["models"][str(mid)]["gap_mean"]
    )


def test_a_refined_model_loads_and_runs_in_the_live_loop(db, time_scaled, streams):
    """The controller's mode for ``bc:ID`` (the loader as the controller calls it) applies the
    refined model's time-scale: its commands are the parent's μ played back by
    ReachTimeScale from the first pose (the window padded as in training)."""
    mid = time_scaled["model_id"]
    mode = make_mode(f"bc:{mid}", policy_loader=lambda i: bc_jobs.load_model(db, i))
    s = time_scaled["parameters"]["reach_time_scale"]
    assert mode.info()["reach_time_scale"] == s
    obs = streams[1].arrays["observation"]
    policy = bc_jobs.load_model(db, mid)
    window = policy.state_window()
    mus = []
    for pose in obs:
        mus.append(policy.act(window.push(pose)))
    want = apply_reach_time_scale(np.asarray(mus), s)
    got = [mode.command(p, None, None) for p in obs]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # The live loop with a FakeClock (what screening runs) executes them, clamped.
    run = replay_policy(policy, obs, model_id=mid)
    assert run.result.mode_info["reach_time_scale"] == s
    assert len(run.rows) == len(obs)


def test_a_refined_model_can_run_in_an_evaluation_study(db, time_scaled):
    """A time-scaled model keeps its parent's dataset, so it fills that policy slot of an
    evaluation study's design (the parent here is natural BC)."""
    from app.domain.study import StudyConfig
    from app.services.runner import design_problems

    with db.read() as s:
        assert s.get(BCModel, time_scaled["model_id"]).dataset == "natural"
        ok = StudyConfig(models={"natural": time_scaled["model_id"]})
        assert design_problems(s, "evaluation", ok, complete=False) == {}
        wrong = StudyConfig(models={"guided": time_scaled["model_id"]})
        assert (
            "natural demonstrations"
            in design_problems(s, "evaluation", wrong, False)["guided_model"]
        )


def test_the_bc_page_says_how_a_model_was_refined(db, parent, time_scaled, client_for):
    """The refined model's card on /bc names its parent, method, target and parameter."""
    mid = time_scaled["model_id"]
    page = client_for(db).get("/bc")
    assert page.status_code == 200
    card = page.text.split(f'id="model-{mid}"')[1].split("</article>")[0]
    assert f"<b>Refined</b> from model #{parent} by time-scale toward the Wizard-of-Oz" in card
    assert "RBF-2 in Fist-bump BC evaluation (published):" in card
    s = time_scaled["parameters"]["reach_time_scale"]
    reason = time_scaled["calibration"].get("not_refined")
    if reason:  # the parent's reach is no faster than the target's: the card says why
        assert s == 1.0 and "not slowed:" in card and str(markupsafe.escape(reason)) in card
    else:
        assert f"reach played back at {s:.3f}× speed" in card
    parent_card = page.text.split(f'id="model-{parent}"')[1].split("</article>")[0]
    assert "Refined" not in parent_card


@pytest.mark.slow
def test_refinement_is_deterministic(db, parent, time_scaled):
    again = refinement.refine(db, parent, EVALUATION, "time_scale", ["RBF-2"], actor="test")
    assert again["model_id"] != time_scaled["model_id"]
    for key in ("parameters", "rbf_gap_before", "rbf_gap_after", "e_imit_after"):
        assert again[key] == time_scaled[key], key


# -- demonstration weighting -------------------------------------------------------------------


def test_the_weighting_kernel():
    """w = exp(−½ z²), z the distance to the target in SDs of the demonstrations; 0 where the
    RBF is undefined."""
    demos = [{"RBF-2": v} for v in (1.0, 2.0, 3.0, None)]
    w = refinement.demonstration_weights(demos, {"RBF-2": 2.0})
    np.testing.assert_allclose(w, [np.exp(-0.5), 1.0, np.exp(-0.5), 0.0])
    with pytest.raises(Invalid, match="does not vary"):
        refinement.demonstration_weights([{"RBF-2": 1.0}] * 3, {"RBF-2": 1.0})


@pytest.mark.slow
def test_weighting_retrains_on_demonstrations_near_the_target(db, parent):
    """A retrained model whose card lists each demonstration's RBF-2 and weight; the closest
    demonstration weighs most; two runs give the same weights (same seed, same draws)."""
    out = refinement.refine(db, parent, EVALUATION, "weighting", ["RBF-2"], actor="test")
    with db.read() as s:
        row = s.get(BCModel, out["model_id"])
        card = row.hyperparameters["refinement"]
        assert row.dataset == "selection" and len(row.loss_curve) == EPOCHS
    demos = card["weights"]["per_demonstration"]
    target = card["target"]["values"]["RBF-2"]
    defined = [d for d in demos if d["RBF-2"] is not None]
    closest = min(defined, key=lambda d: abs(d["RBF-2"] - target))
    assert closest["weight"] == max(d["weight"] for d in demos)
    assert 1 < card["weights"]["effective_n"] <= len(demos)
    assert out["train_seconds"] > 0 and out["e_imit_after"] > 0
    again = refinement.refine(db, parent, EVALUATION, "weighting", ["RBF-2"], actor="test")
    with db.read() as s:
        row2 = s.get(BCModel, again["model_id"])
        assert row2.dataset_snapshot == row.dataset_snapshot
        assert row2.loss_curve == row.loss_curve
    assert again["rbf_gap_after"] == out["rbf_gap_after"]


# -- bad input: exit 2, one line, nothing stored -----------------------------------------------


def test_bad_input_is_refused_and_nothing_is_stored(db, parent, tmp_path, capsys, cli_env):
    from app import cli

    other_joints, other_task, empty_id = wrong_models_and_empty_study(db, tmp_path)
    before = counts(db)
    m, ev = str(parent), str(EVALUATION)
    cases = [
        ((m, "--method", "time_scale", "--against", str(empty_id)), "no human streams"),
        ((str(other_joints), "--method", "weighting", "--against", ev), "drives the joints L"),
        ((str(other_task), "--method", "time_scale", "--against", ev), "trained for the task"),
        ((m, "--method", "time_scale", "--against", ev, "--rbf", "RBF-9"), "does not define RBF-9"),
        ((m, "--method", "weighting", "--against", ev, "--rbf", "HBF-1"), "does not define HBF-1"),
        ((m, "--method", "time_scale", "--against", ev, "--rbf", "RBF-3"), "RBF-2 (reach"),
        ((m, "--method", "faster", "--against", ev), "unknown method 'faster'"),
        (("999999", "--method", "time_scale", "--against", ev), "model 999999 not found"),
        ((m, "--method", "time_scale", "--against", "x"), "are ids"),
        ((m, "--method", "time_scale", "--against", ev, "--influential-from", ev), "not an RBF"),
        ((m, "--method", "time_scale", "--against", ev, "--tracking-speed", "0"), "in (0, 1]"),
        ((m, "--method", "weighting", "--against", ev, "--tracking-speed", "x"), "a fraction"),
    ]
    for argv, message in cases:
        rc = cli.main(["refine", *argv])
        err = capsys.readouterr().err.strip()
        assert rc == 2, argv
        assert message in err and err.startswith("error:") and "\n" not in err, err
    assert counts(db) == before


@pytest.mark.slow
def test_the_cli_prints_the_comparison(db, parent, capsys, cli_env, tmp_path):
    from app import cli

    before = counts(db)
    out_json = tmp_path / "refine.json"
    argv = ["refine", str(parent), "--method", "time_scale", "--against", str(EVALUATION)]
    assert cli.main([*argv, "--json", str(out_json)]) == 0
    out = capsys.readouterr().out
    assert "refined by time_scale toward RBF-2" in out
    for rid in RBF_IDS:
        assert f"\n{rid} " in out
    assert "e_imit" in out and out_json.is_file()
    after = counts(db)
    assert after[0] == before[0] + 1 and after[1] == before[1] + 1  # a model, a screening


# -- the BC page in Chromium (desktop) -----------------------------------------------------------

USERNAME = "refinement-experimenter"
DESKTOP = {"width": 1280, "height": 900}


@pytest.fixture(scope="module")
def stack(db, time_scaled, tmp_path_factory) -> Iterator[str]:
    from app.web.auth import create_user

    create_user(db, USERNAME, TEST_PASSWORD, "experimenter", actor="test")
    with (
        start_controller(db.url) as ctl,
        start_server(db.url, ctl, tmp_path_factory.mktemp("refinement") / "var") as base,
    ):
        yield base


@pytest.mark.browser
def test_the_refined_models_card_in_chromium(stack, time_scaled, parent):
    from tests.harness.browser import chromium, logged_in_page

    sync_api = pytest.importorskip("playwright.sync_api")
    mid = time_scaled["model_id"]

    with chromium() as b, logged_in_page(b, stack, USERNAME, DESKTOP) as pg:
        pg.goto(stack + "/bc")
        card = pg.locator(f"#model-{mid}")
        line = card.locator(".model-refinement")
        sync_api.expect(line).to_be_visible()
        sync_api.expect(line).to_contain_text(f"Refined from model #{parent} by time-scale")
        sync_api.expect(line).to_contain_text("Wizard-of-Oz robot's RBF-2")
        sync_api.expect(pg.locator(f"#model-{parent} .model-refinement")).to_have_count(0)
        line.scroll_into_view_if_needed()
        (ROOT / "test-artifacts").mkdir(exist_ok=True)
        card.screenshot(path=str(ROOT / "test-artifacts" / "refinement-card.png"))
        width = pg.evaluate("document.documentElement.scrollWidth")
        assert width <= DESKTOP["width"], "the BC page scrolls sideways at 1280 px"
