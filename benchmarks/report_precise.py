"""Why trials on pose goals end where they do (issue 45): per folder, table and planner, the goal
rate, falls, and the misses split by what was missed at the end (the position, the yaw or both),
with the median final errors, pushes to the goal and the search's tree.

    python benchmarks/report_precise.py docs/precise_seed0 [more folders] [--planners oracle npt]

A miss is a trial that ran out of pushes (or tipped) without reaching the goal: "position" where
the final yaw was within the table's tolerance and the position not, "yaw" the other way round,
"both" where neither. Reads only the records and the tables (no simulation).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def classify(record: dict, table) -> str:
    """'goal', 'fell', 'tipped', or the miss: 'position', 'yaw' or 'both' (module docstring)."""
    from npdpw.experiment.summary import trial_errors

    if record["goal"]:
        return "goal"
    if record["fell"]:
        return "fell"
    err_mm, yaw_deg, _ = trial_errors(record, table)
    pos_ok = err_mm is not None and err_mm <= 1000 * table.goal_radius
    yaw_ok = table.goal_yaw is None or (yaw_deg is not None and np.radians(yaw_deg) <= table.yaw_tolerance)
    kind = "position" if yaw_ok and not pos_ok else "yaw" if pos_ok and not yaw_ok else "both"
    return f"tipped ({kind})" if record.get("tipped") else kind


def rows(folder: str, planners: list[str] | None = None) -> list[dict]:
    from npdpw import experiment as ex
    from npdpw.analysis.report import folder_tables
    from npdpw.experiment.summary import trial_errors

    tables = folder_tables(folder)
    records = [r for r in ex.read_records(folder) if not r.get("failed")]
    out = []
    keys = sorted({(r["table"], r["planner"], float(r["budget"])) for r in records})
    for table_name, planner, budget in keys:
        if planners and planner not in planners:
            continue
        mine = [r for r in records if (r["table"], r["planner"], float(r["budget"])) == (table_name, planner, budget)]
        table = tables[table_name]
        kinds = [classify(r, table) for r in mine]
        errs = [trial_errors(r, table) for r in mine]
        pushes = [e[2] for e in errs if e[2] is not None]
        depth = [t["depth"] for r in mine for t in r.get("tree", [])]
        out.append({
            "folder": os.path.basename(os.path.normpath(folder)), "table": table_name, "planner": planner,
            "budget": budget, "n": len(mine), "goal": kinds.count("goal"), "fell": kinds.count("fell"),
            "miss position": kinds.count("position"), "miss yaw": kinds.count("yaw"), "miss both": kinds.count("both"),
            "tipped": sum(k.startswith("tipped") for k in kinds),
            "median mm": float(np.median([e[0] for e in errs])),
            "median deg": None if table.goal_yaw is None else float(np.median([e[1] for e in errs])),
            "median pushes to goal": float(np.median(pushes)) if pushes else None,
            "median length mm": (float(np.median([1000 * v for r in mine for v in r["lengths"]]))
                                 if all("lengths" in r for r in mine) else None),
            "tree depth": float(np.mean(depth)) if depth else None,
        })
    return out


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:g}" if v == int(v) else f"{v:.1f}"
    return str(v)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", help="experiment folders (results.jsonl + config.json)")
    ap.add_argument("--planners", nargs="+", default=None, help="only these planners (default: all)")
    args = ap.parse_args(argv)
    table = [r for f in args.folders for r in rows(f, args.planners)]
    if not table:
        print("no finished trials", file=sys.stderr)
        return 1
    cols = list(table[0])
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in table:
        print("| " + " | ".join(_cell(r[c]) for c in cols) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
