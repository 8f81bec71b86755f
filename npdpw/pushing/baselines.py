"""The baselines without a search: one-step greedy on the PNP belief (``greedy``) and uniformly
random pushes (``random``), the floor of the comparison.

(The oracle and ``centred`` are searches: they live with PFT-DPW in `npdpw.pushing.pft`.) The
greedy agent keeps NPT-DPW's history belief (`npdpw.pushing.npt`). Built by
`npdpw.pushing.make_agent`.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from npdpw.models import pnp as pnp_lib
from npdpw.pushing.base import Decision, planner_key, to_decision
from npdpw.pushing.model_inputs import conditioned, model_rows, object_properties, relative_actions, shape_outline, split_params
from npdpw.pushing.npt import NPTBelief, empty_belief, npt_observe
from npdpw.pushing.problem import TWO_PI, PushProblem
from sim.config import SimConfig, angle_wrap
from sim import shapes as sim_shapes
from sim.push import compose, offset_bound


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
        shaped = true_com is not None and sim_shapes.is_shape_rows(np.ravel(true_com))
        self._outline = sim_shapes.row_vertices(np.ravel(true_com)) if shaped else None  # a shape's
        return np.asarray(pose, np.float32)

    def act(self, key, pose) -> Decision:
        t0 = time.perf_counter()
        a = float(self._rng.uniform(0.0, TWO_PI))
        if self.problem.action_dim == 1:
            return Decision(a, 0, time.perf_counter() - t0)
        u = float(self._rng.uniform(-1.0, 1.0))
        if getattr(self, "_outline", None) is not None:  # a shape: its extent across the push
            lo, hi = sim_shapes.offset_range(self._outline, a - float(pose[2]))
            off = float(0.5 * (lo + hi) + self.problem.offset_fraction * u * 0.5 * (hi - lo))
        else:
            bound = float(offset_bound(np.asarray(self.problem.com_range), a - float(pose[2])))
            off = self.problem.offset_fraction * bound * u
        length = None
        if self.problem.action_dim == 3:  # a length uniform in the models' range, drawn after the offset
            lo, hi = self.problem.length_range
            length = float(self._rng.uniform(lo, hi))
        return Decision(a, 0, time.perf_counter() - t0, offset=off, length=length)

    def observe(self, key, pose, action, new_pose, offset: float = 0.0, length: float | None = None):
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
        return to_decision(a, 0, time.perf_counter() - t0)

    def observe(self, key, belief, action, pose, offset: float = 0.0, length: float | None = None) -> NPTBelief:
        return npt_observe(self.params, belief, action, pose, self.max_history, offset, length)


@functools.partial(jax.jit, static_argnames=("problem", "candidates", "samples"))
def _greedy(problem: PushProblem, pnp, key, belief: NPTBelief, candidates: int, samples: int):
    """The best world angle [] (or action [2] with 2-D actions) of ``candidates`` random ones."""
    k_a, k_z, k_o = jax.random.split(key, 3)
    if problem.action_dim == 1:
        angles = problem.random_angles(k_a, (candidates,))
        rel = angle_wrap(angles - belief.pose[2])[None, :, None]
    else:
        angles = problem.random_actions(k_a, belief.pose[2], (candidates,), shape_outline(pnp), xy=belief.pose[:2])  # [K, A]
        rel = relative_actions(angles, belief.pose[2])[None]
    z = belief.z_mean + belief.z_std * jax.random.normal(k_z, (samples, belief.z_mean.shape[0]))
    net, x = split_params(pnp)
    g = pnp_lib.decode_targets(net, z[None], rel, model_rows(x, 1))  # [1, S, K, 3]
    out = g.sample(k_o)[0]
    poses = compose(jnp.broadcast_to(belief.pose, out.shape), out)
    return angles[jnp.argmax(jnp.mean(problem.reward(poses), axis=0))]

