"""Every results page and its JSON twin, and the pages of the episode being recorded, requested
from several threads at once while the controller records, while it is stalled (a loaded
machine) and while the e-stop is pressed and released: never a 5xx (issue #14, item 10).

The real server (``python -m app serve``, its thread pool) and the real controller process run
on the imported published data; their logs go to ``var/test-logs/`` (tests/harness/logs.py).

The 500 this guards against depended on timing: a controller descheduled for a moment in the
middle of an episode wakes up late, the loop skips ahead to keep its schedule, and the last
steps fall after the end of the replayed pose, so they are stored without a pose. The episode
is complete, but its ``observation`` and ``human_hand`` arrays are absent (one NULL step makes
the whole array absent), and every feature raised on that inside the study's analyses. The
stall is made here on purpose (SIGSTOP for a moment), so the case is met in every run.
"""

from __future__ import annotations

import os
import signal
import threading
import time
import uuid
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from sqlalchemy import select

from app.domain.tasks.fistbump import FISTBUMP
from app.storage import repo
from app.storage.models import Episode
from tests.conftest import login, start_controller, start_server

pytestmark = [pytest.mark.slow]

HAMMERS = 4
STALL_S = 0.3


@pytest.fixture
def stack(imported_db, tmp_path) -> Iterator[dict[str, Any]]:
    procs: list[Any] = []
    with (
        start_controller(imported_db.url, procs=procs) as ctl,
        start_server(imported_db.url, ctl, tmp_path / "var") as base,
    ):
        yield {"base": base, "controller": ctl, "controller_pid": procs[0].pid}


class Hammer:
    """Threads that request every URL of ``urls()`` in turn until stopped; 5xx are kept."""

    def __init__(self, base: str, cookies: httpx.Cookies, urls) -> None:
        self.base, self.cookies, self.urls = base, cookies, urls
        self.stop = threading.Event()
        self.failures: list[str] = []
        self.counts: dict[int, int] = {}
        self._lock = threading.Lock()
        self.threads = [
            threading.Thread(target=self._run, args=(i,), daemon=True) for i in range(HAMMERS)
        ]

    def _run(self, i: int) -> None:
        with httpx.Client(base_url=self.base, cookies=self.cookies, timeout=60) as c:
            k = i
            while not self.stop.is_set():
                urls = self.urls()
                url = urls[k % len(urls)]
                k += 1
                try:
                    r = c.get(url)
                except httpx.HTTPError as e:
                    with self._lock:
                        self.failures.append(f"GET {url}: {type(e).__name__}: {e}")
                    continue
                with self._lock:
                    self.counts[r.status_code] = self.counts.get(r.status_code, 0) + 1
                    if r.status_code >= 500:
                        self.failures.append(f"GET {url}: {r.status_code} {r.text[:300]}")

    def __enter__(self) -> Hammer:
        for t in self.threads:
            t.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=120)


def _ok(r: httpx.Response, code: int = 200) -> dict[str, Any]:
    assert r.status_code == code, f"{r.request.method} {r.request.url}: {r.status_code} {r.text}"
    return r.json()


def _wait(pred, what: str, timeout: float = 60.0, every: float = 0.02) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        if out := pred():
            return out
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(every)


