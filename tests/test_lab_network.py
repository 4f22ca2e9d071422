"""Serving a lab's network (issue #24, item 2): APP_PUBLIC_URL and `serve --host` put an address
a tablet can open into the pairing link and its QR code, `serve` prints that address at start,
and the session page warns when the link it shows is a loopback address.

127.0.0.2 stands in for the lab network: Linux routes all of 127/8 to lo, so a server bound
there is reached at an address other than the experimenter's 127.0.0.1, by a client that has
nothing but the link (no cookies, no base URL).
"""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
from pydantic import ValidationError

from app.config import ROOT, Settings, check_public_url, is_loopback_url

USERNAME = "lab-network-experimenter"
LOOPBACK_WARNING = (
    "A tablet on another device cannot open this link; serve on the lab network "
    "(see README: Running a study in your lab)"
)
# TEST-NET-1 (RFC 5737): an address no machine has; the page only shows a link on it.
LAB_ADDRESS = "192.0.2.10"


# -- the setting ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("given", "kept"),
    [
        ("", ""),
        ("http://192.168.1.20:8000", "http://192.168.1.20:8000"),
        ("http://192.168.1.20:8000/", "http://192.168.1.20:8000"),
        (" https://lab-pc.example ", "https://lab-pc.example"),
        ("http://[fd00::5]:8000", "http://[fd00::5]:8000"),
    ],
)
def test_public_url_is_kept_as_scheme_host_and_port(given, kept, tmp_path):
    assert Settings(env="test", data_dir=tmp_path, public_url=given).public_url == kept


@pytest.mark.parametrize(
    "bad",
    [
        "192.168.1.20:8000",  # no scheme
        "ftp://192.168.1.20",
        "http://",
        "http://192.168.1.20:8000/lab",  # the app's routes are at the root
        "http://192.168.1.20:8000/?x=1",
        "http://192.168.1.20:8000/#t",
        "http://admin:pw@192.168.1.20:8000",
        "http://192.168.1.20:99999",
        "http://192.168.1.20:port",
    ],
)
def test_a_public_url_with_another_scheme_no_host_or_a_path_is_refused(bad, tmp_path):
    with pytest.raises(ValidationError, match="APP_PUBLIC_URL must be http://HOST"):
        Settings(env="test", data_dir=tmp_path, public_url=bad)


def test_a_public_url_on_the_wildcard_address_says_why(tmp_path):
    with pytest.raises(ValidationError, match="0.0.0.0, where a server listens"):
        Settings(env="test", data_dir=tmp_path, public_url="http://0.0.0.0:8000")
    assert check_public_url("http://10.0.0.7:8000/") == "http://10.0.0.7:8000"


def test_a_bad_public_url_stops_serve_with_one_line(monkeypatch, capsys):
    from app.cli import main
    from app.config import get_settings

    monkeypatch.setenv("APP_PUBLIC_URL", "http://192.168.1.20:8000/lab")
    get_settings.cache_clear()
    try:
        assert main(["serve"]) == 2
    finally:
        get_settings.cache_clear()
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [
        "error: settings: APP_PUBLIC_URL must be http://HOST[:PORT] or https://HOST[:PORT] "
        "with no path, query or user, not 'http://192.168.1.20:8000/lab'"
    ]


@pytest.mark.parametrize(
    ("url", "loopback"),
    [
        ("http://127.0.0.1:8000/t/x", True),
        ("http://127.0.0.2:8000/t/x", True),  # all of 127/8: only this machine reaches it
        ("http://[::1]:8000/t/x", True),
        ("http://localhost:8000/t/x", True),
        ("http://LOCALHOST./t/x", True),
        ("http://lab.localhost:8000/t/x", True),
        ("http://192.168.1.20:8000/t/x", False),
        ("http://[fd00::5]:8000/t/x", False),
        ("http://lab-pc.example:8000/t/x", False),
    ],
)
def test_which_links_are_loopback(url, loopback):
    assert is_loopback_url(url) is loopback


