"""The paper's Table I: simulations per planning call at fixed time budgets (`evaluate.py throughput`).

For each planner (NPT-DPW and PFT-DPW with 10 / 30 / 100 particles by default) and each search
batch size (1, the plain sequential algorithm, and the default batch), plan ``plans`` times from the
table's start pose with a fresh key each time and report the mean number of simulations per plan at
each budget, the share of the time spent inside model calls, and the batched / batch-1 ratio.
The beliefs are those of the first push of an episode (empty history; all particles active: the
most expensive particle belief). Compilation happens before the clock starts.

  python evaluate.py throughput --json                       # the full table (about 25 min)
  python evaluate.py throughput --budgets 1 --plans 3        # a quick look
  python evaluate.py throughput --profile --planners npt     # cProfile of one 1 s plan per batch
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import pstats
import time
from typing import Any

import jax
import numpy as np

from npdpw.experiment.config import parse_setting

# Paper Table I: simulations at 1 / 5 / 10 s (PyBullet-era planner, their machine).
PAPER = {
    "npt": {1.0: 325.3, 5.0: 2291.0, 10.0: 4807.0},
    "pft10": {1.0: 157.6, 5.0: 806.6, 10.0: 1910.0},
    "pft30": {1.0: 62.8, 5.0: 646.0, 10.0: 1410.0},
    "pft100": {1.0: 30.2, 5.0: 322.2, 10.0: 977.1},
}
DEFAULT_PLANNERS = ("npt", "pft10", "pft30", "pft100")


def measure(make, budgets, plans: int, seed: int = 0, progress=None) -> list[dict[str, Any]]:
    """Rows {budget, sims_mean, sims_std, model_share, tree_us_per_sim, plans, tree} for one planner
    (``tree``: what the searches built, means per plan of `tree_summary`).

    ``make(budget) -> (agent, belief)`` builds the agent for a budget (compiled, warmed up).
    """
    rows, cost = [], None
    for budget in budgets:
        agent, belief = make(budget)
        if cost is None:  # the same model calls at every budget: counted once
            cost = model_cost(agent, belief, agent.planner.config.batch_size, _MATMUL_RATES)
        sims, model, elapsed, trees = [], [], [], []
        for i in range(plans):
            res = agent.act(jax.random.key(seed * 100_003 + i), belief).plan
            trees.append(tree_summary(res.stats))
            sims.append(res.num_simulations)
            model.append(res.model_time)
            elapsed.append(res.elapsed)
            if progress is not None:
                progress.update(1)
        sims_a, el = np.asarray(sims, float), np.asarray(elapsed)
        tree = (el - np.asarray(model)) / np.maximum(sims_a, 1)
        per_sim = np.mean([t["prepared"] for t in trees]) / max(float(sims_a.mean()), 1.0)  # encoder calls
        flops_sim = cost["flops_per_expansion"] + per_sim * cost["flops_per_prepare"]
        floor_s = cost["matmul_s_per_expansion"] + per_sim * cost["matmul_s_per_prepare"]
        rate = float(sims_a.sum() / el.sum())  # simulations per second of planning
        rows.append({
            "budget": float(budget), "sims_mean": float(sims_a.mean()), "sims_std": float(sims_a.std()),
            "elapsed_mean": float(el.mean()), "model_share": float(np.sum(model) / np.sum(el)),
            "tree_us_per_sim": float(1e6 * tree.mean()), "plans": plans,
            "tree": {k: float(np.mean([t[k] for t in trees])) for k in trees[0]},
            # FLOPs per simulation counted from the jaxprs, the rate they ran at, and the matmul
            # ceiling: simulations per second if the matmuls ran at this machine's measured rate
            # for their shapes and everything else were free
            "mflops_per_sim": flops_sim / 1e6, "gflops_per_s": rate * flops_sim / 1e9,
            "ceiling_sims_per_s": 1.0 / max(floor_s, 1e-12), "share_of_ceiling": rate * floor_s,
        })
    return rows


_MATMUL_RATES: dict = {}  # this process's measured matmul rate per (M, K, N), shared by every cell


def start_object(models, table: str, seed: int = 0) -> np.ndarray:
    """What the plans are made for: the COM at the centre [2] for a single block; for an object
    family or the shape family (a run of `checkpoints/box_family`, `checkpoints/shapes*`), the
    object row of trial 0 on ``table`` drawn from the run's family with ``seed`` (as
    `npdpw.experiment.trial.trial_object` draws a trial's)."""
    if models.sim.family is None and models.sim.shapes is None:
        return np.zeros(2, np.float32)
    from npdpw.experiment.trial import trial_object

    return np.asarray(trial_object(seed, table, 0, models.sim), np.float32)


