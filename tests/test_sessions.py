"""Server-side login sessions, back-off instead of lock-out, and account rules (issue #14,
items 3, 6 and 9), through the real login form and a real SQLite file."""

from __future__ import annotations

import re
from datetime import UTC, datetime, timedelta

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from app.services import accounts
from app.storage.models import AuditEvent, LoginSession, User
from app.web import auth
from tests.conftest import TEST_PASSWORD, login


def _form_login(c: TestClient, username: str, password: str):
    page = c.get("/login")
    token = re.search(r'name="login_csrf" value="([^"]+)"', page.text).group(1)
    return c.post(
        "/login",
        data={"username": username, "password": password, "login_csrf": token},
        follow_redirects=False,
    )


def _copy(c: TestClient, app) -> TestClient:
    """Another client holding a copy of c's cookies (a stolen or forgotten cookie)."""
    other = TestClient(app)
    for name in (auth.COOKIE, auth.CSRF_COOKIE):
        other.cookies.set(name, c.cookies[name])
    other.headers["X-CSRF-Token"] = c.cookies[auth.CSRF_COOKIE]
    return other


def test_logout_ends_the_session_for_every_copy_of_the_cookie(db, client_for):
    c = client_for(db)
    copy = _copy(c, c.app)
    assert copy.get("/api/studies").status_code == 200
    r = c.post("/logout", follow_redirects=False)
    assert r.status_code == 303
    # The copy made before logout is dead for reads and writes alike.
    assert copy.get("/api/studies").status_code == 401
    assert copy.post("/api/studies", json={"name": "x", "kind": "evaluation"}).status_code == 401
    with db.read() as s:
        (row,) = s.scalars(select(LoginSession)).all()
    assert row.revoked_reason == "logout" and len(row.token_sha256) == 64
    # Only the digest is stored: the cookie's token is not in the database.
    assert copy.cookies[auth.COOKIE] not in row.token_sha256


def test_a_forged_cookie_of_the_old_signed_kind_is_no_login(db, client_for):
    from itsdangerous import URLSafeTimedSerializer

    c = client_for(db, role=None)
    for secret in ("dev-secret-change-me", c.app.state.settings.secret_key):
        forged = URLSafeTimedSerializer(secret, salt="lab-session").dumps({"uid": 1, "csrf": "x"})
        c.cookies.set(auth.COOKIE, forged)
        assert c.get("/api/studies").status_code == 401
        r = c.post("/api/users", json={}, headers={"X-CSRF-Token": "x"})
        assert r.status_code == 401


def test_idle_and_absolute_timeouts(db):
    uid = accounts.create_user(db, "ida", TEST_PASSWORD, "experimenter", actor="test")
    token, csrf = accounts.start_session(db, uid)
    t0 = datetime.now(UTC)
    ok = accounts.session_login(db, token, idle_s=600, absolute_s=3600, now=t0)
    assert ok is not None and ok.user.username == "ida" and ok.csrf == csrf
    # Active every 5 minutes: alive until the absolute limit, then over for good.
    t = t0
    while t < t0 + timedelta(minutes=55):
        t += timedelta(minutes=5)
        assert accounts.session_login(db, token, 600, 3600, now=t) is not None
    assert accounts.session_login(db, token, 600, 3600, now=t0 + timedelta(minutes=61)) is None
    assert accounts.session_login(db, token, 600, 3600, now=t0) is None  # stays ended
    # Idle: 11 minutes without a request ends another session.
    token2, _ = accounts.start_session(db, uid)
    t1 = datetime.now(UTC)
    assert accounts.session_login(db, token2, 600, 3600, now=t1 + timedelta(minutes=11)) is None
    with db.read() as s:
        reasons = sorted(r.revoked_reason for r in s.scalars(select(LoginSession)))
    assert reasons == ["expired", "idle"]


def test_password_change_and_admin_revoke_end_sessions(db, client_for):
    c = client_for(db)
    with db.read() as s:
        uid = s.scalar(select(User.id).where(User.username == "test-experimenter"))
    accounts.set_password(db, uid, "a-new-long-passphrase", actor="test-experimenter")
    assert c.get("/api/studies").status_code == 401
    c2 = TestClient(c.app)
    assert _form_login(c2, "test-experimenter", TEST_PASSWORD).status_code == 401
    assert _form_login(c2, "test-experimenter", "a-new-long-passphrase").status_code == 303
    assert c2.get("/api/studies").status_code == 200
    # An admin ends all of a user's sessions.
    adm = client_for(db, role="admin")
    r = adm.delete(f"/api/users/{uid}/sessions")
    assert r.status_code == 200 and r.json()["ended"] == 1
    assert c2.get("/api/studies").status_code == 401
    exp = TestClient(c.app)
    login(exp, db, username="another-experimenter")
    assert exp.delete(f"/api/users/{uid}/sessions").status_code == 403
    with db.read() as s:
        actions = [e.action for e in s.scalars(select(AuditEvent).order_by(AuditEvent.id))]
    assert "password_changed" in actions and actions.count("sessions_revoked") >= 2


