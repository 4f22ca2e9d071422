"""Study ownership (app.services.access): who may read, run and manage a study.

The matrix walks every route the app has (introspected, so a new route must be listed here:
with the level it needs, as a filtered list, or as not study-scoped with a reason) for each of
anonymous, the owner, a member experimenter, a viewer, a non-member experimenter and an admin,
on a study of the lab's own and on published (read-only) data. The concrete attacks of issue
#14 follow.
"""

from __future__ import annotations

import itertools
import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from app.services.access import READ_ONLY
from app.storage import repo
from app.storage.db import Database
from app.storage.models import (
    BCModel,
    Episode,
    Job,
    Step,
    Study,
    StudyMember,
    StudySession,
    User,
)
from app.web.errors import _api_routes
from tests.conftest import _free_port, login
from tests.harness.members import user_id

OWNER, MEMBER, VIEWER, STRANGER, ADMIN = "alice", "bob", "vera", "mallory", "root"
ROLES = ("anonymous", OWNER, MEMBER, VIEWER, STRANGER, ADMIN)
PUBLISHED_STUDY = 3  # the published evaluation study (imported: read-only)

# -- what every route needs ----------------------------------------------------------------------

# (method, path) -> the level the route checks: viewer (reads), experimenter (runs sessions,
# rates, excludes), owner (manages members), train (BC training: experimenter of a lab study,
# anyone logged in on published data).
STUDY_SCOPED: dict[tuple[str, str], str] = {
    ("GET", "/api/studies/{study_id}"): "viewer",
    ("GET", "/api/studies/{study_id}/export"): "viewer",
    ("GET", "/api/studies/{study_id}/ratings"): "viewer",
    ("GET", "/api/studies/{study_id}/questionnaires"): "viewer",
    ("GET", "/api/studies/{study_id}/results"): "viewer",
    ("GET", "/api/studies/{study_id}/overview"): "viewer",
    ("GET", "/api/studies/{study_id}/members"): "viewer",
    ("POST", "/api/studies/{study_id}/members"): "owner",
    ("DELETE", "/api/studies/{study_id}/members/{user_id}"): "owner",
    ("POST", "/api/studies/{study_id}/participants"): "experimenter",
    # The design: read by who reads the study, cloned by them into a study of their own;
    # edited (until the first session), archived and unarchived by its owner.
    ("GET", "/api/studies/{study_id}/design"): "viewer",
    ("PATCH", "/api/studies/{study_id}"): "owner",
    ("POST", "/api/studies/{study_id}/clone"): "viewer",
    ("POST", "/api/studies/{study_id}/archive"): "owner",
    ("DELETE", "/api/studies/{study_id}/archive"): "owner",
    ("GET", "/api/episodes/{episode_id}"): "viewer",
    ("GET", "/api/episodes/{episode_id}/segmentation"): "viewer",
    ("POST", "/api/episodes/{episode_id}/exclude"): "experimenter",
    ("DELETE", "/api/episodes/{episode_id}/exclude"): "experimenter",
    ("POST", "/api/participants/{participant_id}/exclude"): "experimenter",
    ("DELETE", "/api/participants/{participant_id}/exclude"): "experimenter",
    ("GET", "/api/sessions/{session_id}"): "viewer",
    ("GET", "/api/sessions/{session_id}/ratings"): "viewer",
    ("POST", "/api/sessions/{session_id}/ratings"): "experimenter",
    ("POST", "/api/sessions/{session_id}/actions"): "experimenter",
    ("POST", "/api/sessions/{session_id}/record"): "experimenter",
    ("POST", "/api/sessions/{session_id}/tablet"): "experimenter",
    # The live link is a credential: shown to who may pair, not to viewers.
    ("GET", "/api/sessions/{session_id}/tablet"): "experimenter",
    ("DELETE", "/api/sessions/{session_id}/tablet"): "experimenter",
    ("POST", "/api/sessions/{session_id}/open-rating"): "experimenter",
    ("POST", "/api/sessions/{session_id}/open-questionnaire"): "experimenter",
    ("POST", "/api/bc/jobs"): "train",
    ("GET", "/api/bc/jobs/{job_id}"): "viewer",
    ("POST", "/api/bc/jobs/{job_id}/cancel"): "train",
    ("POST", "/api/bc/jobs/{job_id}/retry"): "train",
    ("PATCH", "/api/bc/models/{model_id}"): "train",  # name, note, archive: as its job's
    # Screening reads the study's streams and writes nothing into it: as training.
    ("POST", "/api/bc/screenings"): "train",
    # pages
    ("GET", "/studies/{study_id}"): "viewer",
    ("GET", "/studies/{study_id}/results"): "viewer",
    ("POST", "/studies/{study_id}/participants"): "experimenter",
    ("GET", "/studies/{study_id}/edit"): "owner",
    ("POST", "/studies/{study_id}/edit"): "owner",
    ("POST", "/studies/{study_id}/clone"): "viewer",
    ("POST", "/studies/{study_id}/archive"): "owner",
    ("POST", "/studies/{study_id}/unarchive"): "owner",
    ("GET", "/sessions/{session_id}"): "viewer",
    ("GET", "/sessions/{session_id}/timeline"): "viewer",  # the session page's timeline
    ("GET", "/episodes/{episode_id}"): "viewer",
}

