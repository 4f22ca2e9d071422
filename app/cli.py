"""``python -m app COMMAND``: every command of the product.

Errors a user can fix (a bad file, an unknown study) print one line to stderr and exit 2.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
import tarfile
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

from pydantic import ValidationError

from app.config import get_settings
from app.services.errors import ServiceError


class UsageError(Exception):
    """Printed as one line, exit code 2."""


def _db():
    from app.storage.db import Database, schema_problem

    s = get_settings()
    db = Database(s.database_url, s.sqlite_busy_timeout_ms)
    problem = schema_problem(db)
    if problem:
        raise UsageError(problem)
    return db


def cmd_migrate(args: argparse.Namespace) -> int:
    from app.storage.db import migrate

    migrate(get_settings().database_url)
    print("database at head")
    return 0


def cmd_import_published(args: argparse.Namespace) -> int:
    from app.services.importer import ImportConflict, import_published
    from app.services.published_reader import PublishedDataError

    data_dir = Path(args.data_dir)
    try:
        summary = import_published(_db(), data_dir)
    except (PublishedDataError, ImportConflict) as e:
        raise UsageError(str(e)) from None
    for line in summary.lines():
        print(line)
    return 0


def _safe_extract(archive: Path, dest: Path) -> Path:
    with tarfile.open(archive) as tf:
        tf.extractall(dest, filter="data")
    candidates = [p for p in dest.rglob("human_feature_experiment") if p.is_dir()]
    if not candidates:
        raise UsageError(f"{archive}: holds no human_feature_experiment folder")
    return candidates[0].parent


def cmd_load_demo(args: argparse.Namespace) -> int:
    """Import the bundled published data set, but only into an empty database."""
    from sqlalchemy import func, select

    from app.services.importer import import_published
    from app.storage.models import Study

    db = _db()
    with db.read() as s:
        n = s.scalar(select(func.count(Study.id)))
    if n and not args.force:
        print(f"database already holds {n} studies; demo not loaded")
        return 0
    archive = get_settings().demo_archive
    if not archive.is_file():
        raise UsageError(f"{archive}: demo archive missing")
    with tempfile.TemporaryDirectory() as tmp:
        summary = import_published(db, _safe_extract(archive, Path(tmp)), actor="demo")
    print(summary.lines()[-1])
    _demo_admin(db)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    import getpass

    from app.services.exporter import ExportError, ExportOptions, export_study
    from app.services.verify import HEADS_LOG

    out = Path(args.out)
    if not args.study.isdigit():
        raise UsageError(f"study: expected a study id (a whole number), got {args.study!r}")
    if args.demographics and args.format != "csv":
        raise UsageError("--demographics: only the csv format can include them")
    opts = ExportOptions(
        actor=f"cli:{getpass.getuser()}",
        include_demographics=args.demographics,
        heads_log=get_settings().data_dir / HEADS_LOG,
    )
    try:
        stream = export_study(_db(), int(args.study), args.format, opts)
    except ExportError as e:
        raise UsageError(str(e)) from None
    tmp = out.with_suffix(out.suffix + ".part")
    with tmp.open("wb") as f:
        for chunk in stream:
            f.write(chunk)
    tmp.replace(out)
    print(f"wrote {out} ({out.stat().st_size} bytes)")
    return 0


def cmd_import_export(args: argparse.Namespace) -> int:
    from app.services.csv_import import CsvImportError, import_csv_export

    try:
        summary = import_csv_export(_db(), Path(args.file))
    except CsvImportError as e:
        raise UsageError(str(e)) from None
    print(summary.line())
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from app.services.published_reader import PublishedDataError
    from app.services.reproduce import reproduce
    from app.web.report import write_report

    data_dir, out = Path(args.data_dir), Path(args.out)
    try:
        reproduce(data_dir, out, bc=None if args.no_bc else _bc_hook(args), report=write_report)
    except PublishedDataError as e:
        raise UsageError(str(e)) from None
    return 0


def _bc_hook(args: argparse.Namespace):
    from app.services.bc_jobs import reproduce_hook

    seeds = [int(x) for x in str(args.seeds).split(",") if x.strip()]
    if not seeds:
        raise UsageError("--seeds: give at least one seed, e.g. 0 or 0,1,2")
    return reproduce_hook(epochs=args.bc_epochs, seeds=seeds)


def _progress_bar(epoch: int, total: int, losses: list[float]) -> None:
    width = 30
    done = int(width * epoch / max(total, 1))
    loss = ", ".join(f"{x:.3f}" for x in losses[:4])
    sys.stderr.write(f"\r[{'#' * done}{'.' * (width - done)}] epoch {epoch}/{total}  NLL {loss}")
    if epoch >= total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def cmd_train_bc(args: argparse.Namespace) -> int:
    from app.services.bc_jobs import BCError, create_job, run_job

    db = _db()
    params = {
        "study_id": int(args.study),
        "datasets": [args.dataset],
        "seeds": [int(x) for x in str(args.seed).split(",")],
        "epochs": int(args.epochs),
    }
    try:
        from app.services.bc_jobs import training_set

        for seed in params["seeds"]:
            training_set(db, params["study_id"], args.dataset, seed)
    except (BCError, LookupError) as e:
        raise UsageError(str(e)) from None
    job_id = create_job(db, "train_bc", params, run_here=True)  # not the server's queue's
    job = run_job(db, job_id, on_progress=_progress_bar)
    if job["status"] != "done":
        raise UsageError(f"job {job_id} {job['status']}: {job['error'] or ''}".strip())
    for mid in job["result"]["model_ids"]:
        print(f"model {mid} stored (job {job_id})")
    return 0


def cmd_evaluate_bc(args: argparse.Namespace) -> int:
    import json

    from app.services.bc_jobs import BCError, evaluate_models, lopo_evaluate

    if args.lopo:
        if args.models or args.study is None:
            raise UsageError(
                "--lopo trains its own folds: give --study (and --dataset), no model ids"
            )
        try:
            res = lopo_evaluate(_db(), int(args.study), args.dataset, args.epochs, args.seed)
        except (BCError, LookupError) as e:
            raise UsageError(str(e)) from None
        print(
            f"leave-one-participant-out, {res['dataset']}, {res['folds']} folds, "
            f"{res['epochs']} epochs: e_imit {res['e_imit_mean']:.4f} ± {res['e_imit_sd']:.4f} rad"
        )
        if args.json:
            Path(args.json).write_text(json.dumps(res, indent=2))
        return 0
    if not args.models or len(args.models) > 2:
        raise UsageError("give one or two model ids (or --lopo --study ID)")
    try:
        res = evaluate_models(_db(), [int(x) for x in args.models], args.exclude_flag or ())
    except BCError as e:
        raise UsageError(str(e)) from None
    for mid, m in res["models"].items():
        print(
            f"model {mid}: e_imit {m['e_imit_mean']:.4f} ± {m['e_imit_sd']:.4f} rad over "
            f"{len(m['per_participant'])} participants"
        )
    if "test" in res:
        t = res["test"]
        print(f"paired t-test: t({t['df']}) = {t['t']:.3f}, p = {t['p']:.4g}, d_z = {t['d_z']:.3f}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


def cmd_run_job(args: argparse.Namespace) -> int:
    from app.services.bc_jobs import BCError, run_job
    from app.services.job_queue import QueueConfig, dispatch_quietly

    db = _db()
    try:
        job = run_job(db, int(args.job))
    except BCError as e:
        raise UsageError(str(e)) from None
    # Whoever finishes starts the next queued job (the server's dispatcher would, a bit later).
    dispatch_quietly(db, QueueConfig.from_settings(get_settings()))
    print(f"job {job['id']}: {job['status']}")
    return 0 if job["status"] in ("done", "cancelled") else 1


def _tracking_speed(value: str) -> float:
    try:
        return float(value)
    except ValueError:
        raise UsageError(f"--tracking-speed is a fraction in (0, 1], not {value!r}") from None


def cmd_fit_tracking(args: argparse.Namespace) -> int:
    import json

    from app.services.screening import fit_tracking_to_commands

    try:
        study_id = int(args.study)
    except ValueError:
        raise UsageError("--study is an id (a number)") from None
    out = fit_tracking_to_commands(_db(), study_id)
    print(
        f"study {study_id}: {out['episodes']} episode(s) with recorded commands; participants "
        f"{len(out['calibration_participants'])} calibration, "
        f"{len(out['held_out_participants'])} held out"
    )
    print(f"{'tracking speed':>14} {'RMSE calibration':>17} {'RMSE held out':>14}  (rad)")
    for row in out["tried"]:
        mark = "  <- fitted" if row["tracking_speed"] == out["tracking_speed"] else ""
        print(
            f"{row['tracking_speed']:>14g} {_fmt(row['calibration']):>17} "
            f"{_fmt(row['held_out']):>14}{mark}"
        )
    print(
        f"fitted tracking speed {out['tracking_speed']:g}"
        + ("" if out["improves_held_out"] else " (the held-out half does not confirm it)")
        + f": screen MODEL --against STUDY --tracking-speed {out['tracking_speed']:g}"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


def cmd_screen(args: argparse.Namespace) -> int:
    import json

    from app.services.screening import screen

    try:
        model_ids = [int(m) for m in args.models]
        study_id = int(args.against)
    except ValueError:
        raise UsageError("models and --against are ids (numbers)") from None
    profile = screen(
        _db(), model_ids, study_id, args.condition, actor="cli",
        tracking_speed=_tracking_speed(args.tracking_speed),
    )  # fmt: skip
    print(
        f"screening {profile['screening_id']}: {len(model_ids)} model(s) on "
        f"{profile['n_streams']} {profile['condition']} streams of study {study_id}"
    )
    ref = profile["reference"]
    print(f"{'RBF':<6} {ref:>14} " + " ".join(f"{'#' + str(m):>22}" for m in model_ids))
    for rid, r in profile["rbf"].items():
        cells = []
        for m in model_ids:
            v = r["models"][str(m)]
            p = v["test"]["p"]
            cells.append(f"{_fmt(v['mean']):>10} (p {_fmt(p):>8})")
        print(f"{rid:<6} {_fmt(r['reference']['mean']):>14} " + " ".join(cells) + f"  {r['unit']}")
    for m in model_ids:
        print(f"e_imit #{m}: {_fmt(profile['e_imit'][str(m)].get('e_imit_mean'))} rad")
    if args.json:
        Path(args.json).write_text(json.dumps(profile, indent=2))
    return 0


def cmd_refine(args: argparse.Namespace) -> int:
    import json

    from app.services.analyses import AnalysisSettings
    from app.services.refinement import influential_rbfs, refine

    try:
        model_id = int(args.model)
        study_id = int(args.against)
        from_study = None if args.influential_from is None else int(args.influential_from)
    except ValueError:
        raise UsageError("MODEL, --against and --influential-from are ids (numbers)") from None
    if args.rbf and from_study is not None:
        raise UsageError("either --rbf or --influential-from, not both")
    db = _db()
    rbfs = args.rbf
    if from_study is not None:
        rbfs = influential_rbfs(db, from_study, AnalysisSettings())
    out = refine(
        db, model_id, study_id, args.method, rbfs, actor="cli", condition=args.condition,
        tracking_speed=_tracking_speed(args.tracking_speed),
    )  # fmt: skip
    print(
        f"model {out['model_id']}: model {model_id} refined by {out['method']} toward "
        f"{', '.join(out['target']['rbfs'])} of study {study_id} ({out['parameters']}); "
        f"screening {out['screening_id']}"
    )
    print(f"{'RBF':<6} {'gap before':>11} {'gap after':>11} {'held-out before':>16} {'after':>9}")
    for rid in out["rbf_gap_before"]:
        print(
            f"{rid:<6} {_fmt(out['rbf_gap_before'][rid]):>11} "
            f"{_fmt(out['rbf_gap_after'][rid]):>11} "
            f"{_fmt(out['rbf_gap_before_held_out'][rid]):>16} "
            f"{_fmt(out['rbf_gap_after_held_out'][rid]):>9}  {out['units'][rid]}"
        )
    print(
        f"e_imit {_fmt(out['e_imit_before'])} -> {_fmt(out['e_imit_after'])} rad; "
        f"{_fmt(out['train_seconds'])} s"
    )
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.4g}"


def cmd_create_user(args: argparse.Namespace) -> int:
    import getpass

    from app.services.accounts import AuthError, create_user

    if args.password_stdin:
        password = sys.stdin.readline().rstrip("\n")
    else:
        password = getpass.getpass("password: ")
        if getpass.getpass("again: ") != password:
            raise UsageError("passwords differ")
    try:
        uid = create_user(_db(), args.username, password, args.role)
    except AuthError as e:
        raise UsageError(str(e)) from None
    print(f"user {args.username} ({args.role}) created, id {uid}")
    return 0


def _user_id(db, username: str) -> int:
    from sqlalchemy import select

    from app.storage.models import User

    with db.read() as s:
        uid = s.scalar(select(User.id).where(User.username == username))
    if uid is None:
        raise UsageError(f"no user {username!r}")
    return int(uid)


def cmd_set_password(args: argparse.Namespace) -> int:
    import getpass

    from app.services.accounts import set_password

    db = _db()
    uid = _user_id(db, args.username)
    if args.password_stdin:
        password = sys.stdin.readline().rstrip("\n")
    else:
        password = getpass.getpass("new password: ")
        if getpass.getpass("again: ") != password:
            raise UsageError("passwords differ")
    set_password(db, uid, password, actor="cli")  # an AuthError is an Invalid: exit 2
    print(f"password of {args.username} changed; every session of the user ended")
    return 0


def cmd_end_sessions(args: argparse.Namespace) -> int:
    from app.services.accounts import revoke_sessions

    db = _db()
    n = revoke_sessions(db, _user_id(db, args.username), "ended from the command line", "cli")
    print(f"{n} session(s) of {args.username} ended")
    return 0


FIRST_RUN_FILE = "first-run.txt"


def first_run_box(lines: Sequence[str]) -> str:
    """``lines`` framed, so the first-run password stands out from the log around it."""
    width = max(len(x) for x in lines)
    bar = "+" + "-" * (width + 2) + "+"
    return "\n".join([bar, *(f"| {x.ljust(width)} |" for x in lines), bar])


def _write_first_run(path: Path, text: str) -> bool:
    """The first-run login, written once with mode 0600 (an existing file is left alone)."""
    import os

    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        return False
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return True


def _demo_admin(db) -> None:
    """A fresh demo database gets an admin with a random password: printed last, in a box,
    and kept in APP_DATA_DIR/first-run.txt (0600) so it does not scroll away under the log."""
    import secrets

    from sqlalchemy import func, select

    from app.services.accounts import create_user
    from app.storage.models import User

    with db.read() as s:
        if s.scalar(select(func.count(User.id))):
            return
    password = secrets.token_urlsafe(12)
    create_user(db, "admin", password, "admin", actor="demo")
    s = get_settings()
    path = s.data_dir / FIRST_RUN_FILE
    body = [
        "First run: an admin account was created.",
        "  user:     admin",
        f"  password: {password}",
        f"Log in at {s.web_url}/login and change it (Account page).",
    ]
    _write_first_run(path, "\n".join(body) + "\n")
    print(first_run_box([*body, f"(also in {path}, readable by you only; delete it after)"]))


def cmd_verify(args: argparse.Namespace) -> int:
    from app.services.verify import HEADS_LOG, check_database, verify_export, write_head

    db = _db()
    heads = get_settings().data_dir / HEADS_LOG
    rep = check_database(db, expect=args.expect or [], heads_log=heads)
    problems = list(rep.problems)
    for f in args.exports:
        problems += verify_export(Path(f), db)
    head = f"event {rep.head[0]} {rep.head[1]}" if rep.head else "empty chain"
    if problems:
        print(f"error: {problems[0]}", file=sys.stderr)
        for p in problems[1:]:
            print(f"  also: {p}", file=sys.stderr)
        print(f"audit head: {head}", file=sys.stderr)
        return 2
    write_head(heads, rep.head, "verify", rep.chain_id)
    print(
        f"audit chain intact ({rep.events} events, {rep.rows} rows vouched for), every episode "
        "matches its content hash"
        + (f", {len(args.exports)} export manifest(s) match" if args.exports else "")
    )
    print(f"audit head: {head} (note it down; check later with verify --expect HASH)")
    return 0


# Routes the pages poll every second or two (and the live stream): one access-log line each
# would bury everything else, the first-run box included. Other requests are still logged.
QUIET_PATHS = (
    re.compile(r"^/api/tablet/[^/ ]+/state$"),
    re.compile(r"^/api/sessions/\d+/state$"),
    re.compile(r"^/api/sessions/\d+$"),
    re.compile(r"^/api/controller/(state|live)$"),
    re.compile(r"^/api/bc/jobs/\d+$"),
    re.compile(r"^/tablet/[^/ ]+/state$"),
)


class QuietPolling(logging.Filter):
    """Drops uvicorn's access-log lines of successful GETs to the polling routes."""

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args
        if not isinstance(args, tuple) or len(args) < 5:
            return True
        method, path, status = args[1], str(args[2]).split("?", 1)[0], args[4]
        if method != "GET" or not isinstance(status, int) or status >= 400:
            return True
        return not any(p.match(path) for p in QUIET_PATHS)


