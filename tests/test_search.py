"""Tests of the DPW search core on tiny problems built here.

The main toy is a 1-D linear-Gaussian POMDP with a Kalman-filter belief: the state moves by the
action plus noise and is observed with noise; the reward is -E[s'^2] under the updated belief.
From a belief centred at 0.7 the best first action is -0.7 (move to the origin at once).
"""

from __future__ import annotations

import math
import random
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npdpw.search import BeliefModel, DPWConfig, DPWPlanner, PlanResult, Transition

MU0 = 0.7
BEST = -MU0


class KalmanToy:
    """s' = s + a + N(0, q^2), o = s' + N(0, r^2), a in [lo, hi]; belief {mean [B], var [B]}."""

    def __init__(self, q=0.1, r=0.1, lo=-1.0, hi=1.0, round_obs=None, terminal_beyond=None,
                 value_scale=0.0):
        self.q, self.r, self.lo, self.hi = q, r, lo, hi
        self.round_obs = round_obs  # observations rounded to this grid (a discrete-obs problem)
        self.terminal_beyond = terminal_beyond  # |posterior mean| beyond this is terminal
        self.value_scale = value_scale

    def step(self, params, key, belief, action, depth=None):
        mu, var = belief["mean"], belief["var"]
        a = action[:, 0]
        k1, k2, k3 = jax.random.split(key, 3)
        s = mu + jnp.sqrt(var) * jax.random.normal(k1, mu.shape)
        s2 = s + a + self.q * jax.random.normal(k2, mu.shape)
        o = s2 + self.r * jax.random.normal(k3, mu.shape)
        if self.round_obs:
            o = jnp.round(o / self.round_obs) * self.round_obs
        mu_p, var_p = mu + a, var + self.q**2
        gain = var_p / (var_p + self.r**2)
        mu2, var2 = mu_p + gain * (o - mu_p), (1 - gain) * var_p
        reward = -(mu2**2 + var2)
        if self.terminal_beyond is None:
            terminal = jnp.zeros(mu.shape, bool)
        else:
            terminal = jnp.abs(mu2) > self.terminal_beyond
            reward = jnp.where(terminal, -10.0, reward)
        value = self.value_scale * reward
        return Transition(o[:, None], reward, {"mean": mu2, "var": var2}, terminal, value)

    def sample_actions(self, params, key, belief, num):
        b = belief["mean"].shape[0]
        return jax.random.uniform(key, (b, num, 1), jnp.float32, self.lo, self.hi)


class FiniteToy(KalmanToy):
    """The same POMDP with the finite action set {-1, -0.5, 0, 0.5, 1}."""

    ACTIONS = np.array([-1.0, -0.5, 0.0, 0.5, 1.0], np.float32)

    def sample_actions(self, params, key, belief, num):
        b = belief["mean"].shape[0]
        return jnp.broadcast_to(jnp.asarray(self.ACTIONS)[None, :num, None], (b, num, 1))


class ConstToy:
    """Deterministic: observation 0, reward 1, rollout value 10, never terminal (or always)."""

    def __init__(self, terminal=False):
        self.terminal = terminal

    def step(self, params, key, belief, action, depth=None):
        x = belief["x"]
        b = x.shape[0]
        return Transition(jnp.zeros((b, 1)), jnp.ones((b,)), {"x": x + 1},
                          jnp.full((b,), self.terminal), jnp.full((b,), 10.0))

    def sample_actions(self, params, key, belief, num):
        b = belief["x"].shape[0]
        return jax.random.uniform(key, (b, num, 1))


BELIEF = {"mean": np.float32(MU0), "var": np.float32(0.01)}
CONST, CONST_TERMINAL = ConstToy(), ConstToy(terminal=True)  # one compilation each


def make(model, **kw):
    return DPWPlanner(model, DPWConfig(**kw))


@pytest.fixture(scope="module")
def toy():
    return KalmanToy()


@pytest.fixture(scope="module")
def planner1(toy):
    return make(toy, batch_size=1, num_simulations=200)


