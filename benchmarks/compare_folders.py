"""Paired differences between two results folders of the same blocks: folder A minus folder B.

For each planner in both folders (or ``--planners``), per block (table, trial), A minus B in
progress, fall and goal points, averaged over the budgets both share that are at least
``--min-budget`` (the claim's "1-10 s"; ``--budgets`` picks them instead), with the summaries'
95% interval (`npdpw.experiment.summary.mean_interval`: bootstrap-t and Student's t, the wider)
over the blocks; also the mean progress in each folder, the median simulations per push and how
many trials pushed exactly the same angles. ``--within`` compares two planners inside folder A
instead (A's planner minus B's planner, e.g. npt:oracle); with folder B given too, folder A's P
minus folder B's Q (a planner run in another folder on the same blocks). ``--gap P:Q`` compares a gap between
folders: per block, A's P minus Q, minus B's P minus Q (e.g. whether knowing the COM, oracle
minus centred, pays more under one action than another). ``--by-com`` splits the blocks by
how far the hidden COM lies from the object's reference point (a shape's area centroid, a box's
centre; the records' ``com``), one row per range, e.g. ``--by-com 0.015 0.025`` [m]. ``--pool``
adds the blocks of more folders (of other seeds) to every row: folder pairs A2 B2 ... when B is
given, single folders with ``--within`` alone; each pair must hold one seed's blocks.

The folders must hold the same seed's blocks (trial i of a table is the same block in each):
they are refused otherwise.

  python benchmarks/compare_folders.py docs/paper_equiv_cal_seed0 docs/paper_equiv_com_seed0 --planners npt greedy
  python benchmarks/compare_folders.py docs/paper_1s_cal_seed0 docs/paper_1s_fair_seed0
  python benchmarks/compare_folders.py docs/paper_equiv_cal_seed0 --within npt:oracle npt:greedy
  python benchmarks/compare_folders.py docs/offset_seed0 docs/angle_centred_seed0 --gap oracle:centred
  python benchmarks/compare_folders.py docs/shapes36_seed0 --within npt:oracle centred:oracle --by-com 0.015 0.025
  python benchmarks/compare_folders.py docs/shapes36_4k_seed0 docs/shapes36_seed0 --pool docs/shapes36_4k_seed1 docs/shapes36_tune_rm_seed1 --planners npt
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from npdpw.experiment.folder import read_config, read_records  # noqa: E402
from npdpw.experiment.summary import mean_interval  # noqa: E402

METRICS = ("progress", "fell", "goal")


def index(folder: str) -> dict[tuple, dict]:
    return {(r["table"], r["planner"], float(r["budget"]), int(r["trial"])): r
            for r in read_records(folder) if not r.get("failed")}


def per_block(ra: dict, rb: dict, pa: str, pb: str, budgets: list[float]) -> dict[tuple, np.ndarray]:
    """{(table, trial): [3] A - B in points, averaged over ``budgets``} for the blocks in both."""
    blocks = sorted({(t, i) for (t, p, b, i) in ra if p == pa} & {(t, i) for (t, p, b, i) in rb if p == pb})
    out = {}
    for t, i in blocks:
        d = [[100.0 * (float(ra[(t, pa, b, i)][m]) - float(rb[(t, pb, b, i)][m])) for m in METRICS]
             for b in budgets if (t, pa, b, i) in ra and (t, pb, b, i) in rb]
        if d:
            out[(t, i)] = np.mean(d, axis=0)
    return out


def paired(ra: dict, rb: dict, pa: str, pb: str, budgets: list[float], keep=None) -> np.ndarray:
    """[blocks, 3] per-block A - B in points, averaged over ``budgets`` (blocks in both only; of
    those, the (table, trial) blocks ``keep`` says True to, when given)."""
    d = [v for k, v in per_block(ra, rb, pa, pb, budgets).items() if keep is None or keep(k)]
    return np.asarray(d, np.float64).reshape(-1, len(METRICS))


def com_offsets(records: dict) -> dict[tuple, float]:
    """{(table, trial): |COM| [m]} from the records' hidden COM (in the object frame, whose origin
    is the reference point a centre push runs through)."""
    return {(t, i): float(np.hypot(*r["com"])) for (t, p, b, i), r in records.items() if r.get("com") is not None}


def com_ranges(edges: list[float]) -> list[tuple[str, float, float]]:
    """[(label, lo, hi)] of the COM-offset rows: below the first edge, between edges, above the last."""
    bounds = [0.0, *sorted(edges), float("inf")]
    mm = lambda x: f"{1000 * x:g}"
    return [(f"COM {mm(lo)}-{mm(hi)} mm" if np.isfinite(hi) else f"COM >= {mm(lo)} mm", lo, hi)
            for lo, hi in zip(bounds[:-1], bounds[1:])]


def gap_difference(ra: dict, rb: dict, p: str, q: str, budgets: list[float]) -> np.ndarray:
    """[blocks, 3] per block: folder A's P - Q minus folder B's P - Q (blocks in both gaps only)."""
    ga, gb = per_block(ra, ra, p, q, budgets), per_block(rb, rb, p, q, budgets)
    return np.asarray([ga[k] - gb[k] for k in sorted(set(ga) & set(gb))], np.float64).reshape(-1, len(METRICS))


def fmt(d: np.ndarray, k: int) -> str:
    lo, hi, _ = mean_interval(d)
    return f"{d[:, k].mean():+.1f} [{lo[k]:+.1f}, {hi[k]:+.1f}]"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", help="results folder A")
    p.add_argument("b", nargs="?", help="results folder B (omit with --within)")
    p.add_argument("--planners", nargs="+", help="planners to compare (default: those in both folders)")
    p.add_argument("--within", nargs="+", metavar="P:Q",
                   help="compare planner P minus planner Q inside folder A (with folder B: A's P minus B's Q)")
    p.add_argument("--gap", nargs="+", metavar="P:Q", help="with folder B: A's P minus Q, minus B's P minus Q, per block")
    p.add_argument("--min-budget", type=float, default=1.0, help="average over budgets >= this (default 1)")
    p.add_argument("--budgets", type=float, nargs="+", help="average over exactly these budgets instead")
    p.add_argument("--by-com", type=float, nargs="+", metavar="EDGE",
                   help="also a row per range of the hidden COM's distance from the reference point, split at these [m]")
    p.add_argument("--pool", nargs="+", metavar="FOLDER",
                   help="more folders whose blocks join every row: pairs A2 B2 ... with folder B, single folders without")
    p.add_argument("--pushes", action="store_true",
                   help="also a table of the pushes to the goal (blocks both reached it on) and of Eq. 1's "
                        "discounted return (every block): where both planners reach every goal, progress and goal "
                        "points are level and these tell which got there sooner")
    p.add_argument("--discount", type=float, default=0.8, help="the return's discount (default 0.8, the paper's)")
    p.add_argument("--json", action="store_true", help="also print the rows as JSON")
    args = p.parse_args(argv)
    if args.b is None and args.within is None:
        p.error("give folder B, or --within P:Q pairs")
    if args.gap and args.b is None:
        p.error("--gap compares two folders: give folder B")
    if args.by_com and (args.gap or any(e <= 0 for e in args.by_com)):
        p.error("--by-com takes positive edges [m], and does not go with --gap")
    for x in (args.within or []) + (args.gap or []):
        if x.count(":") != 1 or not all(x.split(":")):
            p.error(f"expected P:Q (two planners), got {x!r}")
    if args.pool and (args.gap or (args.b is not None and len(args.pool) % 2)):
        p.error("--pool takes folder pairs A2 B2 ... when folder B is given, and does not go with --gap")
    b_folder = args.a if args.b is None else args.b
    folder_pairs = [(args.a, b_folder)]
    pool = args.pool or []
    folder_pairs += list(zip(pool[::2], pool[1::2])) if args.b is not None else [(f, f) for f in pool]
    for fa, fb in folder_pairs:
        if fa != fb and read_config(fa)["experiment"]["seed"] != read_config(fb)["experiment"]["seed"]:
            p.error(f"{fa} and {fb} hold different seeds' blocks: they are not paired")
    sets = [(index(fa), index(fb)) for fa, fb in folder_pairs]
    ra, rb = sets[0]
    shared = sorted({k[2] for k in ra} & {k[2] for k in rb})
    budgets = args.budgets or [b for b in shared if b >= args.min_budget] or shared
    if args.gap:
        print(f"A = {args.a}, B = {b_folder}; budgets {', '.join(f'{b:g}' for b in budgets)}")
        print("| gap P - Q | blocks | A's gap minus B's: progress points | fell points | goal points |")
        print("|---|---|---|---|---|")
        out = []
        for x in args.gap:
            pp, qq = x.split(":")
            d = gap_difference(ra, rb, pp, qq, budgets)
            if len(d) < 2:
                print(f"| {pp} - {qq} | {len(d)} | (fewer than 2 paired blocks) | | |")
                continue
            print(f"| {pp} - {qq} | {len(d)} | {fmt(d, 0)} | {fmt(d, 1)} | {fmt(d, 2)} |")
            out.append({"p": pp, "q": qq, "blocks": len(d), "mean": d.mean(0).tolist()})
        if args.json:
            print(json.dumps(out))
        return 0
    if args.within:
        pairs = [tuple(x.split(":", 1)) for x in args.within]
    else:
        names = args.planners or sorted({k[1] for k in ra} & {k[1] for k in rb})
        pairs = [(n, n) for n in names]
    out = []
    print(f"A = {args.a}" + (f", B = {b_folder}" if args.b else "") + f"; budgets {', '.join(f'{b:g}' for b in budgets)}"
          + "".join(f"; pooled with {fa}" + (f" - {fb}" if fa != fb else "") for fa, fb in folder_pairs[1:]))
    print("| A - B | blocks | progress points | fell points | goal points | progress A / B % | median sims / push A / B | same angles |")
    print("|---|---|---|---|---|---|---|---|")
    offsets = [com_offsets(x) if args.by_com else {} for x, _ in sets]

    def pooled(pa, pb, lo=None, hi=None):  # [blocks, 3] over every folder pair, COM offsets in [lo, hi) if given
        return np.concatenate([paired(x, y, pa, pb, budgets, keep=None if lo is None else
                                      (lambda k, o=o: k in o and lo <= o[k] < hi))
                               for (x, y), o in zip(sets, offsets)])

    for pa, pb in pairs:
        d = pooled(pa, pb)
        if len(d) < 2:
            print(f"| {pa} - {pb} | {len(d)} | (fewer than 2 paired blocks) | | | | | |")
            continue
        for label, lo, hi in (com_ranges(args.by_com) if args.by_com else []):
            dc = pooled(pa, pb, lo, hi)
            cells = f"{fmt(dc, 0)} | {fmt(dc, 1)} | {fmt(dc, 2)}" if len(dc) >= 2 else "(fewer than 2) | |"
            print(f"| {pa} - {pb}, {label} | {len(dc)} | {cells} | | | |")
        # per folder pair: (records, the keys of planner P's trials at the budgets), side A and side B
        side_a = [(x, [k for k in x if k[1] == pa and k[2] in budgets]) for x, _ in sets]
        side_b = [(y, [k for k in y if k[1] == pb and k[2] in budgets]) for _, y in sets]
        prog = lambda side: 100.0 * np.mean([r[k]["progress"] for r, ks in side for k in ks])
        sims = lambda side: np.median([np.median(r[k]["simulations"]) for r, ks in side for k in ks
                                       if r[k]["simulations"]] or [0])
        same = sum(1 for (x, ks), (y, _) in zip(side_a, side_b) for k in ks
                   if (k[0], pb, k[2], k[3]) in y and x[k]["actions"] == y[(k[0], pb, k[2], k[3])]["actions"])
        label = f"{pa} - {pb}" if args.within or pa != pb else pa
        print(f"| {label} | {len(d)} | {fmt(d, 0)} | {fmt(d, 1)} | {fmt(d, 2)} | {prog(side_a):.1f} / {prog(side_b):.1f} "
              f"| {sims(side_a):.0f} / {sims(side_b):.0f} | {same} of {sum(len(ks) for _, ks in side_a)} |")
        out.append({"a": pa, "b": pb, "blocks": len(d), "mean": d.mean(0).tolist()})
    if args.pushes:
        print_pushes(sets, pairs, budgets, args.discount)
    if args.json:
        print(json.dumps(out))
    return 0


def discounted_return(record: dict, discount: float) -> float:
    """Eq. 1's return of a trial: sum_k discount^k r_k over its pushes' rewards."""
    return float(sum(r * discount ** k for k, r in enumerate(record["rewards"])))


def print_pushes(sets, pairs, budgets, discount: float) -> None:
    """`--pushes`: per pair, A - B in pushes to the goal over the blocks both reached it on, and in
    the discounted return over every block, each with its 95% interval (`mean_interval`)."""
    print()
    print(f"| A - B | blocks both at the goal | pushes to the goal | blocks | return (discount {discount:g}) |")
    print("|---|---|---|---|---|")
    for pa, pb in pairs:
        pushes, returns = [], []
        for ra, rb in sets:
            for (t, p, b, i), r in ra.items():
                o = rb.get((t, pb, b, i))
                if p != pa or b not in budgets or o is None:
                    continue
                returns.append([discounted_return(r, discount) - discounted_return(o, discount)])
                if r["goal"] and o["goal"]:
                    pushes.append([float(r["steps"]) - float(o["steps"])])
        cells = []
        for d, k in ((np.asarray(pushes).reshape(-1, 1), "{:+.2f} [{:+.2f}, {:+.2f}]"),
                     (np.asarray(returns).reshape(-1, 1), "{:+.0f} [{:+.0f}, {:+.0f}]")):
            lo, hi, _ = mean_interval(d) if len(d) >= 2 else ([None], [None], None)
            cells += [str(len(d)), k.format(d[:, 0].mean(), lo[0], hi[0]) if lo[0] is not None else "(fewer than 2)"]
        print(f"| {pa} - {pb} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    sys.exit(main())
