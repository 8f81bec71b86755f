"""Precise placement (issue 45): the shape family's push of chosen length, the action (angle,
contact offset, length), in the data, both models, every planner, the closed loop, the precise
tables and what bad input is refused.

A tiny training run of the tiny_precise preset is built once for the module (12 objects x 4
pushes, 4 steps): its models are untrained, which is all these tests need (shapes, ranges, what
is recorded and pushed). The MJX-C agreement of the push is in tests/test_shapes.py. Searches are
small (16 simulations, one at a time: one batch shape to compile).
"""

from __future__ import annotations

import dataclasses
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npdpw import experiment as ex
from npdpw import pushing
from npdpw.models import pnp, training
from sim import shapes as sh
from sim.tables import get_table

LENGTHS = (0.01, 0.15)
SMALL = dict(batch_size=1, max_depth=2, rollout_depth=2)


@pytest.fixture(scope="module")
def precise_data():
    from sim import datagen
    from sim.config import preset

    return datagen.generate(preset("shape_family"), 12, 4, seed=3, backend="mujoco", progress=False,
                            offset_fraction=0.8, per_shape=2, length_range=LENGTHS)


@pytest.fixture(scope="module")
def precise_run(tmp_path_factory, precise_data):
    preset = training.PRESETS["tiny_precise"]
    train_configs = {k: dataclasses.replace(getattr(preset, f"{k}_train"), steps=4) for k in ("pnp", "supervised")}
    run = str(tmp_path_factory.mktemp("precise") / "run")
    training.train_run(precise_data, run, train_configs=train_configs, preset=preset, val_fraction=0.25,
                       progress=False, log=lambda *_: None)
    return run


@pytest.fixture(scope="module")
def models(precise_run):
    return pushing.load_models(precise_run)


@pytest.fixture(scope="module")
def obj(models):
    return ex.trial_object(0, "strip_precise", 1, models.sim)


# ---------------------------------------------------------------------------------------------- data


def test_the_data_holds_each_pushs_length_and_saves_it(precise_data, tmp_path):
    from sim.dataset import load_dataset, save_dataset

    ds = precise_data
    ln = ds.lengths[ds.valid]
    assert ds.has_lengths and ds.length_range == LENGTHS
    assert ln.min() >= LENGTHS[0] and ln.max() <= LENGTHS[1] and ln.std() > 0.02  # drawn across the range
    path = tmp_path / "d.npz"
    save_dataset(path, ds)
    back = load_dataset(path)
    np.testing.assert_array_equal(back.lengths, ds.lengths)
    old = dataclasses.replace(ds, lengths=None, config={**ds.config, "generation": {
        k: v for k, v in ds.config["generation"].items() if k != "length_range"}})
    assert not old.has_lengths and np.allclose(old.lengths, 0.15)  # a file without lengths: the default push


def test_lengths_are_for_the_shape_family_and_a_bad_range_is_refused():
    from sim import datagen
    from sim.config import SimConfig

    with pytest.raises(ValueError, match="shape family only"):
        datagen.generate(SimConfig(), 2, 2, backend="mujoco", progress=False, length_range=LENGTHS)
    with pytest.raises(ValueError, match="0 < lo <= hi"):
        datagen.sample_lengths((2, 2), 0, (0.0, 0.1))


# ---------------------------------------------------------------------------------------------- models


def test_both_models_read_angle_offset_and_length(precise_run, models, precise_data):
    assert models.action_dim == 3 and models.length_range == LENGTHS
    stats = models.pnp.config.stats
    assert stats.length_range == LENGTHS and stats.length_std == pytest.approx(
        float(np.sqrt(np.mean(np.square(precise_data.lengths[precise_data.valid].astype(np.float64))))), rel=0.05)
    f = pnp.action_features(stats, jnp.array([[0.3, 0.01, 0.05]]))
    np.testing.assert_allclose(f[0], [math.cos(0.3), math.sin(0.3), 0.01 / stats.offset_std, 0.05 / stats.length_std],
                               rtol=1e-6)
    # the decoder's prediction depends on the length: a 1 cm push and a 15 cm one differ
    history = jnp.zeros((1, 4, pnp.history_dim(3)))
    q = pnp.encode(models.pnp, history, jnp.zeros((1, 4), bool), jnp.asarray(precise_data.properties[:1]))
    short, long = (pnp.decode(models.pnp, q.mean, jnp.array([[0.3, 0.0, v]]), jnp.asarray(precise_data.properties[:1]))
                   for v in LENGTHS)
    assert not np.allclose(short.mean, long.mean)


