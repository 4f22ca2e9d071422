"""Load test: 16 tablets rating, 2 dashboards watching, the controller recording at 20 Hz, all at
once on loopback, against the real server and controller processes.

``python scripts/load_test.py --seconds 60 [--db sqlite|postgres] [--json OUT]``

The harness itself is ``tests/harness/load.py`` (its docstring says what the load is and
which figures are reported); tests/test_load.py runs its short form in the suite.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tests.harness.load import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
