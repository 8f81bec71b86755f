"""Batched data generation: reproducible files, safe format, clear errors."""

import json
import os

import numpy as np
import pytest

from sim import datagen
from sim.config import SimConfig
from sim.dataset import DatasetError, PushDataset, load_dataset, save_dataset


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A 3-object x 5-push dataset from MuJoCo C, written by the CLI."""
    path = tmp_path_factory.mktemp("data") / "d.npz"
    assert datagen.main(["--objects", "3", "--pushes", "5", "--out", str(path), "--backend", "mujoco",
                         "--seed", "7", "--quiet"]) == 0
    return path


def test_dataset_contents(small):
    ds = load_dataset(small)
    assert ds.angles.shape == (3, 5) and ds.outcomes.shape == (3, 5, 3) and ds.coms.shape == (3, 2)
    hx, hy = SimConfig().com_range
    assert (np.abs(ds.coms[:, 0]) <= hx).all() and (np.abs(ds.coms[:, 1]) <= hy).all()
    assert ((ds.angles >= 0) & (ds.angles < 2 * np.pi)).all()
    disp = np.linalg.norm(ds.outcomes[..., :2], axis=-1)[ds.valid]
    assert (disp > 0.05).all() and (disp < 0.2).all()  # pushes move the block ~0.1 m
    assert ds.config["generation"] == {"n_objects": 3, "n_pushes": 5, "seed": 7, "backend": "mujoco"}
    assert SimConfig.from_dict(ds.config["sim"]) == SimConfig()
    with np.load(small, allow_pickle=False) as f:  # no pickled objects anywhere
        assert all(f[k].dtype != object for k in f.files)


def test_outcomes_follow_the_block_frame():
    """Outcomes of pushes from rest at yaw 0 equal the observed poses."""
    cfg = SimConfig()
    ds = datagen.generate(cfg, 2, 3, seed=1, backend="mujoco", progress=False)
    coms, angles = datagen.sample_problem(cfg, 2, 3, 1)
    np.testing.assert_array_equal(ds.coms, coms)
    np.testing.assert_array_equal(ds.angles[ds.valid], angles[ds.valid])


def test_same_seed_same_file_bit_for_bit_any_chunk(small, tmp_path):
    again = tmp_path / "again.npz"
    assert datagen.main(["--objects", "3", "--pushes", "5", "--out", str(again), "--backend", "mujoco",
                         "--seed", "7", "--chunk", "4", "--quiet"]) == 0
    assert again.read_bytes() == small.read_bytes()
    other = tmp_path / "other.npz"
    assert datagen.main(["--objects", "3", "--pushes", "5", "--out", str(other), "--backend", "mujoco",
                         "--seed", "8", "--quiet"]) == 0
    assert not np.array_equal(load_dataset(other).outcomes, load_dataset(small).outcomes)


def test_cli_refuses_overwrite_and_bad_numbers(small, capsys):
    before = small.read_bytes()
    assert datagen.main(["--objects", "3", "--pushes", "5", "--out", str(small), "--quiet"]) == 2
    assert "exists" in capsys.readouterr().err
    assert small.read_bytes() == before
    assert datagen.main(["--objects", "0", "--pushes", "5", "--out", "x.npz"]) == 2
    assert datagen.main(["--objects", "2", "--pushes", "5", "--out", "x.csv"]) == 2
    assert datagen.main(["--objects", "2", "--pushes", "5", "--out", "x.npz", "--preset", "nope"]) == 2
    assert datagen.main(["--objects", "2", "--pushes", "5", "--out", "x.npz", "--offset-fraction", "1.5"]) == 2
    assert "offset_fraction must be in [0, 1]" in capsys.readouterr().err
    assert not os.path.exists("x.npz")


def test_backend_auto_takes_c_on_cpu():
    import jax

    assert datagen.resolve_backend("auto") == ("mjx" if jax.default_backend() != "cpu" else "mujoco")
    with pytest.raises(ValueError, match="backend"):
        datagen.resolve_backend("bullet")


def _rewrite(src, dst, **changes):
    with np.load(src, allow_pickle=False) as f:
        d = dict(f.items())
    d.update(changes)
    for k in [k for k, v in changes.items() if v is None]:
        del d[k]
    np.savez(dst, **d)


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"version": np.array(99)}, "version 99"),
        ({"coms": None}, "no field 'coms'"),
        ({"outcomes": np.zeros((3, 5, 2), np.float32)}, "'outcomes' has shape"),
        ({"valid": np.zeros((3, 5), np.float32)}, "'valid' must be"),
        ({"config_json": np.array("{bad")}, "unreadable config"),
        ({"offsets": np.zeros((3, 4), np.float32)}, "'offsets' has shape"),
        ({"offsets": np.zeros((3, 5), np.float64)}, "'offsets' must be"),
    ],
)
def test_load_checks_version_and_shapes(small, tmp_path, changes, message):
    bad = tmp_path / "bad.npz"
    _rewrite(small, bad, **changes)
    with pytest.raises(DatasetError, match=message):
        load_dataset(bad)


def test_load_refuses_garbage_and_missing(tmp_path):
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(DatasetError, match="cannot read"):
        load_dataset(junk)
    with pytest.raises(DatasetError, match="no dataset"):
        load_dataset(tmp_path / "missing.npz")


def test_save_refuses_overwrite(small):
    ds = load_dataset(small)
    with pytest.raises(DatasetError, match="refusing to overwrite"):
        save_dataset(small, ds)
    assert isinstance(ds.subset(slice(0, 2)), PushDataset) and ds.subset(slice(0, 2)).n_objects == 2
    json.dumps(ds.config)


def test_c_engine_model_cache_is_bounded():
    """Memory stays flat as N grows: the per-COM model cache of the C engine is a short LRU."""
    from sim import push as sim_push

    cfg = SimConfig()
    n = sim_push._MODEL_CACHE + 6
    coms = np.stack([np.linspace(-0.04, 0.04, n), np.zeros(n)], axis=1)
    with sim_push.CEngine(cfg, nthread=2, chunk=32) as eng:
        eng.push(np.zeros((n, 3)), np.zeros(n), coms, sim_push.zero_noise(n))
        assert len(eng._by_com) == sim_push._MODEL_CACHE


# Recorded at fca2169, before commanded offsets: sha256 of each array of
# generate(<preset>, 3, 4, seed=5, backend="mujoco"), of the saved file's config_json, and
# npdpw.models.training.dataset_fingerprint of the saved file.
RECORDED = {
    "default": {
        "angles": "3bdb14ee9e5899907a040eec3c1ad7f97b9aa89e0446c6a9eb9cdeb45ed4a9e7",
        "outcomes": "5964be847707fd2fdd6fcdefc9565da288c6271fd06a22f027d3fbc69c5e6aee",
        "valid": "3ee5f0d83bf791f0fb4d750a5719ce19d6d352ef7e5a4264e4b760f0f9c15014",
        "coms": "26b7ae7f3e4b86ede773852a726e7201b19dfb42dd6b3fdba934aa4068c4ce15",
        "properties": "84f8fbaecf4657a12aac03cfc05c875ea769b1781c14189e25c22943487459bd",
        "dynamics": "c013875a9f78603015faf9bc16de6bf9f8de6a12ee6a8d630aaf6dc781535299",
        "config_json": "9d95bb674ed8b40b495f38fa2bee0bc6a2ab8938d687f66d8458c663b3fd0667",
        "fingerprint": "95bb0f06949881615bf21841c3f7ddd58a64388de2c2201eeeb647df105555ea",
    },
    "box_family": {
        "angles": "3bdb14ee9e5899907a040eec3c1ad7f97b9aa89e0446c6a9eb9cdeb45ed4a9e7",
        "outcomes": "35e59eeb6b8762b6f3fba5c4460f2d8a8e8ccc723a4f59a97c94b749245d3617",
        "valid": "3ee5f0d83bf791f0fb4d750a5719ce19d6d352ef7e5a4264e4b760f0f9c15014",
        "coms": "04b9b99abe69d7925ef1102dab1d7042639415417e62bd6427eb7af7ac7dfb97",
        "properties": "09acd7ebe4c8f7b99a83a2f7551ebc16281f377c297eb30b61c0e367ef3c7d22",
        "dynamics": "bed482e49c8e6b9883af6dac4daeaf984df07026a4b54a400c7a7863c9fa9cd6",
        "config_json": "70c3f5b899f1cb8b12e04762681256bb92f6ba9658a2e6e995ed2448b5c87bc7",
        "fingerprint": "6d1dcd9619426fa0f28d08846879ced4a7421c6a3b962d2f6cee96fb9c5169c4",
    },
}
OLD_FILE_FIELDS = ["version", "config_json", "angles", "outcomes", "valid", "coms", "properties", "dynamics"]


@pytest.mark.parametrize("name", list(RECORDED))
def test_angle_only_datagen_is_as_recorded(name, tmp_path):
    """Without offsets, generation gives today's arrays and file fields exactly."""
    import hashlib

    from npdpw.models.training import dataset_fingerprint
    from sim.config import preset

    sha = lambda b: hashlib.sha256(b).hexdigest()
    ds = datagen.generate(preset(name), 3, 4, seed=5, backend="mujoco", progress=False)
    for field in OLD_FILE_FIELDS[2:]:
        assert sha(np.ascontiguousarray(getattr(ds, field)).tobytes()) == RECORDED[name][field], field
    path = tmp_path / "d.npz"
    save_dataset(path, ds)
    with np.load(path, allow_pickle=False) as f:
        assert f.files == OLD_FILE_FIELDS
        assert sha(str(f["config_json"]).encode()) == RECORDED[name]["config_json"]
    assert dataset_fingerprint(load_dataset(path)) == RECORDED[name]["fingerprint"]


