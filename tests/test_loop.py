"""The control loop, its safety and the recorder: fake clock for timing and safety, a real
SQLite file for recording, and a real subprocess killed with SIGKILL for crash safety."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from sqlalchemy import select

from app.controller.loop import (
    ControlLoop,
    LoopConfig,
    PoseInput,
    ReplayPoseInput,
    ReplayWizard,
    human_hand_from_wrist,
)
from app.controller.modes import FollowMode, make_mode
from app.controller.pose import PoseSample
from app.controller.recorder import EpisodeRecorder, leftover_incomplete
from app.controller.robot import FakeClock
from app.controller.sim_pepper import SimulatedPepper
from app.domain.robots import pepper as kin
from app.domain.study import episode_hash
from app.storage.models import (
    STEP_ARRAYS,
    Episode,
    Step,
)
from app.storage.repo import episode_arrays
from tests.conftest import make_trial as conftest_make_trial

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# Off the step grid, so that no gap lies on the watchdog's boundary in floating point.
WATCHDOG = LoopConfig(watchdog_s=0.52)


def woz(published, subject: int = 2):
    return next(
        e for e in published.episodes
        if e.condition == "wizard_of_oz" and e.subject == subject
    )  # fmt: skip


def make_trial(db) -> int:
    return conftest_make_trial(db, code=f"P{time.monotonic_ns() % 10**8}")[1]


def sim_loop(published, clock, config=None, subject=2):
    ep = woz(published, subject)
    puppet = SimulatedPepper(clock=clock)
    performer = SimulatedPepper(clock=clock)
    puppet.connect()
    performer.connect()
    pose = ReplayPoseInput(ep.arrays["observation"], 0.05)
    wizard = ReplayWizard(performer, ep.arrays["joints"], 0.05)
    return ControlLoop(puppet, pose, wizard, clock, config or LoopConfig()), ep


def test_human_hand_mapping_matches_published(published):
    ep = woz(published, 5)
    got = np.stack([human_hand_from_wrist(r[:3]) for r in ep.arrays["observation"]])
    np.testing.assert_allclose(got, ep.arrays["human_hand"], atol=1e-7)


def test_fixed_rate_episode_records_every_step(published):
    clock = FakeClock()
    loop, ep = sim_loop(published, clock)
    rows = []
    res = loop.run_episode(FollowMode(), rows.append)
    assert res.steps == 60 and len(rows) == 60 and res.late_steps == 0
    ts = np.array([r["timestamp"] for r in rows])
    np.testing.assert_allclose(np.diff(ts), 0.05, atol=1e-9)
    # Replayed poses and performer joints arrive unchanged; the puppet is commanded the performer.
    np.testing.assert_allclose([r["observation"] for r in rows], ep.arrays["observation"])
    np.testing.assert_allclose(
        [r["performer_joints"] for r in rows], kin.clamp(ep.arrays["joints"]), atol=1e-12
    )
    for r in rows:
        assert set(r["timings"]) >= {"capture", "pose", "policy", "send", "total"}
        assert r["command"] is not None
    # The puppet follows: after the speed-limited command has been executed (one step later).
    cmd = np.array([r["command"] for r in rows])
    meas = np.array([r["joints"] for r in rows])
    assert np.median(np.abs(meas[1:] - cmd[:-1])) < 1e-6


def test_commands_clamped_to_joint_and_speed_limits(published):
    clock = FakeClock()
    loop, _ = sim_loop(published, clock)

    class Wild(FollowMode):
        def command(self, observation, human_hand, performer):
            return np.array([5.0, 1.0, -5.0, 3.0, 9.0, -2.0]) * (1 if self.k % 2 else -1)

        def reset(self):
            self.k = 0

    mode = Wild()
    rows = []

    def sink(r):
        mode.k += 1
        rows.append(r)

    loop.run_episode(mode, sink, steps=20)
    cmd = np.array([r["command"] for r in rows])
    assert np.all(cmd >= kin.LOWER - 1e-12) and np.all(cmd <= kin.UPPER + 1e-12)
    assert np.all(np.abs(np.diff(cmd, axis=0)) <= kin.SPEED * 0.05 + 1e-9)


class NoPoseAfter(PoseInput):
    """Replayed poses until a step, then nothing (the tracker lost the person)."""

    def __init__(self, observation, lose_at: float, clock) -> None:
        self.obs, self.lose_at, self.clock = observation, lose_at, clock

    def capture(self, now):
        return None if now >= self.lose_at else self.obs[int(round(now / 0.05)) % len(self.obs)]

    def estimate(self, frame, now):
        if frame is None:
            return PoseSample.missing(now)
        return PoseSample(now, frame[:3], frame[3:], None, True)


def test_no_pose_is_recorded_as_none_and_watchdog_holds(published):
    clock = FakeClock()
    ep = woz(published, 2)
    puppet = SimulatedPepper(clock=clock)
    puppet.connect()
    loop = ControlLoop(
        puppet, NoPoseAfter(ep.arrays["observation"], 1.0, clock), None, clock, WATCHDOG
    )

    class PoseDriven(FollowMode):
        needs_pose = True
        needs_performer = False

        def command(self, observation, human_hand, performer):
            if observation is None:
                return None
            # Something that keeps moving: the hold must stop it.
            return kin.HOME_POSE + np.array([-0.02 * self.k, 0, 0, 0.01 * self.k, 0, 0])

        def reset(self):
            self.k = 0

    mode = PoseDriven()
    rows = []

    def sink(r):
        mode.k += 1
        rows.append(r)

    res = loop.run_episode(mode, sink, steps=50)
    obs = [r["observation"] for r in rows]
    lost = [i for i, o in enumerate(obs) if o is None]
    assert lost[0] == 20 and all(rows[i]["human_hand"] is None for i in lost)
    # Within the watchdog time nothing new is sent; after it, the measured pose is held.
    starved = [i for i in lost if rows[i]["timestamp"] - 0.95 > WATCHDOG.watchdog_s]
    assert res.watchdog_steps == len(starved) > 0
    assert all(rows[i]["command"] is None for i in lost if i not in starved)
    held = np.array([rows[i]["command"] for i in starved])
    assert np.ptp(held, axis=0).max() == 0.0
    meas = np.array([rows[i]["joints"] for i in starved[2:]])
    assert np.ptp(meas, axis=0).max() < 1e-9


def test_watchdog_on_performer_stream_stopping(published):
    clock = FakeClock()
    loop, ep = sim_loop(published, clock, WATCHDOG)
    rows = []
    res = loop.run_episode(FollowMode(), rows.append, steps=80)  # the replay has 60 rows
    assert all(r["performer_joints"] is None for r in rows[60:])
    starved = [r for r in rows if r["timestamp"] - 2.95 > WATCHDOG.watchdog_s]
    assert res.watchdog_steps == len(starved)
    assert all(r["command"] == starved[0]["command"] for r in starved)
    assert res.watchdog_steps > 0


def test_estop_halts_within_one_step(published):
    clock = FakeClock()
    loop, _ = sim_loop(published, clock, subject=3)
    rows = []

    def sink(r):
        rows.append(r)
        if r["t"] == 8:  # mid-reach
            loop.estop()

    res = loop.run_episode(FollowMode(), sink)
    assert res.estopped and res.steps == 9
    q_stop = np.array(rows[-1]["joints"])
    # Nothing moves after the halt: time passes, the robot stays where it was at the e-stop.
    clock.advance(0.05)
    q1 = loop.puppet.observe().joints
    clock.advance(1.0)
    q2 = loop.puppet.observe().joints
    assert np.abs(q2 - q1).max() < 1e-12
    assert np.abs(q1 - q_stop).max() <= (kin.SPEED * 0.05).max()
    # An e-stopped loop does not go home and refuses to run until released.
    assert loop.go_home() is False
    res2 = loop.run_episode(FollowMode(), rows.append)
    assert res2.estopped and res2.steps == 0
    loop.release_estop()
    assert loop.go_home() is True
    np.testing.assert_allclose(loop.puppet.observe().joints, kin.HOME_POSE, atol=0.01)


def test_late_steps_are_counted(published):
    clock = FakeClock()

    class SlowPose(ReplayPoseInput):
        def estimate(self, frame, now):
            if abs(now - 0.5) < 1e-9:
                clock.advance(0.08)  # a pose stage that took 80 ms
            return frame

    ep = woz(published)
    puppet = SimulatedPepper(clock=clock)
    puppet.connect()
    loop = ControlLoop(puppet, SlowPose(ep.arrays["observation"]), None, clock, LoopConfig())
    rows = []
    res = loop.run_episode(make_mode("bc:1", policy_loader=lambda i: _Const()), rows.append)
    late = [r["t"] for r in rows if r["timings"]["late"] > 5.0]
    assert res.late_steps == len(late) == 1 and late == [11]
    assert rows[11]["timings"]["late"] == pytest.approx(30.0, abs=1e-6)


class _Const:
    """A stand-in policy object with the LoadedPolicy run-time interface (window 10)."""

    def __init__(self, pad: str = "repeat_first") -> None:
        self.pad = pad

    def state_window(self):
        from app.bc.policy import StateWindow

        return StateWindow(10, self.pad)

    def act(self, state):
        assert len(state) == 60
        return kin.HOME_POSE + 0.1


def test_bc_mode_acts_from_the_first_pose_as_trained(published):
    """A window padded as in training (repeat_first, zeros) gives a state from the first pose,
    so the policy acts at once; only pad "drop" (no state until w poses) holds the rest pose."""
    for pad, resting in (("repeat_first", 0), ("zeros", 0), ("drop", 9)):
        clock = FakeClock()
        loop, _ = sim_loop(published, clock)
        rows = []
        mode = make_mode("bc:7", policy_loader=lambda i, pad=pad: _Const(pad))
        loop.run_episode(mode, rows.append, steps=15)
        cmd = np.array([r["command"] for r in rows])
        np.testing.assert_allclose(
            cmd[:resting], np.tile(kin.HOME_POSE, (resting, 1)), atol=1e-12
        )
        assert np.all(cmd[resting] != kin.HOME_POSE), pad


def test_recorder_completes_episode_with_hash(published, db):
    trial = make_trial(db)
    clock = FakeClock()
    loop, _ = sim_loop(published, clock)
    rec = EpisodeRecorder(db, trial, 0.05)
    eid = rec.start()
    with db.read() as s:
        assert s.get(Episode, eid).incomplete is True
    loop.run_episode(FollowMode(), rec)
    digest = rec.complete()
    with db.read() as s:
        ep = s.get(Episode, eid)
        assert not ep.incomplete and ep.n_steps == 60 and ep.content_hash == digest
        arrays = episode_arrays(s, eid)
        timings = s.scalars(select(Step.timings).where(Step.episode_id == eid)).all()
    assert list(arrays["t"]) == list(range(60))
    assert episode_hash({k: arrays[k] for k in STEP_ARRAYS}) == digest
    assert all(t and "total" in t for t in timings)


KILL_SCRIPT = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from app.controller.loop import ControlLoop, LoopConfig, ReplayPoseInput, ReplayWizard
    from app.controller.modes import FollowMode
    from app.controller.recorder import EpisodeRecorder
    from app.controller.robot import MonotonicClock
    from app.controller.sim_pepper import SimulatedPepper
    from app.storage.db import Database

    url, trial = sys.argv[1], int(sys.argv[2])
    obs, joints = np.load(sys.argv[3]), np.load(sys.argv[4])
    clock = MonotonicClock()
    puppet, performer = SimulatedPepper(clock=clock), SimulatedPepper(clock=clock)
    puppet.connect(); performer.connect()
    # Tile the recording so the episode outlasts the kill.
    loop = ControlLoop(puppet, ReplayPoseInput(np.tile(obs, (20, 1))),
                       ReplayWizard(performer, np.tile(joints, (20, 1))), clock,
                       LoopConfig(steps=1200))
    rec = EpisodeRecorder(Database(url), trial, 0.05)
    eid = rec.start()
    print(eid, time.time(), flush=True)
    loop.run_episode(FollowMode(), rec)
    """
)


def test_killed_controller_keeps_flushed_steps(published, db, tmp_path):
    trial = make_trial(db)
    ep = woz(published)
    np.save(tmp_path / "obs.npy", ep.arrays["observation"])
    np.save(tmp_path / "joints.npy", ep.arrays["joints"])
    proc = subprocess.Popen(
        [sys.executable, "-c", KILL_SCRIPT, db.url, str(trial),
         str(tmp_path / "obs.npy"), str(tmp_path / "joints.npy")],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
        eid, started = int(line.split()[0]), float(line.split()[1])
        time.sleep(2.2)
        killed = time.time()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    elapsed = killed - started
    with db.read() as s:
        episode = s.get(Episode, eid)
        ts = list(s.scalars(select(Step.t).where(Step.episode_id == eid).order_by(Step.t)))
    assert episode.incomplete is True
    assert ts == list(range(len(ts)))  # contiguous from 0, none doubled
    assert len(ts) >= (elapsed - 1.0) / 0.05, (len(ts), elapsed)
    assert episode.n_steps <= len(ts)
    # A restarted controller finds it and leaves it as it is.
    assert eid in leftover_incomplete(db)
    with db.read() as s:
        assert s.get(Episode, eid).incomplete is True
