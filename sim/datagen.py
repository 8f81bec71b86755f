"""Batched push data: N blocks with hidden COMs, K pushes each from rest, in the block frame.

    python -m sim.datagen --objects 1000 --pushes 24 --out data/pushes.npz

Each object gets a COM sampled uniformly in the block's footprint (with `--preset box_family`,
also its extents, block-table friction and mass: `sim.objects.sample_objects`); each push starts with the
block at rest at the origin (yaw 0), at an angle uniform in [0, 2pi), so the world frame is the
block frame. With `--offset-fraction f` > 0, each push also gets a commanded offset of its line
(the action (angle, offset), `sim.push`) uniform in [-f, f] times the reach of the face it meets
(`sim.push.offset_bound`); by default every push runs through the centre, as before offsets
existed, and the file is the same. Outcomes are what the robot observes (with the config's
observation noise). Invalid pushes (physics failure) are zeroed, masked out by `valid`, and counted.

Reproducible: the COMs, angles, offsets and every push's noise are drawn from the seed by index
(`jax.random.fold_in`), so a seed gives the same file bit for bit for a given backend, whatever
the chunk size. Memory stays flat: pushes run in chunks of `--chunk`.
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from sim import objects as sim_objects
from sim import push as sim_push
from sim import shapes as sim_shapes
from sim.cache import enable_compilation_cache
from sim.config import ConfigError, SimConfig, preset
from sim.dataset import DatasetError, PushDataset, save_dataset

BACKENDS = ("auto", "mjx", "mujoco")


def resolve_backend(backend: str) -> str:
    """'auto': MJX where JAX has an accelerator, else MuJoCo C on all cores (faster on a CPU)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose from {BACKENDS}")
    if backend == "auto":
        return "mjx" if jax.default_backend() != "cpu" else "mujoco"
    return backend


def sample_problem(cfg: SimConfig, n_objects: int, n_pushes: int, seed: int):
    """COMs [N, 2] uniform in the footprint and push angles [N, K] uniform in [0, 2pi)."""
    key = jax.random.PRNGKey(seed)
    k_com, k_ang = jax.random.split(jax.random.fold_in(key, 0))
    hx, hy = cfg.com_range
    coms = jax.random.uniform(k_com, (n_objects, 2), minval=-1.0, maxval=1.0) * jnp.array([hx, hy])
    angles = jax.random.uniform(k_ang, (n_objects, n_pushes), maxval=2 * np.pi)
    return np.asarray(coms, np.float32), np.asarray(angles, np.float32)


def sample_offsets(objects: np.ndarray, angles: np.ndarray, seed: int, fraction: float) -> np.ndarray:
    """Commanded offsets [N, K] float32, uniform in [-fraction, fraction] * `offset_bound` of each
    push (objects [N, 7] rows, angles [N, K] block-frame push directions), from the seed's own
    stream (the COMs, angles and noise are drawn as without offsets). For shape rows [N, 22]:
    uniform in fraction * `sim.shapes.offset_range` (lo, hi) of the push, which need not be
    symmetric about the reference point."""
    if not (0.0 <= fraction <= 1.0):
        raise ValueError(f"offset fraction must be in [0, 1] (of the face's reach), got {fraction}")
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 2)
    u = np.asarray(jax.random.uniform(key, np.shape(angles), minval=-1.0, maxval=1.0), np.float64)
    if sim_shapes.is_shape_rows(objects):
        out = np.empty(np.shape(angles))
        for i, row in enumerate(np.asarray(objects, np.float64)):
            lo, hi = sim_shapes.offset_range(sim_shapes.row_vertices(row), np.asarray(angles[i], np.float64))
            out[i] = fraction * (0.5 * (lo + hi) + 0.5 * u[i] * (hi - lo))
        return out.astype(np.float32)
    bound = sim_push.offset_bound(np.asarray(objects, np.float64)[:, None, :3], np.asarray(angles, np.float64))
    return (fraction * u * bound).astype(np.float32)


def sample_lengths(shape, seed: int, length_range) -> np.ndarray:
    """Push lengths [N, K] float32 [m] uniform in ``length_range`` (lo, hi), from the seed's own
    stream (issue 45; the COMs, angles, offsets and noise are drawn as without lengths)."""
    lo, hi = (float(v) for v in length_range)
    if not (0.0 < lo <= hi <= sim_push.MAX_PUSH_LENGTH):
        raise ValueError(f"length range must satisfy 0 < lo <= hi <= {sim_push.MAX_PUSH_LENGTH} m, got ({lo}, {hi})")
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 3)
    u = np.asarray(jax.random.uniform(key, tuple(shape)), np.float64)
    return (lo + u * (hi - lo)).astype(np.float32)


@functools.partial(jax.jit, static_argnums=0)
def _noise_by_index(cfg: SimConfig, seed, index):
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 1)
    keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(index)
    one = jax.vmap(lambda k: jax.tree.map(lambda x: x[0], sim_push.sample_noise(cfg, k, 1)))(keys)
    return sim_push.PushNoise(*one)