# Lists: every logged-in user gets an answer, holding only the studies they may read.
FILTERED_LISTS = {
    ("GET", "/api/studies"),
    ("GET", "/api/episodes"),
    ("GET", "/api/bc/jobs"),
    ("GET", "/api/bc/models"),
    ("GET", "/"),
    ("GET", "/bc"),
    ("GET", "/studies/new"),  # lists the BC models a new study may use
    ("GET", "/running"),  # the sessions not finished, in the studies one may read
}

# Not scoped to one study, each with its reason.
NOT_STUDY_SCOPED = {
    ("POST", "/api/studies"): "creates a study: its creator becomes the owner",
    ("POST", "/studies/new"): "creates a study (the form): its creator becomes the owner",
    ("POST", "/api/import"): "loads the published data: lab-wide and read-only to everyone",
    ("POST", "/api/controller/estop"): "the robot's emergency stop: every logged-in user",
    ("POST", "/api/controller/estop/release"): "the robot's safety controls",
    ("GET", "/api/controller/estop/session"): (
        "which session the e-stop concerns: what a release confirms (every logged-in user)"
    ),
    ("POST", "/api/controller/stop"): "the robot's safety controls",
    ("GET", "/api/controller/state"): "the robot's state, no study data",
    ("GET", "/api/controller/live"): "the controller's live view",
    ("GET", "/controller"): "a link to the controller's own (logged-in) pages",
    ("GET", "/t/{token}"): "the tablet: its token is the credential, scoped to one session",
    ("GET", "/api/tablet/{token}/state"): "the tablet's token, scoped to one session",
    ("POST", "/api/tablet/{token}/ratings"): "the tablet's token, scoped to one session",
    ("POST", "/api/tablet/{token}/answers"): "the tablet's token, scoped to one session",
    ("GET", "/openapi.json"): "the API's schema: no study data",
    ("GET", "/docs"): "the API's docs page: no study data",
    ("GET", "/import"): "the import form: no study data",
    ("POST", "/import"): "the import form: as POST /api/import (and the csv export's import)",
    ("POST", "/bc/screen"): "the Screen form: as POST /api/bc/screenings (the same checks)",
    ("GET", "/api/bc/screenings/{screening_id}"): (
        "a policy profile: read by who may read the study whose streams it replayed "
        "(tests/test_screening.py)"
    ),
    ("GET", "/bc/screenings/{screening_id}"): "a policy profile page: as its JSON twin",
}
# Whole modules about accounts, not studies (login, logout, password, users, login sessions).
NOT_STUDY_SCOPED_MODULES = {"app.web.account", "app.web.admin"}


def _routes(app) -> list[tuple[str, str, str]]:
    return sorted(
        {
            (method, r.path_format, r.original_route.endpoint.__module__)
            for r in _api_routes(app)
            for method in r.methods
            if method != "HEAD"
        }
    )


# -- the world: a lab study of alice's and the published data ------------------------------------


