"""`make screenshots`: a PNG of every page, for review, and each page's server time.

Starts the web server and the controller (simulated robot, replayed poses) on a temporary
SQLite database with the bundled published data loaded (``python -m app load-demo``, as
``make run``; ``--data DIR`` imports a data folder instead), logs in as an admin, drives a
short session (consent, one recorded trial, a paired tablet showing its rating) so the session
and tablet pages have content, then shoots every HTML page the app routes (each study, results
page and episode kind; the tablet at 390×844, the rest at 1280×900; the login and an error
page too) into ``var/screenshots/`` with an ``index.html`` listing them.

Server time is the time to the first byte of the response over loopback (the body's transfer
is not counted), first request and the median of the next ones: the first includes what a
cache would save. Pages over the budget (200 ms) are listed at the end; nothing is fixed here.
"""

from __future__ import annotations

import argparse
import contextlib
import html
import os
import re
import secrets
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
OUT = ROOT / "var" / "screenshots"
BUDGET_MS = 200.0
CHROMIUM = Path(os.environ.get("APP_TEST_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
DESKTOP = {"width": 1280, "height": 900}
TABLET = {"width": 390, "height": 844}
ADMIN = "screens-admin"


@dataclass
class Page:
    name: str  # file stem
    path: str
    viewport: dict[str, int]
    logged_in: bool = True


@dataclass
class Timing:
    path: str
    status: int
    first_ms: float
    warm_ms: float

    @property
    def over(self) -> bool:
        return self.warm_ms > BUDGET_MS or self.first_ms > BUDGET_MS


# -- processes ----------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(proc: subprocess.Popen[bytes], url: str, log: Path, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            httpx.get(url, timeout=1)
            return
        except httpx.TransportError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                raise SystemExit(
                    f"{url} did not start; its log {log}:\n{log.read_text()[-3000:]}"
                ) from None
            time.sleep(0.2)


@contextlib.contextmanager
def _process(args: list[str], env: dict[str, str], log: Path, ready: str) -> Iterator[None]:
    with log.open("w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "app", *args], cwd=ROOT, env=env, stdout=out,
            stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        _wait(proc, ready, log)
        yield
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


@contextlib.contextmanager
def lab(tmp: Path, data: Path | None) -> Iterator[tuple[str, str]]:
    """The server and controller on a fresh database with the published data: (base, password)."""
    from app.services.accounts import create_user
    from app.storage.db import Database

    url = f"sqlite:///{tmp / 'screens.db'}"
    env = {**os.environ, "APP_DATABASE_URL": url, "APP_DATA_DIR": str(tmp / "var"),
           "APP_SECRET_KEY": secrets.token_urlsafe(36), "APP_ENV": "dev"}  # fmt: skip
    load = ["import-published", str(data)] if data else ["load-demo"]
    for cmd in (["migrate"], load):
        r = subprocess.run([sys.executable, "-m", "app", *cmd], cwd=ROOT, env=env,
                           capture_output=True, text=True)  # fmt: skip
        if r.returncode != 0:
            raise SystemExit(f"python -m app {' '.join(cmd)} failed:\n{r.stdout}{r.stderr}")
    password = secrets.token_urlsafe(16)
    db = Database(url)
    create_user(db, ADMIN, password, "admin", actor="screenshots")
    db.dispose()
    ctl_port, web_port = _free_port(), _free_port()
    ctl, base = f"http://127.0.0.1:{ctl_port}", f"http://127.0.0.1:{web_port}"
    env["APP_CONTROLLER_URL"] = ctl
    with (
        _process(["controller", "--port", str(ctl_port), "--robot", "sim", "--pose", "replay"],
                 env, tmp / "controller.log", ctl + "/state"),
        _process(["serve", "--port", str(web_port)], env, tmp / "server.log", base + "/login"),
    ):  # fmt: skip
        yield base, password


def login(base: str, username: str, password: str) -> httpx.Client:
    c = httpx.Client(base_url=base, timeout=60)
    token = re.search(r'name="login_csrf" value="([^"]+)"', c.get("/login").text)
    assert token, "no login form"
    r = c.post("/login", data={"username": username, "password": password,
                               "login_csrf": token.group(1)})  # fmt: skip
    if "csrf_token" not in c.cookies:
        raise SystemExit(f"login as {username} failed: {r.status_code}")
    c.headers["X-CSRF-Token"] = c.cookies["csrf_token"]
    return c


# -- content ------------------------------------------------------------------------------------


def _ok(r: httpx.Response) -> Any:
    if r.status_code >= 400:
        raise SystemExit(f"{r.request.method} {r.request.url}: {r.status_code} {r.text[:300]}")
    return r.json()


def drive_session(c: httpx.Client) -> dict[str, Any]:
    """A lab study with one participant: consent, one recorded trial, a paired tablet showing
    that trial's rating. Returns the ids the pages need."""
    study = _ok(c.post("/api/studies", json={"name": "Screenshots: RBF session",
                                             "kind": "rbf_interpretation"}))  # fmt: skip
    sid = _ok(c.post(f"/api/studies/{study['id']}/participants", json={}))["session_id"]
    _ok(c.post(f"/api/sessions/{sid}/actions", json={"kind": "consent", "consent_version": "v1"}))
    _ok(c.post(f"/api/sessions/{sid}/record"))
    deadline = time.monotonic() + 90
    view = _ok(c.get(f"/api/sessions/{sid}"))
    while view["step"]["kind"] != "rating":
        if time.monotonic() > deadline:
            raise SystemExit(f"the recording did not finish: {view['step']}")
        time.sleep(0.5)
        view = _ok(c.get(f"/api/sessions/{sid}"))
    episode = view["step"]["episode_id"]
    pairing = _ok(c.post(f"/api/sessions/{sid}/tablet"))
    _ok(c.post(f"/api/sessions/{sid}/open-rating", json={"episode_id": episode}))
    return {"study": study["id"], "session": sid, "episode": episode,
            "token": pairing["token"]}  # fmt: skip


def _slug(path: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", path.strip("/")).strip("-") or "index"


def pages(c: httpx.Client, lab_ids: dict[str, Any], tmp: Path) -> tuple[list[Page], list[str]]:
    """Every GET HTML route of the app, each with the ids it needs; and the routes not shot
    (a parameter this script cannot fill)."""
    from app.config import Settings
    from app.main import create_app
    from app.web.errors import _api_routes

    # Only its route table is read: an empty database file beside the lab's.
    app = create_app(Settings(env="test", database_url=f"sqlite:///{tmp / 'routes.db'}"))
    study_ids = [s["id"] for s in _ok(c.get("/api/studies"))]
    episode_ids = []
    published_session = None
    for sid in study_ids:
        eps = _ok(c.get("/api/episodes", params={"study": sid, "page_size": 1}))
        if eps["items"] and sid != lab_ids["study"]:
            episode_ids.append(eps["items"][0]["id"])
            published_session = published_session or eps["items"][0]["session_id"]
    fill: dict[str, list[tuple[str, Any]]] = {
        "study_id": [(f"study-{s}", s) for s in study_ids],
        "episode_id": [(f"episode-{e}", e) for e in [*episode_ids, lab_ids["episode"]]],
        "session_id": [("lab-session", lab_ids["session"])]
        + ([("published-session", published_session)] if published_session else []),
        "token": [("tablet", lab_ids["token"])],
    }
    out: list[Page] = []
    skipped: list[str] = []
    seen: set[str] = set()
    for r in _api_routes(app):
        path = r.path_format
        if "GET" not in r.methods or path.startswith(("/api", "/static", "/openapi")):
            continue
        if path in seen:
            continue
        seen.add(path)
        params = re.findall(r"{(\w+)}", path)
        if not params:
            out.append(Page(_slug(path), path, DESKTOP, path != "/login"))
            continue
        if len(params) > 1 or params[0] not in fill:
            skipped.append(path)
            continue
        for label, value in fill[params[0]]:
            concrete = path.replace("{" + params[0] + "}", str(value))
            view = TABLET if params[0] == "token" else DESKTOP
            out.append(Page(_slug(path.replace("{" + params[0] + "}", label)), concrete, view))
    out += [
        Page("controller-camera", "/controller?page=camera", DESKTOP),
        Page("error-not-found", "/studies/999999", DESKTOP),
        Page("login", "/login", DESKTOP, logged_in=False),
    ]
    unique = {p.name: p for p in out}
    return list(unique.values()), skipped


# -- timing -------------------------------------------------------------------------------------


def ttfb_ms(c: httpx.Client, path: str) -> tuple[int, float]:
    """Time to the response's first byte (its status line and headers), in ms."""
    t = time.perf_counter()
    with c.stream("GET", path) as r:
        ms = (time.perf_counter() - t) * 1e3
        status = r.status_code
        r.read()
    return status, ms


def time_pages(c: httpx.Client, paths: Sequence[str], repeat: int = 3) -> list[Timing]:
    """First and warm (median of ``repeat`` more) time to first byte of each path."""
    out = []
    for path in paths:
        status, first = ttfb_ms(c, path)
        warm = [ttfb_ms(c, path)[1] for _ in range(repeat)]
        out.append(Timing(path, status, first, statistics.median(warm)))
    return out


def table(timings: Sequence[Timing]) -> str:
    w = max((len(t.path) for t in timings), default=4)
    lines = [f"{'page':<{w}}  status  first ms  warm ms", "-" * (w + 28)]
    for t in timings:
        flag = "  > 200 ms" if t.over else ""
        lines.append(f"{t.path:<{w}}  {t.status:>6}  {t.first_ms:>8.0f}  {t.warm_ms:>7.0f}{flag}")
    over = [t.path for t in timings if t.over]
    lines.append("")
    lines.append(f"over {BUDGET_MS:.0f} ms server time: " + (", ".join(over) if over else "none"))
    return "\n".join(lines)


# -- screenshots --------------------------------------------------------------------------------


def shoot(base: str, password: str, todo: Sequence[Page], out: Path) -> dict[str, str]:
    """A full-page PNG of each page; returns name -> problem for pages that could not be shot."""
    from playwright.sync_api import sync_playwright

    problems: dict[str, str] = {}
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        logged = b.new_context(viewport=DESKTOP)
        pg = logged.new_page()
        pg.goto(base + "/login")
        pg.get_by_label("Username").fill(ADMIN)
        pg.get_by_label("Password").fill(password)
        pg.get_by_role("button", name="Log in").click()
        pg.wait_for_url(base + "/")
        anonymous = b.new_context(viewport=DESKTOP)
        for page in todo:
            ctx = logged if page.logged_in else anonymous
            tab = ctx.new_page()
            tab.set_viewport_size(page.viewport)
            try:
                tab.goto(base + page.path, wait_until="load", timeout=60_000)
                tab.wait_for_timeout(1200)  # pages that poll or stream render their first view
                tab.screenshot(path=str(out / f"{page.name}.png"), full_page=True)
            except Exception as e:  # noqa: BLE001 - one page's failure is reported, not fatal
                problems[page.name] = str(e).splitlines()[0]
            finally:
                tab.close()
        b.close()
    return problems


def write_index(out: Path, todo: Sequence[Page], timings: dict[str, Timing],
                problems: dict[str, str], skipped: Sequence[str]) -> Path:  # fmt: skip
    rows = []
    for p in todo:
        t = timings.get(p.path)
        ms = f"{t.first_ms:.0f} / {t.warm_ms:.0f}" if t else "—"
        cls = ' class="over"' if t and t.over else ""
        img = (
            f'<a href="{p.name}.png"><img src="{p.name}.png" alt="{html.escape(p.path)}" '
            f'loading="lazy"></a>'
            if p.name not in problems
            else html.escape(problems[p.name])
        )
        rows.append(
            f"<tr{cls}><td><code>{html.escape(p.path)}</code><br>{p.viewport['width']}×"
            f"{p.viewport['height']}</td><td>{t.status if t else '—'}</td><td>{ms}</td><td>{img}</td></tr>"
        )
    body = (
        "<!doctype html><html lang='en'><head><meta charset='utf-8'><title>Screenshots</title>"
        "<style>body{font-family:sans-serif;margin:1rem}td{vertical-align:top;padding:.4rem;"
        "border-bottom:1px solid #ddd}img{max-width:640px;border:1px solid #ccc}"
        ".over td:nth-child(3){color:#c00;font-weight:bold}</style></head><body>"
        f"<h1>Every page</h1><p>Server time: time to first byte, first request / median of "
        f"the next three (ms); over {BUDGET_MS:.0f} ms in red.</p>"
        + (f"<p>Not shot (a parameter this script cannot fill): {html.escape(', '.join(skipped))}</p>" if skipped else "")
        + "<table><thead><tr><th>page</th><th>status</th><th>ms</th><th>screenshot</th></tr>"
        "</thead><tbody>" + "".join(rows) + "</tbody></table></body></html>"
    )  # fmt: skip
    path = out / "index.html"
    path.write_text(body)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument(
        "--data", type=Path, default=None, help="import this data folder instead of the demo"
    )
    ap.add_argument("--no-shots", action="store_true", help="server times only")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, lab(Path(tmp), args.data) as (base, password):
        c = login(base, ADMIN, password)
        ids = drive_session(c)
        todo, skipped = pages(c, ids, Path(tmp))
        timed = time_pages(c, [p.path for p in todo if p.logged_in])
        anon = httpx.Client(base_url=base, timeout=60)
        timed += time_pages(anon, [p.path for p in todo if not p.logged_in])
        print(table(timed))
        problems = {} if args.no_shots else shoot(base, password, todo, args.out)
    if not args.no_shots:
        index = write_index(args.out, todo, {t.path: t for t in timed}, problems, skipped)
        print(f"\n{len(todo) - len(problems)} screenshots in {args.out}; open {index}")
    for name, why in problems.items():
        print(f"not shot: {name}: {why}")
    if skipped:
        print("routes not shot (a parameter this script cannot fill): " + ", ".join(skipped))
    return 0


if __name__ == "__main__":
    sys.exit(main())
