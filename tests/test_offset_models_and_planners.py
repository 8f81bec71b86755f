"""The contact-offset action (issue 20) in the learned models and the planners.

Models (item 2): (angle, offset) in both models, old checkpoints and angle-only models unchanged,
the offset preset trains end to end. Planners (item 3): (world angle, offset) through NPT-DPW,
PFT-DPW, the oracle, centred, greedy and the closed-loop experiment. That angle-only planners
still push the committed angles bit for bit is tests/test_lockstep.py's replay, one at a time and
in lockstep.

A tiny offset training run is built once for the module (12 objects x 4 pushes and 4 training
steps of the tiny offset preset): the training test checks what it wrote, and the planners plan
with its models, which are untrained, which is all those tests need: shapes, bounds, what is
recorded and pushed. Searches are small (16-24 simulations, one at a time: one batch shape to compile).
"""

import dataclasses
import json
import math
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import evaluate
from npdpw import experiment as ex
from npdpw import pushing
from npdpw.models import checkpoint, pnp, supervised
from sim.push import offset_bound
from sim.tables import get_table

ROOT = os.path.join(os.path.dirname(__file__), "..")
DEFAULT_RUN = os.path.join(ROOT, "checkpoints", "default")
SMALL_DPW = pushing.DEFAULT_DPW.replace(num_simulations=24, time_budget=None, batch_size=1, max_depth=2)
SMALL_ROLLOUT = dict(rollout_depth=2)  # a shallower search than the presets': less to compile


@pytest.fixture(scope="module")
def offset_data():
    """Simulated (angle, offset) pushes: 12 objects x 4, offsets within 0.8 of the face's reach."""
    from sim import datagen
    from sim.config import SimConfig

    return datagen.generate(SimConfig(), 12, 4, seed=3, backend="mujoco", progress=False, offset_fraction=0.8)


@pytest.fixture(scope="module")
def offset_run(tmp_path_factory, offset_data):
    """A training run of both models on (angle, offset) pushes (action_dim 2)."""
    from npdpw.models import training

    ds = offset_data
    preset = training.PRESETS["tiny_offset"]
    train_configs = {k: dataclasses.replace(getattr(preset, f"{k}_train"), steps=4) for k in ("pnp", "supervised")}
    run = str(tmp_path_factory.mktemp("offset") / "run")
    training.train_run(ds, run, train_configs=train_configs, preset=preset, val_fraction=0.25, progress=False,
                       log=lambda *_: None)
    return run


@pytest.fixture(scope="module")
def models(offset_run):
    m = pushing.load_models(offset_run)
    assert m.action_dim == 2
    return m


@pytest.fixture(scope="module")
def table():
    return get_table("strip")


def _within(problem, angle, offset, yaw, slack=1e-5):
    """|offset| <= f x the face's reach at the relative angle (numpy, any shape)."""
    bound = problem.offset_fraction * offset_bound(np.asarray(problem.com_range), np.asarray(angle) - yaw)
    return np.abs(np.asarray(offset)) <= bound + slack


# ---------------------------------------------------------------------------------------------- models


def test_config_fields_added_later_keep_old_checkpoints_loadable():
    """A field absent from a checkpoint's header is dropped from the comparison only where the
    expected value is its default; a non-default value still names the difference."""
    defaults = {"a": 1, "new": 1, "stats": {"x": 0.0, "scale": 1.0}}
    found = {"a": 1, "stats": {"x": 0.0}}
    assert checkpoint.without_later_defaults(defaults, found, defaults) == found
    wanted = {"a": 1, "new": 2, "stats": {"x": 0.0, "scale": 1.0}}
    assert checkpoint.without_later_defaults(wanted, found, defaults) == {"a": 1, "new": 2, "stats": {"x": 0.0}}
    # the shipped checkpoints were written before action_dim and offset_std, and load as angle-only
    header = checkpoint.read_header(checkpoint.resolve(DEFAULT_RUN, "pnp"))
    assert "action_dim" not in header["config"] and "offset_std" not in header["config"]["stats"]
    assert pnp.load_pnp(DEFAULT_RUN).config.action_dim == 1
    assert supervised.load_supervised(DEFAULT_RUN).config.action_dim == 1
    with pytest.raises(checkpoint.CheckpointError, match="action_dim"):
        pnp.load_pnp(DEFAULT_RUN, dataclasses.replace(pnp.load_pnp(DEFAULT_RUN).config, action_dim=2))


