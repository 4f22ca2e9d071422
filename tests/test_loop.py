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
from tests.test_pose import astronaut, pose_model  # noqa: F401 - fixtures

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
        np.testing.assert_allclose(cmd[:resting], np.tile(kin.HOME_POSE, (resting, 1)), atol=1e-12)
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


# -- pose off the loop (issue 17): real frames, the real model, a fake clock ---------------------


class GatedCapture:
    """A real ``cv2.VideoCapture`` whose ``grab`` waits for a permit: the test decides when the
    pose thread may take its next frame, so what the loop sees does not depend on speed."""

    def __init__(self, path) -> None:
        import threading

        import cv2

        self.cap = cv2.VideoCapture(str(path))
        self.permits = threading.Semaphore(0)
        self.grabs = 0

    def allow(self, n: int = 1) -> None:
        for _ in range(n):
            self.permits.release()

    def isOpened(self) -> bool:  # noqa: N802 - VideoCapture's name
        return self.cap.isOpened()

    def grab(self) -> bool:
        self.permits.acquire()
        self.grabs += 1
        return self.cap.grab()

    def retrieve(self):
        return self.cap.retrieve()

    def set(self, prop, value) -> bool:
        return self.cap.set(prop, value)

    def release(self) -> None:
        self.allow(100)  # a thread still waiting for a frame may end
        self.cap.release()


@pytest.fixture(scope="module")
def person_video(tmp_path_factory, astronaut):  # noqa: F811 - the imported fixture
    import cv2

    from tests.test_pose import _frame_640x480

    path = tmp_path_factory.mktemp("video") / "person.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (640, 480))
    person = cv2.cvtColor(_frame_640x480(astronaut), cv2.COLOR_RGB2BGR)
    for k in range(6):
        writer.write(np.roll(person, 4 * k, axis=1))
    writer.release()
    return path


def wait_for(predicate, timeout: float = 60.0) -> None:
    """Poll in real time: the pose thread runs the real model at its own speed."""
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, "the pose thread did not produce a pose in time"
        time.sleep(0.005)


def pose_driven_mode():
    class PoseDriven(FollowMode):
        needs_pose = True
        needs_performer = False

        def command(self, observation, human_hand, performer):
            return None if observation is None else kin.HOME_POSE

    return PoseDriven()


def test_pose_thread_hands_over_the_newest_pose_and_refuses_old_ones(pose_model, person_video):  # noqa: F811
    from app.controller.loop import ThreadedVideoPoseInput

    clock = FakeClock(10.0)
    gate = GatedCapture(person_video)
    pose = ThreadedVideoPoseInput(
        str(person_video), pose_model, clock, max_age_s=0.17, fixed_lead_s=0.02, capture=gate
    )
    try:
        assert pose.capture(clock.now()) is None  # nothing estimated yet: no pose, no wait
        gate.allow(1)
        clock.advance(0.1)  # past the first capture time
        wait_for(lambda: pose.estimates == 1)
        first = pose.capture(clock.now())
        sample, taken = first
        assert sample.ok and taken == pytest.approx(10.1, abs=0.05)
        assert pose.frame_time(first) == taken
        # Today's rule (LatestPoseInput): usable up to max_age_s after its frame, then refused.
        assert pose.estimate(first, taken + 0.16) is sample
        assert pose.estimate(first, taken + 0.18) is None
        # A later frame replaces it: the loop always gets the newest.
        gate.allow(1)
        clock.advance(0.1)
        wait_for(lambda: pose.estimates == 2)
        second = pose.capture(clock.now())
        assert second[1] > taken and second[0].ok
        assert second[0].t > sample.t  # MediaPipe's timestamps follow the capture times
        assert pose.error is None
        st = pose.status()
        assert st["estimates"] == 2 and st["model"] == pose_model.name
    finally:
        pose.close()


