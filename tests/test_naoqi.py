"""NaoqiPepper against a NAOqi stand-in served over the real qi protocol.

The stand-in (tests/harness/naoqi_stand_in.py) runs in its own process, so a test can kill it
the way a robot drops off the network. Its ALMotion is a SimulatedPepper in real time,
ALSystem reports a configurable NAOqi version and ALMemory serves the battery and joint
temperature keys (left out with ALSystem by ``system=False``, a robot with ALMotion alone).
"""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from app.controller.naoqi_pepper import NaoqiPepper, parse_version, robot_url
from app.controller.robot import (
    RobotDisconnected,
    RobotError,
    RobotNotConnected,
    RobotTimeout,
)
from app.domain.robots import pepper as kin
from tests.harness.naoqi_stand_in import Server


@pytest.fixture
def server():
    servers: list[Server] = []

    def start(**kw) -> Server:
        s = Server(**kw)
        servers.append(s)
        return s

    yield start
    for s in servers:
        s.kill()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_url_and_version_parsing():
    assert robot_url("192.168.1.10") == "tcp://192.168.1.10:9559"
    assert robot_url("10.0.0.2:9503") == "tcp://10.0.0.2:9503"
    assert robot_url("tcp://pepper.local:9559") == "tcp://pepper.local:9559"
    assert parse_version("2.5.10.7") == (2, 5)
    with pytest.raises(RobotError, match="version"):
        parse_version("unknown")


def test_observe_act_and_stiffness(server):
    import qi

    srv = server()
    robot = NaoqiPepper(srv.url)
    with pytest.raises(RobotNotConnected):
        robot.observe()
    robot.connect()
    try:
        assert robot.version == "2.5.10.7"
        obs = robot.observe()
        assert np.allclose(obs.joints, kin.HOME_POSE)
        pos, ori = kin.hand_pose(obs.joints, kin.HAND_POINT_R_GRIPPER)
        assert np.allclose(obs.hand_position, pos) and np.allclose(obs.hand_orientation, ori)

        target = kin.HOME_POSE + np.array([-0.3, -0.1, 0.2, 0.3, 0.4, 9.0])  # HipRoll clamps
        sent = robot.send_action(target, 1.0)
        assert sent[5] == pytest.approx(kin.UPPER[5])
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and not np.allclose(robot.observe().joints, sent):
            time.sleep(0.05)
        assert np.allclose(robot.observe().joints, sent, atol=1e-9)

        robot.set_stiffness(0.0)
        raw = qi.Session()
        raw.connect(srv.url)
        assert raw.service("ALMotion").getStiffnesses(list(kin.JOINT_NAMES)) == [0.0] * 6
        raw.close()
    finally:
        robot.disconnect()
    assert not robot.connected


def test_closed_port_fails_fast_and_clearly():
    url = f"tcp://127.0.0.1:{_free_port()}"
    robot = NaoqiPepper(url, connect_timeout_s=5.0)
    t0 = time.monotonic()
    with pytest.raises(
        RobotError, match=r"cannot connect to Pepper at tcp://127\.0\.0\.1:\d+: .*refused"
    ):
        robot.connect()
    assert time.monotonic() - t0 < 1.0


def test_silent_peer_hits_the_connect_timeout():
    """A TCP port that accepts but never speaks qi: connect must give up at the deadline."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    try:
        robot = NaoqiPepper(f"tcp://127.0.0.1:{listener.getsockname()[1]}", connect_timeout_s=0.5)
        t0 = time.monotonic()
        with pytest.raises(RobotError, match="cannot connect"):
            robot.connect()
        assert 0.4 < time.monotonic() - t0 < 3.0
    finally:
        listener.close()


@pytest.mark.parametrize("version", ["1.14.5", "2.10.1", "3.0.0"])
def test_unsupported_version_is_refused(server, version):
    srv = server(version=version)
    with pytest.raises(RobotError, match=rf"NAOqi {version} .* not supported"):
        NaoqiPepper(srv.url).connect()


def test_version_from_almotion_without_alsystem(server):
    srv = server(version="2.9.5.172", system=False)
    robot = NaoqiPepper(srv.url)
    robot.connect()
    assert robot.version == "2.9.5.172"
    # No ALMemory either: health says why instead of failing the robot.
    health = robot.health()
    assert health["available"] is False and "ALMemory" in health["reason"]
    robot.observe()  # the motion session is unaffected
    robot.disconnect()


def test_health_from_almemory(server):
    srv = server()
    robot = NaoqiPepper(srv.url)
    robot.connect()
    health = robot.health()
    assert health["available"] is True
    assert health["battery"] == pytest.approx(0.83)
    assert set(health["temperatures_c"]) == set(kin.JOINT_NAMES)
    assert health["temperatures_c"]["RShoulderPitch"] == pytest.approx(41.0)
    assert health["hot_joints"] == ["RElbowRoll"]  # 74 deg C, over the warning level
    robot.disconnect()
    with pytest.raises(RobotNotConnected):
        robot.health()


def test_call_deadline(server):
    srv = server(slow_s=2.0)
    robot = NaoqiPepper(srv.url, call_timeout_s=0.3)
    robot.connect()
    with pytest.raises(RobotTimeout, match="did not answer getAngles within 0.3 s"):
        robot.observe()
    with pytest.raises(RobotDisconnected):
        robot.send_action(kin.HOME_POSE, 0.5)
    robot.disconnect()


def test_server_killed_mid_episode_then_reconnect(server):
    srv = server()
    robot = NaoqiPepper(srv.url, call_timeout_s=1.0)
    robot.connect()
    target = kin.HOME_POSE.copy()
    for step in range(6):
        robot.observe()
        target[0] -= 0.05
        robot.send_action(target, 0.2)
        if step == 2:
            srv.kill()
            with pytest.raises(RobotDisconnected, match="lost"):
                for _ in range(3):  # the loss may show on the first call or the next one
                    robot.observe()
                    robot.send_action(target, 0.2)
            break
    assert not robot.connected
    with pytest.raises(RobotDisconnected, match="reconnect"):
        robot.observe()
    with pytest.raises(RobotError, match="cannot connect"):
        robot.reconnect()  # nobody listens yet

    server(port=srv.port)  # the robot comes back on the same address
    robot.reconnect()
    assert robot.connected
    assert np.allclose(robot.observe().joints, kin.HOME_POSE)  # a fresh robot at home
    robot.disconnect()
