"""Tables: 2D regions with a start pose and a goal, and the paper's reward (Eq. 1).

A table is a union of polygons minus holes (all in metres, world frame). The block falls when its
centre leaves the region. The three tables of the paper are built in; a user adds one from a JSON
file without touching code:

    {"name": "my_table",
     "polygons": [[[x, y], [x, y], ...], ...],   # union of these (at least one, >= 3 vertices each)
     "holes": [[[x, y], ...], ...],               # optional, subtracted
     "start": [x, y, yaw],                        # block pose at the start of a trial
     "goal": [x, y],
     "goal_radius": 0.2,                          # optional, the paper's 0.2 m
     "goal_yaw": 0.785,                           # optional [rad]: a pose goal (issue 27)
     "yaw_tolerance": 0.262,                      # optional [rad], with goal_yaw (15 degrees)
     "fall_penalty": 100.0}                       # optional, what a fall costs (Eq. 1's 100)

A goal with a yaw is a pose goal: the block must be within ``goal_radius`` of the goal *and* within
``yaw_tolerance`` of ``goal_yaw``, its yaw counted modulo its symmetry (`yaw_symmetry`: a square's
90 degrees, a rectangle's 180), and the reward adds an orientation term (`Table.reward`). A table
without one keeps Eq. 1 bit for bit.

Sizes: the default block is 10 cm wide and one push moves it about 11 cm, so the narrow parts are
30 cm (3 block widths) wide and start to goal is about 1.2-1.5 m: some 12-15 well-aimed pushes.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from typing import Any

import numpy as np

from sim.config import array_module

# Paper Eq. 1 weights
DISTANCE_WEIGHT = 10.0
FALL_PENALTY = 100.0  # the default of `Table.fall_penalty`
GOAL_REWARD = 10000.0
# The orientation term of a pose goal: the yaw error [rad] counts as the arc [m] a point YAW_ARM
# from the centre travels (the default block's half width), priced as Eq. 1 prices distance.
YAW_ARM = 0.05
DEFAULT_YAW_TOLERANCE = math.radians(15.0)


def yaw_symmetry(half_extents) -> float:
    """The period [rad] a block's yaw counts modulo: pi / 2 for a square footprint (hx == hy), pi
    for a rectangle. ``half_extents``: (hx, hy[, hz])."""
    hx, hy = float(half_extents[0]), float(half_extents[1])
    return math.pi / 2 if hx == hy else math.pi


def yaw_error(yaw, goal_yaw: float, symmetry: float):
    """|yaw - goal_yaw| modulo ``symmetry`` [...] in [0, symmetry / 2]. numpy or jax."""
    xp = array_module(yaw)
    d = (yaw - goal_yaw + 0.5 * symmetry) % symmetry - 0.5 * symmetry
    return xp.abs(d)


def segment_distance(points, starts, ends) -> np.ndarray:
    """[...] distance [m] from points [..., 2] to the nearest of E segments starts [E, 2] -> ends
    [E, 2] (numpy): a table's edges (`Table.edge_distance`) or a shape's outline
    (`sim.shapes.boundary_distance`)."""
    pts = np.asarray(points, np.float64)
    flat = pts.reshape(-1, 2)
    p = np.asarray(starts, np.float64)
    e = np.asarray(ends, np.float64) - p
    t = np.clip(np.einsum("nek,ek->ne", flat[:, None] - p[None], e) / np.sum(e * e, 1), 0.0, 1.0)
    proj = p[None] + t[..., None] * e[None]
    return np.min(np.linalg.norm(flat[:, None] - proj, axis=-1), axis=1).reshape(pts.shape[:-1])


class TableError(ValueError):
    """A table file or definition is invalid; the message names the field."""


@dataclasses.dataclass(frozen=True)
class Table:
    name: str
    polygons: tuple  # tuple of tuples of (x, y)
    holes: tuple
    start: tuple[float, float, float]
    goal: tuple[float, float]
    goal_radius: float = 0.2
    goal_yaw: float | None = None  # [rad]; None: a position goal (Eq. 1)
    yaw_tolerance: float = DEFAULT_YAW_TOLERANCE  # [rad], read with goal_yaw only
    fall_penalty: float = FALL_PENALTY  # what a fall costs in the reward (Eq. 1: 100)

    def __post_init__(self):
        _validate(self)

    @property
    def pose_goal(self) -> bool:
        """Whether the goal has a yaw (`goal_yaw`): then reward and in_goal need the block's yaw."""
        return self.goal_yaw is not None

    # -------------------------------------------------------------- vectorised geometry
    def _edges(self):
        """[E, 4] edges (x0, y0, x1, y1), [E] region id, number of regions (polygons then holes)."""
        edges, ids = [], []
        for i, poly in enumerate(self.polygons + self.holes):
            p = np.asarray(poly, np.float64)
            q = np.roll(p, -1, axis=0)
            edges.append(np.concatenate([p, q], axis=1))
            ids.append(np.full(len(p), i))
        return np.concatenate(edges), np.concatenate(ids), len(self.polygons) + len(self.holes)

    def on_table(self, xy):
        """True where points [..., 2] lie on the table (in a polygon and in no hole). numpy or jax."""
        xp = array_module(xy)
        edges, ids, n = self._edges()
        onehot = (ids[:, None] == np.arange(n)[None, :]).astype(np.float32)  # [E, R]
        x, y = xy[..., 0:1], xy[..., 1:2]  # [..., 1]
        x0, y0, x1, y1 = (xp.asarray(edges[:, k], dtype=xy.dtype) for k in range(4))
        straddle = (y0 > y) != (y1 > y)
        denom = xp.where(y1 == y0, 1.0, y1 - y0)
        x_cross = x0 + (y - y0) * (x1 - x0) / denom
        crossing = (straddle & (x < x_cross)).astype(np.float32)  # [..., E]
        inside = (crossing @ xp.asarray(onehot)) % 2 == 1  # [..., R] even-odd rule per region
        n_poly = len(self.polygons)
        in_poly = xp.any(inside[..., :n_poly], axis=-1)
        in_hole = xp.any(inside[..., n_poly:], axis=-1) if self.holes else xp.zeros_like(in_poly)
        return in_poly & ~in_hole

    def edge_distance(self, xy) -> np.ndarray:
        """[...] distance [m] from points [..., 2] to the nearest edge of the table's polygons and
        holes (numpy only; `sim.falls.near_edge_pushes` reads it)."""
        edges, _, _ = self._edges()
        return segment_distance(xy, edges[:, :2], edges[:, 2:])

    def goal_distance(self, xy):
        xp = array_module(xy)
        g = xp.asarray(self.goal, dtype=xy.dtype)
        return xp.sqrt(xp.sum((xy - g) ** 2, axis=-1))

    def reward(self, xy, fallen=None, yaw=None, symmetry: float = math.pi / 2):
        """Paper Eq. 1: -10 * distance - 100 * fallen + 10000 * inRange, for block centres [..., 2].

        inRange is `in_goal`: within the goal radius *and on the table*. The goal disc may overlap
        the table's edge (14% of it does on strip and ring); a block that fell there is fallen,
        not at the goal, and earns -100 - 10 d, never the goal reward. ``fallen`` [...] (bool)
        replaces "the centre is off the table" as the fall (the world's COM test,
        `npdpw.experiment.ExperimentConfig.fall_test`); a fallen block is never in range. The
        fall costs ``fall_penalty`` (100 in Eq. 1).

        A pose goal (``goal_yaw``) reads the blocks' yaws [...] and their ``symmetry``
        (`yaw_symmetry`): inRange also needs the yaw within ``yaw_tolerance`` of the goal's, and
        the reward adds -10 * YAW_ARM * `yaw_error`, the yaw error priced as the arc a point
        YAW_ARM from the centre travels, in Eq. 1's price of distance: a gradient towards the
        goal yaw that never outweighs the position's (at most 0.4 against 10 per metre).
        """
        xp = array_module(xy)
        d = self.goal_distance(xy)
        on = self.on_table(xy)
        fell = ~on if fallen is None else xp.asarray(fallen, dtype=bool)
        in_range = (d <= self.goal_radius) & on & ~fell
        cost = -DISTANCE_WEIGHT * d
        if self.pose_goal:
            e = self._yaw_error(yaw, symmetry)
            in_range = in_range & (e <= self.yaw_tolerance)
            cost = cost - DISTANCE_WEIGHT * YAW_ARM * e
        return cost - self.fall_penalty * fell + GOAL_REWARD * in_range

    def in_goal(self, xy, yaw=None, symmetry: float = math.pi / 2):
        """True where points [..., 2] are within the goal radius and on the table (with a pose
        goal: and yaws [...] within ``yaw_tolerance`` modulo ``symmetry``). numpy or jax."""
        inside = (self.goal_distance(xy) <= self.goal_radius) & self.on_table(xy)
        if not self.pose_goal:
            return inside
        return inside & (self._yaw_error(yaw, symmetry) <= self.yaw_tolerance)

    def _yaw_error(self, yaw, symmetry: float):
        if yaw is None:
            raise ValueError(f"table '{self.name}' has a pose goal (goal_yaw): pass the blocks' yaws")
        return yaw_error(yaw, self.goal_yaw, symmetry)

    def geodesic_distance(self, xy):
        """Shortest distance [m] from block centres [..., 2] to the goal *within* the table (around
        holes and bends), bilinear on a 1 cm grid computed once per table (`geodesic_grid`);
        points off the table get the distance of the nearest table cell plus the way to it.
        numpy or jax (jittable: the grid is a constant)."""
        xp = array_module(xy)
        (x0, y0), h, grid = geodesic_grid(self)
        g = xp.asarray(grid, dtype=xy.dtype)
        ny, nx = grid.shape
        fx = xp.clip((xy[..., 0] - x0) / h, 0.0, nx - 1.0)
        fy = xp.clip((xy[..., 1] - y0) / h, 0.0, ny - 1.0)
        ix = xp.clip(xp.floor(fx).astype(np.int32), 0, nx - 2)
        iy = xp.clip(xp.floor(fy).astype(np.int32), 0, ny - 2)
        tx, ty = fx - ix, fy - iy
        return ((1 - ty) * ((1 - tx) * g[iy, ix] + tx * g[iy, ix + 1])
                + ty * ((1 - tx) * g[iy + 1, ix] + tx * g[iy + 1, ix + 1]))

    def progress(self, xy):
        """Fraction of the start-to-goal distance covered (1 at the goal, <0 if further away)."""
        d0 = math.dist(self.start[:2], self.goal)
        return 1.0 - self.goal_distance(xy) / d0

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        pts = np.concatenate([np.asarray(p) for p in self.polygons])
        return (*pts.min(0), *pts.max(0))

    # -------------------------------------------------------------- serialisation
    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "polygons": [[list(v) for v in p] for p in self.polygons],
            "holes": [[list(v) for v in p] for p in self.holes],
            "start": list(self.start),
            "goal": list(self.goal),
            "goal_radius": self.goal_radius,
            # written only where they differ from the defaults: older tables' dicts stay as they were
            **({} if self.goal_yaw is None else {"goal_yaw": self.goal_yaw, "yaw_tolerance": self.yaw_tolerance}),
            **({} if self.fall_penalty == FALL_PENALTY else {"fall_penalty": self.fall_penalty}),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "table") -> "Table":
        if not isinstance(d, dict):
            raise TableError(f"{source}: a table must be a JSON object")
        known = {"name", "polygons", "holes", "start", "goal", "goal_radius", "goal_yaw", "yaw_tolerance",
                 "fall_penalty"}
        unknown = set(d) - known
        if unknown:
            raise TableError(f"{source}: unknown field(s) {sorted(unknown)}")
        for field in ("name", "polygons", "start", "goal"):
            if field not in d:
                raise TableError(f"{source}: missing field '{field}'")
        try:
            polygons = tuple(_polygon(p, f"polygons[{i}]") for i, p in enumerate(d["polygons"]))
            holes = tuple(_polygon(p, f"holes[{i}]") for i, p in enumerate(d.get("holes", [])))
            start = _floats(d["start"], 3, "start")
            goal = _floats(d["goal"], 2, "goal")
            radius = _number(d.get("goal_radius", 0.2), "goal_radius")
            goal_yaw = None if d.get("goal_yaw") is None else _number(d["goal_yaw"], "goal_yaw")
            if "yaw_tolerance" in d and goal_yaw is None:
                raise TableError("field 'yaw_tolerance' needs a 'goal_yaw'")
            tolerance = _number(d.get("yaw_tolerance", DEFAULT_YAW_TOLERANCE), "yaw_tolerance")
            penalty = _number(d.get("fall_penalty", FALL_PENALTY), "fall_penalty")
            return cls(str(d["name"]), polygons, holes, start, goal, radius, goal_yaw, tolerance, penalty)
        except TableError as e:
            raise TableError(f"{source}: {e}") from None
        except TypeError:
            raise TableError(f"{source}: field 'polygons'/'holes' must be lists of [x, y] lists") from None


