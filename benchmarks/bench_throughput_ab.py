"""Simulations per plan of several search settings, side by side in one process (issue 37).

    python benchmarks/bench_throughput_ab.py                                  # the settings below
    python benchmarks/bench_throughput_ab.py --arm npt: --arm npt:prepare_at=2 --rounds 10

This machine's speed drifts by up to 30% between commands (docs/speed.md), more than most levers
are worth, so `evaluate.py throughput` run once per setting cannot rank them. Here every arm (a
planner and its search settings on top of the lookahead preset) is built and compiled first,
then the arms plan in turn, one plan each per round, ``--rounds`` rounds, from the open table's
start (as `evaluate.py throughput`). Printed per arm: the median simulations per plan, its
ratio to the first arm's median, the per-round ratio's range (each round's arms ran within a few
seconds of each other), and where a plan's time went: the `prepare` calls (NPT-DPW's encoder),
the `expand` calls (step and rollout), and the rest (the Python tree, gathers, transfers).
"""

from __future__ import annotations

import argparse
import collections
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

DEFAULT_ARMS = ["npt:", "npt:prepare_at=2", "npt:rollout_model=distilled",
                "npt:prepare_at=2,rollout_model=distilled", "pft10:"]


def parse_arm(text: str) -> tuple[str, dict]:
    """``planner:key=value,key=value`` -> (planner, settings)."""
    from npdpw.experiment.config import parse_setting

    name, _, rest = text.partition(":")
    return name, dict(parse_setting(s) for s in rest.split(",") if s)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--arm", action="append", metavar="PLANNER:K=V,...",
                   help=f"a planner and its search settings (repeatable; default: {' '.join(DEFAULT_ARMS)})")
    p.add_argument("--rounds", type=int, default=8, help="plans per arm, interleaved (default: 8)")
    p.add_argument("--budget", type=float, default=1.0, help="seconds per plan (default: 1)")
    p.add_argument("--run", default="checkpoints/default", help="training run (default: checkpoints/default)")
    args = p.parse_args(argv)

    import jax
    import numpy as np

    from npdpw import pushing
    from npdpw.analysis.throughput import start_agent
    from sim.cache import enable_compilation_cache

    enable_compilation_cache()
    pushing.use_sync_dispatch()
    models = pushing.load_models(args.run)
    arms = []
    for text in args.arm or DEFAULT_ARMS:
        name, settings = parse_arm(text)
        agent, belief = start_agent(name, models, {"preset": "lookahead", **settings}, budget=args.budget)
        times = collections.defaultdict(float)
        pl = agent.planner
        for label in ("_prepare", "_expand"):
            fn = getattr(pl, label)
            if fn is None:
                continue

            def timed(*a, _fn=fn, _label=label, _times=times, **k):
                t = time.perf_counter()
                out = jax.block_until_ready(_fn(*a, **k))
                _times[_label] += time.perf_counter() - t
                return out

            setattr(pl, label, timed)
        agent.act(jax.random.key(0), belief)  # warm
        arms.append({"text": text, "agent": agent, "belief": belief, "times": times, "sims": [], "split": []})
    for r in range(args.rounds):
        for arm in arms:
            arm["times"].clear()
            t = time.perf_counter()
            d = arm["agent"].act(jax.random.key(r + 1), arm["belief"])
            wall = time.perf_counter() - t
            arm["sims"].append(d.num_simulations)
            prep, exp = arm["times"].get("_prepare", 0.0), arm["times"].get("_expand", 0.0)
            arm["split"].append((prep, exp, wall - prep - exp))
    base = np.asarray(arms[0]["sims"], float)
    print(f"{args.rounds} rounds of {args.budget:g} s plans, batch {arms[0]['agent'].planner.config.batch_size}, "
          f"interleaved; the first arm is the reference\n")
    print("| arm | median sims / plan | x first arm | per-round ratio (min-max) | prepare ms | expand ms | rest ms |")
    print("|---|---|---|---|---|---|---|")
    for arm in arms:
        s = np.asarray(arm["sims"], float)
        ratio = s / base
        split = np.median(np.asarray(arm["split"]), axis=0) * 1e3
        print(f"| {arm['text']} | {statistics.median(arm['sims']):.0f} | {np.median(s) / np.median(base):.2f} | "
              f"{ratio.min():.2f}-{ratio.max():.2f} | {split[0]:.0f} | {split[1]:.0f} | {split[2]:.0f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
