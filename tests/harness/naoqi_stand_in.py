"""A NAOqi stand-in served over the real qi protocol, in its own process.

Run as ``python -m tests.harness.naoqi_stand_in --serve tcp://127.0.0.1:PORT`` (``Server`` does
that), so a test can kill it the way a robot drops off the network. Its ALMotion is a
SimulatedPepper in real time, ALSystem reports a configurable NAOqi version and ALMemory serves
the battery and joint temperature keys (left out with ALSystem by ``--no-system``, a robot with
ALMotion alone).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from app.domain.robots import pepper as kin

ROOT = Path(__file__).resolve().parents[2]

# Effector points the stand-in reports, as in NAOqi (app.domain.robots.pepper docstring).
STAND_IN_POINTS = {"RArm": kin.HAND_POINT_R_GRIPPER, "RHand": kin.HAND_POINT_R_HAND}


class StandInMotion:
    """The ALMotion methods NaoqiPepper uses, backed by a real-time SimulatedPepper."""

    def __init__(self, version: str, slow_s: float) -> None:
        from app.controller.sim_pepper import SimulatedPepper

        self.sim = SimulatedPepper()
        self.sim.connect()
        self._version = version
        self._slow_s = slow_s
        self._stiffness = {n: 1.0 for n in kin.JOINT_NAMES}

    def setAngles(self, names, angles, speed):  # noqa: N802 - NAOqi's name
        self.sim.setAngles(list(names), list(angles), speed)

    def getAngles(self, names, use_sensors):  # noqa: N802
        time.sleep(self._slow_s)
        return self.sim.getAngles(list(names), bool(use_sensors))

    def setStiffnesses(self, names, value):  # noqa: N802
        self.sim.setStiffnesses(list(names), value)
        for n in names:
            self._stiffness[n] = float(value)

    def getStiffnesses(self, names):  # noqa: N802
        return [self._stiffness[n] for n in names]

    def getPosition(self, name, frame, use_sensors):  # noqa: N802
        if frame not in (1, 2):
            raise RuntimeError(f"stand-in serves FRAME_WORLD/FRAME_ROBOT only, not {frame}")
        q = np.array(self.sim.getAngles(list(kin.JOINT_NAMES), bool(use_sensors)))
        pos, rot = kin.forward_kinematics(q, STAND_IN_POINTS[name])
        return [float(v) for v in np.r_[pos, kin.rotation_to_wxyz(rot)]]

    def version(self):
        return self._version


class StandInSystem:
    def __init__(self, version: str) -> None:
        self._version = version

    def systemVersion(self):  # noqa: N802
        return self._version


class StandInMemory:
    """ALMemory's getListData over the sensor keys NaoqiPepper.health reads."""

    def __init__(self) -> None:
        from app.controller.naoqi_pepper import HEALTH_KEYS

        self.data = {k: 41.0 for k in HEALTH_KEYS[1:]}
        self.data[HEALTH_KEYS[0]] = 0.83
        self.data["Device/SubDeviceList/RElbowRoll/Temperature/Sensor/Value"] = 74.0

    def getListData(self, keys):  # noqa: N802 - NAOqi's name
        missing = [k for k in keys if k not in self.data]
        if missing:
            raise RuntimeError(f"ALMemory::getListData: unknown key {missing[0]}")
        return [self.data[k] for k in keys]


def serve(url: str, version: str, with_system: bool, slow_s: float) -> None:
    import qi

    session = qi.Session()
    session.listenStandalone(url)
    session.registerService("ALMotion", StandInMotion(version, slow_s))
    if with_system:
        session.registerService("ALSystem", StandInSystem(version))
        session.registerService("ALMemory", StandInMemory())
    print("ENDPOINT", session.endpoints()[0], flush=True)
    threading.Event().wait()


class Server:
    def __init__(self, port: int = 0, version: str = "2.5.10.7", system: bool = True,
                 slow_s: float = 0.0) -> None:  # fmt: skip
        cmd = [sys.executable, "-m", "tests.harness.naoqi_stand_in", "--serve",
               f"tcp://127.0.0.1:{port}", "--version", version, "--slow", str(slow_s)]  # fmt: skip
        if not system:
            cmd.append("--no-system")
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        self.proc = subprocess.Popen(
            cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env
        )
        assert self.proc.stdout is not None
        for line in self.proc.stdout:  # qi logs to stdout too; wait for our line
            if line.startswith("ENDPOINT"):
                self.url = line.split()[1]
                break
        else:
            raise RuntimeError(f"stand-in did not start (rc {self.proc.wait()})")
        self.port = int(self.url.rsplit(":", 1)[1])

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait()


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--serve", required=True)
    ap.add_argument("--version", default="2.5.10.7")
    ap.add_argument("--no-system", action="store_true")
    ap.add_argument("--slow", type=float, default=0.0)
    a = ap.parse_args()
    serve(a.serve, a.version, not a.no_system, a.slow)
