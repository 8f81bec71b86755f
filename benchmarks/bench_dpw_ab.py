"""A/B of the DPW search's own Python: this checkout's `npdpw/search/dpw.py` against another copy.

  git worktree add /tmp/wt_base HEAD~1        # the version to compare against
  .venv/bin/python benchmarks/bench_dpw_ab.py --base /tmp/wt_base/npdpw/search/dpw.py
  .venv/bin/python benchmarks/bench_dpw_ab.py --base OLD.py --batch 1 64 --sims 4000 --pairs 15
  .venv/bin/python benchmarks/bench_dpw_ab.py --base OLD.py --new VARIANT.py   # two other copies

Both versions are loaded into one process (the base one under another module name, with
``importlib``) and plan the same problems in turn (A B A B ...), so the machine's noise falls on
both alike. The model is bench_search.py's numpy stand-in for the trivial model (no jitted call,
reseeded per plan): what is timed is the tree search itself, at a fixed number of simulations,
with the pushing planners' widening settings (k_a 1, alpha_a 0.5, k_o 2, alpha_o 0.25, depth 5,
merged observations, value at the depth limit, c 10).

Prints, per batch size: the median wall and CPU (process) time per plan of each version, then
for each clock the ratio new / base of the two plans of a pair (median, quartiles and range over
the pairs) and the ratio of the two versions' fastest plans; below 1: the new version is faster.
On a shared machine read the CPU clock (the wall clock counts the time other processes hold
the cores); an A/A run (--base and --new two copies of one dpw.py) shows the noise floor: on
the shared 2-core machine here, medians of the per-pair ratios within 3.5 % of 1. Every pair's results are compared: the action, root Q and N, the counts
and the tree's per-node fields must be identical (the same RNG draws), else it stops with an
error.

For differences below that noise, count instructions instead: ``--only base`` / ``--only new``
runs just that version's plans (``--pairs`` of them per batch size, untimed, nothing printed),
for valgrind; its "I refs" of ``--only base --pairs 0`` (the imports alone) subtracted from each,
the two versions' instructions per batch are compared:

  OPENBLAS_NUM_THREADS=1 PYTHONHASHSEED=0 valgrind --tool=cachegrind --cache-sim=no \
      .venv/bin/python benchmarks/bench_dpw_ab.py --base OLD.py --only new --pairs 3 --batch 64
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
from bench_search import TrivialModel, install_numpy_model  # noqa: E402

from npdpw.search import DPWConfig  # noqa: E402
from npdpw.search import dpw as new_dpw  # noqa: E402


def load(path: str, name: str):
    """The dpw module at ``path``, imported as ``npdpw_search_dpw_NAME`` (its own jitted calls)."""
    spec = importlib.util.spec_from_file_location(f"npdpw_search_dpw_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def fingerprint(res) -> tuple:
    """What must agree between the two versions, bit for bit."""
    t = res.tree
    return (res.action.tobytes(), res.action_index, res.root_q.tobytes(), res.root_n.tobytes(),
            res.num_simulations, res.num_belief_nodes, res.num_action_nodes, res.num_expansions,
            res.num_model_calls, tuple(t.b_visits), tuple(t.b_parent), tuple(t.b_depth),
            tuple(t.b_terminal), tuple(t.b_reward), tuple(t.b_value),
            tuple(map(tuple, t.b_actions)), tuple(t.a_visits), tuple(t.a_q), res.stats)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the other dpw.py (e.g. an untouched worktree's)")
    ap.add_argument("--new", help="the dpw.py to time against it (default: this checkout's)")
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--sims", type=int, default=3000, help="simulations per plan")
    ap.add_argument("--pairs", type=int, default=11, help="A/B pairs timed per batch size")
    ap.add_argument("--depth", type=int, default=5)
    ap.add_argument("--only", choices=("base", "new"),
                    help="only plan with this version, untimed (for valgrind; docstring)")
    args = ap.parse_args()
    versions = {"base": load(args.base, "base"),
                "new": load(args.new, "new") if args.new else new_dpw}
    belief = {"x": np.full((1,), 0.7, np.float32)}
    if not args.only:
        print("\n".join(f"{name:4s} {mod.__file__}" for name, mod in versions.items()))
    for batch in args.batch:
        cfg = DPWConfig(num_simulations=args.sims, batch_size=batch, max_depth=args.depth,
                        discount=0.8, exploration=10.0, k_action=1.0, alpha_action=0.5,
                        k_observation=2.0, alpha_observation=0.25, value_at_depth_limit=True,
                        final_action="visits")
        planners = {name: mod.DPWPlanner(TrivialModel(), cfg) for name, mod in versions.items()}
        if args.only:
            for i in range(args.pairs):
                install_numpy_model(planners[args.only], seed=i)
                planners[args.only].plan(None, jax.random.key(i), belief)
            continue
        wall = {name: [] for name in versions}
        cpu = {name: [] for name in versions}
        for i in range(args.pairs + 1):  # pair 0 warms up, untimed
            order = list(versions) if i % 2 == 0 else list(versions)[::-1]
            prints = {}
            for name in order:
                planner = planners[name]
                install_numpy_model(planner, seed=i)
                key = jax.random.key(i)
                c, t = time.process_time(), time.perf_counter()
                res = planner.plan(None, key, belief)
                t, c = time.perf_counter() - t, time.process_time() - c
                prints[name] = fingerprint(res)
                if i:
                    wall[name].append(t)
                    cpu[name].append(c)
            if prints["base"] != prints["new"]:
                raise SystemExit(f"batch {batch}, plan {i}: the two versions' results differ")
        line = " | ".join(f"{name} {1e3 * np.median(wall[name]):6.1f} ms wall, "
                          f"{1e3 * np.median(cpu[name]):6.1f} ms CPU" for name in versions)
        print(f"batch {batch:3d}, {args.sims} sims, results identical; median per plan: {line}")
        for what, x in (("wall", wall), ("CPU", cpu)):
            r = np.asarray(x["new"]) / np.asarray(x["base"])
            q1, q3 = np.percentile(r, [25, 75])
            print(f"  new/base {what:4s}: per pair median {np.median(r):.3f} (quartiles "
                  f"{q1:.3f}-{q3:.3f}, range {r.min():.3f}-{r.max():.3f}, {args.pairs} pairs); "
                  f"ratio of the fastest plans {min(x['new']) / min(x['base']):.3f}")


if __name__ == "__main__":
    main()