def noise_for(cfg: SimConfig, seed: int, index: np.ndarray, pad_to: int | None = None) -> sim_push.PushNoise:
    """Noise [B] of the pushes with these global indices, independent of how pushes are chunked.

    `pad_to` evaluates a padded index (one compiled shape for every chunk) and cuts it back.
    """
    n = len(index)
    padded = np.concatenate([index, np.full(max(0, (pad_to or n) - n), index[-1])]).astype(np.uint32)
    noise = _noise_by_index(cfg, seed, jnp.asarray(padded))
    return sim_push.PushNoise(*(np.asarray(x)[:n] for x in noise))


def generate(
    cfg: SimConfig,
    n_objects: int,
    n_pushes: int,
    seed: int = 0,
    backend: str = "auto",
    chunk: int = 256,
    progress: bool = True,
    offset_fraction: float = 0.0,
    per_shape: int = 1,
    length_range: tuple[float, float] | None = None,
) -> PushDataset:
    """Simulate `n_objects` x `n_pushes` pushes and return them as a PushDataset.

    `offset_fraction` f in [0, 1]: commanded offsets uniform in [-f, f] * `sim.push.offset_bound`
    (`sample_offsets`); 0 (the default) pushes through the centre and gives the dataset of the
    generator before offsets existed, bit for bit. `per_shape` k > 1 (the shape family only): each
    outline is drawn for k objects with their own COM, friction and mass
    (`sim.shapes.sample_shapes`). `length_range` (lo, hi) [m] (the shape family only, issue 45):
    each push's pusher travel uniform in it (`sample_lengths`); None: speed x duration.
    """
    if n_objects < 1 or n_pushes < 1:
        raise ValueError(f"need at least one object and one push, got {n_objects} x {n_pushes}")
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    offset_fraction = float(offset_fraction)
    if not (0.0 <= offset_fraction <= 1.0):
        raise ValueError(f"offset_fraction must be in [0, 1] (of the face's reach), got {offset_fraction}")
    engine = resolve_backend(backend)
    coms, angles = sample_problem(cfg, n_objects, n_pushes, seed)
    shapes = cfg.shapes is not None
    layout = sim_objects.row_layout(cfg)
    if per_shape != 1 and not shapes:
        raise ValueError(f"per_shape applies to the shape family only, got {per_shape} for a box config")
    if shapes:
        objects = sim_shapes.sample_shapes(cfg, n_objects, seed, per_shape=per_shape)
        coms = objects[:, layout.com].astype(np.float32)
    elif cfg.family is not None:  # a family samples whole objects (the single-block COM draw is kept as it was)
        objects = sim_objects.sample_objects(cfg, n_objects, seed)
        coms = objects[:, layout.com].astype(np.float32)
    else:
        objects = sim_objects.object_rows(cfg, coms)
    if length_range is not None and not shapes:
        raise ValueError("a length range applies to the shape family only (sim.push: pushes of chosen length)")
    lengths = None if length_range is None else sample_lengths(angles.shape, seed, length_range)
    flat_lengths = None if lengths is None else lengths.reshape(-1)
    total = n_objects * n_pushes
    flat_angles = angles.reshape(-1)
    flat_coms = np.repeat(coms if cfg.family is None and not shapes else objects, n_pushes, axis=0)
    offsets = sample_offsets(objects, angles, seed, offset_fraction) if offset_fraction > 0 else None
    flat_offsets = None if offsets is None else offsets.reshape(-1)
    outcomes = np.zeros((total, 3), np.float32)
    valid = np.zeros((total,), bool)

    c_engine = sim_push.CEngine(cfg, chunk=chunk) if engine == "mujoco" else None
    bar = _progress(total, progress, f"datagen [{engine}]")
    t0 = time.perf_counter()
    try:
        for lo in range(0, total, chunk):
            hi = min(total, lo + chunk)
            idx = np.arange(lo, hi)
            noise = noise_for(cfg, seed, idx, pad_to=chunk)
            poses = np.zeros((hi - lo, 3), np.float32)
            if engine == "mjx":
                pad = chunk - (hi - lo)  # keep one compiled shape
                padded = lambda a: np.concatenate([a, np.repeat(a[-1:], pad, 0)]) if pad else a
                noise_p = sim_push.PushNoise(*(jnp.asarray(padded(np.asarray(x))) for x in noise))
                off = None if flat_offsets is None else padded(flat_offsets[lo:hi])
                ln = None if flat_lengths is None else padded(flat_lengths[lo:hi])
                res = sim_push.push_batch(cfg, padded(poses), padded(flat_angles[lo:hi]), padded(flat_coms[lo:hi]),
                                          noise=noise_p, offsets=off, lengths=ln)
                obs, ok = np.asarray(res.observed)[: hi - lo], np.asarray(res.valid)[: hi - lo]
            else:
                off = None if flat_offsets is None else flat_offsets[lo:hi]
                ln = None if flat_lengths is None else flat_lengths[lo:hi]
                res = c_engine.push(poses, flat_angles[lo:hi], flat_coms[lo:hi], noise, offsets=off, lengths=ln)
                obs, ok = res.observed, res.valid
            out = sim_push.block_frame_outcome(poses.astype(np.float64), obs.astype(np.float64))
            outcomes[lo:hi] = np.where(ok[:, None], out, 0.0)
            valid[lo:hi] = ok
            bar.update(hi - lo)
    finally:
        bar.close()
        if c_engine is not None:
            c_engine.close()
    elapsed = time.perf_counter() - t0
    config = {
        "sim": cfg.to_dict(),
        "generation": {"n_objects": n_objects, "n_pushes": n_pushes, "seed": seed, "backend": engine},
    }
    if offsets is not None:  # recorded only when on: angle-only configs stay as they were
        config["generation"]["offset_fraction"] = offset_fraction
    if per_shape != 1:
        config["generation"]["per_shape"] = per_shape
    if lengths is not None:
        config["generation"]["length_range"] = [float(v) for v in length_range]
    ok = valid.reshape(n_objects, n_pushes)
    angles_out = np.where(ok, angles, 0.0).astype(np.float32)
    ds = PushDataset(
        angles=angles_out,
        outcomes=outcomes.reshape(n_objects, n_pushes, 3),
        valid=valid.reshape(n_objects, n_pushes),
        coms=coms,
        properties=objects[:, layout.properties].astype(np.float32),
        dynamics=objects[:, layout.dynamics].astype(np.float32),
        offsets=None if offsets is None else np.where(ok, offsets, 0.0).astype(np.float32),
        lengths=None if lengths is None else np.where(ok, lengths, 0.0).astype(np.float32),
        config=config,
    )
    generate.last_rate = total / max(elapsed, 1e-9)  # pushes/s of the last call (for sim.bench)
    return ds


