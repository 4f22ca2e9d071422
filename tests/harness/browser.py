"""What every page test needs: Debian's Chromium, a page logged in as someone, and an HTTP
client logged in the same way (for setting a session up faster than through the pages).

Page tests keep one browser per module (a launch costs a second or two) and one context per
test (cookies and storage of their own); a script error on a page fails the test that saw it.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import httpx
import pytest

from tests.conftest import CHROMIUM, CHROMIUM_ARGS, TEST_PASSWORD

DESKTOP = {"width": 1280, "height": 900}


@contextlib.contextmanager
def chromium(args: list[str] | None = None) -> Iterator[Any]:
    """A headless Chromium (skips the test where Playwright or Chromium is missing)."""
    sync_api = pytest.importorskip("playwright.sync_api")
    if not CHROMIUM.exists():
        pytest.skip(f"Chromium not installed at {CHROMIUM} (set APP_TEST_CHROMIUM)")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=args or CHROMIUM_ARGS
        )
        try:
            yield b
        finally:
            b.close()


def log_in(page: Any, base: str, username: str, password: str = TEST_PASSWORD) -> None:
    """Through the login form, as a person would."""
    page.goto(base + "/login")
    page.get_by_label("Username").fill(username)
    page.get_by_label("Password").fill(password)
    page.get_by_role("button", name="Log in").click()


@contextlib.contextmanager
def logged_in_page(
    browser: Any,
    base: str,
    username: str,
    viewport: dict[str, int] | None = None,
    default_timeout_ms: float | None = None,
) -> Iterator[Any]:
    """A page in a fresh context, logged in as ``username`` and on the study list; the test
    fails if any page it showed threw a script error."""
    expect = pytest.importorskip("playwright.sync_api").expect
    ctx = browser.new_context(viewport=viewport or DESKTOP)
    try:
        pg = ctx.new_page()
        if default_timeout_ms is not None:
            pg.set_default_timeout(default_timeout_ms)
        errors: list[str] = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        log_in(pg, base, username)
        expect(pg).to_have_url(base + "/")
        yield pg
        assert errors == []
    finally:
        ctx.close()


@contextlib.contextmanager
def api_client(base: str, username: str, password: str = TEST_PASSWORD) -> Iterator[httpx.Client]:
    """An httpx client logged in through the login form, sending the CSRF header."""
    with httpx.Client(base_url=base, timeout=30) as c:
        token = c.get("/login").text.split('name="login_csrf" value="')[1].split('"')[0]
        c.post("/login", data={"username": username, "password": password, "login_csrf": token})
        c.headers["X-CSRF-Token"] = c.cookies["csrf_token"]
        yield c
