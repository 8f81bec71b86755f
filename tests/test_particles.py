"""Tests of the generic weighted-particle belief and its PFT-DPW belief model.

Toy: a 1-D random walk s' = s + a + N(0, q^2) observed as o = s' + N(0, r^2); the reward is
-|s'|^2, so from states around 0.7 the best first action is -0.7.
"""

from __future__ import annotations

import dataclasses
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.stats import norm

from npdpw.search import (
    BeliefModel,
    DPWConfig,
    DPWPlanner,
    ParticleBelief,
    ParticleBeliefModel,
    ParticleFilterConfig,
    ParticleModel,
    particles as pf,
)

Q, R = 0.1, 0.1


def generate(params, key, s, a):
    k1, k2 = jax.random.split(key)
    s2 = s + a + Q * jax.random.normal(k1, s.shape)
    return s2, s2 + R * jax.random.normal(k2, s.shape)


def log_likelihood(params, s, a, s2, o):
    return norm.logpdf(o, s2, R).sum()


def reward(params, s, a, s2):
    return -jnp.sum(s2**2)


def sample_action(params, key, belief):
    return jax.random.uniform(key, (1,), minval=-1.0, maxval=1.0)


def is_terminal(params, s):
    return jnp.abs(s[0]) > 5.0


MODEL = ParticleModel(generate, log_likelihood, reward, sample_action, is_terminal=is_terminal)
# One random draw per particle (cheaper to compile): the observation is the new state itself.
WALK = ParticleModel(lambda p, k, s, a: (s + a + Q * jax.random.normal(k, s.shape),) * 2,
                     log_likelihood, reward, sample_action)


def static_model(log_lik):
    """Particles do not move; the likelihood of o under particle s is log_lik(s, o)."""
    return ParticleModel(
        generate=lambda p, k, s, a: (s, s),
        log_likelihood=lambda p, s, a, s2, o: log_lik(s2, o),
        reward=lambda p, s, a, s2: jnp.sum(s2),
        sample_action=sample_action,
    )


GAUSS = static_model(lambda s, o: norm.logpdf(o[0], s[0], 0.5))


STILL = static_model(lambda s, o: jnp.zeros(()))  # every particle explains everything
X9 = np.linspace(-1.0, 1.0, 9, dtype=np.float32)[:, None]


@pytest.fixture(scope="module")
def prior():
    return pf.init(X9)


def gauss_loglik(x, o, sigma=0.5):
    """[P] log N(o; x_i, sigma^2), computed in numpy."""
    x = np.asarray(x)[:, 0]
    return (-0.5 * ((o - x) / sigma) ** 2 - np.log(sigma * np.sqrt(2 * np.pi))).astype(np.float32)


def test_init_normalises(prior):
    np.testing.assert_allclose(pf.weights(prior), np.full(9, 1 / 9), rtol=1e-6)
    assert bool(prior.active.all())
    w = np.array([1.0, 1.0, 2.0, 0.0, 1.0, 1.0, 1.0, 1.0, 2.0], np.float32)
    with np.errstate(divide="ignore"):
        b = pf.init(X9, np.log(w))
    np.testing.assert_allclose(pf.weights(b), w / 10, rtol=1e-6)
    assert b.active.tolist() == [True] * 3 + [False] + [True] * 5
    assert float(pf.effective_sample_size(prior)) == pytest.approx(9.0, rel=1e-5)


