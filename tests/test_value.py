"""The learned leaf value (issue 37): features, the network, its checkpoint, training, planning."""

import json
import math
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from npdpw import pushing
from npdpw.models import checkpoint
from npdpw.models import value as value_lib
from npdpw.models import value_training
from sim.tables import Table, get_table, strip_table

RUN = "checkpoints/default"
SMALL = value_lib.ValueConfig(hidden=(16,))


def _rotated(table: Table, angle: float) -> Table:
    c, s = math.cos(angle), math.sin(angle)

    def rot(p):
        return (round(c * p[0] - s * p[1], 9), round(s * p[0] + c * p[1], 9))

    return Table(f"{table.name}_rot", tuple(tuple(rot(p) for p in poly) for poly in table.polygons),
                 tuple(tuple(rot(p) for p in hole) for hole in table.holes),
                 (*rot(table.start[:2]), table.start[2] + angle), rot(table.goal), table.goal_radius)


def _features(table, pose):
    problem = value_training.target_problem(table)
    pose = jnp.asarray(pose, jnp.float32)
    hidden = jnp.zeros((pose.shape[0], 2))
    return np.asarray(value_lib.leaf_features(value_lib.ValueConfig(), table, pose, problem.heuristic(pose, "geodesic"),
                                              hidden))


def test_features_read_the_table_in_the_frame_of_the_way_to_the_goal():
    """A pose and its table turned together give the same features (one network serves every
    orientation of a table); the probes see the strip's edges and the pad's."""
    strip = strip_table()
    poses = np.array([[-0.75, 0.0, 0.3], [0.2, 0.1, 1.0], [-0.9, 0.2, 2.0]], np.float32)  # away from corners: there the descent direction reads the 1 cm grid
    a = math.radians(90.0)
    c, s = math.cos(a), math.sin(a)
    turned = np.stack([c * poses[:, 0] - s * poses[:, 1], s * poses[:, 0] + c * poses[:, 1], poses[:, 2] + a], -1)
    f0, f1 = _features(strip, poses), _features(_rotated(strip, a), turned)
    assert f0.shape == (3, value_lib.ValueConfig().feature_dim)
    np.testing.assert_allclose(f0, f1, atol=0.02)
    cfg = value_lib.ValueConfig()
    n_probes = len(cfg.probe_radii) * cfg.probe_directions
    probes = f0[:, 11:11 + n_probes].reshape(3, len(cfg.probe_radii), cfg.probe_directions)
    # On the strip (0.3 m wide) at y = 0.1 the probes 0.15 m to the left (towards +y) are off the
    # table, those straight ahead on it.
    ahead, left = 0, cfg.probe_directions // 4
    assert probes[1, 2, ahead] == 1.0 and probes[1, 2, left] == -1.0


def test_pure_layers_are_the_flax_mlp():
    graphdef, params = value_lib.init_params(SMALL, seed=3)
    x = jax.random.normal(jax.random.key(0), (5, SMALL.feature_dim))
    net = value_lib.from_params(SMALL, params)
    np.testing.assert_allclose(np.asarray(nnx.merge(graphdef, params)(x))[:, 0] * SMALL.scale,
                               np.asarray(net.residual(x)), rtol=1e-5, atol=1e-3)


def test_checkpoint_round_trip_and_refusals(tmp_path):
    _, params = value_lib.init_params(SMALL, seed=1)
    net = value_lib.from_params(SMALL, params, {"training": {"note": "test"}})
    path = tmp_path / "value" / "best.npz"
    value_lib.save_value(path, net)
    back = value_lib.load_value(path)
    assert back == net and hash(back) == hash(net) and back.info["training"]["note"] == "test"
    other = value_lib.from_params(SMALL, value_lib.init_params(SMALL, seed=2)[1])
    assert other != net
    with pytest.raises(checkpoint.CheckpointError, match="expected 'value'"):
        value_lib.load_value(checkpoint.resolve(RUN, "supervised"))
    path.write_bytes(path.read_bytes()[:200])
    with pytest.raises(checkpoint.CheckpointError, match="corrupt"):
        value_lib.load_value(path)


