"""The polygon encoder (`npdpw.models.shape_encoder`) and the models conditioned through it: the same
outputs for every cyclic shift of the vertex list and whatever the padded slots hold, different
shapes told apart, flat-property models and the shipped checkpoints unchanged, a jitted training
smoke run on random polygons."""

from __future__ import annotations

import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from npdpw.models import checkpoint, pnp, shape_encoder, supervised, training
from test_pnp import random_inference, synthetic_dataset

V = 8
P = shape_encoder.n_properties(V)  # 18
ROOT = os.path.join(os.path.dirname(__file__), "..")


def polygon(verts, hz: float = 0.02, fill: float = 0.0) -> np.ndarray:
    """Properties [2V + 2] of an outline [n, 2] (counter-clockwise), padded with `fill`."""
    verts = np.asarray(verts, np.float64)
    p = np.full(P, fill, np.float32)
    p[0] = len(verts)
    p[1 : 1 + 2 * len(verts)] = verts.ravel()
    p[-1] = hz
    return p


def centred(verts) -> np.ndarray:
    """An outline [n, 2] moved so that its area centroid is the origin."""
    v = np.asarray(verts, np.float64)
    w = np.roll(v, -1, axis=0)
    c = v[:, 0] * w[:, 1] - v[:, 1] * w[:, 0]
    centroid = ((v + w) * c[:, None]).sum(0) / (3.0 * c.sum())
    return v - centroid


def regular(n: int, radius: float, rotation: float = 0.0) -> np.ndarray:
    a = rotation + 2 * np.pi * np.arange(n) / n
    return radius * np.stack([np.cos(a), np.sin(a)], -1)


def shift(props: np.ndarray, k: int) -> np.ndarray:
    """The same polygon with its vertex list starting k vertices later."""
    p = np.array(props)
    n = int(p[0])
    verts = p[1 : 1 + 2 * n].reshape(n, 2)
    p[1 : 1 + 2 * n] = np.roll(verts, -k, axis=0).ravel()
    return p


L_SHAPE = centred(0.02 * np.array([[0, 0], [4, 0], [4, 1.5], [1.5, 1.5], [1.5, 4], [0, 4]]))
T_SHAPE = centred(0.015 * np.array([[-1, 0], [1, 0], [1, 3], [3, 3], [3, 4.5], [-3, 4.5], [-3, 3], [-1, 3]]))


def shapes() -> np.ndarray:
    """[4, P]: a triangle, a square, an L (6 vertices) and a T (8), non-convex ones included."""
    return np.stack([polygon(regular(3, 0.05, 0.3), 0.02), polygon(regular(4, 0.06, 0.1), 0.025),
                     polygon(L_SHAPE, 0.015), polygon(T_SHAPE, 0.03)])


def stats() -> pnp.FeatureStats:
    return pnp.FeatureStats(outcome_std=(0.05, 0.05, 0.3), property_mean=(0.0,) * (P - 1) + (0.022,),
                            property_std=(1.0,) * (P - 1) + (0.007,))


def configs():
    s = stats()
    p = pnp.PNPConfig(latent_dim=3, hidden=16, embed_layers=1, attention_layers=1, heads=2, decoder_layers=2,
                      n_properties=P, stats=s, shape_vertices=V, shape_embed=8)
    q = supervised.SupervisedConfig(hidden=16, layers=2, n_properties=P, stats=s, shape_vertices=V, shape_embed=8)
    return p, q


@pytest.fixture(scope="module")
def models():
    p, q = configs()
    return random_inference(pnp.PNPInference, p, seed=1), random_inference(supervised.SupervisedInference, q, seed=2)


@pytest.fixture(scope="module")
def encoder():
    graphdef, state = nnx.split(shape_encoder.ShapeEncoder(V, 8, rngs=nnx.Rngs(0)))
    return jax.jit(lambda x: nnx.merge(graphdef, state)(x))