@pytest.fixture(scope="module")
def planner8(toy):
    return make(toy, batch_size=8, num_simulations=200)


# --------------------------------------------------------------------------------------------
# Config


def test_config_defaults_are_papers_and_mctsjl():
    c = DPWConfig()
    assert (c.max_depth, c.discount) == (3, 0.8)  # the paper
    assert (c.k_action, c.alpha_action, c.k_observation, c.alpha_observation, c.exploration) == (
        10.0, 0.5, 10.0, 0.5, 1.0)  # MCTS.jl DPWSolver
    assert c.action_widening and c.batch_size >= 1
    with pytest.raises(dataclasses_frozen_error()):
        c.discount = 0.5  # frozen
    assert DPWConfig(**c.to_dict()) == c


def dataclasses_frozen_error():
    import dataclasses

    return dataclasses.FrozenInstanceError


@pytest.mark.parametrize("field,value", [
    ("num_simulations", -5), ("num_simulations", 0), ("num_simulations", 2.5),
    ("time_budget", -1.0), ("time_budget", 0.0), ("time_budget", float("inf")),
    ("k_action", 0.0), ("k_action", -1.0), ("k_observation", 0),
    ("alpha_action", 1.5), ("alpha_observation", -0.1),
    ("discount", 0.0), ("discount", 1.2), ("discount", -0.5),
    ("batch_size", 0), ("batch_size", 1.0), ("max_depth", 0), ("exploration", -1.0),
    ("num_proposed_actions", 0), ("action_widening", 1),
])
def test_bad_config_refused_naming_the_field(field, value):
    with pytest.raises(ValueError) as err:
        DPWConfig(**{field: value})
    msg = str(err.value)
    assert field in msg and "\n" not in msg


def test_config_needs_a_budget():
    with pytest.raises(ValueError, match="num_simulations or time_budget"):
        DPWConfig(num_simulations=None, time_budget=None)
    DPWConfig(num_simulations=None, time_budget=0.1)


def test_protocol_is_checkable(toy):
    assert isinstance(toy, BeliefModel)
    with pytest.raises(TypeError, match="sample_actions"):
        DPWPlanner(object.__new__(type("NoModel", (), {"step": lambda *a: None})))


def test_bad_model_output_shape_is_reported():
    class BadReward(ConstToy):
        def step(self, params, key, belief, action, depth=None):
            t = super().step(params, key, belief, action, depth)
            return t._replace(reward=t.reward[:, None])

    with pytest.raises(ValueError, match="reward"):
        make(BadReward(), num_simulations=4).plan(None, jax.random.key(0), {"x": np.zeros(1)})


# --------------------------------------------------------------------------------------------
# Plan quality


def test_finds_best_first_action_equally_well_at_batch_1_and_8(planner1, planner8, toy):
    """The best first action is -0.7: 10 plans of 200 simulations at batch 1 and at batch 8 find
    it (mean error under 0.25 each), equally well (within 3 standard errors + 0.03), and one plan of
    1,000 at batch 8 within 0.15; the default rule ("q") returns the highest root Q."""
    errs = {}
    for name, planner in (("b1", planner1), ("b8", planner8)):
        plans = [planner.plan(None, jax.random.key(100 + i), BELIEF) for i in range(10)]
        for res in plans:
            assert isinstance(res, PlanResult) and res.q == pytest.approx(np.nanmax(res.root_q))
            assert res.action[0] == res.root_actions[np.nanargmax(res.root_q), 0]
        errs[name] = np.array([abs(res.action[0] - BEST) for res in plans])
    m1, m8 = errs["b1"].mean(), errs["b8"].mean()
    se = math.sqrt(errs["b1"].var(ddof=1) / 10 + errs["b8"].var(ddof=1) / 10)
    assert abs(m1 - m8) < 3 * se + 0.03, (errs, m1, m8)
    assert max(m1, m8) < 0.25, errs
    res = make(toy, num_simulations=1000, batch_size=8).plan(None, jax.random.key(1), BELIEF)
    assert abs(res.action[0] - BEST) < 0.15, res.action