def test_offset_features_and_statistics():
    stats = pnp.FeatureStats(offset_std=0.02)
    a = jnp.asarray([[0.3, 0.01], [2.0, -0.04]])
    np.testing.assert_array_equal(pnp.action_features(stats, a[:, :1]), pnp.angle_features(a[:, 0]))
    np.testing.assert_allclose(pnp.action_features(stats, a)[:, 2], [0.5, -2.0], rtol=1e-6)
    out, valid = np.zeros((2, 3, 3)), np.array([[True, True, False], [True, False, False]])
    out[..., 0] = [[0.1, 0.2, 0.3], [0.05, 0, 0]]
    props, coms = np.ones((2, 3)), np.zeros((2, 2))
    offsets = np.array([[0.03, -0.04, 9.0], [0.0, 9.0, 9.0]])  # invalid pushes do not count
    s = pnp.FeatureStats.from_arrays(out, valid, props, coms, offsets)
    assert s.offset_std == pytest.approx(np.sqrt((0.03 ** 2 + 0.04 ** 2) / 3))
    assert pnp.FeatureStats.from_arrays(out, valid, props, coms).offset_std == 1.0
    assert pnp.FeatureStats.from_arrays(out, valid, props, coms, np.zeros((2, 3))).offset_std == 1.0


def test_both_models_read_the_offset(offset_run):
    """With action_dim 2 the history rows are (angle, offset, dx, dy, dyaw) and the actions
    (angle, offset); the offset changes the prediction; an angle-only row or batch is refused.
    On the module's tiny offset run (latent 3, width 16: as initialised, near enough)."""
    net, sup = pnp.load_pnp(offset_run), supervised.load_supervised(offset_run)
    pcfg = net.config
    assert pcfg.action_dim == sup.config.action_dim == 2 and pcfg.latent_dim == 3
    rng = np.random.default_rng(0)
    history = jnp.asarray(np.concatenate([rng.uniform(0, 6, (2, 4, 1)), rng.uniform(-0.04, 0.04, (2, 4, 1)),
                                          rng.normal(0, 0.05, (2, 4, 3))], -1), jnp.float32)
    mask = jnp.asarray([[True, True, True, False], [True, False, False, False]])
    q = pnp.encode(net, history, mask)
    assert q.mean.shape == (2, 3)
    moved = history.at[0, 0, 1].add(0.03)  # another offset, same angle and outcome
    assert not np.allclose(pnp.encode(net, moved, mask).mean[0], q.mean[0])
    z = jnp.broadcast_to(q.mean[:, None], (2, 2, 3))
    a = jnp.asarray([[[0.5, 0.0], [0.5, 0.03]], [[1.0, -0.02], [4.0, 0.0]]])
    g = pnp.decode_targets(net, z, a)
    assert g.mean.shape == (2, 2, 2, 3) and not np.allclose(g.mean[0, :, 0], g.mean[0, :, 1])
    with pytest.raises(AssertionError):
        pnp.encode(net, history[..., 1:], mask)  # an angle-only history [.., 4]
    with pytest.raises(AssertionError):
        pnp.decode_targets(net, z, a[..., :1])

    coms = jnp.asarray([[0.01, -0.02], [0.0, 0.03]])
    p0 = supervised.predict(sup, coms, jnp.asarray([[0.5, 0.0]]))
    p1 = supervised.predict(sup, coms, jnp.asarray([[0.5, 0.03]]))
    assert p0.mean.shape == (2, 3) and not np.allclose(p0.mean, p1.mean)
    ll = supervised.history_log_likelihood(sup, coms, history[0], mask[0])
    by_hand = supervised.predict(sup, coms[:, None], history[0, None, :3, :2]).log_prob(history[0, None, :3, 2:]).sum(-1)
    np.testing.assert_allclose(ll, by_hand, rtol=1e-5)

    batch = pnp.PushBatch(angles=history[..., 0], outcomes=history[..., 2:], valid=mask, coms=coms,
                          properties=jnp.broadcast_to(jnp.asarray(pcfg.stats.property_mean), (2, 3)),
                          offsets=history[..., 1])
    loss, m = pnp.elbo_loss(net.model(), batch, jax.random.key(0))
    assert np.isfinite(float(loss))
    assert np.isfinite(float(supervised.nll_loss(sup.model(), batch, None)[0]))
    with pytest.raises(ValueError, match="contact offsets"):
        pnp.elbo_loss(net.model(), batch._replace(offsets=None), jax.random.key(0))