GEODESIC_RESOLUTION = 0.01  # m, grid step of `geodesic_grid`
# 32-connected moves (every step of at most 3 cells whose direction is not a multiple of a shorter
# one): path lengths within about 1% of the Euclidean distance in open space (8-connected: 8%).
_MOVES = tuple((dx, dy) for dx in range(-3, 4) for dy in range(-3, 4)
               if (dx, dy) != (0, 0) and math.gcd(abs(dx), abs(dy)) == 1)


def _relax(dist: np.ndarray, free: np.ndarray, h: float) -> np.ndarray:
    """Bellman-Ford sweeps over the grid until no distance changes: dist [ny, nx] (inf where
    unknown) lowered through ``free`` cells only (cells outside ``free`` keep their value)."""
    ny, nx = dist.shape
    pad = 3
    while True:
        big = np.full((ny + 2 * pad, nx + 2 * pad), np.inf)
        big[pad:pad + ny, pad:pad + nx] = dist
        best = dist.copy()
        for dx, dy in _MOVES:
            nb = big[pad + dy:pad + dy + ny, pad + dx:pad + dx + nx]
            np.minimum(best, nb + h * math.hypot(dx, dy), out=best, where=free)
        if np.array_equal(best, dist):
            return dist
        dist = best


@functools.lru_cache(maxsize=64)
def geodesic_grid(table: Table, resolution: float = GEODESIC_RESOLUTION):
    """((x0, y0), h, grid [ny, nx] float32): the geodesic distance [m] to the goal at cell centres
    x0 + i h, y0 + j h over the table's bounds (plus a 2-cell margin), moving only over table
    cells; off-table cells hold the nearest table cell's distance plus the way to it (so lookups
    stay smooth at the edges; a block there has fallen and its value is not used).
    About 0.1-0.5 s per table, once (cached)."""
    xmin, ymin, xmax, ymax = table.bounds
    h = float(resolution)
    x0, y0 = xmin - 2 * h, ymin - 2 * h
    nx, ny = int(math.ceil((xmax - x0) / h)) + 3, int(math.ceil((ymax - y0) / h)) + 3
    xs, ys = x0 + h * np.arange(nx), y0 + h * np.arange(ny)
    cx, cy = np.meshgrid(xs, ys)
    on = np.asarray(table.on_table(np.stack([cx, cy], -1)))
    goal = np.asarray(table.goal)
    dist = np.full((ny, nx), np.inf)
    near = on & (np.hypot(cx - goal[0], cy - goal[1]) <= 1.5 * h)  # seeds: the cells around the goal
    dist[near] = np.hypot(cx - goal[0], cy - goal[1])[near]
    dist = _relax(dist, on, h)
    dist[~on] = np.inf  # table cells cut off from the goal stay inf until the fill below
    dist = _relax(dist, ~on, h)
    dist[~np.isfinite(dist)] = np.nanmax(np.where(np.isfinite(dist), dist, np.nan))
    return (float(x0), float(y0)), h, dist.astype(np.float32)


