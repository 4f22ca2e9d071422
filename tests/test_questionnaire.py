"""End-of-session questionnaire blocks on the tablet, each item with its scale metadata."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from app.domain.questionnaires import BLOCKS
from app.storage.models import Rating


def test_questionnaire_walk(imported_db, client_for):
    exp = client_for(imported_db)
    tab = client_for(imported_db, role=None)
    r = exp.post(
        "/api/studies",
        json={
            "name": "q",
            "kind": "evaluation",
            "config": {"questionnaires": ["godspeed_likeability"]},
        },
    )
    assert r.status_code == 201
    sid = exp.post(f"/api/studies/{r.json()['id']}/participants", json={}).json()["session_id"]
    tok = exp.post(f"/api/sessions/{sid}/tablet").json()["token"]
    item = "godspeed_likeability.1"
    # Not open yet: a new answer is refused.
    assert (
        tab.post(
            f"/api/tablet/{tok}/answers",
            json={"item": item, "value": 4, "client_request_id": "q-00000001"},
        ).status_code
        == 409
    )
    assert exp.post(f"/api/sessions/{sid}/open-questionnaire").status_code == 200
    st = tab.get(f"/api/tablet/{tok}/state").json()
    assert st["open"] and st["questionnaire"][0]["items"][0] == {
        "id": item,
        "left": "Dislike",
        "right": "Like",
        "reversed": False,
    }
    bad = tab.post(
        f"/api/tablet/{tok}/answers",
        json={"item": item, "value": 6, "client_request_id": "q-bad00001"},
    )
    assert bad.status_code == 422 and "from 1 to 5" in bad.json()["detail"]
    unknown = tab.post(
        f"/api/tablet/{tok}/answers",
        json={"item": "godspeed_x.1", "value": 3, "client_request_id": "q-bad00002"},
    )
    assert unknown.status_code == 422 and "unknown questionnaire block" in unknown.json()["detail"]
    for i, it in enumerate(BLOCKS["godspeed_likeability"].items):
        body = {"item": it.id, "value": 1 + i, "client_request_id": f"q-{i:08d}"}
        assert tab.post(f"/api/tablet/{tok}/answers", json=body).status_code == 201
        assert tab.post(f"/api/tablet/{tok}/answers", json=body).status_code == 200  # retry
    assert tab.get(f"/api/tablet/{tok}/state").json()["open"] is False  # closed when complete
    with imported_db.read() as s:
        rows = list(s.scalars(select(Rating).where(Rating.session_id == sid).order_by(Rating.id)))
    assert [r.item for r in rows] == [it.id for it in BLOCKS["godspeed_likeability"].items]
    assert all((r.scale_min, r.scale_max, r.episode_id) == (1, 5, None) for r in rows)


def test_unknown_block_is_refused_at_study_creation(imported_db, client_for):
    exp = client_for(imported_db)
    r = exp.post(
        "/api/studies",
        json={"name": "q", "kind": "evaluation", "config": {"questionnaires": ["nope"]}},
    )
    assert r.status_code == 422 and "unknown questionnaire block 'nope'" in r.json()["detail"]


@pytest.mark.parametrize("block", sorted(BLOCKS))
def test_blocks_have_five_point_items(block):
    b = BLOCKS[block]
    assert (b.scale_min, b.scale_max) == (1, 5) and len(b.items) == 5


def test_an_episode_is_rated_once_per_item(imported_db, client_for):
    """A late second 'open rating' click cannot let a participant rate the same run twice."""
    from app.storage import repo
    from tests.harness.members import own_copy_of_published

    exp = client_for(imported_db)
    tab = client_for(imported_db, role=None)
    own_copy_of_published(imported_db, 3)  # published data takes no ratings
    with imported_db.read() as s:
        info = repo.list_episodes(s, 3)[0][0]
    tok = exp.post(f"/api/sessions/{info.session_id}/tablet").json()["token"]
    exp.post(f"/api/sessions/{info.session_id}/open-rating", json={"episode_id": info.id})
    body = {"value": 3, "client_request_id": "once-0000001", "episode_id": info.id}
    assert tab.post(f"/api/tablet/{tok}/ratings", json=body).status_code == 201
    again = exp.post(f"/api/sessions/{info.session_id}/open-rating", json={"episode_id": info.id})
    assert again.status_code == 409 and "already rated" in again.json()["detail"]
    from app.services.ratings import RatingError, submit_rating

    with pytest.raises(RatingError, match="already has an answer"):
        submit_rating(imported_db, info.session_id, 4, "once-0000002", info.id)