def test_the_offset_preset_trains_on_offset_data_and_refuses_angle_only_data(offset_data, offset_run):
    """`train_run` with the tiny offset preset on simulated offset pushes (the module's run) writes
    both models with action_dim 2 and the data's offset scale; the fingerprint counts the offsets;
    an angle-only preset refuses offset data and the other way round."""
    from npdpw.models import training

    ds = offset_data
    assert ds.has_offsets
    zero = dataclasses.replace(ds, offsets=np.zeros_like(ds.offsets))
    assert training.dataset_fingerprint(zero) == training.dataset_fingerprint(dataclasses.replace(ds, offsets=None))
    assert training.dataset_fingerprint(zero) != training.dataset_fingerprint(ds)
    with pytest.raises(ValueError, match="contact offsets"):
        training.check_data_for_preset(ds, training.PRESETS["tiny"])
    with pytest.raises(ValueError, match="through the centre"):
        training.check_data_for_preset(zero, training.PRESETS["tiny_offset"])
    preset = training.PRESETS["tiny_offset"]
    training.check_data_for_preset(ds, preset)
    net = pnp.load_pnp(offset_run)
    sup = supervised.load_supervised(offset_run)
    assert net.config.action_dim == 2 and sup.config.action_dim == 2
    # offset_std is the RMS offset of the training split's valid pushes (`FeatureStats.from_arrays`,
    # in float64), the 9 objects data_config.json names: recomputed here to float32's rounding.
    # (Over all 12 objects, validation included, it is 2% larger: what rel=0.5 could not tell apart.)
    with open(os.path.join(offset_run, "data_config.json")) as f:
        train = np.asarray(json.load(f)["train_objects"])
    assert len(train) == 9
    valid = ds.valid[train]
    want = float(np.sqrt(np.mean(np.asarray(ds.offsets[train], np.float64)[valid] ** 2)))
    assert net.config.stats.offset_std == sup.config.stats.offset_std == pytest.approx(want, rel=1e-6)
    # the context study runs on offset data: rows and actions carry the offset
    from npdpw.analysis import context_eval

    data = context_eval.prepare(ds, np.arange(6), 2, 0)
    assert data.history.shape[-1] == 5 and data.actions.shape[-1] == 2
    cfg = context_eval.ContextEvalConfig(max_context=2, latent_samples=2, particles=8, goal_context=2)
    res = context_eval.evaluate_context(net, sup, ds, np.arange(6), cfg)
    assert all(np.isfinite(res["curves"][k]["nll"]).all() for k in ("pnp_mean", "true_com", "pf"))


# ---------------------------------------------------------------------------------------------- planners


@pytest.mark.parametrize("name", ["npt", "nptroot", "pft10", "oracle", "centred", "greedy", "random"])
def test_a_2d_plan_returns_an_offset_within_the_bound(models, table, name):
    agent = pushing.make_agent(name, table, models, dpw=SMALL_DPW, **SMALL_ROLLOUT)
    assert agent.action_dim == 2 and agent.problem.action_dim == 2
    pose = np.array([table.start[0], table.start[1], 0.4], np.float32)
    state = agent.reset(jax.random.key(0), pose, np.array([0.02, -0.01]))
    d = agent.act(jax.random.key(1), state)
    assert 0.0 <= d.action < 2 * math.pi and math.isfinite(d.offset)
    assert _within(agent.problem, d.action, d.offset, pose[2])
    if d.plan is not None:  # every root action is (angle, offset) within the bound
        acts = d.plan.root_actions
        assert acts.shape[1] == 2 and d.plan.num_simulations == 24
        assert np.all(_within(agent.problem, acts[:, 0], acts[:, 1], pose[2]))
        assert (d.action, d.offset) == (float(d.plan.action[0]), float(d.plan.action[1]))
    # the belief update reads the offset: NPT's history rows are (angle, offset, dx, dy, dyaw)
    new = agent.observe(jax.random.key(2), state, d.action, pose + np.float32([0.05, 0.01, 0.1]), d.offset)
    if name in ("npt", "nptroot", "greedy"):
        assert new.history.shape[1] == 5 and bool(new.mask[0])
        np.testing.assert_allclose(new.history[0, 1], d.offset, rtol=1e-6)