def _inputs(b: int):
    rng = np.random.default_rng(0)
    history = jnp.asarray(np.concatenate([rng.uniform(0, 6, (b, 5, 1)), rng.normal(0, 0.05, (b, 5, 3))], -1),
                          jnp.float32)
    mask = jnp.asarray(np.arange(5)[None] < rng.integers(0, 6, b)[:, None])
    actions = jnp.asarray(rng.uniform(0, 6, (b, 2, 1)), jnp.float32)
    return history, mask, actions


def _outputs(models, props):
    net, sup = models
    history, mask, actions = _inputs(props.shape[0])
    q = pnp.encode(net, history, mask, props)
    g = pnp.decode_targets(net, jnp.broadcast_to(q.mean[:, None], (props.shape[0], 2, 3)), actions, props)
    coms = jnp.asarray([[0.01, -0.01], [0.0, 0.02], [-0.01, 0.0]], jnp.float32)
    s = supervised.predict(sup, coms[None], actions[:, :1], props[:, None])  # [B, 3, 3]
    return [q.mean, q.std, g.mean, g.std, s.mean, s.std]


def test_tokens_of_a_square():
    """Edge tokens of a 10 x 10 cm square: lengths 2 L, outward normals, lever arms 1 L, left turns."""
    tokens, valid, n, area = shape_encoder.edge_tokens(polygon(regular(4, 0.05 * np.sqrt(2), np.pi / 4)), V)
    assert int(n) == 4 and valid.tolist() == [True] * 4 + [False] * 4
    np.testing.assert_allclose(area, 4.0, rtol=1e-5)
    t = np.asarray(tokens)
    np.testing.assert_allclose(t[:4, 4], 2.0, rtol=1e-5)  # length / L
    np.testing.assert_allclose(t[:4, 5:7], [[0, 1], [-1, 0], [0, -1], [1, 0]], atol=1e-6)  # outward normals
    np.testing.assert_allclose(t[:4, 7], 1.0, rtol=1e-5)  # distance of each face from the centroid / L
    np.testing.assert_allclose(t[:4, 9:], [[1.0, 0.0]] * 4, atol=1e-6)  # sin, cos of the turn: +90 deg
    assert np.all(t[4:] == 0.0)
    reflex = shape_encoder.edge_tokens(polygon(L_SHAPE), V)[0]
    assert np.sum(np.asarray(reflex)[:6, 9] < 0) == 1  # the L's one reflex vertex


def test_cyclic_shifts_give_the_same_outputs(models, encoder):
    props = shapes()
    base = encoder(props)
    ref = _outputs(models, jnp.asarray(props))
    for k in (1, 2, 5):
        shifted = np.stack([shift(p, k) for p in props])
        assert not np.array_equal(shifted, props)
        np.testing.assert_allclose(encoder(shifted), base, rtol=1e-5, atol=1e-6)
        for a, b in zip(_outputs(models, jnp.asarray(shifted)), ref):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)


def test_padding_never_changes_the_outputs(models, encoder):
    props = shapes()
    clean = _outputs(models, jnp.asarray(props))
    for fill in (np.nan, 1e3, -np.inf):
        dirty = np.stack([polygon(p[1 : 1 + 2 * int(p[0])].reshape(-1, 2), p[-1], fill) for p in props])
        assert not np.all(np.isfinite(dirty)) or fill == 1e3
        np.testing.assert_array_equal(encoder(dirty), encoder(props))
        for a, b in zip(_outputs(models, jnp.asarray(dirty)), clean):
            np.testing.assert_array_equal(a, b)
    # vmappable: a vmap over rows is the batched call
    np.testing.assert_allclose(jax.vmap(encoder)(props), encoder(props), rtol=1e-6, atol=1e-7)


