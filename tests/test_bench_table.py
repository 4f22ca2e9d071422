"""`make bench`'s table (scripts/bench.py): each part names the commit and the CPU it ran on,
and a previous figure from another CPU is marked, since timings compare only on one machine."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

from tests.conftest import ROOT

_spec = importlib.util.spec_from_file_location("bench", ROOT / "scripts" / "bench.py")
assert _spec and _spec.loader
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

ZEN3 = """processor\t: 0
model name\t: AMD EPYC
flags\t\t: fpu sse2 avx fma avx2 bmi2
processor\t: 1
model name\t: AMD EPYC
flags\t\t: fpu sse2 avx fma avx2 bmi2
"""
SPR = "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Platinum 8481C\nflags\t: avx2 avx512f amx_bf16\n"


def test_the_cpu_tag_names_the_model_cores_and_widest_vector_unit():
    assert bench.cpu_tag(ZEN3) == "AMD EPYC, 2 cores, AVX2"
    assert bench.cpu_tag(SPR) == "Intel(R) Xeon(R) Platinum 8481C, 1 cores, AMX"
    assert bench.cpu_tag("processor\t: 0\nflags\t: sse2\n").endswith("no AVX2")
    assert bench.cpu_tag(Path("/proc/cpuinfo").read_text()) == bench.cpu_tag()


def _results(cpu: str | None, value: float) -> dict:
    measured = {"commit": "abc1234", "when": "2026-12-17T00:00:00+00:00"}
    if cpu is not None:
        measured["cpu"] = cpu
    row = {"figure": "BC training", "value": value, "unit": "s", "baseline": 10.0,
           "baseline_label": "floor", "ratio": value / 10.0, "target": "≤ 15 s", "met": False}  # fmt: skip
    return {"commit": "abc1234", "parts": {"bc": {"table": [row], "measured_at": measured}}}


def test_a_previous_figure_from_another_cpu_is_marked(capsys):
    now = _results("AMD EPYC, 2 cores, AVX2", 30.6)
    bench.print_table(now, _results("AMD EPYC, 2 cores, AVX2", 31.0))
    same = capsys.readouterr().out.splitlines()[-1]
    assert same.startswith("| bc (abc1234, AMD EPYC, 2 cores, AVX2) | BC training | 30.6 |")
    assert same.endswith("| 31 |") and "other CPU" not in same
    bench.print_table(now, _results(None, 20.9))
    assert capsys.readouterr().out.splitlines()[-1].endswith("| 20.9 (other CPU: not recorded) |")
    bench.print_table(now, _results("Intel Xeon, 2 cores, AMX", 20.9))
    line = capsys.readouterr().out.splitlines()[-1]
    assert line.endswith("| 20.9 (other CPU: Intel Xeon, 2 cores, AMX) |")


def test_the_stored_results_say_where_each_part_ran():
    """bench-results.json as committed: every part has its commit and time, and the whole run
    the CPU it ran on."""
    stored = json.loads((ROOT / "bench-results.json").read_text())
    assert stored["machine"]["cpu"]
    for name, part in stored["parts"].items():
        assert part["measured_at"]["commit"] and part["measured_at"]["when"], name
