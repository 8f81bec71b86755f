"""Objects: the per-object values a push depends on, as rows both engines read.

An object row [7] is (hx, hy, hz, com_x, com_y, friction, mass):
  * half extents hx, hy, hz [m]: observable (a dataset's `properties`, the models' x);
  * COM offset (com_x, com_y) [m] from the geometric centre, block frame: hidden;
  * block-table sliding friction coefficient and mass [kg]: hidden (a dataset's `dynamics`).

The engines take either COMs [B, 2] (every object is `cfg.block` with that COM: the single-block
presets) or object rows [B, 7] (`sim.push`). `sample_objects` draws rows from a config: from its
`FamilyConfig` if it has one, else the block with a COM uniform in its footprint.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sim import shapes as sim_shapes
from sim.config import ConfigError, SimConfig

OBJECT_FIELDS = ("hx", "hy", "hz", "com_x", "com_y", "friction", "mass")
OBJECT_DIM = len(OBJECT_FIELDS)
HIDDEN_FIELDS = OBJECT_FIELDS[3:]  # what a particle filter over the full hidden space estimates
PROPERTIES = slice(0, 3)
COM = slice(3, 5)
DYNAMICS = slice(5, 7)
HIDDEN = slice(3, 7)


class RowLayout(NamedTuple):
    """Where the rows of one kind of object keep their values (`row_layout`)."""

    dim: int  # row width
    properties: slice  # observable: the models' x
    com: slice  # hidden COM (x, y) [m]
    dynamics: slice  # hidden (friction, mass)
    hidden: slice  # COM then dynamics: what a full particle filter estimates


BOX_ROWS = RowLayout(OBJECT_DIM, PROPERTIES, COM, DYNAMICS, HIDDEN)
SHAPE_ROWS = RowLayout(sim_shapes.SHAPE_ROW_DIM, sim_shapes.SHAPE_PROPERTIES, sim_shapes.SHAPE_COM,
                       sim_shapes.SHAPE_DYNAMICS, sim_shapes.SHAPE_HIDDEN)


def row_layout(cfg: SimConfig) -> RowLayout:
    """The layout of a config's object rows: shape rows [22] (`sim.shapes`) for a shape family,
    else the box rows [7] of this module."""
    return SHAPE_ROWS if cfg.shapes is not None else BOX_ROWS


def object_rows(cfg: SimConfig, coms, properties=None, dynamics=None) -> np.ndarray:
    """Rows [B, 7] from COMs [B, 2], with half extents [B, 3] and (friction, mass) [B, 2] from
    `cfg.block` where not given."""
    coms = np.asarray(coms, np.float64).reshape(-1, 2)
    b = coms.shape[0]
    props = np.broadcast_to(np.asarray(cfg.block.half if properties is None else properties, np.float64), (b, 3))
    dyn = (cfg.block.friction, cfg.block.mass) if dynamics is None else dynamics
    dyn = np.broadcast_to(np.asarray(dyn, np.float64), (b, 2))
    return np.concatenate([props, coms, dyn], axis=1)


def check_objects(objects, where: str = "objects") -> np.ndarray:
    """`objects` as a float64 [B, 7] array; ConfigError names the first bad field.

    Refused: a wrong shape, non-finite values, extents or friction or mass <= 0, a COM outside
    the footprint.
    """
    a = np.asarray(objects, np.float64)
    if a.ndim != 2 or a.shape[1] != OBJECT_DIM:
        raise ConfigError(f"{where} must be [B, {OBJECT_DIM}] rows {OBJECT_FIELDS}, got shape {a.shape}")
    for j, name in enumerate(OBJECT_FIELDS):
        col = a[:, j]
        if not np.all(np.isfinite(col)):
            raise ConfigError(f"{where}: {name} must be finite, got {col[~np.isfinite(col)][0]}")
        if j < 3 or j >= 5:
            if np.any(col <= 0):
                raise ConfigError(f"{where}: {name} must be positive, got {col[col <= 0][0]}")
    for j, half in ((3, 0), (4, 1)):
        out = np.abs(a[:, j]) > a[:, half] * (1 + 1e-6)
        if np.any(out):
            i = int(np.flatnonzero(out)[0])
            raise ConfigError(f"{where}: {OBJECT_FIELDS[j]} {a[i, j]:.4f} m lies outside the footprint "
                              f"(half extent {a[i, half]:.4f} m) of object {i}")
    return a


def object_config(cfg: SimConfig, row) -> SimConfig:
    """The single-block config of one object row [7]: `cfg` with the row's size, mass and friction."""
    hx, hy, hz, _, _, mu, m = (float(v) for v in row)
    return cfg.replace(block=dict(size=(2 * hx, 2 * hy, 2 * hz), mass=m, friction=mu), family=None)