def test_reweight_matches_bayes_rule_on_known_likelihood(prior):
    post = pf.reweight(prior, gauss_loglik(X9, 0.3))
    x = np.linspace(-1, 1, 9)
    w = np.exp(-0.5 * ((0.3 - x) / 0.5) ** 2)
    w /= w.sum()
    np.testing.assert_allclose(pf.weights(post), w, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(np.log(np.exp(np.asarray(post.log_weights)).sum()), 0.0,
                               atol=1e-6)
    np.testing.assert_allclose(pf.mean(post), [np.sum(w * x)], rtol=1e-5)
    # The same through `update` (particles propagated by the model, here unchanged).
    upd = pf.update(None, jax.random.key(0), prior, jnp.zeros(1), jnp.array([0.3]), model=GAUSS)
    np.testing.assert_allclose(pf.weights(upd), w, rtol=1e-5, atol=1e-7)


def test_low_weight_particles_switched_off(prior):
    x = np.array(X9)
    x[8, 0] = 8.0  # 16 sigma from o = 0: normalised weight ~1e-56 < 1e-9
    b = pf.init(x)
    post = pf.reweight(b, gauss_loglik(x, 0.0))
    assert post.active.tolist() == [True] * 8 + [False]
    assert float(post.log_weights[8]) == -np.inf
    np.testing.assert_allclose(float(pf.weights(post).sum()), 1.0, rtol=1e-6)
    assert int(pf.num_active(post)) == 8
    # Threshold 0 keeps every particle with a non-zero weight.
    kept = pf.reweight(b, gauss_loglik(x, 0.0, sigma=1.0), weight_threshold=0.0)
    assert bool(kept.active.all())
    # A switched-off particle stays off whatever it would explain later.
    again = pf.reweight(post, gauss_loglik(x, 8.0))
    assert not bool(again.active[8])
    # The paper's threshold sits between these two: 1e-8 stays, 1e-10 goes.
    ll = np.log(np.array([1e-8, 1e-10] + [1.0] * 7, np.float32))
    post = pf.reweight(prior, ll)
    assert post.active.tolist() == [True, False] + [True] * 7


def test_compact_keeps_the_heaviest(prior):
    post = pf.reweight(prior, gauss_loglik(X9, 1.0, sigma=0.1))  # only particles near 1 survive
    n = int(pf.num_active(post))
    assert 0 < n < 9
    small = pf.compact(post, 4)
    assert small.particles.shape == (4, 1) and int(pf.num_active(small)) == min(n, 4)
    if n <= 4:
        np.testing.assert_allclose(pf.mean(small), pf.mean(post), rtol=1e-5)


def test_observation_no_particle_explains_keeps_prior(prior):
    post = pf.reweight(prior, np.full((9,), -np.inf, np.float32))
    np.testing.assert_allclose(pf.weights(post), pf.weights(prior), rtol=1e-6)
    assert bool(post.active.all())


def test_vmapped_update_equals_looped():
    rng = np.random.default_rng(1)
    beliefs = [pf.init(rng.normal(i, 1.0, (16, 1)).astype(np.float32)) for i in range(4)]
    actions = jnp.array([[0.1], [0.2], [-0.3], [0.0]])
    obs = jnp.array([[0.5], [1.0], [1.5], [3.5]])
    upd_keys = jax.random.split(jax.random.key(2), 4)
    looped = [pf.update(None, upd_keys[i], beliefs[i], actions[i], obs[i], model=WALK)
              for i in range(4)]
    batched = jax.vmap(lambda k, b, a, o: pf.update(None, k, b, a, o, model=WALK))(
        upd_keys, pf.batch_beliefs(beliefs), actions, obs)
    for i in range(4):
        for x, y in zip(looped[i], jax.tree.map(lambda v: v[i], batched)):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-5, atol=1e-6)


def test_propagate_sees_the_observation():
    # State [c, x]: a hidden drift c and an observed position x; the observation fixes x, and the
    # filter learns c (as a pushing problem learns a centre of mass from measured poses).
    sig = 0.05
    drift = ParticleModel(
        generate=lambda p, k, s, a: (s.at[1].add(a[0] + s[0]),) * 2,
        log_likelihood=lambda p, s, a, s2, o: norm.logpdf(o[1], s[1] + a[0] + s[0], sig),
        reward=lambda p, s, a, s2: -jnp.abs(s2[1]),
        sample_action=sample_action,
        propagate=lambda p, k, s, a, o: s.at[1].set(o[1]),
    )
    c = np.linspace(-0.5, 0.5, 11, dtype=np.float32)
    b = pf.init(np.stack([c, np.zeros_like(c)], 1))
    x, true_c = 0.0, 0.2
    for i, key in enumerate(jax.random.split(jax.random.key(11), 3)):
        x = x + 0.1 + true_c + sig * float(np.random.default_rng(i).normal())
        b = pf.update(None, key, b, jnp.array([0.1]), jnp.array([true_c, x]), model=drift)
    np.testing.assert_allclose(np.asarray(b.particles[:, 1]), x, rtol=1e-6)  # x set from o
    assert abs(float(pf.mean(b)[0]) - true_c) < 0.06


