"""Flat objects of any footprint: extruded polygons with a hidden mass distribution (issue 28).

A shape is a simple polygon (3-8 vertices, convex or not: the L and T brackets are not) extruded
to a height. Its *object frame* has its origin at the footprint's area centroid (the reference
point a push line runs through, and the COM a planner that assumes a uniform object uses) and
its vertices counter-clockwise. Non-convex outlines are split into convex parts (ear clipping,
then Hertel-Mehlhorn merging), each a convex mesh in the MJCF (`sim.model.shape_mjcf`); MuJoCo C
and MJX both collide convex meshes with the table plane and the capsule pusher.

A *shape row* [SHAPE_ROW_DIM] = [22] is what the engines, datasets and planners pass around:

    (n, x_0, y_0, ..., x_7, y_7, hz, com_x, com_y, friction, mass)

  * n: the number of outline vertices (3-8), as a float; vertices i >= n are zero padding;
  * (x_i, y_i) [m]: the outline, counter-clockwise, object frame (origin at the area centroid);
  * hz [m]: half the height. These 18 values are observable (`SHAPE_PROPERTIES`);
  * com_x, com_y [m]: the COM in the object frame, anywhere inside the footprint's material;
  * friction (block-table) and mass [kg]. These four are hidden (`SHAPE_HIDDEN`).

Push geometry (`push_entry`, `offset_range`): a push at relative angle r (direction
u = (cos r, sin r) in the object frame) with offset c runs along the line c n + s u,
n = (-sin r, cos r). The contact is where that line first meets the outline; a line that misses
it (c outside `offset_range`) is refused. The pusher starts where its disk (radius + standoff)
first touches the footprint along the line, so every push pushes for the whole duration.

A user's object is a JSON file (`load_shape`): {"vertices": [[x, y], ...] in metres,
"height": metres, optional "com": [x, y] in the same frame as the vertices (the oracle's),
optional "friction", "mass"}. Vertices are re-expressed in the object frame (centred, CCW).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os

import numpy as np

from sim.config import ConfigError

SHAPE_VERTICES = 8  # most outline vertices a shape row holds
MIN_VERTICES = 3
SHAPE_ROW_DIM = 2 + 2 * SHAPE_VERTICES + 4  # 22
SHAPE_PROPERTIES = slice(0, 2 + 2 * SHAPE_VERTICES)  # n, vertices, hz: observable
SHAPE_PROPERTY_DIM = 2 + 2 * SHAPE_VERTICES
_HZ = 1 + 2 * SHAPE_VERTICES
SHAPE_COM = slice(_HZ + 1, _HZ + 3)
SHAPE_DYNAMICS = slice(_HZ + 3, _HZ + 5)
SHAPE_HIDDEN = slice(_HZ + 1, _HZ + 5)
SHAPE_CLASSES = ("convex", "L", "T")
TIP_WIDTH = 0.08  # [m]: family objects narrower than this are scaled flatter (`sample_shapes`)
_EPS = 1e-9


# ------------------------------------------------------------------------------ polygon geometry


def signed_area(v) -> float:
    """Signed area of a polygon v [n, 2] (positive counter-clockwise) [m^2]."""
    v = np.asarray(v, np.float64)
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def centroid(v) -> np.ndarray:
    """Area centroid [2] of a simple polygon v [n, 2]."""
    v = np.asarray(v, np.float64)
    x, y = v[:, 0], v[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    a = 0.5 * np.sum(cross)
    return np.array([np.sum((x + x1) * cross), np.sum((y + y1) * cross)]) / (6.0 * a)


def second_moments(v) -> tuple[float, float, float]:
    """(int y^2 dA, int x^2 dA, int x y dA) of a simple CCW polygon v [n, 2] about the origin."""
    v = np.asarray(v, np.float64)
    x, y = v[:, 0], v[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    c = x * y1 - x1 * y
    iyy_ = np.sum(c * (y * y + y * y1 + y1 * y1)) / 12.0  # int y^2
    ixx_ = np.sum(c * (x * x + x * x1 + x1 * x1)) / 12.0  # int x^2
    ixy_ = np.sum(c * (x * y1 + 2 * x * y + 2 * x1 * y1 + x1 * y)) / 24.0
    return float(iyy_), float(ixx_), float(ixy_)


def _cross(o, a, b):
    return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (b[..., 0] - o[..., 0])


def _segments_intersect(p1, p2, q1, q2) -> bool:
    d1, d2 = _cross(q1, q2, p1), _cross(q1, q2, p2)
    d3, d4 = _cross(p1, p2, q1), _cross(p1, p2, q2)
    if ((d1 > _EPS and d2 < -_EPS) or (d1 < -_EPS and d2 > _EPS)) and \
            ((d3 > _EPS and d4 < -_EPS) or (d3 < -_EPS and d4 > _EPS)):
        return True

    def on(a, b, p, d):
        return abs(d) <= _EPS and min(a[0], b[0]) - _EPS <= p[0] <= max(a[0], b[0]) + _EPS and \
            min(a[1], b[1]) - _EPS <= p[1] <= max(a[1], b[1]) + _EPS

    return on(q1, q2, p1, d1) or on(q1, q2, p2, d2) or on(p1, p2, q1, d3) or on(p1, p2, q2, d4)


def is_simple(v) -> bool:
    """Whether the closed polygon v [n, 2] has no self-intersection (non-adjacent edges never meet)
    and no repeated vertex."""
    v = np.asarray(v, np.float64)
    n = len(v)
    for i in range(n):
        for j in range(i + 1, n):
            if np.allclose(v[i], v[j], atol=1e-7):
                return False
            if j == i + 1 or (i == 0 and j == n - 1):
                continue
            if _segments_intersect(v[i], v[(i + 1) % n], v[j], v[(j + 1) % n]):
                return False
    return True


def is_convex(v) -> bool:
    """Whether the CCW polygon v [n, 2] is convex (every turn left)."""
    v = np.asarray(v, np.float64)
    return bool(np.all(_cross(v, np.roll(v, -1, axis=0), np.roll(v, -2, axis=0)) > -1e-12))


def _point_in_triangle(p, a, b, c) -> bool:
    return _cross(a, b, p) > _EPS and _cross(b, c, p) > _EPS and _cross(c, a, p) > _EPS


def triangulate(v) -> list[tuple[int, int, int]]:
    """Ear-clipping triangulation of a simple CCW polygon v [n, 2]: n - 2 index triples."""
    v = np.asarray(v, np.float64)
    idx = list(range(len(v)))
    tris = []
    while len(idx) > 3:
        for k in range(len(idx)):
            i, j, l = idx[k - 1], idx[k], idx[(k + 1) % len(idx)]
            if _cross(v[i], v[j], v[l]) <= _EPS:
                continue  # reflex or flat: not an ear
            if any(_point_in_triangle(v[m], v[i], v[j], v[l]) for m in idx if m not in (i, j, l)):
                continue
            tris.append((i, j, l))
            idx.pop(k)
            break
        else:
            raise ConfigError("triangulate: polygon is not simple and counter-clockwise")
    tris.append(tuple(idx))
    return tris


def drop_collinear(v, tol: float = 1e-9) -> np.ndarray:
    """The polygon v [n, 2] without vertices that lie on the segment between their neighbours."""
    v = np.asarray(v, np.float64)
    keep = np.abs(_cross(np.roll(v, 1, axis=0), v, np.roll(v, -1, axis=0))) > tol
    return v[keep]


def _diagonal_ok(v, idx: tuple[int, ...], a: int, b: int) -> bool:
    """Whether the chord between positions a and b of the sub-polygon idx lies inside it."""
    pa, pb = v[idx[a]], v[idx[b]]
    m = len(idx)
    for k in range(m):
        q1, q2 = v[idx[k]], v[idx[(k + 1) % m]]
        if idx[a] in (idx[k], idx[(k + 1) % m]) or idx[b] in (idx[k], idx[(k + 1) % m]):
            continue
        if _segments_intersect(pa, pb, q1, q2):
            return False
    sub = v[list(idx)]
    return bool(contains(sub, 0.5 * (pa + pb))) and boundary_distance(sub, 0.5 * (pa + pb)) > 1e-9


def convex_parts(v) -> list[np.ndarray]:
    """Convex pieces [[m_k, 2], ...] whose union is the simple CCW polygon v [n, 2]: v itself if
    convex, else the fewest pieces cut along diagonals (exhaustive over the diagonals, which is
    cheap at <= 8 vertices; an L or a T gives 2). Collinear vertices are dropped from each piece,
    and the pieces are ordered by vertex count, largest first (`signature`)."""
    v = np.asarray(v, np.float64)

    @functools.lru_cache(maxsize=None)
    def best(idx: tuple[int, ...]) -> tuple[tuple[int, ...], ...]:
        if is_convex(v[list(idx)]):
            return (idx,)
        found = None
        m = len(idx)
        for a in range(m):
            for b in range(a + 2, m):
                if a == 0 and b == m - 1:
                    continue
                if not _diagonal_ok(v, idx, a, b):
                    continue
                left, right = idx[a:b + 1], idx[b:] + idx[:a + 1]
                cand = best(left) + best(right)
                if found is None or len(cand) < len(found):
                    found = cand
        if found is None:
            raise ConfigError("convex_parts: polygon is not simple and counter-clockwise")
        return found

    parts = [drop_collinear(v[list(p)]) for p in best(tuple(range(len(v))))]
    return sorted(parts, key=len, reverse=True)


def contains(v, points) -> np.ndarray:
    """Whether points [..., 2] lie inside (or on) the polygon v [n, 2] (even-odd rule) -> [...]."""
    v = np.asarray(v, np.float64)
    p = np.asarray(points, np.float64)
    x, y = p[..., 0, None], p[..., 1, None]
    x0, y0 = v[:, 0], v[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xi = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    inside = np.sum(crosses & (x < xi), axis=-1) % 2 == 1
    return inside | (boundary_distance(v, p) < 1e-9)


def boundary_distance(v, points) -> np.ndarray:
    """Distance [...] from points [..., 2] to the polygon's outline v [n, 2]."""
    from sim.tables import segment_distance

    v = np.asarray(v, np.float64)
    return segment_distance(points, v, np.roll(v, -1, axis=0))


