"""``python -m app COMMAND``: every command of the product.

Errors a user can fix (a bad file, an unknown study) print one line to stderr and exit 2.
"""

from __future__ import annotations

import argparse
import sys
import tarfile
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

from pydantic import ValidationError

from app.config import get_settings


class UsageError(Exception):
    """Printed as one line, exit code 2."""


def _db():
    from app.storage.db import Database

    s = get_settings()
    return Database(s.database_url, s.sqlite_busy_timeout_ms)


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
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from app.services.exporter import ExportError, export_study

    out = Path(args.out)
    try:
        stream = export_study(_db(), int(args.study), args.format)
    except ExportError as e:
        raise UsageError(str(e)) from None
    tmp = out.with_suffix(out.suffix + ".part")
    with tmp.open("wb") as f:
        for chunk in stream:
            f.write(chunk)
    tmp.replace(out)
    print(f"wrote {out} ({out.stat().st_size} bytes)")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from app.services.published_reader import PublishedDataError
    from app.services.reproduce import reproduce

    data_dir, out = Path(args.data_dir), Path(args.out)
    try:
        reproduce(data_dir, out, bc=None if args.no_bc else _bc_hook(args))
    except PublishedDataError as e:
        raise UsageError(str(e)) from None
    return 0


def _bc_hook(args: argparse.Namespace):
    from app.services.bc_jobs import reproduce_hook

    seeds = [int(x) for x in str(args.seeds).split(",") if x.strip()]
    if not seeds:
        raise UsageError("--seeds: give at least one seed, e.g. 0 or 0,1,2")
    return reproduce_hook(epochs=args.bc_epochs, seeds=seeds)


def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    s = get_settings()
    uvicorn.run("app.main:app", host=args.host or s.host, port=args.port or s.port)
    return 0


COMMANDS: dict[str, tuple[Callable[[argparse.Namespace], int], str]] = {}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m app", description=__doc__)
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

    sp = sub.add_parser("load-demo", help="import the bundled published data if the db is empty")
    sp.add_argument("--force", action="store_true", help="import even if studies exist")
    sp.set_defaults(func=cmd_load_demo)

    sp = sub.add_parser("export", help="export a study as a zip")
    sp.add_argument("study", help="study id")
    sp.add_argument("--format", default="published", choices=["published", "csv"])
    sp.add_argument("--out", required=True)
    sp.set_defaults(func=cmd_export)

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
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ValidationError as e:
        # Bad settings (APP_* variables): one line, not a traceback.
        err = e.errors()[0]
        print(f"error: settings: {err.get('loc')}: {err.get('msg')}", file=sys.stderr)
        return 2
