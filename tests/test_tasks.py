"""The task registry and the fist-bump task's declared layout."""

from __future__ import annotations

import numpy as np
import pytest

from app.domain.features import compute_hbfs, compute_rbfs, diversion_pairs, manipulation_check
from app.domain.tasks import (
    FeatureDef,
    FeatureValue,
    JointSpec,
    Task,
    get_task,
    list_tasks,
    register_task,
    unregister_task,
)


def test_fistbump_is_built_in() -> None:
    task = get_task("fistbump")
    assert "fistbump" in list_tasks()
    assert task.state_dim == 60 and task.window == 10 and len(task.observation_columns) == 6
    assert task.joint_names == (
        "RShoulderPitch", "RShoulderRoll", "RElbowYaw", "RElbowRoll", "RWristYaw", "HipRoll",
    )  # fmt: skip
    assert task.steps == 60 and task.step_period == 0.05
    assert [f.id for f in task.hbfs] == ["HBF-1", "HBF-2", "HBF-3", "HBF-4"]
    assert [f.id for f in task.rbfs] == [f"RBF-{k}" for k in range(1, 7)]
    assert {f.id: f.expected_direction for f in task.rbfs} == {
        "RBF-1": 1, "RBF-2": -1, "RBF-3": 1, "RBF-4": 0, "RBF-5": 1, "RBF-6": 1,
    }  # fmt: skip
    assert all(task.guidance(f.id) for f in task.hbfs)
    assert task.describe()["joints"][5]["name"] == "HipRoll"


def test_unknown_task_is_a_clear_error() -> None:
    with pytest.raises(KeyError, match="fistbump"):
        get_task("handshake")


def test_published_joints_lie_within_the_declared_limits(published) -> None:
    """The limits come from the Pepper URDF; the recorded performer joints must respect them."""
    task = get_task("fistbump")
    joints = np.concatenate([e.arrays["joints"] for e in published.episodes])
    lower = np.array([j.lower for j in task.joints])
    upper = np.array([j.upper for j in task.joints])
    # The performer's measured angles pass the nominal limits by up to ~0.05 rad
    # (RShoulderRoll up to +0.043, RElbowRoll up to 1.598; DATA-FORMAT.md §3 ranges): the
    # limits bound commands, not readings of an arm pushed by hand.
    assert np.all(joints >= lower - 0.06) and np.all(joints <= upper + 0.06)
    assert np.mean((joints >= lower) & (joints <= upper)) > 0.99


def _peak_height(arrays, params) -> FeatureValue:
    z = np.asarray(arrays["human_hand"])[:, 2]
    return FeatureValue(float(z.max() - z[0]), "m")


def _hip_range(arrays, params) -> FeatureValue:
    hip = np.asarray(arrays["joints"])[:, params["hip_col"]]
    return FeatureValue(float(np.ptp(hip)), "rad")


TOY = Task(
    name="toy_wave",
    title="Toy wave (test only)",
    observation_columns=("wrist_x", "wrist_y", "wrist_z"),
    window=4,
    joints=(JointSpec("HipRoll", -0.5, 0.5),),
    steps=60,
    step_period=0.05,
    hbfs=(
        FeatureDef(
            "HBF-1", "HBF", "wave height", "peak - start", "m", _peak_height, guidance="wave higher"
        ),
    ),  # fmt: skip
    rbfs=(
        FeatureDef(
            "RBF-1",
            "RBF",
            "hip range",
            "range of HipRoll",
            "rad",
            _hip_range,
            expected_direction=-1,
        ),
    ),  # fmt: skip
    default_params={"hip_col": 5},
)


def test_another_lab_adds_a_task_without_touching_the_core(published) -> None:
    register_task(TOY)
    try:
        assert "toy_wave" in list_tasks() and get_task("toy_wave").state_dim == 12
        ep = published.episodes[0]
        h = compute_hbfs("toy_wave", ep.arrays)
        z = ep.arrays["human_hand"][:, 2]
        assert h["HBF-1"].value == pytest.approx(z.max() - z[0])
        assert compute_rbfs("toy_wave", ep.arrays)["RBF-1"].value == pytest.approx(
            np.ptp(ep.arrays["joints"][:, 5])
        )
        pairs = [p for p in diversion_pairs(published.episodes) if p.rbf == "RBF-1"]
        report = manipulation_check(pairs, "toy_wave")
        assert report["RBF-1"]["n"] == 15 and report["RBF-1"]["expected_direction"] == -1
        with pytest.raises(ValueError, match="already registered"):
            register_task(Task(**{**TOY.__dict__, "title": "another"}))
    finally:
        unregister_task("toy_wave")
    assert "toy_wave" not in list_tasks()


def test_task_declarations_are_checked() -> None:
    with pytest.raises(ValueError):
        JointSpec("bad", 1.0, -1.0)
    with pytest.raises(ValueError):
        FeatureDef("X-1", "XBF", "x", "x", "m", _peak_height)
    with pytest.raises(ValueError, match="duplicate"):
        Task(**{**TOY.__dict__, "rbfs": (FeatureDef("HBF-1", "RBF", "x", "x", "m", _hip_range),)})
    with pytest.raises(TypeError):
        register_task("fistbump")  # type: ignore[arg-type]