def test_different_shapes_give_different_encodings(models, encoder):
    tri, square = polygon(regular(3, 0.05)), polygon(regular(4, 0.05))  # the same circumradius
    e = np.asarray(encoder(np.stack([tri, square])))
    assert np.max(np.abs(e[0] - e[1])) > 1e-2
    history, _, _ = _inputs(3)
    prior = pnp.encode(models[0], history, jnp.zeros((3, 5), bool), jnp.asarray(np.stack([tri, square, tri]))).mean
    assert not np.allclose(prior[0], prior[1]) and np.allclose(prior[0], prior[2])
    taller = polygon(regular(4, 0.05), hz=0.03)
    assert np.max(np.abs(np.asarray(encoder(taller)) - e[1])) > 1e-3


def test_config_validation_and_round_trip(models, tmp_path):
    with pytest.raises(ValueError, match="n_properties must be 2 \\* shape_vertices \\+ 2 = 18"):
        pnp.PNPConfig(shape_vertices=V)  # n_properties 3
    with pytest.raises(ValueError, match="n_properties must be 2 \\* shape_vertices \\+ 2 = 14"):
        supervised.SupervisedConfig(n_properties=P, stats=stats(), shape_vertices=6)
    with pytest.raises(ValueError, match="shape_vertices must be 0"):
        pnp.PNPConfig(shape_vertices=2, n_properties=6, stats=pnp.FeatureStats(property_mean=(0.0,) * 6,
                                                                               property_std=(1.0,) * 6))
    net, sup = models
    history, mask, actions = _inputs(2)
    with pytest.raises(ValueError, match="needs the object's properties"):
        pnp.encode(net, history, mask)
    with pytest.raises(ValueError, match="needs the object's properties"):
        supervised.predict(sup, jnp.zeros((1, 2)), actions[:, 0])
    assert "shape_encoder" in net.params and "shape_encoder" in sup.params
    pnp.save_pnp(tmp_path / "pnp.npz", net)
    supervised.save_supervised(tmp_path / "sup.npz", sup)
    net2, sup2 = pnp.load_pnp(tmp_path / "pnp.npz", net.config), supervised.load_supervised(tmp_path / "sup.npz")
    assert net2.config == net.config and sup2.config == sup.config
    props = jnp.asarray(shapes()[:3])
    for a, b in zip(_outputs((net2, sup2), props), _outputs(models, props)):
        np.testing.assert_array_equal(a, b)


def test_flat_models_and_shipped_checkpoints_are_unchanged():
    """shape_vertices 0 adds no parameters and computes what it did: the normalised x straight into
    the networks; the shipped checkpoints (written before the field) load as flat models."""
    for run in ("default", "box_family"):
        path = os.path.join(ROOT, "checkpoints", run)
        for cls, kind in ((pnp.PNPConfig, "pnp"), (supervised.SupervisedConfig, "supervised")):
            header = checkpoint.read_header(checkpoint.resolve(path, kind))
            assert "shape_vertices" not in header["config"] and "shape_embed" not in header["config"]
            assert checkpoint.config_from_dict(cls, header["config"]).shape_vertices == 0
    net = pnp.load_pnp(os.path.join(ROOT, "checkpoints", "box_family"))
    assert "shape_encoder" not in net.params
    assert "shape_encoder" not in supervised.load_supervised(os.path.join(ROOT, "checkpoints", "box_family")).params
    cfg = net.config
    with pytest.raises(checkpoint.CheckpointError, match="shape_embed"):
        pnp.load_pnp(os.path.join(ROOT, "checkpoints", "box_family"), dataclasses.replace(cfg, shape_embed=16))
    history, mask, _ = _inputs(3)
    props = jnp.asarray(cfg.stats.property_mean, jnp.float32) * jnp.asarray([[1.0], [0.9], [1.1]])
    q = pnp.encode(net, history, mask, props)

    @jax.jit
    def before(net, history, mask, props):  # encode as written before the shape encoder
        return net.model().latent(pnp.history_features(cfg.stats, history), mask,
                                  pnp.property_features(cfg.stats, props))

    old = before(net, history, mask, props)
    np.testing.assert_array_equal(q.mean, old.mean)
    np.testing.assert_array_equal(q.std, old.std)


