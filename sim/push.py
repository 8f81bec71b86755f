"""A push, as in the paper, simulated by MJX (jitted, vmapped) or MuJoCo C (`mujoco.rollout`).

A push: the pusher moves along the world-frame direction `angle` (theta in [0, 2pi), the
heading of the pusher's motion), its line of motion offset from the block's geometric centre
across itself by the commanded `offset` (the action is (angle, offset); offset 0, the default,
runs the line through the centre) and jittered by the contact-offset noise, at
`cfg.pusher.speed` for `cfg.pusher.duration`, starting `standoff` short of the block; then it
backs off and the block settles for `cfg.physics.settle_time`. The observation is the block's
new pose (x, y, yaw) in SE(2), with Gaussian observation noise. A shape row's push may also
choose its length (issue 45, ``lengths=``: the action (angle, offset, length)): the pusher then
travels ``length`` at ``length / duration`` in the same number of steps.

Poses are [..., 3] = (x [m], y [m], yaw [rad]); COMs are [..., 2] offsets from the geometric
centre in the block frame [m]. Offsets are [B] metres along n = (-sin rel, cos rel) in the block
frame (rel = angle - yaw: the push direction in the block frame; positive offsets lie to the left
of the push), bounded by the contacted face's reach, `offset_bound`. Where a COM [B, 2] is taken,
an object row [B, 7] may be given instead (`sim.objects`: half extents, COM, block-table
friction, mass): every push then simulates its own object, as the object family needs (MJX
edits the batched model fields and the constants MuJoCo's compiler derives from them; MuJoCo C
compiles each object's MJCF).
"""

from __future__ import annotations

import copy
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import contextlib
import io

import mujoco
import numpy as np

from sim import model as sim_model
from sim import objects as sim_objects
from sim.config import SimConfig, angle_wrap
from sim.config import array_module as _xp

# A push fails (valid=False) when the block tilts more than this or leaves the table plane.
MAX_TILT_COS = float(np.cos(np.deg2rad(10.0)))
MAX_Z_ERROR = 0.5  # fraction of the block's half height
_ORIGIN = np.zeros(3)


@functools.cache
def _mjx():
    """``mujoco.mjx``, imported on first use: it takes about 1.2 s to import (scipy, trimesh), and
    a process that runs only the MuJoCo C world (a pool worker, the CLI's C-world sweeps) never
    needs it."""
    with contextlib.redirect_stdout(io.StringIO()):  # mjx prints "Failed to import warp" to stdout
        from mujoco import mjx
    return mjx


# Compiled models kept per COM by CEngine. A compiled MjModel holds ~300 kB; datagen visits the
# objects in order and a closed-loop trial has one COM, so a short LRU keeps memory flat.
_MODEL_CACHE = 64


class PushNoise(NamedTuple):
    """Per-push noise draws, shared by both engines so a seed means the same pushes in each."""

    contact_offset: jax.Array  # [B] offset of the push line across itself [m]
    friction_scale: jax.Array  # [B, 2] multipliers of block-table and pusher-block friction
    obs: jax.Array  # [B, 3] observation noise added to (x, y, yaw)


class PushResult(NamedTuple):
    pose: jax.Array  # [B, 3] true pose after the push (block at rest)
    observed: jax.Array  # [B, 3] what the robot sees: `pose` plus observation noise
    valid: jax.Array  # [B] False where the physics failed (NaN, tipped, launched); pose is then the start pose


def sample_noise(cfg: SimConfig, key: jax.Array, batch: int) -> PushNoise:
    """Draw the noise of `batch` pushes from `key` (all zeros where the config turns it off)."""
    n = cfg.noise
    k1, k2, k3 = jax.random.split(key, 3)
    offset = n.contact_offset_std * jax.random.normal(k1, (batch,))
    fscale = jnp.clip(1.0 + n.friction_rel_std * jax.random.normal(k2, (batch, 2)), 0.5, 1.5)
    obs = jax.random.normal(k3, (batch, 3)) * jnp.array([n.obs_xy_std, n.obs_xy_std, n.obs_yaw_std])
    return PushNoise(offset, fscale, obs)


def zero_noise(batch: int) -> PushNoise:
    return PushNoise(jnp.zeros((batch,)), jnp.ones((batch, 2)), jnp.zeros((batch, 3)))


def offset_bound(half, rel_angle):
    """The largest |offset| [...] a push at `rel_angle` [...] (push direction in the block frame,
    rad) may be commanded: hx |sin rel| + hy |cos rel|, the half-width of the block's footprint
    seen along the push (numpy or jax inputs).

    `half`: [..., >=2] half extents (hx, hy, ...) [m], e.g. `cfg.block.half` or object rows'
    first three columns [B, 3]; broadcast against `rel_angle`. At the bound the push line passes
    through a corner of the footprint.
    """
    xp = _xp(half, rel_angle)
    half = xp.asarray(half)
    return half[..., 0] * xp.abs(xp.sin(rel_angle)) + half[..., 1] * xp.abs(xp.cos(rel_angle))


