"""The Pushing Neural Process (PNP): an Attentive Neural Process over push histories.

Paper Sec. III-A (Jain, Shaw, Roy, "Learning Attentive Neural Processes for Planning with Pushing
Actions") after Kim et al. 2018, "Attentive Neural Processes". The *encoder* q_phi(z | x, D_t) maps
the observable properties x and a history D_t = {(a_1, o_1), ..., (a_t, o_t)} of any length (0
included) to a diagonal Gaussian over a latent z in R^Z; the *decoder* p_theta(o | a, x, z) maps z,
x and a new push a to a diagonal Gaussian over its outcome o. Training maximises the paper's ELBO

    E_{z ~ q(z | x, D_T)} [ sum_{(a, o) in D_T} log p(o | x, a, z) ] - KL( q(z | x, D_T) || q(z | x, D_t) )

with D_t a random prefix of an object's pushes and D_T all of them (`elbo_loss`, `elbo_terms`).

Architecture (Sec. IV "Our neural network architecture"): each push is embedded by an MLP, passed
through `attention_layers` masked self-attention blocks, mean-pooled over the valid pushes and
mapped (with x and log(1 + t)) to the mean and diagonal std of q(z | x, D_t). The decoder is an MLP.
An optional ANP deterministic path (`PNPConfig.deterministic_path`) adds cross-attention from the
new push to the history; it then needs the history in `decode` too.

Feature layout of the public functions (raw physical units; the model normalises internally with
the `FeatureStats` stored in its config, i.e. in every checkpoint):

  history row  [4]: (angle [rad], dx [m], dy [m], dyaw [rad]): one past push and its outcome, the
                    angle relative to the block's yaw before the push, the outcome in the block frame
                    of the pose before the push (exactly `sim.dataset.PushDataset`'s angles/outcomes).
  mask         []:  True where a history row is a real push; padded rows are ignored, whatever
                    they contain (NaN included).
  action row   [1]: (angle [rad],) the relative push angle of the push to predict.
  properties   [P]: observable properties x (`PushDataset.properties`: half extents hx, hy, hz [m]);
                    None means the training set's mean properties (the default block). For a
                    polygon model (`PNPConfig.shape_vertices` V > 0) the [2V + 2] outline
                    (n, x_0, y_0, ..., hz) of `npdpw.models.shape_encoder`, read through its order-free
                    `ShapeEncoder`; such a model needs them (None is an error).
  outcome      [3]: (dx [m], dy [m], dyaw [rad]).

Planner use (pure `jax.jit` functions over the split NNX state; see NOTES.md for why not nnx.jit)::

    pnp = load_pnp("runs/default")                       # a PNPInference (a pytree)
    belief = pnp.encode(history, mask)                   # Gaussian(mean [B, Z], std [B, Z])
    z = belief.mean + belief.std * jax.random.normal(key, belief.mean.shape)
    pred = pnp.decode(z, action)                         # Gaussian(mean [B, 3], std [B, 3])
    o = pnp.sample_outcome(key, history, mask, action)   # [B, 3], z ~ q then o ~ p
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
from typing import Any, ClassVar, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct

from npdpw.models import checkpoint
from npdpw.models.layers import AttentionBlock, MLP
from npdpw.models.shape_encoder import ShapeEncoder

HISTORY_DIM = 4  # (angle, dx, dy, dyaw): the paper's action; with a contact offset 5 (`history_dim`)
ACTION_DIM = 1  # (angle,); with a contact offset 2, (angle, offset) (`PNPConfig.action_dim`)
OUTCOME_DIM = 3  # (dx, dy, dyaw)
ACTION_DIMS = (1, 2, 3)  # the paper's angle; angle and contact offset (issue 20); and the push's length (issue 45)
_ANGLE_FEATURES = 2  # cos, sin
_HISTORY_FEATURES = _ANGLE_FEATURES + OUTCOME_DIM


def history_dim(action_dim: int = ACTION_DIM) -> int:
    """Length of a history row: the action's ``action_dim`` values, then the outcome's 3."""
    return action_dim + OUTCOME_DIM


def action_feature_dim(action_dim: int = ACTION_DIM) -> int:
    """Network features of an action: (cos, sin) of its angle, then its normalised offset and
    length if any."""
    return _ANGLE_FEATURES + action_dim - 1

KIND = "pnp"


# --------------------------------------------------------------------------------------------
# Shared containers (also used by `npdpw.models.supervised`).


class Gaussian(NamedTuple):
    """A diagonal Gaussian; unpacks as ``mean, std = g``."""

    mean: jax.Array  # [..., D]
    std: jax.Array  # [..., D], > 0

    def log_prob(self, x: jax.Array) -> jax.Array:
        """log N(x; mean, diag(std^2)) summed over the last axis: [..., D] -> [...]."""
        z = (x - self.mean) / self.std
        return jnp.sum(-0.5 * z * z - jnp.log(self.std) - 0.5 * math.log(2 * math.pi), axis=-1)

    def sample(self, key: jax.Array) -> jax.Array:
        """One reparameterised sample, [..., D]."""
        return self.mean + self.std * jax.random.normal(key, self.mean.shape, self.mean.dtype)


def kl_divergence(q: Gaussian, p: Gaussian) -> jax.Array:
    """KL(q || p) between diagonal Gaussians, summed over the last axis: [..., D] -> [...]."""
    var_ratio = jnp.square(q.std / p.std)
    mean_term = jnp.square((q.mean - p.mean) / p.std)
    return 0.5 * jnp.sum(var_ratio + mean_term - 1.0 - jnp.log(var_ratio), axis=-1)


class PushBatch(NamedTuple):
    """Pushes of B objects, K each, in raw units (a slice of `sim.dataset.PushDataset`).

    ``offsets`` [B, K]: each push's commanded contact offset [m] (issue 20), read only by a model
    whose config has ``action_dim`` 2 or 3; None for the paper's angle-only pushes. ``lengths``
    [B, K]: the pusher's travel [m] (issue 45), read only with ``action_dim`` 3.
    """

    angles: jax.Array  # [B, K] relative push angle [rad]
    outcomes: jax.Array  # [B, K, 3] block-frame (dx, dy, dyaw)
    valid: jax.Array  # [B, K] bool
    coms: jax.Array  # [B, H] hidden label: COM [m] (H = 2) or COM, friction, mass (H = 4); only the supervised model reads it
    properties: jax.Array  # [B, P] observable properties x
    offsets: jax.Array | None = None  # [B, K] contact offsets [m] (action_dim 2 and 3)
    lengths: jax.Array | None = None  # [B, K] push lengths [m] (action_dim 3 only)


@dataclasses.dataclass(frozen=True)
class FeatureStats:
    """Normalisation constants from the training split, stored in every model config.

    Outcomes are normalised per dimension as (o - outcome_mean) / outcome_std, properties and
    hidden values likewise. `com_mean` / `com_std` are those of the supervised model's hidden label:
    the COM [2], or for an object family (COM, friction, mass) [4]. A dimension that is constant in
    the data gets std 1 (it then normalises to 0).
    """

    outcome_mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    outcome_std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    property_mean: tuple[float, ...] = (0.05, 0.05, 0.025)
    property_std: tuple[float, ...] = (1.0, 1.0, 1.0)
    com_mean: tuple[float, ...] = (0.0, 0.0)
    com_std: tuple[float, ...] = (1.0, 1.0)
    # The contact offset's scale [m] (issue 20; 1 where the data has none): an offset enters the
    # networks as offset / offset_std. A field added after checkpoints were written: absent in them.
    offset_std: float = 1.0
    # The push length's scale [m] and the range the data drew it in (issue 45; 1 and None where the
    # data has none): a length enters the networks as length / length_std, and a planner samples
    # lengths in length_range. Fields added after checkpoints were written: absent in them.
    length_std: float = 1.0
    length_range: tuple[float, float] | None = None

    @classmethod
    def from_arrays(
        cls, outcomes: np.ndarray, valid: np.ndarray, properties: np.ndarray, coms: np.ndarray,
        offsets: np.ndarray | None = None, lengths: np.ndarray | None = None,
        length_range: tuple[float, float] | None = None,
    ) -> "FeatureStats":
        """Statistics of outcomes [N, K, 3] (valid [N, K] only), properties [N, P], hidden labels
        coms [N, H], contact offsets [N, K] (None or all zero: offset_std 1) and push lengths
        [N, K] with the ``length_range`` they were drawn in (None: length_std 1)."""
        o = np.asarray(outcomes, np.float64)[np.asarray(valid, bool)]
        if o.shape[0] < 2:
            raise ValueError("need at least 2 valid pushes to compute normalisation statistics")

        def mean_std(a):
            mean, std = a.mean(0), a.std(0)
            std = np.where(std > 1e-6 * np.maximum(1.0, np.abs(mean)), std, 1.0)
            return tuple(float(v) for v in mean), tuple(float(v) for v in std)

        om, os_ = mean_std(o)
        pm, ps = mean_std(np.asarray(properties, np.float64))
        cm, cs = mean_std(np.asarray(coms, np.float64))
        offset_std = 1.0
        if offsets is not None and np.any(np.asarray(offsets)[np.asarray(valid, bool)] != 0):
            offset_std = float(np.sqrt(np.mean(np.square(np.asarray(offsets, np.float64)[np.asarray(valid, bool)]))))
        length_std = 1.0
        if lengths is not None:
            length_std = float(np.sqrt(np.mean(np.square(np.asarray(lengths, np.float64)[np.asarray(valid, bool)]))))
            length_range = tuple(float(v) for v in length_range)
        return cls(om, os_, pm, ps, cm, cs, offset_std, length_std, None if lengths is None else length_range)

    @classmethod
    def from_dataset(cls, ds, n_hidden: int = 2) -> "FeatureStats":
        """Statistics of a `sim.dataset.PushDataset` (pass the training split); the hidden label has
        `n_hidden` dimensions (`PushDataset.hidden`)."""
        with_lengths = bool(getattr(ds, "has_lengths", False))
        return cls.from_arrays(ds.outcomes, ds.valid, ds.properties, ds.hidden(n_hidden), getattr(ds, "offsets", None),
                               ds.lengths if with_lengths else None, ds.length_range if with_lengths else None)


def float32_constant(values) -> jax.Array:
    """A float32 constant from stored statistics (a list or array; the models and the supervised model
    normalise with it)."""
    return jnp.asarray(np.asarray(values, np.float32))


def angle_features(angle: jax.Array) -> jax.Array:
    """(cos, sin) of a relative push angle: [...] -> [..., 2]."""
    return jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)


def action_features(stats: FeatureStats, action: jax.Array) -> jax.Array:
    """Network input for actions: [..., A] raw (angle[, offset[, length]]) -> [..., 2 + A - 1]
    (cos, sin[, offset / offset_std[, length / length_std]]). For A = 1 exactly `angle_features`."""
    feats = angle_features(action[..., 0])
    if action.shape[-1] == 1:
        return feats
    if action.shape[-1] == 2:
        return jnp.concatenate([feats, action[..., 1:] / jnp.float32(stats.offset_std)], axis=-1)
    return jnp.concatenate([feats, action[..., 1:2] / jnp.float32(stats.offset_std),
                            action[..., 2:3] / jnp.float32(stats.length_std)], axis=-1)


def history_features(stats: FeatureStats, history: jax.Array, action_dim: int = ACTION_DIM) -> jax.Array:
    """Network input for history rows: [..., A + 3] raw -> [..., 2 + A - 1 + 3] (the action's
    features, normalised dx, dy, dyaw); the paper's rows [..., 4] -> [..., 5]."""
    o = (history[..., action_dim:] - float32_constant(stats.outcome_mean)) / float32_constant(stats.outcome_std)
    return jnp.concatenate([action_features(stats, history[..., :action_dim]), o], axis=-1)