def test_sample_draws_by_weight():
    b = pf.init(np.array([[0.0], [1.0]], np.float32), np.log(np.array([0.8, 0.2], np.float32)))
    draws = pf.sample(jax.random.key(3), b, 4000)
    assert draws.shape == (4000, 1)
    assert float(draws.mean()) == pytest.approx(0.2, abs=0.03)
    assert pf.sample(jax.random.key(3), b).shape == (1,)


def test_resampling_with_jitter():
    logw = np.log(np.array([1e-3] * 8 + [1.0], np.float32))  # ESS ~ 1: resample
    b = pf.init(X9, logw)
    r = pf.resample(jax.random.key(4), b)
    np.testing.assert_allclose(pf.weights(r), np.full(9, 1 / 9), rtol=1e-6)
    assert bool(r.active.all()) and np.allclose(np.asarray(r.particles), 1.0)  # all copies
    cfg = ParticleFilterConfig(resample=True, jitter_scale=0.05)
    r = pf.update(None, jax.random.key(4), b, jnp.zeros(1), jnp.zeros(1), model=STILL, config=cfg)
    np.testing.assert_allclose(pf.weights(r), np.full(9, 1 / 9), rtol=1e-6)
    p = np.asarray(r.particles)
    assert 0.01 < p.std() < 0.1 and abs(p.mean() - 1) < 0.1
    # A healthy belief (ESS 9 >= 0.5 * 9) is not resampled.
    u = pf.update(None, jax.random.key(4), pf.init(X9), jnp.zeros(1), jnp.zeros(1), model=STILL,
                  config=cfg)
    np.testing.assert_array_equal(np.asarray(u.particles), np.asarray(X9))


def test_bad_filter_config_refused():
    for kw in (dict(weight_threshold=-1.0), dict(resample_threshold=0.0),
               dict(jitter_scale=-0.1)):
        with pytest.raises(ValueError, match=next(iter(kw))):
            ParticleFilterConfig(**kw)
    with pytest.raises(ValueError, match="rollout_depth"):
        ParticleBeliefModel(MODEL, rollout_depth=-1)


# --------------------------------------------------------------------------------------------
# The PFT-DPW belief model


@pytest.fixture(scope="module")
def belief_model():
    # No rollout here (test_terminal_and_rollout_value covers it): cheaper to compile.
    return ParticleBeliefModel(MODEL, rollout_depth=0)


@pytest.fixture(scope="module")
def pft_plans(belief_model):
    """Three PFT-DPW plans from a belief around 0.7 (one compilation: padded batches)."""
    planner = DPWPlanner(belief_model, DPWConfig(num_simulations=400, batch_size=8,
                                                 pad_to_batch_size=True))
    belief = pf.init(np.random.default_rng(8).normal(0.7, 0.1, (32, 1)).astype(np.float32))
    return [planner.plan(None, jax.random.key(9 + i), belief) for i in range(3)]