def check_offsets(offsets, rel_angles, half) -> np.ndarray:
    """Commanded offsets [B] as float64, refused (ValueError) if not [B], not finite or beyond
    `offset_bound(half, rel_angles)`; `rel_angles` [B], `half` [B, >=2] or [>=2]. Concrete values only."""
    rel = np.asarray(rel_angles, np.float64)
    off = np.asarray(offsets, np.float64)
    if off.shape != rel.shape:
        raise ValueError(f"offsets must be [B] = [{rel.shape[0]}], got shape {off.shape}")
    bound = np.broadcast_to(offset_bound(np.asarray(half, np.float64), rel), rel.shape)
    # the slack covers float32 rounding of offsets drawn at the bound (sim.datagen)
    bad = ~np.isfinite(off) | ~(np.abs(off) <= bound * (1 + 1e-6) + 1e-9)
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"push {i}: offset {off[i]:.6g} m at relative angle {rel[i]:.6g} rad must be finite and "
                         f"within the contacted face's reach +-{bound[i]:.6g} m (offset_bound)")
    return off


def _line_offset(noise: PushNoise, offsets):
    """Offset [B] of the pusher's line: the commanded `offsets` plus the contact-offset noise
    (None: the noise alone, the computation of angle-only pushes as it always was)."""
    return noise.contact_offset if offsets is None else offsets + noise.contact_offset


def pusher_path(cfg: SimConfig, pose, angle, contact_offset, half=None):
    """World positions of the pusher before each physics step: [n_steps, 3] (numpy or jax inputs).

    The pusher starts just outside the block inflated by its radius + standoff, on the line
    through the centre offset across by `contact_offset` (the line's whole offset: commanded plus
    noise), so it pushes for the whole duration. `half` [3]: the object's half extents (None:
    `cfg.block`'s).
    """
    xp = _xp(pose, half)
    hx, hy, hz = cfg.block.half if half is None else (half[0], half[1], half[2])
    rel = angle - pose[2]
    u = xp.stack([xp.cos(rel), xp.sin(rel)])  # push direction, block frame
    n = xp.stack([-u[1], u[0]])
    p = contact_offset * n  # a point of the push line, block frame
    rho = cfg.pusher.radius + cfg.pusher.standoff
    h = xp.array([hx + rho, hy + rho])
    au = xp.maximum(xp.abs(u), 1e-9)
    t_exit = xp.min((h + p * xp.sign(u)) / au)  # exit of p - t u from the inflated box
    v, dt = cfg.pusher.speed, cfg.physics.timestep
    s = -t_exit + v * dt * xp.arange(cfg.n_push_steps)  # signed position along u, per step
    s_settle = xp.full((cfg.n_settle_steps,), -t_exit + v * dt * cfg.n_push_steps - 0.02)
    s = xp.concatenate([s, s_settle])
    c, si = xp.cos(pose[2]), xp.sin(pose[2])
    rot = xp.array([[c, -si], [si, c]])
    pts = p[None, :] + s[:, None] * u[None, :]  # block frame
    world = pose[None, :2] + pts @ rot.T
    z = cfg.pusher.height * 2 * hz
    return xp.concatenate([world, xp.zeros((world.shape[0], 1), world.dtype) + z], axis=1)


def shape_pusher_path(cfg: SimConfig, rel_angle: float, contact_offset: float, row,
                      length: float | None = None) -> np.ndarray:
    """`pusher_path` of a push on an extruded polygon (a shape row [22], `sim.shapes`) at rest at
    the origin with yaw 0: [n_steps, 3] (numpy, float64).

    The pusher starts where its disk (radius + standoff) first touches the footprint along the
    line `contact_offset` n + s u (`sim.shapes.disk_contact_s`), so it pushes for the whole
    duration; a line whose disk misses the footprint (only the contact noise can push it there)
    starts behind the object and passes it by. ``length`` [m]: the pusher's travel in the push
    (issue 45), at speed ``length / cfg.pusher.duration`` for the same duration, so every push is
    the same number of steps; None: ``cfg.pusher.speed``, the paper's 15 cm push.
    """
    from sim import shapes as sh

    v = sh.row_vertices(row)
    rho = cfg.pusher.radius + cfg.pusher.standoff
    s0 = (sh.disk_contact_s(v, rel_angle, contact_offset, rho) if cfg.pusher.width == 0
          else sh.paddle_contact_s(v, rel_angle, contact_offset, 0.5 * cfg.pusher.width, rho))
    u, n = sh.push_frame(float(rel_angle))
    if not np.isfinite(s0):
        s0 = float(np.min(v @ u)) - rho
    vel = cfg.pusher.speed if length is None else float(length) / cfg.pusher.duration
    dt = cfg.physics.timestep
    s = s0 + vel * dt * np.arange(cfg.n_push_steps)
    s_settle = np.full((cfg.n_settle_steps,), s0 + vel * dt * cfg.n_push_steps - 0.02)
    s = np.concatenate([s, s_settle])
    pts = contact_offset * n[None, :] + s[:, None] * u[None, :]
    z = cfg.pusher.height * 2 * float(sh.row_hz(row))
    return np.concatenate([pts, np.full((len(s), 1), z)], axis=1)