def property_features(stats: FeatureStats, properties: jax.Array) -> jax.Array:
    """Normalised observable properties: [..., P] -> [..., P]."""
    return (properties - float32_constant(stats.property_mean)) / float32_constant(stats.property_std)


def normalize_outcome(stats: FeatureStats, outcome: jax.Array) -> jax.Array:
    """[..., 3] raw -> [..., 3] normalised."""
    return (outcome - float32_constant(stats.outcome_mean)) / float32_constant(stats.outcome_std)


def denormalize_outcome(stats: FeatureStats, g: Gaussian) -> Gaussian:
    """A Gaussian over normalised outcomes [..., 3] as one over raw outcomes [..., 3]."""
    scale = float32_constant(stats.outcome_std)
    return Gaussian(g.mean * scale + float32_constant(stats.outcome_mean), g.std * scale)


def make_history(angles: jax.Array, outcomes: jax.Array, offsets: jax.Array | None = None,
                 lengths: jax.Array | None = None) -> jax.Array:
    """History rows from angles [..., T], outcomes [..., T, 3], contact offsets [..., T] (None:
    the paper's angle-only rows) and push lengths [..., T] (None: none): -> [..., T, 4],
    [..., T, 5] (angle, offset, dx, dy, dyaw) or [..., T, 6] (angle, offset, length, dx, dy, dyaw)."""
    action = [jnp.asarray(angles)[..., None]] + ([] if offsets is None else [jnp.asarray(offsets)[..., None]])
    action += [] if lengths is None else [jnp.asarray(lengths)[..., None]]
    return jnp.concatenate([*action, jnp.asarray(outcomes)], axis=-1)


