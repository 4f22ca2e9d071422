"""The import graph: domain ← storage ← services ← web / cli; the controller and the BC code
use domain and storage only. Function-local imports count too (they hid a cycle before)."""

from __future__ import annotations

import ast
from pathlib import Path

APP = Path(__file__).resolve().parents[1] / "app"

# package -> packages of app it may import (besides itself and app.config)
ALLOWED = {
    "domain": set(),
    "storage": {"domain"},
    "bc": {"domain", "storage"},
    "controller": {"domain", "storage", "bc"},
    # Screening (app.services.screening) replays recorded streams through the controller's own
    # loop, clamps and simulated robot: a copy in services would drift from what runs live.
    "services": {"domain", "storage", "bc", "controller"},
    "web": {"domain", "storage", "bc", "services"},
}


def _imports(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text())
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("app."):
            out.append((node.lineno, node.module))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("app.")]
    return out


def test_no_upward_import():
    wrong = []
    for pkg, allowed in ALLOWED.items():
        for path in sorted((APP / pkg).rglob("*.py")):
            for line, module in _imports(path):
                target = module.split(".")[1]
                if target in (pkg, "config", "logs", "signing") or target in allowed:
                    continue
                wrong.append(f"{path.relative_to(APP.parent)}:{line} imports {module}")
    assert wrong == []


def test_no_package_cycle():
    graph: dict[str, set[str]] = {}
    for path in APP.rglob("*.py"):
        parts = path.relative_to(APP).parts
        pkg = parts[0] if len(parts) > 1 else path.stem
        for _, module in _imports(path):
            target = module.split(".")[1]
            if target != pkg:
                graph.setdefault(pkg, set()).add(target)

    def reaches(a: str, b: str, seen: set[str]) -> bool:
        return any(
            n == b or (n not in seen and reaches(n, b, seen | {n})) for n in graph.get(a, ())
        )

    cycles = [p for p in graph if p in ALLOWED and reaches(p, p, {p})]
    assert cycles == [], {p: graph[p] for p in cycles}


def test_the_web_app_starts_without_torch():
    """torch costs seconds to import; every `serve` (and every test server) paid it although
    the server needs it only to train, load or score a model (then imported where used)."""
    import subprocess
    import sys

    code = "import sys, app.main; print('torch' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == "False", out.stderr