def paddle_quat(rel_angles) -> np.ndarray:
    """[B, 4] the pusher geom's orientation (w, x, y, z) for pushes at relative angles [B] in the
    block frame: a paddle's face square to the push (its thickness along u). Read only when
    ``cfg.pusher.width`` > 0; the capsule's model is never edited."""
    half = 0.5 * np.asarray(rel_angles, np.float64)
    z = np.zeros_like(half)
    return np.stack([np.cos(half), z, z, np.sin(half)], axis=-1)


def check_shape_offsets(offsets, rel_angles, rows) -> np.ndarray:
    """Commanded offsets [B] on shape rows [B, 22], refused (ValueError) if not finite or outside
    the footprint's extent across the push (`sim.shapes.offset_range`: the line would miss it)."""
    from sim import shapes as sh

    off = np.asarray(offsets, np.float64)
    rel = np.asarray(rel_angles, np.float64)
    if off.shape != rel.shape:
        raise ValueError(f"offsets must be [B] = [{rel.shape[0]}], got shape {off.shape}")
    for i in range(len(off)):
        lo, hi = sh.offset_range(sh.row_vertices(rows[i]), rel[i])
        if not (np.isfinite(off[i]) and lo - 1e-9 <= off[i] <= hi + 1e-9):
            raise ValueError(f"push {i}: offset {off[i]:.6g} m at relative angle {rel[i]:.6g} rad must be finite and "
                             f"within the footprint's extent [{lo:.6g}, {hi:.6g}] m across the push "
                             f"(sim.shapes.offset_range): the line misses the object")
    return off


# The pusher travels at most this far in a push of chosen length [m] (`check_lengths`): twice the
# paper's 15 cm, the longest a model of this package is trained on being 15 cm.
MAX_PUSH_LENGTH = 0.3


def default_length(cfg: SimConfig) -> float:
    """The pusher's travel in a push of no chosen length [m]: speed x duration (the paper's 0.15)."""
    return cfg.pusher.speed * cfg.pusher.duration


def check_lengths(lengths, batch: int) -> np.ndarray:
    """Commanded push lengths [B] [m] (issue 45) as float64, refused (ValueError) if not [B], not
    finite or outside (0, `MAX_PUSH_LENGTH`]."""
    ln = np.asarray(lengths, np.float64)
    if ln.shape != (batch,):
        raise ValueError(f"lengths must be [B] = [{batch}], got shape {ln.shape}")
    bad = ~(np.isfinite(ln) & (ln > 0) & (ln <= MAX_PUSH_LENGTH))
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ValueError(f"push {i}: length {ln[i]:.6g} m must be finite and in (0, {MAX_PUSH_LENGTH}] m")
    return ln


def _refuse_box_lengths(lengths):
    if lengths is not None:
        raise ValueError("a push of chosen length (lengths=) is for shape rows [B, 22] (sim.shapes); a box's "
                         "push is the pusher's speed x duration")