def sample_in_polygon(v, rng: np.random.Generator, n: int) -> np.ndarray:
    """n points [n, 2] uniform over the area of the simple CCW polygon v [m, 2]."""
    v = np.asarray(v, np.float64)
    tris = np.array(triangulate(v))
    a, b, c = v[tris[:, 0]], v[tris[:, 1]], v[tris[:, 2]]
    area = 0.5 * np.abs(_cross(a, b, c))
    k = rng.choice(len(tris), size=n, p=area / area.sum())
    r1, r2 = rng.uniform(size=n), rng.uniform(size=n)
    s = np.sqrt(r1)
    return (1 - s)[:, None] * a[k] + (s * (1 - r2))[:, None] * b[k] + (s * r2)[:, None] * c[k]


def sample_com(v, rng: np.random.Generator, n: int, margin: float = 0.0, tries: int = 32) -> np.ndarray | None:
    """n points [n, 2] uniform over the material of the CCW polygon v [m, 2] at least ``margin`` [m]
    from its outline (rejection, batches of 64 candidates; `sample_in_polygon` itself, draw for
    draw, when ``margin`` is 0). None when ``tries`` batches find fewer than n: the outline has no
    such room, or only a sliver of it."""
    if margin <= 0:
        return sample_in_polygon(v, rng, n)
    found = np.empty((0, 2))
    for _ in range(tries):
        c = sample_in_polygon(v, rng, 64)
        found = np.concatenate([found, c[boundary_distance(v, c) >= margin]])
        if len(found) >= n:
            return found[:n]
    return None