def test_finite_action_set_without_action_widening():
    planner = make(FiniteToy(), action_widening=False, num_proposed_actions=5,
                   num_simulations=600, exploration=0.1, batch_size=8, pad_to_batch_size=True)
    res = planner.plan(None, jax.random.key(3), BELIEF)
    np.testing.assert_array_equal(np.sort(res.root_actions[:, 0]), FiniteToy.ACTIONS)
    assert res.action[0] == -0.5  # the closest to -0.7 (checked by hand, margin ~0.05 in Q)
    tree = res.tree
    b_actions = tree.b_actions
    for h in range(tree.num_belief_nodes):  # every visited node holds all 5 actions
        assert len(b_actions[h]) == (5 if tree.b_visits[h] > 0 else 0)


class ArmsToy:
    """A deterministic bandit: the actions ``actions`` proposed in that order, reward shift + scale
    x a (params = (shift, scale), so one compilation serves every scale), rollout value 0. At
    max_depth 1 every return is the reward, so Q(a) = shift + scale x a exactly."""

    def __init__(self, actions):
        self.actions = np.asarray(actions, np.float32)

    def step(self, params, key, belief, action, depth=None):
        shift, scale = params
        b = belief["x"].shape[0]
        return Transition(jnp.zeros((b, 1)), shift + scale * action[:, 0], {"x": belief["x"] + 1},
                          jnp.zeros((b,), bool), jnp.zeros((b,)))

    def sample_actions(self, params, key, belief, num):
        b = belief["x"].shape[0]
        return jnp.broadcast_to(jnp.asarray(self.actions)[None, :num, None], (b, num, 1))


ARMS = ArmsToy([0.0, 0.5, 1.0])
ARMS_BELIEF = {"x": np.float32(0.0)}


@pytest.mark.parametrize("sims,visits,by_visits", [(5, [1, 3, 1], 0.5), (7, [1, 3, 3], 1.0)])
def test_final_action_visits_is_the_most_visited_child_ties_by_q(sims, visits, by_visits):
    """The presets' rule (``final_action="visits"``) against the default "q". Q(a) = a, c = 0 (UCB
    is the greedy argmax Q), one action more while |C| <= N^0.5: actions 0 and 0.5 at N = 0 and 1,
    then 0.5 (the best tried) at N = 2, 3, action 1 at N = 4 and then 1 again. After 5
    simulations 0.5 has the most (3), 1.0 the highest Q; after 7, 0.5 and 1.0 tie at 3 and the tie
    goes to the higher Q."""
    base = dict(num_simulations=sims, batch_size=1, max_depth=1, exploration=0.0, k_action=1.0,
                alpha_action=0.5, num_proposed_actions=3)
    params = (np.float32(0.0), np.float32(1.0))
    by_q = make(ARMS, **base).plan(params, jax.random.key(0), ARMS_BELIEF)
    res = make(ARMS, final_action="visits", **base).plan(params, jax.random.key(0), ARMS_BELIEF)
    for r in (by_q, res):  # the same search: the rule only reads it
        np.testing.assert_array_equal(r.root_actions[:, 0], ARMS.actions)
        assert r.root_n.tolist() == visits
        np.testing.assert_array_equal(r.root_q, ARMS.actions)
    assert by_q.action[0] == 1.0 and by_q.action_index == 2
    assert res.action[0] == by_visits and res.action_index == ARMS.actions.tolist().index(by_visits)
    assert res.q == by_visits


