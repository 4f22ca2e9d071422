"""Log files of the processes a test starts (web server, controller), kept under
``var/test-logs/`` so that a red run says why: CI keeps the folder as an artifact and
``.ci/run`` prints the tails of the logs of a failed run.

A log is ``var/test-logs/<test>-<process>[-<xdist worker>].log``, named after the running test
(``PYTEST_CURRENT_TEST``); a second process of the same name in one test gets ``-2``, ``-3``...
Outside pytest (the harnesses' scripts) :func:`log_file` returns the given default instead.
A file goes to the subprocess as its stdout and stderr, never a pipe: a pipe nobody reads
fills up (64 KiB) and then stalls the process on its next log line.
"""

from __future__ import annotations

import os
import re
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TEST_LOGS = Path(os.environ.get("APP_TEST_LOGS", ROOT / "var" / "test-logs"))

# Each failed test's logs, one path a line, appended by tests/conftest.py (``.ci/run`` prints
# their tails and clears the list before the run).
FAILED_LIST = TEST_LOGS / "failed.list"

_lock = threading.Lock()
_by_test: dict[str, list[Path]] = {}
_starts: dict[str, int] = {}


def current_test() -> str | None:
    """The node id of the running test (``tests/x.py::test_y[p]``), None outside pytest."""
    current = os.environ.get("PYTEST_CURRENT_TEST")
    return current.rsplit(" (", 1)[0] if current else None


def log_file(process: str, default: Path | None = None) -> Path:
    """A new, empty log file for ``process`` of the running test (see the module docstring)."""
    test = current_test()
    if test is None:
        if default is None:
            raise RuntimeError("log_file outside a test needs a default path")
        default.parent.mkdir(parents=True, exist_ok=True)
        return default
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", test.removeprefix("tests/").replace(".py::", "-"))
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    name = f"{stem[:150]}-{process}" + (f"-{worker}" if worker else "")
    with _lock:
        _starts[name] = n = _starts.get(name, 0) + 1
        path = TEST_LOGS / (f"{name}.log" if n == 1 else f"{name}-{n}.log")
        _by_test.setdefault(test, []).append(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("")
    return path


def logs_of(test: str) -> list[Path]:
    """The log files the test with this node id opened, in order."""
    with _lock:
        return list(_by_test.get(test, []))


def tail(path: Path, lines: int = 60) -> str:
    """The last ``lines`` lines of a log, or why there are none."""
    try:
        text = path.read_text(errors="replace")
    except OSError as e:
        return f"(cannot read: {e})"
    return "\n".join(text.splitlines()[-lines:]) or "(empty)"


def note_failed(paths: list[Path]) -> None:
    """Add a failed test's logs to ``FAILED_LIST`` (one append: whole lines across workers)."""
    FAILED_LIST.parent.mkdir(parents=True, exist_ok=True)
    with FAILED_LIST.open("a") as f:
        f.write("".join(f"{p}\n" for p in paths))
