"""The pushing planners (`npdpw.pushing`) on the shipped checkpoints: beliefs, filters, choices."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npdpw.models import pnp as pnp_lib
from npdpw import pushing
from npdpw.search import particles as pf
from sim.dataset import load_dataset
from sim.push import compose
from sim.tables import get_table

RUN = "checkpoints/default"
# Small searches: one compiled batch shape (4) per model; a simulation budget, not a clock.
DPW = pushing.DEFAULT_DPW.replace(num_simulations=200, time_budget=None, batch_size=4)


@pytest.fixture(scope="module")
def models():
    return pushing.load_models(RUN)


@pytest.fixture(scope="module")
def table():
    return get_table("open")


@pytest.fixture(scope="module")
def npt(models, table):
    return pushing.make_agent("npt", table, models, dpw=DPW)


@pytest.fixture(scope="module")
def pft(models, table):
    return pushing.make_agent("pft16", table, models, dpw=DPW)


@pytest.fixture(scope="module")
def pushes():
    """Held-out-style real pushes from the shipped dataset: (angles [N, K], outcomes, valid, coms)."""
    ds = load_dataset(f"{RUN}/pushes.npz")
    idx = np.arange(ds.n_objects)[ds.valid[:, :10].all(axis=1)][-8:]
    return ds.angles[idx], ds.outcomes[idx], ds.coms[idx]


def test_make_agent_names_and_errors(models, table):
    for name, cls in [("npt", pushing.NPTAgent), ("pft30", pushing.PFTAgent), ("oracle", pushing.PFTAgent),
                      ("greedy", pushing.GreedyAgent), ("random", pushing.RandomAgent)]:
        assert isinstance(pushing.make_agent(name, table, models, dpw=DPW), cls)
    with pytest.raises(ValueError, match="unknown planner 'pft0'"):
        pushing.make_agent("pft0", table, models)
    with pytest.raises(ValueError, match="unknown planner 'mcts'.*npt"):
        pushing.make_agent("mcts", table, models)
    with pytest.raises(ValueError, match="needs the PNP"):
        pushing.make_agent("npt", table, models._replace(pnp=None))
    with pytest.raises(ValueError, match="rollout_policy"):
        pushing.make_agent("npt", table, models, rollout_policy="smart")
    assert pushing.make_agent("npt", table, models, budget=2.5).config.time_budget == 2.5
    rs = pushing.make_agent("pft30rs", table, models, dpw=DPW)
    assert rs.num_particles == 30 and rs.filter_config.resample and rs.name == "pft30rs"


def test_npt_step_appends_the_push_and_composes_the_pose(npt, models, table):
    model = npt.planner.model
    b0 = npt.reset(None, np.array([0.1, -0.2, 0.5], np.float32))
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), b0)
    prepared = jax.jit(model.prepare)(models.pnp, batch)  # jitted: eagerly, each op compiles on its own
    q = pnp_lib.encode(models.pnp, batch.history, batch.mask)
    np.testing.assert_allclose(prepared.z_mean, q.mean, atol=1e-6)
    action = jnp.array([[0.5], [0.5 + math.pi]], jnp.float32)
    tr = jax.jit(model.step)(models.pnp, jax.random.key(0), prepared, action, jnp.zeros((2,), jnp.int32))
    assert tr.observation.shape == (2, 3) and tr.belief.history.shape == batch.history.shape
    np.testing.assert_array_equal(np.asarray(tr.belief.mask).sum(axis=1), [1, 1])
    rows = np.asarray(tr.belief.history[:, 0])
    np.testing.assert_allclose(rows[:, 0], [0.0, -math.pi], atol=1e-5)  # angle relative to the yaw
    np.testing.assert_allclose(compose(np.asarray(batch.pose), rows[:, 1:]), tr.observation, atol=1e-5)
    np.testing.assert_allclose(tr.reward, table.reward(np.asarray(tr.observation)[:, :2]), atol=1e-4)
    # pushing along the block's yaw moves it forward along the yaw, the opposite push backward
    fwd = np.array([math.cos(0.5), math.sin(0.5)])
    moved = (np.asarray(tr.observation)[:, :2] - np.array([0.1, -0.2])) @ fwd
    assert moved[0] > 0.02 and moved[1] < -0.02


def test_npt_history_keeps_the_first_real_pushes(models, table):
    agent = pushing.make_agent("npt", table, models, dpw=DPW, max_history=2)
    agent.precompile = False  # only the belief is looked at: no search to compile
    belief = agent.reset(None, np.zeros(3, np.float32))
    assert belief.history.shape == (2 + DPW.max_depth, 4)  # room for the tree's own pushes
    poses = [np.array([0.1 * (i + 1), 0.0, 0.0], np.float32) for i in range(4)]
    for p in poses:
        belief = agent.observe(None, belief, 0.0, p)
    assert int(belief.mask.sum()) == 2  # only the first two real pushes are kept
    np.testing.assert_allclose(belief.history[:2, 1], [0.1, 0.1], atol=1e-6)
    np.testing.assert_allclose(belief.pose, poses[-1])
    q = pnp_lib.encode(models.pnp, belief.history[None], belief.mask[None])
    np.testing.assert_allclose(belief.z_mean, q.mean[0], atol=1e-6)


def test_npt_prepares_only_expanded_nodes(npt):
    belief = npt.reset(None, np.array(npt.problem.table.start, np.float32))
    res = npt.act(jax.random.key(1), belief).plan
    expanded = sum(n is not None for n in res.tree.b_node)
    assert res.num_prepared == expanded < res.num_belief_nodes // 2


def test_pft_filter_moves_particles_and_finds_the_com(pft, models, pushes):
    """Ten real pushes per object: the posterior mean COM beats the prior mean (the centre)."""
    angles, outcomes, coms = pushes
    prior_err, post_err = [], []
    agent = pushing.PFTAgent(pft.problem, models.sup, 64, dpw=DPW, compact=False)
    agent.precompile = False  # only the filter is looked at: no search to compile
    for obj in range(len(coms)):
        belief = agent.reset(jax.random.key(obj), np.zeros(3, np.float32))
        pose = np.zeros(3, np.float32)
        for k in range(10):
            new = np.asarray(compose(pose, outcomes[obj, k]), np.float32)
            belief = pf.update(models.sup, jax.random.key(k), belief, jnp.asarray([angles[obj, k] + pose[2]]),
                               jnp.asarray(new), model=pft.belief_model.model)
            pose = new
        np.testing.assert_allclose(np.asarray(belief.particles)[:, :3], np.tile(pose, (64, 1)), atol=1e-6)
        post = np.asarray(pf.mean(belief))[3:]
        prior_err.append(np.linalg.norm(coms[obj]))
        post_err.append(np.linalg.norm(post - coms[obj]))
    assert np.mean(post_err) < 0.6 * np.mean(prior_err), (post_err, prior_err)


def test_pft_compacts_switched_off_particles(models, table):
    pft = pushing.make_agent("pft16", table, models, dpw=DPW)
    pft.precompile = False  # only the belief is looked at: no search to compile
    belief = pft.reset(jax.random.key(0), np.zeros(3, np.float32))
    assert belief.particles.shape == (16, 5)
    # an observation far from every prediction but one: most particles switch off
    low = belief.log_weights.at[3:].set(-40.0)
    belief = pft._ready(pf.init(belief.particles, low, weight_threshold=1e-9))
    assert belief.particles.shape[0] == 4 and int(pf.num_active(belief)) == 3


def test_oracle_has_one_particle_at_the_true_com(models, table):
    oracle = pushing.make_agent("oracle", table, models, dpw=DPW)
    oracle.precompile = False  # only the belief is looked at: no search to compile
    with pytest.raises(ValueError, match="true COM"):
        oracle.reset(None, np.zeros(3))
    b = oracle.reset(None, np.zeros(3), np.array([0.02, -0.01]))
    np.testing.assert_allclose(b.particles, [[0, 0, 0, 0.02, -0.01]], atol=1e-7)


@pytest.mark.parametrize("name", ["npt", "pft16", "greedy"])
def test_first_push_goes_towards_the_goal(name, models, table, npt, pft):
    """On the open table the goal lies straight ahead (+x): every planner pushes roughly along +x."""
    agent = {"npt": npt, "pft16": pft}.get(name) or pushing.make_agent(name, table, models)
    belief = agent.reset(jax.random.key(0), np.array(table.start, np.float32), np.zeros(2))
    cosines = [math.cos(agent.act(jax.random.key(i), belief).action) for i in range(5)]
    # Q estimates of a 200-simulation search are noisy: NPT-DPW pushes backwards on 1 of 20 keys
    # (measured with and without the decoder calibration), so one of the 5 may.
    assert np.median(cosines) > 0.7 and sum(c < 0.0 for c in cosines) <= 1, cosines


def test_random_agent_and_decisions(models, table):
    agent = pushing.make_agent("random", table, models)
    s = agent.reset(None, np.zeros(3))
    acts = [agent.act(jax.random.key(i), s).action for i in range(20)]
    assert all(0.0 <= a < 2 * math.pi for a in acts) and np.std(acts) > 1.0
    np.testing.assert_allclose(agent.observe(None, s, 0.0, np.ones(3)), np.ones(3))


def test_terminal_off_table_and_in_goal(table):
    problem = pushing.PushProblem(table)
    poses = jnp.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [table.goal[0], table.goal[1], 0.0]])
    np.testing.assert_array_equal(problem.terminal(poses), [False, True, True])


def test_throughput_cli_prints_table_and_json(capsys):
    from npdpw.analysis import throughput

    assert throughput.main(["--budgets", "0.05", "--plans", "2", "--planners", "npt", "--batch", "1", "4", "--json"]) == 0
    out = capsys.readouterr().out
    res = __import__("json").loads(out.strip().splitlines()[-1])
    assert [r["batch"] for r in res["rows"]] == [1, 4]
    cell = res["rows"][1]["cells"][0]
    assert cell["plans"] == 2 and cell["sims_mean"] > 0 and 0.04 < cell["elapsed_mean"] < 0.1
    assert "npt" in res["batched_over_batch1"] and "| npt | 4 |" in out
    # FLOPs counted from the jaxprs: an expansion row at batch 4 costs what it costs at batch 1
    # (the rows are independent), and no planner runs faster than its matmul ceiling
    one, four = res["rows"][0]["cells"][0], cell
    assert one["mflops_per_sim"] > 0.1 and "MFLOP / sim" in out
    assert 0 < cell["share_of_ceiling"] < 1 and cell["ceiling_sims_per_s"] > cell["sims_mean"] / cell["elapsed_mean"]
    assert abs(four["mflops_per_sim"] - one["mflops_per_sim"]) < 0.2 * one["mflops_per_sim"]
    assert throughput.main(["--budgets", "0"]) == 2
    assert throughput.main(["--planners", "random"]) == 2
    assert "error" in capsys.readouterr().out


# ----------------------------------------------------------------------------------------------
# The relative push angle: a yaw and an angle that are not symmetric (a sign error, or the world
# angle used as the relative one, gives a different number), through the tree and real pushes.

YAWS = np.array([0.7, -2.5], np.float32)
WORLD = np.array([2.0, 2.0], np.float32)
REL = np.array([1.3, 4.5 - 2 * math.pi])  # angle_wrap(action - yaw): 1.3 and -1.783 (not -1.3, 2.7 / 1.783)


def test_npt_history_rows_hold_the_relative_angle_and_block_frame_outcome(npt, models):
    """NPT-DPW's history row k is (angle_wrap(action - yaw before the push), the block-frame
    outcome), written the same way in the tree and by real pushes. A tree step writes it into the
    new row, composes the new pose from the stored outcome, and samples that outcome from the
    decoder at the relative angle; `observe` of real pushes stores it row after row."""
    from sim.config import angle_wrap

    np.testing.assert_allclose(angle_wrap(WORLD.astype(np.float64) - YAWS), REL, atol=1e-6)
    model, pnp = npt.planner.model, models.pnp
    poses = np.stack([np.array([0.1, -0.2, YAWS[0]]), np.array([0.3, 0.1, YAWS[1]])]).astype(np.float32)
    history = np.zeros((2, npt.capacity, 4), np.float32)
    history[:, 0] = [0.4, 0.09, 0.01, 0.05]  # one earlier push: the new row goes to slot 1
    mask = np.zeros((2, npt.capacity), bool)
    mask[:, 0] = True
    # jitted as in test_npt_step_appends_the_push_and_composes_the_pose (the same shapes: one compile)
    belief = jax.jit(model.prepare)(pnp, pushing.NPTBelief(jnp.asarray(poses), jnp.asarray(history), jnp.asarray(mask),
                                                           jnp.zeros((2, pnp.config.latent_dim)),
                                                           jnp.ones((2, pnp.config.latent_dim))))
    belief = belief._replace(z_std=jnp.zeros_like(belief.z_std))  # z = z_mean exactly
    tr = jax.jit(model.step)(pnp, jax.random.key(3), belief, jnp.asarray(WORLD[:, None]), jnp.zeros((2,), jnp.int32))
    rows = np.asarray(tr.belief.history)
    np.testing.assert_array_equal(np.asarray(tr.belief.mask).sum(axis=1), [2, 2])
    np.testing.assert_array_equal(rows[:, 0], history[:, 0])  # earlier rows untouched
    np.testing.assert_allclose(rows[:, 1, 0], REL, atol=1e-5)
    out = rows[:, 1, 1:]
    np.testing.assert_allclose(tr.observation, compose(poses.astype(np.float64), out.astype(np.float64)), atol=1e-5)
    np.testing.assert_allclose(tr.belief.pose, tr.observation, atol=1e-6)
    np.testing.assert_allclose(tr.reward, npt.problem.reward(np.asarray(tr.observation)), atol=1e-3)
    # The outcome is a draw from p(o | rel, z): close to that decoder's prediction, and far more
    # likely there than at the mirrored angle (yaw - action), the world angle, action + yaw or the
    # opposite push.
    z = belief.z_mean

    def loglik(angle):
        return np.asarray(pnp_lib.decode(pnp, z, jnp.asarray(angle, jnp.float32)[:, None]).log_prob(jnp.asarray(out)))

    g = pnp_lib.decode(pnp, z, jnp.asarray(REL, jnp.float32)[:, None])
    assert np.all(np.abs((out - np.asarray(g.mean)) / np.asarray(g.std)) < 5.0)
    right = loglik(REL)
    for wrong in (-REL, WORLD, WORLD + YAWS, REL + math.pi):
        assert np.all(right > loglik(wrong) + 20.0), (wrong, right, loglik(wrong))

    # Real pushes (`observe`): the rows of three pushes from yaws 0.7, 0.9 and 2.5
    pose = np.array([0.1, -0.2, YAWS[0]], np.float64)
    pushes = [  # (world action, block-frame outcome, expected relative angle)
        (2.0, np.array([0.08, 0.03, 0.2]), 1.3),  # yaw 0.7
        (0.2, np.array([0.06, -0.04, 1.6]), -0.7),  # yaw 0.9
        (0.3, np.array([0.05, 0.02, -0.1]), -2.2),  # yaw 2.5: -2.2, not 2.2 or 4.08
    ]
    belief = pushing.empty_belief(models.pnp, pose.astype(np.float32), npt.capacity)
    for action, outcome, _ in pushes:
        new_pose = np.asarray(compose(pose, outcome))
        belief = npt.observe(None, belief, action, new_pose.astype(np.float32))
        pose = new_pose
    assert int(belief.mask.sum()) == 3
    expected = np.array([[rel, *o] for _, o, rel in pushes])
    np.testing.assert_allclose(np.asarray(belief.history)[:3], expected, atol=2e-5)
    np.testing.assert_allclose(belief.pose, pose, atol=1e-6)
    q = pnp_lib.encode(models.pnp, belief.history[None], belief.mask[None])
    np.testing.assert_allclose(belief.z_mean, q.mean[0], atol=1e-6)


def test_pft_model_uses_the_relative_angle_and_block_frame_outcome(models, table):
    from npdpw.models import supervised as sup_lib
    from sim.push import block_frame_outcome

    m = pushing.pft_model(pushing.PushProblem(table))
    s = jnp.array([0.1, -0.2, YAWS[0], 0.02, -0.01], jnp.float32)
    a = jnp.array([WORLD[0]], jnp.float32)
    outcome = np.array([0.08, 0.03, 0.2], np.float32)
    obs = jnp.asarray(compose(np.asarray(s[:3], np.float64), outcome.astype(np.float64)), jnp.float32)

    def ref(angle, o):
        return float(sup_lib.predict(models.sup, s[None, 3:], jnp.array([[angle]], jnp.float32)).log_prob(o[None])[0])

    ll = float(m.log_likelihood(models.sup, s, a, m.propagate(models.sup, None, s, a, obs), obs))
    assert ll == pytest.approx(ref(REL[0], jnp.asarray(outcome)), abs=1e-2)
    s2, pose = m.generate(models.sup, jax.random.key(0), s, a)
    np.testing.assert_allclose(s2[3:], s[3:])
    out = block_frame_outcome(s[:3], pose)
    assert ref(REL[0], out) > max(ref(-REL[0], out), ref(WORLD[0], out)) + 20.0


# ----------------------------------------------------------------------------------------------
# Rollouts: discounting, the step limit and stopping at a terminal pose, with a scripted model.

STRIP = get_table("strip")  # start (-0.75, 0), goal (0.75, 0); a 0.3 m strip for x in [-0.5, 1]


def _forward(pose, angles):
    """A deterministic model: every push moves the block 0.1 m forward in its own frame."""
    mean = jnp.broadcast_to(jnp.array([0.1, 0.0, 0.0], jnp.float32), (angles.shape[0], 3))
    return pnp_lib.Gaussian(mean, jnp.zeros_like(mean))


def _eq1(x, y):
    d = math.hypot(x - 0.75, y)
    on = (-0.5 <= x <= 1.0 and abs(y) <= 0.15) or (-1.05 <= x <= -0.45 and abs(y) <= 0.3)
    return -10.0 * d - 100.0 * (not on) + 10000.0 * (on and d <= 0.2)


@pytest.mark.parametrize("draws", ["per_push", "batched"])
@pytest.mark.parametrize("policy", ["greedy", "random"])
def test_rollout_discounts_limits_steps_and_stops_at_terminal(policy, draws):
    problem = pushing.PushProblem(STRIP, rollout_depth=3, rollout_policy=policy, discount=0.8, rollout_draws=draws)
    key = jax.random.key(0)
    run = jax.jit(lambda pose, steps: problem.rollout(key, pose, _forward, steps))
    start = jnp.array([-0.75, 0.0, 0.0], jnp.float32)
    # x: -0.65, -0.55, -0.45 -> rewards -14, -13, -12
    assert _eq1(-0.65, 0) == pytest.approx(-14.0) and _eq1(-0.45, 0) == pytest.approx(-12.0)
    full = -14.0 + 0.8 * -13.0 + 0.64 * -12.0
    for steps, expected in [(0, 0.0), (1, -14.0), (2, -14.0 - 10.4), (3, full)]:
        assert float(run(start, steps)) == pytest.approx(expected, abs=1e-3), steps
    assert float(jax.jit(lambda pose: problem.rollout(key, pose, _forward))(start)) == pytest.approx(full, abs=1e-3)
    # Facing +y from y = 0.02: y = 0.12 (on the strip), then 0.22 (fell); the fall counts once.
    side = jnp.array([0.0, 0.02, math.pi / 2], jnp.float32)
    fell = _eq1(0.0, 0.12) + 0.8 * _eq1(0.0, 0.22)
    assert _eq1(0.0, 0.22) < -100.0
    assert float(run(side, 3)) == pytest.approx(fell, abs=1e-3)
    assert float(run(side, 1)) == pytest.approx(_eq1(0.0, 0.12), abs=1e-3)
    # Into the goal at x = 0.6 (d = 0.15): +10000 once, then nothing more.
    near = jnp.array([0.5, 0.0, 0.0], jnp.float32)
    assert float(run(near, 3)) == pytest.approx(10000.0 - 1.5, abs=1e-2)
    # A rollout from a terminal pose (in the goal, or off the table) is worth 0.
    assert float(run(jnp.array([0.75, 0.0, 0.0], jnp.float32), 3)) == 0.0
    assert float(run(jnp.array([0.0, 0.5, 0.0], jnp.float32), 3)) == 0.0
    assert float(pushing.PushProblem(STRIP, rollout_depth=0).rollout(key, start, _forward)) == 0.0


def _along(pose, actions):
    """A noisy model: a push moves the block 0.1 m along its world angle (sd 0.03 m)."""
    a = (actions if actions.ndim == 1 else actions[:, 0]) - pose[2]
    mean = 0.1 * jnp.stack([jnp.cos(a), jnp.sin(a), jnp.zeros_like(a)], -1)
    return pnp_lib.Gaussian(mean, jnp.full_like(mean, 0.03))


def test_batched_rollout_draws_are_the_same_distribution():
    """``rollout_draws`` "batched" (issue 37) draws other random numbers from the same
    distribution: over 2,048 keys the greedy rollout's mean return matches the per-push draws'
    within 4 standard errors, with angles alone and with (angle, offset) actions."""
    start = jnp.array([-0.75, 0.0, 0.3], jnp.float32)
    keys = jax.random.split(jax.random.key(5), 2048)
    for action_dim in (1, 2):
        means = {}
        for draws in ("per_push", "batched"):
            problem = pushing.PushProblem(STRIP, rollout_depth=5, discount=0.8, action_dim=action_dim,
                                          rollout_draws=draws)
            ret = np.asarray(jax.jit(jax.vmap(lambda k: problem.rollout(k, start, _along)))(keys))
            means[draws] = (ret.mean(), ret.std() / math.sqrt(len(ret)))
        (a, sa), (b, sb) = means["per_push"], means["batched"]
        assert abs(a - b) < 4 * math.hypot(sa, sb), (action_dim, means)
    with pytest.raises(ValueError, match="rollout_draws must be one of"):
        pushing.search_settings({"rollout_draws": "once"})


@pytest.mark.parametrize("leaf", ["euclidean", "geodesic"])
def test_rollout_adds_the_leaf_value_where_it_stops_short_of_a_terminal_pose(leaf):
    """gamma^pushes V(end pose) is added where the rollout ends on the table (steps used up) and
    not where it ends terminal (fell, or reached the goal: the goal's reward is already in)."""
    problem = pushing.PushProblem(STRIP, rollout_depth=3, discount=0.8, leaf_value=leaf, leaf_speed=0.1)
    key = jax.random.key(0)
    run = jax.jit(lambda pose, steps: problem.rollout(key, pose, _forward, steps))
    v = lambda x, y: float(problem.leaf(jnp.array([x, y, 0.0], jnp.float32)))
    start = jnp.array([-0.75, 0.0, 0.0], jnp.float32)
    assert float(run(start, 0)) == pytest.approx(v(-0.75, 0.0), rel=1e-5)
    assert float(run(start, 1)) == pytest.approx(-14.0 + 0.8 * v(-0.65, 0.0), rel=1e-4)
    full = -14.0 + 0.8 * -13.0 + 0.64 * -12.0 + 0.512 * v(-0.45, 0.0)
    assert float(run(start, 3)) == pytest.approx(full, rel=1e-4)
    side = jnp.array([0.0, 0.02, math.pi / 2], jnp.float32)  # falls on the second push: no leaf value
    assert float(run(side, 3)) == pytest.approx(_eq1(0.0, 0.12) + 0.8 * _eq1(0.0, 0.22), abs=1e-3)
    near = jnp.array([0.5, 0.0, 0.0], jnp.float32)  # into the goal: +10000 once, no leaf value after it
    assert float(run(near, 3)) == pytest.approx(10000.0 - 1.5, abs=1e-2)
    assert float(run(jnp.array([0.0, 0.5, 0.0], jnp.float32), 3)) == 0.0  # from off the table
    # V: the goal's reward, discounted by the pushes to reach it at 0.1 m each, less Eq. 1 on the way.
    assert v(0.75 - 0.2, 0.0) == pytest.approx(10000.0, rel=1e-4)  # at the goal radius: n = 0
    n = 0.5 / 0.1  # 0.7 m from the goal: 5 pushes to its radius
    dist = sum(0.8 ** (k - 1) * (0.7 - 0.1 * k) for k in range(1, 6))
    assert v(0.05, 0.0) == pytest.approx(10000.0 * 0.8 ** (n - 1) - 10.0 * dist, rel=1e-4)
    xs = np.linspace(-0.75, 0.5, 6)
    assert np.all(np.diff([v(x, 0.0) for x in xs]) > 0)  # nearer the goal is worth more
    assert float(pushing.PushProblem(STRIP, rollout_depth=0, leaf_value=leaf).rollout(key, start, _forward)) == \
        pytest.approx(v(-0.75, 0.0), rel=1e-5)


def test_geodesic_leaf_value_sees_the_bend_and_the_planners_share_it(models):
    """On the bend a pose across the table's missing corner is nearer the goal in a straight line but
    worth less by the geodesic value; NPT-DPW's and PFT-DPW's rollouts both add it."""
    bend = get_table("sim/tables_json/bend.json")
    geo = pushing.PushProblem(bend, leaf_value="geodesic")
    euc = pushing.PushProblem(bend, leaf_value="euclidean")
    # across: nearer the goal in a straight line than along, but further from it along the corridor
    along, across = jnp.array([-0.2, 0.0, 0.0]), jnp.array([-0.3, 0.12, 0.0])
    assert float(bend.goal_distance(across[:2])) < float(bend.goal_distance(along[:2]))
    assert float(euc.leaf(across)) > float(euc.leaf(along))
    assert float(geo.leaf(across)) < float(geo.leaf(along))
    for name in ("npt", "oracle"):
        agent = pushing.make_agent(name, bend, models, dpw=DPW, leaf_value="geodesic")
        assert agent.problem.leaf_value == "geodesic"
    pft = pushing.make_agent("oracle", bend, models, dpw=DPW, leaf_value="geodesic")
    assert pft.belief_model.model.leaf_value is not None
    assert pushing.make_agent("oracle", bend, models, dpw=DPW, search="alg1").belief_model.model.leaf_value is None
    assert pushing.make_agent("oracle", bend, models, search="alg1").problem.leaf_value == "none"
    assert pushing.make_agent("npt", bend, models).problem.leaf_value == "geodesic"  # the default: lookahead


@pytest.mark.parametrize("field,value", [("leaf_value", "astar"), ("leaf_speed", 0.0), ("leaf_speed", "fast"),
                                         ("leaf_speed", float("nan"))])
def test_bad_leaf_settings_are_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"PushProblem.{field}"):
        pushing.search_settings({field: value})
    with pytest.raises(ValueError, match=f"PushProblem.{field}"):
        pushing.PushProblem(STRIP, **{field: value})