def test_training_presets_pass_shape_vertices_to_both_models():
    preset = dataclasses.replace(training.PRESETS["tiny"], shape_vertices=V)
    c = training.model_configs(preset, stats(), P)
    assert c["pnp"].shape_vertices == V and c["supervised"].shape_vertices == V
    flat = training.model_configs(training.PRESETS["tiny"], pnp.FeatureStats(), 3)
    assert flat["pnp"] == dataclasses.replace(training.PRESETS["tiny"].pnp, stats=pnp.FeatureStats())
    with pytest.raises(ValueError, match="n_properties"):
        training.model_configs(preset, pnp.FeatureStats(), 3)
    with pytest.raises(ValueError, match="reads polygons of at most 8 vertices"):
        training.check_data_for_preset(synthetic_dataset(4, 2), preset)  # half extents [3]


def random_polygons(rng, b: int) -> np.ndarray:
    """[b, P]: regular n-gons (n in 3..8) of random radius and rotation, centred, NaN padding."""
    rows = []
    for _ in range(b):
        n = int(rng.integers(3, V + 1))
        rows.append(polygon(regular(n, rng.uniform(0.03, 0.07), rng.uniform(0, 2 * np.pi)),
                            rng.uniform(0.015, 0.03), np.nan))
    return np.stack(rows)


def test_training_smoke_on_random_polygons():
    """A few jitted optimiser steps of both models on polygons with NaN padding: finite, and the
    loss goes down. The outcome's turn depends on the shape (a lever arm of the polygon's size)."""
    rng = np.random.default_rng(0)
    B, K = 8, 6
    props = random_polygons(rng, B)
    angles = rng.uniform(0, 2 * np.pi, (B, K))
    size = np.array([np.abs(p[1 : 1 + 2 * int(p[0])]).max() for p in props])
    coms = rng.uniform(-0.01, 0.01, (B, 2))
    u = np.stack([np.cos(angles), np.sin(angles)], -1)
    dyaw = np.tanh(20 * (coms[:, None, 0] * u[..., 1] - coms[:, None, 1] * u[..., 0]) / size[:, None])
    outcomes = np.concatenate([0.05 * u, dyaw[..., None]], -1) + rng.normal(0, 0.003, (B, K, 3))
    batch = pnp.PushBatch(jnp.asarray(angles, jnp.float32), jnp.asarray(outcomes, jnp.float32),
                          jnp.ones((B, K), bool), jnp.asarray(coms, jnp.float32), jnp.asarray(props))
    pcfg, scfg = configs()
    pcfg = dataclasses.replace(pcfg, attention_layers=0)  # compiles in half the time
    tc = training.TrainConfig(steps=20, learning_rate=1e-2, warmup_steps=0)
    opt = training.OptimizerConfig.of(tc)
    tx = training.make_optimizer(tc)
    idx = jnp.arange(B)
    for kind, cfg in (("pnp", pcfg), ("supervised", scfg)):
        spec = training.MODELS[kind]
        graphdef, _ = spec.abstract_params(cfg)
        # Flax's initialisers for one model (their compilation costs seconds), numpy's for the other
        params = (pnp.init_params(spec.module_cls, cfg, 0) if kind == "supervised"
                  else random_inference(spec.inference_cls, cfg, 0).params)
        state = training.TrainState(params, tx.init(params), jnp.zeros((), jnp.int32))
        losses = []
        for _ in range(tc.steps):
            state, metrics = training.train_step(spec, opt, graphdef, state, batch, idx, jax.random.key(0),
                                                 jnp.float32(tc.learning_rate))
            losses.append(float(metrics["loss"]))
            assert np.isfinite(float(metrics["grad_norm"]))
        assert np.all(np.isfinite(losses)), (kind, losses)
        assert np.mean(losses[-5:]) < losses[0], (kind, losses)
