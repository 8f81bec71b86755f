"""PNP: shapes, masks (padding never changes an encoding), the empty-history prior, the ELBO terms.

Also home of `synthetic_dataset`, the small analytic stand-in for the simulator that the model
tests share (`from test_pnp import synthetic_dataset, tiny_configs`): the push direction carries the
block, the COM's lever arm about the push line turns it, plus Gaussian noise.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npdpw.models import pnp, supervised, training
from sim.dataset import PushDataset


def synthetic_dataset(n_objects: int, n_pushes: int, seed: int = 0, invalid_fraction: float = 0.0) -> PushDataset:
    """Analytic pushes of 10 x 10 x 5 cm blocks with COMs uniform over the footprint (tests only).

    dyaw = tanh(25 * (com x u)) for push direction u; the block moves 0.1 m along u, less when it
    turns, and drifts sideways with the turn; noise 1.5 mm and 0.02 rad.
    """
    rng = np.random.default_rng(seed)
    half = np.tile(np.array([0.05, 0.05, 0.025], np.float32), (n_objects, 1))
    coms = rng.uniform(-1.0, 1.0, (n_objects, 2)) * half[:, :2]
    angles = rng.uniform(0.0, 2 * np.pi, (n_objects, n_pushes))
    u = np.stack([np.cos(angles), np.sin(angles)], -1)
    dyaw = np.tanh(25.0 * (coms[:, None, 0] * u[..., 1] - coms[:, None, 1] * u[..., 0]))
    side = np.stack([-u[..., 1], u[..., 0]], -1)
    xy = 0.1 * u * (1.0 - 0.3 * np.abs(dyaw))[..., None] + 0.02 * dyaw[..., None] * side
    outcomes = np.concatenate([xy, dyaw[..., None]], -1)
    outcomes += rng.normal(size=outcomes.shape) * np.array([0.0015, 0.0015, 0.02])
    valid = rng.uniform(size=(n_objects, n_pushes)) >= invalid_fraction
    outcomes[~valid] = 0.0
    return PushDataset(
        angles.astype(np.float32), outcomes.astype(np.float32), valid, coms.astype(np.float32), half,
        {"synthetic": True, "seed": seed},
    )


@functools.lru_cache(maxsize=None)
def tiny_dataset() -> PushDataset:
    """The dataset every test's tiny run uses (one shape, so compiled functions are shared)."""
    return synthetic_dataset(48, 10, seed=0)


@functools.lru_cache(maxsize=None)
def tiny_configs() -> dict:
    """The tiny preset's model configs with the statistics `training.train_run` computes."""
    ds = tiny_dataset()
    train_idx, _ = training.split_objects(ds.n_objects, training.PRESETS["tiny"].data.val_fraction, 0)
    stats = pnp.FeatureStats.from_dataset(ds.subset(train_idx))
    return training.model_configs(training.PRESETS["tiny"], stats, 3)


def random_inference(cls, config, seed: int = 0):
    """A `PNPInference` / `SupervisedInference` with random weights drawn by numpy.

    For tests of shapes and masks: skips Flax's initialisers, whose compilation costs seconds.
    """
    module = pnp if cls is pnp.PNPInference else supervised
    graphdef, template = module.abstract_params(config)
    rng = np.random.default_rng(seed)

    def draw(s):
        scale = 1.0 / np.sqrt(s.shape[0]) if len(s.shape) > 1 else 0.1
        return jnp.asarray(rng.normal(0.0, scale, s.shape), s.dtype)

    return cls(graphdef, jax.tree.map(draw, template), config)


@pytest.fixture(scope="module")
def model() -> pnp.PNPInference:
    return random_inference(pnp.PNPInference, tiny_configs()["pnp"], seed=1)


@pytest.fixture(scope="module")
def history():
    """B = 3 histories of T = 6 rows: 2 pushes then padding, 6 pushes, no push (all padding)."""
    ds = tiny_dataset()
    h = np.asarray(pnp.make_history(ds.angles[:3, :6], ds.outcomes[:3, :6]))
    mask = np.arange(6)[None] < np.array([2, 6, 0])[:, None]
    return h, mask