# ----------------------------------------------------------------------------------------------
# The shipped search settings (`DEFAULT_DPW`), not the small test config above.


def test_planners_use_the_shipped_search_settings(models, table, monkeypatch):
    from npdpw import experiment

    sims = pushing.DEFAULT_DPW.replace(num_simulations=96, time_budget=None)
    assert sims.num_simulations == 96 and sims.time_budget is None
    for name in ("npt", "pft10"):
        agent = pushing.make_agent(name, table, models, dpw=sims)
        assert agent.config == sims and agent.planner.config == sims
        assert pushing.make_agent(name, table, models).config == pushing.DEFAULT_DPW
        timed = pushing.make_agent(name, table, models, budget=0.5)
        assert timed.config == pushing.DEFAULT_DPW.replace(time_budget=0.5, num_simulations=None)
        p = agent.problem
        assert p.discount == pushing.DEFAULT_DPW.discount
        assert {k: getattr(p, k) for k in pushing.DEFAULT_ROLLOUT} == pushing.DEFAULT_ROLLOUT
    # The experiment's simulation budget: only num_simulations / time_budget of DEFAULT_DPW change.
    monkeypatch.setattr(pushing, "use_sync_dispatch", lambda: None)  # no process-wide JAX setting
    cfg = experiment.ExperimentConfig(tables=("open",), planners=("npt", "pft10"), budgets=(96,), trials=1,
                                      budget_unit="simulations", engine="mujoco", checkpoint=RUN)
    ctx = experiment.TrialContext(cfg)
    for name in ("npt", "pft10"):
        assert ctx.agent(experiment.TrialSpec("open", name, 96.0, 0)).config == sims
    ctx = experiment.TrialContext(cfg.replace(budget_unit="seconds", budgets=(0.5,)))
    assert ctx.agent(experiment.TrialSpec("open", "npt", 0.5, 0)).config == pushing.DEFAULT_DPW.replace(
        time_budget=0.5, num_simulations=None)


