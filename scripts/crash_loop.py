"""Crash loop: ``kill -9`` the web server or the controller mid-session, restart it, and check
that nothing acknowledged was lost, nothing was doubled, and the session resumes where it was.

``python scripts/crash_loop.py --rounds 20 [--db sqlite|postgres] [--seed N] [--json OUT]``

The harness itself is ``tests/harness/crash_loop.py`` (its docstring says what runs and what
is checked); tests/test_crash.py runs its short form in the suite.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tests.harness.crash_loop import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