@dataclass
class Target:
    study_id: int
    session_id: int
    episode_id: int
    participant_id: int
    job_id: int
    user_id: int  # a member the owner may remove
    published: bool
    model_id: int = 0  # the model of job_id

    def path(self, template: str) -> str:
        return template.format(
            study_id=self.study_id,
            session_id=self.session_id,
            episode_id=self.episode_id,
            participant_id=self.participant_id,
            job_id=self.job_id,
            user_id=self.user_id,
            model_id=self.model_id,
        )


@dataclass
class World:
    db: Database
    app: Any
    clients: dict[str, TestClient]
    mine: Target
    published: Target


def _copy_episode(db: Database, src_id: int, trial_id: int, study_id: int) -> int:
    """A recorded episode in the lab study: the steps of a published one."""
    with db.write() as s:
        src = s.get(Episode, src_id)
        assert src is not None
        ep = Episode(
            trial_id=trial_id,
            study_id=study_id,
            n_steps=src.n_steps,
            step_period=src.step_period,
            content_hash=None,
            flags=[],
        )
        s.add(ep)
        s.flush()
        for st in s.scalars(select(Step).where(Step.episode_id == src_id).order_by(Step.t)):
            s.add(
                Step(
                    episode_id=ep.id,
                    t=st.t,
                    timestamp=st.timestamp,
                    observation=st.observation,
                    human_hand=st.human_hand,
                    performer_joints=st.performer_joints,
                    command=st.command,
                    joints=st.joints,
                    robot_hand=st.robot_hand,
                    robot_ori=st.robot_ori,
                )
            )
        return ep.id


def _job_and_model(db: Database, study_id: int, requester: str) -> int:
    from app.services.job_queue import OWNER_KEY

    with db.write() as s:
        params = {"study_id": study_id, OWNER_KEY: requester}
        job = Job(kind="train_bc", status="done", params=params)
        s.add(job)
        s.flush()
        s.add(
            BCModel(
                study_id=study_id,
                job_id=job.id,
                name=f"model of study {study_id}",
                dataset="natural",
                seed=0,
                path="models/none.pt",
                file_sha256="0" * 64,
            )
        )
        return job.id


def _client(app, db: Database, username: str | None, role: str = "experimenter") -> TestClient:
    c = TestClient(app)
    if username is not None:
        login(c, db, username=username, role=role)
    return c


@pytest.fixture(scope="module")
def world(imported_sqlite_template, tmp_path_factory) -> Iterator[World]:
    from app.config import Settings
    from app.main import create_app

    d = tmp_path_factory.mktemp("access")
    shutil.copy(imported_sqlite_template, d / "access.db")
    db = Database(f"sqlite:///{d / 'access.db'}")
    settings = Settings(
        env="test",
        database_url=db.url,
        data_dir=d / "var",
        controller_url=f"http://127.0.0.1:{_free_port()}",  # nothing listens: refused at once
    )
    app = create_app(settings, db)
    clients = {"anonymous": _client(app, db, None)}
    for name in (OWNER, MEMBER, VIEWER, STRANGER):
        clients[name] = _client(app, db, name)
    clients[ADMIN] = _client(app, db, ADMIN, role="admin")
    alice = clients[OWNER]

    # Alice's study, made through the API: she is its owner.
    r = alice.post("/api/studies", json={"name": "alice's", "kind": "evaluation"})
    assert r.status_code == 201, r.text
    study = r.json()["id"]
    added = alice.post(f"/api/studies/{study}/participants", json={}).json()
    for name, role in ((MEMBER, "experimenter"), (VIEWER, "viewer"), ("temp", "viewer")):
        user_id(db, name)
        r = alice.post(f"/api/studies/{study}/members", json={"username": name, "role": role})
        assert r.status_code == 201, r.text
    with db.read() as s:
        sess = s.get(StudySession, added["session_id"])
        trial_id = sess.sections[0].trials[0].id
        pub_ep = repo.list_episodes(s, PUBLISHED_STUDY, limit=1)[0][0]
    episode = _copy_episode(db, pub_ep.id, trial_id, study)
    mine = Target(
        study_id=study,
        session_id=added["session_id"],
        episode_id=episode,
        participant_id=added["participant_id"],
        job_id=_job_and_model(db, study, OWNER),
        user_id=user_id(db, "temp"),
        published=False,
    )
    published = Target(
        study_id=PUBLISHED_STUDY,
        session_id=pub_ep.session_id,
        episode_id=pub_ep.id,
        participant_id=pub_ep.participant_id,
        job_id=_job_and_model(db, PUBLISHED_STUDY, STRANGER),  # mallory's own job
        user_id=user_id(db, STRANGER),
        published=True,
    )
    with db.read() as s:
        for t in (mine, published):
            t.model_id = s.scalar(select(BCModel.id).where(BCModel.job_id == t.job_id))
    yield World(db, app, clients, mine, published)
    for c in clients.values():
        c.close()
    db.dispose()