def test_the_learned_leaf_needs_a_network_and_a_position_goal():
    with pytest.raises(ValueError, match="needs a value_net"):
        pushing.PushProblem(strip_table(), leaf_value="learned")
    net = value_lib.from_params(SMALL, value_lib.init_params(SMALL)[1])
    with pytest.raises(ValueError, match="position goals only"):
        pushing.PushProblem(get_table("strip_pose"), leaf_value="learned", value_net=net)
    models = pushing.load_models(RUN)._replace(value_pnp=None)
    with pytest.raises(ValueError, match="value/pnp.npz"):
        pushing.make_agent("npt", strip_table(), models, search="lookahead", leaf_value="learned")
    with pytest.raises(ValueError, match="tree planners"):
        pushing.make_agent("nptcem", strip_table(), models, search="lookahead", leaf_value="learned")
    problem = pushing.PushProblem(strip_table(), leaf_value="learned", value_net=net)
    with pytest.raises(ValueError, match="hidden value"):
        problem.leaf(jnp.zeros(3))


@pytest.mark.parametrize("model", value_lib.MODELS)
def test_the_shipped_networks_beat_one_rollout_on_held_out_tables(model):
    """checkpoints/default/value: each network's calibration (written by train.py --preset value)
    on tables it was not trained on, against the mean of 32 rollouts per pose: closer than the
    geodesic heuristic and than one rollout, the estimate the search has without it."""
    with open(os.path.join(RUN, "value", "metrics.json")) as f:
        m = json.load(f)[model]
    net = value_lib.load_value(value_lib.value_path(RUN, model))
    assert net.fingerprint == m["fingerprint"] and net.config.model == model
    h = m["heldout"]
    assert h["network"]["rmse"] < 0.5 * h["heuristic"]["rmse"]
    assert h["network"]["rmse"] < h["one_rollout"]["rmse"]


def test_train_value_writes_refuses_and_plans(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    for name in ("data_config.json", "pnp", "supervised"):
        src = os.path.join(RUN, name)
        (shutil.copytree if os.path.isdir(src) else shutil.copy)(src, run / name)
    res = value_training.train_value(str(run), value_training.TINY, progress=False, log=lambda s: None)
    assert all(os.path.isfile(f) for f in res["out"].values()) and os.path.isfile(run / "value" / "metrics.json")
    before = (run / "value" / "pnp.npz").read_bytes()
    with pytest.raises(ValueError, match="--overwrite"):
        value_training.train_value(str(run), value_training.TINY, progress=False, log=lambda s: None)
    assert (run / "value" / "pnp.npz").read_bytes() == before  # nothing lost
    models = pushing.load_models(str(run))
    assert models.value_pnp.fingerprint == res["fingerprint"]["pnp"]
    assert models.value_sup.fingerprint == res["fingerprint"]["supervised"]
    assert models.value_pnp.config.hidden_dim == models.pnp.config.latent_dim

    dpw = pushing.LOOKAHEAD_DPW.replace(num_simulations=16, time_budget=None, batch_size=8)
    key = jax.random.key(0)
    for name, net in (("npt", models.value_pnp), ("pft10", models.value_sup)):
        agent = pushing.make_agent(name, strip_table(), models, dpw=dpw, leaf_value="learned", rollout_depth=0)
        assert agent.problem.value_net == net
        state = agent.reset(key, np.array([-0.75, 0.0, 0.0], np.float32))
        decision = agent.act(key, state)
        assert 0.0 <= float(decision.action) < 2 * math.pi and decision.num_simulations == 16


def test_a_sweep_that_cannot_build_its_planners_is_refused_before_anything_is_written(tmp_path):
    """`prepare_sweep` builds every planner on every table: a learned leaf on a pose goal, or for
    CEM, is one line before the folder exists, not a folder of failed trials."""
    from npdpw import experiment as ex

    for preset, planners in (("pose", ("npt",)), ("lookahead", ("oracle", "nptcem"))):
        out = tmp_path / preset
        cfg = ex.preset(preset, planners=planners, trials=1, search={"leaf_value": "learned"})
        with pytest.raises(ValueError, match="position goals only|tree planners"):
            ex.prepare_sweep(cfg, str(out))
        assert not out.exists()