def test_links_built_outside_a_request_use_the_public_url_else_where_serve_listens(tmp_path):
    def web_url(**kw) -> str:
        return Settings(env="test", data_dir=tmp_path, **kw).web_url

    assert web_url() == "http://127.0.0.1:8000"
    assert web_url(host="0.0.0.0", port=8080) == "http://127.0.0.1:8080"
    assert web_url(host="127.0.0.2", port=9000) == "http://127.0.0.2:9000"
    assert web_url(host="::1") == "http://[::1]:8000"
    assert web_url(host="0.0.0.0", public_url="http://10.0.0.7:8000/") == "http://10.0.0.7:8000"


# -- the pairing link -------------------------------------------------------------------------


def _app_client(database, tmp_path, base_url: str = "http://testserver", **settings):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from tests.conftest import login

    s = Settings(env="test", database_url=database.url, data_dir=tmp_path / "var", **settings)
    c = TestClient(create_app(s, database), base_url=base_url)
    login(c, database, username=USERNAME)
    return c


def _session(c) -> int:
    r = c.post(
        "/api/studies",
        json={
            "name": f"lab network {uuid.uuid4().hex[:8]}",
            "kind": "rbf_interpretation",
            "config": {"master_seed": 7, "steps": 8, "step_period": 0.02},
        },
    )
    assert r.status_code == 201, r.text
    p = c.post(f"/api/studies/{r.json()['id']}/participants", json={})
    assert p.status_code == 201, p.text
    return int(p.json()["session_id"])


def test_the_pairing_link_and_qr_code_use_the_public_url_not_the_browsers_address(db, tmp_path):
    public = f"http://{LAB_ADDRESS}:8000"
    with _app_client(db, tmp_path, public_url=public + "/") as c:
        sid = _session(c)
        paired = c.post(f"/api/sessions/{sid}/tablet").json()
        assert paired["url"] == f"{public}/t/{paired['token']}"
        assert paired["loopback"] is False
        again = c.get(f"/api/sessions/{sid}/tablet").json()
        assert again["url"] == paired["url"] and again["loopback"] is False
        # The QR code is the same link: segno draws it from the url, and one url one drawing.
        assert again["qr_svg"] == paired["qr_svg"]
        other = c.post(f"/api/sessions/{sid}/tablet").json()
        assert other["qr_svg"] != paired["qr_svg"]


def test_without_a_public_url_the_link_is_where_the_browser_came_and_loopback_is_said(db, tmp_path):
    with _app_client(db, tmp_path, base_url=f"http://{LAB_ADDRESS}:8000") as c:
        sid = _session(c)
        paired = c.post(f"/api/sessions/{sid}/tablet").json()
        assert paired["url"].startswith(f"http://{LAB_ADDRESS}:8000/t/")
        assert paired["loopback"] is False
    with _app_client(db, tmp_path, base_url="http://127.0.0.1:8000") as local:
        sid = _session(local)
        paired = local.post(f"/api/sessions/{sid}/tablet").json()
        assert paired["url"].startswith("http://127.0.0.1:8000/t/") and paired["loopback"]
        status = local.get(f"/api/sessions/{sid}/tablet").json()
        assert status["url"] == paired["url"] and status["loopback"] is True
        local.delete(f"/api/sessions/{sid}/tablet")
        assert local.get(f"/api/sessions/{sid}/tablet").json()["loopback"] is False


# -- the real server on another address of this machine -------------------------------------


def _free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def _wait_step(c: httpx.Client, sid: int, kinds: tuple[str, ...], timeout: float = 30) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        v = c.get(f"/api/sessions/{sid}").json()
        if v["step"]["kind"] in kinds or time.monotonic() > deadline:
            return v
        time.sleep(0.2)


def _server_log() -> str:
    from tests.harness import logs as test_logs

    test = test_logs.current_test()
    assert test is not None
    return next(p for p in test_logs.logs_of(test) if "-server" in p.name).read_text()