def default_properties(stats: FeatureStats, properties: jax.Array | None, batch_shape) -> jax.Array:
    """`properties` [..., P], or the training mean broadcast to batch_shape + [P] when None."""
    if properties is None:
        return jnp.broadcast_to(float32_constant(stats.property_mean), (*batch_shape, len(stats.property_mean)))
    return jnp.asarray(properties, jnp.float32)


# --------------------------------------------------------------------------------------------
# Config and network.


@dataclasses.dataclass(frozen=True)
class PNPConfig:
    """Architecture of the PNP; serialises to JSON beside every checkpoint."""

    latent_dim: int = 5  # Z; the paper uses 5 although the COM has 2 dimensions
    hidden: int = 96  # width of every layer
    embed_layers: int = 2  # linear layers of the per-push embedding MLP
    attention_layers: int = 2  # masked self-attention blocks over the history
    heads: int = 4  # attention heads; must divide `hidden`
    decoder_layers: int = 3  # hidden layers of the decoder MLP
    deterministic_path: bool = False  # ANP deterministic path with cross-attention (Kim et al. 2018)
    min_latent_std: float = 0.01  # std of q(z|.) is min + (1 - min) * sigmoid(.)
    min_outcome_std: float = 0.01  # decoder std is min + softplus(.), in normalised outcome units
    n_properties: int = 3  # P, length of x
    stats: FeatureStats = FeatureStats()
    # 1: the paper's action, a push angle; 2: (angle, contact offset [m]) (issue 20). A field
    # added after checkpoints were written: absent in them, which means 1.
    action_dim: int = ACTION_DIM
    # 0: x is a flat vector normalised by the stats (`property_features`). V > 0: x is a polygon
    # of at most V vertices, (n, x_0, y_0, ..., hz) [2V + 2], read through `npdpw.models.shape_encoder`'s
    # order-free ShapeEncoder, whose [shape_embed] embedding replaces the normalised x everywhere.
    # Fields added after checkpoints were written: absent in them, which means 0 (and 32, unused).
    shape_vertices: int = 0
    shape_embed: int = 32

    def __post_init__(self):
        if self.action_dim not in ACTION_DIMS:
            raise ValueError(f"PNPConfig.action_dim must be one of {ACTION_DIMS}, got {self.action_dim!r}")
        for name in ("latent_dim", "hidden", "embed_layers", "heads", "decoder_layers", "n_properties", "shape_embed"):
            if getattr(self, name) < 1:
                raise ValueError(f"PNPConfig.{name} must be >= 1, got {getattr(self, name)}")
        check_shape_fields("PNPConfig", self.shape_vertices, self.n_properties)
        if self.attention_layers < 0:
            raise ValueError(f"PNPConfig.attention_layers must be >= 0, got {self.attention_layers}")
        if self.hidden % self.heads:
            raise ValueError(f"PNPConfig.hidden ({self.hidden}) must be divisible by heads ({self.heads})")
        if not 0.0 < self.min_latent_std < 1.0 or self.min_outcome_std <= 0.0:
            raise ValueError("PNPConfig.min_latent_std must be in (0, 1) and min_outcome_std > 0")
        if len(self.stats.property_mean) != self.n_properties:
            raise ValueError(
                f"PNPConfig.n_properties is {self.n_properties} but stats have "
                f"{len(self.stats.property_mean)} properties"
            )


