"""What batching the model calls of many searches can buy on this machine, call by call (issue 29).

    python benchmarks/bench_lockstep_calls.py                        # lookahead search, npt and pft30
    python benchmarks/bench_lockstep_calls.py --search alg1 --planners npt pft100

For each planner, from the open table's start belief:
  1. the cost of one expansion call per (belief, action) row at search batches ``--rows``
     (does a bigger call get cheaper per row, or is the machine already compute-bound?);
  2. ``--members`` searches' calls at batches ``--batches`` made three ways: one call each (what a
     search does alone), one ``jax.vmap`` over the members, one ``jax.lax.map`` over them (what
     `npdpw.search.lockstep` does), timed after a warm-up, and whether each member's output equals
     its own call's bit for bit (keys of the planners' "unsafe_rbg" kind).
Prints one line per measurement. The machine should be quiet.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _best(f, n: int) -> float:
    f()
    best = float("inf")
    for _ in range(n):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--planners", nargs="+", default=["npt", "pft30"])
    p.add_argument("--search", default="lookahead", help="search preset (default: lookahead)")
    p.add_argument("--rows", type=int, nargs="+", default=[64, 256, 1024, 4096])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 4, 16, 64])
    p.add_argument("--members", type=int, default=16)
    args = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from npdpw import pushing
    from npdpw.search.dpw import belief_leaves
    from npdpw.analysis.throughput import start_agent
    from sim.cache import enable_compilation_cache

    enable_compilation_cache()
    pushing.use_sync_dispatch()
    models = pushing.load_models("checkpoints/default")
    n = args.members
    for name in args.planners:
        agent, belief = start_agent(name, models, args.search)
        pl = agent.planner
        leaves, treedef = belief_leaves(belief)
        prepare = pl.model_functions()["prepare"]
        if prepare is not None:  # the root as the search expands it: encoded
            leaves = [np.asarray(x) for x in jax.jit(prepare, static_argnames="treedef")(agent.params, leaves, treedef=treedef)]
        impl = functools.partial(pl.model_functions()["expand"], treedef=treedef)
        one = jax.jit(impl)
        key = pushing.planner_key(jax.random.key(1))
        for b in args.rows:
            rows = np.zeros(b, np.int64)
            acts = np.random.default_rng(b).uniform(0, 2 * np.pi, (b, 1)).astype(np.float32)
            a = (agent.params, key, 0, [x[rows] for x in leaves], acts, np.full(b, 2, np.int32))
            dt = _best(lambda: [np.asarray(x) for x in one(*a)], max(3, 2000 // b))
            print(f"{name} {args.search}: one call at batch {b}: {dt * 1e3:.2f} ms, {dt / b * 1e6:.1f} us per row", flush=True)
        vm = jax.jit(jax.vmap(impl, in_axes=(None, 0, 0, 0, 0, 0)))
        mp = jax.jit(lambda p, k, c, l, a, d: jax.lax.map(lambda xs: impl(p, *xs), (k, c, l, a, d)))
        for b in args.batches:
            keys = [pushing.planner_key(jax.random.key(10 + i)) for i in range(n)]
            acts = np.random.default_rng(b).uniform(0, 2 * np.pi, (n, b, 1)).astype(np.float32)
            rows = np.zeros(b, np.int64)
            lv = [np.stack([x[rows]] * n) for x in leaves]
            mine = [[x[i] for x in lv] for i in range(n)]
            depths = np.full((n, b), 2, np.int32)
            ctr = np.arange(n, dtype=np.int32)
            stacked = jnp.stack(keys)
            singles = [[np.asarray(x) for x in one(agent.params, keys[i], int(ctr[i]), mine[i], acts[i], depths[i])]
                       for i in range(n)]
            t_one = _best(lambda: [[np.asarray(x) for x in one(agent.params, keys[i], int(ctr[i]), mine[i], acts[i], depths[i])]
                                   for i in range(n)], 5)
            res = {}
            for label, f in (("vmap", vm), ("lax.map", mp)):
                out = [np.asarray(x) for x in f(agent.params, stacked, ctr, lv, acts, depths)]
                exact = all(np.array_equal(s[j], out[j][i]) for i, s in enumerate(singles) for j in range(len(out)))
                t = _best(lambda f=f: [np.asarray(x) for x in f(agent.params, stacked, ctr, lv, acts, depths)], 5)
                res[label] = (t, exact)
            print(f"{name} {args.search}: {n} members at batch {b}: one call each {t_one * 1e3:.2f} ms; "
                  + "; ".join(f"{k} {t * 1e3:.2f} ms ({t_one / t:.2f}x, {'exact' if e else 'NOT exact'})"
                              for k, (t, e) in res.items()), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