def _floats(v, n, field):
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise TableError(f"field '{field}' must be a list of {n} numbers")
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        raise TableError(f"field '{field}' must be a list of {n} finite numbers")
    return tuple(float(x) for x in v)


def _number(v, field) -> float:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        raise TableError(f"field '{field}' must be a finite number")
    return float(v)


def _polygon(p, field):
    if not isinstance(p, (list, tuple)) or len(p) < 3:
        raise TableError(f"field '{field}' must be a list of at least 3 [x, y] vertices")
    return tuple(_floats(v, 2, f"{field}[{j}]") for j, v in enumerate(p))


def _validate(t: Table):
    if not t.polygons:
        raise TableError(f"table '{t.name}': field 'polygons' must hold at least one polygon")
    if not t.goal_radius > 0:
        raise TableError(f"table '{t.name}': field 'goal_radius' must be positive, got {t.goal_radius}")
    if t.goal_yaw is not None and not (isinstance(t.goal_yaw, (int, float)) and math.isfinite(t.goal_yaw)):
        raise TableError(f"table '{t.name}': field 'goal_yaw' must be a finite angle [rad], got {t.goal_yaw!r}")
    if not 0 < t.yaw_tolerance <= math.pi:
        raise TableError(f"table '{t.name}': field 'yaw_tolerance' must be in (0, pi] rad, got {t.yaw_tolerance}")
    if not (math.isfinite(t.fall_penalty) and t.fall_penalty >= 0):
        raise TableError(f"table '{t.name}': field 'fall_penalty' must be a finite number >= 0, got {t.fall_penalty}")
    if not bool(t.on_table(np.asarray(t.start[:2]))):
        raise TableError(f"table '{t.name}': field 'start' {t.start[:2]} is not on the table")
    if not bool(t.on_table(np.asarray(t.goal))):
        raise TableError(f"table '{t.name}': field 'goal' {t.goal} is not on the table")