def check_shape_fields(name: str, shape_vertices: int, n_properties: int) -> None:
    """ValueError unless shape_vertices is 0 or >= 3 and, when > 0, n_properties is 2V + 2."""
    if shape_vertices != 0 and shape_vertices < 3:
        raise ValueError(f"{name}.shape_vertices must be 0 (flat properties) or >= 3, got {shape_vertices}")
    if shape_vertices and n_properties != 2 * shape_vertices + 2:
        raise ValueError(
            f"{name}.n_properties must be 2 * shape_vertices + 2 = {2 * shape_vertices + 2} for a polygon of at "
            f"most {shape_vertices} vertices (n, x_0, y_0, ..., hz), got {n_properties}"
        )


def property_width(config) -> int:
    """Width of the property input the networks read: n_properties, or shape_embed for a polygon model."""
    return config.shape_embed if config.shape_vertices else config.n_properties


def make_shape_encoder(config, rngs: nnx.Rngs):
    """The `ShapeEncoder` of a config with shape_vertices > 0, hz normalised by the stats' last property."""
    s = config.stats
    return ShapeEncoder(config.shape_vertices, config.shape_embed, hz_mean=s.property_mean[-1],
                        hz_std=s.property_std[-1], rngs=rngs)


def require_properties(config, properties) -> None:
    """ValueError when a polygon model is given no properties (the training mean is no polygon)."""
    if config.shape_vertices and properties is None:
        raise ValueError("a polygon model (shape_vertices > 0) needs the object's properties; "
                         "the training mean of the outlines is no polygon")


