"""What the search builds at the paper's budgets: depth reached, revisited nodes, outcomes per action.

For each search setting (a named set of `npdpw.pushing.SEARCH_PRESETS`, or "paper_literal": the
widening Algorithm 1 prints, |C(ha)| <= N(ha)^alpha_o, i.e. k_observation 1, with MCTS.jl's
action widening k_action 10), planner and paper budget (the simulations the paper's planners ran
in 1, 5 and 10 s, its Table I), plan ``--plans`` times from each table's start (the first push of
an episode: an empty history, all particles active) and print the mean `npdpw.search.TreeStats`:

  python benchmarks/bench_tree_depth.py                       # alg1, paper_literal, lookahead
  python benchmarks/bench_tree_depth.py --settings alg1 --plans 3 --json

Machine-independent (simulation budgets); about 3 minutes on the 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Algorithm 1 as printed: observation widening |C(ha)| <= N(ha)^alpha_o (k 1, alpha unspecified:
# MCTS.jl's 0.5), action widening unspecified (MCTS.jl's k 10, alpha 0.5); the rest as alg1.
PAPER_LITERAL = {"preset": "alg1", "k_action": 10.0, "alpha_action": 0.5, "k_observation": 1.0,
                 "alpha_observation": 0.5}
SETTINGS = {"alg1": {"preset": "alg1"}, "paper_literal": PAPER_LITERAL, "lookahead": {"preset": "lookahead"}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    p.add_argument("--planners", nargs="+", default=["npt", "pft100"])
    p.add_argument("--budgets", nargs="+", type=float, default=[1.0, 5.0, 10.0], help="paper seconds (Table I)")
    p.add_argument("--tables", nargs="+", default=["strip", "ring"])
    p.add_argument("--plans", type=int, default=4, help="plans per cell (default 4)")
    p.add_argument("--json", action="store_true", help="print the rows as JSON on the last line")
    args = p.parse_args(argv)

    import jax
    import numpy as np

    from npdpw import pushing
    from npdpw.experiment.config import paper_batch_size, paper_simulations
    from npdpw.analysis.throughput import tree_summary
    from sim.cache import enable_compilation_cache
    from sim.tables import get_table

    enable_compilation_cache()
    pushing.use_sync_dispatch()
    models = pushing.load_models("checkpoints/default")
    rows = []
    print("| settings | planner | paper budget | simulations | depth | visited below root | revisited | root actions "
          "| outcomes / root action | encoder calls |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for setting in args.settings:
        dpw, rollout = pushing.search_settings(SETTINGS[setting])
        for planner in args.planners:
            for b in args.budgets:
                n = paper_simulations(planner, b)
                cfg = dpw.replace(num_simulations=n, time_budget=None, batch_size=paper_batch_size(n))
                trees = []
                for t in args.tables:
                    table = get_table(t)
                    agent = pushing.make_agent(planner, table, models, dpw=cfg, **rollout)
                    belief = agent.reset(jax.random.key(0), np.asarray(table.start, np.float32), np.zeros(2))
                    for i in range(args.plans):
                        trees.append(tree_summary(agent.act(jax.random.key(1 + i), belief).plan.stats))
                mean = {k: float(np.mean([t[k] for t in trees])) for k in trees[0]}
                rows.append({"settings": setting, "planner": planner, "paper_seconds": b, "simulations": n, **mean})
                print(f"| {setting} | {planner} | {b:g} s | {n} | {mean['depth']:.2f} | {mean['visited']:.1f} "
                      f"| {mean['revisited']:.1f} | {mean['root_actions']:.1f} | {mean['outcomes']:.1f} "
                      f"| {mean['prepared']:.1f} |", flush=True)
    if args.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
