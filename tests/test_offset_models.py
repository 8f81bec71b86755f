"""The learned models with the contact-offset action (issue 20, item 2): (angle, offset) in both
models, old checkpoints and angle-only models unchanged, the offset preset trains end to end."""

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npdpw import checkpoint, pnp, supervised, training

RUN = os.path.join(os.path.dirname(__file__), "..", "checkpoints", "default")


def test_config_fields_added_later_keep_old_checkpoints_loadable():
    """A field absent from a checkpoint's header is dropped from the comparison only where the
    expected value is its default; a non-default value still names the difference."""
    defaults = {"a": 1, "new": 1, "stats": {"x": 0.0, "scale": 1.0}}
    found = {"a": 1, "stats": {"x": 0.0}}
    assert checkpoint.without_later_defaults(defaults, found, defaults) == found
    wanted = {"a": 1, "new": 2, "stats": {"x": 0.0, "scale": 1.0}}
    assert checkpoint.without_later_defaults(wanted, found, defaults) == {"a": 1, "new": 2, "stats": {"x": 0.0}}
    # the shipped checkpoints were written before action_dim and offset_std, and load as angle-only
    header = checkpoint.read_header(checkpoint.resolve(RUN, "pnp"))
    assert "action_dim" not in header["config"] and "offset_std" not in header["config"]["stats"]
    assert pnp.load_pnp(RUN).config.action_dim == 1
    assert supervised.load_supervised(RUN).config.action_dim == 1
    with pytest.raises(checkpoint.CheckpointError, match="action_dim"):
        pnp.load_pnp(RUN, dataclasses.replace(pnp.load_pnp(RUN).config, action_dim=2))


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


def _configs():
    stats = pnp.FeatureStats(outcome_std=(0.05, 0.05, 0.3), offset_std=0.03)
    p = pnp.PNPConfig(latent_dim=3, hidden=16, embed_layers=1, attention_layers=1, heads=2, decoder_layers=2,
                      stats=stats, action_dim=2)
    s = supervised.SupervisedConfig(hidden=16, layers=2, stats=stats, action_dim=2)
    return p, s


def test_both_models_read_the_offset():
    """With action_dim 2 the history rows are (angle, offset, dx, dy, dyaw) and the actions
    (angle, offset); the offset changes the prediction; an angle-only row or batch is refused."""
    pcfg, scfg = _configs()
    net, sup = pnp.PNPInference.init(pcfg, seed=0), supervised.SupervisedInference.init(scfg, seed=0)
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


def test_the_offset_preset_trains_on_offset_data_and_refuses_angle_only_data(tmp_path):
    """`train_run` with the tiny offset preset on simulated offset pushes writes both models with
    action_dim 2 and the data's offset scale; the fingerprint counts the offsets; an angle-only
    preset refuses offset data and the other way round."""
    from sim import datagen
    from sim.config import SimConfig

    ds = datagen.generate(SimConfig(), 12, 4, seed=3, backend="mujoco", progress=False, offset_fraction=0.8)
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
    train_configs = {k: dataclasses.replace(getattr(preset, f"{k}_train"), steps=4) for k in ("pnp", "supervised")}
    training.train_run(ds, str(tmp_path / "run"), train_configs=train_configs, preset=preset, val_fraction=0.25,
                       progress=False, log=lambda *_: None)
    net = pnp.load_pnp(str(tmp_path / "run"))
    sup = supervised.load_supervised(str(tmp_path / "run"))
    assert net.config.action_dim == 2 and sup.config.action_dim == 2
    valid = ds.valid
    assert net.config.stats.offset_std == pytest.approx(float(np.sqrt(np.mean(ds.offsets[valid] ** 2))), rel=0.5)
    # the context study runs on offset data: rows and actions carry the offset
    from npdpw import context_eval

    data = context_eval.prepare(ds, np.arange(6), 2, 0)
    assert data.history.shape[-1] == 5 and data.actions.shape[-1] == 2
    cfg = context_eval.ContextEvalConfig(max_context=2, latent_samples=2, particles=8, goal_context=2)
    res = context_eval.evaluate_context(net, sup, ds, np.arange(6), cfg)
    assert all(np.isfinite(res["curves"][k]["nll"]).all() for k in ("pnp_mean", "true_com", "pf"))