def test_shapes_and_positive_std(model, history):
    h, mask = history
    z_dim = model.config.latent_dim
    belief = model.encode(h, mask)
    assert belief.mean.shape == belief.std.shape == (3, z_dim)
    assert np.all(np.asarray(belief.std) > 0) and np.all(np.isfinite(belief.mean))
    pred = model.decode(belief.mean, h[:, 0, :1])
    assert pred.mean.shape == pred.std.shape == (3, 3)
    assert np.all(np.asarray(pred.std) > 0)
    o = model.sample_outcome(jax.random.key(0), h, mask, h[:, 0, :1])
    assert o.shape == (3, 3) and np.all(np.isfinite(o))
    flax_init = pnp.PNPInference.init(model.config, seed=0)  # the real initialiser: same structure
    assert jax.tree.structure(flax_init.params) == jax.tree.structure(model.params)
    many = pnp.decode_targets(model, jnp.zeros((3, 4, z_dim)), h[:, :5, :1])
    assert many.mean.shape == (3, 4, 5, 3)
    with pytest.raises(AssertionError):
        model.encode(h[..., :3], mask)  # wrong row width


def test_padding_never_changes_an_encoding(model, history):
    h, mask = history
    ref = model.encode(h, mask)
    # Row 0's two pushes moved to the end, with NaN / huge garbage in the padded rows before them.
    moved_h, moved_m = h.copy(), mask.copy()
    moved_h[0] = np.concatenate([np.full((3, 4), np.nan), np.full((1, 4), 1e6), h[0, :2]])
    moved_m[0] = [False] * 4 + [True] * 2
    moved_h[2] = np.nan  # an all-padding row full of NaN
    out = model.encode(moved_h, moved_m)
    np.testing.assert_allclose(out.mean, ref.mean, atol=1e-5)
    np.testing.assert_allclose(out.std, ref.std, atol=1e-5)
    # The encoder is a set function: the order of the pushes does not matter either.
    perm = np.array([5, 3, 1, 0, 2, 4])
    out = model.encode(h[:, perm], mask[:, perm])
    np.testing.assert_allclose(out.mean, ref.mean, atol=1e-5)


def test_empty_history_is_the_finite_learned_prior(model, history):
    h, mask = history
    prior = model.encode(h, mask)  # row 2 is all-masked
    assert np.all(np.isfinite(prior.mean)) and np.all(np.isfinite(prior.std))
    empty = model.encode(np.zeros((3, 0, 4), np.float32), np.zeros((3, 0), bool))
    np.testing.assert_allclose(empty.mean[2], prior.mean[2], atol=1e-6)
    np.testing.assert_allclose(empty.std[2], prior.std[2], atol=1e-6)
    assert np.allclose(empty.mean[0], empty.mean[1])  # same x, no pushes: same prior


def test_kl_is_zero_when_the_context_is_everything(model):
    module = model.model()
    ds = tiny_dataset().subset(slice(0, 4))
    valid = ds.valid.copy()
    valid[3] = False  # an object without a single valid push must not give NaN
    batch = training.to_batch(dataclasses.replace(ds, valid=valid))
    terms = jax.jit(pnp.elbo_terms)
    log_lik, kl = terms(module, batch, batch.valid, jax.random.key(0))
    np.testing.assert_allclose(kl, 0.0, atol=1e-5)
    assert np.all(np.isfinite(log_lik)) and log_lik[3] == 0.0
    _, kl_empty = terms(module, batch, jnp.zeros_like(batch.valid), jax.random.key(0))
    assert np.all(np.asarray(kl_empty[:3]) > 1e-4)
    context = pnp.sample_context(jax.random.key(1), jnp.ones((2000, 10), bool))
    counts = np.bincount(np.asarray(context.sum(1)), minlength=11)
    assert counts.min() > 100  # |D_t| is uniform on 0..K (2000 / 11 = 182 each)


def test_deterministic_path_needs_and_ignores_padding_in_its_context(history):
    cfg = dataclasses.replace(tiny_configs()["pnp"], deterministic_path=True)
    model = random_inference(pnp.PNPInference, cfg, seed=2)
    h, mask = history
    z = jnp.asarray(np.random.default_rng(0).normal(size=(3, cfg.latent_dim)), jnp.float32)
    with pytest.raises(ValueError, match="deterministic path"):
        model.decode(z, h[:, 0, :1])
    ref = model.decode(z, h[:, 0, :1], context=(h, mask))
    padded = (np.where(mask[..., None], h, np.nan), mask)
    out = model.decode(z, h[:, 0, :1], context=padded)
    np.testing.assert_allclose(out.mean, ref.mean, atol=1e-5)
    assert np.all(np.isfinite(ref.mean))


