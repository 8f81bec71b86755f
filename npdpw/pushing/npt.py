"""NPT-DPW (the paper's Algorithm 1) and its ablation ``nptroot``: MCTS-DPW over the PNP's
history belief.

`NPTBeliefModel` implements `npdpw.search.BeliefModel`; ``params`` is the PNP (`PNPInference`, or
a `Conditioned` one). The belief is the history: `NPTBelief` keeps the pose, up to H (action,
outcome) rows and q(z | history) from the PNP encoder, computed once per node (the search's
``prepare`` hook, just before the node's first expansion, or its ``DPWConfig.prepare_at``-th). A step samples one z from the cached
q, one outcome from the decoder and appends the push to the history; the rollout uses the same z.
`NPTRootBeliefModel` keeps the root's q at every depth (planner ``nptroot``). `NPTAgent` is the
closed-loop agent; `npt_observe` the belief update on a real push, which the greedy baseline
(`baselines`) shares. Built by `npdpw.pushing.make_agent` ("npt", "nptroot").
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from npdpw.models import distilled
from npdpw.models import pnp as pnp_lib
from npdpw.pushing.base import Decision, planner_key, to_decision
from npdpw.pushing.model_inputs import (conditioned, length_arg, model_action_dim, model_rows, object_properties, offset_arg,
                                        relative_actions, shape_outline, split_params)
from npdpw.pushing.presets import planner_config
from npdpw.pushing.problem import PushProblem
from npdpw.search import DPWConfig, DPWPlanner
from npdpw.search import particles as pf
from npdpw.search.base import Transition
from sim.config import SimConfig, angle_wrap
from sim.push import block_frame_outcome, compose


class NPTBelief(NamedTuple):
    """One NPT-DPW belief (a batch adds a leading [B] axis to every field).

    ``history`` rows are (relative angle, dx, dy, dyaw) as the PNP reads them (`npdpw.models.pnp`), or
    (relative angle, offset, dx, dy, dyaw) for a PNP with ``action_dim`` 2 (`npdpw.models.pnp.history_dim`).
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
    `npdpw.models.pnp.history_dim` of the PNP's ``action_dim``: 4, or 5 with the offset)."""
    rows = pnp_lib.history_dim(model_action_dim(pnp))
    return npt_belief(pnp, jnp.asarray(pose, jnp.float32), jnp.zeros((capacity, rows), jnp.float32),
                      jnp.zeros((capacity,), bool))


@jax.jit
def npt_belief(pnp: pnp_lib.PNPInference, pose: jax.Array, history: jax.Array, mask: jax.Array) -> NPTBelief:
    """An `NPTBelief` from a pose [3] and a history [H, 4 or 5] with mask [H] (encodes q(z | history));
    ``pnp`` is a `PNPInference` or a `Conditioned` one."""
    net, x = split_params(pnp)
    q = pnp_lib.encode(net, history[None], mask[None], model_rows(x, 1))
    return NPTBelief(jnp.asarray(pose, jnp.float32), jnp.asarray(history, jnp.float32), jnp.asarray(mask, bool),
                     q.mean[0], q.std[0])


