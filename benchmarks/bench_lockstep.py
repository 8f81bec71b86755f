"""Sweep wall time per trial: lockstep (`evaluate.py run --lockstep N`) against the pool, side by
side in one run, and the records compared bit for bit (but for their clocks).

    python benchmarks/bench_lockstep.py --preset quick --workers 2 --lockstep 8
    python benchmarks/bench_lockstep.py --preset lookahead --trials 4 --repeats 2

Each mode runs the same sweep into its own temporary folder; the modes alternate ``--repeats``
times after one untimed warm-up of each (compilation, JAX's persistent cache), so drift in the
machine's load falls on both. Prints seconds per trial of each run, the ratio pool / lockstep
per repeat, and whether every record matched. Needs a quiet machine: it measures wall time.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

CLOCKS = ("plan_time", "wall_time", "reset_s", "trial_s")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="quick", help="experiment preset (default: quick, the README's main job)")
    p.add_argument("--workers", type=int, default=2, help="worker processes of both modes (default: 2)")
    p.add_argument("--lockstep", type=int, nargs="+", default=[8], help="lockstep widths to compare (default: 8)")
    p.add_argument("--trials", type=int, help="trials per cell (default: the preset's)")
    p.add_argument("--repeats", type=int, default=2, help="timed runs of each mode (default: 2)")
    p.add_argument("--budget-unit", help="override the preset's budget unit (simulations or paper)")
    p.add_argument("--budgets", type=float, nargs="+", help="override the preset's budgets")
    args = p.parse_args(argv)

    from npdpw import experiment as ex
    from sim.cache import enable_compilation_cache

    enable_compilation_cache()
    cfg = ex.preset(args.preset, trials=args.trials, budget_unit=args.budget_unit,
                    budgets=tuple(args.budgets) if args.budgets else None)
    try:
        for m in args.lockstep:
            ex.check_lockstep(cfg, m)
    except ValueError as e:  # a time budget, a negative width
        raise SystemExit(f"bench_lockstep: {e}") from None
    n = len(cfg.specs())
    modes = [0] + list(args.lockstep)
    name = {m: "pool" if m == 0 else f"lockstep {m}" for m in modes}
    print(f"{args.preset}: {n} trials, {args.workers} workers, modes {', '.join(name[m] for m in modes)}", flush=True)
    times: dict[int, list[float]] = {m: [] for m in modes}
    records: dict[int, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.repeats + 1):
            for m in modes:
                out = os.path.join(tmp, f"{m}_{rep}")
                t0 = time.perf_counter()
                res = ex.run_sweep(cfg, out, workers=args.workers, progress=False, lockstep=m)
                dt = time.perf_counter() - t0
                tag = "warm-up" if rep == 0 else f"run {rep}"
                print(f"  {tag:8s} {name[m]:12s} {dt:7.1f} s  {dt / n:6.3f} s/trial  failed {res.failed}", flush=True)
                if rep:
                    times[m].append(dt)
                records[m] = {ex.record_key(r): {k: v for k, v in r.items() if k not in CLOCKS} for r in res.records}
    same = {m: records[m] == records[0] for m in modes[1:]}
    print("\nseconds per trial (timed runs):")
    for m in modes:
        print(f"  {name[m]:12s} " + "  ".join(f"{t / n:.3f}" for t in times[m]))
    for m in modes[1:]:
        ratios = [a / b for a, b in zip(times[0], times[m])]
        print(f"  pool / {name[m]}: " + ", ".join(f"{r:.2f}x" for r in ratios)
              + f"; records equal to the pool's but for the clocks: {same[m]}")
    return 0 if all(same.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
