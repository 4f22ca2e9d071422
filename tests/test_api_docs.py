"""The OpenAPI schema and its docs page are behind the login and work offline (issue #14, 9)."""

from __future__ import annotations

import pytest

from tests.conftest import CHROMIUM, CHROMIUM_ARGS, TEST_PASSWORD


def test_schema_and_docs_need_a_login(db, client_for):
    anon = client_for(db, role=None)
    assert anon.get("/openapi.json", follow_redirects=False).status_code == 303
    assert anon.get("/docs", follow_redirects=False).status_code == 303
    exp = client_for(db)
    schema = exp.get("/openapi.json").json()
    assert "/api/studies" in schema["paths"]
    page = exp.get("/docs")
    assert page.status_code == 200 and "/static/swagger/swagger-ui-bundle.js" in page.text
    # Nothing is loaded from elsewhere, so the same CSP as every page holds.
    assert "default-src 'self'" in page.headers["content-security-policy"]
    assert exp.get("/static/swagger/swagger-ui-bundle.js").status_code == 200


@pytest.mark.browser
def test_docs_page_renders_offline_in_chromium(imported_db, tmp_path):
    """A real server and Chromium with no network beyond loopback: the operations appear."""
    sync_api = pytest.importorskip("playwright.sync_api")
    if not CHROMIUM.exists():
        pytest.skip(f"Chromium not installed at {CHROMIUM} (set APP_TEST_CHROMIUM)")
    import socket
    import threading
    import time

    import uvicorn

    from app.config import Settings
    from app.main import create_app
    from app.services.accounts import create_user

    create_user(imported_db, "docs-reader", TEST_PASSWORD, "experimenter", actor="test")
    app = create_app(
        Settings(env="test", database_url=imported_db.url, data_dir=tmp_path / "var"),
        imported_db,
    )
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    threading.Thread(target=server.run, daemon=True).start()
    while not server.started:
        time.sleep(0.05)
    errors: list[str] = []
    try:
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
            )
            try:
                page = browser.new_page()
                page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
                base = f"http://127.0.0.1:{port}"
                page.goto(f"{base}/docs")
                page.fill("input[name=username]", "docs-reader")
                page.fill("input[name=password]", TEST_PASSWORD)
                page.click("button[type=submit]")
                page.wait_for_url(f"{base}/docs")
                page.wait_for_selector(".opblock", timeout=30_000)
                assert page.locator(".opblock").count() > 20
            finally:
                browser.close()
    finally:
        server.should_exit = True
    assert not [e for e in errors if "Content Security Policy" in e], errors
