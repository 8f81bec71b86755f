"""Simulator speed, measured side by side in one run: `python -m sim.bench [--json]`.

Pushes per second at the default settings (1.5 s pushes) of
  - MJX, jitted and vmapped, at each batch size of `--batches` (compile time excluded, reported),
  - MuJoCo C on one thread (`mujoco.rollout`, nthread 0),
  - `mujoco.rollout` on all cores,
  - `sim.datagen.generate` with its default backend (what `python -m sim.datagen` reaches here).
The last line with --json is a JSON object with at least `mjx_pushes_per_s` (best MJX batch),
`c_pushes_per_s` (one thread) and `datagen_pushes_per_s`. Timings on a shared machine are noisy:
compare the ratios within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from sim import datagen
from sim import push as sim_push
from sim.cache import enable_compilation_cache
from sim.config import SimConfig


def _pushes(cfg: SimConfig, n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    hx, hy = cfg.com_range
    poses = np.zeros((n, 3), np.float32)
    angles = rng.uniform(0, 2 * np.pi, n).astype(np.float32)
    coms = (rng.uniform(-1, 1, (n, 2)) * np.array([hx, hy])).astype(np.float32)
    return poses, angles, coms


def bench_mjx(cfg: SimConfig, batch: int, min_pushes: int, min_seconds: float = 2.0):
    """(pushes/s, compile seconds) of the jitted, vmapped MJX push at this batch size."""
    fn = sim_push.make_push_fn(cfg)
    poses, angles, coms = (jnp.asarray(x) for x in _pushes(cfg, batch))
    noise = sim_push.sample_noise(cfg, jax.random.PRNGKey(0), batch)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(poses, angles, coms, noise))
    compile_s = time.perf_counter() - t0
    n, t0 = 0, time.perf_counter()
    while n < min_pushes or time.perf_counter() - t0 < min_seconds:
        jax.block_until_ready(fn(poses, angles, coms, noise))
        n += batch
    return n / (time.perf_counter() - t0), compile_s


def bench_c(cfg: SimConfig, nthread: int, n: int):
    poses, angles, coms = _pushes(cfg, n)
    noise = sim_push.sample_noise(cfg, jax.random.PRNGKey(0), n)
    noise = sim_push.PushNoise(*(np.asarray(x) for x in noise))
    with sim_push.CEngine(cfg, nthread=nthread) as eng:
        eng.push(poses[:2], angles[:2], coms[:2], sim_push.PushNoise(*(x[:2] for x in noise)))  # warm up
        t0 = time.perf_counter()
        eng.push(poses, angles, coms, noise)
        return n / (time.perf_counter() - t0)


def bench_datagen(cfg: SimConfig, n_objects: int, n_pushes: int):
    t0 = time.perf_counter()
    ds = datagen.generate(cfg, n_objects, n_pushes, seed=0, backend="auto", progress=False)
    return n_objects * n_pushes / (time.perf_counter() - t0), ds.config["generation"]["backend"]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", default="1,32,256", help="MJX batch sizes, comma-separated (default 1,32,256)")
    p.add_argument("--c-pushes", type=int, default=96, help="pushes for each MuJoCo C figure")
    p.add_argument("--datagen", default="16x16", help="objects x pushes for the datagen figure (default 16x16)")
    p.add_argument("--skip-mjx", action="store_true", help="only the MuJoCo C and datagen figures")
    p.add_argument("--json", action="store_true", help="print a JSON object as the last line")
    args = p.parse_args(argv)
    try:
        batches = [int(b) for b in args.batches.split(",") if b]
        n_obj, n_push = (int(x) for x in args.datagen.lower().split("x"))
        if not batches or min(batches) < 1 or args.c_pushes < 2 or n_obj < 1 or n_push < 1:
            raise ValueError
    except ValueError:
        print("error: --batches must be positive integers like 1,32,256, --datagen like 16x16, --c-pushes >= 2",
              file=sys.stderr)
        return 2
    enable_compilation_cache()
    cfg = SimConfig()
    ph = cfg.physics
    cores = os.cpu_count() or 1
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), {cores} cores; "
          f"dt {ph.timestep * 1e3:g} ms, {cfg.n_steps} steps/push, {ph.cone} cone, {ph.solver} "
          f"{ph.iterations}/{ph.ls_iterations} iterations")
    out = {"device": jax.default_backend(), "cores": cores, "steps_per_push": cfg.n_steps, "mjx_by_batch": {}}
    c1 = bench_c(cfg, 1, args.c_pushes)
    print(f"MuJoCo C, 1 thread:          {c1:8.1f} pushes/s")
    call = bench_c(cfg, cores, 2 * args.c_pushes)
    print(f"mujoco.rollout, {cores} threads:   {call:8.1f} pushes/s  ({call / c1:.2f}x one thread)")
    out.update(c_pushes_per_s=c1, rollout_pushes_per_s=call)
    if not args.skip_mjx:
        for b in batches:
            rate, comp = bench_mjx(cfg, b, min_pushes=max(b, 8))
            out["mjx_by_batch"][str(b)] = {"pushes_per_s": rate, "compile_s": comp}
            print(f"MJX batch {b:5d}:             {rate:8.1f} pushes/s  ({rate / c1:.2f}x C one thread; "
                  f"compile {comp:.0f} s)")
        best = max(out["mjx_by_batch"].items(), key=lambda kv: kv[1]["pushes_per_s"])
        out.update(mjx_pushes_per_s=best[1]["pushes_per_s"], mjx_best_batch=int(best[0]),
                   mjx_vs_c=best[1]["pushes_per_s"] / c1)
    rate, backend = bench_datagen(cfg, n_obj, n_push)
    print(f"sim.datagen ({backend}):        {rate:8.1f} pushes/s  ({rate / c1:.2f}x C one thread)")
    out.update(datagen_pushes_per_s=rate, datagen_backend=backend, datagen_vs_c=rate / c1,
               config=cfg.to_dict())
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
