"""The controller on another machine: the link to the PostgreSQL server drops for a few
seconds mid-episode; the steps wait in memory, then sync, nothing lost or doubled."""

from __future__ import annotations

import contextlib
import socket
import threading
import time

import pytest
from sqlalchemy import func, select

from app.controller.recorder import EpisodeRecorder
from app.storage.models import Participant, Step, Study, StudySession
from tests.conftest import _migrated, make_trial, new_pg_database


class CuttableProxy:
    """A TCP proxy on loopback standing in for the network between the two machines."""

    def __init__(self, target_port: int) -> None:
        self.target = ("127.0.0.1", target_port)
        self.listener = socket.socket()
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(16)
        self.port = self.listener.getsockname()[1]
        self.up = True
        self.conns: list[socket.socket] = []
        self.lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                c, _ = self.listener.accept()
            except OSError:
                return
            if not self.up:
                c.close()
                continue
            u = socket.create_connection(self.target)
            with self.lock:
                self.conns += [c, u]
            for a, b in ((c, u), (u, c)):
                threading.Thread(target=self._pipe, args=(a, b), daemon=True).start()

    def _pipe(self, a: socket.socket, b: socket.socket) -> None:
        try:
            while data := a.recv(65536):
                b.sendall(data)
        except OSError:
            pass
        finally:
            for x in (a, b):
                with contextlib.suppress(OSError):
                    x.close()

    def cut(self) -> None:
        self.up = False
        with self.lock:
            for c in self.conns:
                with contextlib.suppress(OSError):
                    c.shutdown(socket.SHUT_RDWR)
                c.close()
            self.conns.clear()

    def restore(self) -> None:
        self.up = True


@pytest.mark.postgres
@pytest.mark.slow
def test_recording_survives_a_dropped_database_link(pg_server):
    url = new_pg_database(pg_server)
    port = int(url.rsplit(":", 1)[1].split("/")[0])
    proxy = CuttableProxy(port)
    direct = _migrated(url)
    _, trial_id = make_trial(direct, "P-REMOTE1")
    from app.storage.db import Database

    remote = Database(url.replace(f":{port}/", f":{proxy.port}/"))
    rec = EpisodeRecorder(remote, trial_id, 0.05, flush_interval_s=0.2, max_outage_s=30)
    eid = rec.start()
    for t in range(60):
        if t == 15:
            proxy.cut()
        if t == 45:
            proxy.restore()
        rec.add({"t": t, "timestamp": t * 0.05, "observation": [float(t)] * 6, "joints": [0.1] * 6})
        time.sleep(0.05)  # the loop keeps its rate while the link is down (1.5 s of it)
    rec.complete()
    with direct.read() as s:
        ts = list(s.scalars(select(Step.t).where(Step.episode_id == eid).order_by(Step.t)))
        assert ts == list(range(60))
        assert s.scalar(select(func.count(Step.id)).where(Step.episode_id == eid)) == 60
    assert rec.outages >= 1
    remote.dispose()
    direct.dispose()


@pytest.mark.postgres
def test_two_lab_machines_share_one_postgres_server(pg_server):
    """Two app processes' databases (two engines, as on two machines) on one PostgreSQL
    server, tablets rating on both at once, duplicate submits included: nothing lost or
    doubled."""
    from app.services.ratings import submit_rating
    from app.storage.db import Database

    url = new_pg_database(pg_server)
    first = _migrated(url)
    with first.write() as s:
        st = Study(name="shared", kind="evaluation", config={})
        s.add(st)
        s.flush()
        sessions = []
        for i in range(4):
            p = Participant(code=f"P-SHARED{i}")
            s.add(p)
            s.flush()
            sess = StudySession(study_id=st.id, participant_id=p.id, state={})
            s.add(sess)
            s.flush()
            sessions.append(sess.id)
    second = Database(url)
    errors: list[BaseException] = []

    def tablet(db, k):
        try:
            for i in range(15):
                rid = f"m{k}-r{i}-shared"
                for _ in range(2):  # each answer sent twice, once through each machine
                    submit_rating(db, sessions[k % 4], 1 + i % 5, rid, None, item=f"q{k}-{i}")
                    db = second if db is first else first
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    threads = [
        threading.Thread(target=tablet, args=(first if k % 2 else second, k)) for k in range(8)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    from app.storage.models import Rating

    with first.read() as s:
        assert s.scalar(select(func.count(Rating.id))) == 8 * 15
    first.dispose()
    second.dispose()
