"""The object family (`sim.config.box_family`): config, objects, physics at its extremes, data.

The physics tests run on MuJoCo C (fast); one MJX batch checks the engines agree at the family's
extremes on well-conditioned pushes, as `test_sim_physics` does for the default block.
"""

import json

import numpy as np
import pytest

from sim import convergence, datagen, objects as sim_objects, push as sim_push
from sim.config import ConfigError, FamilyConfig, SimConfig, preset
from sim.dataset import load_dataset, save_dataset

QUIET = dict(contact_offset_std=0.0, friction_rel_std=0.0, obs_xy_std=0.0, obs_yaw_std=0.0)


@pytest.fixture(scope="module")
def fam():
    return preset("box_family").replace(noise=QUIET)


def extremes(cfg):
    return sim_objects.family_extremes(cfg)


ANGLES = np.array([0.4, 2.1, 3.9, 5.3])


@pytest.fixture(scope="module")
def c_results(fam):
    ext = extremes(fam)
    rows = np.repeat(np.array(list(ext.values())), len(ANGLES), 0)
    angles = np.tile(ANGLES, len(ext))
    poses = np.zeros((len(rows), 3))
    with sim_push.CEngine(fam, nthread=2) as eng:
        res = eng.push(poses, angles, rows, sim_push.zero_noise(len(rows)))
    out = sim_push.block_frame_outcome(poses, res.pose).reshape(len(ext), len(ANGLES), 3)
    return {name: (out[i], res.valid.reshape(len(ext), -1)[i]) for i, name in enumerate(ext)}


def test_presets_and_json_round_trip():
    cfg = preset("box_family")
    assert cfg.family.size_min == (0.06, 0.06, 0.03) and cfg.family.size_max == (0.14, 0.14, 0.06)
    assert cfg.block.size == pytest.approx(cfg.family.mid_size)
    assert SimConfig.from_dict(json.loads(cfg.to_json())) == cfg
    assert preset("box_family_heldout").family.heldout
    assert "family" not in SimConfig().to_dict()  # single-block configs serialise as before