def test_config_validation():
    with pytest.raises(ValueError, match="divisible"):
        pnp.PNPConfig(hidden=10, heads=4)
    with pytest.raises(ValueError, match="n_properties"):
        pnp.PNPConfig(n_properties=2)


def _closed_form_kl(m1, s1, m2, s2):
    """KL(N(m1, s1^2) || N(m2, s2^2)) for diagonal Gaussians, summed over the last axis (float64)."""
    m1, s1, m2, s2 = (np.asarray(v, np.float64) for v in (m1, s1, m2, s2))
    return np.sum(np.log(s2 / s1) + (s1**2 + (m1 - m2) ** 2) / (2 * s2**2) - 0.5, axis=-1)


def test_kl_divergence_matches_the_closed_form():
    rng = np.random.default_rng(5)
    m1, m2 = rng.normal(0.0, 1.5, (2, 6, 4)).astype(np.float32)
    s1, s2 = np.exp(rng.normal(0.0, 0.8, (2, 6, 4))).astype(np.float32)
    q, p = pnp.Gaussian(jnp.asarray(m1), jnp.asarray(s1)), pnp.Gaussian(jnp.asarray(m2), jnp.asarray(s2))
    kl = np.asarray(pnp.kl_divergence(q, p))
    assert kl.shape == (6,)
    np.testing.assert_allclose(kl, _closed_form_kl(m1, s1, m2, s2), rtol=1e-5)
    # One dimension by hand: KL(N(0, 1) || N(1, 2^2)) = log 2 + (1 + 1) / 8 - 1/2.
    one = pnp.kl_divergence(pnp.Gaussian(jnp.zeros(1), jnp.ones(1)), pnp.Gaussian(jnp.ones(1), jnp.full(1, 2.0)))
    assert float(one) == pytest.approx(np.log(2.0) - 0.25, rel=1e-6)
    # Zero for equal distributions; asymmetric (KL(p || q) is the closed form with the roles swapped).
    np.testing.assert_allclose(pnp.kl_divergence(q, q), 0.0, atol=1e-6)
    back = np.asarray(pnp.kl_divergence(p, q))
    np.testing.assert_allclose(back, _closed_form_kl(m2, s2, m1, s1), rtol=1e-5)
    assert np.all(np.abs(back - kl) > 1e-3) and np.all(kl > 0) and np.all(back > 0)
    # Same means, different stds: only the variance terms.
    np.testing.assert_allclose(pnp.kl_divergence(pnp.Gaussian(q.mean, q.std), pnp.Gaussian(q.mean, p.std)),
                               _closed_form_kl(m1, s1, m1, s2), rtol=1e-5)


def test_elbo_kl_is_q_full_against_q_context(model):
    """The loss's KL term is KL(q(z | x, D_T) || q(z | x, D_t)) (in that order) of the encoder's
    beliefs, by the closed form, with D_t a strict subset of D_T."""
    module = model.model()
    ds = tiny_dataset().subset(slice(0, 4))
    batch = training.to_batch(ds)
    valid = np.asarray(batch.valid, bool)
    context = valid & (np.arange(valid.shape[1])[None] < np.array([0, 2, 5, 9])[:, None])
    _, kl = jax.jit(pnp.elbo_terms)(module, batch, jnp.asarray(context), jax.random.key(0))
    history = pnp.make_history(batch.angles, batch.outcomes)
    full = model.encode(history, valid, batch.properties)
    ctx = model.encode(history, context, batch.properties)
    expected = _closed_form_kl(full.mean, full.std, ctx.mean, ctx.std)
    np.testing.assert_allclose(kl, expected, rtol=1e-4, atol=1e-6)
    reverse = _closed_form_kl(ctx.mean, ctx.std, full.mean, full.std)
    assert np.all(np.abs(reverse - expected)[:3] > 1e-3)  # the order shows, far beyond the tolerance
