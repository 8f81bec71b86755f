"""The search settings of the pushing planners: named sets, the paper's, the default and a faster one.

Each preset is a `npdpw.search.DPWConfig` and the rollout keywords of
`npdpw.pushing.make_agent` (`npdpw.pushing.PushProblem` fields). `make_agent` and
`search_settings` (`npdpw.pushing.registry`) read them; the agents (`npt`, `pft`) take their
`DPWConfig` from `planner_config`. The lowest room of the package: it imports nothing of it.
"""

from __future__ import annotations

from typing import Any

from npdpw.search import DPWConfig

# Search settings of the pushing planners, named sets (`SEARCH_PRESETS`), each a `DPWConfig`
# and the rollout keywords of `make_agent` (`PushProblem` fields).
#
# "alg1": the paper's Algorithm 1 (depth 3, gamma 0.8, a rollout to the depth limit and nothing
# after it) with the rest tuned in closed loop on seed 1 (issue 10; docs/planners.md "Search settings,
# tuned"): few root actions with many outcomes each (k_action 1, k_observation 10,
# alpha_observation 0.5) and the final action by visit count, against the winner's curse of an
# argmax over hundreds of 8-sample means; UCB c 10 on raw Eq. 1 values. At the paper's budgets
# it builds a one-level tree (`TreeStats`): an action node makes a new outcome on every visit
# until about 100 visits. The paper preset keeps it, so the reproduction stays a reproduction.
# Batch 64: on the 2-core CPU a 1 s NPT-DPW plan runs about 8,000-10,000 simulations at 64 and
# 3,700-4,800 at 16 (`evaluate.py throughput`); a call's cost grows slowly with its batch.
ALG1_DPW = DPWConfig(
    num_simulations=None, time_budget=1.0, max_depth=3, discount=0.8, exploration=10.0,
    k_action=1.0, alpha_action=0.5, k_observation=10.0, alpha_observation=0.5,
    final_action="visits", batch_size=64, pad_to_batch_size=True,
)
ALG1_ROLLOUT = dict(rollout_depth=3, rollout_policy="greedy", rollout_candidates=8, rollout_extra=0,
                    leaf_value="none", leaf_speed=0.1, observed_start=True, decoder_calibration=True,
                    offset_fraction=0.8, fall_at_com=False, resample_particles=False, npt_latent="sample",
                    fall_margin=0.0, rollout_model="model", rollout_draws="per_push", npt_history=0,
                    aimed_fraction=0.0)
