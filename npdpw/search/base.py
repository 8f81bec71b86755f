"""Contracts of the search: the belief-model protocol, the planner config and the plan result.

The search (`npdpw.search.dpw`) is Monte Carlo tree search with double progressive widening
over a *belief MDP*: every tree node below an action holds a belief, and the only thing the
search knows about the problem is a generative belief model that, for a batch of (belief,
action) pairs, samples an observation, gives the reward of the transition, the updated belief,
whether that belief is terminal and a rollout estimate of its value. This is PFT-DPW
(Sunberg & Kochenderfer, "Online algorithms for POMDPs with continuous state, action, and
observation spaces", ICAPS 2018, Algorithm "PFT-DPW") when the belief is a particle filter
(`npdpw.search.particles.ParticleBeliefModel`), and NPT-DPW (the paper's Algorithm 1) when the
belief is the history fed to a neural process. The search knows nothing about either.

Shapes: ``B`` is the batch of (belief, action) pairs the search evaluates in one call, ``A`` the
action size, ``O`` the observation size, ``K`` the number of proposed actions per belief.
A belief is any pytree of arrays; in the protocol every leaf has a leading batch axis ``[B, ...]``
and the same trailing shape and dtype for all beliefs of a problem (the tree stores beliefs in
host arrays with one row per node, see `npdpw.search.store.BeliefStore`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

Array = Any  # a jax.Array, or a numpy array where stated
PRNGKey = Any  # a jax PRNG key (typed `jax.random.key` or raw uint32[2])
Params = Any  # any pytree the model needs (network weights, table geometry, ...); may be None
Belief = Any  # pytree of arrays; leaves [B, ...] inside the protocol


class Transition(NamedTuple):
    """What the belief model returns for B (belief, action) pairs.

    Sunberg & Kochenderfer's generative belief update ``b', r <- G(b, a)`` (PFT-DPW) or the
    paper's ``SimulateAction(h, a)`` (Algorithm 1) followed by the belief update and a rollout.
    """

    observation: Array  # [B, O] sampled observation o ~ p(o | b, a)
    reward: Array  # [B] float reward r of the transition (b, a, o)
    belief: Belief  # pytree, leaves [B, ...]: the updated belief b' = tau(b, a, o)
    terminal: Array  # [B] bool: b' is terminal (a simulation stops there; value is ignored)
    value: Array  # [B] float rollout estimate V(b') used at a new node (Algorithm 1: Rollout)


@runtime_checkable
class BeliefModel(Protocol):
    """The generative belief model a search calls: any POMDP implements these two functions.

    Both must be pure and jittable (the search jits them together with `jax.jit`), batched over
    the leading axis, and independent across the batch (the search pads batches by repeating
    rows). ``params`` is passed through unchanged from `DPWPlanner.plan`, so network weights are
    arguments of the jitted call, not constants baked into it.
    """

    def step(self, params: Params, key: PRNGKey, belief: Belief, action: Array, depth: Array) -> Transition:
        """Simulate one step from B beliefs.

        Args:
          params: the model's parameters (any pytree, may be None).
          key: a PRNG key for this call (split it over the batch yourself).
          belief: pytree, leaves [B, ...].
          action: [B, A] actions taken at those beliefs.
          depth: [B] int32 remaining depth d - 1 >= 0 of the new beliefs: Algorithm 1's
            ``Rollout(hao, d - 1)`` estimates the value of the next ``depth`` steps (a model may
            roll out further, or ignore it).

        Returns:
          `Transition` with batch B; ``belief`` has the same structure, trailing shapes and dtypes
          as the input.
        """
        ...

    def sample_actions(self, params: Params, key: PRNGKey, belief: Belief, num: int) -> Array:
        """Propose ``num`` actions at each of B beliefs for action progressive widening.

        Args:
          params: the model's parameters.
          key: a PRNG key for this call.
          belief: pytree, leaves [B, ...].
          num: static number of actions per belief (`DPWConfig.num_proposed_actions`).

        Returns:
          [B, num, A] actions. With ``action_widening=False`` these are *all* the actions of a
          node (a problem with a finite action set returns its whole set, in any order).
        """
        ...


# Optional third method of a `BeliefModel` (the search calls it when the model has it):
#
#   def prepare(self, params, belief) -> belief:
#       """Per-node work done once, lazily: B beliefs (leaves [B, ...]) -> the same structure."""
#
# The search runs ``prepare`` on the root before the search and on every other node just before
# its first expansion as a parent (its ``DPWConfig.prepare_at``-th with that setting above 1;
# batched over the round, one jitted call), and stores the result in place of the node's belief.
# So ``Transition.belief`` can defer expensive work (NPT-DPW: the encoder's q(z | history)) to the
# few nodes that are ever expanded; in a 1 s search most nodes are leaves that never are. With
# ``prepare_at`` 1 ``step`` may rely on prepared beliefs; above 1 it must also accept the
# unprepared belief a ``step`` made (NPT-DPW's carries the q of its nearest prepared ancestor).
# ``sample_actions`` may see unprepared beliefs.


def _fail(field: str, must: str, got: Any) -> None:
    raise ValueError(f"DPWConfig.{field} must be {must}, got {got!r}")


def _is_int(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _is_real(x: Any) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool)


FINAL_ACTIONS = ("q", "visits")


@dataclasses.dataclass(frozen=True)
class DPWConfig:
    """Settings of MCTS with double progressive widening (PFT-DPW / NPT-DPW).

    Defaults: the paper's depth 3 and discount 0.8; MCTS.jl's DPWSolver for the rest
    (k_action 10, alpha_action 0.5, k_observation 10, alpha_observation 0.5, c 1.0).
    The paper's rewards are about -10 * distance [m] and +10000 at the goal, so scale
    ``exploration`` to the rewards of your problem.
    """

    # Budget: stop at whichever comes first; at least one must be set.
    num_simulations: int | None = 1000  # simulations per plan (None: time budget only)
    time_budget: float | None = None  # wall-clock seconds per plan, setup included (None: off)
    # Tree.
    max_depth: int = 3  # d in Simulate(h, d): tree depth; a simulation reaching depth 0 returns 0
    discount: float = 0.8  # gamma in (0, 1]
    exploration: float = 1.0  # UCB constant c in Q(ha) + c sqrt(log N(h) / N(ha))
    # Action progressive widening: a new action while |C(h)| <= k_action N(h)^alpha_action.
    action_widening: bool = True  # False: every node gets all num_proposed_actions at once
    k_action: float = 10.0
    alpha_action: float = 0.5
    # Observation progressive widening: a new observation while |C(ha)| <= k_obs N(ha)^alpha_obs.
    k_observation: float = 10.0
    alpha_observation: float = 0.5
    # Identical observations from one action node are merged into one child (as MCTS.jl's
    # check_repeat_state); the widening test counts distinct children. Costs a hash per expansion.
    merge_repeated_observations: bool = True
    # At depth 0 return the node's stored rollout estimate instead of 0 (Algorithm 1 returns 0).
    value_at_depth_limit: bool = False
    # Batching: simulations descended per round (virtual visits keep them apart), whose
    # expansions go to the model as one jitted call. 1 is the plain sequential algorithm.
    batch_size: int = 16
    # A round with n < batch_size expansions is padded to the next power of two (one compile
    # per size); True always pads to batch_size: one compile, for models slow to compile.
    pad_to_batch_size: bool = False
    num_proposed_actions: int = 16  # K: actions asked of sample_actions per call (per node)
    # UCB on Q normalised per node to [0, 1] by the min and max Q of its evaluated children
    # (as MuZero / mctx normalise by min-max statistics), so ``exploration`` is in units of the
    # node's own Q spread, whatever the scale of the rewards. False: raw Q (Sunberg's PFT-DPW).
    normalize_q: bool = False
    # The root action a plan returns: "q" the highest Q (PFT-DPW, MCTS.jl), "visits" the most
    # completed simulations, ties broken by Q (the robust child; MuZero, mctx).
    final_action: str = "q"
    # A belief node is prepared (`BeliefModel.prepare`: NPT-DPW's encoder) just before its
    # ``prepare_at``-th expansion; until then it expands with the belief it was made with (for
    # NPT-DPW the q of its nearest prepared ancestor, without the pushes simulated since). 1:
    # before its first (every preset but lookahead_fast's 2 and lookahead_fast2's 3, and every sweep
    # before issue 37). 2 leaves the nodes that one simulation goes on from and none comes back to
    # unencoded: about 40% of the encoder calls of a 1 s lookahead plan.
    prepare_at: int = 1

    def __post_init__(self):
        if self.num_simulations is None and self.time_budget is None:
            raise ValueError("DPWConfig: set num_simulations or time_budget (both are None)")
        if self.num_simulations is not None and not (
            _is_int(self.num_simulations) and self.num_simulations >= 1
        ):
            _fail("num_simulations", "an int >= 1 or None", self.num_simulations)
        if self.time_budget is not None and not (
            _is_real(self.time_budget) and math.isfinite(self.time_budget) and self.time_budget > 0
        ):
            _fail("time_budget", "a number of seconds > 0 or None", self.time_budget)
        if not (_is_int(self.max_depth) and self.max_depth >= 1):
            _fail("max_depth", "an int >= 1", self.max_depth)
        if not (_is_real(self.discount) and 0.0 < self.discount <= 1.0):
            _fail("discount", "in (0, 1]", self.discount)
        if not (_is_real(self.exploration) and math.isfinite(self.exploration)
                and self.exploration >= 0):
            _fail("exploration", "a finite number >= 0", self.exploration)
        for name in ("k_action", "k_observation"):
            v = getattr(self, name)
            if not (_is_real(v) and math.isfinite(v) and v > 0):
                _fail(name, "a finite number > 0", v)
        for name in ("alpha_action", "alpha_observation"):
            v = getattr(self, name)
            if not (_is_real(v) and 0.0 <= v <= 1.0):
                _fail(name, "in [0, 1]", v)
        if self.final_action not in FINAL_ACTIONS:
            _fail("final_action", f"one of {FINAL_ACTIONS}", self.final_action)
        for name in ("action_widening", "merge_repeated_observations", "value_at_depth_limit",
                     "pad_to_batch_size", "normalize_q"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                _fail(name, "a bool", getattr(self, name))
        if not (_is_int(self.batch_size) and self.batch_size >= 1):
            _fail("batch_size", "an int >= 1", self.batch_size)
        if not (_is_int(self.num_proposed_actions) and self.num_proposed_actions >= 1):
            _fail("num_proposed_actions", "an int >= 1", self.num_proposed_actions)
        if not (_is_int(self.prepare_at) and self.prepare_at >= 1):
            _fail("prepare_at", "an int >= 1", self.prepare_at)

    def replace(self, **changes) -> "DPWConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class PlanResult:
    """What one plan returns. Root children are listed in the order they were added."""

    action: np.ndarray  # [A] the chosen root action (`DPWConfig.final_action`)
    action_index: int  # its index among the root children
    root_actions: np.ndarray  # [C, A] actions of the C root children
    root_q: np.ndarray  # [C] float64 Q(b0, a); nan for a child with no completed simulation
    root_n: np.ndarray  # [C] int64 N(b0, a), completed simulations through that child
    num_simulations: int  # simulations run and backed up (== root_n.sum())
    elapsed: float  # wall-clock seconds of the plan, setup included
    num_belief_nodes: int  # tree size: belief nodes (root included)
    num_action_nodes: int  # tree size: action nodes
    num_expansions: int  # (belief, action) pairs evaluated by the model (padding excluded)
    num_model_calls: int  # jitted model dispatches (step + proposal refills)
    model_time: float = 0.0  # seconds of `elapsed` spent in model calls (the rest is the tree)
    num_prepared: int = 0  # beliefs passed through the model's optional `prepare` (root included)
    tree: Any = None  # the `Tree` for inspection
    stats: "TreeStats | None" = None  # what the search built (`npdpw.search.dpw.tree_stats`)

    @property
    def q(self) -> float:
        """Q of the chosen action."""
        return float(self.root_q[self.action_index])

    def summary(self) -> dict:
        return {
            "num_simulations": self.num_simulations,
            "elapsed": self.elapsed,
            "num_belief_nodes": self.num_belief_nodes,
            "num_action_nodes": self.num_action_nodes,
            "num_expansions": self.num_expansions,
            "num_model_calls": self.num_model_calls,
            "model_time": self.model_time,
            "num_prepared": self.num_prepared,
            "q": self.q,
            **({} if self.stats is None else {"tree": self.stats.to_dict()}),
        }


class TreeStats(NamedTuple):
    """What a search built: how deep it looked and whether its nodes were ever revisited.

    Per-depth lists have ``max_depth + 1`` entries (depth 0 is the root). A belief node is
    *visited* when a simulation went on from it (chose an action there), *revisited* when at least
    two did; a tree whose action nodes make a new outcome on every visit has no visited node
    below the root (a one-level Monte Carlo), however many simulations it ran.
    """

    depth: int  # deepest belief node (root 0)
    nodes: list  # [max_depth + 1] belief nodes per depth
    visited: list  # [max_depth + 1] belief nodes with N(h) >= 1 per depth (the root: 1 once searched)
    revisited: list  # [max_depth + 1] belief nodes with N(h) >= 2 per depth
    root_actions: int  # |C(b0)|
    outcomes_root: float  # mean distinct outcome children per root action (0 with no root action)
    outcomes: float  # mean distinct outcome children over all action nodes with a child
    prepared: int  # beliefs passed through the model's `prepare` (NPT-DPW: encoder calls), root included

    @property
    def visited_below_root(self) -> int:
        """Belief nodes below the root that a simulation went on from."""
        return int(sum(self.visited[1:]))

    def to_dict(self) -> dict:
        d = self._asdict()
        d["outcomes_root"] = round(float(d["outcomes_root"]), 3)
        d["outcomes"] = round(float(d["outcomes"]), 3)
        return d
