"""A lab-day soak: 16 participants through each template (HBF collection, RBF interpretation,
evaluation) with a real day's irregular events, on the real server and controller processes,
then every export, ``verify`` and every study's results, with the server's memory over the day.

``python scripts/soak.py [--participants 16] [--db sqlite|postgres|both] [--json OUT] [--seed N]``
(``make soak`` runs both databases).

The harness itself is ``tests/harness/soak.py`` (its docstring says what the day is and what is
checked); tests/test_soak.py runs its short form (4 participants) in the suite.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from tests.harness.soak import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main())