def start_agent(name: str, models, search: str | dict = "lookahead", table: str = "open", budget: float = 1.0):
    """(agent, belief): planner ``name`` with the search preset ``search`` (or settings: a dict
    as `npdpw.pushing.search_settings` reads, ``{"preset": ..., key: value}``), compiled, at
    ``table``'s start pose with an empty history and the COM at the centre, or the run's family's
    object of `start_object` (what the throughput table plans from, and the benchmarks' model
    calls are made at). ``models``: `npdpw.pushing.load_models`."""
    from npdpw import pushing
    from sim.tables import get_table

    t = get_table(table)
    dpw, rollout = pushing.search_settings({"preset": search} if isinstance(search, str) else search)
    agent = pushing.make_agent(name, t, models, budget=budget, dpw=dpw, **rollout)
    return agent, agent.reset(jax.random.key(0), np.asarray(t.start, np.float32), start_object(models, table))


def model_cost(agent, belief, batch: int, rates: dict | None = None) -> dict[str, float]:
    """What one simulation asks of the machine: FLOPs of an expansion row (the step and its
    rollout) at search batch ``batch`` and of one node's ``prepare`` (NPT-DPW's encoder), counted
    from their jaxprs (`npdpw.analysis.flops`), and the least seconds their matmuls take at this machine's
    measured matmul rate for the same shapes (``rates``: a cache shared between calls)."""
    from npdpw.analysis import flops
    from npdpw.pushing import planner_key
    from npdpw.search.dpw import belief_leaves

    key = planner_key(None)  # the planners' key type (the FLOPs do not depend on its value)
    pl = agent.planner
    leaves, treedef = belief_leaves(belief)
    fns = pl.model_functions()
    expand, prepare = fns["expand"], fns["prepare"]
    rows = np.zeros(batch, np.int64)
    act = np.asarray(fns["propose"](agent.params, key, 0, leaves, treedef=treedef))[0, :1][rows]
    e = flops.count_flops(lambda p, k, l, a, d: expand(p, k, 0, l, a, d, treedef=treedef), agent.params,
                          key, [x[rows] for x in leaves], act, np.zeros(batch, np.int32))
    e_s, rates = flops.matmul_seconds(e["dots"], rates)
    out = {"flops_per_expansion": e["total"] / batch, "matmul_flops_per_expansion": e["matmul"] / batch,
           "matmul_s_per_expansion": e_s / batch, "flops_per_prepare": 0.0, "matmul_s_per_prepare": 0.0}
    if prepare is not None:
        q = flops.count_flops(lambda p, l: prepare(p, l, treedef=treedef), agent.params, leaves)
        out["flops_per_prepare"] = float(q["total"])
        out["matmul_s_per_prepare"] = flops.matmul_seconds(q["dots"], rates)[0]
    return out


