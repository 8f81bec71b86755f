"""The MJCF world, built in code from a `SimConfig`.

A table plane, a free rigid block with its COM set in the MJCF `<inertial>` (so MuJoCo C and MJX
see the same block: editing `body_ipos` after compiling is ignored by MuJoCo C), and a vertical
capsule pusher on a mocap body. Contacts come only from two explicit `<pair>`s, block-table and
pusher-block, each with its friction written out (a pair's default friction is 1): the pusher
can never touch the table (in MJX that explodes the block) and no cylinder-box pair is needed.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from sim.config import SimConfig, array_module

BLOCK_BODY = "block"
PUSHER_BODY = "pusher"
PUSHER_GEOM = -1  # a shape model's pusher geom: its last (`shape_mjcf`)
BLOCK_PAIR, PUSHER_PAIR = 0, 1  # pair ids in `model.pair_*`
# The COM sits 1 micrometre above the block's centre. Physically nil, it keeps the compiler from
# marking the block a "simple" body (mass frame = body frame, diagonal mass matrix), which it does
# for a centred COM. A simple body has another mass-matrix sparsity, so its MjData cannot be
# shared with the other blocks' models in `mujoco.rollout`, and MJX could not edit its COM.
COM_Z = 1e-6


def block_inertia(cfg: SimConfig) -> tuple[float, float, float]:
    """Diagonal inertia of a uniform box of the block's size and mass, about its COM [kg m^2]."""
    x, y, z = cfg.block.size
    m = cfg.block.mass
    return (m * (y * y + z * z) / 12, m * (x * x + z * z) / 12, m * (x * x + y * y) / 12)


def _option(cfg: SimConfig) -> str:
    """The MJCF `<option>` of the solver settings (`PhysicsConfig`)."""
    ph = cfg.physics
    return (f'<option timestep="{ph.timestep}" iterations="{ph.iterations}" ls_iterations="{ph.ls_iterations}" '
            f'tolerance="{ph.tolerance}"\n          solver="{ph.solver}" cone="{ph.cone}"/>')


def mjcf(cfg: SimConfig, com=(0.0, 0.0), friction_scale=(1.0, 1.0)) -> str:
    """The MJCF XML of the world for one block.

    Args:
      cfg: simulator config.
      com: [2] COM offset from the block's geometric centre, block frame [m].
      friction_scale: [2] multipliers of the block-table and pusher-block friction.
    """
    hx, hy, hz = cfg.block.half
    r = cfg.pusher.radius
    half_len = max(0.5 * hz, 1e-3)
    z_push = cfg.pusher.height * cfg.block.size[2]
    mu_t = cfg.block.friction * float(friction_scale[0])
    mu_p = cfg.pusher.friction * float(friction_scale[1])
    ixx, iyy, izz = block_inertia(cfg)
    return f"""
<mujoco model="npdpw_block_push">
  {_option(cfg)}
  <worldbody>
    <geom name="table" type="plane" size="0 0 0.1" contype="0" conaffinity="0"/>
    <body name="{BLOCK_BODY}" pos="0 0 {hz}">
      <freejoint name="block"/>
      <inertial pos="{float(com[0])} {float(com[1])} {COM_Z}" mass="{cfg.block.mass}" diaginertia="{ixx} {iyy} {izz}"/>
      <geom name="block" type="box" size="{hx} {hy} {hz}" contype="0" conaffinity="0"/>
    </body>
    <body name="{PUSHER_BODY}" mocap="true" pos="{-(hx + 4 * r)} 0 {z_push}">
      <geom name="pusher" type="capsule" size="{r} {half_len}" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="table" geom2="block" condim="3" friction="{mu_t} {mu_t} 0.005 0.0001 0.0001"/>
    <pair geom1="pusher" geom2="block" condim="3" friction="{mu_p} {mu_p} 0.005 0.0001 0.0001"/>
  </contact>
</mujoco>
"""


@functools.lru_cache(maxsize=8)
def base_model(cfg: SimConfig) -> mujoco.MjModel:
    """The compiled world with a centred COM; MJX batches COM and friction over copies of it."""
    return mujoco.MjModel.from_xml_string(mjcf(cfg))