@dataclasses.dataclass(frozen=True)
class NPTBeliefModel:
    """`npdpw.search.BeliefModel` of NPT-DPW (Algorithm 1); ``params`` is a `PNPInference`.

    ``prepare`` encodes q(z | history) into a node's belief; the search runs it once per node,
    just before the node's first expansion (``DPWConfig.prepare_at``: its k-th; until then it
    keeps the q it was made with), so leaves (most nodes) never pay for the encoder.
    ``step`` draws one z from the parent's cached q, one outcome from the decoder, appends the
    push to the history, and rolls out with the same z. The PNP must not have a deterministic
    path (the step uses z alone, as Algorithm 1). Actions are world angles [B, 1], or (angle,
    offset) [B, 2] with ``problem.action_dim`` 2 (the PNP's ``action_dim``).
    """

    problem: PushProblem

    def prepare(self, pnp, belief: NPTBelief) -> NPTBelief:
        """B beliefs -> the same with q(z | history) from the encoder (leaves [B, ...])."""
        net, x = split_params(pnp)
        q = pnp_lib.encode(net, belief.history, belief.mask, model_rows(x, belief.history.shape[0]))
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
        latent = self.problem.npt_latent
        if latent == "mean":  # a certainty-equivalent search over the latent (`PushProblem.npt_latent`)
            z = belief.z_mean
        else:
            z = belief.z_mean + belief.z_std * jax.random.normal(k_z, belief.z_mean.shape)  # one z ~ q(z | h)
        rel = angle_wrap(action[:, 0] - belief.pose[:, 2])
        act = rel[:, None] if self.problem.action_dim == 1 else jnp.concatenate([rel[:, None], action[:, 1:]], axis=1)
        outcome = pnp_lib.decode(net, z, act, model_rows(x, b)).sample(k_o)  # o ~ p(o | a, z)
        pose = compose(belief.pose, outcome)
        row = jnp.concatenate([act, outcome], axis=1)
        history, mask = jax.vmap(_append)(belief.history, belief.mask, row)
        new = belief._replace(pose=pose, history=history, mask=mask)
        steps = pf.rollout_steps(self.problem.rollout_depth, self.problem.rollout_extra, depth, b)
        z_roll = belief.z_mean if latent == "rollout_mean" else z
        value = jax.vmap(self._rollout, in_axes=(None, 0, 0, 0, 0))(pnp, jax.random.split(k_r, b), z_roll, pose, steps)
        return Transition(pose, self.problem.reward(pose), new, self.problem.terminal(pose), value)

    def sample_actions(self, pnp, key, belief: NPTBelief, num: int):
        """[B, num, A] actions: world angles uniform in [0, 2 pi) (the paper's action sampling), with
        offsets uniform in the face's reach at each belief's yaw for A = 2 (`PushProblem.random_actions`)."""
        return self.problem.random_actions(key, belief.pose[:, 2:3], (belief.pose.shape[0], num), shape_outline(pnp),
                                           xy=belief.pose[:, None, :2])

    def _rollout(self, pnp, key, z, pose, steps):
        """Rollout of ``steps`` pushes from one pose [3] with latent z [Z] (the sample that
        generated the push)."""

        net, x = split_params(pnp)

        def predict(pose, actions):  # world angles [K], or actions [K, 2]
            if self.problem.action_dim == 1:
                rel = angle_wrap(actions - pose[2])[None, :, None]
            else:
                rel = relative_actions(actions, pose[2])[None]
            if self.problem.rollout_model == "distilled":  # the narrower decoder (`npdpw.models.distilled`)
                g = distilled.decode_targets(self.problem.rollout_net, net, z[None, None], rel, model_rows(x, 1))
            else:
                g = pnp_lib.decode_targets(net, z[None, None], rel, model_rows(x, 1))
            return pnp_lib.Gaussian(g.mean[0, 0], g.std[0, 0])

        return self.problem.rollout(key, pose, predict, steps, shape_outline(pnp), hidden=z)


@dataclasses.dataclass(frozen=True)
class NPTRootBeliefModel(NPTBeliefModel):
    """NPT-DPW without the in-tree belief update: every node keeps the root's q(z | history) (no
    ``prepare``, so the encoder never runs in the tree), while the history still grows. The
    ablation of what q(z | h + simulated outcomes) is worth (planner ``nptroot``)."""

    prepare = None


