"""The pushing POMDP for the search: NPT-DPW, PFT-DPW, the oracle and the simple baselines.

The problem (paper Section IV): a block at pose (x, y, yaw) on a `sim.tables.Table`; an action is
one push, a *world-frame* angle in [0, 2 pi) (the paper samples actions uniformly in world
coordinates); the models see the angle relative to the block, ``angle_wrap(action - yaw)``. With
models trained on the contact-offset action (``action_dim`` 2, issue 20) an action is (world
angle, offset [m]): the push line runs ``offset`` across itself from the block's centre
(`sim.push`), sampled uniform in [-f, f] x `sim.push.offset_bound` at the belief's yaw with f =
``PushProblem.offset_fraction``; the models read (relative angle, offset). The action's size
follows the models (`Models.action_dim`); angle-only models plan exactly as before. A push
observation is the new world pose, composed from the block-frame outcome (dx, dy, dyaw) a model
predicts (`sim.push.compose`). The reward of a transition is Eq. 1 at the new pose
(`Table.reward`); a belief is terminal when the block is off the table or in the goal.

Belief models (each implements `npdpw.search.BeliefModel`; ``params`` is the network):
  * `NPTBeliefModel` (NPT-DPW, Algorithm 1): the belief is the history. `NPTBelief` keeps the pose,
    up to H (angle, outcome) rows and q(z | history) from the PNP encoder, computed once per node
    (the search's ``prepare`` hook, just before the node's first expansion). A step samples one z
    from the cached q, one outcome from the decoder and appends the push to the history.
  * `pft_model` (PFT-DPW): a weighted particle set over (pose, COM) with the supervised model as
    generative model and likelihood (`npdpw.search.particles`), the same filter on real pushes.
    The oracle is the same model with one particle at the true COM; ``centred`` (the baseline of
    what a belief is worth) the same with one particle at the centred COM (0, 0), whatever the
    block: the search assuming a uniform block.
For an object family (`sim.config.FamilyConfig`) each trial has its own object: the agents
condition on its observable properties x (half extents) through ``params`` = `Conditioned(network,
x)`, and PFT-DPW's particles span every hidden value (COM, friction, mass) with a uniform prior
(`sim.objects.hidden_prior_box`). With one block, ``params`` is the bare network, as before.
Rollouts (Algorithm 1's Rollout at a new node) run ``rollout_depth`` pushes from the new belief
under the same model (NPT: with one z drawn from the child's q; PFT: from one sampled particle),
either greedy (the best of ``rollout_candidates`` random actions by predicted mean reward) or
uniformly random.

Agents (what the closed-loop experiment calls) share one small interface::

  agent = make_agent("npt", table, models, budget=1.0)     # or pft10/pft30/pft100/oracle/centred/greedy/random
  state = agent.reset(key, pose, true_com)                 # true_com is read by the oracle only
                                                           # (an object family: the object row [7])
  decision = agent.act(key, state)                         # Decision: action, offset, simulations, time
  state = agent.observe(key, state, decision.action, observed_pose, decision.offset)
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from npdpw import pnp as pnp_lib
from npdpw import supervised as sup_lib
from npdpw.search import DPWConfig, DPWPlanner, ParticleBeliefModel, ParticleFilterConfig, ParticleModel, PlanResult
from npdpw.search import particles as pf
from npdpw.search.base import Transition
from sim import objects as sim_objects
from sim.config import SimConfig, angle_wrap
from sim.push import block_frame_outcome, compose, offset_bound
from sim.tables import DISTANCE_WEIGHT, GOAL_REWARD, Table

TWO_PI = 2.0 * math.pi
ACTION_DIMS = pnp_lib.ACTION_DIMS  # (world angle,) as the paper; (world angle, contact offset [m]), issue 20
ROLLOUT_POLICIES = ("greedy", "random")
LEAF_VALUES = ("none", "euclidean", "geodesic")


# ----------------------------------------------------------------------------------------------
# The problem: geometry, reward, terminal test, rollouts.


@dataclasses.dataclass(frozen=True)
class PushProblem:
    """The static (hashable) part of the pushing POMDP shared by every belief model.

    Attributes:
      table: the table (start, goal, Eq. 1 reward).
      com_range: half extents (hx, hy) [m] of the box the COM lies in (the block's footprint).
      rollout_depth: pushes of the rollout estimate at a new node (0: value 0, as Algorithm 1's
        depth-0 return).
      rollout_policy: "greedy" (best of ``rollout_candidates`` random angles by the model's mean
        outcome) or "random" (uniform angle).
      rollout_candidates: angles scored per greedy rollout step.
      discount: gamma of the rollout return (the paper's 0.8; use the planner's).
      rollout_extra: None: every rollout runs ``rollout_depth`` pushes; k >= 0: the new node's
        remaining tree depth plus k pushes, at most ``rollout_depth`` (k = 0: Algorithm 1's
        ``Rollout(hao, d - 1)``, every return spans the tree's depth).
      leaf_value: the cost-to-go heuristic added where a rollout stops short of a terminal pose
        (`leaf`): "none" (Algorithm 1: the return of the rollout's pushes only), "euclidean" or
        "geodesic" (the Eq. 1 return of reaching the goal at ``leaf_speed``, over the straight or
        the within-table distance, `Table.geodesic_distance`). With a leaf value the greedy
        rollout policy also scores a candidate by reward + gamma * leaf value.
      leaf_speed: progress per push [m] the leaf heuristic assumes (> 0; the default block moves
        about 0.11 m per push).
      observed_start: PFT-DPW's filter update on a real push (`PFTAgent.observe`) widens the
        supervised likelihood by the observation noise of the pose the push started from
        (`start_noise_variance`): the models were trained on pushes from an exact start, but a
        closed-loop transition runs from one noisy observation to the next. False: the
        likelihood as trained (every sweep before issue 18).
      decoder_calibration: the PNP planners (NPT-DPW, its ablation, greedy) multiply the decoder's
        outcome sd by the factor fitted on closed-loop pushes and stored with the checkpoint
        (`npdpw.pnp.load_calibration`; `make_agent` applies it, `Models.pnp_std_scale`). False, or
        a checkpoint without one: the decoder as trained (every sweep before issue 18's fix).
      offset_fraction: f in [0, 1]: with 2-D actions a sampled offset is uniform in
        [-f, f] x `offset_bound` at the belief pose's yaw (``com_range`` as the block's half
        extents). 0.8, the data's (`sim.datagen --offset-fraction`): the models saw no offset beyond
        it, and 20% of the reach is the slack that keeps an offset planned at the observed yaw
        within the face at the true one (a yaw error under about 0.14 rad for a square block).
        Unused with 1-D actions.
      action_dim: 1: an action is a world angle [1] (the paper); 2: (world angle, offset [m])
        [2]. `make_agent` sets it from the models (`Models.action_dim`).
    """

    table: Table
    com_range: tuple[float, float] = (0.05, 0.05)
    rollout_depth: int = 3
    rollout_policy: str = "greedy"
    rollout_candidates: int = 8
    discount: float = 0.8
    rollout_extra: int | None = None
    leaf_value: str = "none"
    leaf_speed: float = 0.1
    observed_start: bool = False
    decoder_calibration: bool = False
    offset_fraction: float = 0.8
    action_dim: int = 1

    def __post_init__(self):
        if not isinstance(self.table, Table):
            raise TypeError(f"PushProblem.table must be a sim.tables.Table, got {type(self.table).__name__}")
        self.check_rollout(self.rollout_depth, self.rollout_policy, self.rollout_candidates, self.rollout_extra,
                           self.leaf_value, self.leaf_speed, self.observed_start, self.decoder_calibration,
                           self.offset_fraction)
        if self.action_dim not in ACTION_DIMS:
            raise ValueError(f"PushProblem.action_dim must be one of {ACTION_DIMS}, got {self.action_dim!r}")
        object.__setattr__(self, "leaf_speed", float(self.leaf_speed))
        object.__setattr__(self, "offset_fraction", float(self.offset_fraction))
        if not (0.0 < self.discount <= 1.0):
            raise ValueError(f"PushProblem.discount must be in (0, 1], got {self.discount!r}")
        object.__setattr__(self, "com_range", tuple(float(v) for v in self.com_range))

    @staticmethod
    def check_rollout(rollout_depth, rollout_policy, rollout_candidates, rollout_extra, leaf_value="none",
                      leaf_speed=0.1, observed_start=False, decoder_calibration=False, offset_fraction=0.8) -> None:
        """ValueError naming the first bad rollout field (the rollout keywords of `make_agent`)."""
        if not (isinstance(rollout_depth, int) and rollout_depth >= 0):
            raise ValueError(f"PushProblem.rollout_depth must be an int >= 0, got {rollout_depth!r}")
        if rollout_policy not in ROLLOUT_POLICIES:
            raise ValueError(f"PushProblem.rollout_policy must be one of {ROLLOUT_POLICIES}, got {rollout_policy!r}")
        if not (isinstance(rollout_candidates, int) and rollout_candidates >= 1):
            raise ValueError(f"PushProblem.rollout_candidates must be an int >= 1, got {rollout_candidates!r}")
        if rollout_extra is not None and not (isinstance(rollout_extra, int) and rollout_extra >= 0):
            raise ValueError(f"PushProblem.rollout_extra must be None or an int >= 0, got {rollout_extra!r}")
        if leaf_value not in LEAF_VALUES:
            raise ValueError(f"PushProblem.leaf_value must be one of {LEAF_VALUES}, got {leaf_value!r}")
        if not (isinstance(leaf_speed, (int, float)) and not isinstance(leaf_speed, bool)
                and math.isfinite(leaf_speed) and leaf_speed > 0):
            raise ValueError(f"PushProblem.leaf_speed must be a number of metres per push > 0, got {leaf_speed!r}")
        if not isinstance(observed_start, bool):
            raise ValueError(f"PushProblem.observed_start must be true or false, got {observed_start!r}")
        if not isinstance(decoder_calibration, bool):
            raise ValueError(f"PushProblem.decoder_calibration must be true or false, got {decoder_calibration!r}")
        if not (isinstance(offset_fraction, (int, float)) and not isinstance(offset_fraction, bool)
                and 0.0 <= offset_fraction <= 1.0):
            raise ValueError(f"PushProblem.offset_fraction must be a number in [0, 1] (of the contacted face's reach), "
                             f"got {offset_fraction!r}")

    def reward(self, pose: jax.Array) -> jax.Array:
        """Eq. 1 at poses [..., 3] -> [...]."""
        return self.table.reward(pose[..., :2])

    def terminal(self, pose: jax.Array) -> jax.Array:
        """[...] bool: off the table or in the goal, at poses [..., 3]."""
        xy = pose[..., :2]
        return ~self.table.on_table(xy) | self.table.in_goal(xy)

    def random_angles(self, key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
        """World push angles uniform in [0, 2 pi)."""
        return jax.random.uniform(key, shape, jnp.float32, 0.0, TWO_PI)

    def offset_bound(self, rel: jax.Array) -> jax.Array:
        """The contacted face's reach [...] at relative angles ``rel`` [...]: `sim.push.offset_bound`
        of the block's half extents ``com_range``."""
        return offset_bound(jnp.asarray(self.com_range, jnp.float32), rel)

    def random_actions(self, key: jax.Array, yaw: jax.Array, shape: tuple[int, ...]) -> jax.Array:
        """World actions [*shape, A] for a block at yaw ``yaw`` (broadcast against ``shape``).

        A = 1: ``random_angles(key, (*shape, 1))``, the paper's draw, bit for bit. A = 2: (angle
        uniform in [0, 2 pi), offset uniform in [-f, f] x `offset_bound` (angle - yaw)) with f =
        ``offset_fraction``, angle and offset from two keys split from ``key``.
        """
        if self.action_dim == 1:
            return self.random_angles(key, (*shape, 1))
        k_a, k_o = jax.random.split(key)
        angles = self.random_angles(k_a, shape)
        u = jax.random.uniform(k_o, shape, jnp.float32, -1.0, 1.0)
        offsets = self.offset_fraction * u * self.offset_bound(angles - yaw)  # the bound has period pi: no wrap
        return jnp.stack([angles, offsets], axis=-1)

    def leaf(self, pose: jax.Array) -> jax.Array:
        """Cost-to-go heuristic V(pose) at poses [..., 3] -> [...] (0 with ``leaf_value`` "none").

        The Eq. 1 return of a block that from here gains ``leaf_speed`` v per push towards the goal
        along the ``leaf_value`` distance g: n = max(g - goal radius, 0) / v pushes (continuous),
        V = GOAL gamma^max(n - 1, 0) - DIST sum_{k=1..n} gamma^(k-1) (g - v k). Eq. 1 stays the
        objective (every reward in the tree is Eq. 1); V only values the pushes after the horizon,
        so a pose across a hole is not near the goal (geodesic) and a fall forfeits the goal.
        """
        if self.leaf_value == "none":
            return jnp.zeros(pose.shape[:-1], jnp.float32)
        xy = pose[..., :2]
        g = self.table.geodesic_distance(xy) if self.leaf_value == "geodesic" else self.table.goal_distance(xy)
        v, gamma = self.leaf_speed, self.discount
        n = jnp.maximum(g - self.table.goal_radius, 0.0) / v
        if gamma < 1.0:
            gn = gamma ** n
            s0 = (1.0 - gn) / (1.0 - gamma)  # sum_{k=1..n} gamma^(k-1)
            s1 = (1.0 - (n + 1.0) * gn + n * gn * gamma) / (1.0 - gamma) ** 2  # sum k gamma^(k-1)
        else:
            s0, s1 = n, n * (n + 1.0) / 2.0
        goal = GOAL_REWARD * gamma ** jnp.maximum(n - 1.0, 0.0)
        return (goal - DISTANCE_WEIGHT * (g * s0 - v * s1)).astype(jnp.float32)

    def greedy_score(self, ahead: jax.Array) -> jax.Array:
        """What the greedy rollout policy maximises over candidate poses [..., 3] -> [...]: the
        Eq. 1 reward there, plus gamma `leaf` where the pose is not terminal (with a leaf value)."""
        score = self.reward(ahead)
        if self.leaf_value != "none":
            score = score + self.discount * jnp.where(self.terminal(ahead), 0.0, self.leaf(ahead))
        return score

    def rollout(self, key: jax.Array, pose: jax.Array, predict, steps=None) -> jax.Array:
        """Discounted return of ``steps`` (scalar int <= ``rollout_depth``; None: all) pushes from
        ``pose`` [3] (one belief, no batch); it stops at a terminal pose, and where it stops short
        of one it adds gamma^pushes `leaf` (pose).

        ``predict(pose [3], actions) -> Gaussian(mean [K, 3], std [K, 3])`` gives the model's
        block-frame outcomes of K pushes from ``pose``: world angles [K] (``action_dim`` 1) or
        world actions [K, 2] (angle, offset; `random_actions` at the pose's yaw). The greedy policy
        picks the action whose mean outcome has the best Eq. 1 reward (plus gamma `leaf` with a
        leaf value), then samples that outcome.
        """
        live0 = ~self.terminal(pose)
        if self.rollout_depth == 0:
            return jnp.where(live0, self.leaf(pose), 0.0)
        k = self.rollout_candidates if self.rollout_policy == "greedy" else 1
        use_leaf = self.leaf_value != "none"

        def body(carry, xs):
            pose, ret, disc, live = carry
            key, i = xs
            active = live if steps is None else live & (i < steps)
            k_a, k_o = jax.random.split(key)
            if self.action_dim == 1:
                g = predict(pose, self.random_angles(k_a, (k,)))
            else:
                g = predict(pose, self.random_actions(k_a, pose[2], (k,)))
            if k > 1:  # one-hot select (cheaper than a gather under vmap on CPU)
                score = self.greedy_score(compose(pose[None], g.mean))
                pick = jax.nn.one_hot(jnp.argmax(score), k, dtype=g.mean.dtype)
                mean, std = pick @ g.mean, pick @ g.std
            else:
                mean, std = g.mean[0], g.std[0]
            new = compose(pose, mean + std * jax.random.normal(k_o, mean.shape, mean.dtype))
            ret = ret + jnp.where(active, disc * self.reward(new), 0.0)
            live = jnp.where(active, ~self.terminal(new), live)
            pose = jnp.where(active, new, pose)
            disc = jnp.where(active, disc * self.discount, disc)
            return (pose, ret, disc, live), None

        init = (pose, jnp.zeros((), jnp.float32), jnp.ones((), jnp.float32), live0)
        xs = (jax.random.split(key, self.rollout_depth), jnp.arange(self.rollout_depth))
        (end, ret, disc, live), _ = jax.lax.scan(body, init, xs, unroll=True)
        if use_leaf:  # where the rollout stopped short of a terminal pose: + gamma^pushes V(end)
            ret = ret + jnp.where(live, disc * self.leaf(end), 0.0)
        return ret


# ----------------------------------------------------------------------------------------------
# Planner params: a network, or a network and the observable properties x of one object.


class Conditioned(NamedTuple):
    """A network and the observable properties x [P] of the object planned for (an object family).

    The planners' ``params`` when objects differ; x is a leaf, so a new object does not recompile.
    """

    net: Any  # PNPInference or SupervisedInference
    properties: jax.Array  # [P]


def split_params(params) -> tuple[Any, jax.Array | None]:
    """(network, properties [P] or None: the training mean) of a bare network or `Conditioned`."""
    if isinstance(params, Conditioned):
        return params.net, params.properties
    return params, None


def _rows(x: jax.Array | None, b: int) -> jax.Array | None:
    """Properties [P] as [b, P] (None stays None)."""
    return None if x is None else jnp.broadcast_to(x, (b, x.shape[-1]))


def object_properties(sim: SimConfig, true_object) -> jax.Array | None:
    """The observable properties x [3] (half extents) of a trial's object row [7] for a family
    config; None (the training mean) for a single block."""
    if sim.family is None:
        return None
    row = np.ravel(np.asarray(true_object, np.float64)) if true_object is not None else None
    if row is None or row.shape != (sim_objects.OBJECT_DIM,):
        raise ValueError(f"an object family's agents need the trial's object row [{sim_objects.OBJECT_DIM}] "
                         f"(sim.objects), got {None if row is None else row.shape}")
    return jnp.asarray(row[sim_objects.PROPERTIES], jnp.float32)


def conditioned(net, properties):
    """`Conditioned(net, properties)`, or the bare network when properties is None."""
    return net if properties is None else Conditioned(net, properties)


def relative_actions(actions: jax.Array, yaw: jax.Array) -> jax.Array:
    """What the models read of world actions [..., 2] (angle, offset) at yaws [...]: (relative
    angle ``angle_wrap(angle - yaw)``, offset) [..., 2]. (Angle-only actions keep their own,
    older expression at each call site, so their computation is unchanged.)"""
    return jnp.stack([angle_wrap(actions[..., 0] - yaw), actions[..., 1]], axis=-1)


def _action_dim(model) -> int:
    """``action_dim`` of a network or a `Conditioned` one."""
    return split_params(model)[0].config.action_dim


def _offset_arg(action_dim: int, offset) -> float | None:
    """The offset an observed push passes on: None for angle-only actions (ValueError if it is not
    0: an angle-only model cannot read it), a float for 2-D ones."""
    if action_dim == 1:
        if offset is not None and float(offset) != 0.0:
            raise ValueError(f"an angle-only planner (action_dim 1) was given a push with offset {float(offset):g} m; "
                             "its models read the angle only (train them with train.py --preset offset)")
        return None
    return 0.0 if offset is None else float(offset)


# ----------------------------------------------------------------------------------------------
# NPT-DPW: the belief is the history, q(z | history) cached per node.


class NPTBelief(NamedTuple):
    """One NPT-DPW belief (a batch adds a leading [B] axis to every field).

    ``history`` rows are (relative angle, dx, dy, dyaw) as the PNP reads them (`npdpw.pnp`), or
    (relative angle, offset, dx, dy, dyaw) for a PNP with ``action_dim`` 2 (`npdpw.pnp.history_dim`).
    """

    pose: jax.Array  # [3] world pose (x, y, yaw) of the block
    history: jax.Array  # [H, 4 or 5] pushes so far (the first H; rows past the mask are zeros)
    mask: jax.Array  # [H] bool real rows
    z_mean: jax.Array  # [Z] q(z | history) from the PNP encoder, cached at node creation
    z_std: jax.Array  # [Z]


def _append(history: jax.Array, mask: jax.Array, row: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Write ``row`` [R] at the first free slot of one history [H, R] (dropped when it is full)."""
    slot = jnp.arange(mask.shape[0]) == jnp.sum(mask)
    return jnp.where(slot[:, None], row[None], history), mask | slot


def empty_belief(pnp: pnp_lib.PNPInference, pose, capacity: int) -> NPTBelief:
    """An `NPTBelief` at ``pose`` [3] with no pushes yet and room for ``capacity`` of them (rows of
    `npdpw.pnp.history_dim` of the PNP's ``action_dim``: 4, or 5 with the offset)."""
    rows = pnp_lib.history_dim(_action_dim(pnp))
    return npt_belief(pnp, jnp.asarray(pose, jnp.float32), jnp.zeros((capacity, rows), jnp.float32),
                      jnp.zeros((capacity,), bool))


@jax.jit
def npt_belief(pnp: pnp_lib.PNPInference, pose: jax.Array, history: jax.Array, mask: jax.Array) -> NPTBelief:
    """An `NPTBelief` from a pose [3] and a history [H, 4 or 5] with mask [H] (encodes q(z | history));
    ``pnp`` is a `PNPInference` or a `Conditioned` one."""
    net, x = split_params(pnp)
    q = pnp_lib.encode(net, history[None], mask[None], _rows(x, 1))
    return NPTBelief(jnp.asarray(pose, jnp.float32), jnp.asarray(history, jnp.float32), jnp.asarray(mask, bool),
                     q.mean[0], q.std[0])


@dataclasses.dataclass(frozen=True)
class NPTBeliefModel:
    """`npdpw.search.BeliefModel` of NPT-DPW (Algorithm 1); ``params`` is a `PNPInference`.

    ``prepare`` encodes q(z | history) into a node's belief; the search runs it once per node,
    just before the node's first expansion, so leaves (most nodes) never pay for the encoder.
    ``step`` draws one z from the parent's cached q, one outcome from the decoder, appends the
    push to the history, and rolls out with the same z. The PNP must not have a deterministic
    path (the step uses z alone, as Algorithm 1). Actions are world angles [B, 1], or (angle,
    offset) [B, 2] with ``problem.action_dim`` 2 (the PNP's ``action_dim``).
    """

    problem: PushProblem

    def prepare(self, pnp, belief: NPTBelief) -> NPTBelief:
        """B beliefs -> the same with q(z | history) from the encoder (leaves [B, ...])."""
        net, x = split_params(pnp)
        q = pnp_lib.encode(net, belief.history, belief.mask, _rows(x, belief.history.shape[0]))
        return belief._replace(z_mean=q.mean, z_std=q.std)

    def step(self, pnp, key, belief: NPTBelief, action, depth=None) -> Transition:
        """B prepared beliefs (leaves [B, ...]), actions [B, A] (world angle[, offset]), remaining
        depths [B] of the new beliefs (None: 0) -> `Transition` (observation [B, 3]: the new pose).
        The child's q is the parent's until it is prepared."""
        net, x = split_params(pnp)
        if net.config.deterministic_path:
            raise ValueError("NPT-DPW needs a PNP without a deterministic path")
        b = action.shape[0]
        k_z, k_o, k_r = jax.random.split(key, 3)
        z = belief.z_mean + belief.z_std * jax.random.normal(k_z, belief.z_mean.shape)  # one z ~ q(z | h)
        rel = angle_wrap(action[:, 0] - belief.pose[:, 2])
        act = rel[:, None] if self.problem.action_dim == 1 else jnp.concatenate([rel[:, None], action[:, 1:]], axis=1)
        outcome = pnp_lib.decode(net, z, act, _rows(x, b)).sample(k_o)  # o ~ p(o | a, z)
        pose = compose(belief.pose, outcome)
        row = jnp.concatenate([act, outcome], axis=1)
        history, mask = jax.vmap(_append)(belief.history, belief.mask, row)
        new = belief._replace(pose=pose, history=history, mask=mask)
        steps = pf.rollout_steps(self.problem.rollout_depth, self.problem.rollout_extra, depth, b)
        value = jax.vmap(self._rollout, in_axes=(None, 0, 0, 0, 0))(pnp, jax.random.split(k_r, b), z, pose, steps)
        return Transition(pose, self.problem.reward(pose), new, self.problem.terminal(pose), value)

    def sample_actions(self, pnp, key, belief: NPTBelief, num: int):
        """[B, num, A] actions: world angles uniform in [0, 2 pi) (the paper's action sampling), with
        offsets uniform in the face's reach at each belief's yaw for A = 2 (`PushProblem.random_actions`)."""
        return self.problem.random_actions(key, belief.pose[:, 2:3], (belief.pose.shape[0], num))

    def _rollout(self, pnp, key, z, pose, steps):
        """Rollout of ``steps`` pushes from one pose [3] with latent z [Z] (the sample that
        generated the push)."""

        net, x = split_params(pnp)

        def predict(pose, actions):  # world angles [K], or actions [K, 2]
            if self.problem.action_dim == 1:
                rel = angle_wrap(actions - pose[2])[None, :, None]
            else:
                rel = relative_actions(actions, pose[2])[None]
            g = pnp_lib.decode_targets(net, z[None, None], rel, _rows(x, 1))
            return pnp_lib.Gaussian(g.mean[0, 0], g.std[0, 0])

        return self.problem.rollout(key, pose, predict, steps)


@dataclasses.dataclass(frozen=True)
class NPTRootBeliefModel(NPTBeliefModel):
    """NPT-DPW without the in-tree belief update: every node keeps the root's q(z | history) (no
    ``prepare``, so the encoder never runs in the tree), while the history still grows. The
    ablation of what q(z | h + simulated outcomes) is worth (planner ``nptroot``)."""

    prepare = None


# ----------------------------------------------------------------------------------------------
# PFT-DPW and the oracle: particles over (pose, COM), supervised model.


def _sup_predict(sup, com, rel):
    """p(o | a, x, com) for one hidden vector [H] (the COM, or COM, friction, mass) and relative
    angles [K] (or relative actions [K, 2]: angle, offset) -> Gaussian [K, 3]; ``sup`` is a
    `SupervisedInference` or a `Conditioned` one."""
    net, x = split_params(sup)
    return sup_lib.predict(net, com[None], rel[:, None] if rel.ndim == 1 else rel, x)


def _model_action(problem: PushProblem, a: jax.Array, yaw: jax.Array) -> jax.Array:
    """The models' input [1] or [1, 2] of one world action ``a`` [A] at ``yaw``: the relative angle
    [1] (``action_dim`` 1, `_sup_predict` adds the action axis) or (relative angle, offset) [1, 2]."""
    return angle_wrap(a[0] - yaw)[None] if problem.action_dim == 1 else relative_actions(a[None], yaw)


def pft_model(problem: PushProblem) -> ParticleModel:
    """The `ParticleModel` of PFT-DPW: state (x, y, yaw, com_x, com_y), params a `SupervisedInference`.

    The observed pose fixes a particle's pose (``propagate``); its COM never changes, and its weight
    is the supervised likelihood of the block-frame outcome the observation implies. Actions are
    [A]: a world angle, or (world angle, offset) with ``problem.action_dim`` 2; every particle of
    a belief is at the same pose, so proposals take the first particle's yaw.
    """
    return _pft_model(problem)


@functools.lru_cache(maxsize=None)
def _pft_model(problem: PushProblem) -> ParticleModel:
    def generate(sup, key, s, a):
        out = _sup_predict(sup, s[3:], _model_action(problem, a, s[2])).sample(key)[0]
        pose = compose(s[:3], out)
        return jnp.concatenate([pose, s[3:]]), pose

    def log_likelihood(sup, s, a, s2, o):
        act = _model_action(problem, a, s[2])
        return _sup_predict(sup, s[3:], act).log_prob(block_frame_outcome(s[:3], o)[None])[0]

    def propagate(sup, key, s, a, o):
        return jnp.concatenate([o.astype(s.dtype), s[3:]])

    def reward(sup, s, a, s2):
        return problem.reward(s2[:3])

    def is_terminal(sup, s):
        return problem.terminal(s[:3])

    def sample_action(sup, key, belief):
        return problem.random_actions(key, belief.particles[0, 2], ())

    def rollout_action(sup, key, s):
        if problem.rollout_policy == "random" or problem.rollout_candidates == 1:
            return problem.random_actions(key, s[2], ())
        if problem.action_dim == 1:
            angles = problem.random_angles(key, (problem.rollout_candidates,))
            mean = _sup_predict(sup, s[3:], angle_wrap(angles - s[2])).mean
            return angles[jnp.argmax(problem.greedy_score(compose(s[None, :3], mean)))][None]
        actions = problem.random_actions(key, s[2], (problem.rollout_candidates,))  # [K, 2]
        mean = _sup_predict(sup, s[3:], relative_actions(actions, s[2])).mean
        return actions[jnp.argmax(problem.greedy_score(compose(s[None, :3], mean)))]

    def leaf_value(sup, s):
        return problem.leaf(s[:3])

    return ParticleModel(generate, log_likelihood, reward, sample_action, is_terminal, propagate, rollout_action,
                         leaf_value if problem.leaf_value != "none" else None)


def start_noise_variance(mean: jax.Array, dmean: jax.Array, obs_xy_std: float, obs_yaw_std: float) -> jax.Array:
    """The outcome variance [..., 3] a noisy *start* observation adds, to first order.

    A closed-loop transition is scored as o' = block_frame_outcome(start + (e, eta), end) at the
    relative angle r' = r - eta, where (e [2], eta) ~ N(0, diag(sx^2, sx^2, sy^2)) is the start
    pose's observation noise, while the models learnt o = block_frame_outcome(start, end) from an
    exact start. With R(-eta) ~ I + eta [[0, 1], [-1, 0]] and mu(r - eta) ~ mu(r) - eta mu'(r):

        o' - mu(r')  ~  (o - mu(r)) - (R(-yaw) e, 0) + eta g,   g = (mu_dy + mu'_dx, -mu_dx + mu'_dy, -1 + mu'_dyaw)

    so the variance gains sx^2 in dx and dy and sy^2 g^2 per component. ``mean`` [..., 3] is the
    predicted mean at the observed angle, ``dmean`` [..., 3] its derivative in the relative angle
    (numpy arrays give a numpy result, in their precision). Dropped: the covariances (a diagonal Gaussian cannot hold them), second-order terms, and the
    change of the predicted sd with the angle. Checked against a Monte Carlo of the noisy start in
    `tests/test_calibration.py`; on 38,704 closed-loop transitions of committed sweeps it brings
    the supervised model at the true COM from 66.9 / 65.0 / 68.1% of outcomes within 1 sd (dx, dy,
    dyaw) to 69.1 / 67.2 / 68.6%, and within 2 sd from 94.1-95.0% to 95.2-95.3%
    (`benchmarks/bench_calibration.py`).
    """
    xp = np if isinstance(mean, np.ndarray) and isinstance(dmean, np.ndarray) else jnp  # numpy in, numpy out
    g = xp.stack([mean[..., 1] + dmean[..., 0], -mean[..., 0] + dmean[..., 1], -1.0 + dmean[..., 2]], axis=-1)
    return xp.asarray([obs_xy_std ** 2, obs_xy_std ** 2, 0.0], mean.dtype) + obs_yaw_std ** 2 * g * g


@functools.lru_cache(maxsize=None)
def pft_observation_model(problem: PushProblem, obs_xy_std: float, obs_yaw_std: float) -> ParticleModel:
    """`pft_model` whose likelihood is that of a real, closed-loop transition: the supervised
    Gaussian widened by the start pose's observation noise (`start_noise_variance`). PFT-DPW's
    update on a real push uses it (``PushProblem.observed_start``); the tree keeps `pft_model`,
    whose simulated pushes start from the particle's exact pose. With 2-D actions the derivative
    is in the relative angle only, at the commanded offset: the start's yaw noise turns the push's
    angle in the block frame, while the offset is commanded across the push line from the
    observed centre, whose position noise (1 mm) the dx, dy terms already count."""

    def log_likelihood(sup, s, a, s2, o):
        rel = angle_wrap(a[0] - s[2])
        if problem.action_dim == 1:
            def predict(r):
                return _sup_predict(sup, s[3:], r[None])
        else:
            def predict(r):
                return _sup_predict(sup, s[3:], jnp.stack([r, a[1]])[None])
        # one prediction and its derivative in the relative angle (only the mean's is used)
        pred, dpred = jax.jvp(predict, (rel,), (jnp.ones_like(rel),))
        mean, std = pred.mean[0], pred.std[0]
        var = std * std + start_noise_variance(mean, dpred.mean[0], obs_xy_std, obs_yaw_std)
        return pnp_lib.Gaussian(mean, jnp.sqrt(var)).log_prob(block_frame_outcome(s[:3], o))

    return dataclasses.replace(pft_model(problem), log_likelihood=log_likelihood)


def pft_belief_model(problem: PushProblem, filter_config: ParticleFilterConfig = ParticleFilterConfig()) -> ParticleBeliefModel:
    """`ParticleBeliefModel` for PFT-DPW and the oracle (hashable: one compilation per problem)."""
    return ParticleBeliefModel(pft_model(problem), filter_config, problem.rollout_depth, problem.discount,
                               problem.rollout_extra)


def particle_states(pose: jax.Array, coms: jax.Array) -> jax.Array:
    """[P, 3 + H] particle states from one pose [3] and P hidden vectors [P, H] (COMs: H = 2)."""
    coms = jnp.asarray(coms, jnp.float32)
    return jnp.concatenate([jnp.broadcast_to(jnp.asarray(pose, jnp.float32), (coms.shape[0], 3)), coms], axis=1)


def uniform_coms(key: jax.Array, n: int, com_range: tuple[float, float]) -> jax.Array:
    """[n, 2] COMs uniform in the footprint box [-hx, hx] x [-hy, hy]."""
    return jax.random.uniform(key, (n, 2), jnp.float32, -1.0, 1.0) * jnp.asarray(com_range, jnp.float32)


def uniform_hidden(key: jax.Array, n: int, sim: SimConfig, properties) -> jax.Array:
    """[n, 4] hidden vectors (COM, friction, mass) uniform in the family's prior box for an object
    with half extents ``properties`` [3] (`sim.objects.hidden_prior_box`)."""
    lo, hi = (jnp.asarray(v, jnp.float32) for v in sim_objects.hidden_prior_box(sim, np.asarray(properties)))
    return lo + (hi - lo) * jax.random.uniform(key, (n, lo.shape[0]), jnp.float32)


# ----------------------------------------------------------------------------------------------
# Models bundle.


class Models(NamedTuple):
    """Trained models and the simulator config of the data they were trained on."""

    pnp: pnp_lib.PNPInference | None  # as trained; `make_agent` applies pnp_std_scale
    sup: sup_lib.SupervisedInference | None
    sim: SimConfig
    pnp_std_scale: tuple[float, float, float] | None = None  # the run's decoder calibration, if any

    @property
    def action_dim(self) -> int:
        """The push action the models read: 1 (angle) or 2 (angle, offset; issue 20). ValueError
        when the PNP and the supervised model read different ones."""
        dims = sorted({m.config.action_dim for m in (self.pnp, self.sup) if m is not None})
        if len(dims) > 1:
            raise ValueError(f"the run's PNP and supervised models read different push actions (action_dim "
                             f"{self.pnp.config.action_dim} and {self.sup.config.action_dim}); train both on one dataset")
        return dims[0] if dims else 1

    def planner_pnp(self, problem: "PushProblem") -> pnp_lib.PNPInference | None:
        """The PNP a planner on ``problem`` uses: with the decoder sd factor where
        ``problem.decoder_calibration`` is set and the run has one."""
        if self.pnp is None or not problem.decoder_calibration:
            return self.pnp
        return pnp_lib.with_std_scale(self.pnp, self.pnp_std_scale)


def load_models(run: str | os.PathLike) -> Models:
    """The PNP, supervised model and training `SimConfig` of a training run folder (train.py's output).

    Raises `npdpw.checkpoint.CheckpointError` (missing or mismatched files).
    """
    from npdpw.checkpoint import CheckpointError, load_run_split

    data_cfg, _, _ = load_run_split(str(run))
    try:
        sim_cfg = SimConfig.from_dict(data_cfg["sim_config"]["sim"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{run}: data_config.json has no readable sim config ({e})") from None
    return Models(pnp_lib.load_pnp(run), sup_lib.load_supervised(run), sim_cfg, pnp_lib.load_calibration(run))


# ----------------------------------------------------------------------------------------------
# Agents: what a closed-loop episode calls.


class Decision(NamedTuple):
    """One planned push."""

    action: float  # world push angle [rad]
    num_simulations: int  # search simulations run (0 for the baselines without search)
    elapsed: float  # planning wall-clock seconds
    plan: PlanResult | None = None  # the search's result (None for the baselines)
    offset: float = 0.0  # commanded contact offset [m] (`sim.push`); 0 for angle-only planners


def _decision(action, num_simulations: int, elapsed: float, plan: PlanResult | None = None) -> Decision:
    """A `Decision` from a planned action [A] (world angle[, offset]) or a scalar angle."""
    a = np.ravel(np.asarray(action))
    return Decision(float(a[0]), num_simulations, elapsed, plan, float(a[1]) if a.shape[0] > 1 else 0.0)


# The planners draw their randomness from XLA's RngBitGenerator ("unsafe_rbg") instead of the
# default threefry: on this CPU a batch-1 expansion call drops from about 0.8 to 0.3 ms, because
# threefry's many small kernels dominate a call that small. The statistical quality is fine for
# Monte Carlo search; "unsafe" refers to weaker split/fold_in independence guarantees.
PLANNER_KEY_IMPL = "unsafe_rbg"


def planner_key(key) -> jax.Array:
    """A `PLANNER_KEY_IMPL` key derived from any jax key (typed or raw uint32[2]); None gives key 0."""
    if key is None:
        key = jax.random.key(0)
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if str(jax.random.key_impl(key)) == PLANNER_KEY_IMPL:
            return key
        key = jax.random.key_data(key)
    data = jnp.ravel(jnp.asarray(key, jnp.uint32))
    data = jnp.concatenate([data, data ^ jnp.uint32(0x9E3779B9)])[:4]
    return jax.random.wrap_key_data(jnp.pad(data, (0, 4 - data.shape[0])), impl=PLANNER_KEY_IMPL)


def _planner_config(dpw: DPWConfig | None, budget: float | None) -> DPWConfig:
    dpw = dpw if dpw is not None else DEFAULT_DPW
    if budget is not None:
        dpw = dpw.replace(time_budget=float(budget), num_simulations=None)
    return dpw


# Search settings of the pushing planners, two named sets (`SEARCH_PRESETS`), each a `DPWConfig`
# and the rollout keywords of `make_agent` (`PushProblem` fields).
#
# "alg1": the paper's Algorithm 1 (depth 3, gamma 0.8, a rollout to the depth limit and nothing
# after it) with the rest tuned in closed loop on seed 1 (issue 10; README "Search settings,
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
                    offset_fraction=0.8)
# observed_start (issue 18): both presets widen PFT-DPW's closed-loop likelihood by the start
# pose's observation noise; sweeps before issue 18 ran without (``--search observed_start=false``).
# decoder_calibration (issue 18): both presets widen the PNP decoder's sd by the checkpoint's
# closed-loop factor (checkpoints/default: 1.07 / 1.10 / 1.08, fitted on seed 1's sweeps);
# sweeps before ran without (``--search decoder_calibration=false``).
# offset_fraction (issue 20): the share of the face's reach 2-D actions sample offsets in (the
# offset data's 0.8); angle-only planners do not read it.
# "lookahead" (issue 17; tuned on seed 1, judged on seeds 0 and 2, README "A planner that looks
# further"): the same search with a table-aware cost-to-go where a rollout stops (the geodesic
# leaf value, `PushProblem.leaf`), which the search also returns at its depth limit; a 5-push
# tree with 2 N^0.25 outcomes per action node, so that belief nodes are revisited and NPT-DPW's
# in-tree belief q(z | h + simulated pushes) is used; the rollout spans the tree's depth.
LOOKAHEAD_DPW = ALG1_DPW.replace(max_depth=5, k_observation=2.0, alpha_observation=0.25, value_at_depth_limit=True)
LOOKAHEAD_ROLLOUT = {**ALG1_ROLLOUT, "rollout_depth": 5, "leaf_value": "geodesic"}
SEARCH_PRESETS: dict[str, tuple[DPWConfig, dict[str, Any]]] = {
    "alg1": (ALG1_DPW, ALG1_ROLLOUT), "lookahead": (LOOKAHEAD_DPW, LOOKAHEAD_ROLLOUT)}
DEFAULT_SEARCH = "lookahead"  # what `make_agent` and `search_settings` give without a preset
DEFAULT_DPW, DEFAULT_ROLLOUT = SEARCH_PRESETS[DEFAULT_SEARCH]


def use_sync_dispatch() -> None:
    """Run jitted calls synchronously on the CPU (``jax_cpu_enable_async_dispatch=False``).

    The search blocks on every model call, so JAX's asynchronous CPU dispatch only adds a thread
    hand-off: turning it off doubles batch-1 throughput here (NPT-DPW 570 -> 1,140 simulations in
    1 s). A process-wide JAX setting: the CLIs call it; call it yourself before planning.
    """
    jax.config.update("jax_cpu_enable_async_dispatch", False)


class NPTAgent:
    """NPT-DPW: MCTS-DPW with the PNP history belief. Keeps the first ``max_history`` real pushes."""

    name = "npt"

    def __init__(self, problem: PushProblem, pnp: pnp_lib.PNPInference, dpw: DPWConfig | None = None,
                 budget: float | None = None, max_history: int = 10, sim: SimConfig | None = None,
                 update_in_tree: bool = True):
        if max_history < 1:
            raise ValueError(f"max_history must be >= 1, got {max_history}")
        self.problem, self.pnp, self.max_history = problem, pnp, int(max_history)
        self.sim = sim or SimConfig()
        self.params = pnp  # Conditioned on the trial's object for a family (reset)
        self.config = _planner_config(dpw, budget)
        self.capacity = self.max_history + self.config.max_depth  # real pushes + the tree's own
        model = NPTBeliefModel(problem) if update_in_tree else NPTRootBeliefModel(problem)
        self.planner = DPWPlanner(model, self.config)
        if not update_in_tree:
            self.name = "nptroot"
        self._compiled = False

    def reset(self, key, pose, true_com=None) -> NPTBelief:
        self.params = conditioned(self.pnp, object_properties(self.sim, true_com))
        belief = empty_belief(self.params, pose, self.capacity)
        if not self._compiled:
            self.planner.compile(self.params, belief, planner_key(None))
            self._compiled = True
        return belief

    @property
    def action_dim(self) -> int:
        return self.problem.action_dim

    def act(self, key, belief: NPTBelief) -> Decision:
        res = self.planner.plan(self.params, planner_key(key), belief)
        return _decision(res.action, res.num_simulations, res.elapsed, res)

    def observe(self, key, belief: NPTBelief, action: float, pose, offset: float = 0.0) -> NPTBelief:
        """Add the real push (if fewer than ``max_history`` are kept) and move to the observed pose."""
        return npt_observe(self.params, belief, action, pose, self.max_history, offset)


def npt_observe(pnp, belief: NPTBelief, action: float, pose, max_history: int, offset: float | None = None) -> NPTBelief:
    """The history belief after a real push: kept if fewer than ``max_history`` are, then re-encoded.
    ``offset`` [m]: the push's commanded offset, read by a PNP with ``action_dim`` 2 (None: 0);
    an angle-only PNP refuses a non-zero one."""
    off = _offset_arg(_action_dim(pnp), offset)
    return _npt_observe(pnp, belief, jnp.float32(action), jnp.asarray(pose, jnp.float32), max_history,
                        None if off is None else jnp.float32(off))


@functools.partial(jax.jit, static_argnames="max_history")
def _npt_observe(pnp, belief: NPTBelief, action, pose, max_history: int, offset=None) -> NPTBelief:
    rel = angle_wrap(action - belief.pose[2])
    act = rel[None] if offset is None else jnp.stack([rel, offset])
    row = jnp.concatenate([act, block_frame_outcome(belief.pose, pose)])
    keep = jnp.sum(belief.mask) < max_history
    history, mask = _append(belief.history, belief.mask, row)
    history = jnp.where(keep, history, belief.history)
    mask = jnp.where(keep, mask, belief.mask)
    return npt_belief(pnp, pose, history, mask)


class PFTAgent:
    """PFT-DPW with ``num_particles`` COM particles (or the oracle: one particle at the true COM;
    or ``centred``: one particle at the centred COM (0, 0) whatever the true one, the search that
    assumes a uniform block; for an object family COM 0 and the prior's mid friction and mass).

    Between plans the belief is compacted to the active particles, rounded up to a power of four
    (each size compiles once per table: at most 5 sizes for 100 particles), so switched-off
    particles stop costing compute.
    """

    def __init__(self, problem: PushProblem, sup: sup_lib.SupervisedInference, num_particles: int = 100,
                 dpw: DPWConfig | None = None, budget: float | None = None,
                 filter_config: ParticleFilterConfig = ParticleFilterConfig(), oracle: bool = False,
                 compact: bool = True, sim: SimConfig | None = None, centred: bool = False):
        if num_particles < 1:
            raise ValueError(f"num_particles must be >= 1, got {num_particles}")
        if oracle and centred:
            raise ValueError("a PFTAgent is the oracle (the true COM) or centred (COM 0), not both")
        self.problem, self.sup = problem, sup
        self.sim = sim or SimConfig()
        self.params = sup  # Conditioned on the trial's object for a family (reset)
        self.num_particles = 1 if oracle or centred else int(num_particles)
        self.oracle, self.centred, self.compact = oracle, centred, compact
        self.filter_config = filter_config
        self.config = _planner_config(dpw, budget)
        self.belief_model = pft_belief_model(problem, filter_config)
        noise = self.sim.noise
        self.observation_model = (pft_observation_model(problem, float(noise.obs_xy_std), float(noise.obs_yaw_std))
                                  if problem.observed_start else self.belief_model.model)  # the real push's likelihood
        self.planner = DPWPlanner(self.belief_model, self.config)
        self.name = "oracle" if oracle else "centred" if centred else f"pft{self.num_particles}"
        self._compiled: set[int] = set()

    @property
    def action_dim(self) -> int:
        return self.problem.action_dim

    def reset(self, key, pose, true_com=None) -> pf.ParticleBelief:
        x = object_properties(self.sim, true_com)
        self.params = conditioned(self.sup, x)
        if self.oracle:
            if true_com is None:
                raise ValueError("the oracle needs the true COM")
            hidden = np.ravel(np.asarray(true_com, np.float64))
            coms = jnp.asarray(hidden if x is None else hidden[sim_objects.HIDDEN], jnp.float32).reshape(1, -1)
        elif self.centred:  # a uniform block: COM (0, 0); a family's friction and mass at the prior's middle
            coms = jnp.zeros((1, 2), jnp.float32)
            if x is not None:
                lo, hi = sim_objects.hidden_prior_box(self.sim, np.asarray(x))
                mid = 0.5 * (lo + hi)
                mid[:2] = 0.0
                coms = jnp.asarray(mid, jnp.float32).reshape(1, -1)
        elif x is not None:
            coms = uniform_hidden(key, self.num_particles, self.sim, x)
        else:
            coms = uniform_coms(key, self.num_particles, self.problem.com_range)
        return self._ready(pf.init(particle_states(pose, coms)))

    def _ready(self, belief: pf.ParticleBelief) -> pf.ParticleBelief:
        if self.compact:
            n = int(pf.num_active(belief))
            size = min(belief.particles.shape[0], 4 ** max(0, math.ceil(math.log(max(n, 1), 4) - 1e-9)))
            if size < belief.particles.shape[0]:
                belief = pf.compact(belief, size)
        size = belief.particles.shape[0]
        if size not in self._compiled:
            self.planner.compile(self.params, belief, planner_key(None))
            self._compiled.add(size)
        return belief

    def act(self, key, belief: pf.ParticleBelief) -> Decision:
        res = self.planner.plan(self.params, planner_key(key), belief)
        return _decision(res.action, res.num_simulations, res.elapsed, res)

    def observe(self, key, belief: pf.ParticleBelief, action: float, pose, offset: float = 0.0) -> pf.ParticleBelief:
        """The filter update on the real push (world angle ``action``, commanded ``offset`` [m] with
        2-D actions): every particle moves to the observed pose, reweighted."""
        off = _offset_arg(self.problem.action_dim, offset)
        a = [action] if off is None else [action, off]
        new = pf.update(self.params, key, belief, jnp.asarray(a, jnp.float32), jnp.asarray(pose, jnp.float32),
                        model=self.observation_model, config=self.filter_config)
        return self._ready(new)


class RandomAgent:
    """Uniformly random world push angles: the floor of the comparison (with 2-D actions each with
    an offset uniform in [-f, f] x the face's reach at the pose's yaw, drawn after the angle)."""

    name = "random"

    def __init__(self, problem: PushProblem):
        self.problem = problem
        self._rng = np.random.default_rng(0)

    @property
    def action_dim(self) -> int:
        return self.problem.action_dim

    def reset(self, key, pose, true_com=None):
        seed = 0 if key is None else int(np.asarray(jax.random.key_data(planner_key(key))).view(np.uint32)[1])
        self._rng = np.random.default_rng(seed)  # numpy: nothing to compile inside the clock
        return np.asarray(pose, np.float32)

    def act(self, key, pose) -> Decision:
        t0 = time.perf_counter()
        a = float(self._rng.uniform(0.0, TWO_PI))
        if self.problem.action_dim == 1:
            return Decision(a, 0, time.perf_counter() - t0)
        bound = float(offset_bound(np.asarray(self.problem.com_range), a - float(pose[2])))
        off = self.problem.offset_fraction * bound * float(self._rng.uniform(-1.0, 1.0))
        return Decision(a, 0, time.perf_counter() - t0, offset=off)

    def observe(self, key, pose, action, new_pose, offset: float = 0.0):
        return np.asarray(new_pose, np.float32)


class GreedyAgent:
    """One-step greedy on the PNP belief: the best of ``candidates`` random actions (angles, or
    (angle, offset) with 2-D actions, `PushProblem.random_actions`) by the Eq. 1 reward averaged
    over ``samples`` (z, outcome) draws; the same history belief as NPT-DPW."""

    name = "greedy"

    def __init__(self, problem: PushProblem, pnp: pnp_lib.PNPInference, candidates: int = 64, samples: int = 16,
                 max_history: int = 10, sim: SimConfig | None = None):
        self.problem, self.pnp = problem, pnp
        self.candidates, self.samples, self.max_history = int(candidates), int(samples), int(max_history)
        self.sim = sim or SimConfig()
        self.params = pnp

    def reset(self, key, pose, true_com=None) -> NPTBelief:
        self.params = conditioned(self.pnp, object_properties(self.sim, true_com))
        return empty_belief(self.params, pose, self.max_history)

    @property
    def action_dim(self) -> int:
        return self.problem.action_dim

    def act(self, key, belief: NPTBelief) -> Decision:
        t0 = time.perf_counter()
        a = np.asarray(_greedy(self.problem, self.params, key, belief, self.candidates, self.samples))
        return _decision(a, 0, time.perf_counter() - t0)

    def observe(self, key, belief, action, pose, offset: float = 0.0) -> NPTBelief:
        return npt_observe(self.params, belief, action, pose, self.max_history, offset)


@functools.partial(jax.jit, static_argnames=("problem", "candidates", "samples"))
def _greedy(problem: PushProblem, pnp, key, belief: NPTBelief, candidates: int, samples: int):
    """The best world angle [] (or action [2] with 2-D actions) of ``candidates`` random ones."""
    k_a, k_z, k_o = jax.random.split(key, 3)
    if problem.action_dim == 1:
        angles = problem.random_angles(k_a, (candidates,))
        rel = angle_wrap(angles - belief.pose[2])[None, :, None]
    else:
        angles = problem.random_actions(k_a, belief.pose[2], (candidates,))  # [K, 2] actions
        rel = relative_actions(angles, belief.pose[2])[None]
    z = belief.z_mean + belief.z_std * jax.random.normal(k_z, (samples, belief.z_mean.shape[0]))
    net, x = split_params(pnp)
    g = pnp_lib.decode_targets(net, z[None], rel, _rows(x, 1))  # [1, S, K, 3]
    out = g.sample(k_o)[0]
    poses = compose(jnp.broadcast_to(belief.pose, out.shape), out)
    return angles[jnp.argmax(jnp.mean(problem.reward(poses), axis=0))]


PLANNERS = ("npt", "pft10", "pft30", "pft100", "oracle", "centred", "greedy", "random", "nptroot")
# `pft<N>rs`: PFT-DPW whose filter resamples (ESS < P/2) with 3 mm COM jitter, in the tree and on
# real pushes. Held-out filter accuracy (benchmarks/bench_resampling.py): after 10 pushes the
# posterior-mean COM error falls from 22 to 10 mm with 10 particles, 12 to 5 mm with 30 and 6 to
# 3 mm with 100, because without it the filter collapses to 1-2 active particles; but then every
# particle stays active, so switching particles off no longer buys speed.
RESAMPLING_FILTER = ParticleFilterConfig(resample=True, jitter_scale=(0.0, 0.0, 0.0, 0.003, 0.003))


def parse_pft(name: str) -> int | None:
    """N of a PFT-DPW planner name ``pft<N>`` or ``pft<N>rs`` (resampling), else None."""
    core = name[:-2] if name.endswith("rs") else name
    if core.startswith("pft") and core[3:].isdigit() and int(core[3:]) >= 1:
        return int(core[3:])
    return None


def is_planner(name: str) -> bool:
    """Whether `make_agent` accepts ``name`` (checked without building an agent)."""
    from npdpw.shooting import base_name

    return name in PLANNERS or parse_pft(name) is not None or base_name(name) is not None


def search_settings(settings: dict[str, Any] | None) -> tuple[DPWConfig, dict[str, Any]]:
    """The `DPWConfig` and `make_agent` rollout keywords of ``settings``: the named set
    ``settings["preset"]`` (`SEARCH_PRESETS`; default `DEFAULT_SEARCH`) with the other fields
    replaced. ValueError names a bad key or value.

    Example: ``search_settings({"preset": "alg1", "k_action": 2.0})``.
    """
    settings = dict(settings or {})
    name = settings.pop("preset", DEFAULT_SEARCH)
    if name not in SEARCH_PRESETS:
        raise ValueError(f"unknown search preset {name!r}; choose from {', '.join(SEARCH_PRESETS)}")
    base_dpw, base_rollout = SEARCH_PRESETS[name]
    dpw_fields = {f.name for f in dataclasses.fields(DPWConfig)} - {"num_simulations", "time_budget"}
    unknown = set(settings) - dpw_fields - set(base_rollout)
    if unknown:
        raise ValueError(f"unknown search setting(s) {sorted(unknown)}; choose from "
                         f"{sorted(dpw_fields | set(base_rollout) | {'preset'})}")
    dpw = base_dpw.replace(**{k: v for k, v in settings.items() if k in dpw_fields})
    rollout = {**base_rollout, **{k: v for k, v in settings.items() if k in base_rollout}}
    PushProblem.check_rollout(**rollout)
    return dpw, rollout


_UNSET = object()  # a `make_agent` rollout keyword not given: the search preset's value


def make_agent(name: str, table: Table, models: Models, budget: float | None = None, dpw: DPWConfig | None = None,
               *, search: str | None = None, rollout_depth: int = _UNSET, rollout_policy: str = _UNSET,
               rollout_candidates: int = _UNSET, rollout_extra: int | None = _UNSET, leaf_value: str = _UNSET,
               leaf_speed: float = _UNSET, observed_start: bool = _UNSET, decoder_calibration: bool = _UNSET,
               offset_fraction: float = _UNSET, max_history: int = 10,
               filter_config: ParticleFilterConfig = ParticleFilterConfig()):
    """An agent by name: ``npt``, ``pft<N>`` (N particles; ``pft<N>rs`` with resampling),
    ``oracle``, ``centred`` (the oracle's search with its one particle at COM (0, 0): a planner
    that assumes a uniform block, the baseline of what a belief is worth), ``greedy``, ``random``,
    ``nptroot`` (NPT-DPW with the root's q(z | h) at every depth: the ablation of the in-tree
    belief update), or ``<npt|oracle|pft<N>>cem``: that planner's belief with open-loop CEM over
    push sequences instead of the tree (`npdpw.shooting`; angle-only actions).

    The action follows the models (`Models.action_dim`): world angles, or (world angle, offset)
    for models trained on contact offsets (``offset_fraction``: the share of the face's reach the
    offsets are sampled in); an object family with offsets is refused.

    ``search`` names the search settings (`SEARCH_PRESETS`: "lookahead", the default, or "alg1",
    the paper's Algorithm 1); ``dpw`` replaces its `DPWConfig` and the rollout keywords
    (`PushProblem`'s fields) its rollout. ``budget`` is the planning time per push [s] (overrides
    the budget of ``dpw``). Raises ValueError for an unknown name or a model the planner needs but lacks.
    """
    from npdpw import shooting

    given = {k: v for k, v in dict(rollout_depth=rollout_depth, rollout_policy=rollout_policy,
                                   rollout_candidates=rollout_candidates, rollout_extra=rollout_extra,
                                   leaf_value=leaf_value, leaf_speed=leaf_speed,
                                   observed_start=observed_start, decoder_calibration=decoder_calibration,
                                   offset_fraction=offset_fraction).items() if v is not _UNSET}
    base = shooting.base_name(name)
    if base is not None:  # <tree planner>cem: the same belief, CEM over push sequences instead of the tree
        return shooting.CEMAgent(make_agent(base, table, models, budget, dpw, search=search, **given,
                                            max_history=max_history, filter_config=filter_config))
    base_dpw, base_rollout = search_settings(None if search is None else {"preset": search})
    dpw = base_dpw if dpw is None else dpw
    action_dim = models.action_dim
    if action_dim == 2 and models.sim.family is not None:
        raise ValueError(f"planner {name!r}: contact-offset actions (action_dim 2) are not supported for an object "
                         "family (each object's face reach differs); use a single-block run")
    problem = PushProblem(table, models.sim.com_range, discount=dpw.discount, action_dim=action_dim,
                          **{**base_rollout, **given})

    def need(model, what):
        if model is None:
            raise ValueError(f"planner {name!r} needs the {what} model")
        return model

    sim = models.sim
    pnp = models.planner_pnp(problem)
    if name in ("npt", "nptroot"):
        return NPTAgent(problem, need(pnp, "PNP"), dpw, budget, max_history, sim=sim,
                        update_in_tree=name == "npt")
    if name == "oracle":
        return PFTAgent(problem, need(models.sup, "supervised"), 1, dpw, budget, filter_config, oracle=True, sim=sim)
    if name == "centred":
        return PFTAgent(problem, need(models.sup, "supervised"), 1, dpw, budget, filter_config, sim=sim, centred=True)
    n = parse_pft(name)
    if n is not None:
        fcfg = RESAMPLING_FILTER if name.endswith("rs") else filter_config
        if name.endswith("rs") and sim.family is not None:
            raise ValueError(f"planner {name!r}: the resampling filter's jitter is set for COM particles only, "
                             "not an object family's (COM, friction, mass)")
        agent = PFTAgent(problem, need(models.sup, "supervised"), n, dpw, budget, fcfg, sim=sim)
        agent.name = name
        return agent
    if name == "greedy":
        return GreedyAgent(problem, need(pnp, "PNP"), max_history=max_history, sim=sim)
    if name == "random":
        return RandomAgent(problem)
    raise ValueError(f"unknown planner {name!r}; choose from {', '.join(PLANNERS)} (or pft<N>, pft<N>rs for N particles; npt, oracle or pft<N> + cem for open-loop CEM)")