_ids = itertools.count()


def _body(method: str, path: str, t: Target) -> dict[str, Any]:
    """Keyword arguments for the request: a valid body where the route takes one (so the
    check, not the body's validation, answers)."""
    n = next(_ids)
    bodies: dict[tuple[str, str], Callable[[], dict[str, Any]]] = {
        ("POST", "/api/studies/{study_id}/members"): lambda: {
            "json": {"username": "temp", "role": "viewer"}
        },
        ("POST", "/api/studies/{study_id}/participants"): lambda: {"json": {}},
        ("PATCH", "/api/studies/{study_id}"): lambda: {"json": {"name": f"renamed {n}"}},
        ("POST", "/api/episodes/{episode_id}/exclude"): lambda: {"json": {"reason": "noise"}},
        ("POST", "/api/participants/{participant_id}/exclude"): lambda: {
            "json": {"reason": "withdrew"}
        },
        ("POST", "/api/sessions/{session_id}/ratings"): lambda: {
            "json": {"value": 3, "client_request_id": f"access-{n:06d}", "episode_id": t.episode_id}
        },
        ("POST", "/api/sessions/{session_id}/actions"): lambda: {"json": {"kind": "pause"}},
        ("POST", "/api/sessions/{session_id}/open-rating"): lambda: {
            "json": {"episode_id": t.episode_id}
        },
        # An evaluation study has no natural demonstrations: refused (422) before any training
        # process could start.
        ("PATCH", "/api/bc/models/{model_id}"): lambda: {"json": {"note": f"checked {n}"}},
        ("POST", "/api/bc/jobs"): lambda: {
            "json": {"study_id": t.study_id, "datasets": ["natural"], "seeds": [0], "epochs": 1}
        },
        # The model's file is missing: refused (422) before any screening job is queued.
        ("POST", "/api/bc/screenings"): lambda: {
            "json": {"model_ids": [t.model_id], "study_id": t.study_id}
        },
    }
    return bodies.get((method, path), dict)()


def _allowed(need: str, role: str, published: bool) -> bool:
    if published:
        return need in ("viewer", "train")
    if role in (ADMIN, OWNER):
        return True
    if role == MEMBER:
        return need in ("viewer", "experimenter", "train")
    if role == VIEWER:
        return need == "viewer"
    return False


def _call(w: World, role: str, method: str, path: str, t: Target):
    return w.clients[role].request(
        method, t.path(path), follow_redirects=False, **_body(method, path, t)
    )


# -- the matrix ----------------------------------------------------------------------------------


def test_every_route_is_classified(world):
    """A new route fails here until it is listed: with its check, as a filtered list, or as
    not study-scoped (with a reason)."""
    unlisted = [
        f"{method} {path} ({module})"
        for method, path, module in _routes(world.app)
        if (method, path) not in STUDY_SCOPED
        and (method, path) not in FILTERED_LISTS
        and (method, path) not in NOT_STUDY_SCOPED
        and module not in NOT_STUDY_SCOPED_MODULES
    ]
    assert unlisted == [], "routes with no access entry: " + ", ".join(unlisted)
    present = {(m, p) for m, p, _ in _routes(world.app)}
    stale = sorted(set(STUDY_SCOPED) - present)
    assert stale == [], f"listed but gone: {stale}"


def test_anonymous_gets_nothing(world):
    wrong = []
    for method, path in sorted(STUDY_SCOPED) + sorted(FILTERED_LISTS):
        r = _call(world, "anonymous", method, path, world.mine)
        want = 401 if path.startswith("/api/") else 303
        if r.status_code != want:
            wrong.append(f"{method} {path}: {r.status_code}, want {want}")
    assert wrong == []


ORDER = (STRANGER, VIEWER, MEMBER, OWNER, ADMIN)  # the refused first: their calls change nothing


