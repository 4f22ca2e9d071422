"""The screening and refinement tables of docs/research-notes.md, from a fresh ``reproduce``'s
results.json (they were the README's before it moved them to docs/).

``python scripts/readme_tables.py OUT/results.json`` prints the Markdown that
docs/research-notes.md's sections "Screening: validation on the published evaluation study" and
"Refinement on the published data" quote, so their figures are regenerated instead of retyped.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

POLICIES = ("natural_bc", "guided_bc")


def _p(p: float) -> str:
    return "p < .001" if p < 0.001 else f"p = {p:.3f}"


def _test(t: dict[str, Any] | None) -> str:
    if not t or t.get("t") is None:
        return "n/a"
    return f"t = {t['t']:.2f}, {_p(t['p'])}"


def _g(v: float | None, digits: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{digits}g}"


def screening_table(scr: dict[str, Any]) -> str:
    rows = [
        "| RBF | r (n) | MAE / between-SD | predicted mean BC (natural; guided) | recorded mean BC "
        "(natural; guided) | predicted WoZ − BC (natural; guided) | recorded WoZ − BC "
        "(natural; guided) | same conclusion |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for rid, v in scr["rbf"].items():
        unit = v["unit"].split(" ")[0]
        bp = v.get("by_policy", {})
        pred = "; ".join(_g(bp.get(k, {}).get("predicted_mean")) for k in POLICIES)
        rec = "; ".join(_g(bp.get(k, {}).get("recorded_mean")) for k in POLICIES)
        pt = "; ".join(_test(v["predicted_test"].get(k)) for k in POLICIES)
        rt = "; ".join(_test(v["recorded_test"].get(k)) for k in POLICIES)
        each = ", ".join(
            f"{k.split('_')[0]} {'yes' if bp.get(k, {}).get('same_conclusion') else 'no'}"
            for k in POLICIES
        )
        same = "yes" if v["same_conclusion"] else f"no ({each})"
        r = "n/a" if v["correlation"] is None else f"{v['correlation']:.2f}"
        rows.append(
            f"| {rid} ({unit}) | {r} ({v['n']}) | {_g(v['mae'])} / {_g(v['between_sd'])} | "
            f"{pred} | {rec} | {pt} | {rt} | {same} |"
        )
    fl = scr["floor_joint_rmse"]
    floor = ", ".join(
        f"{k.split('_')[0]} {fl[k]['rmse_mean']:.3f} ± {fl[k]['rmse_sd']:.3f} rad "
        f"({fl[k]['n_runs']} runs)"
        for k in POLICIES
        if k in fl
    )
    rows.append("")
    rows.append(
        f"Floor (each recorded BC run's own human stream through the retrained model of its "
        f"dataset, joint RMSE to the recorded robot): {floor}; all "
        f"{fl['all']['rmse_mean']:.3f} rad. The validation took {scr['seconds']:.1f} s."
    )
    cal = scr.get("calibrated")
    if cal:
        tr = cal["tracking"]
        rows += ["", calibrated_table(scr, cal)]
        full, fit = tr["rmse_full_speed"], tr["rmse_fitted"]
        rows.append("")
        rows.append(
            f"Tracking speed fitted on the joints of the calibration half "
            f"({len(tr['calibration_participants'])} participants' recorded BC runs): "
            f"{tr['tracking_speed']:g} × the joint speed limits. Joint RMSE at full speed → "
            f"fitted: calibration half {full['calibration']:.3f} → {fit['calibration']:.3f} "
            f"rad, held-out half {full['held_out']:.3f} → {fit['held_out']:.3f} rad."
        )
    return "\n".join(rows)


def calibrated_table(scr: dict[str, Any], cal: dict[str, Any]) -> str:
    rows = [
        "| RBF | full speed: MAE, same conclusion | fitted tracking: r (n), MAE | predicted mean "
        "BC (natural; guided) | predicted WoZ − BC (natural; guided) | same conclusion |",
        "|---|---|---|---|---|---|",
    ]
    for rid, v in cal["rbf"].items():
        u = scr["rbf"][rid]
        bp = v.get("by_policy", {})
        pred = "; ".join(_g(bp.get(k, {}).get("predicted_mean")) for k in POLICIES)
        pt = "; ".join(_test(v["predicted_test"].get(k)) for k in POLICIES)
        r = "n/a" if v["correlation"] is None else f"{v['correlation']:.2f}"
        rows.append(
            f"| {rid} | {_g(u['mae'])}, {'yes' if u['same_conclusion'] else 'no'} | {r} "
            f"({v['n']}), {_g(v['mae'])} | {pred} | {pt} | "
            f"{'yes' if v['same_conclusion'] else 'no'} |"
        )
    return "\n".join(rows)


def refinement_table(ref: dict[str, Any]) -> str:
    rows = [
        "| method | parameters | RBF-2 gap before → after, all (held-out) | other gaps after "
        "(all) | e_imit before → after | seconds | issue target met |",
        "|---|---|---|---|---|---|---|",
    ]
    for method, v in ref.items():
        units = v["units"]
        b, a = v["rbf_gap_before"], v["rbf_gap_after"]
        hb, ha = v["rbf_gap_before_held_out"], v["rbf_gap_after_held_out"]
        params = ", ".join(f"{k} = {_g(x, 4)}" for k, x in v["parameters"].items())
        others = ", ".join(
            f"{k} {_g(b[k])} → {_g(a[k])} {units[k].split(' ')[0]}" for k in a if k != "RBF-2"
        )
        t = v["target"]
        met = "yes" if t.get("gap_halved") and t.get("e_imit_within_5_percent") else "no"
        rows.append(
            f"| {method} | {params} | {_g(b['RBF-2'])} → {_g(a['RBF-2'])} m/s "
            f"({_g(hb['RBF-2'])} → {_g(ha['RBF-2'])}) | {others} | "
            f"{v['e_imit_before']:.3f} → {v['e_imit_after']:.3f} rad "
            f"({100 * v['e_imit_change']:+.0f} %) | {v['train_seconds']:.1f} | {met} "
            f"(halved: {'yes' if t.get('gap_halved') else 'no'}; e_imit within 5 %: "
            f"{'yes' if t.get('e_imit_within_5_percent') else 'no'}) |"
        )
    for method, v in ref.items():
        test = (v.get("calibration") or {}).get("gap_test")
        if test:
            rows.append("")
            said = test["text"] in v["summary"]
            rows.append(
                f"{method}: {v['summary']}"
                + ("." if said else f" (calibration half: {test['text']}).")
            )
    first = next(iter(ref.values()))
    target = ", ".join(f"{k} {x:.3g}" for k, x in first["target"]["values"].items())
    rows.append("")
    rows.append(f"Target value (Wizard-of-Oz robot, calibration half): {target} m/s.")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("results", type=Path)
    args = ap.parse_args(argv)
    try:
        r = json.loads(args.results.read_text())
    except (OSError, ValueError) as e:
        print(f"cannot read {args.results}: {e}", file=sys.stderr)
        return 2
    if "screening" in r:
        print("### screening validation\n")
        print(screening_table(r["screening"]))
    if r.get("refinement"):
        print("\n### refinement\n")
        print(refinement_table(r["refinement"]))
    if r.get("refinement_calibrated_tracking"):
        print("\n### refinement, arm tracking at the fitted speed\n")
        print(refinement_table(r["refinement_calibrated_tracking"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