def test_training_refuses_data_of_another_action(precise_data):
    no_lengths = dataclasses.replace(precise_data, lengths=None, config={**precise_data.config, "generation": {
        k: v for k, v in precise_data.config["generation"].items() if k != "length_range"}})
    with pytest.raises(ValueError, match="no lengths"):
        training.check_data_for_preset(no_lengths, training.PRESETS["tiny_precise"])
    with pytest.raises(ValueError, match="chosen lengths"):
        training.check_data_for_preset(precise_data, training.PRESETS["shapes_offset"])
    training.check_data_for_preset(precise_data, training.PRESETS["tiny_precise"])


# ---------------------------------------------------------------------------------------------- planners


@pytest.mark.parametrize("name", ["npt", "pft10", "oracle", "centred", "greedy", "random", "nptcem", "oraclecem"])
def test_every_planner_plans_a_length_in_range_and_an_offset_inside_the_outline(models, obj, name):
    table = get_table("strip_precise")
    dpw = pushing.DEFAULT_DPW.replace(num_simulations=16, time_budget=None, batch_size=1, max_depth=2)
    agent = pushing.make_agent(name, table, models, dpw=dpw, rollout_depth=2)
    assert agent.action_dim == 3
    belief = agent.reset(jax.random.key(0), np.array(table.start), obj)
    for k in range(2):
        d = agent.act(jax.random.key(k), belief)
        assert LENGTHS[0] <= d.length <= LENGTHS[1]
        lo, hi = sh.offset_range(sh.row_vertices(obj), d.action - table.start[2])
        assert lo <= d.offset <= hi
        pose = np.array(table.start) + np.array([0.01 * (k + 1), 0.0, 0.05])
        belief = agent.observe(jax.random.key(5), belief, d.action, pose, d.offset, length=d.length)


def test_the_widening_samples_lengths_uniform_over_the_models_range(models):
    agent = pushing.make_agent("npt", get_table("strip_precise"), models)
    acts = np.asarray(agent.problem.random_actions(jax.random.key(0), jnp.float32(0.3), (4000,)))
    assert acts.shape == (4000, 3)
    ln = acts[:, 2]
    assert ln.min() >= LENGTHS[0] and ln.max() <= LENGTHS[1]
    # uniform: mean and quartiles of U(0.01, 0.15) to sampling error
    assert ln.mean() == pytest.approx(0.08, abs=0.004)
    np.testing.assert_allclose(np.quantile(ln, [0.25, 0.75]), [0.045, 0.115], atol=0.006)