def min_width(v) -> float:
    """The least width [m] of the polygon v [n, 2] over all directions (its convex hull's, taken
    over 180 directions)."""
    a = np.linspace(0.0, math.pi, 180, endpoint=False)
    proj = np.asarray(v, np.float64) @ np.stack([np.cos(a), np.sin(a)])
    return float(np.min(proj.max(axis=0) - proj.min(axis=0)))


def diameter(v) -> float:
    """Largest distance between two vertices of v [n, 2] [m] (the shape's size "across")."""
    v = np.asarray(v, np.float64)
    d = v[:, None] - v[None]
    return float(np.sqrt(np.max(np.sum(d * d, axis=-1))))


def push_frame(rel_angle):
    """(u [..., 2], n [..., 2]): push direction and its left normal in the object frame."""
    c, s = np.cos(rel_angle), np.sin(rel_angle)
    return np.stack([c, s], -1), np.stack([-s, c], -1)


def offset_range(v, rel_angle) -> tuple[np.ndarray, np.ndarray]:
    """(lo [...], hi [...]): the offsets whose push lines meet the footprint v [n, 2] at relative
    angle(s) `rel_angle` [...]: the footprint's extent along n (every line in it meets a connected
    footprint). For a box this is +-`sim.push.offset_bound`."""
    _, n = push_frame(np.asarray(rel_angle, np.float64))
    proj = np.asarray(v, np.float64) @ n[..., None]  # [..., m, 1]
    return proj[..., 0].min(axis=-1), proj[..., 0].max(axis=-1)


