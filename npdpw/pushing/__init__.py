"""The pushing planners: NPT-DPW, PFT-DPW, the oracle, the baselines and open-loop CEM, on the
pushing POMDP of the paper (Section IV).

One room per part of the paper; each module imports only those above it in this list, so there
is no import circle, and no module reads another's private names:

  presets.py       the named search settings (`SEARCH_PRESETS`: "alg1", the paper's Algorithm 1,
                   and "lookahead", the default) and `planner_config`
  base.py          the `Agent` interface, `Decision`, `planner_key`, `use_sync_dispatch`
  problem.py       `PushProblem`: poses, Eq. 1, the fall test, the leaf value, rollouts
  model_inputs.py  what the planners feed the models: `Conditioned`, rows, relative actions,
                   `sup_predict` (shared by PFT-DPW, the oracle and CEM)
  npt.py           NPT-DPW and ``nptroot``: `NPTBelief`, `NPTBeliefModel`, `NPTAgent`
  pft.py           PFT-DPW, the oracle, ``centred``: `pft_model`, the particle helpers, `PFTAgent`
  baselines.py     ``greedy`` (reads NPT-DPW's belief) and ``random``
  cem.py           ``<npt|oracle|pft<N>>cem``: open-loop CEM over push sequences, `CEMAgent`
  registry.py      `make_agent`, the planner names, `search_settings`, `Models`, `load_models`

This package hands the public names on, so ``from npdpw import pushing; pushing.make_agent(...)``
is the way in::

  models = pushing.load_models("checkpoints/default")
  agent = pushing.make_agent("npt", table, models, budget=1.0)   # or pft10/pft30/pft100/oracle/centred/greedy/random
  state = agent.reset(key, pose, true_com)                        # true_com is read by the oracle only
  decision = agent.act(key, state)                                # Decision: action, offset, simulations, time
  state = agent.observe(key, state, decision.action, observed_pose, decision.offset)
"""

from npdpw.pushing.base import PLANNER_KEY_IMPL, Agent, Decision, planner_key, to_decision, use_sync_dispatch
from npdpw.pushing.baselines import GreedyAgent, RandomAgent
from npdpw.pushing.cem import CEMAgent, CEMConfig, cem_iteration
from npdpw.pushing.model_inputs import (
    Conditioned,
    conditioned,
    model_action_dim,
    model_rows,
    object_properties,
    offset_arg,
    relative_actions,
    split_params,
    sup_predict,
)
from npdpw.pushing.npt import NPTAgent, NPTBelief, NPTBeliefModel, NPTRootBeliefModel, empty_belief, npt_belief, npt_observe
from npdpw.pushing.pft import (
    RESAMPLING_FILTER,
    PFTAgent,
    particle_states,
    pft_belief_model,
    pft_model,
    pft_observation_model,
    start_noise_variance,
    uniform_coms,
    uniform_hidden,
)
from npdpw.pushing.presets import (
    ALG1_DPW,
    ALG1_ROLLOUT,
    DEFAULT_DPW,
    DEFAULT_ROLLOUT,
    DEFAULT_SEARCH,
    LOOKAHEAD_DPW,
    LOOKAHEAD_ROLLOUT,
    SEARCH_PRESETS,
    planner_config,
)
from npdpw.pushing.problem import ACTION_DIMS, LEAF_VALUES, NPT_LATENTS, ROLLOUT_POLICIES, TWO_PI, PushProblem
from npdpw.pushing.registry import PLANNERS, Models, base_name, is_planner, load_models, make_agent, parse_pft, search_settings

__all__ = [
    "ACTION_DIMS", "ALG1_DPW", "ALG1_ROLLOUT", "Agent", "CEMAgent", "CEMConfig", "Conditioned", "DEFAULT_DPW",
    "DEFAULT_ROLLOUT", "DEFAULT_SEARCH", "Decision", "GreedyAgent", "LEAF_VALUES", "LOOKAHEAD_DPW",
    "LOOKAHEAD_ROLLOUT", "Models", "NPTAgent", "NPTBelief", "NPTBeliefModel", "NPTRootBeliefModel", "NPT_LATENTS", "PFTAgent",
    "PLANNERS", "PLANNER_KEY_IMPL", "PushProblem", "RESAMPLING_FILTER", "ROLLOUT_POLICIES", "RandomAgent",
    "SEARCH_PRESETS", "TWO_PI", "base_name", "cem_iteration", "conditioned", "empty_belief", "is_planner",
    "load_models", "make_agent", "model_action_dim", "model_rows", "npt_belief", "npt_observe",
    "object_properties", "offset_arg", "parse_pft", "particle_states", "pft_belief_model", "pft_model",
    "pft_observation_model", "planner_config", "planner_key", "relative_actions", "search_settings",
    "split_params", "start_noise_variance", "sup_predict", "to_decision", "uniform_coms", "uniform_hidden",
    "use_sync_dispatch",
]
