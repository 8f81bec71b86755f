"""The pushing planners (`npdpw.pushing`) on the shipped checkpoints: beliefs, filters, choices."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npdpw import pnp as pnp_lib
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
    prepared = model.prepare(models.pnp, batch)
    q = pnp_lib.encode(models.pnp, batch.history, batch.mask)
    np.testing.assert_allclose(prepared.z_mean, q.mean, atol=1e-6)
    action = jnp.array([[0.5], [0.5 + math.pi]], jnp.float32)
    tr = model.step(models.pnp, jax.random.key(0), prepared, action)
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
    for obj in range(len(coms)):
        belief = pushing.PFTAgent(pft.problem, models.sup, 64, dpw=DPW, compact=False).reset(
            jax.random.key(obj), np.zeros(3, np.float32))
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


def test_pft_compacts_switched_off_particles(pft, models):
    belief = pft.reset(jax.random.key(0), np.zeros(3, np.float32))
    assert belief.particles.shape == (16, 5)
    # an observation far from every prediction but one: most particles switch off
    low = belief.log_weights.at[3:].set(-40.0)
    belief = pft._ready(pf.init(belief.particles, low, weight_threshold=1e-9))
    assert belief.particles.shape[0] == 4 and int(pf.num_active(belief)) == 3


def test_oracle_has_one_particle_at_the_true_com(models, table):
    oracle = pushing.make_agent("oracle", table, models, dpw=DPW)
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
    assert np.median(cosines) > 0.7 and min(cosines) > 0.0, cosines  # (Q estimates are noisy)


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
    from npdpw import throughput

    assert throughput.main(["--budgets", "0.05", "--plans", "2", "--planners", "npt", "--batch", "1", "4", "--json"]) == 0
    out = capsys.readouterr().out
    res = __import__("json").loads(out.strip().splitlines()[-1])
    assert [r["batch"] for r in res["rows"]] == [1, 4]
    cell = res["rows"][1]["cells"][0]
    assert cell["plans"] == 2 and cell["sims_mean"] > 0 and 0.04 < cell["elapsed_mean"] < 0.1
    assert "npt" in res["batched_over_batch1"] and "| npt | 4 |" in out
    assert throughput.main(["--budgets", "0"]) == 2
    assert throughput.main(["--planners", "random"]) == 2
    assert "error" in capsys.readouterr().out