def _progress(total, enabled, desc):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="push", disable=not enabled, dynamic_ncols=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.datagen", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", type=int, required=True, help="number of blocks N (one COM each)")
    p.add_argument("--pushes", type=int, required=True, help="pushes per block K")
    p.add_argument("--out", required=True, help="output .npz file (refuses to overwrite without --force)")
    p.add_argument("--seed", type=int, default=0, help="seed for COMs, angles and noise (default 0)")
    p.add_argument("--backend", choices=BACKENDS, default="auto",
                   help="mjx, mujoco (C on all cores), or auto: MJX on an accelerator, else MuJoCo C")
    p.add_argument("--preset", default="default",
                   help="simulator preset: default, paper_block, box_family (6-14 cm boxes with hidden COM, "
                        "friction and mass), box_family_heldout (extents outside that range), shape_family "
                        "(extruded convex polygons of 3-8 vertices and L brackets, 8-15 cm across, hidden COM "
                        "8 mm or more inside the outline, friction and mass), shape_family_heldout (T brackets, "
                        "and 15-18 cm), shape_family_stress (the first family: 5-15 cm, a COM anywhere in the "
                        "material) or shape_family_stress_heldout")
    p.add_argument("--noise-free", action="store_true", help="turn all simulator noise off")
    p.add_argument("--offset-fraction", type=float, default=0.0, metavar="F",
                   help="commanded push offsets uniform in [-F, F] of the contacted face's reach "
                        "(sim.push.offset_bound), e.g. 0.8; default 0: every push through the centre")
    p.add_argument("--per-shape", type=int, default=1, metavar="K",
                   help="shape family only: each outline is drawn for K objects with their own COM, friction and "
                        "mass (default 1; the shapes training preset uses 4)")
    p.add_argument("--length-range", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="shape family only: each push's pusher travel uniform in [LO, HI] m (issue 45, the action "
                        "(angle, offset, length)), e.g. 0.01 0.15; default: speed x duration (0.15 m) for every push")
    p.add_argument("--chunk", type=int, default=256, help="pushes per batch (memory stays flat)")
    p.add_argument("--force", action="store_true", help="overwrite an existing output file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    try:
        if args.objects < 1 or args.pushes < 1 or args.chunk < 1:
            raise ValueError("--objects, --pushes and --chunk must be >= 1")
        if not args.out.endswith(".npz"):
            raise ValueError(f"--out must end in .npz: {args.out}")
        if os.path.exists(args.out) and not args.force:
            raise ValueError(f"{args.out} exists (pass --force to overwrite)")
        cfg = preset(args.preset)
        if args.noise_free:
            cfg = cfg.replace(noise=dict(contact_offset_std=0.0, friction_rel_std=0.0, obs_xy_std=0.0, obs_yaw_std=0.0))
        enable_compilation_cache()
        ds = generate(cfg, args.objects, args.pushes, args.seed, args.backend, args.chunk, not args.quiet,
                      offset_fraction=args.offset_fraction, per_shape=args.per_shape,
                      length_range=None if args.length_range is None else tuple(args.length_range))
        save_dataset(args.out, ds, overwrite=args.force)
    except (ValueError, ConfigError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    n = ds.n_objects * ds.n_pushes
    print(f"wrote {args.out}: {ds.n_objects} objects x {ds.n_pushes} pushes, "
          f"{ds.n_invalid} invalid ({100 * ds.n_invalid / n:.2f}%) dropped, "
          f"{generate.last_rate:.0f} pushes/s [{ds.config['generation']['backend']}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())