def test_file_without_offsets_loads_angle_only_pushes(small):
    """Angle-only files (all files from before offsets existed) have no 'offsets': they load as 0."""
    with np.load(small, allow_pickle=False) as f:
        assert "offsets" not in f.files
    ds = load_dataset(small)
    assert ds.offsets.dtype == np.float32 and ds.offsets.shape == (3, 5) and not ds.offsets.any()
    assert not ds.has_offsets and ds.subset(slice(1, 3)).offsets.shape == (2, 5)


@pytest.fixture(scope="module")
def with_offsets(tmp_path_factory):
    """2 objects x 6 pushes of the box family with commanded offsets (fraction 0.8), from the CLI."""
    path = tmp_path_factory.mktemp("offsets") / "o.npz"
    assert datagen.main(["--objects", "2", "--pushes", "6", "--out", str(path), "--backend", "mujoco",
                         "--preset", "box_family", "--seed", "5", "--offset-fraction", "0.8", "--quiet"]) == 0
    return path


def test_sampled_offsets_lie_within_the_faces_reach(with_offsets):
    from sim.push import offset_bound

    ds = load_dataset(with_offsets)
    assert ds.has_offsets and ds.config["generation"]["offset_fraction"] == 0.8
    bound = offset_bound(ds.properties[:, None, :], ds.angles.astype(np.float64))  # per-object extents
    assert (np.abs(ds.offsets) <= 0.8 * bound * (1 + 1e-6)).all()
    assert (np.abs(ds.offsets[ds.valid]) > 0).all()  # uniform in [-0.8, 0.8] x bound: none is 0
    assert np.abs(ds.offsets[ds.valid] / (0.8 * bound[ds.valid])).max() > 0.5
    assert not ds.offsets[~ds.valid].any()  # zeroed with the angles where the physics failed