class NPTAgent:
    """NPT-DPW: MCTS-DPW with the PNP history belief. Keeps the first ``max_history`` real pushes.

    ``precompile`` (True): the first ``reset`` compiles the search, before any plan's clock runs.
    False leaves it to the first plan (a CEM agent that only borrows the belief, or a test that
    only looks at beliefs)."""

    name = "npt"
    precompile = True

    def __init__(self, problem: PushProblem, pnp: pnp_lib.PNPInference, dpw: DPWConfig | None = None,
                 budget: float | None = None, max_history: int = 10, sim: SimConfig | None = None,
                 update_in_tree: bool = True):
        if max_history < 1:
            raise ValueError(f"max_history must be >= 1, got {max_history}")
        self.problem, self.pnp, self.max_history = problem, pnp, int(max_history)
        self.sim = sim or SimConfig()
        self.params = pnp  # Conditioned on the trial's object for a family (reset)
        self.config = planner_config(dpw, budget)
        self.capacity = self.max_history + self.config.max_depth  # real pushes + the tree's own
        model = NPTBeliefModel(problem) if update_in_tree else NPTRootBeliefModel(problem)
        self.planner = DPWPlanner(model, self.config)
        if not update_in_tree:
            self.name = "nptroot"
        self._compiled = False

    def reset(self, key, pose, true_com=None) -> NPTBelief:
        self.params = conditioned(self.pnp, object_properties(self.sim, true_com))
        belief = empty_belief(self.params, pose, self.capacity)
        if self.precompile and not self._compiled:
            self.planner.compile(self.params, belief, planner_key(None))
            if self.tree_width < self.capacity:  # the narrower tree beliefs of a trial's first pushes
                self.planner.compile(self.params, self.tree_belief(belief), planner_key(None))
            self._compiled = True
        return belief

    @property
    def tree_width(self) -> int:
        """History slots of the tree's beliefs while the root's pushes and the tree's depth fit
        (`PushProblem.npt_history`; the full ``capacity`` when 0 or not smaller)."""
        w = self.problem.npt_history
        return w if 0 < w < self.capacity else self.capacity

    def tree_belief(self, belief: NPTBelief) -> NPTBelief:
        """The root belief the tree grows from: ``belief`` cut to `tree_width` history slots when
        its real pushes plus the tree's depth fit in them (a trial's first pushes), else itself.
        The cut slots are empty, so only the encoder's padding shrinks."""
        w = self.tree_width
        if w < self.capacity and int(np.sum(np.asarray(belief.mask))) + self.config.max_depth <= w:
            return belief._replace(history=belief.history[:w], mask=belief.mask[:w])
        return belief

    @property
    def action_dim(self) -> int:
        return self.problem.action_dim

    def act(self, key, belief: NPTBelief) -> Decision:
        res = self.planner.plan(self.params, planner_key(key), self.tree_belief(belief))
        return to_decision(res.action, res.num_simulations, res.elapsed, res)

    def observe(self, key, belief: NPTBelief, action: float, pose, offset: float = 0.0,
                length: float | None = None) -> NPTBelief:
        """Add the real push (if fewer than ``max_history`` are kept) and move to the observed pose."""
        return npt_observe(self.params, belief, action, pose, self.max_history, offset, length)


def npt_observe(pnp, belief: NPTBelief, action: float, pose, max_history: int, offset: float | None = None,
                length: float | None = None) -> NPTBelief:
    """The history belief after a real push: kept if fewer than ``max_history`` are, then re-encoded.
    ``offset`` [m]: the push's commanded offset, read by a PNP with ``action_dim`` 2 or 3 (None: 0);
    an angle-only PNP refuses a non-zero one. ``length`` [m]: the pusher's travel, read (and
    needed) by a PNP with ``action_dim`` 3 alone."""
    dim = model_action_dim(pnp)
    off, ln = offset_arg(dim, offset), length_arg(dim, length, split_params(pnp)[0].config.stats.length_range)
    return _npt_observe(pnp, belief, jnp.float32(action), jnp.asarray(pose, jnp.float32), max_history,
                        None if off is None else jnp.float32(off), None if ln is None else jnp.float32(ln))


@functools.partial(jax.jit, static_argnames="max_history")
def _npt_observe(pnp, belief: NPTBelief, action, pose, max_history: int, offset=None, length=None) -> NPTBelief:
    rel = angle_wrap(action - belief.pose[2])
    act = rel[None] if offset is None else jnp.stack([rel, offset] + ([] if length is None else [length]))
    row = jnp.concatenate([act, block_frame_outcome(belief.pose, pose)])
    keep = jnp.sum(belief.mask) < max_history
    history, mask = _append(belief.history, belief.mask, row)
    history = jnp.where(keep, history, belief.history)
    mask = jnp.where(keep, mask, belief.mask)
    return npt_belief(pnp, pose, history, mask)
