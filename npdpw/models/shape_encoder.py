"""An order-free encoding of an extruded polygon's observable properties.

For a polygon object (an outline of up to V vertices, extruded to a height) the observable
properties x are the flat vector [2V + 2]::

    (n, x_0, y_0, x_1, y_1, ..., x_{V-1}, y_{V-1}, hz)

  n        the number of outline vertices (3..V, stored as a float; rounded and clipped to [3, V]),
  x_i, y_i [m] the outline, counter-clockwise, in the object frame (origin at the footprint's area
           centroid); the entries of i >= n are padding and may hold anything (NaN included),
  hz       [m] half the height.

The vertex list may start at any vertex: `ShapeEncoder` gives the same embedding (up to float
rounding of a mean over a reordered set) for every cyclic shift of it, because it reads the polygon
as the SET of its directed edges e_i = (v_i, v_{i+1 mod n}), each with the previous edge's
direction, and pools over that set with a masked mean and max. It is not rotation invariant, and
must not be: the push angles are relative to the object frame.

Per edge token i < n (`edge_tokens`, EDGE_FEATURES = 11 numbers), lengths in units of
LENGTH_SCALE = 0.05 m (the size of the objects: 5-15 cm across, so coordinates are O(1)):

  v_i / L, v_{i+1} / L                   [4] the edge's end points,
  |e_i| / L                              [1] its length,
  outward unit normal (dy, -dx) / |e_i|  [2] (counter-clockwise outline: the outside is on the right),
  (v_i x v_{i+1}) / |e_i| / L            [1] the signed distance of the edge's line from the centroid
                                             (the lever arm of a push on that face),
  (v_i x v_{i+1}) / L^2                  [1] twice the triangle (centroid, v_i, v_{i+1})'s signed area,
  sin, cos of the turn at v_i            [2] from edge i-1 to edge i: sin < 0 at a reflex vertex
                                             (non-convex outlines: L and T shapes).

Tokens i >= n are set to zero before any arithmetic on them and masked out of both poolings, so
padding never reaches the output (or a gradient). Each token goes through an MLP
[11 -> E -> E]; the masked mean and max over the n tokens [2E] are concatenated with 3 global
numbers, (hz - hz_mean) / hz_std, sqrt(area) / L and n / V, and a linear layer maps the [2E + 3]
to the embedding [E]. hz_mean and hz_std are the training set's statistics of the last property
(`FeatureStats.property_mean[-1]`, `property_std[-1]`, which the models pass in); the vertex
coordinates use the fixed LENGTH_SCALE instead of per-slot statistics, which would differ by slot
and so break the cyclic invariance.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from npdpw.models.layers import MLP

LENGTH_SCALE = 0.05  # [m]: vertex coordinates, lengths and areas enter the network in these units
EDGE_FEATURES = 11  # per-token features of `edge_tokens`
GLOBAL_FEATURES = 3  # normalised hz, sqrt(area) / L, n / V
MIN_VERTICES = 3
_EPS = 1e-6  # in units of L: guards divisions by a degenerate (zero-length) edge


def n_properties(vertices: int) -> int:
    """Length of a polygon's properties vector for at most `vertices` outline vertices: 2V + 2."""
    return 2 * vertices + 2


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def split_properties(properties: jax.Array, vertices: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(n [...] int32 clipped to [3, V], outline [..., V, 2] with the padded slots zeroed, hz [...])
    of raw properties [..., 2V + 2]."""
    V = vertices
    if properties.shape[-1] != n_properties(V):
        raise ValueError(f"a polygon with at most {V} vertices has {n_properties(V)} properties "
                         f"(n, x_0, y_0, ..., hz), got {properties.shape[-1]}")
    n = jnp.clip(jnp.round(properties[..., 0]), MIN_VERTICES, V).astype(jnp.int32)
    valid = jnp.arange(V) < n[..., None]  # [..., V]
    verts = properties[..., 1 : 1 + 2 * V].reshape(*properties.shape[:-1], V, 2)
    verts = jnp.where(valid[..., None], verts, 0.0)
    return n, verts, properties[..., -1]


def edge_tokens(properties: jax.Array, vertices: int) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The outline's directed edges as tokens.

    Args:
      properties: [..., 2V + 2] raw polygon properties (see the module docstring).
      vertices: V.
    Returns:
      (tokens [..., V, EDGE_FEATURES] (exactly zero for i >= n), valid [..., V] bool (i < n),
      n [...] int32, area [...] in units of L^2, the shoelace area of the outline).
    """
    V = vertices
    n, verts, _ = split_properties(jnp.asarray(properties, jnp.float32), V)
    verts = verts / jnp.float32(LENGTH_SCALE)
    i = jnp.arange(V)
    valid = i < n[..., None]
    nxt = jnp.where(i + 1 < n[..., None], i + 1, 0)  # [..., V]: i + 1 mod n on the valid slots
    prv = jnp.where(i == 0, n[..., None] - 1, i - 1)

    def gather(idx):
        idx = jnp.broadcast_to(idx[..., None], (*verts.shape[:-1], 2))
        return jnp.take_along_axis(verts, idx, axis=-2)

    p, q, o = verts, gather(nxt), gather(prv)  # start, end, previous vertex [..., V, 2]
    d, d_prev = q - p, p - o
    length = jnp.sqrt(jnp.sum(d * d, axis=-1))
    length_prev = jnp.sqrt(jnp.sum(d_prev * d_prev, axis=-1))
    safe = jnp.maximum(length, _EPS)
    safe_turn = jnp.maximum(length * length_prev, _EPS * _EPS)
    cross = _cross(p, q)
    normal = jnp.stack([d[..., 1], -d[..., 0]], axis=-1) / safe[..., None]
    turn_sin = _cross(d_prev, d) / safe_turn
    turn_cos = jnp.sum(d_prev * d, axis=-1) / safe_turn
    tokens = jnp.concatenate(
        [p, q, length[..., None], normal, (cross / safe)[..., None], cross[..., None],
         turn_sin[..., None], turn_cos[..., None]], axis=-1)
    tokens = jnp.where(valid[..., None], tokens, 0.0)
    area = 0.5 * jnp.sum(jnp.where(valid, cross, 0.0), axis=-1)
    return tokens, valid, n, area


class ShapeEncoder(nnx.Module):
    """Raw polygon properties [..., 2V + 2] -> an embedding [..., E], the same for every cyclic
    shift of the vertex list and whatever the padded slots hold (see the module docstring).

    Pure: jittable and vmappable; any leading shape.
    """

    def __init__(self, vertices: int, embed: int, *, hz_mean: float = 0.0225, hz_std: float = 0.0075,
                 rngs: nnx.Rngs):
        if vertices < MIN_VERTICES or embed < 1:
            raise ValueError(f"ShapeEncoder needs vertices >= {MIN_VERTICES} and embed >= 1, got {vertices}, {embed}")
        self.vertices = vertices
        self.hz_mean, self.hz_std = float(hz_mean), float(hz_std)
        self.token_mlp = MLP([EDGE_FEATURES, embed, embed], rngs=rngs)
        self.out = nnx.Linear(2 * embed + GLOBAL_FEATURES, embed, rngs=rngs)

    def __call__(self, properties: jax.Array) -> jax.Array:
        """properties [..., 2V + 2] raw -> embedding [..., E]."""
        V = self.vertices
        properties = jnp.asarray(properties, jnp.float32)
        tokens, valid, n, area = edge_tokens(properties, V)
        h = self.token_mlp(tokens)  # [..., V, E]
        m = valid[..., None]
        count = jnp.sum(valid, axis=-1, keepdims=True).astype(h.dtype)  # >= 3
        mean = jnp.sum(jnp.where(m, h, 0.0), axis=-2) / jnp.maximum(count, 1.0)
        top = jnp.max(jnp.where(m, h, -jnp.inf), axis=-2)
        top = jnp.where(count > 0, top, 0.0)
        hz = (properties[..., -1] - jnp.float32(self.hz_mean)) / jnp.float32(self.hz_std)
        globals_ = jnp.stack([hz, jnp.sqrt(jnp.maximum(area, 0.0)), n.astype(h.dtype) / V], axis=-1)
        return self.out(jnp.concatenate([mean, top, globals_], axis=-1))