@pytest.mark.slow
def test_a_tablet_on_the_lab_address_pairs_and_rates_through_the_printed_link(
    imported_db, tmp_path
):
    from tests.conftest import start_controller, start_server
    from tests.harness.browser import api_client
    from tests.harness.members import user_id

    user_id(imported_db, USERNAME)
    port = _free_port("127.0.0.2")
    public = f"http://127.0.0.2:{port}"
    with (
        start_controller(imported_db.url) as ctl,
        start_server(
            imported_db.url, ctl, tmp_path / "var", host="127.0.0.2", port=port,
            APP_PUBLIC_URL=public,
        ) as base,
        api_client(base, USERNAME) as exp,
    ):  # fmt: skip
        assert base == public
        # serve printed the address a tablet should open (twice: before and after uvicorn's
        # start-up lines): the one the links carry.
        printed = [
            line.strip("|").strip()
            for line in _server_log().splitlines()
            if line.startswith("| tablet:")
        ]
        assert printed and all(p == f"tablet:     {public}" for p in printed), printed

        sid = _session(exp)
        r = exp.post(
            f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"}
        )
        assert r.status_code == 200, r.text
        link = exp.post(f"/api/sessions/{sid}/tablet").json()["url"]
        assert link.startswith(public + "/t/") and urlsplit(link).hostname == "127.0.0.2"
        origin, token = link.split("/t/", 1)

        # The tablet: a client of its own with the link alone.
        with httpx.Client(timeout=30) as tablet:
            page = tablet.get(link)
            assert page.status_code == 200 and 'id="locked"' in page.text
            assert tablet.get(f"{origin}/api/tablet/{token}/state").json()["open"] is False

            assert exp.post(f"/api/sessions/{sid}/record").status_code == 200
            v = _wait_step(exp, sid, ("rating",))
            assert v["step"]["kind"] == "rating", v["step"]
            eid = v["step"]["episode_id"]
            opened = exp.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": eid})
            assert opened.status_code == 200, opened.text

            state = tablet.get(f"{origin}/api/tablet/{token}/state").json()
            assert state["open"] is True and state["episode_id"] == eid
            body = {"value": 4, "client_request_id": uuid.uuid4().hex, "episode_id": eid}
            rated = tablet.post(f"{origin}/api/tablet/{token}/ratings", json=body)
            assert rated.status_code == 201, rated.text
            assert not tablet.cookies  # nothing but the link was needed

        stored = exp.get(f"/api/sessions/{sid}/ratings").json()
        assert [(x["episode_id"], x["value"], x["source"]) for x in stored] == [(eid, 4, "tablet")]
        status = exp.get(f"/api/sessions/{sid}/tablet").json()
        assert status["url"] == link and "answered" in status["indicator"]


# -- what serve prints ------------------------------------------------------------------------


@contextlib.contextmanager
def _serve(db, tmp_path: Path, *args: str, **env: str) -> Iterator[tuple[list[str], int]]:
    """`python -m app serve ARGS` as a lab would start it; its lines up to uvicorn's
    "running" one, and its port."""
    import os

    from tests.conftest import stop_process

    port = _free_port("127.0.0.1")
    full = {
        **os.environ,
        "APP_DATABASE_URL": db.url,
        "APP_ENV": "test",
        "APP_DATA_DIR": str(tmp_path / "var"),
        "APP_CONTROLLER_URL": "http://127.0.0.1:9",
        **env,
    }
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "serve", *args, "--port", str(port)],
        cwd=ROOT, env=full, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        for line in proc.stdout:  # ends when the process does: no fixed wait
            lines.append(line.rstrip("\n"))
            if "Uvicorn running on" in line:
                break
        assert any("Uvicorn running on" in x for x in lines), "\n".join(lines)
        yield lines, port
    finally:
        stop_process(proc)


def _box(lines: list[str], key: str) -> list[str]:
    """The first banner's line starting with KEY and the lines that continue it."""
    inner = [x.strip("|").strip() for x in lines if x.startswith("| ")]
    i = next(n for n, x in enumerate(inner) if x.startswith(key))
    out = [inner[i]]
    for x in inner[i + 1 :]:
        if not x.startswith("("):
            break
        out.append(x)
    return out


@pytest.mark.slow
def test_serve_on_another_address_prints_it_with_the_loopback_note(db, tmp_path):
    with _serve(db, tmp_path, "--host", "127.0.0.2") as (lines, port):
        assert lines[0].startswith("+--"), lines  # the banner comes first
        assert _box(lines, "web app:") == [f"web app:    http://127.0.0.2:{port}"]
        tablet = _box(lines, "tablet:")
        assert tablet[0] == f"tablet:     http://127.0.0.2:{port}"
        assert "a tablet on another device cannot open it" in tablet[1]
        assert "make run HOST=0.0.0.0" in tablet[1]
        assert httpx.get(f"http://127.0.0.2:{port}/login").status_code == 200