# observed_start (issue 18): both presets widen PFT-DPW's closed-loop likelihood by the start
# pose's observation noise; sweeps before issue 18 ran without (``--search observed_start=false``).
# decoder_calibration (issue 18): both presets widen the PNP decoder's sd by the checkpoint's
# closed-loop factor (checkpoints/default: 1.07 / 1.10 / 1.08, fitted on seed 1's sweeps);
# sweeps before ran without (``--search decoder_calibration=false``).
# offset_fraction (issue 20): the share of the face's reach 2-D actions sample offsets in (the
# offset data's 0.8); angle-only planners do not read it.
# "lookahead" (issue 17; tuned on seed 1, judged on seeds 0 and 2, docs/planners.md "A planner that looks
# further"): the same search with a table-aware cost-to-go where a rollout stops (the geodesic
# leaf value, `PushProblem.leaf`), which the search also returns at its depth limit; a 5-push
# tree with 2 N^0.25 outcomes per action node, so that belief nodes are revisited and NPT-DPW's
# in-tree belief q(z | h + simulated pushes) is used; the rollout spans the tree's depth.
LOOKAHEAD_DPW = ALG1_DPW.replace(max_depth=5, k_observation=2.0, alpha_observation=0.25, value_at_depth_limit=True)
# rollout_model (issue 37): NPT-DPW's rollouts predict with the PNP's decoder in alg1 and lookahead;
# ``--search rollout_model=distilled`` reads a narrower one distilled from it (`npdpw.models.distilled`).
# fall_at_com (issue 27): off in both. Judging a particle planner's simulated fall by the
# particle's COM, as the world does, changed nothing measurable in closed loop (lookahead, 1,000
# simulations, seed 0, docs/fall_at_com_seed0: oracle falls +2.1 [-2.1, +6.3] points, PFT-DPW(30)
# +4.2 [-10.5, +19.7]), so the default stays the centre's test; ``--search fall_at_com=true``.
# resample_particles (issue 27): the lookahead PFT-DPW's filter resamples (ESS < P/2, 3 mm COM
# jitter; `pft<N>rs`): on seed 2 (not the seed the falls were seen on) PFT-DPW(30) fell 18.8
# [7.3, 33.5] points less, level with the oracle (docs/resampling_seed2). alg1 keeps the paper
# preset's PFT-DPW; lookahead sweeps with PFT-DPW from before resume with
# ``--search resample_particles=false``.
LOOKAHEAD_ROLLOUT = {**ALG1_ROLLOUT, "rollout_depth": 5, "leaf_value": "geodesic", "resample_particles": True}
# "lookahead_fast" (issue 37; docs/speed.md "Three cheaper simulations together"): the lookahead
# search with NPT-DPW's simulations made cheaper by three levers: a node encoded at its second
# expansion (prepare_at 2), the rollouts through the decoder distilled from the PNP (rollout_model
# "distilled": the run needs rollout_decoder/pnp.npz, checkpoints/default has it), and a rollout's
# random numbers drawn at once (rollout_draws "batched"). All three are NPT-DPW's alone: the
# particle planners plan exactly as with "lookahead". Opt-in: the default stays "lookahead".
LOOKAHEAD_FAST_DPW = LOOKAHEAD_DPW.replace(prepare_at=2)
LOOKAHEAD_FAST_ROLLOUT = {**LOOKAHEAD_ROLLOUT, "rollout_model": "distilled", "rollout_draws": "batched"}
# "lookahead_fast2" (issue 37; docs/speed.md "Cheaper again"): lookahead_fast with a node encoded
# at its third expansion (prepare_at 3), rollouts that score 4 candidate pushes, not 8, at each
# step (rollout_candidates 4: the one lever here that reaches the particle planners' rollouts
# too), and the tree's beliefs cut to 8 history slots in a trial's first pushes (npt_history 8).
LOOKAHEAD_FAST2_DPW = LOOKAHEAD_FAST_DPW.replace(prepare_at=3)
LOOKAHEAD_FAST2_ROLLOUT = {**LOOKAHEAD_FAST_ROLLOUT, "rollout_candidates": 4, "npt_history": 8}
SEARCH_PRESETS: dict[str, tuple[DPWConfig, dict[str, Any]]] = {
    "alg1": (ALG1_DPW, ALG1_ROLLOUT), "lookahead": (LOOKAHEAD_DPW, LOOKAHEAD_ROLLOUT),
    "lookahead_fast": (LOOKAHEAD_FAST_DPW, LOOKAHEAD_FAST_ROLLOUT),
    "lookahead_fast2": (LOOKAHEAD_FAST2_DPW, LOOKAHEAD_FAST2_ROLLOUT)}
DEFAULT_SEARCH = "lookahead"  # what `make_agent` and `search_settings` give without a preset
DEFAULT_DPW, DEFAULT_ROLLOUT = SEARCH_PRESETS[DEFAULT_SEARCH]


def planner_config(dpw: DPWConfig | None, budget: float | None) -> DPWConfig:
    """The `DPWConfig` an agent plans with: ``dpw`` (None: `DEFAULT_DPW`) with the time budget
    ``budget`` [s] per push replacing its budget when given."""
    dpw = dpw if dpw is not None else DEFAULT_DPW
    if budget is not None:
        dpw = dpw.replace(time_budget=float(budget), num_simulations=None)
    return dpw