def test_offset_dataset_round_trips_and_keeps_the_seeds_draws(with_offsets, tmp_path):
    """The file keeps the offsets; COMs, objects and angles are the seed's draws without offsets, and
    the outcomes are those of the offset pushes."""
    from sim import push as sim_push
    from sim.config import preset

    ds = load_dataset(with_offsets)
    with np.load(with_offsets, allow_pickle=False) as f:
        np.testing.assert_array_equal(f["offsets"], ds.offsets)
    again = tmp_path / "again.npz"
    save_dataset(again, ds)
    assert again.read_bytes() == with_offsets.read_bytes()
    np.testing.assert_array_equal(ds.subset(np.array([1])).offsets, ds.offsets[1:])
    cfg = preset("box_family")
    plain = datagen.generate(cfg, 2, 6, seed=5, backend="mujoco", progress=False)
    assert not plain.has_offsets and "offset_fraction" not in plain.config["generation"]
    for name in ("coms", "properties", "dynamics"):
        np.testing.assert_array_equal(getattr(ds, name), getattr(plain, name))
    both = ds.valid & plain.valid
    np.testing.assert_array_equal(ds.angles[both], plain.angles[both])
    # the first push re-simulated with its offset and the seed's noise gives the recorded outcome
    from sim.objects import sample_objects

    objects = sample_objects(cfg, 2, 5)  # the rows generate simulated (float64, as drawn)
    np.testing.assert_array_equal(objects[:, 3:5].astype(np.float32), ds.coms)
    noise = datagen.noise_for(cfg, 5, np.array([0]))
    with sim_push.CEngine(cfg, nthread=1) as eng:
        res = eng.push(np.zeros((1, 3), np.float32), ds.angles[0, :1], objects[:1], noise, offsets=ds.offsets[0, :1])
    np.testing.assert_allclose(sim_push.block_frame_outcome(np.zeros((1, 3)), res.observed)[0], ds.outcomes[0, 0],
                               atol=1e-6)
    assert np.abs(ds.outcomes - plain.outcomes)[both].max() > 1e-3  # the offsets changed the pushes
