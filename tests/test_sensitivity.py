"""What the recording shows on the published data, the sensitivity grids, and each episode's
segmentation on its page."""

from __future__ import annotations

import time
from collections import defaultdict

import numpy as np
import pytest

from app.domain import sensitivity
from app.domain.tasks.fistbump import FISTBUMP


def test_targets_on_the_published_data(published):
    """Every RBF for >= 15 of 16 participants per evaluation condition and >= 14 of 15 per
    robot-factor pair; on the natural demonstrations HBF-2..4 are defined in all 60 and HBF-1
    is undefined only where the reach is not in the recording."""
    natural = [e for e in published.episodes if e.condition == "natural"]
    assert len(natural) == 60
    for f in FISTBUMP.hbfs:
        vals = [f.compute(e.arrays) for e in natural]
        undefined = [v for v in vals if v.value is None]
        if f.id == "HBF-1":
            assert len(undefined) <= 11
            assert all(
                "no reach in the recording" in v.reason or "has no moving step" in v.reason
                for v in undefined
            ), {v.reason for v in undefined}
        else:
            assert undefined == [], (f.id, {v.reason for v in undefined})
    assert (
        sum(all(f.compute(e.arrays).value is not None for f in FISTBUMP.hbfs) for e in natural)
        >= 49
    )
    ev = defaultdict(lambda: defaultdict(int))
    for e in published.episodes:
        if e.experiment == "evaluation_experiment":
            for f in FISTBUMP.rbfs:
                ev[e.condition][f.id] += f.compute(e.arrays).value is not None
    assert {c: min(v.values()) for c, v in ev.items()} == {
        "wizard_of_oz": 16, "natural_bc": 16, "guided_bc": 15,
    }  # fmt: skip
    pairs = defaultdict(dict)
    for e in published.episodes:
        if e.experiment == "robot_factor_experiment":
            mode, rbf = e.condition.split(":")
            pairs[(rbf, e.subject)][mode] = (
                FISTBUMP.feature(rbf).compute(e.arrays).value is not None
            )
    for rbf in (f.id for f in FISTBUMP.rbfs):
        both = sum(all(m.values()) for (r, _), m in pairs.items() if r == rbf)
        assert both >= 14, rbf


def _matrix(rng, n=40, informative=0):
    """Four features; column ``informative`` carries two clear clusters, the rest noise."""
    X = rng.normal(size=(n, 4))
    X[: n // 2, informative] += 6.0
    return X


def test_hbf_grid_calls_a_clear_winner_robust():
    rng = np.random.default_rng(3)
    X = _matrix(rng)
    matrices = {(c, dt): X for c in ("bound", "undefined") for dt in (0.05, 0.1)}
    names = ["HBF-1", "HBF-2", "HBF-3", "HBF-4"]
    g = sensitivity.hbf_grid(matrices, names)
    assert g["settings"] == 3 * 5 * 3 * 2 * 2
    assert g["default_representative"] == ["HBF-1"]
    assert g["representative_share"]["HBF-1"] >= 0.9 and g["verdict"].startswith("robust")
    assert sum(g["rankings"].values()) == g["settings"]
    assert all(k.startswith("1,") for k in g["rankings"])


def test_hbf_grid_names_the_choice_that_flips_it():
    rng = np.random.default_rng(5)
    X = _matrix(rng, informative=0)
    # With the step period doubled the informative structure moves to another feature.
    other = _matrix(rng, informative=2)
    matrices = {("bound", 0.05): X, ("undefined", 0.05): X,
                ("bound", 0.1): other, ("undefined", 0.1): other}  # fmt: skip
    g = sensitivity.hbf_grid(matrices, ["HBF-1", "HBF-2", "HBF-3", "HBF-4"])
    assert g["verdict"].startswith("depends on step_period")
    assert g["agreement_by_choice"]["step_period"]["0.1"] < 0.5


def test_rbf_grid_agrees_with_scipy_and_is_invariant_to_normalisation():
    from scipy import stats as st

    rng = np.random.default_rng(1)
    a = rng.normal(1.0, 0.3, 15)
    noise = rng.normal(0, 0.1, 15)
    shift = {0.5: 0.0, 1.0: 0.4, 1.5: 0.4}  # a large effect except with halved thresholds

    def compute(scale, censored):
        return {"RBF-1: normal vs diversion": list(zip(a, a + shift[scale] + noise, strict=True))}

    g = sensitivity.rbf_grid(compute)
    t = g["tests"]["RBF-1: normal vs diversion"]
    assert g["settings"] == 18 and t["default_significant"]
    assert st.ttest_rel(a, a + 0.4 + noise).pvalue < 0.05
    assert st.ttest_rel(a, a + noise).pvalue >= 0.05
    # Significant with the default sign in the 12 settings with thresholds x1 and x1.5 only.
    assert t["significant_same_sign_share"] == pytest.approx(12 / 18)
    assert t["agreement_by_choice"]["normalisation"] == pytest.approx(
        {"minmax": 2 / 3, "zscore": 2 / 3, "none": 2 / 3}
    )
    assert t["verdict"].startswith("depends on thresholds")


@pytest.mark.slow
def test_results_carry_status_counts_and_grids_quickly(imported_db):
    from app.services.analyses import AnalysisSettings, evaluation, hbf_selection, rbf_interpreter

    s = AnalysisSettings()
    t0 = time.perf_counter()
    hbf = hbf_selection(imported_db, 1, s)
    rbf = rbf_interpreter(imported_db, 2, s)
    ev = evaluation(imported_db, 3, s)
    elapsed = time.perf_counter() - t0
    print(f"\nthree analyses with their grids: {elapsed:.1f} s")
    assert set(hbf["status_counts"]) == {"HBF-1", "HBF-2", "HBF-3", "HBF-4"}
    c = hbf["status_counts"]["HBF-1"]
    assert c["n"] == 60 and c["ok"] + c["censored"] + c["bound"] + c["undefined"] == 60
    assert c["censored"] > 0 and c["undefined_by_reason"]
    g = hbf["grid"]
    assert g["settings"] == 180 and set(g) >= {
        "settings", "representative_share", "last_share", "rankings", "verdict",
    }  # fmt: skip
    assert sum(g["rankings"].values()) == 180
    assert set(rbf["status_counts"]) == {f"RBF-{k}" for k in range(1, 7)}
    assert len(rbf["grid"]["tests"]) == 6 and rbf["grid"]["settings"] == 18
    assert set(ev["status_counts"]["RBF-3"]) == {"wizard_of_oz", "natural_bc", "guided_bc"}
    assert len(ev["grid"]["tests"]) == 6 * 3


def test_episode_page_draws_its_segmentation(imported_db, client_for):
    c = client_for(imported_db)
    j = c.get("/api/episodes/5/segmentation").json()
    human = j["hands"]["human"]
    assert set(human["boundaries"]) == {"reach_start", "hold_start", "hold_end", "withdraw_end"}
    assert {b["state"] for b in human["boundaries"].values()} <= {
        "observed", "censored_start", "censored_end", "absent",
    }  # fmt: skip
    assert {p["phase"] for p in human["phases"]} <= {"reach", "hold", "withdraw", "away"}
    assert len(j["features"]) == 10 and all("status" in f for f in j["features"])
    assert all(f["reason"] for f in j["features"] if f["status"] == "undefined")
    page = c.get("/episodes/5").text
    assert 'id="boundaries"' in page and 'id="features"' in page and 'class="band"' in page
    assert c.get("/api/episodes/999999/segmentation").status_code == 404