@pytest.mark.parametrize("which", ["mine", "published"])
def test_the_access_matrix(world, which):
    """Each study-scoped route × each logged-in role: 403 where the role may not, an answer
    (200 for a read) where it may; published data refuses every change, admins included."""
    t: Target = getattr(world, which)
    roles = ORDER if which == "mine" else (STRANGER, ADMIN)
    wrong = []
    for (method, path), need in sorted(STUDY_SCOPED.items()):
        for role in roles:
            r = _call(world, role, method, path, t)
            where = f"{role}: {method} {t.path(path)} (needs {need})"
            if _allowed(need, role, t.published):
                # (An imported session has no plan to show: its view answers 422, as before.)
                read = method == "GET" and not t.published
                ok = r.status_code == 200 if read else r.status_code not in (401, 403)
                if not ok or (r.status_code >= 500 and r.status_code != 502):
                    wrong.append(f"{where}: {r.status_code} {r.text[:160]}")
            else:
                detail = r.json().get("detail", "") if r.status_code == 403 else ""
                expected = READ_ONLY if t.published else ("member" if role == STRANGER else "role")
                if r.status_code != 403 or expected not in detail:
                    wrong.append(f"{where}: {r.status_code} {r.text[:160]}, want 403 ({expected})")
    assert wrong == [], "\n".join(wrong)


def test_lists_hold_only_the_studies_a_user_may_read(world):
    mine, pub = world.mine, world.published
    for role in (OWNER, MEMBER, VIEWER, STRANGER, ADMIN):
        c = world.clients[role]
        sees_mine = role != STRANGER
        studies = {s["id"] for s in c.get("/api/studies").json()}
        assert (mine.study_id in studies) is sees_mine, role
        assert {1, 2, 3} <= studies, role  # the published data: everyone's to read
        episodes = c.get("/api/episodes", params={"page_size": 500}).json()["items"]
        assert (mine.episode_id in {e["id"] for e in episodes}) is sees_mine, role
        jobs = {j["id"] for j in c.get("/api/bc/jobs").json()}
        assert (mine.job_id in jobs) is sees_mine and pub.job_id in jobs, role
        models = {m["study_id"] for m in c.get("/api/bc/models").json()}
        assert (mine.study_id in models) is sees_mine and pub.study_id in models, role
        index = c.get("/")
        assert index.status_code == 200 and (f'href="/studies/{mine.study_id}"' in index.text) is (
            sees_mine
        ), role
        for page in ("/bc", "/studies/new"):
            html = c.get(page)
            assert html.status_code == 200, (role, page)
            assert (f"model of study {mine.study_id}<" in html.text) is sees_mine, (role, page)
            assert f"model of study {pub.study_id}<" in html.text, (role, page)
    # Asking for a study one may not read is refused, not answered with an empty page.
    r = world.clients[STRANGER].get("/api/episodes", params={"study": mine.study_id})
    assert r.status_code == 403


def test_admins_see_every_study_even_without_members(world):
    with world.db.write() as s:
        orphan = Study(name="made by the CLI", kind="evaluation", config={})
        s.add(orphan)
        s.flush()
        orphan_id = orphan.id
    assert orphan_id in {s["id"] for s in world.clients[ADMIN].get("/api/studies").json()}
    assert orphan_id not in {s["id"] for s in world.clients[OWNER].get("/api/studies").json()}
    assert world.clients[OWNER].get(f"/api/studies/{orphan_id}").status_code == 403
    assert world.clients[ADMIN].get(f"/api/studies/{orphan_id}/overview").status_code == 200


ADMIN_PAGES = (
    ("GET", "/admin/users"),
    ("POST", "/admin/users"),
    ("POST", "/admin/users/{user_id}/role"),
    ("POST", "/admin/users/{user_id}/disable"),
    ("POST", "/admin/users/{user_id}/enable"),
    ("POST", "/admin/users/{user_id}/end-sessions"),
    ("GET", "/admin/audit"),
)


