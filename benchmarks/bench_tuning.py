"""Search-tuning benchmark: closed-loop trials of named search settings, paired against a baseline.

Each candidate is a dict of search settings (`npdpw.pushing.search_settings`: `DPWConfig`
fields and rollout keywords) run as one resumable sweep (`npdpw.experiment.run_sweep`) in
``OUT/<candidate>``, all with the same seed, tables and trials, so trial i of a table is the
same block (COM, world noise) under every candidate: the comparison is paired. It prints, per
table and planner, each candidate's mean progress, goal and fall rates, and its paired
difference in progress from the first candidate with a 95% interval (`mean_interval`).

Tune on one seed, judge on another (the defaults must not be fitted to the blocks they are
judged on):

    python benchmarks/bench_tuning.py --seed 1 --candidates old lead1 visits ...   # tune
    python benchmarks/bench_tuning.py --seed 0 --candidates old new                # report

Machine-independent: simulation budgets and the MuJoCo C world. Re-running resumes.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# The settings compared. "old": the search before issue 10; "new": `DEFAULT_DPW` /
# `DEFAULT_ROLLOUT` as they are now (an empty dict); the rest change one thing at a time from old.
OLD = dict(exploration=10.0, k_action=4.0, alpha_action=0.5, k_observation=2.0, alpha_observation=0.25,
           normalize_q=False, final_action="q", rollout_depth=3, rollout_extra=None, rollout_policy="greedy")
CANDIDATES: dict[str, dict] = {
    "old": OLD,
    "new": {},
    # lead 1 (winner's curse): few root actions, many outcomes per action
    "lead1": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5},
    "visits": {**OLD, "final_action": "visits"},
    "lead1_visits": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5,
                     "final_action": "visits"},
    "ka2": {**OLD, "k_action": 2.0, "k_observation": 10.0, "alpha_observation": 0.5, "final_action": "visits"},
    # lead 2 (UCB scale): Q min-max normalised per node, c in units of the node's Q spread
    "norm": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5, "final_action": "visits",
             "normalize_q": True, "exploration": 1.0},
    "norm_c03": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5,
                 "final_action": "visits", "normalize_q": True, "exploration": 0.3},
    "c1": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5, "final_action": "visits",
           "exploration": 1.0},
    "c30": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5, "final_action": "visits",
            "exploration": 30.0},
    # lead 4 (rollouts): Algorithm 1's rollout to the depth limit, or a longer one, or random
    "alg1": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5, "final_action": "visits",
             "rollout_extra": 0},
    "extra3": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5, "final_action": "visits",
               "rollout_depth": 5, "rollout_extra": 3},
    "norollout": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5,
                  "final_action": "visits", "rollout_depth": 0},
    # around alg1 (the best of the above on seed 1): the UCB constant, a longer rollout
    "alg1_c3": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5, "final_action": "visits",
                "rollout_extra": 0, "exploration": 3.0},
    "alg1_c30": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5, "final_action": "visits",
                 "rollout_extra": 0, "exploration": 30.0},
    "alg1_extra2": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5,
                    "final_action": "visits", "rollout_depth": 4, "rollout_extra": 2},
    # issue 10's open lead: do blocks with a COM near the footprint edge need a longer horizon?
    "alg1_long": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5,
                  "final_action": "visits", "rollout_depth": 8, "rollout_extra": 6},
    "random_rollout": {**OLD, "k_action": 1.0, "k_observation": 10.0, "alpha_observation": 0.5,
                       "final_action": "visits", "rollout_policy": "random"},
}
# Issue 17 (a planner that looks further), every field that any of its candidates changes written
# out, so the named settings do not move when the defaults do. "alg1" is the paper's Algorithm 1
# with the issue-10 tuning (the shipped default before issue 17).
ALG1 = dict(max_depth=3, exploration=10.0, k_action=1.0, alpha_action=0.5, k_observation=10.0,
            alpha_observation=0.5, normalize_q=False, final_action="visits", value_at_depth_limit=False,
            rollout_depth=3, rollout_extra=0, rollout_policy="greedy", leaf_value="none", leaf_speed=0.1)
CANDIDATES.update({
    "alg1": ALG1,
    # a cost-to-go at the leaves: the Eq. 1 return of reaching the goal at 0.1 m per push
    "euclid": {**ALG1, "leaf_value": "euclidean", "value_at_depth_limit": True},
    "geo": {**ALG1, "leaf_value": "geodesic", "value_at_depth_limit": True},
    # ... with fewer outcomes per action node, so that belief nodes are revisited (a real tree)
    "geo_tree": {**ALG1, "leaf_value": "geodesic", "value_at_depth_limit": True, "k_observation": 2.0,
                 "alpha_observation": 0.25},
    # ... and a deeper tree (5 pushes; the rollout still spans the tree's depth)
    "geo_deep": {**ALG1, "leaf_value": "geodesic", "value_at_depth_limit": True, "k_observation": 2.0,
                 "alpha_observation": 0.25, "max_depth": 5, "rollout_depth": 5},
    # round 2, around geo / geo_deep: the UCB scale (Q now spans the goal's discounted 10,000),
    # depth without fewer outcomes, the speed the leaf value assumes
    "geo_c100": {**ALG1, "leaf_value": "geodesic", "value_at_depth_limit": True, "exploration": 100.0},
    "geo_norm": {**ALG1, "leaf_value": "geodesic", "value_at_depth_limit": True, "normalize_q": True,
                 "exploration": 1.0},
    "geo_d5": {**ALG1, "leaf_value": "geodesic", "value_at_depth_limit": True, "max_depth": 5, "rollout_depth": 5},
    "geo_deep_c100": {**ALG1, "leaf_value": "geodesic", "value_at_depth_limit": True, "k_observation": 2.0,
                      "alpha_observation": 0.25, "max_depth": 5, "rollout_depth": 5, "exploration": 100.0},
    "geo_deep_v05": {**ALG1, "leaf_value": "geodesic", "value_at_depth_limit": True, "k_observation": 2.0,
                     "alpha_observation": 0.25, "max_depth": 5, "rollout_depth": 5, "leaf_speed": 0.05},
})
BENT = os.path.join("sim", "tables_json", "bend.json")


def labelled(records, candidate: str) -> list[dict]:
    """Finished records with the planner renamed ``planner@candidate`` (so `paired_differences`
    pairs candidates as it pairs planners: trial i is the same block under every candidate)."""
    return [{**r, "planner": f"{r['planner']}@{candidate}"} for r in records if not r.get("failed")]


def _setting(s: str):
    from npdpw.experiment.config import parse_setting

    return parse_setting(s)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="candidates: " + ", ".join(CANDIDATES))
    p.add_argument("--candidates", nargs="+", default=["old", "new"], help="named settings; the first is the baseline")
    p.add_argument("--planners", nargs="+", default=["oracle"])
    p.add_argument("--tables", nargs="+", default=["strip", "ring", BENT])
    p.add_argument("--budget", type=int, default=1000, help="simulations per push (default 1000)")
    p.add_argument("--trials", type=int, default=16)
    p.add_argument("--seed", type=int, default=1, help="seed of the blocks (tune on 1, report on 0)")
    p.add_argument("--max-steps", type=int, default=30)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", default=os.path.join("out", "tuning"))
    p.add_argument("--fall-test", choices=("com", "centre"), default="com",
                   help="com (default) or centre: the fall test of the folders committed before issue 18")
    p.add_argument("--search", nargs="+", action="extend", type=_setting,
                   metavar="KEY=VALUE", help="settings on top of every candidate's, e.g. observed_start=false for "
                                             "the PFT-DPW folders committed before issue 18")
    p.add_argument("--json", action="store_true", help="print the table rows as JSON on the last line")
    args = p.parse_args(argv)
    unknown = [c for c in args.candidates if c not in CANDIDATES]
    if unknown:
        p.error(f"unknown candidate(s) {unknown}; choose from {', '.join(CANDIDATES)}")

    from npdpw import experiment as ex
    from sim.cache import enable_compilation_cache

    enable_compilation_cache()
    results = {}
    for name in args.candidates:
        cfg = ex.ExperimentConfig(tables=args.tables, planners=args.planners, budgets=(args.budget,),
                                  trials=args.trials, seed=args.seed, max_steps=args.max_steps,
                                  budget_unit="simulations", engine="mujoco",
                                  search={**CANDIDATES[name], **dict(args.search or ())}, fall_test=args.fall_test)
        out = os.path.join(args.out, f"seed{args.seed}", name)
        print(f"candidate {name}: {json.dumps(CANDIDATES[name], sort_keys=True)} -> {out}", file=sys.stderr)
        outcome = ex.run_sweep(cfg, out, workers=args.workers)
        results[name] = outcome.records

    base = args.candidates[0]
    records = [r for name in args.candidates for r in labelled(results[name], name)]
    cells = {(r["table"], r["planner"]): r for r in ex.summarize(records)}
    paired = {(r["table"], r["planner_a"], r["planner_b"]): r for r in ex.paired_differences(records)}
    print(f"\nseed {args.seed}, {args.budget} simulations per push, MuJoCo C world, {args.trials} trials per table; "
          f"paired differences from '{base}' in progress points (95% interval, bootstrap-t and Student t, the wider)\n")
    print(f"| table | planner | candidate | progress % | goal % | fell % | minus {base} |")
    print("|---|---|---|---|---|---|---|")
    rows = []
    for t in dict.fromkeys(r["table"] for r in records):
        for pl in args.planners:
            for name in args.candidates:
                c = cells.get((t, f"{pl}@{name}"))
                if c is None:
                    continue
                pr = paired.get((t, f"{pl}@{base}", f"{pl}@{name}"))
                row = {"table": t, "planner": pl, "candidate": name, "trials": c["trials"],
                       "progress": c["progress_mean"], "goal": 100 * c["goal_rate"], "fell": 100 * c["fall_rate"]}
                cell = "-"
                if pr is not None and pr["progress_lo"] is not None:  # base minus candidate: flip
                    row.update(diff=-pr["progress_diff"], lo=-pr["progress_hi"], hi=-pr["progress_lo"], pairs=pr["pairs"])
                    cell = f"{row['diff']:+.1f} [{row['lo']:+.1f}, {row['hi']:+.1f}]"
                rows.append(row)
                print(f"| {t} | {pl} | {name} | {row['progress']:.1f} | {row['goal']:.0f} | {row['fell']:.0f} | {cell} |")
    # pooled over tables: one "table" holding every table's trials, trial ids made distinct
    pooled = [{**r, "table": "all", "trial": 1000 * i + int(r["trial"])}
              for i, t in enumerate(dict.fromkeys(r["table"] for r in records)) for r in records if r["table"] == t]
    for r in ex.paired_differences(pooled):
        if r["planner_a"].endswith(f"@{base}") and r["progress_lo"] is not None:
            print(f"pooled {r['planner_b']} minus {r['planner_a']}: {-r['progress_diff']:+.1f} "
                  f"[{-r['progress_hi']:+.1f}, {-r['progress_lo']:+.1f}] points over {r['pairs']} pairs; "
                  f"fell {-r['fall_diff']:+.1f}, goal {-r['goal_diff']:+.1f} points")
    if args.json:
        print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