def load_table(path: str | os.PathLike) -> Table:
    """Read a table JSON file; TableError names what is wrong."""
    path = os.fspath(path)
    try:
        with open(path) as f:
            d = json.load(f)
    except FileNotFoundError:
        raise TableError(f"no table file at {path}") from None
    except json.JSONDecodeError as e:
        raise TableError(f"{path}: not valid JSON ({e})") from None
    return Table.from_dict(d, source=path)


def _rect(x0, y0, x1, y1):
    return ((x0, y0), (x1, y0), (x1, y1), (x0, y1))


def _circle(cx, cy, r, n=72):
    return tuple((cx + r * math.cos(2 * math.pi * k / n), cy + r * math.sin(2 * math.pi * k / n)) for k in range(n))


def open_table() -> Table:
    """A blank 2.0 x 1.2 m table: can the planner drive the block to the goal at all?"""
    return Table("open", (_rect(-1.0, -0.6, 1.0, 0.6),), (), (-0.75, 0.0, 0.0), (0.75, 0.0))


def strip_table() -> Table:
    """A 0.6 m square pad to learn the block on, then a 0.3 m wide straight strip to the goal."""
    pad = _rect(-1.05, -0.3, -0.45, 0.3)
    strip = _rect(-0.5, -0.15, 1.0, 0.15)
    return Table("strip", (pad, strip), (), (-0.75, 0.0, 0.0), (0.75, 0.0))