def yaw_from_quat(q):
    """Yaw of [..., 4] (w, x, y, z) quaternions (numpy or jax)."""
    xp = _xp(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_from_yaw(yaw):
    xp = _xp(yaw)
    zero = xp.zeros_like(yaw)
    return xp.stack([xp.cos(yaw / 2), zero, zero, xp.sin(yaw / 2)], axis=-1)


def _tilt_and_lift(cfg: SimConfig, qpos, hz=None):
    """Per-state tilt (1 - z component of the block's z axis) and |z - rest height| / half height
    (`hz`, broadcastable against qpos[..., 0]; None: `cfg.block`'s)."""
    xp = _xp(qpos)
    q = qpos[..., 3:7] / xp.linalg.norm(qpos[..., 3:7], axis=-1, keepdims=True)
    tilt = 2 * (q[..., 1] ** 2 + q[..., 2] ** 2)
    hz = cfg.block.half[2] if hz is None else hz
    return tilt, xp.abs(qpos[..., 2] - hz) / hz


def _finish(cfg: SimConfig, start_pose, qpos, obs_noise, worst=None) -> PushResult:
    """World pose, observation and validity from the final block-frame qpos [B, 7] (numpy or jax).

    Every push is simulated in the block frame of its start pose (block at the origin, yaw 0;
    the table plane is uniform, so this is the same physics) and the outcome is composed onto the
    start pose: float32 MJX keeps its resolution near the origin, where rounding is smallest.
    `worst` [B, 2]: the largest tilt and lift seen during the push (default: the final ones), so a
    block that tipped or jumped and came back down is still flagged.
    """
    xp = _xp(start_pose, qpos, obs_noise)
    quat = qpos[:, 3:7] / xp.linalg.norm(qpos[:, 3:7], axis=-1, keepdims=True)
    local = xp.concatenate([qpos[:, :2], angle_wrap(yaw_from_quat(quat))[:, None]], axis=1)
    if worst is None:
        worst = xp.stack(_tilt_and_lift(cfg, qpos), axis=-1)
    valid = (
        xp.all(xp.isfinite(qpos), axis=1)
        & xp.all(xp.isfinite(worst), axis=1)
        & (worst[:, 0] < 1 - MAX_TILT_COS)
        & (worst[:, 1] < MAX_Z_ERROR)
    )
    pose = xp.where(valid[:, None], compose(start_pose, xp.where(valid[:, None], local, 0.0)), start_pose)
    pose = pose.astype(start_pose.dtype)
    return PushResult(pose, pose + obs_noise, valid)


# ----------------------------------------------------------------------------------------- MJX


@functools.lru_cache(maxsize=8)
def _mjx_model(cfg: SimConfig):
    m = sim_model.base_model(cfg)
    return _mjx().put_model(m), sim_model.block_body_id(m)


def _mjx_run(cfg: SimConfig, mx, rel_angle, offset, half=None):
    """Final block-frame qpos [7] and worst (tilt, lift) [2] of one push from the origin in the
    (already edited) model ``mx``; ``half`` [3]: the object's half extents (None: `cfg.block`'s)."""
    d = _mjx().make_data(mx)
    hz = cfg.block.half[2] if half is None else half[2]
    qpos = jnp.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], jnp.float32).at[2].set(hz)
    path = pusher_path(cfg, jnp.zeros(3, jnp.float32), rel_angle, offset, half=half)
    d = d.replace(qpos=qpos, mocap_pos=path[:1])
    d = _mjx().forward(mx, d)

    def step(carry, p):
        d, worst = carry
        d = _mjx().step(mx, d.replace(mocap_pos=p[None]))
        return (d, jnp.maximum(worst, jnp.stack(_tilt_and_lift(cfg, d.qpos, None if half is None else hz)))), None

    (d, worst), _ = jax.lax.scan(step, (d, jnp.zeros(2)), path)
    return d.qpos, worst


def _mjx_push_one(cfg: SimConfig, mx, block_id, rel_angle, com, offset, fscale):
    """`_mjx_run` of one push of `cfg.block` with COM [2]: MJX edits the COM and the one constant
    derived from it, and the pair friction; under vmap."""
    friction = jnp.asarray(sim_model.pair_friction(cfg, np.ones(2)), jnp.float32)
    friction = friction.at[:, :2].multiply(fscale[:, None])
    com3 = jnp.array([com[0], com[1], sim_model.COM_Z], jnp.float32)
    mx = mx.replace(
        body_ipos=mx.body_ipos.at[block_id].set(com3),
        dof_invweight0=mx.dof_invweight0.at[:6].set(sim_model.free_dof_invweight0(cfg, com3)),
        pair_friction=friction,
    )
    return _mjx_run(cfg, mx, rel_angle, offset)


def _mjx_object_push_one(cfg: SimConfig, mx, rel_angle, obj, fields, offset, fscale):
    """`_mjx_run` of one push of an object row [7] whose model fields (`sim.model.object_fields`,
    one object's slice) replace the base model's; under vmap."""
    friction = jnp.asarray(sim_model.pair_friction(cfg, np.ones(2)), jnp.float32)
    friction = friction.at[0, :2].set(obj[5]).at[:, :2].multiply(fscale[:, None])
    return _mjx_run(cfg, mx.replace(pair_friction=friction, **fields), rel_angle, offset, half=obj[:3])


