"""A recording start the controller does not answer in time is told in words: the episode may
have started, so the experimenter waits for the controller rather than clicking again."""

from __future__ import annotations

import socket
import threading

from tests.test_runner import _new_session


def test_a_start_that_is_not_answered_in_time_says_the_episode_may_have_started(
    imported_db, client_for, monkeypatch
):
    from app.web import runner as web_runner

    # A controller that takes the connection and never answers (a start stuck behind a lock).
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        server.settimeout(0.2)
        while not stop.is_set():
            try:
                held.append(server.accept()[0])
            except OSError:
                continue

    t = threading.Thread(target=accept, daemon=True)
    t.start()
    try:
        monkeypatch.setattr(web_runner, "RECORD_TIMEOUT_S", 1.0)
        exp = client_for(imported_db)
        exp.app.state.settings.controller_url = f"http://127.0.0.1:{server.getsockname()[1]}"
        _, sid = _new_session(exp, "rbf_interpretation")
        v = exp.get(f"/api/sessions/{sid}").json()
        exp.post(
            f"/api/sessions/{sid}/actions",
            json={"kind": "consent", "consent_version": v["consent_version"]},
        )
        r = exp.post(f"/api/sessions/{sid}/record")
        assert r.status_code == 502
        assert r.json()["detail"] == (
            "the controller did not answer within 1 s: the episode may have started; wait "
            "for the robot panel to show the controller idle before recording again"
        )
    finally:
        stop.set()
        t.join(timeout=5)
        for c in held:
            c.close()
        server.close()