def test_aimed_actions_head_the_way_to_the_goal_and_their_length_is_the_distance_left():
    """aimed_fraction f: that share of the sampled actions heads down the geodesic distance (on the
    ring, tangent to the inner hole: asin(0.55 / 0.9) = 37.7 degrees up from the start), its length
    the distance left times U(0.6, 1.4) clipped to the range; f = 0 is the uniform draw, bit for bit."""
    ring = get_table("ring_precise")
    p = pushing.PushProblem(ring, action_dim=3, length_range=LENGTHS, aimed_fraction=0.5)
    heading, dist = p.aim(jnp.asarray(ring.start[:2], jnp.float32))
    assert float(heading) == pytest.approx(math.asin(0.55 / 0.9), abs=0.05) and float(dist) > 1.0
    near = jnp.asarray([ring.goal[0] - 0.05, ring.goal[1]], jnp.float32)
    heading, dist = p.aim(near)
    assert float(heading) == pytest.approx(0.0, abs=1e-5) and float(dist) == pytest.approx(0.05, abs=1e-5)
    acts = np.asarray(p.random_actions(jax.random.key(1), jnp.float32(0.0), (4000,), xy=near))
    off_course = np.abs((acts[:, 0] + math.pi) % (2 * math.pi) - math.pi)  # |angle - heading 0|
    aimed = (off_course < 1.0) & (acts[:, 2] <= 0.07 + 1e-6)  # aimed: the way there, at most 1.4 x 5 cm
    # half aimed (about 0.5 x 0.996 within 1 rad) plus the uniform draws that land there by chance
    assert 0.5 <= aimed.mean() <= 0.5 + 0.5 * (2 / (2 * math.pi)) * (0.06 / 0.14) + 0.03
    assert np.all((acts[:, 2] >= LENGTHS[0]) & (acts[:, 2] <= LENGTHS[1]))
    plain = pushing.PushProblem(ring, action_dim=3, length_range=LENGTHS)
    key = jax.random.key(2)
    np.testing.assert_array_equal(plain.random_actions(key, jnp.float32(0.3), (64,), xy=near),
                                  plain.random_actions(key, jnp.float32(0.3), (64,)))
    with pytest.raises(ValueError, match="aimed_fraction must be a number in"):
        pushing.PushProblem(ring, action_dim=3, length_range=LENGTHS, aimed_fraction=1.5)


def test_a_length_outside_the_models_range_or_for_a_model_without_one_is_refused(models, obj):
    table = get_table("strip_precise")
    for name in ("npt", "pft10"):
        agent = pushing.make_agent(name, table, models)
        agent.precompile = False  # the belief update alone: no search to compile
        belief = agent.reset(jax.random.key(0), np.array(table.start), obj)
        with pytest.raises(ValueError, match=r"push length 0.2 m is outside the lengths the models were trained on \[0.01, 0.15\]"):
            agent.observe(None, belief, 0.0, np.array(table.start), 0.0, length=0.2)
        with pytest.raises(ValueError, match="needs each observed push's length"):
            agent.observe(None, belief, 0.0, np.array(table.start), 0.0)
    centre = pushing.load_models("checkpoints/shapes4k")
    agent = pushing.make_agent("npt", table, centre)
    agent.precompile = False
    belief = agent.reset(jax.random.key(0), np.array(table.start), obj)
    with pytest.raises(ValueError, match=r"read no push length \(action_dim 1\)"):
        agent.observe(None, belief, 0.0, np.array(table.start), 0.0, length=0.05)
    with pytest.raises(ValueError, match="PushProblem.length_range"):
        pushing.PushProblem(table, action_dim=2, length_range=LENGTHS)


# ---------------------------------------------------------------------------------------------- closed loop


def test_a_precise_trial_records_lengths_errors_and_the_world_pushes_them(precise_run, models):
    """One trial per planner on a precise table: ``lengths`` and ``offsets`` per push, the final
    position and yaw errors and the push the goal was reached at; a fresh `CEngine.push` of the
    recorded action lands where the record says, and the same push without the length does not."""
    from sim import push

    cfg = ex.ExperimentConfig(tables=("strip_precise",), planners=("oracle", "npt"), budgets=(16,), trials=1,
                              max_steps=3, budget_unit="simulations", engine="mujoco", checkpoint=precise_run,
                              search=SMALL)
    ctx = ex.TrialContext(cfg)
    calls = []
    inner = ctx.world._push

    def spy(*args, offsets=None, lengths=None):
        calls.append((args, offsets, lengths))
        return inner(*args, offsets=offsets, lengths=lengths)

    ctx.world._push = spy
    engine = push.CEngine(models.sim, nthread=1)
    k_world = jax.random.fold_in(ex.trial_key(cfg.seed, "strip_precise", 0), 1)
    table = get_table("strip_precise")
    try:
        for planner in cfg.planners:
            calls.clear()
            r = ctx.run(ex.TrialSpec("strip_precise", planner, 16.0, 0))
            assert len(r["lengths"]) == len(r["offsets"]) == r["steps"] == len(calls) >= 1
            assert all(LENGTHS[0] <= v <= LENGTHS[1] for v in r["lengths"])
            assert [round(float(c[2][0]), 6) for c in calls] == r["lengths"]
            final = np.asarray(r["final_pose"])
            assert r["final_error_mm"] == pytest.approx(1000 * float(table.goal_distance(final[:2])), abs=1e-3)
            assert r["final_yaw_error_deg"] == pytest.approx(math.degrees(r["yaw_error"]), abs=1e-3)
            assert r["goal_push"] == (r["steps"] if r["goal"] else None)
            for step, ((poses, angles, rows, noise), offsets, lengths) in enumerate(calls[:len(r["poses"]) - 1]):
                mine = push.sample_noise(models.sim, jax.random.fold_in(k_world, step), 1)
                jax.tree.map(np.testing.assert_array_equal, noise, mine)
                res = engine.push(poses, angles, rows, noise, offsets=offsets, lengths=lengths)
                assert [round(float(v), 6) for v in res.pose[0]] == r["poses"][step + 1]
                if abs(lengths[0] - 0.15) > 0.02:
                    assert not np.allclose(engine.push(poses, angles, rows, noise, offsets=offsets).pose[0],
                                           res.pose[0], atol=1e-4)
    finally:
        engine.close()
        ctx.close()
    doc = ex.config_document(cfg)
    assert doc["action_dim"] == 3 and doc["length_range"] == list(LENGTHS)