def test_admin_pages_refuse_everyone_but_admins_in_words(world):
    present = {(m, p) for m, p, _ in _routes(world.app)}
    assert set(ADMIN_PAGES) <= present
    html = {"accept": "text/html"}
    uid = world.mine.user_id
    for role in (OWNER, MEMBER, VIEWER, STRANGER):
        for method, path in ADMIN_PAGES:
            r = world.clients[role].request(
                method, path.format(user_id=uid), headers=html, follow_redirects=False
            )
            assert r.status_code == 403, (role, method, path, r.status_code)
            assert "You may not do that here." in r.text and "admin role required" in r.text
            assert 'id="back"' in r.text
    r = world.clients["anonymous"].get("/admin/users", follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"].startswith("/login")
    for path in ("/admin/users", "/admin/audit"):
        assert world.clients[ADMIN].get(path, headers=html).status_code == 200, path


def test_the_running_board_lists_only_readable_sessions(world):
    row = f'data-session="{world.mine.session_id}"'
    for role in (OWNER, MEMBER, VIEWER, STRANGER, ADMIN):
        page = world.clients[role].get("/running", headers={"accept": "text/html"})
        assert page.status_code == 200, role
        assert (row in page.text) is (role != STRANGER), role


def test_missing_things_are_404_not_403(world):
    c = world.clients[STRANGER]
    for path, detail in (
        ("/api/studies/999999", "study 999999 not found"),
        ("/api/sessions/999999", "session 999999 not found"),
        ("/api/episodes/999999", "episode 999999 not found"),
        ("/api/bc/jobs/999999", "job 999999 not found"),
    ):
        r = c.get(path)
        assert (r.status_code, r.json()["detail"]) == (404, detail), path
    r = c.post("/api/participants/999999/exclude", json={"reason": "x"})
    assert (r.status_code, r.json()["detail"]) == (404, "participant 999999 not found")


# -- the attacks of issue #14 --------------------------------------------------------------------


@pytest.fixture
def two_labs(imported_db, client_for):
    """Alice's study with a participant, and Bob, an experimenter who is not a member."""
    alice = client_for(imported_db, role=None)
    login(alice, imported_db, username="alice")
    bob = client_for(imported_db, role=None)
    login(bob, imported_db, username="bob")
    study = alice.post("/api/studies", json={"name": "A's", "kind": "evaluation"}).json()["id"]
    p = alice.post(f"/api/studies/{study}/participants", json={}).json()
    with imported_db.read() as s:
        sess = s.get(StudySession, p["session_id"])
        trial_id = sess.sections[0].trials[0].id
        src = s.scalar(select(Episode.id).where(Episode.study_id == PUBLISHED_STUDY))
    episode = _copy_episode(imported_db, src, trial_id, study)
    return {"db": imported_db, "alice": alice, "bob": bob, "study": study, "episode": episode, **p}


def test_b_cannot_pair_a_tablet_to_as_session(two_labs, client_for):
    alice, bob, sid = two_labs["alice"], two_labs["bob"], two_labs["session_id"]
    token = alice.post(f"/api/sessions/{sid}/tablet").json()["token"]
    tablet = client_for(two_labs["db"], role=None)
    assert tablet.get(f"/api/tablet/{token}/state").status_code == 200
    r = bob.post(f"/api/sessions/{sid}/tablet")
    assert r.status_code == 403 and "not a member of study" in r.json()["detail"]
    assert bob.delete(f"/api/sessions/{sid}/tablet").status_code == 403
    assert bob.post(f"/api/sessions/{sid}/open-questionnaire").status_code == 403
    # A's tablet keeps working: B cut nothing off.
    assert tablet.get(f"/api/tablet/{token}/state").status_code == 200
    assert alice.get(f"/api/sessions/{sid}").json()["tablet_paired"] is True


def test_b_cannot_rate_end_or_exclude_in_as_study(two_labs):
    alice, bob, db = two_labs["alice"], two_labs["bob"], two_labs["db"]
    sid, eid, pid = two_labs["session_id"], two_labs["episode"], two_labs["participant_id"]
    rating = {"value": 1, "client_request_id": "bob-00000001", "episode_id": eid}
    attacks = [
        bob.post(f"/api/sessions/{sid}/ratings", json=rating),
        bob.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": eid}),
        bob.post(f"/api/sessions/{sid}/actions", json={"kind": "end_early", "reason": "mine"}),
        bob.post(f"/api/sessions/{sid}/record"),
        bob.post(f"/api/episodes/{eid}/exclude", json={"reason": "sabotage"}),
        bob.post(f"/api/participants/{pid}/exclude", json={"reason": "sabotage"}),
        bob.post(f"/api/studies/{two_labs['study']}/participants", json={}),
        bob.get(f"/api/episodes/{eid}"),
        bob.get(f"/api/sessions/{sid}"),
        bob.get(f"/api/studies/{two_labs['study']}/results"),
    ]
    assert [r.status_code for r in attacks] == [403] * len(attacks)
    with db.read() as s:
        assert s.get(Episode, eid).excluded is False
        assert s.get(StudySession, sid).status == "planned"
    assert alice.get(f"/api/sessions/{sid}/ratings").json() == []
    # Alice's own exclusion stands; Bob cannot undo it either.
    assert alice.post(f"/api/episodes/{eid}/exclude", json={"reason": "noise"}).status_code == 200
    assert bob.delete(f"/api/episodes/{eid}/exclude").status_code == 403
    assert alice.delete(f"/api/episodes/{eid}/exclude").json()["excluded"] is False


def test_b_cannot_export_as_study(two_labs):
    alice, bob, study = two_labs["alice"], two_labs["bob"], two_labs["study"]
    r = bob.get(f"/api/studies/{study}/export")
    assert r.status_code == 403 and "not a member of study" in r.json()["detail"]
    assert bob.get(f"/api/studies/{study}/export", params={"format": "csv"}).status_code == 403
    assert alice.get(f"/api/studies/{study}/export").status_code == 200


def test_nobody_changes_published_data_not_even_an_admin(imported_db, client_for):
    from app.storage import repo

    exp = client_for(imported_db)
    admin = client_for(imported_db, role="admin")
    with imported_db.read() as s:
        info = repo.list_episodes(s, PUBLISHED_STUDY)[0][0]
    for c in (exp, admin):
        for r in (
            c.post(f"/api/episodes/{info.id}/exclude", json={"reason": "x"}),
            c.delete(f"/api/episodes/{info.id}/exclude"),
            c.post(f"/api/participants/{info.participant_id}/exclude", json={"reason": "x"}),
            c.post(f"/api/sessions/{info.session_id}/tablet"),
            c.post(f"/api/sessions/{info.session_id}/actions", json={"kind": "pause"}),
            c.post(f"/api/studies/{PUBLISHED_STUDY}/participants", json={}),
            c.post(
                f"/api/studies/{PUBLISHED_STUDY}/members", json={"username": "x", "role": "viewer"}
            ),
        ):
            assert r.status_code == 403, r.text
            assert r.json()["detail"].startswith(READ_ONLY), r.text
        # Reading it is everyone's.
        assert c.get(f"/api/episodes/{info.id}").status_code == 200
        assert c.get(f"/api/sessions/{info.session_id}/ratings").status_code == 200
        assert c.get(f"/api/studies/{PUBLISHED_STUDY}/overview").status_code == 200
    with imported_db.read() as s:
        assert s.get(Episode, info.id).excluded is False


def test_a_job_on_published_data_is_its_requesters(world):
    """Anyone may train on published data, so nobody but the requester (or an admin) may
    cancel or retry the job."""
    job = world.published.job_id
    for role in (OWNER, MEMBER, VIEWER):
        r = world.clients[role].post(f"/api/bc/jobs/{job}/cancel")
        assert r.status_code == 403 and "requester" in r.json()["detail"], role
        assert world.clients[role].get(f"/api/bc/jobs/{job}").status_code == 200, role
    assert world.clients[STRANGER].post(f"/api/bc/jobs/{job}/cancel").status_code == 200
    assert world.clients[ADMIN].post(f"/api/bc/jobs/{job}/cancel").status_code == 200


# -- members ------------------------------------------------------------------------------------


def test_the_creator_owns_and_manages_members(two_labs):
    alice, bob, study, db = two_labs["alice"], two_labs["bob"], two_labs["study"], two_labs["db"]
    eid = two_labs["episode"]
    members = alice.get(f"/api/studies/{study}/members").json()
    assert [(m["username"], m["role"]) for m in members] == [("alice", "owner")]
    assert bob.get(f"/api/studies/{study}/members").status_code == 403
    # Bob as a viewer reads but does not exclude.
    r = alice.post(f"/api/studies/{study}/members", json={"username": "bob", "role": "viewer"})
    assert r.status_code == 201 and r.json()["role"] == "viewer"
    assert bob.get(f"/api/episodes/{eid}").status_code == 200
    r = bob.post(f"/api/episodes/{eid}/exclude", json={"reason": "x"})
    assert r.status_code == 403 and "viewer" in r.json()["detail"]
    # ... as an experimenter he does, but cannot manage members.
    r = alice.post(
        f"/api/studies/{study}/members", json={"username": "bob", "role": "experimenter"}
    )
    assert r.status_code == 200 and r.json()["role"] == "experimenter"
    assert bob.post(f"/api/episodes/{eid}/exclude", json={"reason": "x"}).status_code == 200
    r = bob.post(f"/api/studies/{study}/members", json={"username": "bob", "role": "owner"})
    assert r.status_code == 403
    # The last owner cannot step down or be removed.
    with db.read() as s:
        alice_id = s.scalar(select(User.id).where(User.username == "alice"))
        bob_id = s.scalar(select(User.id).where(User.username == "bob"))
    r = alice.post(f"/api/studies/{study}/members", json={"username": "alice", "role": "viewer"})
    assert r.status_code == 409 and "last owner" in r.json()["detail"]
    assert alice.delete(f"/api/studies/{study}/members/{alice_id}").status_code == 409
    # Removed, Bob is a stranger again.
    assert alice.delete(f"/api/studies/{study}/members/{bob_id}").status_code == 204
    assert bob.get(f"/api/episodes/{eid}").status_code == 403
    assert alice.delete(f"/api/studies/{study}/members/{bob_id}").status_code == 404
    r = alice.post(f"/api/studies/{study}/members", json={"username": "nobody", "role": "viewer"})
    assert r.status_code == 404
    r = alice.post(f"/api/studies/{study}/members", json={"username": "bob", "role": "boss"})
    assert r.status_code == 422


def test_member_changes_are_audited(two_labs):
    from app.storage.models import AuditEvent

    alice, study, db = two_labs["alice"], two_labs["study"], two_labs["db"]
    alice.post(f"/api/studies/{study}/members", json={"username": "bob", "role": "viewer"})
    with db.read() as s:
        ev = s.scalars(select(AuditEvent).where(AuditEvent.action == "member_added")).one()
    assert (ev.actor, ev.target, ev.details) == (
        "alice",
        f"study:{study}",
        {"user": "bob", "role": "viewer"},
    )


# -- the migration ------------------------------------------------------------------------------


def test_migration_makes_the_audited_creators_owners(tmp_path):
    from sqlalchemy import text

    from app.storage.db import migrate

    url = f"sqlite:///{tmp_path / 'old.db'}"
    migrate(url, "0007")
    db = Database(url)
    with db.engine.begin() as c:
        c.execute(
            text(
                "INSERT INTO user_account (id, username, password_hash, role, disabled, "
                "created_at) VALUES (7, 'carol', 'x', 'experimenter', 0, '2026-01-01')"
            )
        )
        for sid, source in ((1, None), (2, None), (3, "published:x")):
            c.execute(
                text(
                    "INSERT INTO study (id, name, kind, task, config, source, created_at) "
                    "VALUES (:id, 's', 'evaluation', 'fistbump', '{}', :src, '2026-01-01')"
                ),
                {"id": sid, "src": source},
            )
        # Study 1 by carol, study 2 by the CLI, study 3 imported (published).
        for i, (actor, target) in enumerate(
            (("carol", "study:1"), ("cli", "study:2"), ("carol", "study:3"))
        ):
            c.execute(
                text(
                    "INSERT INTO audit_event (at, actor, action, target, details, prev_hash, "
                    "hash) VALUES ('2026-01-01 09:00:00.000000', :a, 'study_created', :t, '{}', :p, :h)"
                ),
                {"a": actor, "t": target, "p": str(i), "h": str(i + 1)},
            )
    db.dispose()
    migrate(url, "0008")
    db = Database(url)
    with db.read() as s:
        rows = [(m.study_id, m.user_id, m.role) for m in s.scalars(select(StudyMember))]
    db.dispose()
    assert rows == [(1, 7, "owner")]