def test_the_readmes_library_snippet_runs(capsys):
    """The README's library snippet runs as written: NPT-DPW with the shipped settings, 0.5 s on the
    ring (a time budget: every batch size up to 64 compiles, which the next test reuses)."""
    import os
    import re

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    text = open(os.path.join(root, "README.md")).read()
    m = re.search(r"<!-- library-snippet -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README has no library snippet"
    code = m.group(1)
    assert len(code.strip().splitlines()) <= 15
    cwd = os.getcwd()
    os.chdir(root)
    try:
        exec(compile(code, "README.md", "exec"), {})
    finally:
        os.chdir(cwd)
    out = capsys.readouterr().out
    m = re.search(r"push at ([0-9.]+) rad; (\d+) simulations", out)
    assert m, out
    assert 0.0 <= float(m.group(1)) < 6.2832 and int(m.group(2)) > 10


def test_a_plan_with_the_shipped_settings(models):
    """DEFAULT_DPW (batch 64, padded) at a budget of 96 simulations: 96 run, a valid world angle.
    On the ring, as the README's snippet above: its search is compiled already."""
    sims = pushing.DEFAULT_DPW.replace(num_simulations=96, time_budget=None)
    table = get_table("ring")
    agent = pushing.make_agent("npt", table, models, dpw=sims)
    belief = agent.reset(None, np.array(table.start, np.float32))
    d = agent.act(jax.random.key(0), belief)
    assert 0.0 <= d.action < 2 * math.pi and math.isfinite(d.action)
    assert d.num_simulations == 96 == d.plan.num_simulations == int(np.sum(d.plan.root_n))
    assert d.plan.tree.b_depth[0] == pushing.DEFAULT_DPW.max_depth


def test_search_settings_replace_only_the_given_fields():
    before = dict(pushing.DEFAULT_ROLLOUT)
    dpw, rollout = pushing.search_settings({"k_action": 2.5, "exploration": 3.0, "rollout_extra": 2})
    assert dpw == pushing.DEFAULT_DPW.replace(k_action=2.5, exploration=3.0) != pushing.DEFAULT_DPW
    assert rollout == {**before, "rollout_extra": 2} != before
    assert pushing.search_settings({}) == (pushing.DEFAULT_DPW, pushing.DEFAULT_ROLLOUT)
    assert pushing.search_settings(None) == (pushing.DEFAULT_DPW, pushing.DEFAULT_ROLLOUT)
    for bad in ("bogus_setting", "num_simulations", "time_budget"):
        with pytest.raises(ValueError, match=bad):
            pushing.search_settings({bad: 1, "k_action": 1.0})
    with pytest.raises(ValueError, match="rollout_policy"):
        pushing.search_settings({"rollout_policy": "smart"})
    assert pushing.DEFAULT_ROLLOUT == before  # the defaults were not modified in place


def test_nptroot_keeps_the_roots_belief_in_the_tree(models, table):
    """`nptroot` (the in-tree belief update's ablation) never runs the encoder in the tree: every
    node's q is the root's, while NPT-DPW's expanded nodes have their own."""
    deep = DPW.replace(k_observation=1.0, alpha_observation=0.0, num_simulations=64)
    beliefs = {}
    for name in ("npt", "nptroot"):
        agent = pushing.make_agent(name, table, models, dpw=deep)
        assert agent.name == name
        belief = agent.reset(None, np.array(table.start, np.float32))
        res = agent.act(jax.random.key(0), belief).plan
        z = np.stack([np.asarray(res.tree.belief(h).z_mean) for h in range(res.num_belief_nodes)])
        beliefs[name] = (res, z)
    res, z = beliefs["nptroot"]
    assert res.num_prepared == 0 and res.stats.visited_below_root > 0
    np.testing.assert_array_equal(z, np.broadcast_to(z[0], z.shape))
    res, z = beliefs["npt"]
    assert res.num_prepared > 1 and not np.allclose(z, z[0])


def test_search_presets_name_the_papers_algorithm_and_the_default():
    """"alg1" is the paper's Algorithm 1 as shipped before issue 17 (depth 3, no leaf value: the
    paper preset's planner), "lookahead" the default; a preset's fields can be replaced."""
    alg1_dpw, alg1_rollout = pushing.search_settings({"preset": "alg1"})
    assert (alg1_dpw.max_depth, alg1_dpw.k_observation, alg1_dpw.value_at_depth_limit) == (3, 10.0, False)
    assert alg1_rollout["leaf_value"] == "none" and alg1_rollout["rollout_depth"] == 3
    assert pushing.search_settings({}) == pushing.SEARCH_PRESETS["lookahead"] == pushing.search_settings(
        {"preset": "lookahead"})
    dpw, rollout = pushing.search_settings({"preset": "alg1", "k_action": 2.0, "leaf_value": "euclidean"})
    assert dpw == alg1_dpw.replace(k_action=2.0) and rollout == {**alg1_rollout, "leaf_value": "euclidean"}
    with pytest.raises(ValueError, match="unknown search preset 'alg2'"):
        pushing.search_settings({"preset": "alg2"})
    from npdpw import experiment

    for name in ("quick", "paper", "family"):  # the paper's experiment keeps the paper's algorithm
        assert experiment.preset(name).search == {"preset": "alg1"}
        assert experiment.preset(name, search={"k_action": 2.0}).search == {"preset": "alg1", "k_action": 2.0}
    # issue 37: the lookahead experiment plans with the cheaper simulations; the default search,
    # under which its committed folders ran, is one setting away
    assert experiment.preset("lookahead").search == {"preset": "lookahead_fast2"}
    assert experiment.preset("lookahead", search={"preset": "lookahead"}).search == {"preset": "lookahead"}


@pytest.mark.parametrize("latent", ["sample", "mean", "rollout_mean"])
def test_npt_latent_says_which_z_the_tree_step_and_its_rollout_read(models, latent):
    """`npt_latent`: "sample" (Algorithm 1) draws z ~ q for the step and keeps it for the rollout;
    "mean" uses q's mean in both; "rollout_mean" a drawn z in the step and the mean in the rollout."""
    problem = pushing.PushProblem(get_table("open"), rollout_depth=2, leaf_value="geodesic", npt_latent=latent)
    model = pushing.NPTBeliefModel(problem)
    pnp = models.pnp
    b0 = pushing.empty_belief(pnp, np.array([-0.5, 0.1, 0.3], np.float32), 12)
    belief = jax.tree.map(lambda x: jnp.stack([x, x]), b0)
    belief = belief._replace(z_std=belief.z_std + 0.5)  # a wide q: a drawn z is far from the mean
    key, action = jax.random.key(7), jnp.asarray([[0.4], [2.0]], jnp.float32)
    tr = model.step(pnp, key, belief, action)
    k_z, k_o, k_r = jax.random.split(key, 3)
    drawn = belief.z_mean + belief.z_std * jax.random.normal(k_z, belief.z_mean.shape)
    z = belief.z_mean if latent == "mean" else drawn
    rel = action[:, 0] - belief.pose[:, 2]
    outcome = pnp_lib.decode(pnp, z, rel[:, None]).sample(k_o)
    np.testing.assert_allclose(tr.observation, compose(np.asarray(belief.pose), np.asarray(outcome)), atol=1e-5)
    z_roll = belief.z_mean if latent in ("mean", "rollout_mean") else drawn
    steps = jnp.full((2,), problem.rollout_depth, jnp.int32)
    value = jax.vmap(model._rollout, in_axes=(None, 0, 0, 0, 0))(pnp, jax.random.split(k_r, 2), z_roll, tr.observation,
                                                                 steps)
    np.testing.assert_allclose(tr.value, value, rtol=1e-5, atol=1e-3)
    with pytest.raises(ValueError, match="npt_latent"):
        pushing.PushProblem(get_table("open"), npt_latent="median")


def test_fall_margin_counts_a_centre_near_the_edge_as_fallen():
    """`fall_margin`: a simulated fall once a point that far from the centre leaves the table (a
    shape's COM may sit there); 0 is the centre's test, the same rewards and terminals."""
    table = get_table("strip")  # the strip is 0.3 m wide at x = 0
    xy = jnp.asarray([[0.0, 0.0, 0.0], [0.0, 0.131, 0.0], [0.0, 0.14, 1.0], [0.0, 0.16, 0.0]], jnp.float32)
    centre, margin = pushing.PushProblem(table), pushing.PushProblem(table, fall_margin=0.02)
    np.testing.assert_array_equal(centre.terminal(xy), [False, False, False, True])
    np.testing.assert_array_equal(margin.terminal(xy), [False, True, True, True])
    np.testing.assert_array_equal(pushing.PushProblem(table, fall_margin=0.0).reward(xy), centre.reward(xy))
    np.testing.assert_allclose(margin.reward(xy) - centre.reward(xy), [0.0, -100.0, -100.0, 0.0], atol=1e-4)
    for bad in (-0.01, 0.2, True, "1"):
        with pytest.raises(ValueError, match="fall_margin"):
            pushing.PushProblem(table, fall_margin=bad)


def test_npt_history_cuts_the_tree_beliefs_of_a_trials_first_pushes(models, table, npt):
    """``npt_history`` 8 (issue 37): while the root's real pushes plus the tree's depth (5) fit
    in 8 slots the tree grows from a belief cut to 8, later from the agent's 15; the search it
    builds is the full width's, the values equal but for the encoder's last bits."""
    agent = pushing.make_agent("npt", table, models, dpw=DPW, npt_history=8)
    assert agent.tree_width == 8 and npt.tree_width == npt.capacity == 15
    belief = agent.reset(None, np.array(table.start, np.float32))
    widths = []
    for i in range(5):
        widths.append(agent.tree_belief(belief).history.shape[0])
        belief = agent.observe(None, belief, 0.5 * i, np.array([0.01 * (i + 1), 0.0, 0.0], np.float32))
    assert widths == [8, 8, 8, 8, 15]  # 3 real pushes + 5 fit in 8; 4 + 5 do not
    start = agent.reset(None, np.array(table.start, np.float32))
    cut = agent.act(jax.random.key(3), start).plan
    full = npt.act(jax.random.key(3), npt.reset(None, np.array(table.start, np.float32))).plan
    assert cut.tree.belief(0).history.shape == (8, 4) and full.tree.belief(0).history.shape == (15, 4)
    assert cut.stats == full.stats and np.array_equal(cut.root_n, full.root_n)
    np.testing.assert_allclose(cut.root_q, full.root_q, rtol=1e-4)
    with pytest.raises(ValueError, match="npt_history must be an int >= 0"):
        pushing.search_settings({"npt_history": -1})
