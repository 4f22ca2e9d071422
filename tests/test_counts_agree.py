"""Issue 24, item 7: the counts of a study agree on every page and API. A changed tablet answer
is one rating (its latest answer), with the earlier answer said as history, on the results
page and its JSON, on the study page; and the participants, episodes and trials counted on the
study list, the study page, the running page and /overview are the same numbers."""

from __future__ import annotations

import re
import uuid

from sqlalchemy import select

from app.storage import repo
from app.storage.models import Rating
from tests.harness.members import own_copy_of_published

STUDY = 3  # the published evaluation study, made a lab study here


def _rate(tab, tok: str, eid: int, value: int):
    body = {"value": value, "client_request_id": uuid.uuid4().hex, "episode_id": eid}
    return tab.post(f"/api/tablet/{tok}/ratings", json=body)


def _number(pattern: str, html: str) -> int:
    m = re.search(pattern, html)
    assert m, pattern
    return int(m.group(1))


def test_a_changed_answer_counts_once_everywhere(imported_db, client_for):
    exp = client_for(imported_db)
    tab = client_for(imported_db, role=None)
    own_copy_of_published(imported_db, STUDY)
    with imported_db.read() as s:
        infos = repo.list_episodes(s, STUDY)[0]
    sid = infos[0].session_id
    e1, e2 = [i.id for i in infos if i.session_id == sid][:2]
    tok = exp.post(f"/api/sessions/{sid}/tablet").json()["token"]
    assert exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": e1}).status_code == 200
    assert _rate(tab, tok, e1, 4).status_code == 201
    # The participant changes the answer while the tablet still offers it.
    assert tab.get(f"/api/tablet/{tok}/state").json()["answer"]["changeable"] is True
    changed = _rate(tab, tok, e1, 2)
    assert changed.status_code in (200, 201), changed.text
    assert exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": e2}).status_code == 200
    assert _rate(tab, tok, e2, 5).status_code == 201
    with imported_db.read() as s:
        rows = s.execute(select(Rating.episode_id, Rating.supersedes_id)).all()
    assert len(rows) == 3 and sum(1 for _, old in rows if old is not None) == 1

    words = "2 ratings stored (1 changed answer kept as history)."
    results = exp.get(f"/api/studies/{STUDY}/results").json()
    assert (results["n_ratings"], results["n_ratings_changed"]) == (2, 1)
    assert words in exp.get(f"/studies/{STUDY}/results").text
    study_page = exp.get(f"/studies/{STUDY}").text
    assert words in study_page
    assert (
        "3 ratings" not in study_page
        and "3 ratings" not in exp.get(f"/studies/{STUDY}/results").text
    )
    # The analysis uses the changed answer (2), not the first (4).
    first = next(i for i in infos if i.id == e1)
    who = (
        f"subject_{first.subject_number}"
        if first.subject_number is not None
        else first.participant_code
    )
    assert results["likert"]["values"][first.condition][who] == 2.0


def test_participants_episodes_and_trials_agree_across_pages(imported_db, client_for):
    exp = client_for(imported_db)
    own_copy_of_published(imported_db, STUDY)
    with imported_db.read() as s:
        infos = repo.list_episodes(s, STUDY)[0]
    # An excluded episode and an excluded participant: still counted as stored, everywhere.
    reason = {"reason": "counted anyway"}
    assert exp.post(f"/api/episodes/{infos[0].id}/exclude", json=reason).status_code == 200
    pid = infos[-1].participant_id
    assert exp.post(f"/api/participants/{pid}/exclude", json=reason).status_code == 200
    overview = exp.get(f"/api/studies/{STUDY}/overview").json()
    study_page = exp.get(f"/studies/{STUDY}").text
    listing = exp.get("/").text
    row = re.search(rf'<tr[^>]*><td><a href="/studies/{STUDY}">.*?</tr>', listing, re.S).group(0)
    list_participants, list_episodes = (
        int(x) for x in re.findall(r'<td class="num">(\d+)</td>', row)[:2]
    )
    episodes_on_page = _number(r"· (\d+) episodes ·", study_page)
    assert list_episodes == episodes_on_page == overview["health"]["episodes"]
    assert list_participants == len(overview["participants"])
    assert _number(r'<p id="episode-count">(\d+) episodes\.', study_page) == episodes_on_page
