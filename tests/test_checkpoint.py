"""Checkpoints: save / load / resume give identical predictions; corrupt or mismatched files give a
clear one-line error."""

from __future__ import annotations

import dataclasses
import shutil

import jax
import numpy as np
import pytest

from npdpw.models import checkpoint, pnp, supervised, training
from npdpw.models.checkpoint import CheckpointError
from test_pnp import random_inference, tiny_configs, tiny_dataset


def _assert_same_params(a, b):
    la, lb = jax.tree_util.tree_leaves_with_path(a), jax.tree_util.tree_leaves_with_path(b)
    assert [p for p, _ in la] == [p for p, _ in lb]
    for (path, x), (_, y) in zip(la, lb):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=jax.tree_util.keystr(path))


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    model = random_inference(pnp.PNPInference, tiny_configs()["pnp"], seed=3)
    pnp.save_pnp(root / "pnp.npz", model)
    sup = random_inference(supervised.SupervisedInference, tiny_configs()["supervised"], seed=3)
    supervised.save_supervised(root / "supervised.npz", sup)
    return root, model, sup


def test_save_and_load_give_identical_predictions(saved):
    root, model, sup = saved
    loaded = pnp.load_pnp(root / "pnp.npz", config=model.config)
    _assert_same_params(loaded.params, model.params)
    ds = tiny_dataset()
    h = pnp.make_history(ds.angles[:3, :6], ds.outcomes[:3, :6])
    mask = np.ones((3, 6), bool)
    for a, b in zip(loaded.encode(h, mask), model.encode(h, mask)):
        np.testing.assert_array_equal(a, b)
    loaded_sup = supervised.load_supervised(root / "supervised.npz")
    _assert_same_params(loaded_sup.params, sup.params)
    assert loaded_sup.config == sup.config


def test_corrupt_files_give_a_clear_error(saved, tmp_path):
    root, _, _ = saved
    data = (root / "pnp.npz").read_bytes()
    (tmp_path / "truncated.npz").write_bytes(data[: len(data) // 2])
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF
    (tmp_path / "flipped.npz").write_bytes(bytes(flipped))
    (tmp_path / "text.npz").write_text("not a checkpoint")
    np.savez(tmp_path / "plain.npz", a=np.zeros(3))
    for name, pattern in [("truncated", "corrupt"), ("flipped", "corrupt"), ("text", "corrupt"),
                          ("plain", "not an npdpw-checkpoint"), ("missing", "no checkpoint")]:
        with pytest.raises(CheckpointError, match=pattern) as e:
            pnp.load_pnp(tmp_path / f"{name}.npz")
        assert "\n" not in str(e.value)


def test_mismatched_config_or_kind_names_the_mismatch(saved, tmp_path):
    root, model, _ = saved
    other = dataclasses.replace(model.config, hidden=32)
    with pytest.raises(CheckpointError, match=r"hidden: expected 32, found 16"):
        pnp.load_pnp(root / "pnp.npz", config=other)
    with pytest.raises(CheckpointError, match="holds a 'pnp' model, expected 'supervised'"):
        supervised.load_supervised(root / "pnp.npz")
    template = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), {"params": model.params})
    template["params"]["decoder"]["layers"][0]["bias"] = jax.ShapeDtypeStruct((5,), np.float32)
    with pytest.raises(CheckpointError, match=r"'params/decoder/layers/0/bias' has shape \(16,\), expected \(5,\)"):
        checkpoint.load_tree(root / "pnp.npz", template)
    with pytest.raises(CheckpointError, match="no pnp checkpoint in"):
        pnp.load_pnp(tmp_path)
    with pytest.raises(CheckpointError, match="unknown field 'width'"):
        checkpoint.config_from_dict(pnp.PNPConfig, {"width": 3})
    assert checkpoint.config_from_dict(pnp.PNPConfig, checkpoint.config_to_dict(model.config)) == model.config


def test_resume_continues_exactly(tmp_path):
    ds = tiny_dataset()
    train_idx, val_idx = training.split_objects(ds.n_objects, 0.25, 0)
    args = (training.MODELS["pnp"], tiny_configs()["pnp"], training.PRESETS["tiny"].pnp_train,
            ds.subset(train_idx), ds.subset(val_idx))
    straight, interrupted = str(tmp_path / "straight"), str(tmp_path / "interrupted")
    full = training.fit(*args, straight, progress=False)
    part = training.fit(*args, interrupted, progress=False, stop_at_step=13)  # mid-epoch
    assert part["steps"] == 13 and not part["complete"]
    backup = tmp_path / "backup.npz"
    shutil.copy(f"{interrupted}/last.npz", backup)
    resumed = training.fit(*args, interrupted, progress=False, resume=True)
    assert resumed["complete"] and resumed["best_step"] == full["best_step"]
    assert resumed["best_val"] == full["best_val"]
    a, b = pnp.load_pnp(straight), pnp.load_pnp(interrupted)
    _assert_same_params(a.params, b.params)
    last_a = checkpoint.read_header(f"{straight}/last.npz")
    last_b = checkpoint.read_header(f"{interrupted}/last.npz")
    assert (last_a["step"], last_a["best_val"]) == (last_b["step"], last_b["best_val"])
    assert checkpoint.read_header(backup)["step"] == 13
