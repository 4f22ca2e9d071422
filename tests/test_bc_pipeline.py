"""One BC evaluation pipeline: the product's evaluation (app.services.bc_jobs) is app.bc.evaluate,
the code the BC tests check, label-offset check included."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from app.bc import evaluate
from app.bc.evaluate import common_label_offset, compare_models, paired_test
from app.bc.policy import LoadedPolicy
from app.domain import stats
from app.services import bc_jobs
from app.storage.db import Database
from tests.test_bc import random_policy


def _woz(published: Any) -> list[Any]:
    return [e for e in published.episodes if e.condition == "wizard_of_oz"]


def _serve(monkeypatch: pytest.MonkeyPatch, models: dict[int, LoadedPolicy]) -> list[int]:
    """Let bc_jobs load these policies as stored models; returns the list evaluate_policies is
    called with, once per call, to show the product goes through it."""
    monkeypatch.setattr(bc_jobs, "load_model", lambda _db, mid: models[mid])
    calls: list[int] = []
    real = evaluate.evaluate_policies

    def spy(*args: Any, **kwargs: Any) -> evaluate.Evaluation:
        calls.append(len(args[0]))
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluate, "evaluate_policies", spy)
    return calls


def test_the_product_scores_and_compares_as_the_tests_do(
    imported_db: Database, published: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    pa, pb = random_policy(seed=1), random_policy(seed=2)
    calls = _serve(monkeypatch, {1: pa, 2: pb})
    res = bc_jobs.evaluate_models(imported_db, [1, 2])
    assert calls == [2]
    comp = compare_models(pa, pb, _woz(published))
    assert comp.subjects == list(range(1, 17))
    for model, errors in (("1", comp.errors_a), ("2", comp.errors_b)):
        per = res["models"][model]["per_participant"]
        assert list(per) == [f"subject_{s}" for s in comp.subjects]
        np.testing.assert_allclose(list(per.values()), errors, rtol=1e-12)
    assert res["test"]["t"] == pytest.approx(comp.test.t, rel=1e-12)
    assert res["test"]["df"] == comp.test.df == 15
    assert res["test"]["full"]["labels"] == {"a": "model 1", "b": "model 2"}


def test_the_product_refuses_models_paired_with_different_labels(
    imported_db: Database, monkeypatch: pytest.MonkeyPatch
) -> None:
    pa, pb = random_policy(seed=1), random_policy(seed=2)
    pb.metadata["label_offset"] = 1
    _serve(monkeypatch, {1: pa, 2: pb})
    with pytest.raises(bc_jobs.BCError, match="different labels"):
        bc_jobs.evaluate_models(imported_db, [1, 2])
    # One model alone is scored with its own labels.
    assert len(bc_jobs.evaluate_models(imported_db, [2])["models"]["2"]["per_participant"]) == 16


def test_common_label_offset() -> None:
    pa, pb = random_policy(seed=1), random_policy(seed=2)
    assert common_label_offset([pa, pb]) == 0
    pb.metadata["label_offset"] = 1
    with pytest.raises(ValueError, match="label_offset 0 vs 1"):
        common_label_offset([pa, pb])
    assert common_label_offset([pa, pb], label_offset=1) == 1
    with pytest.raises(ValueError, match="no models"):
        common_label_offset([])


def test_the_paired_test_is_the_statistics_module() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(0.4, 0.1, 12)
    b = a + rng.normal(0.03, 0.05, 12)
    res = paired_test(a, b, labels=("natural", "guided"))
    full = stats.paired_test(a.tolist(), b.tolist(), labels=("natural", "guided"))
    assert res.full["t_test"] == full["t_test"] and res.n == 12 and res.df == 11
    assert res.d_z == full["effect_sizes"]["d_z"]["value"]
    assert res.to_dict() == {"t": res.t, "df": 11, "p": res.p, "d_z": res.d_z, "n": 12,
                             "full": res.full}  # fmt: skip