def sample_extents(cfg: SimConfig, rng: np.random.Generator, n: int) -> np.ndarray:
    """Full extents [n, 3] of n family objects (in range, or held out: outside on some axis)."""
    fam = cfg.family
    lo, hi = np.asarray(fam.size_min), np.asarray(fam.size_max)
    if not fam.heldout:
        return rng.uniform(lo, hi, (n, 3))
    wlo, whi = np.asarray(fam.heldout_min), np.asarray(fam.heldout_max)
    out = np.empty((0, 3))
    while len(out) < n:
        cand = rng.uniform(wlo, whi, (4 * n, 3))
        outside = np.any((cand < lo) | (cand > hi), axis=1)
        out = np.concatenate([out, cand[outside]])
    return out[:n]


def sample_objects(cfg: SimConfig, n: int, seed) -> np.ndarray:
    """Rows [n, 7] of n objects: the family's (extents, COM, friction, mass) or, without a family,
    `cfg.block` with a COM uniform in its footprint; with a shape family, shape rows
    [n, SHAPE_ROW_DIM] (`sim.shapes.sample_shapes`). Seeded by `seed` alone (an int >= 0 or a
    sequence of them)."""
    if cfg.shapes is not None:  # extruded polygons: shape rows (`sim.shapes`)
        return sim_shapes.sample_shapes(cfg, n, seed)
    rng = np.random.default_rng([*np.atleast_1d(np.asarray(seed, np.int64)).tolist(), 0x0B1EC7])
    if cfg.family is None:
        half = np.broadcast_to(np.asarray(cfg.block.half), (n, 3))
        dyn = np.broadcast_to(np.array([cfg.block.friction, cfg.block.mass]), (n, 2))
    else:
        half = 0.5 * sample_extents(cfg, rng, n)
        fam = cfg.family
        dyn = np.stack([rng.uniform(*fam.friction, n), rng.uniform(*fam.mass, n)], axis=1)
    com = rng.uniform(-1.0, 1.0, (n, 2)) * half[:, :2]
    return np.concatenate([half, com, dyn], axis=1)


def family_extremes(cfg: SimConfig, com_fraction=(0.3, -0.25)) -> dict[str, np.ndarray]:
    """Object rows [7] at the family's extremes: smallest, largest, lightest, heaviest, lowest and
    highest friction; each with one value at its bound, the rest mid-range, and its COM at
    `com_fraction` of its half extents (the physics tests and `sim.convergence --preset`)."""
    f = cfg.family
    if f is None:
        raise ConfigError("family_extremes needs a config with a family (e.g. preset('box_family'))")
    mid_mu, mid_m = sum(f.friction) / 2, sum(f.mass) / 2

    def row(size=f.mid_size, mu=mid_mu, m=mid_m):
        half = np.asarray(size, np.float64) / 2
        return np.array([*half, *(np.asarray(com_fraction) * half[:2]), mu, m])

    return {
        "smallest": row(size=f.size_min), "largest": row(size=f.size_max),
        "lightest": row(m=f.mass[0]), "heaviest": row(m=f.mass[1]),
        "lowest_friction": row(mu=f.friction[0]), "highest_friction": row(mu=f.friction[1]),
    }


def hidden_prior_box(cfg: SimConfig, half_extents) -> tuple[np.ndarray, np.ndarray]:
    """(lo [H], hi [H]) of the uniform prior over the hidden values of an object with these half
    extents [3]: the COM in its footprint, then (friction, mass) in the family's ranges (H = 4), or
    only the COM without a family (H = 2)."""
    hx, hy = float(half_extents[0]), float(half_extents[1])
    lo, hi = [-hx, -hy], [hx, hy]
    if cfg.family is not None:
        lo += [cfg.family.friction[0], cfg.family.mass[0]]
        hi += [cfg.family.friction[1], cfg.family.mass[1]]
    return np.asarray(lo), np.asarray(hi)