def tree_summary(stats) -> dict[str, float]:
    """The figures of a `npdpw.search.TreeStats` that say how deep a search looked: deepest node,
    belief nodes below the root visited (a simulation went on from them) and revisited (two or
    more did), root actions, outcome children per root action, encoder calls."""
    return {"depth": stats.depth, "visited": sum(stats.visited[1:]), "revisited": sum(stats.revisited[1:]),
            "root_actions": stats.root_actions, "outcomes": stats.outcomes_root, "prepared": stats.prepared}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", default="checkpoints/default", help="training run with the PNP and supervised model (default: the shipped checkpoints)")
    p.add_argument("--planners", nargs="+", default=list(DEFAULT_PLANNERS), help=f"planners (default: {' '.join(DEFAULT_PLANNERS)}; any of npdpw.pushing.PLANNERS with a search)")
    p.add_argument("--budgets", nargs="+", type=float, default=[1.0, 5.0, 10.0], help="time budgets per plan [s] (default: 1 5 10)")
    p.add_argument("--batch", nargs="+", type=int, help="search batch sizes (default: 1 and the planners' default)")
    p.add_argument("--plans", type=int, default=10, help="plans averaged per cell (default: 10, as the paper)")
    p.add_argument("--table", default="open", help="table whose start pose is planned from (default: open)")
    p.add_argument("--seed", type=int, default=0, help="seed of the plans' keys and the particles")
    p.add_argument("--rollout-policy", choices=("greedy", "random"), help="rollout policy at new nodes (default: the search settings')")
    p.add_argument("--rollout-depth", type=int, help="rollout pushes at new nodes (default: the search settings')")
    p.add_argument("--search", nargs="+", type=parse_setting, metavar="KEY=VALUE", default=[],
                   help="search settings replacing the planners' defaults (as `evaluate.py run --search`), e.g. "
                        "leaf_value=geodesic; the named settings of `npdpw.pushing.SEARCH_PRESETS` with preset=NAME")
    p.add_argument("--profile", action="store_true", help="instead: cProfile one plan per planner and batch at the first budget, top 20 by own time")
    p.add_argument("--out", help="also write the results JSON here (e.g. out/throughput.json, which `evaluate.py report` reads)")
    p.add_argument("--json", action="store_true", help="print the results as JSON on the last line")


def _check(args) -> None:
    from npdpw import pushing

    if any(not (math.isfinite(b) and b > 0) for b in args.budgets):
        raise ValueError(f"--budgets must be > 0 seconds, got {args.budgets}")
    if args.rollout_depth is not None and args.rollout_depth < 0:
        raise ValueError(f"--rollout-depth must be >= 0, got {args.rollout_depth}")
    if args.plans < 1:
        raise ValueError(f"--plans must be >= 1, got {args.plans}")
    if args.batch is not None and any(b < 1 for b in args.batch):
        raise ValueError(f"--batch sizes must be >= 1, got {args.batch}")
    for name in args.planners:
        if name in ("greedy", "random"):
            raise ValueError(f"planner {name!r} has no search to measure")
        if name.endswith("cem"):
            raise ValueError(f"planner {name!r} has no tree to measure (its simulations per push and time per "
                             "simulation are in a sweep's summary.md)")
        if not pushing.is_planner(name):
            raise ValueError(f"unknown planner {name!r}; choose from npt, pft<N>, pft<N>rs, oracle")