def test_normalize_q_makes_ucb_blind_to_the_scale_of_the_rewards():
    """``normalize_q``: UCB on (Q - min) / (max - min) over a node's children. Two actions, all at
    once, c = 1, 12 simulations. Rewards 0 and 1 (raw Q is its own normalisation): each once,
    then the better one while 1 + k / sqrt(n) >= k (k = sqrt(log N)), until N = 10 where the worse
    scores sqrt(log 10) = 1.517 > 1 + 1.517 / 3 = 1.506 and gets its second visit: [2, 10].
    Rewards 3 and 1027 (x 1024, + 3): normalised, the same [2, 10]; raw, the worse is never
    visited again (1024 ahead against k < 2): [1, 11]."""
    base = dict(num_simulations=12, batch_size=1, max_depth=1, action_widening=False,
                num_proposed_actions=2, exploration=1.0)
    unit, big = (np.float32(0.0), np.float32(2.0)), (np.float32(3.0), np.float32(2048.0))  # a in {0, 0.5}
    key = jax.random.key(0)
    raw_unit = make(ARMS, **base).plan(unit, key, ARMS_BELIEF)
    norm_unit = make(ARMS, normalize_q=True, **base).plan(unit, key, ARMS_BELIEF)
    raw_big = make(ARMS, **base).plan(big, key, ARMS_BELIEF)
    norm_big = make(ARMS, normalize_q=True, **base).plan(big, key, ARMS_BELIEF)
    np.testing.assert_array_equal(raw_big.root_q, [3.0, 1027.0])
    assert raw_unit.root_n.tolist() == norm_unit.root_n.tolist() == norm_big.root_n.tolist() == [2, 10]
    assert raw_big.root_n.tolist() == [1, 11]
    assert all(r.action[0] == 0.5 for r in (raw_unit, norm_big, raw_big))


# --------------------------------------------------------------------------------------------
# Tree invariants


def _check_invariants(res: PlanResult, cfg: DPWConfig):
    t = res.tree
    assert t.num_belief_nodes == res.num_belief_nodes == t.beliefs.size
    assert t.num_action_nodes == res.num_action_nodes
    # Nothing left in flight; visits add up.
    assert all(p == 0 for p in t.a_pending)
    assert t.a_visits == t.a_done
    assert t.b_visits[0] == res.num_simulations == int(res.root_n.sum())
    b_actions, b_terminal, b_depth, b_parent = t.b_actions, t.b_terminal, t.b_depth, t.b_parent
    for h in range(t.num_belief_nodes):
        n, acts = t.b_visits[h], b_actions[h]
        assert n == sum(t.a_visits[a] for a in acts)
        if cfg.action_widening:
            # A new action only while |C(h)| <= k N(h)^alpha, N(h) counted before the visit.
            bound = 0 if n == 0 else 1 + math.floor(cfg.k_action * (n - 1) ** cfg.alpha_action
                                                    + 1e-9)
            assert len(acts) <= bound, (h, n, len(acts))
        if b_terminal[h] or b_depth[h] == 0:
            assert not acts
    for a in range(t.num_action_nodes):
        n, ch = t.a_visits[a], t.a_children[a]
        assert len(set(ch)) == len(ch)  # distinct children
        bound = 0 if n == 0 else 1 + math.floor(cfg.k_observation * (n - 1) **
                                                cfg.alpha_observation + 1e-9)
        assert len(ch) <= bound, (a, n, len(ch))
        assert set(t.a_samples[a]) == set(ch)
        for h in ch:
            assert b_parent[h] == a
            assert b_depth[h] == b_depth[t.a_parent[a]] - 1


@pytest.mark.parametrize("batch", [1, 8])
def test_widening_invariants(toy, batch):
    cfg = DPWConfig(num_simulations=400, batch_size=batch, k_action=1.0, alpha_action=0.4,
                    k_observation=1.0, alpha_observation=0.3, max_depth=3)
    res = DPWPlanner(toy, cfg).plan(None, jax.random.key(4), BELIEF)
    _check_invariants(res, cfg)
    assert max(res.tree.b_depth) <= cfg.max_depth
    assert min(res.tree.b_depth) == 0  # small widening constants: the tree reaches the limit


