"""The analyses over the imported published data, checked against independent computations."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats as sps
from sqlalchemy import select

from app.services.analyses import AnalysisSettings, evaluation, hbf_selection, rbf_interpreter
from app.storage.models import Study


def _sid(db, kind):
    with db.read() as s:
        return s.scalar(select(Study.id).where(Study.kind == kind))


@pytest.fixture(scope="module")
def results(imported_sqlite_template, tmp_path_factory):
    import shutil

    from app.storage.db import Database

    # A copy: the template is shared by every test of the run (and by the xdist workers), so no
    # test opens it, lest something it writes (a cached result) reach the others' copies.
    path = tmp_path_factory.mktemp("analyses") / "published.db"
    shutil.copyfile(imported_sqlite_template, path)
    db = Database(f"sqlite:///{path}")
    st = AnalysisSettings()
    out = {
        "hbf": hbf_selection(db, _sid(db, "hbf_collection"), st),
        "rbf": rbf_interpreter(db, _sid(db, "rbf_interpretation"), st),
        "eval": evaluation(db, _sid(db, "evaluation"), st),
    }
    db.dispose()
    return out


def _paper_laplacian(X: np.ndarray, k: int) -> np.ndarray:
    """He, Cai & Niyogi (2005), written out directly: z-scored data, symmetric kNN graph,
    heat kernel with t = mean squared edge distance, no self loops."""
    Z = (X - X.mean(0)) / X.std(0)
    n = len(Z)
    d2 = ((Z[:, None, :] - Z[None, :, :]) ** 2).sum(-1)
    A = np.zeros((n, n), bool)
    for i in range(n):
        kth = np.sort(d2[i][np.arange(n) != i])[k - 1]
        A[i] = (d2[i] <= kth) & (np.arange(n) != i)
    A = A | A.T
    t = d2[A].mean()
    S = np.where(A, np.exp(-d2 / t), 0.0)
    D = S.sum(1)
    L = np.diag(D) - S
    out = []
    for f in X.T:
        ft = f - (f @ D) / D.sum()
        out.append((ft @ L @ ft) / (ft * D @ ft))
    return np.asarray(out)


def test_hbf_scores_match_the_papers_formula_on_the_reported_table(results):
    h = results["hbf"]
    ids = ["HBF-1", "HBF-2", "HBF-3", "HBF-4"]
    rows = [[r[i]["value"] for i in ids] for r in h["table"]]
    complete = np.asarray([r for r in rows if all(v is not None for v in r)], float)
    assert len(complete) == h["n_demonstrations_scored"] and h["n_natural"] == 60
    expect = _paper_laplacian(complete, k=5)
    got = np.asarray([h["laplacian_scores"][i] for i in ids])
    np.testing.assert_allclose(got, expect, rtol=1e-9)
    assert h["ranking"] == [ids[i] for i in np.argsort(expect)]
    assert set(h["representative"]) <= set(ids) and h["representative"]
    # Every undefined HBF carries the reason, and the counts add up.
    for fid in ids:
        undefined = [r[fid] for r in h["table"] if r[fid]["value"] is None]
        assert len(undefined) == h["undefined_per_hbf"][fid]
        assert all(u["reason"] for u in undefined)
    assert h["settings"]["k"] == 5 and h["settings"]["scaling"] == "zscore"
    assert h["curation"]["guided_mapping"] == "pool" and len(h["curation"]["episode_ids"]) == 75


def test_manipulation_check_finds_the_published_diversions(results):
    """DATA-FORMAT.md §4 (measured independently on the files): reach onset later in 93 % of
    subjects, reach speed slower 15/15, wrist yaw +1 rad 14/15, withdrawal later 13/15."""
    m = results["rbf"]["manipulation_check"]
    for rid in ("RBF-1", "RBF-2", "RBF-5", "RBF-6"):
        assert m[rid]["n"] >= 10, rid
        assert m[rid]["fraction_in_expected_direction"] >= 0.8, rid
    assert m["RBF-2"]["median_change"] < 0 and m["RBF-5"]["median_change"] > 0.5
    # RBF-4: the diverted runs show *less* hip motion in 12/15 (DATA-FORMAT.md §7.6).
    assert m["RBF-4"]["fraction_lower"] >= 0.7 and m["RBF-4"]["expected_direction"] == 0
    assert results["rbf"]["n_ratings"] == 0 and results["rbf"]["influential"] == []
    for rid, v in results["rbf"]["rbfs"].items():
        assert v["likert"]["n"] == 0 and v["influential"] is False, rid


def test_evaluation_tests_equal_scipy_on_the_reported_values(results):
    ev = results["eval"]
    assert len(ev["participants"]) == 16
    for v in ev["rbf"].values():
        for a, b in (("wizard_of_oz", "guided_bc"), ("wizard_of_oz", "natural_bc")):
            xa = [v["values"][a][w] for w in ev["participants"]]
            xb = [v["values"][b][w] for w in ev["participants"]]
            keep = [(x, y) for x, y in zip(xa, xb, strict=True) if x is not None and y is not None]
            t = v["tests"][f"{a}_vs_{b}"]
            assert t["n"] == len(keep)
            if len(keep) < 3:
                continue
            ref = sps.ttest_rel([x for x, _ in keep], [y for _, y in keep])
            assert t["t"] == pytest.approx(ref.statistic, rel=1e-9)
            assert t["p"] == pytest.approx(ref.pvalue, rel=1e-9)
            assert t["df"] == len(keep) - 1
            d = np.subtract(*zip(*keep, strict=True))
            assert t["d_z"] == pytest.approx(d.mean() / d.std(ddof=1), rel=1e-9)


@pytest.mark.slow
def test_excluding_the_frozen_episode_drops_it(imported_db):
    sid = _sid(imported_db, "evaluation")
    all_ = evaluation(imported_db, sid, AnalysisSettings())
    clean = evaluation(imported_db, sid, AnalysisSettings(exclude_flags=("frozen_pose",)))
    assert all_["rbf"]["RBF-4"]["wizard_of_oz"]["n"] == 16
    assert clean["rbf"]["RBF-4"]["wizard_of_oz"]["n"] == 15
    assert [x["reason"] for x in clean["left_out"]] == ["flag frozen_pose"]


def test_likert_ratings_flow_into_the_interpreter(imported_db):
    """Ratings submitted for the published runs: diversion rated lower for RBF-2 only."""
    from app.services.ratings import submit_rating
    from app.storage import repo

    sid = _sid(imported_db, "rbf_interpretation")
    with imported_db.read() as s:
        infos, _ = repo.list_episodes(s, sid)
    rng = np.random.default_rng(3)
    for info in infos:
        mode, rbf = info.condition.split(":")
        base = int(rng.integers(3, 6))
        value = max(1, base - 2) if (mode == "diversion" and rbf == "RBF-2") else base
        submit_rating(imported_db, info.session_id, value, f"r-{info.id}-abcd", info.id)
    r = rbf_interpreter(imported_db, sid, AnalysisSettings())
    assert r["n_ratings"] == 180
    assert r["influential"] == ["RBF-2"]
    L = r["rbfs"]["RBF-2"]["likert"]
    assert (
        L["n"] == 15
        and L["descriptives"]["diversion"]["mean"] < L["descriptives"]["normal"]["mean"]
    )
    # Holm-adjusted p values never fall below the raw ones.
    for v in r["rbfs"].values():
        raw = (v["likert"]["t_test"] or {}).get("p")
        if raw is not None and not math.isnan(raw):
            assert v["p_holm"] >= raw - 1e-15


@pytest.mark.slow
def test_results_pages_and_json_twins(imported_db, client_for):
    c = client_for(imported_db)
    for kind, marker in (
        ("hbf_collection", "Laplacian Score"),
        ("rbf_interpretation", "Manipulation check"),
        ("evaluation", "RBFs by policy"),
    ):
        sid = _sid(imported_db, kind)
        page = c.get(f"/studies/{sid}/results")
        assert page.status_code == 200 and marker in page.text and "<svg" in page.text
        assert "Settings used" in page.text
        js = c.get(f"/api/studies/{sid}/results")
        assert js.status_code == 200 and js.json()["kind"] == kind
        json.dumps(js.json(), allow_nan=False)
    sid = _sid(imported_db, "hbf_collection")
    fixed = c.get(f"/api/studies/{sid}/results", params={"selection": "fixed", "n_rep": 2}).json()
    assert len(fixed["representative"]) == 2 and fixed["settings"]["n_rep"] == 2
    bad = c.get(f"/api/studies/{sid}/results", params={"selection": "fixed"})
    assert (
        bad.status_code == 422
        and bad.json()["detail"] == "n_rep: required when selection is 'fixed'"
    )
    assert c.get("/api/studies/999/results").status_code == 404


@pytest.mark.slow
def test_reproduce_writes_report_and_results(published_dir, tmp_path, capsys):
    from app.cli import main

    out = tmp_path / "out"
    assert main(["reproduce", str(published_dir), "--out", str(out), "--no-bc"]) == 0
    r = json.loads((out / "results.json").read_text())
    assert set(r["hbf"]["laplacian_scores"]) == {"HBF-1", "HBF-2", "HBF-3", "HBF-4"}
    assert r["hbf"]["ranking"][0] in r["hbf"]["representative"]
    assert "k" in r["hbf"]["settings"] and "laplacian" in r["hbf"]["settings"]
    ev = r["rbf"]["evaluation"]["RBF-4"]
    assert set(ev) >= {"wizard_of_oz", "natural_bc", "guided_bc", "tests"}
    assert set(ev["tests"]["wizard_of_oz_vs_guided_bc"]) >= {"t", "df", "p", "d_z"}
    assert ev["wizard_of_oz"]["n"] == 16
    m = r["rbf"]["manipulation_check"]["RBF-2"]
    assert set(m) >= {"n", "fraction_in_expected_direction", "median_change"}
    assert isinstance(r["rbf"]["normalisation"], str) and r["bc"] is None
    assert r["kinematics"]["all_episodes"]["height"]["median"] < 0.005  # stated in test_kinematics
    html = (out / "report.html").read_text()
    assert "HBF selection" in html and "Manipulation check" in html and "<svg" in html
    assert 'href="/static' not in html  # self-contained: opens from disk
    assert main(["reproduce", str(tmp_path / "nope"), "--out", str(out), "--no-bc"]) == 2


@pytest.mark.slow
def test_cached_results_follow_a_new_rating(imported_db, client_for):
    from app.storage import repo
    from tests.harness.members import own_copy_of_published

    c = client_for(imported_db)
    sid = _sid(imported_db, "rbf_interpretation")
    own_copy_of_published(imported_db, sid)  # published data takes no ratings
    before = c.get(f"/api/studies/{sid}/results").json()
    assert before["n_ratings"] == 0
    with imported_db.read() as s:
        info = repo.list_episodes(s, sid)[0][0]
    r = c.post(
        f"/api/sessions/{info.session_id}/ratings",
        json={"value": 2, "client_request_id": "cache-test-0001", "episode_id": info.id},
    )
    assert r.status_code == 201
    assert c.get(f"/api/studies/{sid}/results").json()["n_ratings"] == 1


def test_within_run_check_lists_a_recorded_run_with_a_gap_and_skips_imported_ones():
    """A run recorded here whose performer stream or human hand has a gap (a late loop can
    outrun a replayed wizard) is listed with why it has no ratio; an imported run, which has no
    performer stream at all, is left out: it has nothing to compare inside the run."""
    import numpy as np

    from app.domain.tasks import FISTBUMP
    from app.services.analyses import LoadedEpisode, within_run_check
    from app.storage.repo import EpisodeInfo

    def episode(eid: int, source: str | None, **arrays) -> LoadedEpisode:
        info = EpisodeInfo(
            id=eid, study_id=1, participant_id=1, participant_code="P-1", participant_ref=None,
            participant_excluded=False, session_id=1, section_id=1, section_position=1,
            condition="diversion:RBF-4", block=None, trial_id=eid, trial_position=1, n_steps=60,
            step_period=0.05, content_hash=None, incomplete=False, excluded=False,
            excluded_reason=None, flags=[], source=source,
        )  # fmt: skip
        return LoadedEpisode(info, {"joints": np.zeros((60, 6)), **arrays})

    hand = np.zeros((60, 3))
    out = within_run_check(
        [
            episode(1, "controller", performer_joints=None, human_hand=hand),
            episode(2, "controller", performer_joints=np.zeros((60, 6)), human_hand=None),
            episode(3, "published", performer_joints=None, human_hand=hand),
        ],
        FISTBUMP,
        None,
    )
    rows = {r["episode_id"]: r for r in out["RBF-4"]["episodes"]}
    assert set(rows) == {1, 2}
    assert rows[1]["reason"] == "the performer's joints were not recorded at every step"
    assert rows[2]["reason"].startswith("the human hand was not recorded at every step")
    assert out["RBF-4"]["runs"] == 2 and out["RBF-4"]["n"] == 0


@pytest.mark.slow
def test_one_request_computes_each_feature_once_and_gets_the_same_results(imported_db):
    """Issue 24: the results are computed with each episode's segmentations and features
    memoised for the request (and stored episodes' features kept across requests), and the
    sensitivity grid's tests read t and p alone (stats.paired_t). Every number is the one the
    plain computation (each call on its own, as the module's other tests check it) gives, down
    to the JSON."""
    from app.services import analyses
    from app.storage import audit

    plain = {
        "hbf_collection": hbf_selection,
        "rbf_interpretation": rbf_interpreter,
        "evaluation": evaluation,
    }
    for kind, analysis in plain.items():
        sid = _sid(imported_db, kind)
        expected = {"kind": kind, **analysis(imported_db, sid, AnalysisSettings())}
        got = analyses.study_results(imported_db, sid)
        assert json.dumps(got, sort_keys=True) == json.dumps(expected, sort_keys=True), kind
        # After a change (here an audited event) the next request recomputes, taking each
        # stored episode's feature values from the store kept across requests: same results.
        with imported_db.write() as s:
            audit.record(s, "test", "rating", f"study:{sid}")
        again = analyses.study_results(imported_db, sid)
        assert again is not got
        assert json.dumps(again, sort_keys=True) == json.dumps(expected, sort_keys=True), kind
    assert analyses._FEATURE_STORE  # the store was used


def test_the_grid_t_test_is_the_full_test_s_t_and_p():
    from app.domain import stats

    rng = np.random.default_rng(24)
    for n in (0, 1, 2, 3, 6, 17):
        for _ in range(40):
            a = list(rng.integers(1, 6, n).astype(float))
            b = list(rng.integers(1, 6, n).astype(float))
            if n > 2:
                a[int(rng.integers(n))] = None  # an undefined value drops its pair
            full = stats.paired_test(a, b)["t_test"]
            assert stats.paired_t(a, b) == (full["t"], full["p"])
    assert stats.paired_t([1.0, 2.0, 3.0], [0.0, 1.0, 2.0]) == (None, None)  # SD 0


def test_a_login_or_an_export_keeps_the_cached_results_and_a_rating_does_not(imported_db):
    from app.services import analyses, exporter
    from app.services.accounts import authenticate
    from app.storage import audit
    from app.web.auth import create_user

    sid = _sid(imported_db, "rbf_interpretation")
    first = analyses.study_results(imported_db, sid)
    create_user(imported_db, "cache", "lab day passphrase 1", "experimenter", actor="test")
    authenticate(imported_db, "cache", "lab day passphrase 1")
    for _ in exporter.export_study(imported_db, sid, "csv"):
        pass
    assert analyses.study_results(imported_db, sid) is first  # from the cache
    with imported_db.write() as s:
        audit.record(s, "test", "rating", f"study:{sid}")
    assert analyses.study_results(imported_db, sid) is not first