def ring_table() -> Table:
    """A 0.3 m wide ring (radii 0.55-0.85 m) with a pad at the start; the goal is 120 degrees round."""
    outer = _circle(0.0, 0.0, 0.85)
    pad = _rect(-1.2, -0.3, -0.6, 0.3)
    inner = _circle(0.0, 0.0, 0.55)
    goal_angle = math.radians(60.0)
    goal = (round(0.7 * math.cos(goal_angle), 4), round(0.7 * math.sin(goal_angle), 4))
    return Table("ring", (outer, pad), (inner,), (-0.9, 0.0, 0.0), goal)


def with_goal_pose(table: Table, goal_yaw: float = math.pi / 4, goal_radius: float = 0.1,
                   yaw_tolerance: float = DEFAULT_YAW_TOLERANCE, name: str | None = None) -> Table:
    """``table`` with a pose goal: the same goal position within ``goal_radius`` and yaw
    ``goal_yaw`` within ``yaw_tolerance``, named ``<name>_pose``. The defaults are the `pose`
    preset's (issue 27): 45 degrees from the start yaw 0, as far as a square block's 90-degree
    symmetry lets a goal yaw be, within 15 degrees and 0.1 m."""
    return dataclasses.replace(table, name=name or f"{table.name}_pose", goal_radius=float(goal_radius),
                               goal_yaw=float(goal_yaw), yaw_tolerance=float(yaw_tolerance))


# Precise placement (issue 45): the goal pose within 2 cm and 0.1 rad (5.7 degrees), the tolerance
# of the pushing systems people use now (Push Anything: 2 cm and 0.1 rad).
PRECISE_RADIUS = 0.02
PRECISE_YAW_TOLERANCE = 0.1


def with_precise_goal(table: Table) -> Table:
    """``table`` with the `with_goal_pose` goal yaw within `PRECISE_YAW_TOLERANCE` and
    `PRECISE_RADIUS`, named ``<name>_precise`` (the precise preset's tables, issue 45)."""
    return with_goal_pose(table, goal_radius=PRECISE_RADIUS, yaw_tolerance=PRECISE_YAW_TOLERANCE,
                          name=f"{table.name}_precise")


TABLES = {"open": open_table, "strip": strip_table, "ring": ring_table,
          "open_pose": lambda: with_goal_pose(open_table()), "strip_pose": lambda: with_goal_pose(strip_table()),
          "ring_pose": lambda: with_goal_pose(ring_table()),
          "open_precise": lambda: with_precise_goal(open_table()),
          "strip_precise": lambda: with_precise_goal(strip_table()),
          "ring_precise": lambda: with_precise_goal(ring_table())}


def get_table(name_or_path: str) -> Table:
    """A built-in table by name, or a table JSON file by path."""
    if name_or_path in TABLES:
        return TABLES[name_or_path]()
    if name_or_path.endswith(".json"):
        return load_table(name_or_path)
    raise TableError(f"unknown table {name_or_path!r}; choose from {sorted(TABLES)} or give a .json file")