def model_for(cfg: SimConfig, com, friction_scale=(1.0, 1.0)) -> mujoco.MjModel:
    """A compiled MuJoCo C model with this COM and friction, set in the MJCF (never edited after)."""
    return mujoco.MjModel.from_xml_string(mjcf(cfg, com, friction_scale))


# Fields of the compiled model that depend on an object's extents, COM, mass or friction, including
# the constants the compiler derives from them (invweights, dof_M0, bounding volumes).
# tests/test_object_fields.py compiles objects that differ in each value, diffs every array field of
# the MjModel and its `stat`, and checks the differing ones are exactly these plus an ignore-list:
# pair_friction (set per push), dof_length (sleeping only; not in MJX's JAX model), stat (unused by
# MJX's solver). body_iquat is constant today (diagonal inertia) but kept for a full inertia.
OBJECT_MODEL_FIELDS = ("body_pos", "body_mass", "body_inertia", "body_invweight0", "body_subtreemass", "body_ipos",
                       "body_iquat", "dof_M0", "dof_invweight0", "geom_size", "geom_rbound", "geom_aabb", "qpos0",
                       "qpos_spring")


@functools.lru_cache(maxsize=4096)
def _object_fields_one(cfg: SimConfig, row: tuple[float, ...]) -> dict[str, np.ndarray]:
    from sim.objects import object_config

    m = model_for(object_config(cfg, row), row[3:5])
    return {k: np.array(getattr(m, k)) for k in OBJECT_MODEL_FIELDS}


def object_fields(cfg: SimConfig, objects) -> dict[str, np.ndarray]:
    """`OBJECT_MODEL_FIELDS` of each object row [B, 7] (`sim.objects`): dict of [B, ...] arrays,
    from MuJoCo's compiler (one compile per distinct object, cached), for MJX to edit in batch."""
    rows = [tuple(float(v) for v in r) for r in np.asarray(objects, np.float64)]
    per = [_object_fields_one(cfg, r) for r in rows]
    return {k: np.stack([p[k] for p in per]) for k in OBJECT_MODEL_FIELDS}


def block_body_id(model: mujoco.MjModel) -> int:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, BLOCK_BODY)


def pair_friction(cfg: SimConfig, friction_scale, friction: float | None = None) -> np.ndarray:
    """[..., 2, 5] pair friction rows for given [..., 2] friction multipliers (as `mjcf` writes);
    ``friction``: the block-table coefficient (None: `cfg.block`'s)."""
    s = np.asarray(friction_scale, np.float64)
    base = np.array([cfg.block.friction if friction is None else friction, cfg.pusher.friction])
    mu = s * base
    rest = np.broadcast_to(np.array([0.005, 0.0001, 0.0001]), mu.shape + (3,))
    return np.concatenate([mu[..., None], mu[..., None], rest], axis=-1)


def free_dof_invweight0(cfg: SimConfig, com3):
    """`dof_invweight0` [6] of the block's free joint with COM offset com3 [3], as MuJoCo's compiler sets it.

    Mean diagonal of the inverse of the 6x6 inertia at the body origin, translational and
    rotational dofs: the translational block is 1/m + [c]x I^-1 [c]x^T, the rotational one I^-1.
    Works on numpy or jax arrays (MJX sets it per batch element when it edits the COM).
    """
    xp = array_module(com3)
    inv_i = 1.0 / xp.asarray(block_inertia(cfg))
    cx, cy, cz = com3[0], com3[1], com3[2]
    diag_t = xp.stack([
        cz * cz * inv_i[1] + cy * cy * inv_i[2],
        cz * cz * inv_i[0] + cx * cx * inv_i[2],
        cy * cy * inv_i[0] + cx * cx * inv_i[1],
    ])
    t = 1.0 / cfg.block.mass + xp.mean(diag_t)
    r = xp.mean(inv_i)
    return xp.concatenate([xp.full((3,), t), xp.full((3,), r)])


# ------------------------------------------------------------------------------ shaped objects