def _masked_mean(h: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean of h [B, T, H] over valid rows (zeros when none) and the count [B, 1]."""
    m = mask[..., None].astype(h.dtype)
    count = jnp.sum(m, axis=-2)
    return jnp.sum(h * m, axis=-2) / jnp.maximum(count, 1.0), count


class ReadsProperties:
    """What the PNP and the supervised model share of reading x: a module with a ``config`` (its
    ``stats`` and ``shape_vertices``) and, for a polygon model, a ``shape_encoder``."""

    def property_input(self, properties: jax.Array) -> jax.Array:
        """What the networks read of raw properties [..., n_properties]: `property_features`
        [..., P], or for a polygon model the `ShapeEncoder` embedding [..., shape_embed]."""
        if self.config.shape_vertices:
            return self.shape_encoder(properties)
        return property_features(self.config.stats, properties)


class PNP(ReadsProperties, nnx.Module):
    """Encoder q(z | x, D_t) and decoder p(o | a, x, z), all in normalised units.

    Call through the pure functions of this module (`encode`, `decode`, ...) rather than directly.
    """

    def __init__(self, config: PNPConfig, *, rngs: nnx.Rngs):
        c = config
        H, P, Z = c.hidden, property_width(c), c.latent_dim
        A = action_feature_dim(c.action_dim)
        self.config = c
        if c.shape_vertices:
            self.shape_encoder = make_shape_encoder(c, rngs)
        self.embed = MLP([A + OUTCOME_DIM + P] + [H] * c.embed_layers, rngs=rngs)
        self.blocks = nnx.List([AttentionBlock(H, c.heads, rngs=rngs) for _ in range(c.attention_layers)])
        self.norm = nnx.LayerNorm(H, rngs=rngs)
        self.latent_head = MLP([H + P + 1, H, 2 * Z], rngs=rngs)
        decoder_in = Z + A + P
        if c.deterministic_path:
            self.det_embed = MLP([A + OUTCOME_DIM + P] + [H] * c.embed_layers, rngs=rngs)
            self.det_blocks = nnx.List([AttentionBlock(H, c.heads, rngs=rngs) for _ in range(c.attention_layers)])
            self.det_norm = nnx.LayerNorm(H, rngs=rngs)
            self.query_embed = MLP([A + P, H, H], rngs=rngs)
            self.cross_attention = nnx.MultiHeadAttention(c.heads, H, decode=False, keep_rngs=False, rngs=rngs)
            decoder_in += H
        self.decoder = MLP([decoder_in] + [H] * c.decoder_layers + [2 * OUTCOME_DIM], rngs=rngs)

    def _tokens(self, feats: jax.Array, mask: jax.Array, props: jax.Array) -> jax.Array:
        # Zero padded rows so that garbage (NaN, inf) in them cannot leak through 0 * x.
        feats = jnp.where(mask[..., None], feats, 0.0)
        props_t = jnp.broadcast_to(props[..., None, :], (*feats.shape[:-1], props.shape[-1]))
        return jnp.concatenate([feats, props_t], axis=-1)

    def latent(self, feats: jax.Array, mask: jax.Array, props: jax.Array) -> Gaussian:
        """q(z | x, D_t): feats [B, T, 5], mask [B, T] bool, props [B, P] -> Gaussian [B, Z].

        An all-masked (or T = 0) history gives the learned prior q(z | x, {}).
        """
        h = self.embed(self._tokens(feats, mask, props))
        for block in self.blocks:
            h = block(h, mask)
        pooled, count = _masked_mean(self.norm(h), mask)
        out = self.latent_head(jnp.concatenate([pooled, props, jnp.log1p(count)], axis=-1))
        mean, raw = jnp.split(out, 2, axis=-1)
        s = self.config.min_latent_std
        return Gaussian(mean, s + (1.0 - s) * jax.nn.sigmoid(raw))

    def deterministic(self, feats: jax.Array, mask: jax.Array, props: jax.Array, query: jax.Array) -> jax.Array:
        """ANP deterministic path r*: history feats [B, T, 5], mask [B, T], props [B, P] and
        query angle features [B, M, 2] -> [B, M, H]; zero for an empty history."""
        h = self.det_embed(self._tokens(feats, mask, props))
        for block in self.det_blocks:
            h = block(h, mask)
        values = self.det_norm(h)
        props_q = jnp.broadcast_to(props[..., None, :], (*query.shape[:-1], props.shape[-1]))
        q = self.query_embed(jnp.concatenate([query, props_q], axis=-1))
        props_k = jnp.broadcast_to(props[..., None, :], (*feats.shape[:-1], props.shape[-1]))
        a = action_feature_dim(self.config.action_dim)
        k = self.query_embed(jnp.concatenate([jnp.where(mask[..., None], feats[..., :a], 0.0), props_k], -1))
        r = self.cross_attention(q, k, values, mask=mask[..., None, None, :])
        return r * (jnp.sum(mask, axis=-1) > 0)[..., None, None].astype(r.dtype)

    def outcome(self, z: jax.Array, action: jax.Array, props: jax.Array, r: jax.Array | None = None) -> Gaussian:
        """p(o | a, x, z): z [..., Z], angle features [..., 2], props [..., P] (, r [..., H])
        -> Gaussian over normalised outcomes [..., 3]."""
        parts = [z, action, props] + ([r] if r is not None else [])
        out = self.decoder(jnp.concatenate(parts, axis=-1))
        mean, raw = jnp.split(out, 2, axis=-1)
        return Gaussian(mean, self.config.min_outcome_std + jax.nn.softplus(raw))


# --------------------------------------------------------------------------------------------
# Training objective.


def elbo_terms(model: PNP, batch: PushBatch, context: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The two terms of the paper's ELBO (Sec. III-A) for a given context D_t.

    Args:
      model: the PNP.
      batch: B objects x K pushes; the valid ones form D_T (the targets).
      context: [B, K] bool, the pushes in D_t (a subset of the valid ones).
      key: PRNG key for z ~ q(z | x, D_T).
    Returns:
      (log_lik [B], kl [B]): sum over valid k of log p(o_k | x, a_k, z) in normalised outcome units,
      and KL(q(z | x, D_T) || q(z | x, D_t)).
    """
    stats, (B, K) = model.config.stats, batch.valid.shape
    valid = batch.valid.astype(bool)
    context = context.astype(bool) & valid
    A = model.config.action_dim
    offsets = batch_offsets(batch, A)
    feats = history_features(stats, make_history(batch.angles, batch.outcomes, offsets, batch_lengths(batch, A)), A)
    props = model.property_input(batch.properties)
    # One encoder call for both D_T and D_t.
    q = model.latent(
        jnp.concatenate([feats, feats]), jnp.concatenate([valid, context]), jnp.concatenate([props, props])
    )
    q_full = Gaussian(q.mean[:B], q.std[:B])
    q_context = Gaussian(q.mean[B:], q.std[B:])
    z = q_full.sample(key)  # [B, Z]

    action = action_features(stats, batch_actions(batch, A))  # [B, K, 2 (+1)]
    r = model.deterministic(feats, context, props, action) if model.config.deterministic_path else None
    pred = model.outcome(
        jnp.broadcast_to(z[:, None], (B, K, z.shape[-1])),
        action,
        jnp.broadcast_to(props[:, None], (B, K, props.shape[-1])),
        r,
    )
    log_lik = jnp.where(valid, pred.log_prob(normalize_outcome(stats, batch.outcomes)), 0.0)  # [B, K]
    return jnp.sum(log_lik, axis=1), kl_divergence(q_full, q_context)


def batch_offsets(batch: PushBatch, action_dim: int) -> jax.Array | None:
    """The batch's contact offsets [B, K] a model with ``action_dim`` reads (None for 1)."""
    if action_dim == 1:
        return None
    if batch.offsets is None:
        raise ValueError(f"a model with action_dim {action_dim} needs the pushes' contact offsets (PushBatch.offsets)")
    return batch.offsets


def batch_lengths(batch: PushBatch, action_dim: int) -> jax.Array | None:
    """The batch's push lengths [B, K] a model with ``action_dim`` reads (None below 3)."""
    if action_dim < 3:
        return None
    if batch.lengths is None:
        raise ValueError("a model with action_dim 3 needs the pushes' lengths (PushBatch.lengths)")
    return batch.lengths


def batch_actions(batch: PushBatch, action_dim: int) -> jax.Array:
    """The batch's actions as rows [B, K, action_dim]: (angle,), (angle, offset) or (angle,
    offset, length)."""
    offsets, lengths = batch_offsets(batch, action_dim), batch_lengths(batch, action_dim)
    parts = [batch.angles[..., None]] + ([] if offsets is None else [offsets[..., None]])
    parts += [] if lengths is None else [lengths[..., None]]
    return jnp.concatenate(parts, axis=-1)


def sample_context(key: jax.Array, valid: jax.Array) -> jax.Array:
    """A random D_t per object: valid [B, K] -> context [B, K] bool.

    "A random prefix of the shuffled pushes, of length t ~ U{0, ..., K}", drawn without a sort: each
    push joins with probability p ~ U(0, 1), so t ~ Binomial(K, p) is uniform on {0, ..., K}
    (beta-binomial with a = b = 1) and, given t, every t-subset is equally likely. The encoder is
    permutation invariant, so the two are the same distribution. Invalid pushes are never in D_t.
    """
    k_frac, k_pick = jax.random.split(key)
    p = jax.random.uniform(k_frac, (valid.shape[0], 1))
    return (jax.random.uniform(k_pick, valid.shape) < p) & valid.astype(bool)


def elbo_loss(model: PNP, batch: PushBatch, key: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Negative ELBO of the paper (Sec. III-A), per object and divided by K pushes:

        loss = -mean_b [ E_{z ~ q(z | x, D_T)} sum_{k in D_T} log p(o_k | x, a_k, z)
                         - KL(q(z | x, D_T) || q(z | x, D_t)) ] / K

    with D_t from `sample_context` and one reparameterised z per object.

    Args:
      model: the PNP.
      batch: B objects x K pushes.
      key: PRNG key for the contexts and z.
    Returns:
      (loss, metrics): metrics hold 'loss', 'nll' (per valid target, normalised units), 'kl' (per
      object) and 'context' (mean |D_t|).
    """
    k_context, k_z = jax.random.split(key)
    K = batch.valid.shape[1]
    context = sample_context(k_context, batch.valid)
    log_lik, kl = elbo_terms(model, batch, context, k_z)
    loss = -jnp.mean(log_lik - kl) / K
    metrics = {
        "loss": loss,
        "nll": -jnp.sum(log_lik) / jnp.maximum(jnp.sum(batch.valid), 1),
        "kl": jnp.mean(kl),
        "context": jnp.mean(jnp.sum(context, axis=1).astype(jnp.float32)),
    }
    return loss, metrics


# --------------------------------------------------------------------------------------------
# Inference bundle and pure functions for planners.


class InferenceBundle:
    """`from_model`, `init` and `model` of the frozen inference bundles (PNP and supervised).

    A subclass is a `struct.dataclass` with fields graphdef, params, config and sets the class
    attribute `module_cls` to its NNX module.
    """

    module_cls: ClassVar[type]

    @classmethod
    def from_model(cls, model):
        graphdef, params, rest = nnx.split(model, nnx.Param, ...)
        if jax.tree_util.tree_leaves(rest):
            raise ValueError(
                f"{type(model).__name__} has non-parameter state; the pure inference functions would drop it"
            )
        return cls(graphdef, nnx.to_pure_dict(params), model.config)

    @classmethod
    def init(cls, config, seed: int = 0):
        """Randomly initialised parameters (for tests and planner development)."""
        graphdef, _ = module_abstract_params(cls.module_cls, config)
        return cls(graphdef, init_params(cls.module_cls, config, seed), config)

    def model(self):
        """A stateful NNX module with these parameters."""
        return nnx.merge(self.graphdef, self.params)


@struct.dataclass
class PNPInference(InferenceBundle):
    """A trained PNP as a pytree: its NNX graphdef and config (static) and parameters (leaves).

    Pass it to the jitted functions below (or a planner's own jitted function); the methods are
    shortcuts for them. Build one with `PNPInference.init`, `PNPInference.from_model` or `load_pnp`.
    """

    graphdef: nnx.GraphDef = struct.field(pytree_node=False)
    params: Any  # nested dict of arrays: the model's nnx.Param values
    config: PNPConfig = struct.field(pytree_node=False)
    # Decoder sd calibration (issue 18): the predicted outcome sd is multiplied by this, per
    # (dx, dy, dyaw); None leaves it as trained. Fitted on closed-loop pushes (`fit_std_scale`),
    # stored beside the checkpoint (`CALIBRATION`), applied by `with_std_scale`.
    std_scale: tuple[float, float, float] | None = struct.field(pytree_node=False, default=None)
    module_cls = PNP

    def encode(self, history, mask, properties=None) -> Gaussian:
        return encode(self, history, mask, properties)

    def decode(self, z, action, properties=None, context=None) -> Gaussian:
        return decode(self, z, action, properties, context)

    def sample_outcome(self, key, history, mask, action, properties=None) -> jax.Array:
        return sample_outcome(self, key, history, mask, action, properties)


def _check_history(history: jax.Array, mask: jax.Array, action_dim: int = ACTION_DIM) -> None:
    chex.assert_rank([history, mask], [3, 2])
    chex.assert_axis_dimension(history, 2, history_dim(action_dim))
    chex.assert_equal_shape_prefix([history, mask], 2)


@jax.jit
def encode(pnp: PNPInference, history: jax.Array, mask: jax.Array, properties: jax.Array | None = None) -> Gaussian:
    """The belief q(z | x, D_t) over the latent.

    Args:
      pnp: the model.
      history: [B, T, 4] rows (angle, dx, dy, dyaw) in raw units (see the module docstring);
        [B, T, 5] (angle, offset, dx, dy, dyaw) for a model with ``action_dim`` 2.
      mask: [B, T] True for real pushes. Any T >= 0; an all-False row gives the learned prior.
      properties: [B, P] observable x, or None for the training mean.
    Returns:
      Gaussian(mean [B, Z], std [B, Z]).
    """
    A = pnp.config.action_dim
    _check_history(history, mask, A)
    stats = pnp.config.stats
    require_properties(pnp.config, properties)
    props = default_properties(stats, properties, history.shape[:1])
    chex.assert_shape(props, (history.shape[0], pnp.config.n_properties))
    model = pnp.model()
    return model.latent(
        history_features(stats, jnp.asarray(history, jnp.float32), A), mask.astype(bool),
        model.property_input(props)
    )


@jax.jit
def decode_targets(
    pnp: PNPInference,
    z: jax.Array,
    actions: jax.Array,
    properties: jax.Array | None = None,
    context: tuple[jax.Array, jax.Array] | None = None,
) -> Gaussian:
    """p(o | a, x, z) for S latents and M pushes per object.

    Args:
      z: [B, S, Z] latent samples.
      actions: [B, M, A] actions: relative push angles [rad] (A = 1), with contact offsets [m]
        for a model with ``action_dim`` 2.
      properties: [B, P] or None.
      context: (history [B, T, A + 3], mask [B, T]); required iff the config has a deterministic path.
    Returns:
      Gaussian(mean [B, S, M, 3], std [B, S, M, 3]) over raw outcomes (the std times
      ``pnp.std_scale`` where set).
    """
    chex.assert_rank([z, actions], [3, 3])
    A = pnp.config.action_dim
    chex.assert_axis_dimension(actions, 2, A)
    chex.assert_axis_dimension(z, 2, pnp.config.latent_dim)
    chex.assert_equal_shape_prefix([z, actions], 1)
    stats, model = pnp.config.stats, pnp.model()
    (B, S, _), M = z.shape, actions.shape[1]
    require_properties(pnp.config, properties)
    props = model.property_input(default_properties(stats, properties, (B,)))
    act = action_features(stats, jnp.asarray(actions, jnp.float32))  # [B, M, 2 (+1)]
    r = None
    if pnp.config.deterministic_path:
        if context is None:
            raise ValueError("this PNP has a deterministic path: pass context=(history, mask) to decode")
        history, mask = context
        _check_history(history, mask, A)
        r = model.deterministic(history_features(stats, history, A), mask.astype(bool), props, act)
        r = jnp.broadcast_to(r[:, None], (B, S, M, r.shape[-1]))
    pred = model.outcome(
        jnp.broadcast_to(z[:, :, None], (B, S, M, z.shape[-1])),
        jnp.broadcast_to(act[:, None], (B, S, M, act.shape[-1])),
        jnp.broadcast_to(props[:, None, None], (B, S, M, props.shape[-1])),
        r,
    )
    g = denormalize_outcome(stats, pred)
    if pnp.std_scale is not None:
        g = Gaussian(g.mean, g.std * float32_constant(pnp.std_scale))
    return g


@jax.jit
def decode(
    pnp: PNPInference,
    z: jax.Array,
    action: jax.Array,
    properties: jax.Array | None = None,
    context: tuple[jax.Array, jax.Array] | None = None,
) -> Gaussian:
    """The outcome distribution p(o | a, x, z) of one push per batch row.

    Args:
      z: [B, Z] latents (e.g. sampled from `encode`'s belief).
      action: [B, 1] relative push angle [rad].
      properties: [B, P] or None.
      context: (history [B, T, 4], mask [B, T]); only for a model with a deterministic path.
    Returns:
      Gaussian(mean [B, 3], std [B, 3]) over raw outcomes (dx [m], dy [m], dyaw [rad]).
    """
    chex.assert_rank([z, action], [2, 2])
    g = decode_targets(pnp, z[:, None], action[:, None], properties, context)
    return Gaussian(g.mean[:, 0, 0], g.std[:, 0, 0])


@jax.jit
def sample_outcome(
    pnp: PNPInference,
    key: jax.Array,
    history: jax.Array,
    mask: jax.Array,
    action: jax.Array,
    properties: jax.Array | None = None,
) -> jax.Array:
    """NPT-DPW's SimulateAction (Alg. 1): z ~ q(z | x, D_t), then o ~ p(o | a, x, z).

    history [B, T, 4], mask [B, T], action [B, 1], properties [B, P] or None -> outcome [B, 3].
    """
    k_z, k_o = jax.random.split(key)
    z = encode(pnp, history, mask, properties).sample(k_z)
    context = (history, mask) if pnp.config.deterministic_path else None
    return decode(pnp, z, action, properties, context).sample(k_o)


# --------------------------------------------------------------------------------------------
# Checkpoints.


def save_pnp(path: str | os.PathLike, pnp: PNPInference, extra_header: dict | None = None) -> None:
    """Write the parameters and config to a checkpoint file (see `npdpw.models.checkpoint`)."""
    header = {"kind": KIND, "config": checkpoint.config_to_dict(pnp.config), **(extra_header or {})}
    checkpoint.save_tree(path, {"params": pnp.params}, header)


def init_params(module_cls: type, config: Any, seed: int) -> Any:
    """Initial parameters of `module_cls(config, rngs=nnx.Rngs(seed))` as a nested dict.

    Initialised under one `jax.jit` (one compilation per config, whatever the seed, instead of
    one per eager op and shape).
    """
    return _init_params(module_cls, config, jax.random.key(seed))


@functools.partial(jax.jit, static_argnums=(0, 1))
def _init_params(module_cls, config, key):
    return nnx.to_pure_dict(nnx.split(module_cls(config, rngs=nnx.Rngs(key)), nnx.Param)[1])


def module_abstract_params(module_cls: type, config: Any) -> tuple[nnx.GraphDef, Any]:
    """(graphdef, params of ShapeDtypeStructs) of `module_cls(config)`, without allocating anything."""
    graphdef, params = nnx.split(nnx.eval_shape(lambda: module_cls(config, rngs=nnx.Rngs(0))), nnx.Param)
    return graphdef, nnx.to_pure_dict(params)


def abstract_params(config: PNPConfig) -> tuple[nnx.GraphDef, Any]:
    """(graphdef, params of ShapeDtypeStructs) for `config`, without allocating anything."""
    return module_abstract_params(PNP, config)


def load_pnp(path: str | os.PathLike, config: PNPConfig | None = None) -> PNPInference:
    """Load a PNP from a checkpoint file, a model folder (``best.npz``) or a run folder (``pnp/best.npz``).

    If `config` is given, the checkpoint's config must equal it (the error names the first
    difference). Raises `npdpw.models.checkpoint.CheckpointError`.
    """
    file = checkpoint.resolve(path, KIND)
    header = checkpoint.read_header(file)
    if header.get("kind") != KIND:
        raise checkpoint.CheckpointError(f"checkpoint {file} holds a '{header.get('kind')}' model, expected '{KIND}'")
    stored = checkpoint.config_from_dict(PNPConfig, header.get("config"), where="config")
    expected = checkpoint.without_later_defaults(  # fields added since (action_dim, offset_std, shape_*)
        checkpoint.config_to_dict(config if config is not None else stored), header.get("config"),
        checkpoint.config_to_dict(PNPConfig()))
    graphdef, template = abstract_params(stored)
    tree, _ = checkpoint.load_tree(file, {"params": template}, kind=KIND, expected_config=expected)
    return PNPInference(graphdef, tree["params"], stored)


# --------------------------------------------------------------------------------------------
# Decoder calibration (issue 18): one sd factor per outcome component, fitted on closed-loop
# pushes, where the PNP is overconfident (two observation noises, a shifted distribution).

CALIBRATION = "calibration.json"  # beside the PNP checkpoint: <run>/pnp/calibration.json


def with_std_scale(pnp: PNPInference, scale) -> PNPInference:
    """``pnp`` whose decoder sd is multiplied by ``scale`` ([3] positive floats, or None: as trained)."""
    if scale is not None:
        scale = tuple(float(v) for v in scale)
        if len(scale) != OUTCOME_DIM or not all(math.isfinite(v) and v > 0 for v in scale):
            raise ValueError(f"std_scale must be {OUTCOME_DIM} positive finite numbers, got {scale!r}")
    return pnp.replace(std_scale=scale)


def fit_std_scale(mean: np.ndarray, std: np.ndarray, outcome: np.ndarray,
                  grid: np.ndarray = np.linspace(0.8, 2.0, 121), criterion: str = "coverage"
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The sd factor per component for the planner's predictive: the equal-weight mixture over S
    latent draws of N(mean, factor * std).

    mean, std [N, S, 3], outcome [N, 3] -> (factor [3], the criterion at it [3]), by a grid search
    over ``grid``. ``criterion``:

      "coverage": the shares of outcomes within 1 and 2 sd of the mixture's moment-matched
          Gaussian closest (least squares) to a Gaussian's 68.3 / 95.4% (what issue 18 measures;
          returns the worse of the two deviations, in share units);
      "loglik": the mixture's mean log-likelihood per push, maximised (a proper scoring rule;
          returns it). With heavy tails it widens the core: the 1-sd share overshoots.
    """
    if criterion not in ("coverage", "loglik"):
        raise ValueError(f"criterion must be 'coverage' or 'loglik', got {criterion!r}")
    mean, std, outcome = (np.asarray(a, np.float64) for a in (mean, std, outcome))
    best, best_score, best_value = np.ones(OUTCOME_DIM), np.full(OUTCOME_DIM, np.inf), np.zeros(OUTCOME_DIM)
    m, var_m = mean.mean(1), mean.var(1)  # [N, 3]
    for f in np.asarray(grid, np.float64):
        if criterion == "loglik":
            r = (outcome[:, None] - mean) / (f * std)  # [N, S, 3]
            lp = -0.5 * r ** 2 - np.log(f * std) - 0.5 * math.log(2 * math.pi)
            top = lp.max(1, keepdims=True)
            value = (top[:, 0] + np.log(np.exp(lp - top).mean(1))).mean(0)  # [3]
            score = -value
        else:
            z = np.abs(outcome - m) / np.sqrt(f ** 2 * (std ** 2).mean(1) + var_m)  # [N, 3]
            dev = np.stack([(z <= 1).mean(0) - 0.682689, (z <= 2).mean(0) - 0.954500])  # [2, 3]
            score, value = (dev ** 2).sum(0), np.abs(dev).max(0)
        better = score < best_score
        best, best_score, best_value = np.where(better, f, best), np.where(better, score, best_score), \
            np.where(better, value, best_value)
    return best, best_value


def calibration_path(run: str | os.PathLike) -> str:
    """Where a run's decoder calibration lives: ``calibration.json`` beside its PNP checkpoint."""
    return os.path.join(os.path.dirname(checkpoint.resolve(run, KIND)), CALIBRATION)


def load_calibration(run: str | os.PathLike) -> tuple[float, float, float] | None:
    """The decoder sd factor stored with a run's PNP (``<run>/pnp/calibration.json``), or None if
    it has none. Raises `npdpw.models.checkpoint.CheckpointError` for an unreadable file."""
    path = calibration_path(run)
    if not os.path.exists(path):
        return None
    try:
        with open(path) as f:
            doc = json.load(f)
        scale = doc["std_scale"]
        if len(scale) != OUTCOME_DIM or not all(isinstance(v, (int, float)) and v > 0 for v in scale):
            raise ValueError(f"std_scale must be {OUTCOME_DIM} positive numbers, got {scale!r}")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise checkpoint.CheckpointError(f"{path}: not a readable PNP calibration ({e})") from None
    return tuple(float(v) for v in scale)


def save_calibration(run: str | os.PathLike, scale, **meta) -> str:
    """Write ``scale`` (and ``meta``: what it was fitted on) as ``<run>/pnp/calibration.json``;
    refuses to overwrite an existing one. Returns the path."""
    path = calibration_path(run)
    if os.path.exists(path):
        raise FileExistsError(f"{path} exists; remove it first to refit")
    scale = with_std_scale(PNPInference(None, None, None), scale).std_scale
    with open(path + ".tmp", "w") as f:
        json.dump({"std_scale": list(scale), **meta}, f, indent=2)
        f.write("\n")
    os.replace(path + ".tmp", path)
    return path