def test_results_and_episode_pages_under_recording_stall_and_estop(stack, imported_db):
    base, ctl = stack["base"], stack["controller"]
    exp = httpx.Client(base_url=base, timeout=60)
    login(exp, imported_db, username="race-experimenter")
    tablet = httpx.Client(base_url=base, timeout=60)

    study = _ok(
        exp.post(
            "/api/studies",
            json={"name": "race", "kind": "rbf_interpretation", "config": {"master_seed": 7}},
        ),
        201,
    )["id"]
    sid = _ok(exp.post(f"/api/studies/{study}/participants", json={}), 201)["session_id"]
    _ok(exp.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"}))
    token = _ok(exp.post(f"/api/sessions/{sid}/tablet"), 201)["token"]
    studies = [s["id"] for s in _ok(exp.get("/api/studies"))]
    assert study in studies

    episodes: list[int] = []  # every episode recorded here, the one recording now last

    def urls() -> list[str]:
        out = []
        for s in studies:
            out += [f"/studies/{s}/results", f"/api/studies/{s}/results"]
        # Another set of settings is another cache key: two computations of one study at once.
        out += [f"/api/studies/{study}/results?censored=undefined"]
        for e in episodes[-2:]:
            out += [f"/episodes/{e}", f"/api/episodes/{e}", f"/api/episodes/{e}/segmentation"]
        return out

    def state() -> dict[str, Any]:
        return httpx.get(ctl + "/state", timeout=30).json()

    def record() -> int:
        _wait(lambda: not state()["running"], "the controller to be idle")
        eid = _ok(exp.post(f"/api/sessions/{sid}/record"))["episode_id"]
        episodes.append(eid)
        return eid

    def at_step(k: int) -> None:
        _wait(lambda: (st := state())["running"] and (st.get("step") or 0) >= k, f"step {k}")

    def rate(eid: int, value: int) -> None:
        view = _wait(
            lambda: (v := _ok(exp.get(f"/api/sessions/{sid}")))["step"]["kind"] == "rating" and v,
            "the rating step",
        )
        assert view["step"]["episode_id"] == eid, view["step"]
        _ok(exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": eid}))
        body = {"value": value, "client_request_id": uuid.uuid4().hex, "episode_id": eid}
        _ok(tablet.post(f"/api/tablet/{token}/ratings", json=body), 201)

    with Hammer(base, exp.cookies, urls) as hammer:
        # 1. An episode whose controller is stalled for a moment half-way: complete, with its
        #    last steps stored without a pose.
        stalled = record()
        at_step(20)
        os.kill(stack["controller_pid"], signal.SIGSTOP)
        try:
            time.sleep(STALL_S)
        finally:
            os.kill(stack["controller_pid"], signal.SIGCONT)
        rate(stalled, 4)

        # 2. The e-stop half-way through the next one (kept incomplete), released, then the
        #    trial recorded again and rated.
        estopped = record()
        at_step(20)
        assert _ok(exp.post("/api/controller/estop"))["estop"] is True
        _wait(lambda: not state()["running"], "the e-stopped episode to end")
        released = exp.post("/api/controller/estop/release", json={"confirm_session_id": sid})
        assert _ok(released)["estop"] is False
        again = record()
        rate(again, 2)
        _wait(lambda: hammer.counts.get(200, 0) > 50, "the pages to be requested")

    assert hammer.failures == [], "\n".join(hammer.failures[:20])
    # Once more, one at a time, now that every episode has ended.
    for url in urls():
        r = exp.get(url)
        assert r.status_code < 500, f"GET {url}: {r.status_code} {r.text[:300]}"

    with imported_db.read() as s:
        rows = {e.id: e for e in s.scalars(select(Episode).where(Episode.id.in_(episodes)))}
        stalled_arrays = repo.episode_arrays(s, stalled)
    # What the test is about happened: the stalled episode is complete but lacks its pose at
    # its last steps (so the whole array is absent), the e-stopped one is incomplete.
    assert not rows[stalled].incomplete and rows[stalled].n_steps == FISTBUMP.steps
    assert stalled_arrays["observation"] is None and stalled_arrays["human_hand"] is None
    assert stalled_arrays["joints"] is not None
    assert rows[estopped].incomplete and "estopped" in rows[estopped].flags
    assert not rows[again].incomplete
    results = _ok(exp.get(f"/api/studies/{study}/results"))
    assert results["n_ratings"] == 2
    assert {"episode_id": estopped, "reason": "episode incomplete"} in [
        {k: x[k] for k in ("episode_id", "reason")} for x in results["left_out"]
    ]
    # The stalled run's own RBF is undefined for it, and says why.
    reasons = {
        reason
        for counts in results["status_counts"].values()
        for reason in counts["undefined_by_reason"]
    }
    assert any("not recorded at every step: observation, human_hand" in r for r in reasons), reasons
    exp.close()
    tablet.close()


def test_pages_of_an_episode_at_every_stage_of_its_recording(db, client_for):
    """No step, one step, a few steps flushed (being recorded), then e-stopped, and a complete
    run whose last steps have no pose: each page of it and its study's results answer."""
    from app.controller.recorder import EpisodeRecorder
    from tests.conftest import make_trial
    from tests.harness.episodes import make_episode
    from tests.harness.members import add_member

    exp = client_for(db)
    a = make_episode()

    def row(k: int, pose: bool = True) -> dict[str, Any]:
        out: dict[str, Any] = {"t": k, "timestamp": k * 0.05, "performer_joints": None,
                               "command": a["joints"][k].tolist(), "timings": {}}  # fmt: skip
        for key in ("observation", "human_hand", "joints", "robot_hand", "robot_ori"):
            out[key] = a[key][k].tolist() if pose or key in ("joints", "robot_hand") else None
        return out

    def n_steps(eid: int) -> int:
        with db.read() as s:
            return s.get(Episode, eid).n_steps

    def pages_answer(study: int, eid: int) -> None:
        for url in (f"/episodes/{eid}", f"/api/episodes/{eid}",
                    f"/api/episodes/{eid}/segmentation", f"/studies/{study}/results",
                    f"/api/studies/{study}/results"):  # fmt: skip
            r = exp.get(url)
            assert r.status_code == 200, f"GET {url} at {n_steps(eid)} steps: {r.text[:300]}"

    study, trial = make_trial(db)
    add_member(db, study, "test-experimenter", "viewer")
    rec = EpisodeRecorder(db, trial, 0.05, flush_interval_s=0.05)
    eid = rec.start()
    pages_answer(study, eid)
    for k in range(3):
        rec.add(row(k))
        _wait(lambda k=k: n_steps(eid) == k + 1, f"step {k} flushed")
        pages_answer(study, eid)
    rec.abort("estopped")
    pages_answer(study, eid)

    rec = EpisodeRecorder(db, trial, 0.05, flush_interval_s=0.05)
    eid = rec.start()
    for k in range(len(a["joints"])):
        rec.add(row(k, pose=k < 55))
    rec.complete()
    pages_answer(study, eid)
    seg = exp.get(f"/api/episodes/{eid}/segmentation").json()
    assert "human" not in seg["hands"] and "robot" in seg["hands"]
    undefined = {f["id"]: f["reason"] for f in seg["features"] if f["status"] == "undefined"}
    assert all("not recorded at every step: observation, human_hand" in r
               for r in undefined.values()) and "RBF-1" in undefined, undefined  # fmt: skip