# Where a connected UDP socket's source address is read from. connect() on a datagram socket
# sends nothing: it only picks the route (and so this machine's address on that network). One
# per private range, for a lab network with no default route.
_ROUTE_PROBES = ("10.254.254.254", "172.31.254.254", "192.168.254.254")


def lan_address() -> str:
    """This machine's IPv4 address on the lab network, found without network access; the host
    name when no route or interface address says (a tablet may resolve it)."""
    import ipaddress
    import socket

    def usable(addr: str) -> bool:
        ip = ipaddress.ip_address(addr)
        return not (ip.is_loopback or ip.is_unspecified or ip.is_link_local)

    for probe in _ROUTE_PROBES:
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
                sock.connect((probe, 9))
                addr = str(sock.getsockname()[0])
        except OSError:
            continue
        if usable(addr):
            return addr
    name = socket.gethostname()
    try:
        infos = socket.getaddrinfo(name, None, socket.AF_INET, socket.SOCK_DGRAM)
    except OSError:
        infos = []
    return next((str(i[4][0]) for i in infos if usable(str(i[4][0]))), name)


def tablet_address(host: str, port: int, public_url: str) -> tuple[str, str]:
    """The address a tablet should open, and what serve says about it: APP_PUBLIC_URL when set,
    this machine's LAN address when serving every interface, else the address served on."""
    from app.config import WILDCARD_HOSTS, is_loopback_url, url_host

    if public_url:
        return public_url, "APP_PUBLIC_URL; the tablet links and QR codes use it"
    if host in WILDCARD_HOSTS:
        url = f"http://{url_host(lan_address())}:{port}"
        return (
            url,
            "this machine on the lab network; if a tablet cannot open it, set APP_PUBLIC_URL",
        )
    url = f"http://{url_host(host)}:{port}"
    if is_loopback_url(url):
        return url, (
            "loopback only: a tablet on another device cannot open it; serve on the lab network "
            "with make run HOST=0.0.0.0 (README: Running a study in your lab)"
        )
    return url, "the tablet links and QR codes use the address the experimenter's browser opened"