@functools.lru_cache(maxsize=16)
def make_object_push_fn(cfg: SimConfig):
    """A jitted MJX push of per-push objects: fn(poses[B,3], angles[B], objects[B,7], fields, noise,
    offsets=None) -> PushResult, with `fields` = `sim.model.object_fields(cfg, objects)` (dict of
    [B, ...]) and `offsets` [B] the commanded offsets (None: 0; unchecked here, `push_batch` checks)."""
    mx, _ = _mjx_model(cfg)

    @jax.jit
    def push(poses, angles, objects, fields, noise: PushNoise, offsets=None) -> PushResult:
        one = functools.partial(_mjx_object_push_one, cfg, mx)
        rel = angles - poses[:, 2]
        qpos, worst = jax.vmap(one)(rel, objects, fields, _line_offset(noise, offsets), noise.friction_scale)
        return _finish(cfg, poses, qpos, noise.obs, worst)

    return push


@functools.lru_cache(maxsize=16)
def make_push_fn(cfg: SimConfig):
    """A jitted MJX push for this config: fn(poses[B,3], angles[B], coms[B,2], noise, offsets=None)
    -> PushResult; `offsets` [B] the commanded offsets (None: 0; unchecked here, `push_batch` checks)."""
    mx, block_id = _mjx_model(cfg)

    @jax.jit
    def push(poses, angles, coms, noise: PushNoise, offsets=None) -> PushResult:
        one = functools.partial(_mjx_push_one, cfg, mx, block_id)
        rel = angles - poses[:, 2]
        qpos, worst = jax.vmap(one)(rel, coms, _line_offset(noise, offsets), noise.friction_scale)
        return _finish(cfg, poses, qpos, noise.obs, worst)

    return push


@functools.lru_cache(maxsize=512)
def _mjx_shape_model(cfg: SimConfig, row: tuple[float, ...]):
    with contextlib.redirect_stdout(io.StringIO()):
        return _mjx().put_model(sim_model.shape_model(cfg, row))


@functools.lru_cache(maxsize=16)
def _make_shape_push_fn(cfg: SimConfig):
    """A jitted MJX push of shape rows whose models share one structure (`sim.shapes.signature`):
    fn(models, paths [B, T, 3], hz [B], pair_friction [B, 2P, 5], pusher quats [B, 4]) -> (qpos [B, 7],
    worst [B, 2]), vmapped over the stacked models (their mesh geometry included)."""

    paddle = cfg.pusher.width > 0

    def one(mx, path, hz, friction, quat):
        mx = mx.replace(pair_friction=friction)
        if paddle:  # the paddle squared to this push (the capsule's model stays as compiled)
            mx = mx.replace(geom_quat=mx.geom_quat.at[sim_model.PUSHER_GEOM].set(quat))
        d = _mjx().make_data(mx)
        qpos = jnp.zeros_like(d.qpos).at[3].set(1.0).at[2].set(hz)
        d = _mjx().forward(mx, d.replace(qpos=qpos, mocap_pos=path[:1]))

        def step(carry, p):
            d, worst = carry
            d = _mjx().step(mx, d.replace(mocap_pos=p[None]))
            return (d, jnp.maximum(worst, jnp.stack(_tilt_and_lift(cfg, d.qpos, hz)))), None

        (d, worst), _ = jax.lax.scan(step, (d, jnp.zeros(2, d.qpos.dtype)), path)
        return d.qpos, worst

    return jax.jit(jax.vmap(one))


def _mjx_shape_push(cfg: SimConfig, poses, angles, rows, noise: PushNoise, offsets, lengths=None) -> PushResult:
    """`push_batch` of shape rows [B, 22]: one jitted call per structure, its models stacked;
    ``lengths`` [B] checked push lengths [m] or None."""
    from sim import shapes as sh

    line = np.asarray(noise.contact_offset, np.float64)
    if offsets is not None:
        line = line + np.asarray(offsets, np.float64)
    rel = np.asarray(angles, np.float64) - np.asarray(poses, np.float64)[:, 2]
    paths = np.stack([shape_pusher_path(cfg, rel[i], float(line[i]), rows[i], None if lengths is None else lengths[i])
                      for i in range(len(rows))])
    fscale = np.asarray(noise.friction_scale, np.float64)
    hz = sh.row_hz(rows)
    b = len(rows)
    qpos, worst = np.zeros((b, 7)), np.zeros((b, 2))
    fn = _make_shape_push_fn(cfg)
    for idx in sh.by_structure(rows).values():
        n_real = len(idx)
        idx = idx + [idx[-1]] * ((1 << (n_real - 1).bit_length()) - n_real)  # a power of two: few compiles
        mxs = [_mjx_shape_model(cfg, tuple(float(v) for v in rows[i])) for i in idx]
        # Models of one structure differ only in array leaves (mesh geometry included) and in
        # static numpy copies of the meshes that only `put_model` reads: stack the leaves under the
        # first model's structure.
        treedef = jax.tree_util.tree_structure(mxs[0])
        leaves = [jax.tree_util.tree_leaves(m) for m in mxs]
        stacked = jax.tree_util.tree_unflatten(treedef, [jnp.stack(xs) for xs in zip(*leaves)])
        dt = stacked.qpos0.dtype  # float32, or float64 under jax_enable_x64
        q, w = fn(stacked, jnp.asarray(paths[idx], dt), jnp.asarray(hz[idx], dt),
                  jnp.asarray(np.stack([sim_model.shape_pair_friction(cfg, rows[i], fscale[i]) for i in idx]), dt),
                  jnp.asarray(paddle_quat(rel[idx]), dt))
        qpos[idx[:n_real]], worst[idx[:n_real]] = np.asarray(q)[:n_real], np.asarray(w)[:n_real]
    poses = jnp.asarray(poses, jnp.float32)
    return _finish(cfg, poses, jnp.asarray(qpos, jnp.float32), noise.obs, jnp.asarray(worst, jnp.float32))


