"""Accounts, roles, CSRF, login rate limit, and what a tablet token can (not) do."""

from __future__ import annotations

import re

import pytest
from fastapi.routing import APIRoute
from sqlalchemy import func, select

from app.storage import repo
from app.storage.models import Rating
from tests.conftest import TEST_PASSWORD, login

OPEN = {
    "/login",
    "/t/{token}",
    "/api/tablet/{token}/state",
    "/api/tablet/{token}/ratings",
    "/api/tablet/{token}/answers",
}


def all_routes(routes, prefix: str = ""):
    """Every APIRoute, also inside FastAPI's lazily included routers."""
    for r in routes:
        if isinstance(r, APIRoute):
            yield prefix + r.path, r
        elif hasattr(r, "original_router"):
            yield from all_routes(r.original_router.routes, prefix + r.include_context.prefix)


def _fill(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "1", path)


def test_every_route_refuses_an_anonymous_user(imported_db, client_for):
    c = client_for(imported_db, role=None)
    seen = 0
    for path, route in all_routes(c.app.routes):
        if path in OPEN:
            continue
        for method in route.methods - {"HEAD"}:
            r = c.request(method, _fill(path), follow_redirects=False)
            seen += 1
            if path.startswith("/api/"):
                assert r.status_code == 401, (method, path, r.status_code)
                assert r.json() == {"detail": "login required"}
            else:
                assert r.status_code in (303, 401), (method, path)
                if r.status_code == 303:
                    assert r.headers["location"].startswith("/login?next=")
    assert seen >= 15


def test_login_logout_and_cookie_flags(imported_db, client_for):
    c = client_for(imported_db, role=None)
    login(c, imported_db)
    cookies = c.cookies
    assert "lab_session" in cookies and "csrf_token" in cookies
    assert c.get("/api/studies").status_code == 200
    r = c.post("/logout", follow_redirects=False)
    assert r.status_code == 303


def test_set_cookie_is_httponly_samesite_and_secure_over_https(imported_db, client_for):
    c = client_for(imported_db, role=None)
    from app.web.auth import create_user

    create_user(imported_db, "secure-user", TEST_PASSWORD, "experimenter")
    page = c.get("https://testserver/login")
    token = re.search(r'name="login_csrf" value="([^"]+)"', page.text).group(1)
    r = c.post(
        "https://testserver/login",
        data={"username": "secure-user", "password": TEST_PASSWORD, "login_csrf": token},
        follow_redirects=False,
    )
    session_cookie = [h for h in r.headers.get_list("set-cookie") if h.startswith("lab_session=")][
        0
    ]
    lowered = session_cookie.lower()
    assert "httponly" in lowered and "samesite=lax" in lowered and "secure" in lowered


def test_state_changes_without_csrf_are_refused(imported_db, client_for):
    c = client_for(imported_db)
    with imported_db.read() as s:
        info = repo.list_episodes(s, 3)[0][0]
    body = {"value": 3, "client_request_id": "no-csrf-0001", "episode_id": info.id}
    del c.headers["X-CSRF-Token"]
    r = c.post(f"/api/sessions/{info.session_id}/ratings", json=body)
    assert r.status_code == 403 and "CSRF" in r.json()["detail"]
    r = c.post("/logout", data={"csrf_token": "wrong"}, follow_redirects=False)
    assert r.status_code == 403
    r = c.post("/logout", data={"csrf_token": c.cookies["csrf_token"]}, follow_redirects=False)
    assert r.status_code == 303
    with imported_db.read() as s:
        assert s.scalar(select(func.count(Rating.id))) == 0


def test_login_form_needs_its_csrf_token(imported_db, client_for):
    c = client_for(imported_db, role=None)
    r = c.post("/login", data={"username": "x", "password": "y", "login_csrf": "forged"})
    assert r.status_code == 403


def test_admin_routes_refuse_an_experimenter(imported_db, client_for):
    exp = client_for(imported_db)
    assert exp.get("/api/users").status_code == 403
    adm = client_for(imported_db, role="admin")
    users = adm.get("/api/users").json()
    assert {u["username"] for u in users} >= {"test-admin", "test-experimenter"}
    assert all("password_hash" not in u for u in users)