def test_pose_thread_pins_mediapipe_to_its_cpus_and_the_loop_off_them(pose_model, person_video):  # noqa: F811
    import os
    import threading

    from app.controller.loop import ThreadedVideoPoseInput, split_cpus

    allowed = frozenset(os.sched_getaffinity(0))
    assert split_cpus(None) == (frozenset(), frozenset())
    with pytest.raises(ValueError, match="not among"):
        split_cpus({max(allowed) + 1})
    with pytest.raises(ValueError, match="'auto', None"):
        split_cpus("all")
    if len(allowed) < 2:
        assert split_cpus("auto") == (frozenset(), frozenset())
        pytest.skip("pinning needs two CPUs")
    pose_cpus, loop_cpus = split_cpus("auto")
    assert pose_cpus == {max(allowed)} and loop_cpus == allowed - pose_cpus

    before = {int(t) for t in os.listdir("/proc/self/task")}
    clock = FakeClock()
    gate = GatedCapture(person_video)
    seen: dict[str, frozenset[int]] = {}

    def loop_thread() -> None:
        pose.start(clock.now())  # what the loop calls first, in its own thread
        seen["loop"] = frozenset(os.sched_getaffinity(0))

    pose = ThreadedVideoPoseInput(
        str(person_video), pose_model, clock, fixed_lead_s=0.02, capture=gate, cpus="auto"
    )
    try:
        started = {int(t) for t in os.listdir("/proc/self/task")} - before
        # The pose thread and every thread MediaPipe started for its landmarker.
        assert len(started) >= 2
        assert {frozenset(os.sched_getaffinity(t)) for t in started} == {pose_cpus}
        gate.allow(1)
        clock.advance(0.1)
        wait_for(lambda: pose.estimates == 1)
        assert pose.error is None
        t = threading.Thread(target=loop_thread)
        t.start()
        t.join()
        assert seen["loop"] == loop_cpus
        # The thread that made the input is not moved.
        assert frozenset(os.sched_getaffinity(0)) == allowed
    finally:
        pose.close()


def test_the_loop_never_waits_for_the_pose_thread(pose_model, person_video):  # noqa: F811
    from app.controller.loop import ThreadedVideoPoseInput

    clock = FakeClock()
    puppet = SimulatedPepper(clock=clock)
    puppet.connect()
    gate = GatedCapture(person_video)
    pose = ThreadedVideoPoseInput(
        str(person_video), pose_model, clock, max_age_s=0.17, fixed_lead_s=0.02, capture=gate
    )
    loop = ControlLoop(puppet, pose, None, clock, LoopConfig(watchdog_s=0.52))
    try:
        # The thread is stuck waiting for a frame: every step runs on time, without a pose.
        rows: list[dict] = []
        res = loop.run_episode(pose_driven_mode(), rows.append, steps=20)
        assert res.steps == 20 and res.late_steps == 0 and res.no_pose_steps == 20
        assert pose.estimates == 0 and all(r["observation"] is None for r in rows)
        assert res.watchdog_steps > 0  # no pose for longer than the watchdog: the puppet holds

        # One frame through; the thread then waits again. The steps use that pose while it is
        # younger than max_age_s (0.17 s: 4 steps), and refuse it after.
        gate.allow(1)
        wait_for(lambda: pose.estimates == 1)
        _, taken = pose.capture(clock.now())
        rows = []
        t0 = clock.now()
        res = loop.run_episode(pose_driven_mode(), rows.append, steps=8)
        assert res.steps == 8 and pose.estimates == 1
        ages = [t0 + r["timestamp"] - taken for r in rows]
        used = [r["observation"] is not None for r in rows]
        assert used == [a <= 0.17 + 1e-9 for a in ages]
        assert used[:3] == [True] * 3 and not any(used[4:])
        for r in rows:
            if r["observation"] is not None:
                # frame→command includes how old the pose's frame was when the step took it.
                t = r["timings"]
                assert t["age"] >= 0 and t["frame_to_command"] >= t["age"]
            else:
                assert "frame_to_command" not in r["timings"]
        # Closed while the thread waits in a grab: the grab ends with the capture's release,
        # and no estimate runs after it (the model was once closed under a running estimate).
        n = pose.estimates
        pose.close()
        assert not pose._thread.is_alive() and pose.estimates == n
    finally:
        pose.close()