def test_belief_model_implements_protocol(belief_model, pft_plans):
    # The planner checks the protocol's shapes when it compiles; here check what it stored.
    assert isinstance(belief_model, BeliefModel)
    tree = pft_plans[0].tree
    rewards, parents = tree.b_reward, tree.b_parent
    for h in range(1, 40):  # the reward is the posterior-weighted mean of -s'^2 (G_PF)
        b = tree.belief(h)
        assert isinstance(b, ParticleBelief) and b.particles.shape == (32, 1)
        w = np.exp(b.log_weights.astype(np.float64))
        assert w.sum() == pytest.approx(1.0, rel=1e-5)
        assert rewards[h] == pytest.approx(-np.sum(w * b.particles[:, 0] ** 2), rel=1e-4,
                                           abs=1e-5)
        o = tree.observation(h)
        assert o.shape == (1,)
        # Bayes: the posterior mean lies between the predicted mean (prior mean + a) and o.
        a = tree.action(parents[h])[0]
        prior = tree.belief(tree.a_parent[parents[h]])
        predicted = np.sum(np.exp(prior.log_weights) * prior.particles[:, 0]) + a
        post = np.sum(w * b.particles[:, 0])
        assert (post - predicted) * (o[0] - predicted) >= -0.01
        assert abs(post - predicted) <= abs(o[0] - predicted) + 0.05
    assert np.abs(pft_plans[0].root_actions).max() <= 1.0


def test_terminal_and_rollout_value():
    # Deterministic: s' = s + a, observed exactly; reward 1 per step; terminal beyond |s| > 5.
    det = ParticleModel(
        generate=lambda p, k, s, a: (s + a, s + a),
        log_likelihood=lambda p, s, a, s2, o: -jnp.sum((o - s2) ** 2),
        reward=lambda p, s, a, s2: jnp.ones(()),
        sample_action=lambda p, k, b: jnp.ones((1,)),
        is_terminal=lambda p, s: jnp.abs(s[0]) > 5.0,
    )
    bm = ParticleBeliefModel(det, rollout_depth=4, rollout_discount=0.5)
    b = pf.batch_beliefs([pf.init(np.full((4, 1), 0.0, np.float32)),
                          pf.init(np.full((4, 1), 5.5, np.float32))])
    tr = jax.jit(bm.step)(None, jax.random.key(7), b, jnp.ones((2, 1)))
    # From 1: rollout of 4 steps at +1 per step -> 1 + .5 + .25 + .125 (never beyond 5).
    assert float(tr.value[0]) == pytest.approx(1.875)
    assert tr.terminal.tolist() == [False, True]


def test_pft_dpw_finds_best_first_action(pft_plans):
    # Q(a) ~ -(0.7 + a)^2 is flat near the optimum and each root action gets few visits, so
    # check the mean error of a few plans (a random action's is about 0.75).
    errs = [abs(r.action[0] + 0.7) for r in pft_plans]
    assert np.mean(errs) < 0.2, errs
    res = pft_plans[0]
    assert res.num_simulations == 400 == int(res.root_n.sum())


# Deterministic line: s' = s + 1, observed exactly; the reward is the new state, so each return
# shows which steps were summed; terminal beyond 4.5.
LINE = ParticleModel(
    generate=lambda p, k, s, a: (s + a, s + a),
    log_likelihood=lambda p, s, a, s2, o: -jnp.sum((o - s2) ** 2),
    reward=lambda p, s, a, s2: s2[0],
    sample_action=lambda p, k, b: jnp.ones((1,)),
    is_terminal=lambda p, s: s[0] > 4.5,
)


def _line_return(s, steps, discount=0.5):
    """Hand-computed rollout from state s: rewards s + 1, s + 2, ... discounted, stopping after the
    first terminal state (> 4.5), which still counts."""
    ret, disc = 0.0, 1.0
    if s > 4.5:
        return 0.0
    for _ in range(steps):
        s += 1.0
        ret += disc * s
        disc *= discount
        if s > 4.5:
            break
    return ret