@pytest.mark.slow
def test_serve_with_a_public_url_prints_it_as_the_tablets_address(db, tmp_path):
    public = f"http://{LAB_ADDRESS}:8000"
    with _serve(db, tmp_path, "--host", "127.0.0.2", APP_PUBLIC_URL=public + "/") as (lines, _):
        tablet = _box(lines, "tablet:")
        assert tablet[0] == f"tablet:     {public}"
        assert "APP_PUBLIC_URL" in tablet[1]


@pytest.mark.slow
def test_serve_on_every_interface_prints_this_machines_lan_address(db, tmp_path):
    """--host 0.0.0.0: the address printed is one of this machine's own (a socket binds to
    it), not loopback, and the server answers there."""
    from app.cli import lan_address

    lan = lan_address()
    try:
        with socket.socket() as s:
            s.bind((lan, 0))
    except OSError:
        pytest.skip(f"this machine has no address on a network (lan_address gave {lan!r})")
    assert not is_loopback_url(f"http://{lan}/")
    with _serve(db, tmp_path, "--host", "0.0.0.0") as (lines, port):
        assert _box(lines, "web app:") == [f"web app:    http://127.0.0.1:{port}"]
        tablet = _box(lines, "tablet:")
        assert tablet[0] == f"tablet:     http://{lan}:{port}"
        assert "lab network" in tablet[1]
        assert httpx.get(f"http://{lan}:{port}/login").status_code == 200


# -- the session page's warning (Chromium) ----------------------------------------------------


@pytest.mark.browser
def test_the_session_page_warns_when_its_tablet_link_is_loopback(imported_db, tmp_path):
    pw = pytest.importorskip("playwright.sync_api")
    from tests.conftest import start_server
    from tests.harness.browser import api_client, chromium, logged_in_page
    from tests.harness.members import user_id

    user_id(imported_db, USERNAME)
    ctl = "http://127.0.0.1:9"  # pairing needs no controller

    def pair(page, base: str) -> str:
        with api_client(base, USERNAME) as c:
            sid = _session(c)
        page.goto(f"{base}/sessions/{sid}")
        page.get_by_role("button", name="Pair a tablet").click()
        pw.expect(page.locator("#tablet-url")).to_be_visible()
        return page.locator("#tablet-url").get_attribute("href") or ""

    with chromium() as browser:
        # The quick start: served on 127.0.0.1, the link is loopback and the page says so.
        with (
            start_server(imported_db.url, ctl, tmp_path / "a") as base,
            logged_in_page(browser, base, USERNAME) as page,
        ):
            assert pair(page, base).startswith(base + "/t/")
            note = page.locator("#tablet-loopback")
            pw.expect(note).to_be_visible()
            pw.expect(note).to_have_text(LOOPBACK_WARNING)
            pw.expect(note).to_have_attribute("role", "alert")
            # Again after a reload: the link comes back from the status poll, so does the note.
            page.reload()
            pw.expect(page.locator("#tablet-url")).to_be_visible()
            pw.expect(note).to_be_visible()
            # No link, no warning.
            page.get_by_role("button", name="Revoke").click()
            pw.expect(page.locator("#tablet-link")).to_have_text("revoked")
            pw.expect(note).to_be_hidden()
        # Served for the lab network: the link carries APP_PUBLIC_URL, and no warning.
        public = f"http://{LAB_ADDRESS}:8000"
        with (
            start_server(imported_db.url, ctl, tmp_path / "b", APP_PUBLIC_URL=public) as base,
            logged_in_page(browser, base, USERNAME) as page,
        ):
            assert pair(page, base).startswith(public + "/t/")
            # Polled once since the pairing: the status answer has not brought a warning.
            pw.expect(page.locator("#tablet-indicator")).to_contain_text("not connected yet")
            pw.expect(page.locator("#tablet-loopback")).to_be_hidden()
            page.reload()
            pw.expect(page.locator("#tablet-url")).to_be_visible()
            pw.expect(page.locator("#tablet-loopback")).to_be_hidden()