def format_table(results: dict[str, Any]) -> str:
    budgets = results["budgets"]
    head = "| planner | batch | " + " | ".join(f"{b:g} s" for b in budgets) + " | model share | tree µs/sim | paper (" + " / ".join(f"{b:g}" for b in budgets) + " s) |"
    lines = [head, "|" + "---|" * (len(budgets) + 5)]
    for r in results["rows"]:
        paper = PAPER.get(r["planner"], {})
        cells = " | ".join(f"{c['sims_mean']:.0f} ± {c['sims_std']:.0f}" for c in r["cells"])
        share = np.mean([c["model_share"] for c in r["cells"]])
        tree = np.mean([c["tree_us_per_sim"] for c in r["cells"]])
        ref = " / ".join(f"{paper[b]:g}" if b in paper else "-" for b in budgets)
        lines.append(f"| {r['planner']} | {r['batch']} | {cells} | {share:.0%} | {tree:.0f} | {ref} |")
    lines += ["", "What the searches built, mean per plan (depth: deepest belief node, root 0; visited / revisited: "
              "belief nodes below the root that one / two or more simulations went on from):", "",
              "| planner | batch | budget | depth | visited | revisited | root actions | outcomes / root action "
              "| encoder calls |", "|---|---|---|---|---|---|---|---|---|"]
    for r in results["rows"]:
        for c in r["cells"]:
            t = c["tree"]
            lines.append(f"| {r['planner']} | {r['batch']} | {c['budget']:g} s | {t['depth']:.2f} | {t['visited']:.1f} "
                         f"| {t['revisited']:.1f} | {t['root_actions']:.1f} | {t['outcomes']:.1f} | {t['prepared']:.1f} |")
    lines += ["", "Model FLOPs per simulation (counted from the jaxprs: the expansion row with its rollout, plus "
              "the encoder calls per simulation) and how close each planner runs to this machine's matmul "
              "ceiling (its measured rate at the same matmul shapes, everything else free):", "",
              "| planner | batch | budget | MFLOP / sim | GFLOP/s | sims/s | ceiling sims/s | share of ceiling |",
              "|---|---|---|---|---|---|---|---|"]
    for r in results["rows"]:
        for c in r["cells"]:
            if "mflops_per_sim" in c:
                lines.append(f"| {r['planner']} | {r['batch']} | {c['budget']:g} s | {c['mflops_per_sim']:.2f} | "
                             f"{c['gflops_per_s']:.1f} | {c['sims_mean'] / max(c['elapsed_mean'], 1e-9):.0f} | "
                             f"{c['ceiling_sims_per_s']:.0f} | {c['share_of_ceiling']:.1%} |")
    lines.append("")
    for name, ratios in results["batched_over_batch1"].items():
        lines.append(f"{name}: batched / batch 1 = " + ", ".join(f"{x:.1f}x at {b:g} s" for b, x in zip(budgets, ratios)))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from npdpw import pushing
    from sim.cache import enable_compilation_cache
    from sim.tables import get_table

    _check(args)
    enable_compilation_cache()
    pushing.use_sync_dispatch()
    models = pushing.load_models(args.run)
    table = get_table(args.table)
    base_dpw, rollout = pushing.search_settings(dict(args.search))
    batches = args.batch or sorted({1, base_dpw.batch_size})
    key = jax.random.key(args.seed)
    pose = np.asarray(table.start, np.float32)
    true_com = start_object(models, args.table, args.seed)
    rows = []
    total = len(args.planners) * len(batches) * (1 if args.profile else len(args.budgets) * args.plans)
    bar = tqdm(total=total, desc="throughput", unit="plan", mininterval=1.0)
    t0 = time.perf_counter()
    rollout.update({k: v for k, v in (("rollout_depth", args.rollout_depth), ("rollout_policy", args.rollout_policy))
                    if v is not None})
    for name in args.planners:
        for b in batches:
            dpw = base_dpw.replace(batch_size=b)

            def make(budget, name=name, dpw=dpw):
                agent = pushing.make_agent(name, table, models, budget=budget, dpw=dpw, **rollout)
                belief = agent.reset(key, pose, true_com)  # compiles (once per planner and batch)
                agent.act(jax.random.key(10**6), belief)  # one warm-up plan (caches, allocator)
                return agent, belief

            if args.profile:
                agent, belief = make(args.budgets[0])
                prof = cProfile.Profile()
                prof.enable()
                res = agent.act(jax.random.key(1), belief).plan
                prof.disable()
                s = io.StringIO()
                pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(20)
                bar.update(1)
                bar.write(f"== {name} batch {b}: {res.num_simulations} simulations in {res.elapsed:.2f} s, "
                          f"model calls {res.model_time:.2f} s ({res.num_model_calls} calls, {res.num_prepared} prepared)\n"
                          + s.getvalue())
                continue
            rows.append({"planner": name, "batch": b, "cells": measure(make, args.budgets, args.plans, args.seed, bar)})
    bar.close()
    if args.profile:
        return 0
    ratios = {}
    for name in args.planners:
        by_b = {r["batch"]: r for r in rows if r["planner"] == name}
        if 1 in by_b and len(by_b) > 1:
            big = by_b[max(by_b)]
            ratios[name] = [c["sims_mean"] / max(c1["sims_mean"], 1e-9) for c, c1 in zip(big["cells"], by_b[1]["cells"])]
    results = {
        "budgets": [float(b) for b in args.budgets], "rows": rows, "batched_over_batch1": ratios,
        "paper": {k: {str(b): v for b, v in d.items()} for k, d in PAPER.items()},
        "table": table.name, "run": args.run, "rollout": rollout, "plans": args.plans, "seed": args.seed,
        "dpw": base_dpw.to_dict(), "wall_seconds": time.perf_counter() - t0,
        "device": str(jax.devices()[0]),
    }
    print(format_table(results))
    if args.out:
        import os

        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)
    if args.json:
        print(json.dumps(results))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m npdpw.analysis.throughput", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except (ValueError, OSError) as e:
        print(f"throughput: error: {e}")
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
