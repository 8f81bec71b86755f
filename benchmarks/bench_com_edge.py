"""Why does the oracle miss the goal? Outcomes and push physics by the COM's distance to the edge.

A block's COM is drawn uniformly in its 10 x 10 cm footprint, so about half the blocks (1 - 0.7^2)
have their COM within 15 mm of an edge. This script prints, by that distance:

  1. closed loop, from results folders of `evaluate.py run` (``--results``): each planner's goal,
     fall and mean progress rates per bin (the same blocks for every planner). The distance is to
     the edge of each trial's own footprint: a family record's `object` row (half extents hx, hy),
     else the block of the sweep's simulator config (config.json `sim`);
  2. the physics, in the MuJoCo C world: for COMs in each bin and random push angles, the same push
     repeated with independent world noise (2 mm contact jitter, 5% friction jitter), and
     * the push's mean displacement and turn,
     * the spread of its outcome over the repeats (the std of the end position [mm] and yaw [deg]):
       what no planner can predict, even one that knows the COM,
     * the supervised model's error at the true COM (its mean prediction against the repeats):
       what the oracle's model gets wrong.

  .venv/bin/python benchmarks/bench_com_edge.py --results docs/plan_quality_seed0 docs/paper_1s_seed0
  .venv/bin/python benchmarks/bench_com_edge.py --coms 8 --angles 6 --repeats 8 --json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from npdpw import pushing  # noqa: E402
from npdpw.models import supervised as sup_lib  # noqa: E402
from npdpw.experiment import FolderError, read_config, read_records  # noqa: E402
from sim import push as push_lib  # noqa: E402
from sim.config import SimConfig  # noqa: E402

BINS_MM = ((0.0, 5.0), (5.0, 15.0), (15.0, 30.0), (30.0, 50.0))  # COM distance to the nearest footprint edge


def edge_distance(com, half=(0.05, 0.05)) -> float:
    """[m] from a COM [2] to the nearest edge of the footprint box [-hx, hx] x [-hy, hy]."""
    return float(min(half[0] - abs(com[0]), half[1] - abs(com[1])))


def _bin(d_mm: float) -> int:
    return next(i for i, (lo, hi) in enumerate(BINS_MM) if lo <= d_mm < hi or (i == len(BINS_MM) - 1 and d_mm >= lo))


def sweep_half(path: str) -> tuple[float, float]:
    """(hx, hy) [m] of the block of a results folder's simulator config (config.json `sim`); the
    default block's, with a note on stderr, when the folder has no readable one."""
    try:
        return tuple(SimConfig.from_dict(read_config(path)["sim"]).block.half[:2])
    except (FolderError, KeyError, TypeError, ValueError) as e:
        half = SimConfig().block.half[:2]
        print(f"note: {path}: no simulator config ({e}); edge distances against the default "
              f"{200 * half[0]:g} x {200 * half[1]:g} cm footprint", file=sys.stderr)
        return tuple(half)


def record_edge_distance(record: dict, fallback_half) -> float:
    """[m] from a record's COM to the nearest edge of its own footprint: the half extents of its
    `object` row (`sim.objects`: hx, hy, hz, com_x, com_y, friction, mass) when it has one, else
    `fallback_half` (the sweep's block)."""
    obj = record.get("object")
    half = (obj[0], obj[1]) if obj is not None else fallback_half
    d = edge_distance(record["com"], half)
    if d < -2e-6:  # records are rounded to 1 um; more is a COM outside the footprint measured against
        raise ValueError(f"{record.get('table')}/{record.get('planner')}/trial {record.get('trial')}: COM "
                         f"{record['com']} lies {-1e3 * d:.1f} mm outside the footprint (half extents {half})")
    return max(d, 0.0)


def closed_loop(paths: list[str]) -> list[dict]:
    """Goal / fall / progress per results folder, planner and edge bin."""
    rows = []
    for path in paths:
        records = [r for r in read_records(path) if not r.get("failed")]
        half = sweep_half(path)
        bins = {id(r): _bin(1000 * record_edge_distance(r, half)) for r in records}
        for planner in dict.fromkeys(r["planner"] for r in records):
            for i, (lo, hi) in enumerate(BINS_MM):
                rs = [r for r in records if r["planner"] == planner and bins[id(r)] == i]
                if rs:
                    rows.append({"results": path, "planner": planner, "edge_mm": [lo, hi], "trials": len(rs),
                                 "goal": float(np.mean([r["goal"] for r in rs])),
                                 "fell": float(np.mean([r["fell"] for r in rs])),
                                 "progress": float(np.mean([100 * r["progress"] for r in rs])),
                                 "pushes": float(np.mean([r["steps"] for r in rs]))})
    return rows


def sample_com(rng, d_lo: float, d_hi: float, half=(0.05, 0.05)) -> np.ndarray:
    """A COM [2] uniform in the footprint with edge distance in [d_lo, d_hi) m (rejection)."""
    while True:
        c = rng.uniform(-1, 1, 2) * np.asarray(half)
        if d_lo <= edge_distance(c, half) < d_hi:
            return c