@pytest.mark.parametrize("change, field", [
    (dict(friction=(0.7, 0.3)), "family.friction"),
    (dict(mass=(-0.1, 0.5)), "family.mass"),
    (dict(size_min=(0.2, 0.06, 0.03)), "family.size_min"),
    (dict(size_max=(0.1, 0.1)), "family.size_max"),
    (dict(heldout_min=(0.07, 0.045, 0.025)), "family.heldout_min"),
    (dict(mass="heavy"), "family.mass"),
])
def test_bad_family_values_are_refused_with_the_field_named(change, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        SimConfig(family=FamilyConfig(**change))


def test_unknown_family_field_is_refused():
    d = preset("box_family").to_dict()
    d["family"]["colour"] = "red"
    with pytest.raises(ConfigError, match="family"):
        SimConfig.from_dict(d)


def test_sampled_objects_lie_in_the_family():
    cfg = preset("box_family")
    rows = sim_objects.sample_objects(cfg, 500, seed=3)
    f = cfg.family
    size = 2 * rows[:, :3]
    assert np.all(size >= np.array(f.size_min) - 1e-12) and np.all(size <= np.array(f.size_max) + 1e-12)
    assert np.all(np.abs(rows[:, 3:5]) <= rows[:, :2])
    assert np.all((rows[:, 5] >= f.friction[0]) & (rows[:, 5] <= f.friction[1]))
    assert np.all((rows[:, 6] >= f.mass[0]) & (rows[:, 6] <= f.mass[1]))
    assert np.array_equal(rows, sim_objects.sample_objects(cfg, 500, seed=3))
    assert size[:, 0].std() > 0.015 and rows[:, 6].std() > 0.05  # they do vary


def test_heldout_objects_lie_outside_the_training_extents():
    cfg = preset("box_family_heldout")
    f = cfg.family
    size = 2 * sim_objects.sample_objects(cfg, 300, seed=1)[:, :3]
    outside = np.any((size < np.array(f.size_min)) | (size > np.array(f.size_max)), axis=1)
    assert outside.all()
    assert np.all(size >= np.array(f.heldout_min) - 1e-12) and np.all(size <= np.array(f.heldout_max) + 1e-12)


@pytest.mark.parametrize("col, value, field", [(6, 0.0, "mass"), (5, -0.2, "friction"), (0, 0.0, "hx"),
                                               (3, 0.2, "com_x"), (4, np.nan, "com_y")])
def test_bad_object_rows_are_refused_with_the_field_named(fam, col, value, field):
    row = np.array(list(extremes(fam).values())[0])
    row[col] = value
    with pytest.raises(ConfigError, match=field):
        sim_objects.check_objects(row[None])
    with sim_push.CEngine(fam, nthread=1) as eng, pytest.raises(ConfigError, match=field):
        eng.push(np.zeros((1, 3)), np.zeros(1), row[None], sim_push.zero_noise(1))


def test_every_extreme_pushes_validly_and_moves_the_block(c_results):
    for name, (out, valid) in c_results.items():
        assert valid.all(), name
        dist = np.linalg.norm(out[:, :2], axis=1)
        # the pusher travels 150 mm: the block moves a good part of that (less when it turns), never more
        assert np.all((dist > 0.05) & (dist < 0.155)), (name, dist)


def test_smaller_blocks_turn_more(c_results):
    """Same COM fraction and push: a small block's COM sits closer to the push line in absolute
    terms but its footprint is smaller, so the pusher's lever arm turns it further."""
    small = np.abs(c_results["smallest"][0][:, 2]).mean()
    large = np.abs(c_results["largest"][0][:, 2]).mean()
    assert small > large


def test_friction_changes_the_outcome_and_mass_does_not(c_results):
    """A kinematic pusher on a uniform-friction table: every force scales with the mass, so the
    quasi-static outcome does not depend on it (docs/family.md, "Simulation"); friction does matter."""
    light, heavy = c_results["lightest"][0], c_results["heaviest"][0]
    assert np.abs(light - heavy).max() < 2e-4
    low, high = c_results["lowest_friction"][0], c_results["highest_friction"][0]
    assert np.abs(low - high).max() > 1e-3


def test_object_rows_of_the_default_block_reproduce_the_com_path(quiet_cfg):
    rng = np.random.default_rng(0)
    coms = rng.uniform(-0.04, 0.04, (4, 2))
    angles = rng.uniform(0, 2 * np.pi, 4)
    poses = np.zeros((4, 3))
    with sim_push.CEngine(quiet_cfg, nthread=1) as eng:
        a = eng.push(poses, angles, coms, sim_push.zero_noise(4))
        b = eng.push(poses, angles, sim_objects.object_rows(quiet_cfg, coms), sim_push.zero_noise(4))
    np.testing.assert_array_equal(a.pose, b.pose)


def test_mjx_and_mujoco_c_agree_at_the_extremes(fam):
    """Every extreme object, 6 pushes each, in one MJX batch: on the well-conditioned pushes (a
    1 um / 1 urad nudge moves the C outcome < 0.02 mm, 0.02 deg) float32 MJX is within 2.5 mm and
    1.5 degrees of float64 MuJoCo C on average (measured: 1.9 mm; the default block's pushes
    agree to 0.75 mm, and to 0.79 mm through these object rows: docs/family.md, "Simulation")."""
    ext = np.array(list(extremes(fam).values()))
    rng = np.random.default_rng(7)
    rows = np.repeat(ext, 6, 0)
    angles = rng.uniform(0, 2 * np.pi, len(rows))
    poses = np.zeros((len(rows), 3))
    nudged = rows.copy()
    nudged[:, 3:5] += 1e-6
    with sim_push.CEngine(fam, nthread=2) as eng:
        a = eng.push(poses, angles, rows, sim_push.zero_noise(len(rows)))
        b = eng.push(poses, angles + 1e-6, nudged, sim_push.zero_noise(len(rows)))
    stable = a.valid & (np.linalg.norm(a.pose[:, :2] - b.pose[:, :2], axis=1) < 2e-5) & (
        np.abs(a.pose[:, 2] - b.pose[:, 2]) < np.deg2rad(0.02))
    assert stable.sum() >= 18
    x = sim_push.push_batch(fam, poses, angles, rows)
    assert np.asarray(x.valid)[a.valid].all()
    pose = np.asarray(x.pose, np.float64)
    err = np.linalg.norm(pose[stable, :2] - a.pose[stable, :2], axis=1)
    assert err.mean() < 2.5e-3, err
    assert np.rad2deg(np.abs(pose[stable, 2] - a.pose[stable, 2])).mean() < 1.5


def test_convergence_study_meets_the_bar_on_every_extreme(capsys):
    """docs/family.md's claim, run as it states it (`python -m sim.convergence --preset box_family`: 32
    pushes, seed 0, MuJoCo C; 5-11 s on 2 shared cores): at the default settings each of the 6 extreme
    objects meets the bar, mean xy error <= 5% of the mean displacement and mean yaw error <= 2 deg
    against the reference (dt/4, 10x iterations). Measured: xy 1.3-3.4%, yaw 0.54-1.64 deg (the
    tightest: highest_friction's yaw, 0.36 deg under the bar); seeds 1-4 pass with more room. The
    pushes must be the claim's 32: at 8 pushes one chaotic push lifts the mean yaw error of
    smallest (2.16 deg) and lowest_friction (2.06 deg) over the bar, and the study exits 1."""
    rc = convergence.main(["--preset", "box_family", "--json"])
    out = capsys.readouterr().out.strip().splitlines()
    rows = json.loads(out[-1])["rows"]
    assert [r["object"] for r in rows] == list(extremes(preset("box_family")))
    for r in rows:
        name = r["object"]
        assert r["valid"] == 32 and r["displacement_mm"] > 40, (name, r["valid"], r["displacement_mm"])
        assert r["xy_mean_mm"] <= convergence.XY_BAR * r["displacement_mm"], (name, f"{100 * r['xy_rel']:.2f}%")
        assert r["yaw_mean_deg"] <= convergence.YAW_BAR_DEG, (name, r["yaw_mean_deg"])
        assert r["ok"], name
    assert "default settings: 6 of 6 extreme objects meet the bar" in out
    assert rc == 0


def test_family_datagen_stores_properties_and_hidden_values(tmp_path, capsys):
    out = tmp_path / "fam.npz"
    assert datagen.main(["--preset", "box_family", "--objects", "6", "--pushes", "3", "--out", str(out), "--quiet"]) == 0
    ds = load_dataset(out)
    rows = sim_objects.sample_objects(preset("box_family"), 6, 0)
    np.testing.assert_allclose(ds.properties, rows[:, :3], rtol=1e-6)
    np.testing.assert_allclose(ds.coms, rows[:, 3:5], rtol=1e-6)
    np.testing.assert_allclose(ds.dynamics, rows[:, 5:], rtol=1e-6)
    assert ds.hidden(4).shape == (6, 4)
    assert SimConfig.from_dict(ds.config["sim"]).family is not None
    assert datagen.main(["--preset", "box_famly", "--objects", "2", "--pushes", "2", "--out", str(tmp_path / "x.npz")]) == 2
    assert "box_famly" in capsys.readouterr().err


def test_dataset_without_dynamics_loads_the_block_values(tmp_path):
    """Files written before the family existed have no `dynamics`: the config's block fills it."""
    ds = load_dataset("checkpoints/default/pushes.npz")
    assert np.all(ds.dynamics == np.array([0.5, 0.2], np.float32))
    with np.load("checkpoints/default/pushes.npz") as f:
        assert "dynamics" not in f.files
    save_dataset(tmp_path / "d.npz", ds.subset(slice(0, 3)))
    assert load_dataset(tmp_path / "d.npz").dynamics.shape == (3, 2)