def test_the_widening_samples_offsets_of_both_signs_within_f_times_the_bound(models, table):
    """NPT-DPW's and PFT-DPW's proposals: angles uniform, offsets uniform in [-f, f] x bound at
    each belief's own yaw (the bound's largest share near f, both signs)."""
    for name in ("npt", "pft10"):
        agent = pushing.make_agent(name, table, models, dpw=SMALL_DPW, **SMALL_ROLLOUT)
        agent.precompile = False  # the proposals are called on their own: no search to compile
        model, p = agent.planner.model, agent.problem
        beliefs = [agent.reset(jax.random.key(0), np.array([0.0, 0.0, yaw], np.float32)) for yaw in (0.0, 0.7, -2.0)]
        batch = jax.tree.map(lambda *x: jnp.stack(x), *beliefs)
        acts = np.asarray(model.sample_actions(agent.params, pushing.planner_key(jax.random.key(3)), batch, 512))
        assert acts.shape == (3, 512, 2)
        for i, yaw in enumerate((0.0, 0.7, -2.0)):
            a, off = acts[i, :, 0], acts[i, :, 1]
            assert a.min() >= 0.0 and a.max() < 2 * math.pi and a.std() > 1.5
            assert np.all(_within(p, a, off, yaw))
            share = off / offset_bound(np.asarray(p.com_range), a - yaw)
            assert share.min() < -0.7 * p.offset_fraction and share.max() > 0.7 * p.offset_fraction
            assert abs(np.mean(share)) < 0.1
    # f is a search setting: 0 plans through the centre
    zero = pushing.make_agent("npt", table, models, dpw=SMALL_DPW, offset_fraction=0.0, **SMALL_ROLLOUT)
    zero.precompile = False
    b = zero.reset(None, np.zeros(3, np.float32))
    acts = np.asarray(zero.planner.model.sample_actions(zero.params, pushing.planner_key(None),
                                                       jax.tree.map(lambda x: x[None], b), 64))
    assert np.all(acts[..., 1] == 0.0)


def test_centred_plans_with_one_particle_at_com_zero_whatever_the_true_com(models, table):
    default = pushing.load_models(DEFAULT_RUN)
    for m in (models, default):  # both actions
        agent = pushing.make_agent("centred", table, m, dpw=SMALL_DPW, **SMALL_ROLLOUT)
        agent.precompile = m is default  # only the last (the default models') plans below
        assert agent.name == "centred" and agent.num_particles == 1
        for com in ([0.04, -0.03], [-0.02, 0.045], None):
            belief = agent.reset(jax.random.key(0), np.asarray(table.start, np.float32), com)
            assert belief.particles.shape == (1, 5)
            np.testing.assert_array_equal(np.asarray(belief.particles[:, 3:]), 0.0)
        oracle = pushing.make_agent("oracle", table, m, dpw=SMALL_DPW, **SMALL_ROLLOUT)
        oracle.precompile = False  # only the belief is looked at
        np.testing.assert_allclose(oracle.reset(None, np.zeros(3), [0.04, -0.03]).particles[0, 3:], [0.04, -0.03])
    assert agent.action_dim == 1
    d = agent.act(jax.random.key(1), belief)
    assert d.offset == 0.0 and d.plan.root_actions.shape[1] == 1
    assert ex.paper_simulations("centred", 1.0) == ex.paper_simulations("oracle", 1.0)


def test_centred_for_an_object_family_is_com_zero_at_the_priors_middle(table):
    """For the family's runs centred's one particle is COM (0, 0) with the prior's middle friction
    and mass, whatever the trial's object."""
    from sim import objects

    fam = pushing.load_models(os.path.join(ROOT, "checkpoints", "box_family"))
    agent = pushing.make_agent("centred", table, fam, dpw=SMALL_DPW)
    agent.precompile = False  # only the belief is looked at
    row = objects.sample_objects(fam.sim, 1, (0, 1, 2))[0]
    belief = agent.reset(jax.random.key(0), np.zeros(3, np.float32), row)
    lo, hi = objects.hidden_prior_box(fam.sim, row[objects.PROPERTIES])
    np.testing.assert_allclose(np.asarray(belief.particles[0, 3:]), [0.0, 0.0, *(0.5 * (lo + hi))[2:]], rtol=1e-6)
    assert abs(row[3]) + abs(row[4]) > 0  # the object's own COM is not at the centre


def test_refused_clearly_cem_family_and_an_offset_for_an_angle_only_planner(models, table):
    with pytest.raises(ValueError, match="CEM plans angle-only pushes"):
        pushing.make_agent("nptcem", table, models, dpw=SMALL_DPW)
    from sim.config import box_family

    family = models._replace(sim=box_family())
    with pytest.raises(ValueError, match="object family"):
        pushing.make_agent("npt", table, family, dpw=SMALL_DPW)
    default = pushing.load_models(DEFAULT_RUN)
    for name in ("npt", "oracle"):
        agent = pushing.make_agent(name, table, default, dpw=SMALL_DPW, **SMALL_ROLLOUT)
        agent.precompile = False  # reset and observe only: no search to compile
        state = agent.reset(None, np.zeros(3, np.float32), np.zeros(2))
        key = jax.random.key(0)
        agent.observe(key, state, 0.3, np.float32([0.05, 0.0, 0.1]), 0.0)  # a zero offset is the angle-only push
        with pytest.raises(ValueError, match="angle-only planner"):
            agent.observe(key, state, 0.3, np.float32([0.05, 0.0, 0.1]), 0.01)
    with pytest.raises(ValueError, match="offset_fraction"):
        pushing.search_settings({"offset_fraction": 1.5})


