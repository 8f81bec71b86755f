"""Supervised observation model: likelihood / sample shapes, masks, and that it learns the COM."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npdpw.models import supervised, training
from test_pnp import tiny_configs, tiny_dataset


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The tiny preset's supervised model fitted for 400 steps; (model, its 12 held-out objects).

    Same config and data shapes as the tiny run of test_training, so the compiled step is shared.
    """
    ds = tiny_dataset()
    train_idx, val_idx = training.split_objects(ds.n_objects, 0.25, 0)
    tc = dataclasses.replace(training.PRESETS["tiny"].supervised_train, steps=400, learning_rate=1e-2, eval_every=100)
    out = tmp_path_factory.mktemp("sup") / "supervised"
    summary = training.fit(
        training.MODELS["supervised"], tiny_configs()["supervised"], tc, ds.subset(train_idx), ds.subset(val_idx),
        str(out), progress=False,
    )
    assert summary["complete"]
    return supervised.load_supervised(str(out)), ds.subset(val_idx)


def test_shapes(trained):
    model, ds = trained
    coms = jnp.zeros((7, 2))
    action, outcome = jnp.array([0.3]), jnp.asarray(ds.outcomes[0, 0])
    assert supervised.log_likelihood(model, coms, action, outcome).shape == (7,)
    assert model.log_likelihood(coms, action, outcome, jnp.asarray(ds.properties[0])).shape == (7,)
    batch = supervised.log_likelihood_batch(model, jnp.zeros((4, 7, 2)), jnp.zeros((4, 1)), jnp.zeros((4, 3)))
    assert batch.shape == (4, 7)
    samples = model.sample(jax.random.key(0), coms, action)
    assert samples.shape == (7, 3) and np.all(np.isfinite(samples))
    pred = supervised.predict(model, coms[:, None], jnp.zeros((1, 5, 1)))
    assert pred.mean.shape == (7, 5, 3) and np.all(np.asarray(pred.std) > 0)
    with pytest.raises(AssertionError):
        supervised.log_likelihood(model, coms, action, outcome[:2])


def test_history_likelihood_ignores_padding(trained):
    model, ds = trained
    from npdpw.models.pnp import make_history

    history = np.asarray(make_history(ds.angles[0], ds.outcomes[0]))  # [10, 4]
    mask = np.arange(10) < 5
    coms = jnp.asarray(np.random.default_rng(0).uniform(-0.05, 0.05, (9, 2)), jnp.float32)
    ref = supervised.history_log_likelihood(model, coms, history, mask)
    padded = np.where(mask[:, None], history, np.nan)
    np.testing.assert_allclose(supervised.history_log_likelihood(model, coms, padded, mask), ref, rtol=1e-6)
    per_push = sum(supervised.log_likelihood(model, coms, history[t, :1], history[t, 1:]) for t in range(5))
    np.testing.assert_allclose(ref, per_push, rtol=1e-4, atol=1e-3)


def test_true_com_scores_higher_than_a_wrong_one(trained):
    model, ds = trained
    from npdpw.models.pnp import make_history

    history = make_history(ds.angles, ds.outcomes)  # [N, K, 4]
    # Per held-out object: the true COM, and the COM mirrored through the centre (a wrong one).
    coms = jnp.stack([jnp.asarray(ds.coms), -jnp.asarray(ds.coms)], axis=1)  # [N, 2, 2]
    score = jax.vmap(supervised.history_log_likelihood, in_axes=(None, 0, 0, 0))(
        model, coms, history, jnp.asarray(ds.valid)
    )  # [N, 2]
    true, wrong = np.asarray(score).T
    far = np.linalg.norm(ds.coms, axis=1) > 0.01  # mirrored COMs near the centre are not wrong enough
    assert far.sum() >= 6
    assert np.mean(true[far] > wrong[far]) >= 0.9, (true, wrong)