def test_repeated_observations_are_merged_into_distinct_children():
    model = KalmanToy(round_obs=0.5)  # observations on a 0.5 grid: few distinct outcomes
    cfg = DPWConfig(num_simulations=300, batch_size=4, max_depth=3, pad_to_batch_size=True)
    res = DPWPlanner(model, cfg).plan(None, jax.random.key(5), BELIEF)
    _check_invariants(res, cfg)
    t = res.tree
    for a in range(t.num_action_nodes):
        obs = [t.observation(h).tobytes() for h in t.a_children[a]]
        assert len(set(obs)) == len(obs)  # one child per distinct observation
    # Repeats were generated (sampled in proportion) and the search went deeper instead.
    assert any(len(t.a_samples[a]) > len(t.a_children[a]) for a in range(t.num_action_nodes))
    assert res.num_expansions > res.num_belief_nodes - 1


def test_terminal_transitions_end_the_simulation():
    cfg = DPWConfig(num_simulations=50, batch_size=1, k_observation=0.5, alpha_observation=0.0)
    res = DPWPlanner(CONST_TERMINAL, cfg).plan(None, jax.random.key(6), {"x": np.zeros(1)})
    t = res.tree
    assert all(t.b_terminal[1:]) and all(v == 0 for v in t.b_visits[1:])
    # Terminal: the value (10) is ignored and nothing follows, so every return is r = 1.
    np.testing.assert_allclose(res.root_q, 1.0)


def test_rollout_value_at_new_nodes_and_depth_limit():
    # One root action (k_a < 1) and one observation child (k_o < 1): the first simulation
    # creates the child (r + gamma V = 1 + 0.8 * 10); later ones reach depth 0 there.
    base = dict(num_simulations=10, batch_size=1, max_depth=1, k_action=0.5, alpha_action=0.0,
                k_observation=0.5, alpha_observation=0.0)
    res = make(CONST, **base).plan(None, jax.random.key(7), {"x": np.zeros(1)})
    assert res.root_n.tolist() == [10]
    assert res.root_q[0] == pytest.approx((9.0 + 9 * 1.0) / 10)  # Algorithm 1: 0 at depth 0
    res = make(CONST, value_at_depth_limit=True, **base).plan(
        None, jax.random.key(7), {"x": np.zeros(1)})
    assert res.root_q[0] == pytest.approx(9.0)


# --------------------------------------------------------------------------------------------
# Budgets and the count of simulations


def test_simulation_count_is_real(toy):
    # Depth 50 with no terminal: every simulation ends in exactly one expansion, so the number
    # of simulations reported must equal the rows the model stepped and the backups at the root.
    planner = make(toy, num_simulations=123, batch_size=1, max_depth=50)
    rows = []
    expand = planner._expand

    def counting_expand(params, key, counter, leaves, actions, depths, treedef):
        rows.append(actions.shape[0])
        return expand(params, key, counter, leaves, actions, depths, treedef=treedef)

    planner._expand = counting_expand
    res = planner.plan(None, jax.random.key(8), BELIEF)
    assert res.num_simulations == 123 == res.num_expansions == sum(rows) == len(rows)
    assert int(res.root_n.sum()) == res.tree.b_visits[0] == 123
    assert res.num_belief_nodes == 124
    assert res.num_model_calls == len(rows) + 1 + (res.num_action_nodes - 1) // 16  # + proposals
    # Batched: same accounting (padding rows are not counted as expansions).
    res8 = make(toy, num_simulations=123, batch_size=8, max_depth=50).plan(
        None, jax.random.key(8), BELIEF)
    assert res8.num_simulations == res8.num_expansions == int(res8.root_n.sum()) == 123


@pytest.mark.parametrize("batch", [1, 8])
def test_time_budget_is_kept(toy, batch):
    planner = make(toy, num_simulations=None, time_budget=0.3, batch_size=batch)
    planner.compile(None, BELIEF)
    t0 = time.perf_counter()
    res = planner.plan(None, jax.random.key(9), BELIEF)
    wall = time.perf_counter() - t0
    # The search checks its deadline between rounds, so it stops within one round of it. A
    # search that ignored the budget would never stop (no simulation limit); a loaded 2-core
    # machine can stall one round for a while, hence the generous bound.
    assert 0.3 <= res.elapsed <= wall <= 0.3 + 1.0, (res.elapsed, wall)
    assert res.num_simulations == int(res.root_n.sum()) > 10
    assert 0 < res.model_time < res.elapsed


