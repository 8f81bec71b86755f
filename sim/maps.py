"""Draw tables, their start and goal to PNG: `python -m sim.maps --out DIR [--table NAME_OR_JSON ...]`."""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

from sim.tables import TABLES, Table, TableError, get_table


def draw_table(ax, table: Table, block_size=(0.10, 0.10)):
    """Draw `table` on a matplotlib axis: surface, holes, start block (a (width, depth) rectangle,
    or an outline [n, 2] for a shape), goal (star + radius)."""
    from matplotlib.patches import Circle, Polygon, Rectangle
    from matplotlib.transforms import Affine2D

    for poly in table.polygons:
        ax.add_patch(Polygon(poly, closed=True, facecolor="#d9c7a7", edgecolor="#8a6d3b", lw=1.0))
    for hole in table.holes:
        ax.add_patch(Polygon(hole, closed=True, facecolor="white", edgecolor="#8a6d3b", lw=1.0))
    sx, sy, syaw = table.start
    style = dict(facecolor="#3b6ea8", edgecolor="k", lw=0.8, label="start")
    if np.ndim(block_size) == 2:
        rect = Polygon(np.asarray(block_size), closed=True, **style)
    else:
        w, h = block_size
        rect = Rectangle((-w / 2, -h / 2), w, h, **style)
    rect.set_transform(Affine2D().rotate(syaw).translate(sx, sy) + ax.transData)
    ax.add_patch(rect)
    ax.add_patch(Circle(table.goal, table.goal_radius, fill=False, ls="--", color="#2a8a2a", lw=1.0))
    ax.plot(*table.goal, marker="*", ms=14, color="#2a8a2a", ls="none", label="goal")
    x0, y0, x1, y1 = table.bounds
    pad = 0.1
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    d0 = math.dist(table.start[:2], table.goal)
    ax.set_title(f"{table.name}: start to goal {d0:.2f} m")


def save_table_png(table: Table, path: str, block_size=(0.10, 0.10)) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    draw_table(ax, table, block_size)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim.maps", description=__doc__)
    p.add_argument("--out", required=True, help="output folder for <table>.png files")
    p.add_argument(
        "--table", action="append", default=None,
        help=f"a built-in table ({', '.join(TABLES)}) or a table JSON file; repeatable (default: all built-ins)",
    )
    p.add_argument("--force", action="store_true", help="overwrite existing PNGs")
    args = p.parse_args(argv)
    try:
        tables = [get_table(t) for t in (args.table or list(TABLES))]
    except TableError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    for t in tables:
        path = os.path.join(args.out, f"{t.name}.png")
        if os.path.exists(path) and not args.force:
            print(f"error: {path} exists (pass --force to overwrite)", file=sys.stderr)
            return 2
        save_table_png(t, path)
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