def test_controller_video_source_runs_in_its_own_thread(imported_db, pose_model, person_video):  # noqa: F811
    import httpx

    from tests.conftest import start_controller

    with start_controller(imported_db.url, "--pose", "video", "--video", str(person_video)) as base:
        deadline = time.monotonic() + 60
        while True:
            st = httpx.get(base + "/state").json()
            if st["pose_ok"] or time.monotonic() > deadline:
                break
            time.sleep(0.1)
    assert st["pose_source"] == "video" and st["pose_ok"] is True
    thread = st["pose_thread"]
    assert thread["model"] == "pose_landmarker_full.task" and thread["error"] is None
    assert thread["estimates"] > 0 and thread["max_age_s"] == pytest.approx(0.2)
    # Between episodes the live view shows the newest pose: a plausible forearm.
    wrist, elbow = np.array(st["skeleton"]["wrist"]), np.array(st["skeleton"]["elbow"])
    assert 0.12 < np.linalg.norm(wrist - elbow) < 0.40


def test_controller_pose_in_step_estimates_inside_the_step(imported_db, pose_model, person_video):  # noqa: F811
    """``--pose-in-step``: no pose thread; the step's own capture and estimate give the pose."""
    from app.controller.loop import VideoPoseInput
    from app.controller.service import Controller

    c = Controller(imported_db, "sim", None, None, "video", str(person_video), None,
                   pose_in_step=True)  # fmt: skip
    try:
        assert c.pose_thread is None and isinstance(c._live_pose, VideoPoseInput)
        frame = c._live_pose.capture(0.0)
        sample = c._live_pose.estimate(frame, 0.0)
        assert sample is not None and sample.ok
        assert 0.12 < np.linalg.norm(np.asarray(sample.wrist) - np.asarray(sample.elbow)) < 0.40
    finally:
        c.close()


@pytest.mark.parametrize("model", ["lite", "full"])
def test_episode_names_the_pose_source_and_model_that_made_it(
    model,
    imported_db,
    pose_model,  # noqa: F811 - the imported fixture: builds Full if it is missing
    person_video,
    client_for,
):
    """Lite, Full and Heavy place the same arm centimetres apart: an episode says which one
    produced its observations, on its page and in its export."""
    from app.controller.pose import PoseModelError, check_pose_model, model_path_for
    from app.controller.service import Controller, EpisodeRequest
    from app.storage.models import Episode
    from tests.conftest import replay_and_trial

    try:
        check_pose_model(model_path_for(model))
    except PoseModelError as e:
        pytest.skip(f"{model} not built: {e}")
    replay, trial = replay_and_trial(imported_db, "wizard_of_oz", study_id=3)
    c = Controller(imported_db, "sim", None, None, "video", str(person_video), None,
                   pose_model=model)  # fmt: skip
    try:
        assert c.state()["pose_thread"]["model"] == f"pose_landmarker_{model}.task"
        eid = c.start_episode(
            EpisodeRequest(
                trial_id=trial,
                mode="wizard_of_oz",
                study_id=3,
                replay_episode_id=replay.id,
                steps=10,
            )  # fmt: skip
        )
        wait_for(lambda: not c.running, timeout=30)
    finally:
        c.close()
    with imported_db.read() as s:
        ep = s.get(Episode, eid)
        assert ep.flags == ["mode:wizard_of_oz", f"pose:video:{model}"] and ep.n_steps == 10
    client = client_for(imported_db)
    assert f"pose:video:{model}" in client.get(f"/episodes/{eid}").text
    assert f"pose:video:{model}" in client.get(f"/api/episodes/{eid}").json()["flags"]


def test_controller_pose_cpus_option(imported_db, pose_model, person_video):  # noqa: F811
    from app.controller.loop import split_cpus
    from app.controller.service import Controller, main

    for choice, want in ((None, (frozenset(), frozenset())), ("auto", split_cpus("auto"))):
        c = Controller(imported_db, "sim", None, None, "video", str(person_video), None,
                       pose_cpus=choice)  # fmt: skip
        try:
            assert (c.pose_thread.pose_cpus, c.pose_thread.loop_cpus) == want
        finally:
            c.close()
    with pytest.raises(SystemExit) as exc:
        main(["--pose", "video", "--video", str(person_video), "--pose-cpus", "all"])
    assert exc.value.code == 2
