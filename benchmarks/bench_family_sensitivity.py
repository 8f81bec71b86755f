"""How much each of an object family's values moves a push's outcome.

    python benchmarks/bench_family_sensitivity.py [--preset box_family] [--objects 64] [--json]

For N random objects of the family and one random push each (MuJoCo C, noise off), the push is
simulated again with one value changed and the rest kept: friction from the family's lowest to
its highest, mass likewise, the COM redrawn in the footprint, and the extents redrawn (the COM
kept at the same fraction of the footprint). Prints the mean and 90th percentile change of the
block-frame outcome (position [mm], yaw [deg]) per value, beside the outcome's own spread over
the objects and the world noise's effect (the same push with the config's noise). A value whose
change is below the noise cannot be learned from pushes, by any model.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from sim import objects as sim_objects
from sim import push as sim_push
from sim.config import ConfigError, preset

QUIET = dict(contact_offset_std=0.0, friction_rel_std=0.0, obs_xy_std=0.0, obs_yaw_std=0.0)


def outcomes(cfg, rows, angles, noise=None):
    n = len(rows)
    poses = np.zeros((n, 3))
    with sim_push.CEngine(cfg, nthread=2) as eng:
        res = eng.push(poses, angles, rows, noise if noise is not None else sim_push.zero_noise(n))
    return sim_push.block_frame_outcome(poses, res.pose), res.valid


def sensitivity(preset_name: str, n: int, seed: int):
    cfg = preset(preset_name)
    if cfg.family is None:
        raise ConfigError(f"preset {preset_name!r} has no object family")
    quiet = cfg.replace(noise=QUIET)
    rng = np.random.default_rng(seed)
    rows = sim_objects.sample_objects(cfg, n, seed)
    angles = rng.uniform(0, 2 * np.pi, n)
    base, ok0 = outcomes(quiet, rows, angles)
    fam = cfg.family
    variants = {}
    for name, col, (lo, hi) in (("friction", 5, fam.friction), ("mass", 6, fam.mass)):
        a, b = rows.copy(), rows.copy()
        a[:, col], b[:, col] = lo, hi
        variants[f"{name} {lo:g} -> {hi:g}"] = (quiet, a, b)
    com = rows.copy()
    com[:, 3:5] = rng.uniform(-1, 1, (n, 2)) * rows[:, :2]
    variants["COM redrawn"] = (quiet, rows, com)
    ext = sim_objects.sample_objects(cfg, n, seed + 1)
    ext[:, 3:5] = rows[:, 3:5] / rows[:, :2] * ext[:, :2]
    ext[:, 5:] = rows[:, 5:]
    variants["extents redrawn"] = (quiet, rows, ext)
    import jax

    noise = sim_push.sample_noise(cfg, jax.random.PRNGKey(seed), n)
    table = []
    for name, (c, a, b) in variants.items():
        oa, va = outcomes(c, a, angles)
        ob, vb = outcomes(c, b, angles)
        table.append((name, oa, ob, va & vb))
    on, vn = outcomes(cfg, rows, angles, noise)
    table.append(("world noise (same push)", base, on, ok0 & vn))
    rows_out = []
    for name, oa, ob, ok in table:
        dxy = 1000 * np.linalg.norm(oa[ok, :2] - ob[ok, :2], axis=1)
        dyaw = np.rad2deg(np.abs(oa[ok, 2] - ob[ok, 2]))
        rows_out.append({"change": name, "pushes": int(ok.sum()), "xy_mean_mm": float(dxy.mean()),
                         "xy_p90_mm": float(np.percentile(dxy, 90)), "yaw_mean_deg": float(dyaw.mean()),
                         "yaw_p90_deg": float(np.percentile(dyaw, 90))})
    spread_xy = 1000 * np.linalg.norm(base[ok0, :2] - base[ok0, :2].mean(0), axis=1).mean()
    return rows_out, float(spread_xy)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="box_family", help="a simulator preset with a family (default: box_family)")
    p.add_argument("--objects", type=int, default=64, help="random objects, one push each (default: 64)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the rows as JSON on the last line")
    args = p.parse_args(argv)
    if args.objects < 2:
        print("error: --objects must be >= 2", file=sys.stderr)
        return 2
    try:
        rows, spread = sensitivity(args.preset, args.objects, args.seed)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"{args.objects} objects of {args.preset}, one push each (MuJoCo C); outcome change when one value changes")
    print("| change | pushes | position mean / p90 [mm] | yaw mean / p90 [deg] |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['change']} | {r['pushes']} | {r['xy_mean_mm']:.2f} / {r['xy_p90_mm']:.2f} | "
              f"{r['yaw_mean_deg']:.2f} / {r['yaw_p90_deg']:.2f} |")
    print(f"outcome spread over the objects' pushes (distance to the mean outcome): {spread:.0f} mm")
    if args.json:
        print(json.dumps({"rows": rows, "spread_mm": spread}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
