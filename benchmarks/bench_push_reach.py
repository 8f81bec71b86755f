"""How far one push carries a shape, and how much it turns it, by pusher (issue 45): the capsule
(`sim.config.shape_family`) against the flat paddle (`shape_family_paddle`), in MuJoCo C, noise
free, at the lengths given, on the shape family's objects (trial objects of a table and seed) at
four relative angles, the push line through the COM or through the middle of the footprint.

    python benchmarks/bench_push_reach.py [--objects 8] [--lengths 0.10 0.25] [--seed 1]

Prints per pusher, length and line: the distance moved [cm] (mean, min) and the turn |dyaw|
[deg] (median, max), and the share of pushes that tipped the object (invalid).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def reach(cfg, rows, lengths, through: str):
    """(moved [N], |dyaw| [N] degrees, valid [N]) of pushes of every row at four relative angles."""
    from sim import push as sim_push
    from sim import shapes as sh

    rels = np.repeat([0.0, 0.5 * np.pi, np.pi, 1.5 * np.pi], len(rows))
    rows = np.tile(rows, (4, 1))
    offs = []
    for r, rel in zip(rows, rels):
        lo, hi = sh.offset_range(sh.row_vertices(r), rel)
        o = r[sh.SHAPE_COM] @ sh.push_frame(rel)[1] if through == "com" else 0.5 * (lo + hi)
        offs.append(float(np.clip(o, lo + 1e-3, hi - 1e-3)))
    n = len(rows)
    with sim_push.CEngine(cfg, nthread=1) as eng:
        c = eng.push(np.zeros((n, 3)), rels, rows, sim_push.zero_noise(n), offsets=np.array(offs),
                     lengths=np.full(n, lengths))
    return np.hypot(c.pose[:, 0], c.pose[:, 1]), np.degrees(np.abs(c.pose[:, 2])), c.valid


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", type=int, default=8, help="trial objects (default 8)")
    p.add_argument("--lengths", type=float, nargs="+", default=[0.10, 0.25], help="pusher travel [m] (default 0.10 0.25)")
    p.add_argument("--seed", type=int, default=1, help="trial seed the objects are drawn with (default 1)")
    p.add_argument("--table", default="ring_precise", help="table whose trial objects are drawn (default ring_precise)")
    args = p.parse_args(argv)
    from npdpw.experiment.trial import trial_object
    from sim.config import preset

    print("| pusher | length cm | line | moved cm mean (min) | turn deg median (max) | tipped |")
    print("|---|---|---|---|---|---|")
    for name in ("shape_family", "shape_family_paddle"):
        cfg = preset(name).replace(noise=dict(contact_offset_std=0.0, friction_rel_std=0.0, obs_xy_std=0.0,
                                              obs_yaw_std=0.0))
        rows = np.stack([trial_object(args.seed, args.table, i, cfg) for i in range(args.objects)])
        label = "capsule" if cfg.pusher.width == 0 else f"paddle {100 * cfg.pusher.width:g} cm"
        for length in args.lengths:
            for through in ("com", "middle"):
                moved, turn, valid = reach(cfg, rows, length, through)
                print(f"| {label} | {100 * length:g} | {through} | {100 * moved[valid].mean():.1f} "
                      f"({100 * moved[valid].min():.1f}) | {np.median(turn[valid]):.0f} ({turn[valid].max():.0f}) "
                      f"| {int((~valid).sum())} of {len(valid)} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