@pytest.mark.parametrize("extra", [None, 0, 1])
def test_rollout_steps_follow_the_remaining_depth(extra):
    """step(..., depth): the rollout runs depth + rollout_extra steps (at most rollout_depth; all
    of them when rollout_extra is None), discounted, stopping after a terminal state."""
    depth_limit = 3
    bm = ParticleBeliefModel(LINE, rollout_depth=depth_limit, rollout_discount=0.5, rollout_extra=extra)
    starts = np.array([0.0, 0.0, 0.0, 2.0, 2.0, 4.0], np.float32)  # new states 1, 1, 1, 3, 3, 5
    depths = np.array([0, 1, 2, 1, 2, 2], np.int32)
    b = pf.batch_beliefs([pf.init(np.full((3, 1), s, np.float32)) for s in starts])
    step = jax.jit(bm.step)
    tr = step(None, jax.random.key(7), b, jnp.ones((6, 1)), jnp.asarray(depths))
    n = [depth_limit if extra is None else min(d + extra, depth_limit) for d in depths]
    expected = [_line_return(float(s) + 1.0, k) for s, k in zip(starts, n)]
    # By hand: from 1 the rewards are 2, 3, 4 (discounts 1, .5, .25); from 3 they are 4, then 5 at a
    # terminal state, and nothing after; from the terminal 5 the rollout is worth 0.
    assert {None: [4.5, 4.5, 4.5, 6.5, 6.5, 0.0], 0: [0.0, 2.0, 3.5, 4.0, 6.5, 0.0],
            1: [2.0, 3.5, 4.5, 6.5, 6.5, 0.0]}[extra] == expected
    np.testing.assert_allclose(tr.value, expected, rtol=1e-6)
    np.testing.assert_allclose(tr.reward, starts + 1.0, rtol=1e-6)
    assert tr.terminal.tolist() == [False] * 5 + [True]
    # No depth given counts as depth 0.
    none = step(None, jax.random.key(7), b, jnp.ones((6, 1)))
    n0 = depth_limit if extra is None else min(extra, depth_limit)
    np.testing.assert_allclose(none.value, [_line_return(float(s) + 1.0, n0) for s in starts], rtol=1e-6)


def test_rollout_steps_helper():
    assert pf.rollout_steps(3, None, jnp.array([0, 2]), 2).tolist() == [3, 3]
    assert pf.rollout_steps(3, 0, jnp.array([0, 1, 2, 5]), 4).tolist() == [0, 1, 2, 3]
    assert pf.rollout_steps(3, 2, jnp.array([0, 1, 2]), 3).tolist() == [2, 3, 3]
    assert pf.rollout_steps(3, 1, None, 2).tolist() == [1, 1]
    assert pf.rollout_steps(3, 5, None, 1).tolist() == [3]


def test_rollout_adds_the_leaf_value_where_it_stops_on_a_non_terminal_state():
    """With ``ParticleModel.leaf_value`` V, a rollout that uses up its steps on a non-terminal
    state adds discount^steps V(end); one that reaches a terminal state adds nothing; with
    rollout_depth 0 the value is V of the new state itself."""
    leafy = dataclasses.replace(LINE, leaf_value=lambda p, s: 100.0 + s[0])
    starts = np.array([0.0, 0.0, 2.0, 4.0], np.float32)  # new states 1, 1, 3, 5 (5 is terminal)
    depths = np.array([0, 2, 2, 2], np.int32)
    b = pf.batch_beliefs([pf.init(np.full((3, 1), s, np.float32)) for s in starts])
    tr = jax.jit(ParticleBeliefModel(leafy, rollout_depth=3, rollout_discount=0.5, rollout_extra=0).step)(
        None, jax.random.key(7), b, jnp.ones((4, 1)), jnp.asarray(depths))
    # From 1, 0 steps: V(1) = 101. From 1, 2 steps: 2 + .5 * 3 + .25 V(3) = 3.5 + 25.75.
    # From 3: 4, then 5 is terminal (counted, no V). From 5 (terminal): 0.
    np.testing.assert_allclose(tr.value, [101.0, 3.5 + 0.25 * 103.0, 4.0 + 0.5 * 5.0, 0.0], rtol=1e-6)
    flat = jax.jit(ParticleBeliefModel(leafy, rollout_depth=0).step)(None, jax.random.key(7), b, jnp.ones((4, 1)))
    np.testing.assert_allclose(flat.value, [101.0, 101.0, 103.0, 0.0], rtol=1e-6)