def test_the_precise_tables_and_preset():
    for name in ex.preset("precise").tables:
        t = get_table(name)
        assert t.goal_radius == 0.02 and t.yaw_tolerance == 0.1 and t.goal_yaw is not None
    base = get_table("strip")
    precise = get_table("strip_precise")
    assert precise.goal == base.goal and precise.start == base.start
    assert ex.preset("precise").checkpoint == ex.preset("shapes").checkpoint == "checkpoints/shapes_paddle"
    assert ex.preset("precise_capsule").checkpoint == ex.preset("shapes_capsule").checkpoint == "checkpoints/shapes_precise"
    assert ex.preset("shapes_centre").checkpoint == "checkpoints/shapes4k"
    centre, new = ex.PRESETS["shapes_centre"], ex.PRESETS["shapes"]
    for name, like in (("shapes", "shapes_centre"), ("shapes_capsule", "shapes"), ("precise_capsule", "precise")):
        assert {k: v for k, v in ex.PRESETS[name].items() if k not in ("checkpoint", "search")} == {
            k: v for k, v in ex.PRESETS[like].items() if k not in ("checkpoint", "search")}
    assert new["search"] == {**centre["search"], "aimed_fraction": 0.5} == ex.PRESETS["precise"]["search"]
    assert ex.PRESETS["shapes_capsule"]["search"] == ex.PRESETS["precise_capsule"]["search"] == new["search"]


def test_a_folder_of_another_action_is_refused(tmp_path, precise_run):
    out = tmp_path / "f"
    cfg = ex.ExperimentConfig(tables=("strip",), planners=("random",), budgets=(8,), trials=1, max_steps=1,
                              budget_unit="simulations", engine="mujoco", checkpoint=precise_run)
    ex.run_sweep(cfg, str(out), workers=0, progress=False)
    other = dataclasses.replace(cfg, checkpoint="checkpoints/shapes_offset")
    with pytest.raises(ex.FolderError, match=re.escape("action_dim, the push action: 2 (angle and contact offset) "
                                                       "here, 3 (angle, contact offset and push length) in the folder")):
        ex.run_sweep(other, str(out), workers=0, progress=False)


def test_throughput_plans_for_the_runs_own_object(models):
    """Issue 46: `evaluate.py throughput --run RUN` of a shape run plans for trial 0's object drawn
    from the run's family (it refused before: a family's agents need the object row)."""
    from npdpw.analysis import throughput

    np.testing.assert_allclose(throughput.start_object(models, "open", 3), ex.trial_object(3, "open", 0, models.sim), rtol=1e-6)
    assert throughput.start_object(pushing.load_models("checkpoints/default"), "open").tolist() == [0.0, 0.0]
    # what an agent's reset reads from it: the shape's outline and height (the full CLI: test_pushing.py)
    from npdpw.pushing.model_inputs import object_properties

    assert object_properties(models.sim, throughput.start_object(models, "open")).shape == (18,)