def physics(run: str, coms: int, angles: int, repeats: int, seed: int) -> list[dict]:
    """Per edge bin: mean displacement / turn, outcome spread over noise repeats, model error."""
    models = pushing.load_models(run)
    cfg = models.sim
    engine = push_lib.CEngine(cfg, nthread=1)
    rng = np.random.default_rng(seed)
    rows = []
    for b, (lo, hi) in enumerate(BINS_MM):
        disp, turn, spread_xy, spread_yaw, err_xy, err_yaw = [], [], [], [], [], []
        for c in range(coms):
            com = sample_com(rng, lo / 1000, hi / 1000, cfg.com_range)
            for a in range(angles):
                angle = rng.uniform(0, 2 * math.pi)
                n = repeats
                noise = push_lib.sample_noise(cfg, jax.random.key(seed * 100003 + b * 1009 + c * 31 + a), n)
                noise = noise._replace(obs=np.zeros_like(np.asarray(noise.obs)))  # the true outcome
                res = engine.push(np.zeros((n, 3)), np.full(n, angle), np.tile(com, (n, 1)), noise)
                ok = np.asarray(res.valid)
                if ok.sum() < 2:
                    continue
                out = np.asarray(push_lib.block_frame_outcome(np.zeros((n, 3)), np.asarray(res.pose)))[ok]  # [n, 3]
                disp.append(float(np.linalg.norm(out[:, :2], axis=1).mean()))
                turn.append(float(np.degrees(np.abs(out[:, 2]).mean())))
                spread_xy.append(float(np.sqrt(((out[:, :2] - out[:, :2].mean(0)) ** 2).sum(1).mean())))
                spread_yaw.append(float(np.degrees(out[:, 2].std())))
                g = sup_lib.predict(models.sup, np.asarray(com, np.float32)[None], np.asarray([[angle]], np.float32))
                mean = np.asarray(g.mean[0], np.float64)
                err_xy.append(float(np.linalg.norm(out[:, :2] - mean[:2], axis=1).mean()))
                err_yaw.append(float(np.degrees(np.abs(out[:, 2] - mean[2]).mean())))
        rows.append({"edge_mm": [lo, hi], "pushes": len(disp), "displacement_mm": 1000 * float(np.mean(disp)),
                     "turn_deg": float(np.mean(turn)), "spread_xy_mm": 1000 * float(np.mean(spread_xy)),
                     "spread_yaw_deg": float(np.mean(spread_yaw)), "model_err_xy_mm": 1000 * float(np.mean(err_xy)),
                     "model_err_yaw_deg": float(np.mean(err_yaw))})
    engine.close()
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", nargs="*", default=[], metavar="DIR", help="results folders of evaluate.py run")
    p.add_argument("--run", default="checkpoints/default", help="training run with the supervised model")
    p.add_argument("--coms", type=int, default=8, help="COMs per edge bin (default 8)")
    p.add_argument("--angles", type=int, default=6, help="push angles per COM (default 6)")
    p.add_argument("--repeats", type=int, default=8, help="noisy repeats per push (default 8)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the rows as JSON on the last line")
    args = p.parse_args(argv)
    for name in ("coms", "angles"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1")
    if args.repeats < 2:
        p.error("--repeats must be >= 2")
    loop = closed_loop(args.results)
    if loop:
        print("| results | planner | COM to edge [mm] | trials | goal % | fell % | progress % | pushes |")
        print("|---|---|---|---|---|---|---|---|")
        for r in loop:
            print(f"| {r['results']} | {r['planner']} | {r['edge_mm'][0]:g}-{r['edge_mm'][1]:g} | {r['trials']} "
                  f"| {100 * r['goal']:.0f} | {100 * r['fell']:.0f} | {r['progress']:.1f} | {r['pushes']:.1f} |")
        print()
    phys = physics(args.run, args.coms, args.angles, args.repeats, args.seed)
    print(f"Physics ({args.coms} COMs x {args.angles} angles x {args.repeats} noisy repeats per bin, MuJoCo C):")
    print("| COM to edge [mm] | pushes | displacement mm | turn deg | spread over noise: xy mm | yaw deg "
          "| supervised model at true COM: xy err mm | yaw err deg |")
    print("|---|---|---|---|---|---|---|---|")
    for r in phys:
        print(f"| {r['edge_mm'][0]:g}-{r['edge_mm'][1]:g} | {r['pushes']} | {r['displacement_mm']:.1f} | {r['turn_deg']:.1f} "
              f"| {r['spread_xy_mm']:.1f} | {r['spread_yaw_deg']:.1f} | {r['model_err_xy_mm']:.1f} "
              f"| {r['model_err_yaw_deg']:.1f} |")
    if args.json:
        print(json.dumps({"closed_loop": loop, "physics": phys}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