def push_entry(v, rel_angle: float, offset: float) -> float:
    """Signed position s along u where the line offset n + s u first meets the outline v [n, 2]
    (NaN where it misses)."""
    v = np.asarray(v, np.float64)
    u, n = push_frame(float(rel_angle))
    p = offset * n
    a, b = v, np.roll(v, -1, axis=0)
    # solve p + s u = a + t (b - a), t in [0, 1]
    e = b - a
    den = u[0] * (-e[:, 1]) - u[1] * (-e[:, 0])
    w = a - p
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (w[:, 0] * (-e[:, 1]) - w[:, 1] * (-e[:, 0])) / den
        t = (u[0] * w[:, 1] - u[1] * w[:, 0]) / den
    ok = np.isfinite(s) & (t >= -1e-12) & (t <= 1 + 1e-12)
    return float(np.min(s[ok])) if np.any(ok) else float("nan")


def disk_contact_s(v, rel_angle: float, offset: float, rho: float) -> float:
    """The smallest s at which a disk of radius rho centred on the line offset n + s u touches the
    polygon v [n, 2] (the pusher's first touch when it comes from s = -inf); NaN if it never does."""
    v = np.asarray(v, np.float64)
    u, n = push_frame(float(rel_angle))
    p = offset * n
    best = math.inf
    # vertices: |p + s u - q| = rho, the smaller root
    w = v - p
    along = w @ u
    perp2 = np.sum(w * w, axis=1) - along ** 2
    ok = perp2 <= rho * rho
    if np.any(ok):
        best = min(best, float(np.min(along[ok] - np.sqrt(rho * rho - perp2[ok]))))
    # edge interiors: the line's distance to the edge's line equals rho with the foot inside it
    a, b = v, np.roll(v, -1, axis=0)
    for ai, bi in zip(a, b):
        e = bi - ai
        length = float(np.hypot(*e))
        nrm = np.array([e[1], -e[0]]) / length  # outward normal of a CCW edge
        den = float(u @ nrm)
        if den >= -1e-12:
            continue  # the disk only reaches an edge it moves towards
        # signed distance of the disk centre from the edge's line: (p + s u - a) . nrm = rho
        s = (rho - (p - ai) @ nrm) / den
        foot = p + s * u - rho * nrm
        t = (foot - ai) @ e / (length * length)
        if -1e-12 <= t <= 1 + 1e-12:
            best = min(best, float(s))
    return best if math.isfinite(best) else float("nan")


def paddle_contact_s(v, rel_angle: float, offset: float, half_width: float, rho: float) -> float:
    """The smallest s at which a flat paddle centred on the line offset n + s u, its face square to
    u, ``half_width`` to each side along n and ``rho`` ahead of its centre along u, touches the
    polygon v [n, 2] (the paddle's first touch coming from s = -inf); NaN if its strip misses it.

    The rearmost point of the polygon inside the strip |p . n - offset| <= half_width is a vertex in
    the strip or where an edge crosses the strip's side (convex or not)."""
    v = np.asarray(v, np.float64)
    u, n = push_frame(float(rel_angle))
    across, along = v @ n - offset, v @ u
    cands = list(along[np.abs(across) <= half_width + 1e-12])
    a_n, b_n, a_u, b_u = across, np.roll(across, -1), along, np.roll(along, -1)
    for side in (-half_width, half_width):
        cross = (a_n - side) * (b_n - side) < 0
        t = (side - a_n[cross]) / (b_n[cross] - a_n[cross])
        cands.extend(a_u[cross] + t * (b_u[cross] - a_u[cross]))
    return float(min(cands)) - rho if cands else float("nan")


# --------------------------------------------------------------------------------------- shapes


@dataclasses.dataclass(frozen=True)
class Shape:
    """An extruded simple polygon in its object frame (origin at the area centroid, CCW).

    vertices: ((x, y), ...) [n, 2] m, 3 <= n <= SHAPE_VERTICES; height [m] (full).
    """

    vertices: tuple[tuple[float, float], ...]
    height: float

    @property
    def array(self) -> np.ndarray:
        return np.asarray(self.vertices, np.float64)

    @property
    def hz(self) -> float:
        return 0.5 * self.height

    @property
    def area(self) -> float:
        return signed_area(self.array)

    @property
    def diameter(self) -> float:
        return diameter(self.array)

    def parts(self) -> list[np.ndarray]:
        return convex_parts(self.array)

    def row(self, com=(0.0, 0.0), friction: float = 0.5, mass: float = 0.2) -> np.ndarray:
        """The shape row [SHAPE_ROW_DIM] of this shape with a COM [2], friction and mass."""
        out = np.zeros(SHAPE_ROW_DIM)
        v = self.array
        out[0] = len(v)
        out[1:1 + 2 * len(v)] = v.reshape(-1)
        out[_HZ] = self.hz
        out[SHAPE_COM] = com
        out[SHAPE_DYNAMICS] = (friction, mass)
        return out