def push_batch(cfg: SimConfig, poses, angles, coms, key=None, noise: PushNoise | None = None,
               *, offsets=None, lengths=None) -> PushResult:
    """Simulate B pushes in MJX, jitted and vmapped.

    Args:
      cfg: simulator config (hashable; one compile per config and batch size).
      poses: [B, 3] block poses before the push (x, y, yaw).
      angles: [B] world-frame push directions [rad].
      coms: [B, 2] COM offsets in the block frame [m], or object rows [B, 7] (`sim.objects`; concrete
        values, not traced: their model fields come from MuJoCo's compiler, cached per object).
      key: PRNG key for the noise; None simulates noise-free (unless `noise` is given).
      noise: the pushes' noise draws instead of `key`.
      offsets: [B] commanded offsets of the push lines [m] (module docstring), each within
        `offset_bound` (ValueError otherwise, checked where the values are concrete); the
        contact-offset noise adds to them. None: 0, the angle-only push.
      lengths: [B] the pusher's travel per push [m] (issue 45; shape rows only, `check_lengths`):
        its speed is length / duration. None: speed x duration, the paper's push.
    Returns:
      PushResult with pose [B, 3], observed [B, 3], valid [B].
    """
    poses = jnp.asarray(poses, jnp.float32)
    angles = jnp.asarray(angles, jnp.float32)
    _check_batch(poses, angles, coms)
    b = poses.shape[0]
    if noise is None:
        noise = zero_noise(b) if key is None else sample_noise(cfg, key, b)
    if _is_shapes(coms):
        from sim.shapes import check_shape_rows

        rows = check_shape_rows(coms)
        if offsets is not None:
            offsets = check_shape_offsets(offsets, np.asarray(angles, np.float64) - np.asarray(poses[:, 2], np.float64),
                                          rows)
        lengths = None if lengths is None else check_lengths(lengths, len(rows))
        return _mjx_shape_push(cfg, poses, angles, rows, noise, offsets, lengths)
    _refuse_box_lengths(lengths)
    is_objects = np.shape(coms)[1] == sim_objects.OBJECT_DIM
    objects = sim_objects.check_objects(coms) if is_objects else None
    if offsets is not None:
        if not any(isinstance(x, jax.core.Tracer) for x in (offsets, angles, poses)):  # under jit: unchecked
            half = objects[:, :3] if is_objects else cfg.block.half
            check_offsets(offsets, np.asarray(angles, np.float64) - np.asarray(poses[:, 2], np.float64), half)
        offsets = jnp.asarray(offsets, jnp.float32)
        if offsets.shape != (b,):
            raise ValueError(f"offsets must be [B] = [{b}], got shape {tuple(offsets.shape)}")
    if is_objects:
        fields = {k: jnp.asarray(v, jnp.float32) for k, v in sim_model.object_fields(cfg, objects).items()}
        return make_object_push_fn(cfg)(poses, angles, jnp.asarray(objects, jnp.float32), fields, noise,
                                        offsets=offsets)
    return make_push_fn(cfg)(poses, angles, jnp.asarray(coms, jnp.float32), noise, offsets=offsets)


def _is_shapes(coms) -> bool:
    from sim.shapes import SHAPE_ROW_DIM

    return np.ndim(coms) == 2 and np.shape(coms)[1] == SHAPE_ROW_DIM


def _check_batch(poses, angles, coms):
    b = poses.shape[0] if poses.ndim == 2 else -1
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(f"poses must be [B, 3], got shape {tuple(poses.shape)}")
    if angles.shape != (b,):
        raise ValueError(f"angles must be [B] = [{b}], got shape {tuple(angles.shape)}")
    shape = tuple(np.shape(coms))
    if len(shape) != 2 or shape[0] != b or (shape[1] not in (2, sim_objects.OBJECT_DIM) and not _is_shapes(coms)):
        raise ValueError(f"coms must be [B, 2] = [{b}, 2] (or object rows [{b}, {sim_objects.OBJECT_DIM}], or "
                         f"shape rows [{b}, 22]), got shape {shape}")


