"""A generic weighted-particle belief and its PFT-DPW belief model.

A new problem writes only its `ParticleModel` (a generative model, an observation likelihood, a
reward and an action sampler, all for *one* state); this module gives the filter and
`ParticleBeliefModel`, which implements the search's `BeliefModel` protocol with Sunberg &
Kochenderfer's particle-filter generative belief update G_PF(m) (ICAPS 2018, PFT-DPW):

  s_o <- sample from b;  s'_o, o <- G(s_o, a)                  (the sampled observation)
  for every particle i:  s'_i <- G(s_i, a);  w_i <- w_i Z(o | s_i, a, s'_i)
  r <- sum_i w_i R(s_i, a, s'_i) / sum_i w_i;   b' <- {(s'_i, w_i)}

The filter state is a `ParticleBelief` NamedTuple of arrays; every function here is pure and
jittable, and works on one belief (vmap it for a batch, as `ParticleBeliefModel` does). As in the
paper, a particle whose normalised weight falls below ``weight_threshold`` (default 1e-9) is
switched off: its log-weight becomes -inf and its ``active`` flag False. With static shapes an
inactive particle still costs compute in JAX (the flag keeps it out of every estimate); `compact`
drops inactive particles from a belief between plans.

Example (a 1-D random walk observed with Gaussian noise)::

  def generate(params, key, s, a):
      s2 = s + a + 0.1 * jax.random.normal(key, s.shape)
      return s2, s2 + 0.1 * jax.random.normal(jax.random.fold_in(key, 1), s.shape)
  def log_likelihood(params, s, a, s2, o):
      return jax.scipy.stats.norm.logpdf(o, s2, 0.1).sum()
  model = ParticleModel(generate, log_likelihood, reward=lambda p, s, a, s2: -jnp.abs(s2).sum(),
                        sample_action=lambda p, k, b: jax.random.uniform(k, (1,), minval=-1))
  belief = init(jax.random.normal(key, (100, 1)))
  belief = update(None, key, belief, jnp.array([0.5]), jnp.array([0.3]), model=model)
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from npdpw.search.base import Transition

Array = Any


class ParticleBelief(NamedTuple):
    """Weighted particles over the state. Batched beliefs add a leading [B] axis to every field."""

    particles: Array  # [P, S] float particle states
    log_weights: Array  # [P] float normalised log-weights (logsumexp = 0); -inf where inactive
    active: Array  # [P] bool particle in use (normalised weight >= weight_threshold)


# One state, no batch axis: the filter vmaps these over particles, the adapter over beliefs.
GenerateFn = Callable[[Any, Array, Array, Array], tuple[Array, Array]]
"""(params, key, state [S], action [A]) -> (next_state [S], observation [O]): G(s, a)."""
LogLikelihoodFn = Callable[[Any, Array, Array, Array, Array], Array]
"""(params, state [S], action [A], next_state [S], observation [O]) -> [] log Z(o | s, a, s')."""
RewardFn = Callable[[Any, Array, Array, Array], Array]
"""(params, state [S], action [A], next_state [S]) -> [] reward R(s, a, s')."""
ActionFn = Callable[[Any, Array, ParticleBelief], Array]
"""(params, key, belief: ParticleBelief (one belief)) -> [A] an action proposal."""
TerminalFn = Callable[[Any, Array], Array]
"""(params, state [S]) -> [] bool terminal state."""
PropagateFn = Callable[[Any, Array, Array, Array, Array], Array]
"""(params, key, state [S], action [A], observation [O]) -> next_state [S]."""
RolloutActionFn = Callable[[Any, Array, Array], Array]
"""(params, key, state [S]) -> [A] rollout policy action."""
LeafValueFn = Callable[[Any, Array], Array]
"""(params, state [S]) -> [] heuristic value of a non-terminal state where a rollout stops."""


@dataclasses.dataclass(frozen=True)
class ParticleModel:
    """What a problem writes to get a particle filter and a PFT-DPW planner.

    Attributes:
      generate: G(s, a) -> (s', o), the generative model (samples a transition and observation).
      log_likelihood: log Z(o | s, a, s') of observation o; the filter weighs particle i by it.
      reward: R(s, a, s'); a belief's reward is the posterior-weighted mean over particles.
      sample_action: proposes one action at a belief (for widening and, by default, rollouts).
      is_terminal: optional; a belief is terminal when all its active particles are.
      propagate: optional particle transition used by the filter update instead of
        ``generate(...)[0]``; it sees the observation, for problems whose observation fixes part of
        the state (e.g. a measured pose next to a hidden parameter).
      rollout_action: optional state-based rollout policy (default: ``sample_action`` at the
        belief the rollout starts from).
      leaf_value: optional cost-to-go heuristic V(s) added, discounted, where a rollout stops at a
        non-terminal state (default: none, the rollout's return alone, as PFT-DPW).
    """

    generate: GenerateFn
    log_likelihood: LogLikelihoodFn
    reward: RewardFn
    sample_action: ActionFn
    is_terminal: TerminalFn | None = None
    propagate: PropagateFn | None = None
    rollout_action: RolloutActionFn | None = None
    leaf_value: LeafValueFn | None = None


@dataclasses.dataclass(frozen=True)
class ParticleFilterConfig:
    """Settings of the particle filter.

    Attributes:
      weight_threshold: switch a particle off when its normalised weight drops below this
        (the paper's 1e-9).
      resample: resample (systematic) when the effective sample size drops below
        ``resample_threshold * P``; off by default, as in the paper's filter.
      resample_threshold: fraction of P, in (0, 1].
      jitter_scale: std of Gaussian noise added to resampled particles (a float, or one per
        state dimension), so resampled copies spread out.
    """

    weight_threshold: float = 1e-9
    resample: bool = False
    resample_threshold: float = 0.5
    jitter_scale: float | tuple[float, ...] = 0.0

    def __post_init__(self):
        if not (0.0 <= self.weight_threshold < 1.0):
            raise ValueError(f"ParticleFilterConfig.weight_threshold must be in [0, 1), got "
                             f"{self.weight_threshold!r}")
        if not (0.0 < self.resample_threshold <= 1.0):
            raise ValueError(f"ParticleFilterConfig.resample_threshold must be in (0, 1], got "
                             f"{self.resample_threshold!r}")
        if isinstance(self.jitter_scale, list):
            object.__setattr__(self, "jitter_scale", tuple(self.jitter_scale))
        if np.any(np.asarray(self.jitter_scale) < 0):
            raise ValueError(f"ParticleFilterConfig.jitter_scale must be >= 0, got "
                             f"{self.jitter_scale!r}")


# ----------------------------------------------------------------------------------------------
# Pure functions on one ParticleBelief.


def _normalise(log_weights: Array, active: Array, weight_threshold: float) -> tuple[Array, Array]:
    """Normalised log-weights and the active mask after switching off weights < threshold."""
    logw = jnp.where(active & ~jnp.isnan(log_weights), log_weights, -jnp.inf)
    logw = logw - jax.scipy.special.logsumexp(logw)
    if weight_threshold > 0:
        active = active & (logw >= math.log(weight_threshold))
        logw = jnp.where(active, logw, -jnp.inf)
        logw = logw - jax.scipy.special.logsumexp(logw)
    else:
        active = active & jnp.isfinite(logw)
    return logw, active


@functools.partial(jax.jit, static_argnames="weight_threshold")
def init(particles: Array, log_weights: Array | None = None, active: Array | None = None,
         weight_threshold: float = 0.0) -> ParticleBelief:
    """A belief from particles [P, S] and optional unnormalised log-weights [P] (default
    uniform) and active mask [P]."""
    particles = jnp.asarray(particles)
    p = particles.shape[0]
    if log_weights is None:
        log_weights = jnp.zeros((p,), particles.dtype)
    log_weights = jnp.asarray(log_weights, particles.dtype)
    active = jnp.ones((p,), bool) if active is None else jnp.asarray(active, bool)
    active = active & jnp.isfinite(log_weights)
    logw, active = _normalise(log_weights, active, weight_threshold)
    return ParticleBelief(particles, logw, active)


@jax.jit
def weights(belief: ParticleBelief) -> Array:
    """[P] normalised weights (0 where inactive)."""
    return jnp.exp(belief.log_weights)


@jax.jit
def num_active(belief: ParticleBelief) -> Array:
    """[] int number of active particles."""
    return jnp.sum(belief.active)


@jax.jit
def effective_sample_size(belief: ParticleBelief) -> Array:
    """[] 1 / sum_i w_i^2."""
    w = weights(belief)
    return 1.0 / jnp.sum(w * w)


@jax.jit
def mean(belief: ParticleBelief) -> Array:
    """[S] posterior mean of the state."""
    return jnp.einsum("p,ps->s", weights(belief), belief.particles)


@functools.partial(jax.jit, static_argnames="num")
def sample(key: Array, belief: ParticleBelief, num: int | None = None) -> Array:
    """Draw states by weight: [S], or [num, S] when ``num`` is given."""
    shape = () if num is None else (num,)
    idx = jax.random.categorical(key, belief.log_weights, shape=shape)
    return belief.particles[idx]


@functools.partial(jax.jit, static_argnames="weight_threshold")
def reweight(belief: ParticleBelief, log_likelihood: Array, particles: Array | None = None,
             weight_threshold: float = 1e-9) -> ParticleBelief:
    """Bayes' rule on the weights: log w_i <- log w_i + log_likelihood_i, normalised; particles
    whose weight falls below ``weight_threshold`` are switched off.

    Args:
      belief: the prior belief.
      log_likelihood: [P] log Z(o | particle i); nan counts as -inf.
      particles: optional [P, S] propagated particles (default: the prior's).
      weight_threshold: static float.

    If no active particle explains the observation (all likelihoods zero) the prior weights are
    kept, so the belief never becomes empty.
    """
    particles = belief.particles if particles is None else particles
    ll = jnp.where(jnp.isnan(log_likelihood), -jnp.inf, log_likelihood)
    logw = jnp.where(belief.active, belief.log_weights + ll, -jnp.inf)
    ok = jnp.isfinite(jax.scipy.special.logsumexp(logw))
    logw = jnp.where(ok, logw, belief.log_weights)
    logw, active = _normalise(logw, belief.active, weight_threshold)
    return ParticleBelief(particles, logw, active)


@functools.partial(jax.jit, static_argnames="jitter_scale")
def resample(key: Array, belief: ParticleBelief, jitter_scale: float | tuple = 0.0
             ) -> ParticleBelief:
    """Systematic resampling to P equally weighted particles, plus Gaussian jitter."""
    p = belief.particles.shape[0]
    k_u, k_j = jax.random.split(key)
    cdf = jnp.cumsum(weights(belief))
    positions = (jax.random.uniform(k_u, (), cdf.dtype) + jnp.arange(p, dtype=cdf.dtype)) / p
    idx = jnp.clip(jnp.searchsorted(cdf, positions * cdf[-1]), 0, p - 1)
    particles = belief.particles[idx]
    scale = jnp.asarray(jitter_scale, particles.dtype)
    if np.any(np.asarray(jitter_scale) > 0):
        particles = particles + scale * jax.random.normal(k_j, particles.shape, particles.dtype)
    logw = jnp.full((p,), -math.log(p), belief.log_weights.dtype)
    return ParticleBelief(particles, logw, jnp.ones((p,), bool))


@functools.partial(jax.jit, static_argnames="size")
def compact(belief: ParticleBelief, size: int) -> ParticleBelief:
    """The ``size`` heaviest particles, renormalised: a smaller belief for the planner once
    particles have been switched off (exact when ``size >= num_active(belief)``). In JAX an
    inactive particle still costs compute, so this is how switching particles off buys speed;
    each new ``size`` compiles the planner's model once more (use a few fixed sizes)."""
    idx = jnp.argsort(-belief.log_weights)[:size]
    return init(belief.particles[idx], belief.log_weights[idx], belief.active[idx])


def _propagate(params, key, belief: ParticleBelief, action, observation, model: ParticleModel):
    """[P, S] propagated particles and [P] log-likelihoods, one vmapped call over particles."""
    keys = jax.random.split(key, belief.particles.shape[0])

    def one(k, s):
        if model.propagate is not None:
            s2 = model.propagate(params, k, s, action, observation)
        else:
            s2, _ = model.generate(params, k, s, action)
        return s2, model.log_likelihood(params, s, action, s2, observation)

    return jax.vmap(one)(keys, belief.particles)


def _maybe_resample(key, belief: ParticleBelief, config: ParticleFilterConfig) -> ParticleBelief:
    if not config.resample:
        return belief
    p = belief.particles.shape[0]
    fresh = resample(key, belief, config.jitter_scale)
    do = effective_sample_size(belief) < config.resample_threshold * p
    return jax.tree.map(lambda x, y: jnp.where(do, x, y), fresh, belief)


@functools.partial(jax.jit, static_argnames=("model", "config"))
def update(params: Any, key: Array, belief: ParticleBelief, action: Array, observation: Array,
           *, model: ParticleModel, config: ParticleFilterConfig = ParticleFilterConfig()
           ) -> ParticleBelief:
    """Belief update b' = tau(b, a, o): propagate every particle, reweight by Z(o | s, a, s'),
    switch off low-weight particles, optionally resample.

    Args:
      params: the model's parameters.
      key: PRNG key.
      belief: one `ParticleBelief` (vmap for a batch).
      action: [A]; observation: [O].
      model, config: static (hashable) `ParticleModel` and `ParticleFilterConfig`.
    """
    k_prop, k_res = jax.random.split(key) if config.resample else (key, None)
    particles, ll = _propagate(params, k_prop, belief, action, observation, model)
    belief = reweight(belief, ll, particles, config.weight_threshold)
    return _maybe_resample(k_res, belief, config)


# ----------------------------------------------------------------------------------------------
# The search protocol on particle beliefs (PFT-DPW).


@dataclasses.dataclass(frozen=True)
class ParticleBeliefModel:
    """Implements `npdpw.search.base.BeliefModel` for `ParticleBelief` beliefs (PFT-DPW).

    Attributes:
      model: the problem's `ParticleModel`.
      filter: `ParticleFilterConfig` of the belief update inside the tree.
      rollout_depth: the most steps of the rollout estimate at a new node (0 gives a value of 0).
      rollout_discount: discount of the rollout return (use the planner's discount).
      rollout_extra: None: always ``rollout_depth`` steps (separate from the tree depth); k >= 0:
        the new node's remaining depth plus k steps, at most ``rollout_depth`` (k = 0 is
        Algorithm 1's ``Rollout(hao, d - 1)``: every return spans the tree's depth).
    """

    model: ParticleModel
    filter: ParticleFilterConfig = ParticleFilterConfig()
    rollout_depth: int = 10
    rollout_discount: float = 0.8
    rollout_extra: int | None = None

    def __post_init__(self):
        if not (isinstance(self.rollout_depth, int) and self.rollout_depth >= 0):
            raise ValueError(f"ParticleBeliefModel.rollout_depth must be an int >= 0, got "
                             f"{self.rollout_depth!r}")
        if not (0.0 < self.rollout_discount <= 1.0):
            raise ValueError(f"ParticleBeliefModel.rollout_discount must be in (0, 1], got "
                             f"{self.rollout_discount!r}")
        if self.rollout_extra is not None and not (isinstance(self.rollout_extra, int) and self.rollout_extra >= 0):
            raise ValueError(f"ParticleBeliefModel.rollout_extra must be None or an int >= 0, got "
                             f"{self.rollout_extra!r}")

    def step(self, params, key, belief: ParticleBelief, action, depth=None) -> Transition:
        """B particle beliefs (leaves [B, P, ...]), actions [B, A], remaining depths [B] of the new
        beliefs (None: 0) -> `Transition`."""
        b = action.shape[0]
        keys = jax.random.split(key, b)
        steps = rollout_steps(self.rollout_depth, self.rollout_extra, depth, b)
        return jax.vmap(self._step_one, in_axes=(None, 0, 0, 0, 0))(params, keys, belief, action, steps)

    def sample_actions(self, params, key, belief: ParticleBelief, num: int):
        """[B, num, A] actions from ``model.sample_action``."""
        b = belief.log_weights.shape[0]
        keys = jax.random.split(key, b * num).reshape((b, num) + key.shape)
        inner = jax.vmap(self.model.sample_action, in_axes=(None, 0, None))
        return jax.vmap(inner, in_axes=(None, 0, 0))(params, keys, belief)

    def _terminal(self, params, states):
        if self.model.is_terminal is None:
            return jnp.zeros(states.shape[:1], bool)
        return jax.vmap(self.model.is_terminal, in_axes=(None, 0))(params, states).astype(bool)

    def _step_one(self, params, key, belief: ParticleBelief, action, steps) -> Transition:
        m = self.model
        k_pick, k_gen, k_prop, k_res, k_roll = jax.random.split(key, 5)
        # s_o ~ b, o ~ G(s_o, a)
        _, obs = m.generate(params, k_gen, sample(k_pick, belief), action)
        # every particle: s'_i, Z(o | s_i, a, s'_i), R(s_i, a, s'_i)
        particles, ll = _propagate(params, k_prop, belief, action, obs, m)
        rewards = jax.vmap(m.reward, in_axes=(None, 0, None, 0))(
            params, belief.particles, action, particles)
        new = reweight(belief, ll, particles, self.filter.weight_threshold)
        w = weights(new)
        reward = jnp.sum(jnp.where(new.active, w * rewards, 0.0))
        terminal = jnp.all(self._terminal(params, particles) | ~new.active)
        new = _maybe_resample(k_res, new, self.filter)
        value = self._rollout(params, k_roll, new, steps)
        return Transition(jnp.reshape(obs, (-1,)), reward, new, terminal, value)

    def _rollout(self, params, key, belief: ParticleBelief, steps):
        """Discounted return of ``steps`` (<= ``rollout_depth``) steps from a state drawn from the
        belief, plus gamma^steps ``model.leaf_value`` where it stops at a non-terminal state."""
        m = self.model
        k0, key = jax.random.split(key)
        s = sample(k0, belief)
        dtype = belief.particles.dtype
        live0 = jnp.ones((), bool) if m.is_terminal is None else ~m.is_terminal(params, s).astype(bool)
        if self.rollout_depth == 0:
            if m.leaf_value is None:
                return jnp.zeros((), dtype)
            return jnp.where(live0, m.leaf_value(params, s), 0.0).astype(dtype)

        def body(carry, xs):
            s, ret, disc, live = carry
            k, i = xs
            active = live & (i < steps)
            k_a, k_g = jax.random.split(k)
            if m.rollout_action is not None:
                a = m.rollout_action(params, k_a, s)
            else:
                a = m.sample_action(params, k_a, belief)
            s2, _ = m.generate(params, k_g, s, a)
            r = m.reward(params, s, a, s2)
            ret = ret + jnp.where(active, disc * r, 0.0)
            if m.is_terminal is not None:
                live = jnp.where(active, ~m.is_terminal(params, s2).astype(bool), live)
            s = jnp.where(active, s2, s)
            disc = jnp.where(active, disc * self.rollout_discount, disc)
            return (s, ret, disc, live), None

        init_carry = (s, jnp.zeros((), dtype), jnp.ones((), dtype), live0)
        (s, ret, disc, live), _ = jax.lax.scan(body, init_carry, (jax.random.split(key, self.rollout_depth),
                                                                  jnp.arange(self.rollout_depth)))
        if m.leaf_value is not None:
            ret = ret + jnp.where(live, disc * m.leaf_value(params, s), 0.0)
        return ret.astype(dtype)


def rollout_steps(rollout_depth: int, rollout_extra: int | None, depth, batch: int):
    """[B] int32 rollout steps of B new nodes: ``rollout_depth`` (``rollout_extra`` None), else
    min(depth + rollout_extra, rollout_depth) with ``depth`` [B] their remaining tree depth."""
    if rollout_extra is None or depth is None:
        full = rollout_depth if rollout_extra is None else min(rollout_extra, rollout_depth)
        return jnp.full((batch,), full, jnp.int32)
    return jnp.minimum(jnp.asarray(depth, jnp.int32) + rollout_extra, rollout_depth)


def batch_beliefs(beliefs: list[ParticleBelief]) -> ParticleBelief:
    """Stack single beliefs into a batched one (leaves [B, ...])."""
    return jax.tree.map(lambda *x: jnp.stack(x), *beliefs)