def test_a_closed_loop_trial_records_offsets_and_the_world_pushes_them(offset_run, models):
    """One trial per planner in the MuJoCo C world: ``offsets`` per push in the record, the world's
    engine called with them and the trial's own noise (`sample_noise` of the trial's world key),
    and a fresh `CEngine.push` of those inputs lands exactly where the record says (without the
    offset it does not)."""
    from sim import push

    cfg = ex.ExperimentConfig(tables=("strip",), planners=("npt", "pft10"), budgets=(16,), trials=1, max_steps=3,
                              budget_unit="simulations", engine="mujoco", checkpoint=offset_run,
                              search={"batch_size": 1, "max_depth": 2, **SMALL_ROLLOUT})
    ctx = ex.TrialContext(cfg)
    calls = []
    inner = ctx.world._push

    def spy(*args, offsets=None):
        calls.append((args, offsets))
        return inner(*args, offsets=offsets)

    ctx.world._push = spy
    engine = push.CEngine(models.sim, nthread=1)
    k_world = jax.random.fold_in(ex.trial_key(cfg.seed, "strip", 0), 1)
    try:
        for planner in cfg.planners:
            calls.clear()
            r = ctx.run(ex.TrialSpec("strip", planner, 16.0, 0))
            assert len(r["offsets"]) == r["steps"] == len(calls) >= 1
            assert [round(float(o[0]), 6) for _, o in calls] == r["offsets"]
            assert any(abs(o) > 1e-4 for o in r["offsets"])
            for step, ((poses, angles, coms, noise), offsets) in enumerate(calls[:len(r["poses"]) - 1]):
                mine = push.sample_noise(models.sim, jax.random.fold_in(k_world, step), 1)
                jax.tree.map(np.testing.assert_array_equal, noise, mine)
                assert angles[0] == pytest.approx(r["actions"][step], abs=1e-6)
                res = engine.push(poses, angles, coms, noise, offsets=offsets)
                assert [round(float(v), 6) for v in res.pose[0]] == r["poses"][step + 1]
                if abs(offsets[0]) > 1e-3:
                    assert not np.allclose(engine.push(poses, angles, coms, noise).pose[0], res.pose[0], atol=1e-4)
    finally:
        engine.close()
        ctx.close()
    doc = ex.config_document(cfg)
    assert doc["action_dim"] == 2 and doc["rollout"]["offset_fraction"] == 0.8


def test_a_folder_resumes_only_on_its_action(tmp_path, offset_run):
    out = tmp_path / "f"
    cfg = ex.ExperimentConfig(tables=("strip",), planners=("random",), budgets=(8,), trials=1, max_steps=1,
                              budget_unit="simulations", engine="mujoco", checkpoint=offset_run)
    doc = ex.config_document(cfg)
    folder = ex.ResultsFolder(str(out))
    folder.create(doc)
    assert folder.check(doc) == []
    with pytest.raises(ex.FolderError, match=r"action_dim, the push action: 1 \(world angle\) here, 2"):
        folder.check({**doc, "action_dim": 1})
    old = {k: v for k, v in doc.items() if k != "action_dim"}  # a folder from before issue 20: angle-only
    with open(out / "config.json", "w") as f:
        json.dump(old, f)
    with pytest.raises(ex.FolderError, match="action_dim"):
        folder.check(doc)


def test_the_offset_preset_without_its_checkpoint_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    missing = str(tmp_path / "offset")  # the preset's checkpoint, not trained yet
    monkeypatch.setitem(ex.PRESETS, "offset", {**ex.PRESETS["offset"], "checkpoint": missing})
    out = str(tmp_path / "out")
    assert evaluate.main(["run", "--preset", "offset", "--out", out, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and missing in err[0] and "train.py --preset offset" in err[0], err
    assert not os.path.exists(out)
    cfg = ex.preset("offset")
    assert cfg.budget_unit == "simulations" and cfg.engine == "mujoco" and cfg.trials == 16
    assert cfg.planners == ("oracle", "npt", "pft30", "pft100", "centred", "greedy")
    assert cfg.table_names == ("open", "strip", "ring", "bend")
