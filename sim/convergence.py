"""Convergence study of the physics settings: `python -m sim.convergence`.

For each candidate setting, the same seeded random pushes (noise off, COM uniform in the
footprint) are simulated at that setting and at its reference: a 4x finer time step and 10x the
solver and line-search iterations. Prints the mean and max outcome error (xy in mm, yaw in
degrees) against the reference, the mean push displacement, and whether the setting meets the
project's bar: mean xy error at most 5% of the mean displacement and mean yaw error at most 2
degrees. The default settings (`PhysicsConfig()`) are the first row. Runs on MuJoCo C (fast on a
CPU); `--engine mjx` runs the same study in MJX.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

from sim import push as sim_push
from sim.config import PhysicsConfig, SimConfig, preset

XY_BAR = 0.05  # mean xy error / mean displacement
YAW_BAR_DEG = 2.0

CANDIDATES = [
    PhysicsConfig(),  # the default
    PhysicsConfig(iterations=4, ls_iterations=4),
    PhysicsConfig(iterations=10, ls_iterations=10),
    PhysicsConfig(timestep=0.001),
    PhysicsConfig(timestep=0.004),
    PhysicsConfig(cone="pyramidal"),
]


def reference_of(ph: PhysicsConfig) -> PhysicsConfig:
    return dataclasses.replace(ph, timestep=ph.timestep / 4, iterations=10 * ph.iterations,
                               ls_iterations=10 * ph.ls_iterations)


def sample_pushes(cfg: SimConfig, n: int, seed: int, obj=None):
    """Poses [n, 3] at the origin, angles [n] and COMs [n, 2] uniform in the footprint; with an
    object row `obj` [7], rows [n, 7] of that object with the COM uniform in its footprint."""
    rng = np.random.default_rng(seed)
    hx, hy = cfg.com_range if obj is None else (obj[0], obj[1])
    poses = np.zeros((n, 3))
    angles = rng.uniform(0, 2 * np.pi, n)
    coms = rng.uniform(-1, 1, (n, 2)) * np.array([hx, hy])
    if obj is not None:
        rows = np.tile(np.asarray(obj, np.float64), (n, 1))
        rows[:, 3:5] = coms
        return poses, angles, rows
    return poses, angles, coms


def simulate(cfg: SimConfig, engine: str, poses, angles, coms):
    noise = sim_push.zero_noise(len(angles))
    if engine == "mujoco":
        with sim_push.CEngine(cfg) as eng:
            return eng.push(poses, angles, coms, noise)
    res = sim_push.push_batch(cfg, poses, angles, coms)
    return sim_push.PushResult(*(np.asarray(x, np.float64) for x in res))


def study(base: SimConfig, candidates, n_pushes: int = 32, seed: int = 0, engine: str = "mujoco", obj=None):
    """Rows of {settings, mean/max xy error [mm], mean/max yaw error [deg], displacement, ok}; of
    one object row `obj` [7] (`sim.objects`) when given."""
    poses, angles, coms = sample_pushes(base, n_pushes, seed, obj)
    rows = []
    for ph in candidates:
        cfg = dataclasses.replace(base, physics=ph)
        ref_cfg = dataclasses.replace(base, physics=reference_of(ph))
        t0 = time.perf_counter()
        a = simulate(cfg, engine, poses, angles, coms)
        elapsed = time.perf_counter() - t0
        b = simulate(ref_cfg, engine, poses, angles, coms)
        ok = a.valid & b.valid
        xy = np.linalg.norm(a.pose[ok, :2] - b.pose[ok, :2], axis=1) * 1e3
        yaw = np.degrees(np.abs(a.pose[ok, 2] - b.pose[ok, 2]))
        disp = np.linalg.norm(b.pose[ok, :2] - poses[ok, :2], axis=1).mean() * 1e3
        rows.append({
            "timestep_ms": ph.timestep * 1e3, "iterations": ph.iterations, "ls_iterations": ph.ls_iterations,
            "cone": ph.cone, "solver": ph.solver,
            "xy_mean_mm": float(xy.mean()), "xy_max_mm": float(xy.max()),
            "yaw_mean_deg": float(yaw.mean()), "yaw_max_deg": float(yaw.max()),
            "displacement_mm": float(disp), "xy_rel": float(xy.mean() / disp),
            "valid": int(ok.sum()), "pushes_per_s": float(n_pushes / elapsed),
            "ok": bool(xy.mean() <= XY_BAR * disp and yaw.mean() <= YAW_BAR_DEG),
        })
    return rows


def format_table(rows) -> str:
    obj = any("object" in r for r in rows)
    head = ("| dt ms | iter | ls | cone | xy mean / max mm | yaw mean / max deg | xy / displacement | "
            "pushes/s | meets bar |\n|---|---|---|---|---|---|---|---|---|")
    lines = [("| object " if obj else "") + head.replace("\n", "\n" + ("|---" if obj else ""))]
    for r in rows:
        lines.append(
            (f"| {r.get('object', '')} " if obj else "") + f"| {r['timestep_ms']:g} | {r['iterations']} | {r['ls_iterations']} | {r['cone']} | "
            f"{r['xy_mean_mm']:.2f} / {r['xy_max_mm']:.1f} | {r['yaw_mean_deg']:.2f} / {r['yaw_max_deg']:.1f} | "
            f"{100 * r['xy_rel']:.1f}% of {r['displacement_mm']:.0f} mm | {r['pushes_per_s']:.0f} | "
            f"{'yes' if r['ok'] else 'no'} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.convergence", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pushes", type=int, default=32, help="random pushes per setting (default 32)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--engine", choices=["mujoco", "mjx"], default="mujoco")
    p.add_argument("--preset", default="default",
                   help="simulator preset: default, paper_block, or box_family (the study then runs the default "
                        "settings, or with --all-settings every candidate, on each of the family's extreme objects)")
    p.add_argument("--all-settings", action="store_true", help="with a family preset: every candidate setting")
    p.add_argument("--default-only", action="store_true", help="only the default settings")
    p.add_argument("--json", action="store_true", help="print the rows as a JSON last line")
    args = p.parse_args(argv)
    if args.pushes < 1:
        print("error: --pushes must be >= 1", file=sys.stderr)
        return 2
    try:
        base = preset(args.preset)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.engine == "mjx":
        from sim.cache import enable_compilation_cache

        enable_compilation_cache()
    cands = [base.physics] if args.default_only else [base.physics] + CANDIDATES[1:]
    if base.family is not None:
        from sim.objects import family_extremes

        if not args.all_settings:
            cands = [base.physics]
        rows, default = [], []  # default: each object's row at the default settings (cands[0])
        for name, obj in family_extremes(base).items():
            per = [{"object": name, **r} for r in study(base, cands, args.pushes, args.seed, args.engine, obj)]
            rows += per
            default.append(per[0])
        print(f"{args.pushes} random pushes per extreme object, {args.engine}, preset {args.preset}; "
              f"reference: dt/4, 10x iterations")
        print(format_table(rows))
        bad = [r["object"] for r in default if not r["ok"]]
        print(f"default settings: {len(default) - len(bad)} of {len(default)} extreme objects meet the bar"
              + (f"; FAIL: {', '.join(bad)}" if bad else ""))
        if args.json:
            print(json.dumps({"rows": rows}))
        return 0 if not bad else 1
    rows = study(base, cands, args.pushes, args.seed, args.engine)
    print(f"{args.pushes} random pushes, {args.engine}, preset {args.preset}; reference: dt/4, 10x iterations")
    print(format_table(rows))
    d = rows[0]
    print(f"default: mean xy error {d['xy_mean_mm']:.2f} mm = {100 * d['xy_rel']:.1f}% of the mean displacement "
          f"{d['displacement_mm']:.0f} mm (bar 5%), mean yaw error {d['yaw_mean_deg']:.2f} deg (bar 2): "
          f"{'meets' if d['ok'] else 'FAILS'} the bar")
    if args.json:
        print(json.dumps({"rows": rows}))
    return 0 if d["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