def test_simulation_budget_wins_when_first(toy):
    res = make(toy, num_simulations=37, time_budget=30.0, batch_size=8).plan(
        None, jax.random.key(10), BELIEF)
    assert res.num_simulations == 37 and res.elapsed < 30.0


# --------------------------------------------------------------------------------------------
# Batch 1 is exactly the sequential algorithm


def reference_pft_dpw(planner: DPWPlanner, key, belief, num_simulations):
    """A plain recursive PFT-DPW / Algorithm 1, calling the planner's jitted model functions in
    the same order, to check that batch 1 is exactly the sequential algorithm."""
    cfg = planner.config
    rng = random.Random()
    from npdpw.search.dpw import _key_seed

    rng.seed(_key_seed(key))
    leaves, treedef = jax.tree.flatten(belief)
    counter = [0]
    beliefs = {0: [np.asarray(x)[None] for x in leaves]}

    def propose(h):
        out = np.asarray(planner._propose(None, key, counter[0], beliefs[h], treedef=treedef))
        counter[0] += 1
        return list(out[0])

    pools = {0: propose(0)}
    C, N, Nha, Q, Cha, R, term, actions = {0: []}, {0: 0}, {}, {}, {}, {}, {}, {}
    ids = [1]

    def next_action(h):
        if not pools[h]:
            pools[h] = propose(h)
        return pools[h].pop(0)

    def simulate(h, d):
        if d == 0:
            return 0.0
        if len(C[h]) <= cfg.k_action * N[h] ** cfg.alpha_action + 1e-9:  # ActionProgWiden
            ha = (h, len(C[h]))
            C[h].append(ha)
            actions[ha] = next_action(h)
            Nha[ha], Q[ha], Cha[ha] = 0, 0.0, []
        else:
            k = cfg.exploration * math.sqrt(math.log(N[h])) if N[h] > 1 else 0.0
            best, ha = -math.inf, None
            for c in C[h]:
                v = Q[c] + k * (1.0 / math.sqrt(Nha[c]))
                if v > best:
                    best, ha = v, c
        if len(Cha[ha]) <= cfg.k_observation * Nha[ha] ** cfg.alpha_observation + 1e-9:
            out = planner._expand(None, key, counter[0], beliefs[h],
                                  np.asarray(actions[ha])[None], np.asarray([d - 1], np.int32),
                                  treedef=treedef)
            counter[0] += 1
            out = [np.asarray(x) for x in out]
            r, t, v = (float(x) for x in out[1][:, 0])
            b2 = ids[0]
            ids[0] += 1
            beliefs[b2] = [x[:1] for x in out[3:]]
            pools[b2] = list(out[2][0])
            C[b2], N[b2], R[b2], term[b2] = [], 0, r, t > 0.5
            Cha[ha].append(b2)
            total = r + cfg.discount * (0.0 if t > 0.5 else v)
        else:
            b2 = Cha[ha][int(rng.random() * len(Cha[ha]))]
            r = R[b2]
            total = r + cfg.discount * (0.0 if term[b2] else simulate(b2, d - 1))
        N[h] += 1
        Nha[ha] += 1
        Q[ha] = total if Nha[ha] == 1 else Q[ha] + (total - Q[ha]) / Nha[ha]
        return total

    for _ in range(num_simulations):
        simulate(0, cfg.max_depth)
    return np.array([Q[c] for c in C[0]]), np.array([Nha[c] for c in C[0]])


@pytest.mark.parametrize("widening", [dict(), dict(k_action=2.0, k_observation=1.0,
                                                     alpha_observation=0.3, max_depth=4)])