# ------------------------------------------------------------------------------ MuJoCo C engine


class CEngine:
    """MuJoCo C on native threads through `mujoco.rollout`, the fast path on a CPU-only machine.

    One compiled model per push (COM and friction set in the MJCF), the pusher path passed as
    mocap control. Same inputs and noise as `push_batch`, numpy in and out.
    """

    def __init__(self, cfg: SimConfig, nthread: int | None = None, chunk: int = 256):
        import os

        from mujoco import rollout

        self.cfg = cfg
        self.nthread = nthread or os.cpu_count() or 1
        self.chunk = chunk
        # nthread=0 runs on the calling thread
        self._rollout = rollout.Rollout(nthread=self.nthread if self.nthread > 1 else 0)
        base = sim_model.base_model(cfg)
        self._datas = [mujoco.MjData(base) for _ in range(self.nthread)]
        self._spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._nstate = mujoco.mj_stateSize(base, self._spec)
        self._by_com: dict[tuple[float, ...], mujoco.MjModel] = {}
        self._shape_datas: dict[tuple[int, ...], list[mujoco.MjData]] = {}  # per shape structure

    def _model(self, com, friction_scale) -> mujoco.MjModel:
        """A model with this COM [2], object row [7] or shape row [22] (compiled once per COM or
        object, set in the MJCF) and this push's friction.

        Pair friction is read as is at every collision (no derived constants), so it is set on a
        copy of the COM's compiled model instead of compiling again.
        """
        key = tuple(float(c) for c in com)
        shaped = _is_shapes([key])
        cfg = self.cfg if len(key) == 2 or shaped else sim_objects.object_config(self.cfg, key)
        base = self._by_com.pop(key, None)
        if base is None:
            base = (sim_model.shape_model(cfg, key) if shaped
                    else sim_model.model_for(cfg, key[:2] if len(key) == 2 else key[3:5]))
            if len(self._by_com) >= _MODEL_CACHE:
                self._by_com.pop(next(iter(self._by_com)))
        self._by_com[key] = base  # most recent last
        m = copy.copy(base)
        m.pair_friction[:] = (sim_model.shape_pair_friction(cfg, key, friction_scale) if shaped
                              else sim_model.pair_friction(cfg, friction_scale))
        return m

    def close(self):
        if self._rollout is not None:
            self._rollout.close()
            self._rollout = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _initial_state(self, m: mujoco.MjModel, d: mujoco.MjData, pose, path0, hz) -> np.ndarray:
        mujoco.mj_resetData(m, d)
        d.qpos[:3] = (pose[0], pose[1], hz)
        d.qpos[3:7] = (np.cos(pose[2] / 2), 0.0, 0.0, np.sin(pose[2] / 2))
        d.mocap_pos[0] = path0
        state = np.empty(mujoco.mj_stateSize(m, self._spec))  # a shape's model has its own size
        mujoco.mj_getState(m, d, state, self._spec)
        return state

    def push(self, poses, angles, coms, noise: PushNoise, *, offsets=None, lengths=None) -> PushResult:
        """Simulate B pushes; inputs as `push_batch` (numpy; COMs [B, 2] or object rows [B, 7]),
        noise from `sample_noise`, `offsets` [B] the commanded offsets (None: 0; ValueError
        beyond `offset_bound`), `lengths` [B] the pusher's travel [m] (shape rows only)."""
        poses = np.asarray(poses, np.float64)
        angles = np.asarray(angles, np.float64)
        coms = np.asarray(coms, np.float64)
        _check_batch(poses, angles, coms)
        if _is_shapes(coms):
            return self._push_shapes(poses, angles, coms, noise, offsets, lengths)
        _refuse_box_lengths(lengths)
        if coms.shape[1] == sim_objects.OBJECT_DIM:
            half = sim_objects.check_objects(coms)[:, :3]
        else:
            half = np.broadcast_to(np.asarray(self.cfg.block.half), (coms.shape[0], 3))
        line = np.asarray(noise.contact_offset, np.float64)
        if offsets is not None:
            line = check_offsets(offsets, angles - poses[:, 2], half) + line
        fscale = np.asarray(noise.friction_scale, np.float64)
        b = poses.shape[0]
        final_qpos = np.empty((b, 7))
        worst = np.empty((b, 2))
        for lo in range(0, b, self.chunk):
            hi = min(b, lo + self.chunk)
            models, states, controls = [], [], []
            for i in range(lo, hi):
                m = self._model(coms[i], fscale[i])
                path = pusher_path(self.cfg, _ORIGIN, angles[i] - poses[i, 2], line[i], half=half[i])
                states.append(self._initial_state(m, self._datas[0], _ORIGIN, path[0], half[i, 2]))
                controls.append(path)
                models.append(m)
            initial = np.stack(states)
            control = np.stack(controls)
            state = np.empty((hi - lo, control.shape[1], self._nstate))
            self._rollout.rollout(
                models, self._datas, initial, control, control_spec=mujoco.mjtState.mjSTATE_MOCAP_POS,
                nstep=control.shape[1], state=state,
            )
            # full-physics state = [time, qpos(7), qvel(6), ...]
            final_qpos[lo:hi] = state[:, -1, 1:8]
            tilt, lift = _tilt_and_lift(self.cfg, state[:, :, 1:8], half[lo:hi, 2, None])
            worst[lo:hi, 0], worst[lo:hi, 1] = tilt.max(axis=1), lift.max(axis=1)
        return _finish(self.cfg, poses, final_qpos, np.asarray(noise.obs, np.float64), worst)


    def _push_shapes(self, poses, angles, rows, noise: PushNoise, offsets, lengths=None) -> PushResult:
        """`push` of shape rows [B, 22] (`sim.shapes`): one rollout per structure and chunk."""
        from sim import shapes as sh

        rows = sh.check_shape_rows(rows)
        lengths = None if lengths is None else check_lengths(lengths, len(rows))
        line = np.asarray(noise.contact_offset, np.float64)
        if offsets is not None:
            line = check_shape_offsets(offsets, angles - poses[:, 2], rows) + line
        fscale = np.asarray(noise.friction_scale, np.float64)
        b = len(rows)
        final_qpos, worst = np.empty((b, 7)), np.empty((b, 2))
        hz = sh.row_hz(rows)
        for sig, idx in sh.by_structure(rows).items():
            for lo in range(0, len(idx), self.chunk):
                part = idx[lo:lo + self.chunk]
                models = [self._model(rows[i], fscale[i]) for i in part]
                if self.cfg.pusher.width > 0:  # each copy's paddle squared to its push
                    for m, q in zip(models, paddle_quat(angles[part] - poses[part, 2])):
                        m.geom_quat[sim_model.PUSHER_GEOM] = q
                if sig not in self._shape_datas:
                    self._shape_datas[sig] = [mujoco.MjData(models[0]) for _ in range(self.nthread)]
                datas = self._shape_datas[sig]
                controls = [shape_pusher_path(self.cfg, angles[i] - poses[i, 2], line[i], rows[i],
                                              None if lengths is None else lengths[i]) for i in part]
                initial = np.stack([self._initial_state(m, datas[0], _ORIGIN, path[0], hz[i])
                                    for m, i, path in zip(models, part, controls)])
                control = np.stack(controls)
                state = np.empty((len(part), control.shape[1], initial.shape[1]))
                self._rollout.rollout(models, datas, initial, control,
                                      control_spec=mujoco.mjtState.mjSTATE_MOCAP_POS, nstep=control.shape[1],
                                      state=state)
                final_qpos[part] = state[:, -1, 1:8]
                tilt, lift = _tilt_and_lift(self.cfg, state[:, :, 1:8], hz[part, None])
                worst[part, 0], worst[part, 1] = tilt.max(axis=1), lift.max(axis=1)
        return _finish(self.cfg, poses, final_qpos, np.asarray(noise.obs, np.float64), worst)

def block_frame_outcome(start, end):
    """Block-frame displacement (dx, dy, dyaw) [..., 3] from world poses start, end [..., 3]."""
    xp = _xp(start, end)
    c, s = xp.cos(start[..., 2]), xp.sin(start[..., 2])
    dx, dy = end[..., 0] - start[..., 0], end[..., 1] - start[..., 1]
    return xp.stack([c * dx + s * dy, -s * dx + c * dy, angle_wrap(end[..., 2] - start[..., 2])], axis=-1)


def compose(pose, outcome):
    """World pose [..., 3] after a block-frame outcome [..., 3] from `pose` (inverse of block_frame_outcome)."""
    xp = _xp(pose, outcome)
    c, s = xp.cos(pose[..., 2]), xp.sin(pose[..., 2])
    return xp.stack(
        [
            pose[..., 0] + c * outcome[..., 0] - s * outcome[..., 1],
            pose[..., 1] + s * outcome[..., 0] + c * outcome[..., 1],
            pose[..., 2] + outcome[..., 2],
        ],
        axis=-1,
    )
