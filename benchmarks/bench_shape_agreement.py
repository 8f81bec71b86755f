"""MJX against MuJoCo C on extruded-polygon objects (issue 28), beside the box as a reference.

    python benchmarks/bench_shape_agreement.py                 # 6 shapes x 8 pushes + 8 box pushes
    python benchmarks/bench_shape_agreement.py --x64           # both in float64: algorithm, not rounding

Pushes from rest, angle-only (line through the area centroid) and with random offsets, no noise.
Prints per push class the mean / median / 90th percentile of the xy and yaw gap between the
engines and the mean displacement, so a gap reads against how far the object moved.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--shapes", type=int, default=6, help="objects of the shape family")
    p.add_argument("--pushes", type=int, default=8, help="pushes per object")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--x64", action="store_true", help="run MJX in float64")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    from sim import objects as sim_objects
    from sim import push as sim_push
    from sim import shapes as sh
    from sim.config import preset

    cfg = preset("shape_family")
    rng = np.random.default_rng(args.seed)
    rows = sh.sample_shapes(cfg, args.shapes, args.seed)
    rows = np.repeat(rows, args.pushes, axis=0)
    b = len(rows)
    angles = rng.uniform(0, 2 * np.pi, b)
    offsets = np.zeros(b)
    half = b // 2  # second half: random offsets within 0.8 of the footprint's extent
    for i in range(half, b):
        lo, hi = sh.offset_range(sh.row_vertices(rows[i]), angles[i])
        offsets[i] = rng.uniform(0.8 * lo, 0.8 * hi)
    poses = np.zeros((b, 3))
    noise = sim_push.zero_noise(b)
    out = {}
    t0 = time.perf_counter()
    with sim_push.CEngine(cfg) as eng:
        c = eng.push(poses, angles, rows, noise, offsets=offsets)
    t_c = time.perf_counter() - t0
    t0 = time.perf_counter()
    m = sim_push.push_batch(cfg, poses, angles, rows, noise=noise, offsets=offsets)
    t_m = time.perf_counter() - t0

    def gaps(a, bb):
        d = np.asarray(bb.pose, np.float64) - np.asarray(a.pose, np.float64)
        xy = 1000 * np.hypot(d[:, 0], d[:, 1])
        yaw = np.rad2deg(np.abs((d[:, 2] + np.pi) % (2 * np.pi) - np.pi))
        disp = 1000 * np.hypot(a.pose[:, 0], a.pose[:, 1])
        return xy, yaw, disp

    xy, yaw, disp = gaps(c, m)
    sig = [str(sh.signature(r)) for r in rows]
    for name, sel in (("shapes, centroid line", slice(0, half)), ("shapes, offset line", slice(half, b))):
        out[name] = dict(n=int(len(xy[sel])), xy_mean=float(xy[sel].mean()), xy_median=float(np.median(xy[sel])),
                         xy_p90=float(np.percentile(xy[sel], 90)), yaw_mean=float(yaw[sel].mean()),
                         disp_mean=float(disp[sel].mean()))
    # the box beside it, same settings and angles (float32 only: the box path is float32 MJX)
    box_cfg = preset("default")
    coms = sim_objects.sample_objects(box_cfg, args.pushes * 2, args.seed)[:, 3:5]
    ba = angles[: len(coms)]
    bn = sim_push.zero_noise(len(coms))
    with sim_push.CEngine(box_cfg) as eng:
        bc = eng.push(np.zeros((len(coms), 3)), ba, coms, bn)
    bm = bc if args.x64 else sim_push.push_batch(box_cfg, np.zeros((len(coms), 3)), ba, coms, noise=bn)
    bxy, byaw, bdisp = gaps(bc, bm)
    out["box (reference)"] = None if args.x64 else dict(n=len(coms), xy_mean=float(bxy.mean()), xy_median=float(np.median(bxy)),
                                  xy_p90=float(np.percentile(bxy, 90)), yaw_mean=float(byaw.mean()),
                                  disp_mean=float(bdisp.mean()))
    worst = int(np.argmax(xy))
    out["worst"] = dict(index=worst, signature=sig[worst], xy=float(xy[worst]), yaw=float(yaw[worst]),
                        offset=float(offsets[worst]))
    out["seconds"] = dict(mujoco_c=t_c, mjx_with_compile=t_m)
    out["float64"] = bool(args.x64)
    out["invalid"] = dict(c=int((~np.asarray(c.valid)).sum()), mjx=int((~np.asarray(m.valid)).sum()))
    if args.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"MJX against MuJoCo C, {'float64' if args.x64 else 'float32 MJX'}; gaps in mm and degrees")
    print(f"{'pushes':<24} {'n':>4} {'xy mean':>8} {'median':>7} {'p90':>7} {'yaw mean':>9} {'moved':>7}")
    for name in ("shapes, centroid line", "shapes, offset line", "box (reference)"):
        r = out[name]
        if r is None:
            continue
        print(f"{name:<24} {r['n']:>4} {r['xy_mean']:>8.2f} {r['xy_median']:>7.2f} {r['xy_p90']:>7.2f} "
              f"{r['yaw_mean']:>9.2f} {r['disp_mean']:>7.1f}")
    w = out["worst"]
    print(f"worst push: #{w['index']} parts {w['signature']}, {w['xy']:.1f} mm, {w['yaw']:.1f} deg, offset {w['offset']:.4f} m")
    print(f"invalid pushes: C {out['invalid']['c']}, MJX {out['invalid']['mjx']}; "
          f"time: C {t_c:.1f} s, MJX {t_m:.1f} s with compiles")
    return 0


if __name__ == "__main__":
    sys.exit(main())
