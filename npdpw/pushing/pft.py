"""PFT-DPW (Sunberg & Kochenderfer, ICAPS 2018), the oracle and ``centred``: MCTS-DPW over a
weighted particle set of (pose, COM) with the supervised model as generative model and likelihood.

`pft_model` is the `npdpw.search.ParticleModel` (`npdpw.search.particles` runs the filter, in the
tree and on real pushes); `pft_observation_model` its likelihood for a real, closed-loop push
(widened by the start pose's observation noise, `start_noise_variance`). `PFTAgent` is the
closed-loop agent: N particles uniform over the footprint (``pft<N>``; ``pft<N>rs`` resamples with
`RESAMPLING_FILTER`), one particle at the true COM (the oracle), or one at the centred COM (0, 0)
whatever the block (``centred``: the search assuming a uniform block, what a belief is worth).
For an object family the particles span (COM, friction, mass) (`uniform_hidden`; for the shape
family the COM uniform over the footprint's material, `uniform_shape_hidden`). Built by
`npdpw.pushing.make_agent`.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from npdpw.models import pnp as pnp_lib
from npdpw.models import supervised as sup_lib
from npdpw.pushing.base import Decision, planner_key, to_decision
from npdpw.pushing.model_inputs import (conditioned, length_arg, object_properties, offset_arg, relative_actions,
                                        shape_outline, sup_predict)
from npdpw.pushing.presets import planner_config
from npdpw.pushing.problem import PushProblem
from npdpw.search import DPWConfig, DPWPlanner, ParticleBeliefModel, ParticleFilterConfig, ParticleModel
from npdpw.search import particles as pf
from sim import objects as sim_objects
from sim import shapes as sim_shapes
from sim.config import SimConfig, angle_wrap
from sim.push import block_frame_outcome, compose


# `pft<N>rs`: PFT-DPW whose filter resamples (ESS < P/2) with 3 mm COM jitter, in the tree and on
# real pushes. Held-out filter accuracy (benchmarks/bench_resampling.py): after 10 pushes the
# posterior-mean COM error falls from 22 to 10 mm with 10 particles, 12 to 5 mm with 30 and 6 to
# 3 mm with 100, because without it the filter collapses to 1-2 active particles; but then every
# particle stays active, so switching particles off no longer buys speed.
RESAMPLING_FILTER = ParticleFilterConfig(resample=True, jitter_scale=(0.0, 0.0, 0.0, 0.003, 0.003))


def _model_action(problem: PushProblem, a: jax.Array, yaw: jax.Array) -> jax.Array:
    """The models' input [1] or [1, 2] of one world action ``a`` [A] at ``yaw``: the relative angle
    [1] (``action_dim`` 1, `sup_predict` adds the action axis) or (relative angle, offset) [1, 2]."""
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
        out = sup_predict(sup, s[3:], _model_action(problem, a, s[2])).sample(key)[0]
        pose = compose(s[:3], out)
        return jnp.concatenate([pose, s[3:]]), pose

    def log_likelihood(sup, s, a, s2, o):
        act = _model_action(problem, a, s[2])
        return sup_predict(sup, s[3:], act).log_prob(block_frame_outcome(s[:3], o)[None])[0]

    def propagate(sup, key, s, a, o):
        return jnp.concatenate([o.astype(s.dtype), s[3:]])

    def com_xy(poses, s):  # world position [..., 2] of state s's COM with the block at poses [..., 3]
        com = jnp.stack([s[3], s[4], jnp.zeros_like(s[3])])
        return compose(poses, jnp.broadcast_to(com, poses.shape))[..., :2]

    def support(s):  # the world point whose leaving the table is a fall: the particle's COM, or None (the centre)
        return com_xy(s[:3], s) if problem.fall_at_com else None

    def reward(sup, s, a, s2):
        return problem.reward(s2[:3], support(s2))

    def is_terminal(sup, s):
        return problem.terminal(s[:3], support(s))

    def sample_action(sup, key, belief):
        return problem.random_actions(key, belief.particles[0, 2], (), shape_outline(sup), xy=belief.particles[0, :2])

    def rollout_action(sup, key, s):
        if problem.rollout_policy == "random" or problem.rollout_candidates == 1:
            return problem.random_actions(key, s[2], (), shape_outline(sup), xy=s[:2])
        if problem.action_dim == 1:
            angles = problem.random_angles(key, (problem.rollout_candidates,))
            mean = sup_predict(sup, s[3:], angle_wrap(angles - s[2])).mean
            return angles[jnp.argmax(ahead_score(s, mean))][None]
        actions = problem.random_actions(key, s[2], (problem.rollout_candidates,), shape_outline(sup), xy=s[:2])  # [K, A]
        mean = sup_predict(sup, s[3:], relative_actions(actions, s[2])).mean
        return actions[jnp.argmax(ahead_score(s, mean))]

    def ahead_score(s, mean):  # the greedy score of K predicted outcomes [K, 3] from state s
        ahead = compose(s[None, :3], mean)
        return problem.greedy_score(ahead, com_xy(ahead, s) if problem.fall_at_com else None, s[3:])

    def leaf_value(sup, s):
        return problem.leaf(s[:3], s[3:])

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
                return sup_predict(sup, s[3:], r[None])
        else:
            def predict(r):
                act = jnp.stack([r, a[1]]) if problem.action_dim == 2 else jnp.concatenate([r[None], a[1:]])
                return sup_predict(sup, s[3:], act[None])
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


def uniform_shape_hidden(key: jax.Array, n: int, sim: SimConfig, properties) -> jax.Array:
    """[n, 4] hidden vectors (COM, friction, mass) of a shape with observable ``properties`` [18]:
    the COM uniform over its footprint's material, friction and mass uniform in the family's
    ranges (`sim.shapes.hidden_prior`, seeded from ``key``)."""
    seed = np.asarray(jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key,
                      np.uint32).ravel().tolist()
    rng = np.random.default_rng(seed)
    return jnp.asarray(sim_shapes.hidden_prior(sim, np.asarray(properties, np.float64), rng, n), jnp.float32)


class PFTAgent:
    """PFT-DPW with ``num_particles`` COM particles (or the oracle: one particle at the true COM;
    or ``centred``: one particle at the centred COM (0, 0) whatever the true one, the search that
    assumes a uniform block; for an object family COM 0 and the prior's mid friction and mass).

    Between plans the belief is compacted to the active particles, rounded up to a power of four
    (each size compiles once per table: at most 5 sizes for 100 particles), so switched-off
    particles stop costing compute. ``precompile`` (True): each new size compiles the search when
    the belief takes it, before any plan's clock runs; False leaves it to the plan (as `NPTAgent`).
    """

    precompile = True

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
        self.config = planner_config(dpw, budget)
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
            cols = sim_objects.row_layout(self.sim).hidden
            coms = jnp.asarray(hidden if x is None else hidden[cols], jnp.float32).reshape(1, -1)
        elif self.centred:  # a uniform block: COM (0, 0); a family's friction and mass at the prior's middle
            coms = jnp.zeros((1, 2), jnp.float32)
            if self.sim.shapes is not None:  # a shape's COM at its area centroid
                coms = jnp.asarray(sim_shapes.prior_middle(self.sim), jnp.float32).reshape(1, -1)
            elif x is not None:
                lo, hi = sim_objects.hidden_prior_box(self.sim, np.asarray(x))
                mid = 0.5 * (lo + hi)
                mid[:2] = 0.0
                coms = jnp.asarray(mid, jnp.float32).reshape(1, -1)
        elif self.sim.shapes is not None:
            coms = uniform_shape_hidden(key, self.num_particles, self.sim, x)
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
        if self.precompile and size not in self._compiled:
            self.planner.compile(self.params, belief, planner_key(None))
            self._compiled.add(size)
        return belief

    def act(self, key, belief: pf.ParticleBelief) -> Decision:
        res = self.planner.plan(self.params, planner_key(key), belief)
        return to_decision(res.action, res.num_simulations, res.elapsed, res)

    def observe(self, key, belief: pf.ParticleBelief, action: float, pose, offset: float = 0.0,
                length: float | None = None) -> pf.ParticleBelief:
        """The filter update on the real push (world angle ``action``, commanded ``offset`` [m] with
        2-D and 3-D actions, ``length`` [m] with 3-D ones): every particle moves to the observed
        pose, reweighted."""
        off = offset_arg(self.problem.action_dim, offset)
        ln = length_arg(self.problem.action_dim, length, self.problem.length_range)
        a = [action] if off is None else [action, off] + ([] if ln is None else [ln])
        new = pf.update(self.params, key, belief, jnp.asarray(a, jnp.float32), jnp.asarray(pose, jnp.float32),
                        model=self.observation_model, config=self.filter_config)
        return self._ready(new)