def canonical(vertices, height: float, where: str = "shape") -> tuple[Shape, np.ndarray]:
    """The `Shape` of an outline [n, 2] in any frame and orientation, and the translation [2] that
    was subtracted (its area centroid in the given frame). ConfigError names what is wrong: fewer
    than 3 or more than SHAPE_VERTICES vertices, non-finite values, self-intersection, no area, a
    height <= 0."""
    try:
        v = np.asarray(vertices, np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: vertices must be a list of [x, y] pairs in metres") from None
    if v.ndim != 2 or v.shape[1] != 2:
        raise ConfigError(f"{where}: vertices must be a list of [x, y] pairs, got shape {v.shape}")
    if not MIN_VERTICES <= len(v) <= SHAPE_VERTICES:
        raise ConfigError(f"{where}: vertices must number {MIN_VERTICES} to {SHAPE_VERTICES}, got {len(v)}")
    if not np.all(np.isfinite(v)):
        raise ConfigError(f"{where}: vertices must be finite, got {v[~np.isfinite(v).all(1)][0].tolist()}")
    try:
        h = float(height)
    except (TypeError, ValueError):
        raise ConfigError(f"{where}: height must be a number in metres, got {height!r}") from None
    if not (math.isfinite(h) and h > 0):
        raise ConfigError(f"{where}: height must be a positive finite number of metres, got {height!r}")
    if not is_simple(v):
        raise ConfigError(f"{where}: vertices are self-intersecting (edges cross or a vertex repeats)")
    a = signed_area(v)
    if abs(a) < 1e-8:
        raise ConfigError(f"{where}: vertices enclose no area ({abs(a):.3g} m^2)")
    if a < 0:
        v = v[::-1]
    c = centroid(v)
    return Shape(tuple(map(tuple, (v - c).tolist())), h), c


def shape_from_row(row) -> Shape:
    """The `Shape` of a shape row [SHAPE_ROW_DIM] (or its first SHAPE_PROPERTY_DIM values)."""
    row = np.asarray(row, np.float64)
    n = int(round(row[0]))
    return Shape(tuple(map(tuple, row[1:1 + 2 * n].reshape(n, 2).tolist())), 2.0 * float(row[_HZ]))


def row_vertices(row) -> np.ndarray:
    """The outline [n, 2] of a shape row."""
    row = np.asarray(row, np.float64)
    n = int(round(row[0]))
    return row[1:1 + 2 * n].reshape(n, 2)


def row_hz(rows) -> np.ndarray:
    """Half heights [...] of shape rows [..., SHAPE_ROW_DIM]."""
    return np.asarray(rows)[..., _HZ]


def signature(row) -> tuple[int, ...]:
    """The vertex counts of a shape row's convex parts: rows with equal signatures compile to MJX
    models of one structure (one jitted push, vmapped over their geometry). Cached per outline
    (every push of an object asks)."""
    return _signature(tuple(float(v) for v in np.asarray(row, np.float64)[SHAPE_PROPERTIES]))


@functools.lru_cache(maxsize=4096)
def _signature(properties: tuple[float, ...]) -> tuple[int, ...]:
    return tuple(len(p) for p in shape_from_row(properties).parts())


def by_structure(rows) -> dict[tuple[int, ...], list[int]]:
    """The indices of shape rows [B, 22] grouped by `signature`, in order of first appearance."""
    groups: dict[tuple[int, ...], list[int]] = {}
    for i, r in enumerate(rows):
        groups.setdefault(signature(r), []).append(i)
    return groups


def check_shape_rows(rows, where: str = "objects") -> np.ndarray:
    """Shape rows as float64 [B, SHAPE_ROW_DIM]; ConfigError names the first bad field: a vertex
    count outside 3-8, a non-finite value, hz, friction or mass <= 0, a COM outside the material."""
    a = np.asarray(rows, np.float64)
    if a.ndim != 2 or a.shape[1] != SHAPE_ROW_DIM:
        raise ConfigError(f"{where} must be [B, {SHAPE_ROW_DIM}] shape rows, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        i, j = np.argwhere(~np.isfinite(a))[0]
        raise ConfigError(f"{where}: object {i} has a non-finite value in column {j}")
    n = a[:, 0]
    bad = (n != np.round(n)) | (n < MIN_VERTICES) | (n > SHAPE_VERTICES)
    if np.any(bad):
        raise ConfigError(f"{where}: vertex count must be an integer 3-8, got {n[bad][0]}")
    for col, name in ((_HZ, "hz"), (_HZ + 3, "friction"), (_HZ + 4, "mass")):
        if np.any(a[:, col] <= 0):
            raise ConfigError(f"{where}: {name} must be positive, got {a[a[:, col] <= 0, col][0]}")
    for i, r in enumerate(a):
        v = row_vertices(r)
        if not contains(v, r[SHAPE_COM]):
            raise ConfigError(f"{where}: COM {r[SHAPE_COM].round(4).tolist()} m lies outside the footprint of object {i}")
    return a


def is_shape_rows(objects) -> bool:
    """Whether an object array [B, D] holds shape rows (D = SHAPE_ROW_DIM) rather than box rows."""
    return np.shape(objects)[-1] == SHAPE_ROW_DIM


def shape_inertia(shape: Shape, mass: float) -> tuple[float, float, float, float, float, float]:
    """Full inertia (ixx, iyy, izz, ixy, ixz, iyz) [kg m^2] of the uniform prism about its centroid
    (the object frame's origin); the shapes' MJCF places it at the hidden COM, as the box's
    diagonal inertia is (`sim.model.block_inertia`): a uniform body with a shifted mass centre."""
    v = shape.array
    a = signed_area(v)
    syy, sxx, sxy = second_moments(v)
    rho = mass / a
    h2 = shape.height ** 2 / 12.0
    ixx = rho * syy + mass * h2
    iyy = rho * sxx + mass * h2
    izz = rho * (sxx + syy)
    return ixx, iyy, izz, -rho * sxy, 0.0, 0.0


# ------------------------------------------------------------------------------- user's objects


@dataclasses.dataclass(frozen=True)
class ShapeObject:
    """A user's object: its shape and the optional hidden values a file gives (the oracle's)."""

    shape: Shape
    com: tuple[float, float] | None = None  # object frame [m]
    friction: float | None = None
    mass: float | None = None
    source: str = "object"

    def row(self, friction: float = 0.5, mass: float = 0.2) -> np.ndarray:
        """Its shape row, with the file's values where given, else these (the COM then centred)."""
        return self.shape.row(self.com or (0.0, 0.0), self.friction or friction, self.mass or mass)


def parse_shape(d, source: str = "object", max_size: float | None = None) -> ShapeObject:
    """A `ShapeObject` from a dict; ConfigError in one line naming the field (and `source`)."""
    if not isinstance(d, dict):
        raise ConfigError(f"{source}: an object file must hold a JSON object, got {type(d).__name__}")
    unknown = set(d) - {"vertices", "height", "com", "friction", "mass", "name"}
    if unknown:
        raise ConfigError(f"{source}: unknown field(s) {sorted(unknown)}")
    for field in ("vertices", "height"):
        if field not in d:
            raise ConfigError(f"{source}: missing field '{field}'")
    shape, shift = canonical(d["vertices"], d["height"], where=f"{source}: field 'vertices'/'height'")
    if max_size is not None and shape.diameter > max_size:
        raise ConfigError(f"{source}: field 'vertices' spans {shape.diameter:.3f} m, larger than the table "
                          f"({max_size:.3f} m)")
    com = None
    if d.get("com") is not None:
        try:
            c = np.asarray(d["com"], np.float64)
        except (TypeError, ValueError):
            raise ConfigError(f"{source}: field 'com' must be [x, y] in metres") from None
        if c.shape != (2,) or not np.all(np.isfinite(c)):
            raise ConfigError(f"{source}: field 'com' must be two finite numbers [x, y], got {d['com']!r}")
        c = c - shift
        if not contains(shape.array, c):
            raise ConfigError(f"{source}: field 'com' {np.asarray(d['com']).tolist()} lies outside the footprint")
        com = (float(c[0]), float(c[1]))
    out = {}
    for field in ("friction", "mass"):
        if d.get(field) is not None:
            val = d[field]
            if isinstance(val, bool) or not isinstance(val, (int, float)) or not math.isfinite(val) or val <= 0:
                raise ConfigError(f"{source}: field '{field}' must be a positive number, got {val!r}")
            out[field] = float(val)
    return ShapeObject(shape, com, source=source, **out)


def load_shape(path: str | os.PathLike, max_size: float | None = None) -> ShapeObject:
    """A user's object file (module docstring); ConfigError in one line naming the bad field.
    `max_size`: refuse shapes wider than this [m] (e.g. `table_size(table)`)."""
    path = os.fspath(path)
    return parse_shape(read_object_file(path), source=path, max_size=max_size)


def read_object_file(path: str | os.PathLike) -> object:
    """The JSON content of a user's object file, unchecked (`parse_shape` checks it); ConfigError in
    one line when it cannot be read or is not JSON."""
    path = os.fspath(path)
    try:
        with open(path) as f:
            return json.load(f)
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the object file ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None


def object_row(obj: ShapeObject, cfg, seed) -> np.ndarray:
    """A user's object as a shape row [SHAPE_ROW_DIM], its hidden values the file's where it gives
    them, else the family's draw (`cfg.shapes`): the COM uniform over the material at least
    ``com_margin`` inside the outline (anywhere in it for an outline without such room), friction
    and mass uniform in the family's ranges. Seeded by `seed` (an int >= 0 or a sequence of them);
    all three are drawn whatever the file gives, so giving one leaves the others' draws as they were."""
    fam = cfg.shapes
    if fam is None:
        raise ConfigError("a user's object needs a config with a shape family (the shape models' own)")
    rng = np.random.default_rng([*np.atleast_1d(np.asarray(seed, np.int64)).tolist(), 0x5A10])
    com = sample_com(obj.shape.array, rng, 1, fam.com_margin)
    com = sample_in_polygon(obj.shape.array, rng, 1)[0] if com is None else com[0]
    friction, mass = rng.uniform(*fam.friction), rng.uniform(*fam.mass)
    return obj.shape.row(com if obj.com is None else obj.com, obj.friction or friction, obj.mass or mass)


def table_size(table) -> float:
    """The smaller side of a table's bounding box [m]: an object wider than it cannot be placed."""
    x0, y0, x1, y1 = table.bounds
    return float(min(x1 - x0, y1 - y0))


# --------------------------------------------------------------------------------- the family


def _rotate(v, angle):
    c, s = math.cos(angle), math.sin(angle)
    return v @ np.array([[c, s], [-s, c]])


def sample_outline(cls: str, size: float, rng: np.random.Generator, n_vertices: int | None = None) -> np.ndarray:
    """An outline [n, 2] of class `cls` ('convex', 'L', 'T'), `size` m across (its diameter),
    randomly rotated; not yet centred.

    convex: 3-8 vertices on an ellipse of aspect 0.5-1, each central gap at least 0.35 of the
    even one (no slivers, no near-flat vertices that a convex hull would drop). L: a rectangle with
    one corner cut away, arms 30-60% of the sides. T: a bar and a stem, each 25-50% thick.
    """
    if cls == "convex":
        n = int(rng.integers(MIN_VERTICES, SHAPE_VERTICES + 1)) if n_vertices is None else n_vertices
        gap = 2 * math.pi / n
        raw = rng.dirichlet(np.ones(n)) * 2 * math.pi * (1 - 0.35) + 0.35 * gap
        ang = np.cumsum(raw)
        v = np.stack([np.cos(ang), rng.uniform(0.5, 1.0) * np.sin(ang)], axis=1)
    elif cls == "L":
        w, h = 1.0, rng.uniform(0.6, 1.0)
        a, b = rng.uniform(0.3, 0.6) * w, rng.uniform(0.3, 0.6) * h  # arm thicknesses
        v = np.array([[0, 0], [w, 0], [w, b], [a, b], [a, h], [0, h]], np.float64)
    elif cls == "T":
        w, h = 1.0, rng.uniform(0.6, 1.0)
        t, s = rng.uniform(0.25, 0.5) * h, rng.uniform(0.25, 0.5) * w  # bar and stem thickness
        x0, x1 = (w - s) / 2, (w + s) / 2
        v = np.array([[x0, 0], [x1, 0], [x1, h - t], [w, h - t], [w, h], [0, h], [0, h - t], [x0, h - t]],
                     np.float64)
    else:
        raise ConfigError(f"unknown shape class {cls!r}; choose from {SHAPE_CLASSES}")
    v = _rotate(v, rng.uniform(0, 2 * math.pi))
    return v * (size / diameter(v))


def sample_shapes(cfg, n: int, seed, per_shape: int = 1) -> np.ndarray:
    """Shape rows [n, SHAPE_ROW_DIM] of n objects of `cfg.shapes` (a `ShapeFamilyConfig`): class,
    size, rotation, height, a COM uniform over the footprint, friction and mass (that class's
    docstring). Seeded by `seed` alone (an int >= 0 or a sequence of them).

    ``per_shape`` k > 1: every outline is drawn once for k consecutive objects, each with its own
    COM, friction and mass (training data: a model that could tell an object by its outline could
    otherwise learn the outline's hidden values by heart, which a new object does not share).
    """
    fam = cfg.shapes
    if fam is None:
        raise ConfigError("sample_shapes needs a config with a shape family (e.g. preset('shape_family'))")
    if per_shape < 1:
        raise ConfigError(f"per_shape must be >= 1, got {per_shape}")
    seeds = np.atleast_1d(np.asarray(seed, np.int64)).tolist()
    if per_shape > 1:
        rng = np.random.default_rng([*seeds, 0x5A0F])  # a stream of its own, apart from the outlines'

        shapes = sample_shapes(cfg, -(-n // per_shape), seed)
        rows = np.repeat(shapes, per_shape, axis=0)[:n]
        for i in range(n):  # each outline has room for the family's COMs (it was drawn with one)
            rows[i, SHAPE_COM] = sample_com(row_vertices(rows[i]), rng, 1, fam.com_margin)[0]
            rows[i, SHAPE_DYNAMICS] = (rng.uniform(*fam.friction), rng.uniform(*fam.mass))
        return rows
    rng = np.random.default_rng([*seeds, 0x5A0E])
    rows = np.empty((n, SHAPE_ROW_DIM))
    for i in range(n):
        com = None
        while com is None:  # an outline with no room for a COM `com_margin` inside is drawn again
            cls, size = rng.choice(fam.classes), rng.uniform(*fam.size)
            if fam.heldout:
                if fam.heldout_classes and (i % 2 == 0 or fam.heldout_size == fam.size):
                    cls = rng.choice(fam.heldout_classes)
                else:
                    size = rng.uniform(*fam.heldout_size)
            outline = sample_outline(str(cls), size, rng)
            # narrow objects are made flatter, so that a COM near an edge does not tip them at rest:
            # the height scales with the outline's least width below TIP_WIDTH
            height = rng.uniform(*fam.height) * min(1.0, min_width(outline) / TIP_WIDTH)
            shape, _ = canonical(outline, height)
            com = sample_com(shape.array, rng, 1, fam.com_margin)
        rows[i] = shape.row(com[0], rng.uniform(*fam.friction), rng.uniform(*fam.mass))
    return rows


# ---------------------------------------------------------------------- priors and symmetry


def hidden_prior(cfg, properties, rng: np.random.Generator, n: int) -> np.ndarray:
    """n hidden vectors [n, 4] (COM, friction, mass) from the uniform prior of a shape with these
    observable properties [SHAPE_PROPERTY_DIM] (or its whole row): the COM uniform over the
    footprint's material at least `cfg.shapes.com_margin` inside the outline (the whole material
    for an outline without such room, a user's thin object), friction and mass uniform in
    `cfg.shapes`' ranges (PFT-DPW's particles, and the context study's)."""
    fam = cfg.shapes
    v = row_vertices(properties)
    com = sample_com(v, rng, n, fam.com_margin)
    if com is None:
        com = sample_in_polygon(v, rng, n)
    dyn = np.stack([rng.uniform(*fam.friction, n), rng.uniform(*fam.mass, n)], axis=1)
    return np.concatenate([com, dyn], axis=1)


def prior_middle(cfg) -> np.ndarray:
    """[4] the centred planner's hidden vector for a shape: the COM at the area centroid (the
    object frame's origin), friction and mass at the middle of `cfg.shapes`' ranges."""
    fam = cfg.shapes
    return np.array([0.0, 0.0, 0.5 * sum(fam.friction), 0.5 * sum(fam.mass)])


def yaw_period(row) -> float:
    """The period [rad] a shape's yaw counts modulo for a pose goal: 2 pi / k for the largest k
    (<= n) rotations by 2 pi / k that map its outline onto itself (a square: 90 degrees), 2 pi for
    an outline without rotational symmetry (every sampled family shape, almost surely)."""
    v = row_vertices(row)
    scale = max(diameter(v), 1e-9)
    for k in range(len(v), 1, -1):
        w = _rotate(v, -2 * math.pi / k)
        d = np.sqrt(np.sum((w[:, None] - v[None]) ** 2, axis=-1)).min(axis=1)
        if np.all(d < 1e-6 * scale):
            return 2 * math.pi / k
    return 2 * math.pi