def _serve_banner(
    web: str, controller: str, first_run: Path | None, tablet: tuple[str, str] | None = None
) -> str:
    lines = [f"web app:    {web}"]
    if tablet is not None:
        lines += [f"tablet:     {tablet[0]}", f"            ({tablet[1]})"]
    lines.append(f"controller: {controller} (live view: {web}/controller)")
    if first_run is not None:
        lines.append(f"first run: the admin password is in {first_run}")
    return first_run_box(lines)


def cmd_serve(args: argparse.Namespace) -> int:
    import gc

    import uvicorn

    from app.config import WILDCARD_HOSTS, check_public_url, url_host

    s = get_settings()
    proxies = [p.strip() for p in s.trusted_proxies.split(",") if p.strip()]
    host, port = args.host or s.host, args.port or s.port
    tablet = tablet_address(host, port, s.public_url)
    if host in WILDCARD_HOSTS and not s.public_url:
        # The experimenter's browser on this machine opens 127.0.0.1; the tablet link must
        # carry the address the lab network reaches, so it is the one printed.
        s.public_url = check_public_url(tablet[0])
    # 0.0.0.0 is not an address a browser should open: this machine's own browser uses loopback.
    web = f"http://{'127.0.0.1' if host in WILDCARD_HOSTS else url_host(host)}:{port}"
    first_run = s.data_dir / FIRST_RUN_FILE
    banner = _serve_banner(
        web, s.controller_url, first_run if first_run.is_file() else None, tablet
    )
    print(banner, flush=True)

    class Server(uvicorn.Server):
        async def startup(self, sockets=None) -> None:  # type: ignore[no-untyped-def]
            await super().startup(sockets)
            # The objects alive once the app is up (modules, routes, the ORM's registry) stay
            # for the process's life: out of the collector's sight, a full collection walks
            # only what requests made, so it pauses every request a few times less long.
            gc.freeze()
            # Again after uvicorn's own start-up lines: the last thing on screen.
            print(banner, flush=True)

    # uvicorn believes X-Forwarded-For from 127.0.0.1 by default: a local client could then
    # rotate its address past the login back-off. Only configured proxies are believed.
    config = uvicorn.Config(
        "app.main:app", host=host, port=port,
        proxy_headers=bool(proxies), forwarded_allow_ips=proxies or "",
    )  # fmt: skip
    # After uvicorn.Config, which sets its loggers up.
    logging.getLogger("uvicorn.access").addFilter(QuietPolling())
    Server(config).run()
    return 0