def shape_mjcf(cfg: SimConfig, row, friction_scale=(1.0, 1.0)) -> str:
    """The MJCF XML of the world for one extruded-polygon object (a shape row [22], `sim.shapes`).

    One convex mesh per convex part of the outline (the prism over the part), each with its own
    explicit block-table and pusher-block pair; the uniform prism's full inertia about its
    centroid placed at the row's COM, as `mjcf` places the box's.
    """
    from sim import shapes as sh

    row = np.asarray(row, np.float64)
    shape = sh.shape_from_row(row)
    hz = shape.hz
    r = cfg.pusher.radius
    half_len = max(0.5 * hz, 1e-3)
    z_push = cfg.pusher.height * shape.height
    mu_t = float(row[sh.SHAPE_DYNAMICS][0]) * float(friction_scale[0])
    mu_p = cfg.pusher.friction * float(friction_scale[1])
    mass = float(row[sh.SHAPE_DYNAMICS][1])
    ixx, iyy, izz, ixy, ixz, iyz = sh.shape_inertia(shape, mass)
    com = row[sh.SHAPE_COM]
    # the pusher is the model's last geom (`PUSHER_GEOM`): a paddle's orientation is set there per push
    pusher = (f'<geom name="pusher" type="capsule" size="{r} {half_len}" contype="0" conaffinity="0"/>'
              if cfg.pusher.width == 0 else
              f'<geom name="pusher" type="box" size="{r} {0.5 * cfg.pusher.width} {half_len}" contype="0" conaffinity="0"/>')
    meshes, geoms, pairs = [], [], []
    for k, part in enumerate(shape.parts()):
        pts = [f"{x:.9g} {y:.9g} {z:.9g}" for z in (-hz, hz) for x, y in part]
        meshes.append(f'<mesh name="part{k}" vertex="{" ".join(pts)}"/>')
        geoms.append(f'<geom name="block{k}" type="mesh" mesh="part{k}" contype="0" conaffinity="0"/>')
        pairs.append(f'<pair geom1="table" geom2="block{k}" condim="3" friction="{mu_t} {mu_t} 0.005 0.0001 0.0001"/>')
        pairs.append(f'<pair geom1="pusher" geom2="block{k}" condim="3" friction="{mu_p} {mu_p} 0.005 0.0001 0.0001"/>')
    nl = "\n      "
    return f"""
<mujoco model="npdpw_shape_push">
  {_option(cfg)}
  <asset>
      {nl.join(meshes)}
  </asset>
  <worldbody>
    <geom name="table" type="plane" size="0 0 0.1" contype="0" conaffinity="0"/>
    <body name="{BLOCK_BODY}" pos="0 0 {hz}">
      <freejoint name="block"/>
      <inertial pos="{float(com[0])} {float(com[1])} {COM_Z}" mass="{mass}" fullinertia="{ixx} {iyy} {izz} {ixy} {ixz} {iyz}"/>
      {nl.join(geoms)}
    </body>
    <body name="{PUSHER_BODY}" mocap="true" pos="{-(shape.diameter + 4 * r)} 0 {z_push}">
      {pusher}
    </body>
  </worldbody>
  <contact>
    {nl.join(pairs)}
  </contact>
</mujoco>
"""


@functools.lru_cache(maxsize=256)
def _shape_model(cfg: SimConfig, row: tuple[float, ...]) -> mujoco.MjModel:
    m = mujoco.MjModel.from_xml_string(shape_mjcf(cfg, row))
    if cfg.pusher.width > 0:  # a paddle's geom_quat is set per push: the compiler's "same frame as
        m.geom_sameframe[PUSHER_GEOM] = 0  # its body" shortcut would make MuJoCo C ignore it
    return m


def shape_model(cfg: SimConfig, row) -> mujoco.MjModel:
    """The compiled MuJoCo C model of one shape row [22] (cached per row; friction scale 1: a push
    sets `pair_friction` on a copy)."""
    return _shape_model(cfg, tuple(float(v) for v in np.asarray(row, np.float64)))


def shape_pair_friction(cfg: SimConfig, row, friction_scale) -> np.ndarray:
    """[2 P, 5] pair friction rows of a shape model with P convex parts (table, pusher per part,
    as `shape_mjcf` writes them) for friction multipliers [2]."""
    from sim.shapes import SHAPE_DYNAMICS, signature

    one = pair_friction(cfg, friction_scale, friction=float(np.asarray(row)[SHAPE_DYNAMICS][0]))
    return np.tile(one, (len(signature(row)), 1))
