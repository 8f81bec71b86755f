"""The issue-17 figures from sweep folders: targets, ablations and what the search built.

Reads results folders written by `evaluate.py run` or `benchmarks/bench_tuning.py` with the same
seed (trial i of a table is the same block in each), labels each record ``planner@folder name``,
and prints, pooled over tables and per table:

  * per planner: progress, goal and fall rates, goal rate on blocks whose COM is within 15 mm of
    the footprint's edge, pushes, simulations per push, planning time per simulation, and what
    the search built (depth, visited nodes below the root, outcomes per root action);
  * paired differences (A minus B, per trial, 95% interval as in the summaries) for each ``--pairs A:B``.

  python benchmarks/report_lookahead.py docs/tuning17/seed0/alg1 docs/tuning17/seed0/geo_deep \\
      --pairs npt@geo_deep:greedy@geo_deep npt@geo_deep:npt@alg1
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

EDGE_MM = 15.0


def edge_mm(com) -> float:
    return 1000.0 * float(min(0.05 - abs(com[0]), 0.05 - abs(com[1])))


def load(folders: list[str]) -> list[dict]:
    from npdpw.experiment import read_records

    out = []
    for f in folders:
        label = os.path.basename(os.path.normpath(f))
        out += [{**r, "planner": f"{r['planner']}@{label}"} for r in read_records(f) if not r.get("failed")]
    return out


def pooled(records: list[dict]) -> list[dict]:
    """One table "all" whose trial ids stay distinct per table (so pairs stay pairs)."""
    tables = list(dict.fromkeys(r["table"] for r in records))
    return [{**r, "table": "all", "trial": 1000 * tables.index(r["table"]) + int(r["trial"])} for r in records]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="+", help="results folders (one seed)")
    p.add_argument("--pairs", nargs="*", default=[], metavar="A:B", help="paired differences to print, planner@folder")
    p.add_argument("--per-table", action="store_true", help="also print the per-table paired differences")
    p.add_argument("--json", action="store_true", help="print the rows as JSON on the last line")
    p.add_argument("--figure", metavar="PNG", help="draw blocks' trials side by side, one row per block (with --block, --show)")
    p.add_argument("--block", nargs="+", metavar="TABLE:TRIAL", help="the blocks drawn by --figure, one row "
                   "each (default: the trial whose "
                   "COM is nearest an edge among those the first --show planner misses and the last reaches)")
    p.add_argument("--show", nargs="+", default=[], metavar="PLANNER@FOLDER", help="the trials --figure draws")
    args = p.parse_args(argv)

    from npdpw import experiment as ex

    records = load(args.folders)
    seeds = {r["seed"] for r in records}
    if len(seeds) != 1:
        p.error(f"the folders hold several seeds {sorted(seeds)}: pairs would not be the same blocks")
    allr = pooled(records)
    rows = {r["planner"]: r for r in ex.summarize(allr)}
    print(f"seed {seeds.pop()}, {len({r['table'] for r in records})} tables pooled; near edge: COM within "
          f"{EDGE_MM:g} mm of the footprint's edge\n")
    print("| planner | trials | progress % | goal % | fell % | goal % near edge (n) | pushes | sims / push | µs / sim "
          "| depth | visited below root | outcomes / root action |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    out = []
    for name, r in rows.items():
        near = [x for x in allr if x["planner"] == name and edge_mm(x["com"]) < EDGE_MM]
        g_near = 100 * float(np.mean([x["goal"] for x in near])) if near else None
        f = lambda v, s: "-" if v is None else format(v, s)  # noqa: E731
        print(f"| {name} | {r['trials']} | {r['progress_mean']:.1f} | {100 * r['goal_rate']:.0f} | {100 * r['fall_rate']:.0f} "
              f"| {f(g_near, '.0f')} ({len(near)}) | {r['steps_mean']:.1f} | {f(r['sims_per_step'], '.0f')} "
              f"| {f(r['us_per_sim'], '.0f')} | {f(r['tree_depth'], '.2f')} | {f(r['tree_visited'], '.0f')} "
              f"| {f(r['tree_outcomes'], '.1f')} |")
        out.append({**r, "goal_near_edge": g_near, "near_edge_trials": len(near)})
    if args.pairs:
        print("\n| A minus B | table | pairs | progress points [95%] | fell points | goal points |")
        print("|---|---|---|---|---|---|")
        for pair in args.pairs:
            a, _, b = pair.partition(":")
            sets = [("all", allr)] + ([(t, [r for r in records if r["table"] == t])
                                       for t in dict.fromkeys(r["table"] for r in records)] if args.per_table else [])
            for table, rs in sets:
                sub = [r for r in rs if r["planner"] in (a, b)]
                got = [d for d in ex.paired_differences(sub) if {d["planner_a"], d["planner_b"]} == {a, b}]
                if not got:
                    print(f"| {a} - {b} | {table} | 0 | - | - | - |")
                    continue
                d = got[0]
                s = 1.0 if d["planner_a"] == a else -1.0
                lo, hi = sorted((s * d["progress_lo"], s * d["progress_hi"]))
                print(f"| {a} - {b} | {table} | {d['pairs']} | {s * d['progress_diff']:+.1f} [{lo:+.1f}, {hi:+.1f}] "
                      f"| {s * d['fall_diff']:+.1f} | {s * d['goal_diff']:+.1f} |")
                out.append({"a": a, "b": b, "table": table, "pairs": d["pairs"], "diff": s * d["progress_diff"],
                            "lo": lo, "hi": hi})
    if args.figure:
        draw(records, args, p)
    if args.json:
        print(json.dumps(out))
    return 0


def draw(records: list[dict], args, parser) -> None:
    """--figure: the same block under each --show planner (one panel each)."""
    from npdpw.analysis import report
    from sim.tables import get_table

    if len(args.show) < 1:
        parser.error("--figure needs --show PLANNER@FOLDER ...")
    by = {(r["planner"], r["table"], int(r["trial"])): r for r in records}
    keys = []
    for block in args.block or []:
        table, _, trial = block.partition(":")
        if not trial.isdigit():
            parser.error(f"--block wants TABLE:TRIAL, got {block!r}")
        keys.append((table, int(trial)))
    if not keys:
        first, last = args.show[0], args.show[-1]
        cands = [(edge_mm(r["com"]), r["table"], int(r["trial"])) for r in records
                 if r["planner"] == first and not r["goal"] and by.get((last, r["table"], int(r["trial"])), {}).get("goal")]
        if not cands:
            parser.error(f"no block that {first} misses and {last} reaches; give --block")
        keys.append(tuple(min(cands)[1:]))
    paths = {"bend": os.path.join("sim", "tables_json", "bend.json")}
    recs, titles, tables = [], [], []
    for key in keys:
        missing = [s for s in args.show if (s, *key) not in by]
        if missing:
            parser.error(f"no trial {key[0]}:{key[1]} for {missing}")
        table = get_table(paths.get(key[0], key[0]))
        for s in args.show:
            r = by[(s, *key)]
            end = "goal" if r["goal"] else "fell" if r["fell"] else "tipped" if r["tipped"] else "missed"
            turn = np.degrees(np.mean(np.abs(np.diff(np.unwrap(np.asarray(r["poses"])[:, 2]))))) if r["steps"] else 0.0
            recs.append(r)
            tables.append(table)
            titles.append(f"{s}: {end} in {r['steps']} pushes, progress {100 * r['progress']:.0f}%, "
                          f"turn {turn:.0f}°/push")
    report.plot_trajectories(recs, titles, args.figure, tables, ncols=len(args.show))
    for key in keys:
        r = by[(args.show[0], *key)]
        print(f"wrote {args.figure}: {key[0]} trial {key[1]}, COM {edge_mm(r['com']):.1f} mm from the edge")

if __name__ == "__main__":
    sys.exit(main())