def test_batch1_is_exactly_the_sequential_algorithm(toy, widening):
    cfg = dict(num_simulations=250, batch_size=1, merge_repeated_observations=False, **widening)
    planner = make(toy, **cfg)
    key = jax.random.key(11)
    res = planner.plan(None, key, BELIEF)
    q, n = reference_pft_dpw(planner, key, BELIEF, 250)
    np.testing.assert_array_equal(res.root_n, n)
    np.testing.assert_allclose(res.root_q, q, rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------------------------
# The optional prepare hook (per-node work done once, lazily: NPT-DPW's encoder cache)


class PrepareToy(KalmanToy):
    """The Kalman toy with a ``ready`` flag that only ``prepare`` sets: the reward of a step is
    the parent's flag, so a step from an unprepared belief shows up as reward 0."""

    def prepare(self, params, belief):
        return {**belief, "ready": jnp.ones_like(belief["ready"])}

    def step(self, params, key, belief, action, depth=None):
        tr = super().step(params, key, {"mean": belief["mean"], "var": belief["var"]}, action, depth)
        new = {**tr.belief, "ready": jnp.zeros_like(belief["ready"])}  # children start unprepared
        return tr._replace(reward=belief["ready"].astype(jnp.float32), belief=new)


@pytest.mark.parametrize("batch", [1, 8])
def test_prepare_runs_once_before_a_nodes_first_expansion(batch):
    planner = make(PrepareToy(), batch_size=batch, num_simulations=120, k_action=1.0,
                   k_observation=1.0, alpha_observation=0.3)
    res = planner.plan(None, jax.random.key(3), {**BELIEF, "ready": np.float32(0.0)})
    tree = res.tree
    assert all(r == 1.0 for r in tree.b_reward[1:])  # every step started from a prepared parent
    expanded = [h for h in range(tree.num_belief_nodes) if tree.b_node[h] is not None]
    assert len(expanded) > 1  # the tree has inner nodes besides the root
    assert res.num_prepared == len(expanded)  # once per expanded node, root included
    ready = [float(tree.belief(h)["ready"]) for h in range(tree.num_belief_nodes)]
    assert all(ready[h] == 1.0 for h in expanded)  # the stored belief is the prepared one
    leaves = [h for h in range(tree.num_belief_nodes) if tree.b_node[h] is None]
    assert leaves and all(ready[h] == 0.0 for h in leaves)  # leaves never paid for it


@pytest.mark.parametrize("batch", [1, 8])
def test_prepare_at_2_leaves_a_nodes_first_expansion_unprepared(batch):
    """``prepare_at`` 2 (issue 37): a node expands once with the belief it was made with and is
    prepared before its second expansion, so the nodes expanded only once never pay for it."""
    cfg = dict(batch_size=batch, num_simulations=160, k_action=1.0, k_observation=1.0,
               alpha_observation=0.3, merge_repeated_observations=False)
    res = make(PrepareToy(), prepare_at=2, **cfg).plan(None, jax.random.key(3), {**BELIEF, "ready": np.float32(0.0)})
    tree = res.tree
    a_parent, b_parent, reward = tree.a_parent, tree.b_parent, tree.b_reward
    children = {}
    for h in range(1, tree.num_belief_nodes):
        children.setdefault(a_parent[b_parent[h]], []).append(h)
    twice = [h for h, ch in children.items() if len(ch) >= 2]
    assert twice and any(len(ch) == 1 for h, ch in children.items() if h != 0)
    for h, ch in children.items():
        got = [reward[c] for c in sorted(ch)]
        if h == 0:  # the root is prepared before the search
            assert got == [1.0] * len(ch)
        elif len(ch) == 1:  # expanded once: never prepared
            assert got == [0.0], h
        elif batch == 1:  # the first expansion unprepared, prepared before the second
            assert got == [0.0] + [1.0] * (len(ch) - 1), h
        else:  # two expansions in one round's call are both its second's: prepared before both
            assert got[1:] == [1.0] * (len(ch) - 1), h
    assert res.num_prepared == 1 + sum(1 for h in twice if h != 0)
    once = make(PrepareToy(), **cfg).plan(None, jax.random.key(3), {**BELIEF, "ready": np.float32(0.0)})
    assert res.num_prepared < once.num_prepared
    with pytest.raises(ValueError, match="prepare_at"):
        make(PrepareToy(), prepare_at=0, **cfg)


@pytest.mark.parametrize("budget", [dict(num_simulations=5), dict(num_simulations=5, pad_to_batch_size=True),
                                    dict(num_simulations=300), dict(time_budget=0.3)])
def test_compile_covers_every_call_a_plan_makes_and_no_more(budget):
    """After `DPWPlanner.compile` a plan traces nothing new; under a simulation budget below the
    batch size the batch sizes above its bucket are not compiled (a round never holds them)."""
    planner = make(PrepareToy(), batch_size=64, k_action=1.0, k_observation=1.0, alpha_observation=0.3, **budget)
    belief = {**BELIEF, "ready": np.float32(0.0)}
    traced = []

    def listen(event, secs, **kw):
        if event == "/jax/core/compile/jaxpr_trace_duration":
            traced.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        planner.compile(None, belief, jax.random.key(0))
        n = len(traced)
        for seed in range(3):
            planner.plan(None, jax.random.key(seed), belief)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert n > 0 and len(traced) == n  # compile traced; planning traced nothing new
    want = ([64] if budget.get("pad_to_batch_size") else [1, 2, 4, 8]) if budget.get("num_simulations") == 5 else None
    if want is not None:
        assert planner.buckets() == want
    else:
        assert planner.buckets() == [1, 2, 4, 8, 16, 32, 64]


def _stats_by_hand(res: PlanResult, max_depth: int) -> tuple[list[int], list[int], int]:
    """(nodes visited per depth, revisited per depth, deepest node) recounted from the tree."""
    tree = res.tree
    depth = [max_depth - d for d in tree.b_depth]
    visited = [sum(1 for h, dh in enumerate(depth) if dh == k and tree.b_visits[h] >= 1) for k in range(max_depth + 1)]
    revisited = [sum(1 for h, dh in enumerate(depth) if dh == k and tree.b_visits[h] >= 2)
                 for k in range(max_depth + 1)]
    return visited, revisited, max(depth)


@pytest.mark.parametrize("batch", [1, 8])
def test_tree_stats_say_deep_when_deep_and_flat_when_flat(batch):
    """A search built to be deep (one outcome per action node, few actions: every simulation goes
    on below the root) reports visits at every depth; one built to be flat (an outcome per visit,
    as the shipped k_observation 10 makes below about 100 visits) reports none below the root."""
    toy = KalmanToy()
    deep = make(toy, num_simulations=200, max_depth=4, batch_size=batch, k_action=1.0, alpha_action=0.25,
                k_observation=1.0, alpha_observation=0.0).plan(None, jax.random.key(0), BELIEF)
    flat = make(toy, num_simulations=200, max_depth=4, batch_size=batch, k_action=1.0, alpha_action=0.5,
                k_observation=10.0, alpha_observation=0.5).plan(None, jax.random.key(0), BELIEF)
    for res in (deep, flat):
        visited, revisited, depth = _stats_by_hand(res, 4)
        s = res.stats
        assert (s.visited, s.revisited, s.depth) == (visited, revisited, depth)
        assert sum(s.nodes) == res.num_belief_nodes and s.root_actions == len(res.root_n)
        assert s.to_dict() == res.summary()["tree"]
    assert deep.stats.depth == 4 and all(v > 0 for v in deep.stats.visited[:4])
    assert deep.stats.revisited[3] > 0 and deep.stats.outcomes_root <= 2.0  # widen while |C(ha)| <= 1
    assert flat.stats.depth == 1 and flat.stats.visited_below_root == 0 and sum(flat.stats.revisited[1:]) == 0
    assert flat.stats.outcomes_root > 5  # every visit of a root action made a new outcome
    assert flat.stats.nodes[1] == flat.num_belief_nodes - 1
