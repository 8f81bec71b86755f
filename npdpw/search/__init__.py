"""Problem-agnostic MCTS with double progressive widening (PFT-DPW / NPT-DPW core).

A problem implements `BeliefModel` (two batched, jittable functions: ``step`` and
``sample_actions``; shapes in `npdpw.search.base`), or writes a `ParticleModel` and wraps it in
`ParticleBeliefModel` (PFT-DPW). Then::

  planner = DPWPlanner(model, DPWConfig(time_budget=1.0))
  planner.compile(params, belief)                 # optional: compile before the clock runs
  result = planner.plan(params, key, belief)      # PlanResult: action, root Q / N, sims, time

Public API:
  BeliefModel, Transition       the protocol a problem implements (`base.py`, shapes there)
  DPWConfig, DPWPlanner, PlanResult, Tree
  TreeStats, tree_stats          what a search built: depth reached, revisited nodes per depth, outcomes
  BeliefStore                   host store of beliefs, one row per tree node
  particles                     generic weighted-particle belief: `init`, `update`, `reweight`,
                                `resample`, `sample`, `mean`, `weights`, `compact`, ...
  ParticleBelief, ParticleModel, ParticleFilterConfig, ParticleBeliefModel
  lockstep                      many searches in threads of one process, their model calls run as
                                one jitted `lax.map` per signature (results equal bit for bit):
                                `Group`, `run_in_lockstep`, `current`
"""

from npdpw.search import lockstep, particles
from npdpw.search.base import BeliefModel, DPWConfig, PlanResult, Transition, TreeStats
from npdpw.search.dpw import DPWPlanner, Tree, tree_stats
from npdpw.search.particles import (
    ParticleBelief,
    ParticleBeliefModel,
    ParticleFilterConfig,
    ParticleModel,
)
from npdpw.search.store import BeliefStore

__all__ = (
    "BeliefModel",
    "BeliefStore",
    "DPWConfig",
    "DPWPlanner",
    "ParticleBelief",
    "ParticleBeliefModel",
    "ParticleFilterConfig",
    "ParticleModel",
    "PlanResult",
    "Transition",
    "Tree",
    "TreeStats",
    "lockstep",
    "particles",
    "tree_stats",
)
