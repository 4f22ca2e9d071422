"""REST API and pages over the imported published data; ratings and their bad inputs."""

from __future__ import annotations

import threading
import uuid

import pytest
from sqlalchemy import func, select

from app.storage.models import Rating, StudySession


@pytest.fixture
def client(imported_db, client_for):
    return client_for(imported_db)


def test_studies_list_counts(client):
    r = client.get("/api/studies")
    assert r.status_code == 200
    by_kind = {s["kind"]: s for s in r.json()}
    assert by_kind["hbf_collection"]["participants"] == 15
    assert by_kind["hbf_collection"]["episodes"] == 135
    assert by_kind["rbf_interpretation"]["episodes"] == 180
    assert by_kind["evaluation"]["participants"] == 16
    assert by_kind["evaluation"]["episodes"] == 48


def test_episodes_filters_and_pages(client):
    sid = {s["kind"]: s["id"] for s in client.get("/api/studies").json()}
    r = client.get(
        "/api/episodes", params={"study": sid["rbf_interpretation"], "condition": "diversion"}
    )
    assert r.json()["total"] == 90
    r = client.get("/api/episodes", params={"condition": "diversion:RBF-2"})
    assert r.json()["total"] == 15
    assert {e["condition"] for e in r.json()["items"]} == {"diversion:RBF-2"}
    p1 = client.get(
        "/api/episodes", params={"study": sid["hbf_collection"], "page_size": 50}
    ).json()
    p3 = client.get(
        "/api/episodes", params={"study": sid["hbf_collection"], "page": 3, "page_size": 50}
    ).json()
    assert p1["total"] == 135 and len(p1["items"]) == 50 and len(p3["items"]) == 35
    code = p1["items"][0]["participant_code"]
    mine = client.get("/api/episodes", params={"participant": code}).json()
    assert mine["total"] == 9 and all(e["participant_code"] == code for e in mine["items"])
    r = client.get("/api/episodes", params={"page_size": 100000})
    assert r.status_code == 422 and "page_size: at most" in r.json()["detail"]


def test_episode_detail_has_every_array(client, published):
    items = client.get("/api/episodes", params={"condition": "wizard_of_oz"}).json()["items"]
    e = client.get(f"/api/episodes/{items[0]['id']}").json()
    assert e["n_steps"] == 60 and len(e["t"]) == 60
    assert len(e["arrays"]["observation"][0]) == 6 and len(e["arrays"]["robot_ori"][0]) == 3
    assert e["arrays"]["command"] is None  # published data holds measured joints only
    src = [
        p
        for p in published.episodes
        if p.condition == "wizard_of_oz" and p.folder + "#1" == e["source"]
    ][0]
    assert e["arrays"]["joints"] == src.arrays["joints"].tolist()
    assert client.get("/api/episodes/999999").status_code == 404
    assert client.get("/api/episodes/999999").json() == {"detail": "episode 999999 not found"}


def test_index_and_episode_pages(client):
    html = client.get("/").text
    assert "Fist-bump HBF collection (published)" in html and ">135<" in html
    eid = client.get("/api/episodes").json()["items"][0]["id"]
    page = client.get(f"/episodes/{eid}")
    assert page.status_code == 200 and page.text.count("<svg") >= 3
    assert "Hand heights" in page.text
    assert client.get("/static/style.css").status_code == 200


def test_export_endpoint_streams_a_zip(client):
    r = client.get("/api/studies/3/export", params={"format": "published"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/zip"
    assert r.content[:2] == b"PK"
    bad = client.get("/api/studies/3/export", params={"format": "xlsx"})
    assert bad.status_code == 422 and "unknown export format 'xlsx'" in bad.json()["detail"]
    assert client.get("/api/studies/99/export").status_code == 404


def _session_and_episode(db):
    """A session and one of its episodes, in a study the test client's user owns (the
    published studies are read-only: no ratings)."""
    from app.storage import repo
    from tests.harness.members import own_copy_of_published

    with db.read() as s:
        sess = s.scalars(select(StudySession).order_by(StudySession.id)).first()
        nxt = s.get(StudySession, sess.id + 1)
        infos, _ = repo.list_episodes(s)
    for study_id in {sess.study_id, nxt.study_id}:
        own_copy_of_published(db, study_id)
    ep = next(i for i in infos if i.session_id == sess.id)
    return sess.id, ep.id


@pytest.mark.parametrize(
    "value,fragment",
    [
        (0, "value: Input should be greater than or equal to 1 (got 0)"),
        (6, "value: Input should be less than or equal to 5 (got 6)"),
        ("x", "value: Input should be a valid integer (got 'x')"),
        ("3", "value: Input should be a valid integer (got '3')"),
        (3.5, "value: Input should be a valid integer (got 3.5)"),
        (None, "value: Input should be a valid integer (got None)"),
    ],
)
def test_bad_likert_values_get_422_with_a_clear_detail(client, imported_db, value, fragment):
    sid, eid = _session_and_episode(imported_db)
    r = client.post(
        f"/api/sessions/{sid}/ratings",
        json={"value": value, "client_request_id": uuid.uuid4().hex, "episode_id": eid},
    )
    assert r.status_code == 422
    assert r.json()["detail"] == fragment
    with imported_db.read() as s:
        assert s.scalar(select(func.count(Rating.id))) == 0


def test_a_repeated_submit_stores_one_rating(client, imported_db):
    sid, eid = _session_and_episode(imported_db)
    body = {"value": 4, "client_request_id": "tap-0001-abcd", "episode_id": eid}
    first = client.post(f"/api/sessions/{sid}/ratings", json=body)
    second = client.post(f"/api/sessions/{sid}/ratings", json=body)
    assert (first.status_code, second.status_code) == (201, 200)
    assert first.json()["id"] == second.json()["id"]
    changed = client.post(f"/api/sessions/{sid}/ratings", json={**body, "value": 2})
    assert changed.status_code == 409 and "already used" in changed.json()["detail"]
    assert [r["value"] for r in client.get(f"/api/sessions/{sid}/ratings").json()] == [4]


def test_rating_refers_to_its_own_session(client, imported_db):
    sid, eid = _session_and_episode(imported_db)
    r = client.post(
        f"/api/sessions/{sid + 1}/ratings",
        json={"value": 3, "client_request_id": "x" * 12, "episode_id": eid},
    )
    assert r.status_code == 422 and "does not belong to session" in r.json()["detail"]
    r = client.post(
        "/api/sessions/999999/ratings", json={"value": 3, "client_request_id": "y" * 12}
    )
    assert r.status_code == 404 and r.json()["detail"] == "session 999999 not found"


def test_eight_threads_rating_at_once_lose_nothing(imported_db):
    """Through the service (the same code as the endpoint), 8 threads × 20 ratings, each sent twice."""
    from app.services.ratings import submit_rating

    sid, eid = _session_and_episode(imported_db)
    errors: list[BaseException] = []

    def tablet(k: int) -> None:
        try:
            for i in range(20):
                rid = f"t{k}-r{i}-xxxx"
                for _ in range(2):
                    submit_rating(imported_db, sid, 1 + (i % 5), rid, eid, item=f"q{k}-{i}")
        except BaseException as e:  # noqa: BLE001
            errors.append(e)

    threads = [threading.Thread(target=tablet, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    with imported_db.read() as s:
        assert s.scalar(select(func.count(Rating.id))) == 160
        assert s.scalar(select(func.count(func.distinct(Rating.client_request_id)))) == 160