def test_tablet_token_is_scoped_to_its_session(imported_db, client_for):
    from tests.harness.members import own_copy_of_published

    exp = client_for(imported_db)
    own_copy_of_published(imported_db, 3)  # published data pairs no tablets
    with imported_db.read() as s:
        infos, _ = repo.list_episodes(s, 3)
    mine = infos[0]
    other = next(i for i in infos if i.session_id != mine.session_id)
    paired = exp.post(f"/api/sessions/{mine.session_id}/tablet").json()
    assert paired["url"].endswith("/t/" + paired["token"]) and "<svg" in paired["qr_svg"]
    tab = client_for(imported_db, role=None)
    tok = paired["token"]
    locked = tab.get(f"/api/tablet/{tok}/state").json()
    assert locked["open"] is False and locked["episode_id"] is None and locked["anchors"] == {}
    # Locked: nothing can be rated before the experimenter opens the rating.
    body = {"value": 4, "client_request_id": "tab-0000001", "episode_id": mine.id}
    assert tab.post(f"/api/tablet/{tok}/ratings", json=body).status_code == 409
    exp.post(f"/api/sessions/{mine.session_id}/open-rating", json={"episode_id": mine.id})
    st = tab.get(f"/api/tablet/{tok}/state").json()
    assert st["open"] and st["episode_id"] == mine.id and st["anchors"]["1"] == "very poor"
    # Another session's episode is refused; the session's own is stored once, retries answer 200.
    bad = tab.post(f"/api/tablet/{tok}/ratings", json={**body, "episode_id": other.id})
    assert bad.status_code == 409
    assert tab.post(f"/api/tablet/{tok}/ratings", json=body).status_code == 201
    assert tab.post(f"/api/tablet/{tok}/ratings", json=body).status_code == 200
    assert tab.get(f"/api/tablet/{tok}/state").json()["open"] is False
    # The token reads nothing else: no study, episode or export data.
    for path in (
        "/api/studies",
        f"/api/episodes/{mine.id}",
        "/api/studies/3/export",
        f"/api/sessions/{mine.session_id}/ratings",
    ):
        assert tab.get(path, headers={"Authorization": f"Bearer {tok}"}).status_code == 401, path
    # Bad Likert values are refused on the tablet too.
    exp.post(
        f"/api/sessions/{mine.session_id}/open-rating",
        json={"episode_id": mine.id, "item": "again"},
    )
    r = tab.post(
        f"/api/tablet/{tok}/ratings", json={**body, "client_request_id": "tab-0000002", "value": 0}
    )
    assert r.status_code == 422 and "greater than or equal to 1" in r.json()["detail"]
    # Revoked: the link is dead.
    exp.delete(f"/api/sessions/{mine.session_id}/tablet")
    assert tab.get(f"/api/tablet/{tok}/state").status_code == 404
    assert tab.get(f"/t/{tok}").status_code == 404
    with imported_db.read() as s:
        assert s.scalar(select(func.count(Rating.id))) == 1


def test_create_user_cli(monkeypatch, imported_db, capsys):
    import io

    from app.cli import main
    from app.config import get_settings

    monkeypatch.setenv("APP_DATABASE_URL", imported_db.url)
    get_settings.cache_clear()
    try:
        monkeypatch.setattr("sys.stdin", io.StringIO("a-long-password\n"))
        assert main(["create-user", "alice", "--role", "admin", "--password-stdin"]) == 0
        monkeypatch.setattr("sys.stdin", io.StringIO("short\n"))
        assert main(["create-user", "bob", "--password-stdin"]) == 2
        assert "at least 10 characters" in capsys.readouterr().err
    finally:
        get_settings.cache_clear()


@pytest.mark.parametrize("target", ["https://evil.example/", "//evil.example/x"])
def test_login_never_redirects_off_site(imported_db, client_for, target):
    from app.web.auth import create_user

    c = client_for(imported_db, role=None)
    create_user(imported_db, "redir", TEST_PASSWORD, "experimenter")
    page = c.get("/login", params={"next": target})
    token = re.search(r'name="login_csrf" value="([^"]+)"', page.text).group(1)
    r = c.post(
        "/login",
        data={"username": "redir", "password": TEST_PASSWORD, "login_csrf": token, "next": target},
        follow_redirects=False,
    )
    assert r.headers["location"] == "/"


def test_security_headers_on_pages_api_and_tablet(imported_db, client_for):
    c = client_for(imported_db)
    for path in ("/", "/api/studies", "/login", "/static/style.css"):
        h = c.get(path).headers
        assert h["x-content-type-options"] == "nosniff", path
        assert h["referrer-policy"] == "no-referrer"
        assert "frame-ancestors 'none'" in h["content-security-policy"]
        assert "script-src 'self'" in h["content-security-policy"]
        assert "unsafe-inline" not in h["content-security-policy"]


def test_no_template_has_inline_script():
    from pathlib import Path

    # controller.html and camera.html are served by the controller process, not this app.
    for t in Path("templates").glob("*.html"):
        if t.name in ("controller.html", "camera.html"):
            continue
        text = t.read_text()
        assert "<script>" not in text and " onclick=" not in text, t


def test_exports_never_carry_demographics(imported_db, client_for):
    import io
    import zipfile

    c = client_for(imported_db)
    r = c.post("/api/studies", json={"name": "demo check", "kind": "hbf_collection"})
    sid = r.json()["id"]
    c.post(
        f"/api/studies/{sid}/participants",
        json={"age_band": "UNIQUE-AGE-BAND", "gender": "UNIQUE-GENDER"},
    )
    for study in (sid, 1):
        for fmt in ("published", "csv"):
            r = c.get(f"/api/studies/{study}/export", params={"format": fmt})
            if study == sid and fmt == "published":
                # Nothing recorded yet: the published layout holds recordings only.
                assert r.status_code == 422
                continue
            with zipfile.ZipFile(io.BytesIO(r.content)) as z:
                for name in z.namelist():
                    data = z.read(name)
                    assert b"UNIQUE-AGE-BAND" not in data and b"UNIQUE-GENDER" not in data
    for path in ("/api/episodes", f"/api/studies/{sid}", f"/api/studies/{sid}/overview"):
        assert "UNIQUE-GENDER" not in c.get(path).text
