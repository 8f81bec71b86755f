"""`sim.model.OBJECT_MODEL_FIELDS` is exactly what changes between the compiled models of objects.

MJX pushes a family object by writing that object's `OBJECT_MODEL_FIELDS` (from MuJoCo's compiler)
into one base model. A field that differs between objects but is not listed would silently keep
the base object's value in MJX, so these tests compile objects that differ in every value of an
object row (extents, COM, friction, mass), diff every numpy-array field of the compiled
`mujoco.MjModel` and of its `stat` struct, and check the differing ones against the list and an
explicit ignore-list. Compiling a dozen models takes milliseconds.
"""

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from sim import model as sim_model
from sim import objects as sim_objects
from sim.config import preset

# Fields that differ between objects but need not be in OBJECT_MODEL_FIELDS, each with why.
IGNORED = {
    # The block-table pair's friction is the row's friction: MJX writes it per push from the row
    # (`sim.push._mjx_object_push_one`, `sim.model.pair_friction`), MuJoCo C compiles it in the MJCF.
    "pair_friction",
    # A dof's length scale, read only by MuJoCo's sleeping (off here: no `sleep` enable flag) and the
    # MJX Warp backend; MJX's JAX Model has no such field (checked below) and MuJoCo C compiles
    # each object's own model.
    "dof_length",
    # Model statistics. MJX's JAX solver rescales its tolerances by the trace of the mass matrix of
    # the data, never by stat.meaninertia, and the rest (mean mass and size, extent, centre) only
    # scale visualisation; MuJoCo C compiles each object's own model, stat included.
    "stat.meaninertia", "stat.meanmass", "stat.meansize", "stat.extent", "stat.center",
}
# Listed but constant today: the block's inertia is written as `diaginertia`, so its inertial frame
# is never rotated; it would vary with a full (non-diagonal) inertia, and then MJX must edit it.
LISTED_CONSTANT = {"body_iquat"}


@pytest.fixture(scope="module")
def cfg():
    return preset("box_family")


@pytest.fixture(scope="module")
def rows(cfg):
    """Objects that differ in each value of a row: the family's 6 extremes (sizes, masses,
    frictions at their bounds, COMs at a fraction of their extents), 4 random family objects, and
    the mid-size block with two other COMs (COM alone changes)."""
    ext = np.array(list(sim_objects.family_extremes(cfg).values()))
    rand = sim_objects.sample_objects(cfg, 4, seed=11)
    mid = np.repeat(ext[2:3], 2, 0)
    mid[:, 3:5] = [[-0.8 * mid[0, 0], 0.6 * mid[0, 1]], [0.0, -0.95 * mid[0, 1]]]
    out = np.concatenate([ext, rand, mid])
    assert len(np.unique(out[:, :3], axis=0)) >= 6 and len(np.unique(out[:, 3:5], axis=0)) >= 8
    assert len(np.unique(out[:, 5])) >= 6 and len(np.unique(out[:, 6])) >= 6
    return out


@pytest.fixture(scope="module")
def models(cfg, rows):
    """The compiled model of each object, as `sim.model.object_fields` compiles it, and the base
    model that MJX edits (`sim.push._mjx_model`)."""
    per = [sim_model.model_for(sim_objects.object_config(cfg, r), r[3:5]) for r in rows]
    return per + [sim_model.base_model(cfg)]


def array_fields(m: mujoco.MjModel) -> dict[str, np.ndarray]:
    """Every numpy-array attribute of a compiled model, and of its `stat` struct as 'stat.NAME'."""
    out = {k: getattr(m, k) for k in dir(m) if not k.startswith("_") and isinstance(getattr(m, k), np.ndarray)}
    for k in dir(m.stat):
        if not k.startswith("_"):
            out[f"stat.{k}"] = np.asarray(getattr(m.stat, k))
    return out


def differing(fields: list[dict[str, np.ndarray]]) -> set[str]:
    first = fields[0]
    assert all(f.keys() == first.keys() for f in fields)
    return {k for k in first
            if any(f[k].shape != first[k].shape or not np.array_equal(f[k], first[k]) for f in fields[1:])}


def test_the_fields_that_differ_between_objects_are_exactly_the_listed_ones(models):
    fields = [array_fields(m) for m in models]
    assert len(fields[0]) > 400  # every array of the model (482 in MuJoCo 3.17), not a handful
    assert {"stat.meaninertia", "stat.extent"} <= fields[0].keys()
    diff = differing(fields)
    listed = set(sim_model.OBJECT_MODEL_FIELDS)
    assert len(listed) == len(sim_model.OBJECT_MODEL_FIELDS)
    assert listed <= fields[0].keys()
    assert not listed & IGNORED
    assert LISTED_CONSTANT <= listed
    assert IGNORED <= diff, f"ignored but equal in every object (drop them): {sorted(IGNORED - diff)}"
    missing = diff - listed - IGNORED
    assert not missing, f"differ between objects but are neither listed nor ignored: {sorted(missing)}"
    extra = listed - diff - LISTED_CONSTANT
    assert not extra, f"listed but equal in every object: {sorted(extra)}"
    for k in LISTED_CONSTANT - diff:
        np.testing.assert_array_equal(fields[0][k][sim_model.block_body_id(models[0])], [1, 0, 0, 0])


def mjx_leaves(mx) -> dict[str, np.ndarray]:
    return {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_flatten_with_path(mx)[0]}


def test_mjx_model_of_each_object_is_the_base_model_with_the_listed_fields_written(cfg, rows, models):
    """What MJX pushes with (the base model with the object's `object_fields` written in) is the
    MJX model of that object's own compiled model, in every leaf except the ignored ones."""
    base = mjx.put_model(models[-1])
    fields = sim_model.object_fields(cfg, rows)
    ignored = {"." + k for k in IGNORED}
    own_leaves = [mjx_leaves(mjx.put_model(m)) for m in models[:-1]]
    assert len(own_leaves[0]) > 100
    assert not any(k == ".dof_length" or k.endswith(".dof_length") for k in own_leaves[0])
    diff = differing(own_leaves + [mjx_leaves(base)])
    constant = {"." + k for k in LISTED_CONSTANT}
    assert diff - ignored - constant == {"." + k for k in sim_model.OBJECT_MODEL_FIELDS} - constant
    for i, own in enumerate(own_leaves):
        edited = mjx_leaves(base.replace(**{k: np.asarray(v[i], np.float32) for k, v in fields.items()}))
        assert edited.keys() == own.keys()
        for k in own:
            if k not in ignored:
                assert edited[k].shape == own[k].shape, (i, k)
                np.testing.assert_array_equal(edited[k].astype(own[k].dtype), own[k], err_msg=f"object {i}: {k}")