COMMANDS: dict[str, tuple[Callable[[argparse.Namespace], int], str]] = {}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m app", description=__doc__)
    p.add_argument(
        "--log-level", default=None, help="debug | info | warning | error (default APP_LOG_LEVEL)"
    )
    sub = p.add_subparsers(dest="command", required=True)

    sp = sub.add_parser("serve", help="serve the web app")
    sp.add_argument("--host")
    sp.add_argument("--port", type=int)
    sp.set_defaults(func=cmd_serve)

    sp = sub.add_parser("migrate", help="bring the database schema to the latest revision")
    sp.set_defaults(func=cmd_migrate)

    sp = sub.add_parser("import-published", help="import the published fist-bump data set")
    sp.add_argument("data_dir", help="folder holding human_feature_experiment/ and the others")
    sp.set_defaults(func=cmd_import_published)

    sp = sub.add_parser(
        "import-export", help="re-import a study from this platform's csv export (a new study)"
    )
    sp.add_argument("file", help="the csv export zip")
    sp.set_defaults(func=cmd_import_export)

    sp = sub.add_parser("load-demo", help="import the bundled published data if the db is empty")
    sp.add_argument("--force", action="store_true", help="import even if studies exist")
    sp.set_defaults(func=cmd_load_demo)

    sp = sub.add_parser("export", help="export a study as a zip")
    sp.add_argument("study", help="study id")
    sp.add_argument("--format", default="published")
    sp.add_argument("--out", required=True)
    sp.add_argument(
        "--demographics",
        action="store_true",
        help="csv only: add demographics.csv (age band, gender, robot experience)",
    )
    sp.set_defaults(func=cmd_export)

    sp = sub.add_parser(
        "controller",
        help="run the robot controller process (see `python -m app controller -- --help`)",
    )
    sp.add_argument("options", nargs="*", help="--host, --port, --robot sim|naoqi, --pose ...")

    sp = sub.add_parser("create-user", help="create an admin or experimenter account")
    sp.add_argument("username")
    sp.add_argument("--role", default="experimenter", choices=["admin", "experimenter"])
    sp.add_argument("--password-stdin", action="store_true", help="read the password from stdin")
    sp.set_defaults(func=cmd_create_user)

    sp = sub.add_parser("set-password", help="change a user's password (ends their sessions)")
    sp.add_argument("username")
    sp.add_argument("--password-stdin", action="store_true", help="read the password from stdin")
    sp.set_defaults(func=cmd_set_password)

    sp = sub.add_parser("end-sessions", help="log a user out everywhere")
    sp.add_argument("username")
    sp.set_defaults(func=cmd_end_sessions)

    sp = sub.add_parser("verify", help="check the audit chain, episode hashes, export manifests")
    sp.add_argument("exports", nargs="*", help="export zips to check against their manifests")
    sp.add_argument(
        "--expect",
        action="append",
        metavar="HEAD",
        help="an audit head hash written down earlier; it must still be in the chain",
    )
    sp.set_defaults(func=cmd_verify)

    sp = sub.add_parser("train-bc", help="train a behavioural-cloning policy (progress bar)")
    sp.add_argument("--study", required=True, help="HBF collection study id")
    sp.add_argument("--dataset", required=True, choices=["natural", "guided"])
    sp.add_argument("--epochs", type=int, default=500)
    sp.add_argument("--seed", default="0", help="seed, or comma-separated seeds (stacked)")
    sp.set_defaults(func=cmd_train_bc)

    sp = sub.add_parser("evaluate-bc", help="imitation error of models on the WoZ runs")
    sp.add_argument("models", nargs="*", help="one or two model ids")
    sp.add_argument("--lopo", action="store_true", help="leave-one-participant-out instead")
    sp.add_argument("--study", help="with --lopo: the HBF collection study")
    sp.add_argument("--dataset", default="natural", choices=["natural", "guided"])
    sp.add_argument("--epochs", type=int, default=500)
    sp.add_argument("--seed", type=int, default=0)
    sp.add_argument("--exclude-flag", action="append", help="leave out episodes with this flag")
    sp.add_argument("--json", help="also write the results to this file")
    sp.set_defaults(func=cmd_evaluate_bc)

    sp = sub.add_parser(
        "screen", help="replay a study's human streams through BC models in the simulator"
    )
    sp.add_argument("models", nargs="+", help="model ids")
    sp.add_argument("--against", required=True, help="the study whose human streams to replay")
    sp.add_argument(
        "--condition",
        help="which episodes' streams (default: wizard_of_oz of an evaluation study, natural "
        "of an HBF collection study)",
    )
    sp.add_argument(
        "--tracking-speed",
        default="1",
        help="the simulated arm follows its commands at this fraction of its joint speed "
        "limits (default 1: the controller's robot; reproduce fits the recorded robot's)",
    )
    sp.add_argument("--json", help="also write the profile to this file")
    sp.set_defaults(func=cmd_screen)

    sp = sub.add_parser(
        "fit-tracking",
        help="fit the speed at which a study's robot followed its recorded commands (for screen)",
    )
    sp.add_argument("--study", required=True, help="a study recorded with this controller")
    sp.add_argument("--json", help="also write the fit to this file")
    sp.set_defaults(func=cmd_fit_tracking)

    sp = sub.add_parser(
        "refine", help="refine a BC model toward the Wizard-of-Oz robot's screened RBFs"
    )
    sp.add_argument("model", help="model id")
    # Checked by the service (one line, exit 2), not by argparse's choices (usage + error).
    sp.add_argument("--method", required=True, help="time_scale or weighting")
    sp.add_argument("--against", required=True, help="the study whose recorded robot is the target")
    sp.add_argument(
        "--rbf", action="append", help="a target RBF (repeatable; default RBF-2, reach velocity)"
    )
    sp.add_argument(
        "--influential-from", help="take the target RBFs an RBF-interpretation study found"
    )
    sp.add_argument(
        "--condition",
        help="whose streams and robot (default: wizard_of_oz of an evaluation study, natural "
        "of an HBF collection study)",
    )
    sp.add_argument(
        "--tracking-speed",
        default="1",
        help="the simulated arm follows its commands at this fraction of its joint speed "
        "limits (default 1: the controller's robot; reproduce fits the recorded robot's)",
    )
    sp.add_argument("--json", help="also write the comparison to this file")
    sp.set_defaults(func=cmd_refine)

    sp = sub.add_parser("run-job", help="run a queued background job (started by the server)")
    sp.add_argument("job")
    sp.set_defaults(func=cmd_run_job)

    sp = sub.add_parser(
        "reproduce", help="import the published data into a fresh db, run every analysis"
    )
    sp.add_argument("data_dir")
    sp.add_argument(
        "--out", required=True, help="folder for reproduce.db, report.html, results.json"
    )
    sp.add_argument("--no-bc", action="store_true", help="skip training the BC models")
    sp.add_argument("--bc-epochs", type=int, default=500)
    sp.add_argument("--seeds", default="0", help="comma-separated BC seeds, e.g. 0,1,2")
    sp.set_defaults(func=cmd_reproduce)

    for name, (func, help_) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_)
        sp.set_defaults(func=func)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["controller"]:
        # The controller process parses its own options (python -m app controller --help).
        from app.controller.service import main as controller_main

        return controller_main(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        from app.logs import LEVELS, configure

        level = (args.log_level or get_settings().log_level).lower()
        if level not in LEVELS:
            raise UsageError(f"log level must be one of {', '.join(LEVELS)}, not {level!r}")
        configure(level)
        return args.func(args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ServiceError as e:
        print(f"error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    except ValidationError as e:
        # Bad settings (APP_* variables): one line, not a traceback.
        err = e.errors()[0]
        msg = str(err.get("msg", "")).removeprefix("Value error, ")
        field = "_".join(str(x) for x in err.get("loc", ())).upper()
        if field and f"APP_{field}" not in msg:
            msg = f"APP_{field}: {msg}"
        print(f"error: settings: {msg}", file=sys.stderr)
        return 2