def test_backoff_slows_without_locking_the_owner_out(db, client_for):
    c = client_for(db, role=None)
    accounts.create_user(db, "owner", TEST_PASSWORD, "experimenter", actor="test")
    now = [1000.0]
    c.app.state.login_backoff = auth.BackOff(clock=lambda: now[0])
    codes = [_form_login(c, "owner", "wrong-guess-1").status_code for _ in range(3)]
    assert codes == [401, 401, 401]  # the first failures cost nothing
    # Then a wait of 1 s after the 3rd; the right password is not even checked meanwhile.
    r = _form_login(c, "owner", TEST_PASSWORD)
    assert r.status_code == 429 and r.headers["retry-after"] == "1"
    assert "try again in 1 s" in r.json()["detail"]
    # Each further failure doubles the wait, up to a minute: never a lock-out.
    waits = []
    for _ in range(10):
        now[0] += 120
        _form_login(c, "owner", "wrong-guess-3")
        waits.append(c.app.state.login_backoff.wait_s("testclient|owner"))
    assert waits[:5] == [2.0, 4.0, 8.0, 16.0, 32.0] and max(waits) == 60.0
    # The owner waits at most a minute, then logs in; success clears the account's count.
    now[0] += 61
    assert _form_login(c, "owner", TEST_PASSWORD).status_code == 303


def test_failed_logins_are_audited_aggregated(db, client_for):
    c = client_for(db, role=None)
    now = [0.0]
    c.app.state.login_backoff = auth.BackOff(clock=lambda: now[0])
    for _ in range(20):
        now[0] += 100  # past every wait
        assert _form_login(c, "ghost", "not-the-password").status_code == 401
    with db.read() as s:
        rows = s.scalars(select(AuditEvent).where(AuditEvent.action == "login_failed")).all()
    assert [r.details["failures"] for r in rows] == [1, 2, 4, 8, 16]


@pytest.mark.parametrize(
    ("password", "why"),
    [
        ("1234567890", "most common"),
        ("Password123", "most common"),
        ("aaaaabbbbb", "5 different"),
        ("abcdefghijk", "consecutive"),
        ("xx-carol-2026-yy", "username"),
        ("short", "at least 10"),
    ],
)
def test_weak_passwords_are_refused(db, password, why):
    with pytest.raises(accounts.AuthError, match=why):
        accounts.create_user(db, "carol", password, "experimenter")


@pytest.mark.parametrize("name", ["adminı", "аdmin", "ad min", "", "x" * 81])
def test_look_alike_and_bad_usernames_are_refused(db, name):
    with pytest.raises(accounts.AuthError, match="ASCII"):
        accounts.create_user(db, name, TEST_PASSWORD, "experimenter")


def test_usernames_are_unique_regardless_of_case_and_width(db):
    accounts.create_user(db, "Admin2", TEST_PASSWORD, "admin")
    with pytest.raises(accounts.AuthError, match="already exists"):
        accounts.create_user(db, "admin2", TEST_PASSWORD, "admin")
    with pytest.raises(accounts.AuthError, match="already exists"):
        accounts.create_user(db, "ａｄｍｉｎ2", TEST_PASSWORD, "admin")  # fullwidth: NFKC


def test_login_form_cookie_is_secure_over_https(db):
    from app.config import Settings
    from app.main import create_app

    app = create_app(Settings(env="test", database_url=db.url), db)
    c = TestClient(app, base_url="https://testserver")
    r = c.get("/login")
    (csrf_cookie,) = [h for h in r.headers.get_list("set-cookie") if h.startswith("login_csrf=")]
    assert "secure" in csrf_cookie.lower()
    login(c, db, username="sec", role="experimenter")
    assert c.get("/api/studies").status_code == 200


def test_cli_set_password_and_end_sessions(db, monkeypatch, capsys):
    import io

    from app.cli import main
    from app.config import get_settings

    monkeypatch.setenv("APP_DATABASE_URL", db.url)
    get_settings.cache_clear()
    try:
        uid = accounts.create_user(db, "cli-user", TEST_PASSWORD, "experimenter", actor="test")
        token, _ = accounts.start_session(db, uid)
        assert main(["end-sessions", "nobody"]) == 2
        assert "no user 'nobody'" in capsys.readouterr().err
        monkeypatch.setattr("sys.stdin", io.StringIO("1234567890\n"))
        assert main(["set-password", "cli-user", "--password-stdin"]) == 2
        assert "most common" in capsys.readouterr().err
        assert accounts.session_login(db, token, 600, 3600) is not None  # nothing changed
        monkeypatch.setattr("sys.stdin", io.StringIO("a-fresh-passphrase\n"))
        assert main(["set-password", "cli-user", "--password-stdin"]) == 0
        assert accounts.session_login(db, token, 600, 3600) is None
        token2, _ = accounts.start_session(db, uid)
        assert main(["end-sessions", "cli-user"]) == 0
        assert "1 session(s)" in capsys.readouterr().out
        assert accounts.session_login(db, token2, 600, 3600) is None
    finally:
        get_settings.cache_clear()
