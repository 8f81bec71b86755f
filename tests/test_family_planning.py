"""Learning and planning on the object family, on the shipped family checkpoints
(`checkpoints/box_family`, `train.py --preset box_family`): x conditions the PNP, the supervised
model reads all hidden values, PFT-DPW's particles span COM, friction and mass, and a trial draws
a whole object."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

import evaluate
from npdpw import pushing
from npdpw.analysis import context_eval
from npdpw.models import training
from npdpw import experiment as ex
from sim import objects as sim_objects
from sim.dataset import load_dataset
from sim.tables import get_table

RUN = "checkpoints/box_family"
DPW = pushing.DEFAULT_DPW.replace(num_simulations=32, time_budget=None, batch_size=1)  # one batch shape to compile


@pytest.fixture(scope="module")
def models():
    return pushing.load_models(RUN)


@pytest.fixture(scope="module")
def table():
    return get_table("strip")


@pytest.fixture(scope="module")
def obj(models):
    return ex.trial_object(0, "strip", 3, models.sim)


def test_shipped_family_models(models):
    assert models.sim.family is not None and not models.sim.family.heldout
    assert models.sup.config.n_hidden == 4 and len(models.sup.config.stats.com_mean) == 4
    assert models.pnp.config.stats.property_std[0] > 0.01  # x varies in the training data


def test_trial_objects_are_seeded_and_in_the_family(models, obj):
    assert np.array_equal(obj, ex.trial_object(0, "strip", 3, models.sim))
    assert not np.array_equal(obj, ex.trial_object(0, "strip", 4, models.sim))
    sim_objects.check_objects(obj[None])
    f = models.sim.family
    assert np.all(2 * obj[:3] >= np.array(f.size_min)) and np.all(2 * obj[:3] <= np.array(f.size_max))


def test_pft_particles_span_the_hidden_prior(models, table, obj):
    agent = pushing.make_agent("pft16", table, models, dpw=DPW)
    agent.precompile = False  # only the belief is looked at: no search to compile
    belief = agent.reset(jax.random.key(0), np.asarray(table.start), obj)
    parts = np.asarray(belief.particles)
    assert parts.shape == (16, 7)
    lo, hi = sim_objects.hidden_prior_box(models.sim, obj[:3])
    assert np.all(parts[:, 3:] >= lo - 1e-6) and np.all(parts[:, 3:] <= hi + 1e-6)
    assert np.ptp(parts[:, 5]) > 0.05 and np.ptp(parts[:, 6]) > 0.05  # friction and mass are uncertain
    oracle = pushing.make_agent("oracle", table, models, dpw=DPW)
    oracle.precompile = False
    b = oracle.reset(None, np.asarray(table.start), obj)
    np.testing.assert_allclose(np.asarray(b.particles)[0, 3:], obj[3:], rtol=1e-6)


def test_agents_need_the_object_row(models, table):
    agent = pushing.make_agent("npt", table, models, dpw=DPW)
    with pytest.raises(ValueError, match="object row"):
        agent.reset(None, np.asarray(table.start), np.zeros(2))
    with pytest.raises(ValueError, match="resampling"):
        pushing.make_agent("pft10rs", table, models, dpw=DPW)


def test_npt_conditions_on_the_objects_extents(models, table, obj):
    """The same empty history, two boxes: q(z | x) and the predicted pushes differ."""
    agent = pushing.make_agent("npt", table, models, dpw=DPW)
    small = obj.copy()
    small[:3] = np.array(models.sim.family.size_min) / 2
    a = agent.reset(None, np.asarray(table.start), obj)
    b = agent.reset(None, np.asarray(table.start), small)
    assert np.abs(np.asarray(a.z_mean) - np.asarray(b.z_mean)).max() > 1e-3
    d = agent.act(jax.random.key(1), b)
    assert 0.0 <= d.action < 2 * np.pi and d.num_simulations >= 32


def test_a_family_trial_records_its_object(models, table, obj):
    cfg = ex.ExperimentConfig(tables=("strip",), planners=("oracle",), budgets=(16.0,), budget_unit="simulations",
                              trials=4, max_steps=2, engine="mujoco", checkpoint=RUN)
    agent = pushing.make_agent("oracle", table, models, dpw=DPW)
    world = ex.World(models.sim, "mujoco")
    r = ex.run_trial(ex.TrialSpec("strip", "oracle", 16.0, 3), agent, world, table, cfg, models.sim)
    np.testing.assert_allclose(r["object"], obj, atol=1e-6)
    assert r["com"] == pytest.approx(list(obj[3:5]), abs=1e-6)
    assert r["steps"] >= 1 and not r["failed"]


def test_context_eval_on_heldout_objects(models):
    """Five held-out-extent objects: every curve, particles over the 4 hidden values."""
    ds = load_dataset(f"{RUN}/heldout.npz")
    assert ds.config["sim"]["family"]["heldout"]
    cfg = context_eval.ContextEvalConfig(max_context=4, latent_samples=4, particles=64, more_particles=(16,),
                                         max_objects=5, goal_context=4, goal_ratio=2.0)
    res = context_eval.evaluate_context(models.pnp, models.sup, ds, np.arange(ds.n_objects), cfg, models.sim)
    assert set(res["curves"]) == {"pnp_sample", "pnp_mean", "true_com", "pf", "pf16"}
    assert res["hidden"] == ["com_x", "com_y", "friction", "mass"]
    assert "2 x true_com" in res["goal"]["criteria"]
    data = context_eval.prepare(ds, np.arange(5), 4, 0, n_hidden=4)
    parts = np.asarray(context_eval.prior_particles(0, data, 8, models.sim))
    assert parts.shape == (5, 8, 4) and np.all(np.abs(parts[..., :2]) <= np.asarray(data.properties)[:, None, :2])


def test_context_cli_test_set_needs_all_objects(capsys, tmp_path):
    argv = ["context", "--run", RUN, "--data", f"{RUN}/heldout.npz", "--max-context", "2", "--samples", "2",
            "--particles", "8", "4", "--objects", "2", "--plot", str(tmp_path / "c.png"), "--json"]
    assert evaluate.main(argv) == 2  # another dataset without --all-objects
    assert "all-objects" in capsys.readouterr().err
    assert evaluate.main(argv + ["--all-objects"]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(res["curves"]) >= {"pf", "pf4"} and res["n_objects"] == 2


def test_family_preset_refuses_single_block_data():
    ds = load_dataset("checkpoints/default/pushes.npz")
    with pytest.raises(ValueError, match="friction and mass"):
        training.check_data_for_preset(ds, training.PRESETS["box_family"])


def test_figures_draw_each_trials_own_box():
    from npdpw.analysis import report

    assert report._footprint({"object": [0.03, 0.045, 0.02, 0, 0, 0.5, 0.3]}) == (0.06, 0.09)
    assert report._footprint({"com": [0.0, 0.0]}) == report.BLOCK
