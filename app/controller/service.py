"""The controller process: the control loop in its own process, with a small HTTP API.

Run with ``python -m app controller`` (``main``). It owns the robots and the pose source, runs one
episode at a time in a loop thread and records every step into the study database
(``app.config.get_settings().database_url``) while the episode runs (``recorder``).

API:

* ``POST /episodes`` {trial_id, mode, study_id?, r_div?, steps?, step_period?,
  replay_episode_id?} starts recording an episode for an existing Trial and returns its id.
  ``replay_episode_id`` replays that stored episode's poses (pose source ``replay``) and, with the
  simulated robot, moves the simulated performer along its recorded joints. ``r_div`` defaults to
  the study's configured value. ``phi_prior_steps`` (RBF-1/RBF-6 diversions) defaults to the prior
  from the study's earlier normal-mode episodes (``app.controller.diversion_prior``); the value used
  is in the episode's mode info and in ``/state``'s ``last_episode``.
* ``POST /stop`` ends the running episode early (kept, incomplete, flagged "stopped").
* ``POST /estop`` / ``POST /estop/release``: the emergency stop (see ``loop``). ``/estop``
  answers the id of the episode it stopped; those pressed on the live page (not forwarded by the
  web server, which audits its own) are audited here. A release from the live page confirms the
  session the e-stop concerns (``{"confirm_session_id": N}``, app.storage.estop), named by
  ``GET /estop/session``.
* ``GET /state``: mode, step, episode id, pose ok, joints, loop timing p50/p99, late steps, health;
  between episodes also ``robot_health`` (a real Pepper's battery and joint temperatures from
  ALMemory; {} for the simulator).
* ``GET /live``: Server-Sent Events, one ``data:`` JSON message per ``live_period_s`` (20 Hz by
  default, at least the 10 Hz a live view needs) with the state and the pose skeleton (wrist and
  elbow). SSE rather than a WebSocket: the view only listens.
* ``GET /``: a minimal live view with the e-stop button.
* ``GET /camera`` and the WebSocket ``/camera/ws``: the browser camera (``--pose browser``): the
  page sends JPEG frames, the controller estimates the pose and acks each frame
  (``browser_camera``). ``/state`` then has ``browser_camera`` (connection, frame counts, age of
  the newest frame, per-frame latency), and between episodes its ``pose_ok`` and skeleton are the
  browser pose of now, so the camera can be placed before an episode starts.

Episodes left incomplete by an earlier run (a crash, a kill) are listed in ``/state`` as
``leftover_incomplete`` and stay as they are.

Who may do what (issue #14; the robot moves next to a person): ``/episodes``, ``/stop`` and the
live stream take only requests signed by the web server (``app.signing``); ``/estop`` needs no
login (stopping is always safe); ``/estop/release`` needs the web server's signature or an
experimenter logged in on the live page. The live page and the camera page need a login: the
web app's ``/controller`` hands a logged-in user a one-minute ticket that becomes this
process's cookie. Every POST refuses the content types a cross-origin form can send without a
CORS preflight and any ``Origin`` but this server's own, so no web page in the experimenter's
browser can press a button here. ``GET /state`` stays readable for health checks.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import threading
import traceback
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Request, WebSocket
from fastapi.responses import HTMLResponse, RedirectResponse, StreamingResponse
from pydantic import BaseModel, Field

from app import signing
from app.controller import browser_camera
from app.controller.diversion_prior import WAITING_RBFS, study_prior
from app.controller.loop import (
    ControlLoop,
    LoopConfig,
    PerformerInput,
    PoseInput,
    ReplayPoseInput,
    ReplayWizard,
    RobotPerformer,
    ThreadedVideoPoseInput,
    VideoPoseInput,
)
from app.controller.modes import make_mode, validate_mode
from app.controller.pose import DEFAULT_POSE_MODEL, model_path_for
from app.controller.recorder import EpisodeRecorder, json_safe, leftover_incomplete
from app.controller.robot import Clock, MonotonicClock, Robot
from app.domain.diversion import DiversionParams
from app.domain.tasks import FISTBUMP
from app.storage import audit
from app.storage import estop as estops
from app.storage.db import Database
from app.storage.models import Study
from app.storage.repo import episode_arrays

ROOT = Path(__file__).resolve().parents[2]
HEALTH_PERIOD_S = 5.0


log = logging.getLogger(__name__)


class EpisodeRequest(BaseModel):
    trial_id: int
    mode: str
    study_id: int | None = None
    r_div: float | None = Field(None, gt=0)
    phi_prior_steps: float | None = Field(None, ge=0)
    steps: int = Field(FISTBUMP.steps, ge=1, le=10000)
    step_period: float = Field(FISTBUMP.step_period, gt=0, le=10)
    replay_episode_id: int | None = None


class ReleaseIn(BaseModel):
    # The session the person releasing confirms is at the robot (app.storage.estop).
    confirm_session_id: int | None = None


class Controller:
    """Robots, pose source and the loop thread; one episode at a time."""

    def __init__(
        self,
        db: Database,
        robot: str = "sim",
        robot_url: str | None = None,
        performer_url: str | None = None,
        pose: str = "replay",
        video: str | None = None,
        camera: int = 0,
        clock: Clock | None = None,
        watchdog_s: float = 0.5,
        live_period_s: float = 0.05,
        browser_max_age_s: float = browser_camera.DEFAULT_MAX_AGE_S,
        browser_period_s: float = browser_camera.DEFAULT_PERIOD_S,
        pose_model: str = DEFAULT_POSE_MODEL,
        pose_in_step: bool = False,
        pose_cpus: str | None = None,
    ) -> None:
        self.db = db
        # Names this process in /state: the web server tells a restarted controller from one
        # that was out of reach for a moment (app.services.incidents).
        self.boot_id = uuid.uuid4().hex
        self.clock = clock or MonotonicClock()
        self.robot_kind, self.pose_kind = robot, pose
        self.video, self.camera = video, camera
        self.watchdog_s = watchdog_s
        self.live_period_s = live_period_s
        self.puppet, self.performer_robot = self._robots(robot, robot_url, performer_url)
        self.puppet.connect()
        if self.performer_robot is not None:
            self.performer_robot.connect()
            self.performer_robot.set_stiffness(0.0)
        self._live_pose: PoseInput | None = None
        self.browser_camera: browser_camera.BrowserCamera | None = None
        self.pose_thread: ThreadedVideoPoseInput | None = None
        self.pose_model = pose_model
        model_path = model_path_for(pose_model)
        source = camera if pose == "camera" else str(video)
        if pose in ("camera", "video") and pose_in_step:
            # Each step captures and estimates itself: the freshest pose a step can have, but a
            # slow estimate makes the step late (README, benchmarks).
            self._live_pose = VideoPoseInput(source, model_path)
        elif pose in ("camera", "video"):
            # Capture and pose in their own thread: a step never waits for the model.
            self.pose_thread = ThreadedVideoPoseInput(
                source, model_path, self.clock, cpus=pose_cpus
            )
            self._live_pose = self.pose_thread
        elif pose == "browser":
            self.browser_camera = browser_camera.BrowserCamera(
                self.clock, browser_max_age_s, browser_period_s, model_path
            )
            self._live_pose = self.browser_camera
        self.loop = ControlLoop(self.puppet, None, None, self.clock, LoopConfig())
        self.leftover = leftover_incomplete(db)
        self._thread: threading.Thread | None = None
        # _lock: the robot between episodes, and the moment the loop thread starts; held only
        # for robot calls, never across database I/O. _start_lock: one episode start at a
        # time, across its database reads and the episode row's write, which can wait seconds
        # for SQLite's write lock on a busy lab day (a /state asked meanwhile must not).
        self._lock = threading.Lock()
        self._start_lock = threading.Lock()
        self.last_error: str | None = None
        self.last_episode: dict[str, Any] | None = None
        # Each recorded normal episode's prior entry, computed once (app.controller.diversion_prior).
        self._reference_cache: dict = {}
        self._health: tuple[float, dict[str, Any]] | None = None
        self.loop.go_home()

    def _robots(
        self, kind: str, url: str | None, performer_url: str | None
    ) -> tuple[Robot, Robot | None]:
        if kind == "sim":
            from app.controller.sim_pepper import SimulatedPepper

            return SimulatedPepper(clock=self.clock), SimulatedPepper(clock=self.clock)
        if kind == "naoqi":
            from app.controller.naoqi_pepper import NaoqiPepper

            if not url:
                raise ValueError("--robot naoqi needs --robot-url tcp://IP:9559")
            performer = NaoqiPepper(performer_url) if performer_url else None
            return NaoqiPepper(url), performer
        raise ValueError(f"unknown robot kind {kind!r} (sim or naoqi)")

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start_episode(self, req: EpisodeRequest) -> int:
        try:
            validate_mode(req.mode)
        except ValueError as exc:
            raise HTTPException(422, str(exc)) from None
        with self._start_lock:
            if self.running:
                raise HTTPException(409, "an episode is running")
            if self.loop.estopped:
                raise HTTPException(409, "emergency stop engaged: release it first")
            r_div = req.r_div
            if r_div is None and req.study_id is not None:
                with self.db.read() as s:
                    study = s.get(Study, req.study_id)
                    if study is None:
                        raise HTTPException(404, f"study {req.study_id} not found")
                    r_div = float((study.config or {}).get("r_div", 0.5))
            pose, performer = self._inputs(req)
            mode = make_mode(
                req.mode, r_div or 0.5, self._load_policy, self._diversion_params(req, r_div)
            )
            self.loop.pose, self.loop.performer = pose, performer
            self.loop.config = LoopConfig(
                steps=req.steps, step_period=req.step_period, watchdog_s=self.watchdog_s
            )
            recorder = EpisodeRecorder(
                self.db,
                req.trial_id,
                req.step_period,
                flags=[f"mode:{req.mode}", self._pose_flag(req)],
            )
            try:
                episode_id = recorder.start()
            except Exception as exc:
                raise HTTPException(404, str(exc)) from None
            with self._lock:
                self._thread = threading.Thread(
                    target=self._run, args=(mode, recorder, episode_id), daemon=True, name="loop"
                )
                self._thread.start()
            return episode_id

    def _pose_flag(self, req: EpisodeRequest) -> str:
        """Where the episode's poses come from, kept with it: the live sources name their
        model, since Lite, Full and Heavy place the same arm centimetres apart (README)."""
        if self.pose_kind == "replay":
            return f"pose:replay:episode {req.replay_episode_id}"
        return f"pose:{self.pose_kind}:{self.pose_model}"

    def _diversion_params(self, req: EpisodeRequest, r_div: float | None) -> DiversionParams | None:
        rbf = req.mode.partition(":")[2]
        if not req.mode.startswith("diversion:") or rbf not in WAITING_RBFS:
            return None
        prior = req.phi_prior_steps
        if prior is None and req.study_id is not None:
            found = study_prior(self.db, req.study_id, rbf, cache=self._reference_cache)
            prior = found.phi_prior_steps
        return DiversionParams(r_div=r_div or 0.5, phi_prior_steps=prior)

    def _inputs(self, req: EpisodeRequest) -> tuple[PoseInput | None, PerformerInput | None]:
        arrays: dict[str, Any] | None = None
        if req.replay_episode_id is not None:
            with self.db.read() as s:
                arrays = episode_arrays(s, req.replay_episode_id)
            if arrays["t"].size == 0:
                raise HTTPException(404, f"episode {req.replay_episode_id} has no steps")
        pose: PoseInput | None = self._live_pose
        if self.pose_kind == "replay":
            if arrays is None or arrays["observation"] is None:
                raise HTTPException(422, "pose source 'replay' needs replay_episode_id")
            pose = ReplayPoseInput(arrays["observation"], req.step_period)
        performer: PerformerInput | None = None
        if self.robot_kind == "sim":
            if arrays is not None and arrays["joints"] is not None:
                # Published episodes store the performer's joints as "joints"; controller
                # episodes store them as "performer_joints".
                joints = arrays.get("performer_joints")
                joints = arrays["joints"] if joints is None else joints
                performer = ReplayWizard(self.performer_robot, joints, req.step_period)
        elif self.performer_robot is not None:
            performer = RobotPerformer(self.performer_robot)
        return pose, performer

    def _load_policy(self, model_id: int):
        # The first load in a process imports torch (2.6-2.8 s measured here), so the first BC
        # start of a controller answers slower than the others; the web server waits for it
        # (app.web.runner.RECORD_TIMEOUT_S). Importing it in a thread at start instead took
        # the interpreter from the pose thread and the loop: an episode started then lost
        # poses and ran late (tests/test_tracking_fit.py in CI).
        from app.bc.store import load_model

        return load_model(self.db, model_id)

    def _run(self, mode, recorder: EpisodeRecorder, episode_id: int) -> None:
        try:
            result = self.loop.run_episode(mode, recorder, episode_id=episode_id)
            info = result.mode_info
            if result.estopped:
                recorder.abort("estopped", info)
            elif result.steps < self.loop.config.steps:
                recorder.abort("stopped", info)
            else:
                recorder.complete(info)
            log.info(
                "episode %s: %s after %d steps (late %d, no pose %d)", episode_id,
                "estopped" if result.estopped
                else ("stopped" if result.steps < self.loop.config.steps else "complete"),
                result.steps, result.late_steps, result.no_pose_steps,
            )  # fmt: skip
            self.last_episode = {
                "episode_id": episode_id, "steps": result.steps, "late_steps": result.late_steps,
                "estopped": result.estopped, "watchdog_steps": result.watchdog_steps,
                "no_pose_steps": result.no_pose_steps, "timing": result.timing_summary(),
                "mode_info": json_safe(info),
            }  # fmt: skip
        except Exception:
            self.last_error = traceback.format_exc(limit=5)
            log.exception("episode %s: the loop failed; kept incomplete", episode_id)
            try:
                recorder.abort("error")
            except Exception:
                self.last_error += "\n(abort failed too)"
                log.exception("episode %s: marking it incomplete failed too", episode_id)
        finally:
            if not self.loop.estopped:
                self.loop.go_home()

    def stop(self) -> None:
        self.loop.request_stop()

    def estop(self) -> int | None:
        """Stop now; the id of the episode it stopped (None between episodes)."""
        running = self.running
        log.warning("e-stop")
        self.loop.estop()
        # No loop step will come: halt from here (the loop thread is not using the robot).
        self._while_idle(self.loop.halt)
        episode_id = self.loop.state.get("episode_id") if running else None
        return int(episode_id) if episode_id is not None else None

    def report_cut_off(self) -> dict[int, list[int]]:
        """At start: audit, on each session, the episodes an earlier run left unfinished (it
        was killed or lost mid-recording) that no restart reported yet."""
        with self.db.write() as s:
            found = estops.cut_off_episodes(s)
            for sid, eids in found.items():
                audit.record(
                    s, "controller", estops.RESTARTED, estops.session_target(sid),
                    {"episodes_cut_off": eids, "boot_id": self.boot_id},
                )  # fmt: skip
        return found

    def audit_direct(self, actor: str, action: str, details: dict[str, Any]) -> None:
        """Audit an e-stop or release pressed on this process's own live page (the web server
        audits those it forwards), on the session it concerns."""
        try:
            with self.db.write() as s:
                target = None
                if action == estops.ESTOP:
                    eid = details.get("episode_id")
                    place = estops.episode_place(s, eid) if eid is not None else None
                    if place is not None:
                        target, details = (
                            estops.session_target(place[0]),
                            details | {"trial": place[1]},
                        )
                else:
                    label = estops.concerned_session(s)
                    target = estops.session_target(label["session_id"] if label else None)
                audit.record(s, actor, action, target, details)
        except Exception:
            # The robot is stopped (or released) already: a failed audit must not hide that.
            log.exception("auditing the live page's %s failed", action)

    def _while_idle(self, use_robot: Callable[[], None]) -> None:
        """Run ``use_robot`` if no episode runs, under the lock the loop thread starts under,
        so that none can start meanwhile (and never behind an episode start's database I/O)."""
        if self.running:
            return
        with self._lock:
            if not self.running:
                use_robot()

    def release(self) -> None:
        self.loop.release_estop()
        if not self.running:
            self.loop.go_home()

    def state(self) -> dict[str, Any]:
        s = self.loop.snapshot()
        if self.browser_camera is not None:
            s["browser_camera"] = self.browser_camera.status()
            if not self.running:
                # No loop step reads the camera now: report the browser pose of now (or none).
                sample = self.browser_camera.current()
                ok = sample is not None and sample.ok
                s["pose_ok"] = ok
                s["observation"] = sample.observation().tolist() if ok else None
        if self.pose_thread is not None:
            s["pose_thread"] = self.pose_thread.status()
            if not self.running:
                newest = self.pose_thread.newest()
                if newest is not None and newest.ok:
                    s["pose_ok"], s["observation"] = True, newest.observation().tolist()
                else:
                    s["pose_ok"], s["observation"] = False, None
        obs = s.get("observation")
        s.update(
            running=self.running,
            robot=self.robot_kind,
            pose_source=self.pose_kind,
            skeleton=None if obs is None else {"wrist": obs[:3], "elbow": obs[3:]},
            leftover_incomplete=self.leftover,
            boot_id=self.boot_id,
            last_episode=self.last_episode,
            health="error" if self.last_error else ("estop" if s.get("estop") else "ok"),
            last_error=self.last_error,
        )

        def read_robot() -> None:
            # The loop thread is not using the robot: report the pose measured now, and its
            # battery and joint temperatures (read at most every HEALTH_PERIOD_S; between
            # episodes only, so a slow answer can never cost the loop a step).
            s["joints"] = self.puppet.observe().joints.tolist()
            now = self.clock.now()
            if self._health is None or now - self._health[0] >= HEALTH_PERIOD_S:
                self._health = (now, self.puppet.health())

        self._while_idle(read_robot)
        s["robot_health"] = None if self._health is None else self._health[1]
        return s

    def close(self) -> None:
        self.loop.request_stop()
        if self._thread is not None:
            self._thread.join(timeout=5)
        if self._live_pose is not None:
            self._live_pose.close()
        self.puppet.disconnect()
        if self.performer_robot is not None:
            self.performer_robot.disconnect()


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(type(obj).__name__)


LOGIN_COOKIE = "controller_login"
LOGIN_MAX_AGE_S = 8 * 3600
# What an HTML form (or a no-preflight fetch) can send cross-origin: refused on every POST.
FORM_TYPES = ("application/x-www-form-urlencoded", "multipart/form-data", "text/plain")
COMMAND_ROLES = ("experimenter", "admin")


class Guard:
    """The controller's access rules; see the module docstring."""

    def __init__(self, secret: str, app_url: str) -> None:
        self.secret = secret
        self.app_url = app_url.rstrip("/")
        self.verifier = signing.RequestVerifier(secret)
        # Requests refused, in /state: an attempt from a foreign page or host shows up there.
        self.refused = 0

    def refuse(self, request: Request, status: int, detail: str) -> HTTPException:
        self.refused += 1
        log.warning(
            "event=controller_refused path=%s origin=%s client=%s status=%d reason=%s",
            request.url.path, request.headers.get("origin"),
            request.client.host if request.client else None, status, detail,
        )  # fmt: skip
        return HTTPException(status, detail)

    def login(self, request: Request) -> dict[str, Any] | None:
        raw = request.cookies.get(LOGIN_COOKIE)
        return signing.read_cookie(self.secret, raw, LOGIN_MAX_AGE_S) if raw else None

    def same_origin(self, request: Request) -> None:
        origin = request.headers.get("origin")
        own = f"{request.url.scheme}://{request.headers.get('host', '')}"
        if origin is not None and origin != own:
            raise self.refuse(request, 403, f"cross-origin request from {origin} refused")

    async def post_checks(self, request: Request) -> None:
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype in FORM_TYPES:
            raise self.refuse(request, 415, f"{ctype} is not accepted; send JSON")
        self.same_origin(request)

    async def signed(self, request: Request) -> bool:
        """True when the web server signed this request."""
        header = request.headers.get(signing.HEADER)
        if header is None:
            return False
        body = await request.body()
        why = self.verifier.check(header, request.method, request.url.path, body)
        if why:
            raise self.refuse(request, 403, why)
        return True

    async def web_server(self, request: Request) -> None:
        await self.post_checks(request)
        if not await self.signed(request):
            raise self.refuse(
                request, 401, f"missing {signing.HEADER}: commands come from the web app"
            )

    async def reader(self, request: Request) -> None:
        """The live stream: the web server (signed) or a logged-in user of the live page."""
        if await self.signed(request) or self.login(request):
            return
        raise self.refuse(request, 401, f"log in through the web app: {self.app_url}/controller")

    async def experimenter(self, request: Request) -> str | None:
        """Who releases the e-stop: None for the web server (it audits), else the user."""
        await self.post_checks(request)
        if await self.signed(request):
            return None
        login = self.login(request)
        if login is None or login.get("role") not in COMMAND_ROLES:
            raise self.refuse(
                request,
                401,
                "releasing the e-stop needs an experimenter logged in through the web app",
            )
        return str(login["user"])


def create_app(controller: Controller, secret: str, app_url: str) -> FastAPI:
    app = FastAPI(title="pofw controller", docs_url=None, redoc_url=None, openapi_url=None)
    app.state.controller = controller
    guard = Guard(secret, app_url)
    app.state.guard = guard

    @app.post("/episodes", dependencies=[Depends(guard.web_server)])
    def post_episode(req: EpisodeRequest) -> dict[str, Any]:
        return {"episode_id": controller.start_episode(req)}

    @app.post("/stop", dependencies=[Depends(guard.web_server)])
    def post_stop() -> dict[str, Any]:
        controller.stop()
        return {"ok": True}

    async def from_web_server(request: Request) -> bool:
        await guard.post_checks(request)
        try:
            return await guard.signed(request)
        except HTTPException:
            return False  # an e-stop is never refused: it is audited here as a direct one

    def _client_host(request: Request) -> str | None:
        return request.client.host if request.client else None

    @app.post("/estop")
    def post_estop(request: Request, signed: bool = Depends(from_web_server)) -> dict[str, Any]:
        episode_id = controller.estop()
        if not signed:
            # The web server audits the e-stops it forwards; this one came from elsewhere.
            login = guard.login(request)
            details: dict[str, Any] = {"via": "controller live page"}
            if _client_host(request):
                details["client"] = _client_host(request)
            if episode_id is not None:
                details["episode_id"] = episode_id
            who = str(login["user"]) if login else "controller live page (not logged in)"
            controller.audit_direct(who, estops.ESTOP, details)
        return {"ok": True, "estop": True, "episode_id": episode_id}

    @app.get("/estop/session", dependencies=[Depends(guard.reader)])
    def get_estop_session() -> dict[str, Any]:
        """The session the engaged e-stop concerns: what the live page's release confirms."""
        with controller.db.read() as s:
            label = estops.concerned_session(s)
        return {
            "estop": controller.loop.estopped,
            "session": label,
            "describe": estops.describe(label) if label else None,
        }

    @app.post("/estop/release")
    def post_release(
        request: Request,
        body: ReleaseIn | None = None,
        user: str | None = Depends(guard.experimenter),
    ) -> dict[str, Any]:
        confirm = body.confirm_session_id if body else None
        if user is not None and controller.loop.estopped:
            # The web server checked the releases it forwards; this one is from the live page.
            with controller.db.read() as s:
                why = estops.release_refusal(s, confirm)
            if why:
                raise HTTPException(409, why)
        controller.release()
        if user is not None:
            details: dict[str, Any] = {"via": "controller live page"}
            if _client_host(request):
                details["client"] = _client_host(request)
            if confirm is not None:
                details["confirmed_session"] = confirm
            controller.audit_direct(user, estops.RELEASE, details)
        return {"ok": True, "estop": False}

    @app.get("/state")
    def get_state() -> Any:
        state = {**controller.state(), "refused_requests": guard.refused}
        return json.loads(json.dumps(state, default=_jsonable))

    @app.get("/live", dependencies=[Depends(guard.reader)])
    async def live(request: Request, limit: int | None = None) -> StreamingResponse:
        async def events():
            sent = 0
            while limit is None or sent < limit:
                if await request.is_disconnected():
                    return
                payload = json.dumps(controller.state(), default=_jsonable)
                yield f"data: {payload}\n\n"
                sent += 1
                await asyncio.sleep(controller.live_period_s)

        return StreamingResponse(events(), media_type="text/event-stream")

    def _page(request: Request, ticket: str | None, render) -> Any:
        if ticket is not None:
            try:
                who = signing.read_ticket(secret, ticket)
            except ValueError as e:
                raise HTTPException(
                    401, f"{e}: open it again from {guard.app_url}/controller"
                ) from None
            # The ticket leaves the address bar at once; the cookie carries the login.
            resp = RedirectResponse(request.url.path, status_code=303)
            resp.set_cookie(
                LOGIN_COOKIE, signing.cookie_value(secret, who), max_age=LOGIN_MAX_AGE_S,
                httponly=True, samesite="strict", secure=request.url.scheme == "https",
            )  # fmt: skip
            return resp
        if guard.login(request) is None:
            return HTMLResponse(
                "<!doctype html><title>Controller: log in</title><h1>Log in first</h1>"
                f'<p>Open the controller from the web app: <a href="{guard.app_url}/controller">'
                f"{guard.app_url}/controller</a>.</p>",
                status_code=401,
            )
        return HTMLResponse(render())

    def _live_html() -> str:
        html = (ROOT / "templates" / "controller.html").read_text()
        js = (ROOT / "static" / "controller.js").read_text()
        return html.replace("/*CONTROLLER_JS*/", js)

    @app.get("/", response_class=HTMLResponse)
    def page(request: Request, ticket: str | None = None) -> Any:
        return _page(request, ticket, _live_html)

    @app.get("/camera", response_class=HTMLResponse)
    def camera_page(request: Request, ticket: str | None = None) -> Any:
        return _page(request, ticket, browser_camera.camera_page)

    @app.websocket("/camera/ws")
    async def camera_ws(websocket: WebSocket) -> None:
        raw = websocket.cookies.get(LOGIN_COOKIE)
        if not raw or signing.read_cookie(secret, raw, LOGIN_MAX_AGE_S) is None:
            # Poses move the robot: only a logged-in camera page sends them (and
            # browser_camera refuses a foreign Origin).
            await websocket.close(code=4401)
            return
        await browser_camera.serve_websocket(websocket, controller.browser_camera)

    return app


def main(argv: list[str] | None = None) -> int:
    """``python -m app controller``: serve the controller API on its own port."""
    import uvicorn

    from app.config import get_settings

    p = argparse.ArgumentParser(prog="python -m app controller", description=__doc__.split("\n")[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8001)
    p.add_argument("--robot", choices=("sim", "naoqi"), default="sim")
    p.add_argument("--robot-url", default=None, help="puppet Pepper, tcp://IP:9559")
    p.add_argument("--performer-url", default=None, help="performer Pepper (naoqi), tcp://IP:9559")
    p.add_argument("--pose", choices=("replay", "camera", "video", "browser"), default="replay")
    p.add_argument("--video", default=None, help="video file for --pose video")
    p.add_argument("--camera", type=int, default=0)
    p.add_argument("--watchdog", type=float, default=0.5, help="seconds without input before hold")
    p.add_argument(
        "--browser-max-age", type=float, default=browser_camera.DEFAULT_MAX_AGE_S,
        help="--pose browser: seconds after its frame's arrival that a pose is used",
    )  # fmt: skip
    p.add_argument(
        "--browser-period", type=float, default=browser_camera.DEFAULT_PERIOD_S,
        help="--pose browser: seconds between the frames the camera page sends",
    )  # fmt: skip
    p.add_argument(
        "--pose-in-step", action="store_true",
        help="--pose camera|video: capture and estimate inside each step instead of in the pose "
        "thread (a fresher pose, but a slow estimate makes the step late)",
    )  # fmt: skip
    p.add_argument(
        "--pose-cpus", choices=("none", "auto"), default="none",
        help="--pose camera|video: 'auto' runs the pose thread and MediaPipe's threads on one "
        "core and the loop on the others (measured no gain on 2 cores: README benchmarks)",
    )  # fmt: skip
    p.add_argument("--log-level", default=None, help="debug | info | warning | error")
    args = p.parse_args(argv)
    from app.logs import configure

    configure(args.log_level or get_settings().log_level)
    if args.pose == "video" and not args.video:
        p.error("--pose video needs --video PATH")
    db = Database(get_settings().database_url)
    controller = Controller(
        db, args.robot, args.robot_url, args.performer_url, args.pose, args.video, args.camera,
        watchdog_s=args.watchdog, browser_max_age_s=args.browser_max_age,
        browser_period_s=args.browser_period, pose_model=get_settings().pose_model,
        pose_in_step=args.pose_in_step, pose_cpus=None if args.pose_cpus == "none" else "auto",
    )  # fmt: skip
    try:
        try:
            controller.report_cut_off()
        except Exception:
            log.exception("reporting the episodes an earlier run left unfinished failed")
        settings = get_settings()
        app = create_app(controller, settings.secret_key, settings.web_url)
        uvicorn.run(app, host=args.host, port=args.port, log_level="warning")
    finally:
        controller.close()
        db.dispose()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
