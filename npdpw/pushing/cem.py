"""Open-loop CEM: the cross-entropy method over sequences of pushes (a planner row beside the
tree searches; planners ``<npt|oracle|pft<N>>cem`` of `npdpw.pushing.make_agent`).

What the best learned-model planners use instead of a tree (PETS: Chua et al., NeurIPS 2018;
PlaNet: Hafner et al., ICML 2019): sample ``population`` sequences of ``horizon`` world push
angles, roll each out under one draw of the hidden block from the belief (NPT-DPW's PNP: one
z ~ q(z | history) per sequence; PFT-DPW and the oracle: one particle by weight per sequence),
score it by its discounted Eq. 1 return plus the search's leaf value at its end
(`npdpw.pushing.problem.PushProblem.leaf`), refit a per-push angle distribution (circular mean and
spread) to the ``elites`` best, and repeat; the plan is the first angle of the final mean.
Every iteration is one jitted, vmapped call over the population; a simulation is one sequence.

It is open loop: a sequence does not react to the outcomes of its own pushes (the tree does), and
the belief is not updated along it. The agents keep their beliefs: `CEMAgent` wraps an NPT-DPW or
PFT-DPW agent and replaces only its ``act``. With the shape family's 2-D and 3-D actions
(angle, offset[, length]; issues 20 and 45) each push of a sequence is the draws of
`PushProblem.action_draws` (angle, u in [-1, 1], v in [0, 1]), turned into an action at the yaw
the sequence reached (`PushProblem.actions_from_draws`: the offset in the footprint's extent
across the push there, the length in the models' range): the angle's distribution is circular as
above, u's and v's Gaussian, clipped to their ranges. A box's contact-offset models are refused.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from npdpw.models import pnp as pnp_lib
from npdpw.pushing.base import Decision, planner_key
from npdpw.pushing.model_inputs import model_rows, relative_actions, shape_outline, split_params, sup_predict
from npdpw.pushing.npt import NPTAgent
from npdpw.pushing.problem import TWO_PI
from npdpw.search import particles as pf
from sim.config import angle_wrap
from sim.push import compose


@dataclasses.dataclass(frozen=True)
class CEMConfig:
    """Settings of the cross-entropy method over push sequences.

    A plan runs ``iterations`` rounds of ``population`` sequences (num_simulations / population of
    them under a simulation budget; as many as fit under a time budget, at least one).
    """

    horizon: int = 8  # pushes per sequence
    population: int = 128  # sequences per iteration (simulations per iteration)
    elites: int = 16  # best sequences the angle distribution is refitted to
    min_std: float = 0.05  # [rad] floor of each push's angle spread (keeps sampling alive)

    def __post_init__(self):
        for name, lo in (("horizon", 1), ("population", 2), ("elites", 1)):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and v >= lo):
                raise ValueError(f"CEMConfig.{name} must be an int >= {lo}, got {v!r}")
        if self.elites > self.population:
            raise ValueError(f"CEMConfig.elites must be <= population ({self.population}), got {self.elites}")
        if not (isinstance(self.min_std, (int, float)) and 0.0 < self.min_std <= math.pi):
            raise ValueError(f"CEMConfig.min_std must be in (0, pi], got {self.min_std!r}")


def _returns(problem, predict, key, pose, hidden, angles):
    """Discounted Eq. 1 return of push sequences plus gamma^pushes leaf value where one stops on
    the table: ``hidden`` [N, ...] one draw of the block per sequence, ``angles`` [N, H] world
    angles (or [N, H, A] action draws), ``predict(hidden_i, pose [3], angle [] or draws [A]) ->
    Gaussian([3], [3])``. Returns [N]."""
    n, h = angles.shape[:2]

    def one(key, hid, seq):
        def body(carry, xs):
            pose, ret, disc, live = carry
            k, a = xs
            g = predict(hid, pose, a)
            new = compose(pose, g.mean + g.std * jax.random.normal(k, g.mean.shape, g.mean.dtype))
            ret = ret + jnp.where(live, disc * problem.reward(new), 0.0)
            pose = jnp.where(live, new, pose)
            disc = jnp.where(live, disc * problem.discount, disc)
            live = live & ~problem.terminal(new)
            return (pose, ret, disc, live), None

        init = (pose, jnp.zeros((), jnp.float32), jnp.ones((), jnp.float32), ~problem.terminal(pose))
        (end, ret, disc, live), _ = jax.lax.scan(body, init, (jax.random.split(key, h), seq))
        return ret + jnp.where(live, disc * problem.leaf(end), 0.0)

    return jax.vmap(one)(jax.random.split(key, n), hidden, angles)


def _refit(angles, returns, elites: int, min_std: float):
    """Circular mean [H] and spread [H] (sqrt(-2 ln R), floored) of the ``elites`` best sequences."""
    top = jnp.argsort(-returns)[:elites]
    e = angles[top]
    s, c = jnp.mean(jnp.sin(e), 0), jnp.mean(jnp.cos(e), 0)
    r = jnp.clip(jnp.sqrt(s * s + c * c), 1e-6, 1.0)
    return jnp.arctan2(s, c) % TWO_PI, jnp.clip(jnp.sqrt(-2.0 * jnp.log(r)), min_std, math.pi)


def _refit_draws(draws, returns, elites: int, min_std: float):
    """`_refit` of action draws [N, H, A] (angle, u[, v]): the angle's circular mean and spread,
    u's and v's mean and sd (floored at ``min_std`` / pi of their ranges' scale) -> ([H, A], [H, A])."""
    m0, s0 = _refit(draws[..., 0], returns, elites, min_std)
    e = draws[jnp.argsort(-returns)[:elites], :, 1:]
    m, sd = jnp.mean(e, 0), jnp.maximum(jnp.std(e, 0), min_std / math.pi)
    return jnp.concatenate([m0[:, None], m], 1), jnp.concatenate([s0[:, None], sd], 1)


def _sample_draws(problem, key, n: int, h: int, mean, std, first: bool):
    """[N, H, A] action draws (`PushProblem.action_draws`): uniform when ``first``, else from
    N(mean, std) per push and component ([H, A]), the angle wrapped, u clipped to [-1, 1], v to [0, 1]."""
    if first:
        return jnp.stack(problem.action_draws(key, (n, h)), axis=-1)
    x = mean + std * jax.random.normal(key, (n, h, mean.shape[-1]), jnp.float32)
    parts = [x[..., 0] % TWO_PI, jnp.clip(x[..., 1], -1.0, 1.0)] + ([jnp.clip(x[..., 2], 0.0, 1.0)]
                                                                    if mean.shape[-1] == 3 else [])
    return jnp.stack(parts, axis=-1)


def draws_action(problem, draws, yaw, outline):
    """The world action [A] of one push's draws [A] at block yaw ``yaw`` (`PushProblem.actions_from_draws`)."""
    return problem.actions_from_draws(*(draws[i] for i in range(draws.shape[-1])), yaw=yaw, outline=outline)


@functools.partial(jax.jit, static_argnames=("problem", "kind", "config", "first"))
def cem_iteration(problem, kind: str, config: CEMConfig, params, key, belief, mean, std, first: bool):
    """One CEM round: sample ``population`` sequences (uniform angles when ``first``, else
    N(mean, std) per push), draw the block once per sequence from ``belief`` (``kind`` "npt": an
    `NPTBelief`, z ~ q(z | h); "pft": a `ParticleBelief`, a particle by weight), score them
    (`_returns`) and refit. mean, std: [H] ([H, A] over the draws of 2-D and 3-D actions,
    `_sample_draws`). Returns (mean, std, best return [])."""
    k_a, k_h, k_r = jax.random.split(key, 3)
    n, h = config.population, config.horizon
    if problem.action_dim == 1:
        if first:
            seqs = jax.random.uniform(k_a, (n, h), jnp.float32, 0.0, TWO_PI)
        else:
            seqs = (mean + std * jax.random.normal(k_a, (n, h), jnp.float32)) % TWO_PI

        def model_action(a, pose):  # the relative angle []
            return angle_wrap(a - pose[2])
        refit = _refit
    else:  # action draws [N, H, A], each push's action made at the yaw its sequence reached
        seqs = _sample_draws(problem, k_a, n, h, mean, std, first)
        outline = shape_outline(params)

        def model_action(d, pose):  # (relative angle, offset[, length]) [A]
            return relative_actions(draws_action(problem, d, pose[2], outline)[None], pose[2])[0]
        refit = _refit_draws
    net, x = split_params(params)
    if kind == "npt":
        hidden = belief.z_mean + belief.z_std * jax.random.normal(k_h, (n, belief.z_mean.shape[0]))

        def predict(z, pose, a):
            g = pnp_lib.decode(net, z[None], jnp.reshape(model_action(a, pose), (1, -1)), model_rows(x, 1))
            return pnp_lib.Gaussian(g.mean[0], g.std[0])
        pose = belief.pose
    else:
        states = pf.sample(k_h, belief, n)
        hidden = states[:, 3:]

        def predict(hid, pose, a):
            g = sup_predict(params, hid, model_action(a, pose)[None])
            return pnp_lib.Gaussian(g.mean[0], g.std[0])
        pose = states[0, :3]  # every particle is at the observed pose
    ret = _returns(problem, predict, k_r, pose, hidden, seqs)
    new_mean, new_std = refit(seqs, ret, config.elites, config.min_std)
    return new_mean, new_std, jnp.max(ret)


class CEMAgent:
    """An NPT-DPW or PFT-DPW agent (its belief, ``reset`` and ``observe``) that plans by CEM over
    push sequences instead of the tree. Names: ``<base>cem`` (``nptcem``, ``oraclecem``,
    ``pft30cem``). The budget is the base agent's: ``num_simulations`` sequences, or its time
    budget (whole iterations, at least one)."""

    def __init__(self, base, config: CEMConfig = CEMConfig()):
        if not isinstance(config, CEMConfig):
            raise TypeError(f"config must be a CEMConfig, got {type(config).__name__}")
        if base.problem.action_dim != 1 and base.sim.shapes is None:
            raise ValueError(f"planner {base.name}cem: CEM plans angle-only pushes of a box, but these models read "
                             "(angle, offset) actions (action_dim 2); use the tree planners")
        self.base, self.cem = base, config
        base.precompile = False  # the base lends its belief; its tree search never runs
        self.kind = "npt" if isinstance(base, NPTAgent) else "pft"
        self.name = f"{base.name}cem"
        self.problem = base.problem
        dpw = base.config
        self.num_simulations, self.time_budget = dpw.num_simulations, dpw.time_budget
        self._compiled = False

    @property
    def params(self):
        return self.base.params

    def reset(self, key, pose, true_com=None):
        belief = self.base.reset(key, pose, true_com)
        if not self._compiled:  # both shapes of the iteration, before any clock runs
            for first in (True, False):
                self._iterate(planner_key(None), belief, first)
            self._compiled = True
        return belief

    @property
    def action_dim(self) -> int:
        return self.problem.action_dim

    def observe(self, key, belief, action, pose, offset: float = 0.0, length: float | None = None):
        return self.base.observe(key, belief, action, pose, offset, **({} if length is None else {"length": length}))

    def _iterate(self, key, belief, first, mean=None, std=None):
        h, a = self.cem.horizon, self.problem.action_dim
        shape = (h,) if a == 1 else (h, a)
        mean = jnp.zeros(shape, jnp.float32) if mean is None else mean
        std = jnp.full(shape, math.pi, jnp.float32) if std is None else std
        return cem_iteration(self.problem, self.kind, self.cem, self.base.params, key, belief, mean, std, first)

    def act(self, key, belief):
        t0 = time.perf_counter()
        key = planner_key(key)
        rounds = None if self.num_simulations is None else max(1, self.num_simulations // self.cem.population)
        deadline = math.inf if self.time_budget is None else t0 + self.time_budget
        mean = std = None
        i = 0
        while i == 0 or ((rounds is None or i < rounds) and time.perf_counter() < deadline):
            mean, std, _ = self._iterate(jax.random.fold_in(key, i), belief, i == 0, mean, std)
            mean = jax.block_until_ready(mean)
            i += 1
        if self.problem.action_dim == 1:
            return Decision(float(np.asarray(mean)[0]), i * self.cem.population, time.perf_counter() - t0)
        yaw = belief.pose[2] if self.kind == "npt" else belief.particles[0, 2]
        act = np.asarray(draws_action(self.problem, mean[0], yaw, shape_outline(self.base.params)), np.float64)
        return Decision(float(act[0]), i * self.cem.population, time.perf_counter() - t0, offset=float(act[1]),
                        length=float(act[2]) if act.shape[0] > 2 else None)
