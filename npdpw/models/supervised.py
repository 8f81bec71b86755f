"""Supervised observation model p(o | a, x, COM): the PFT-DPW baseline's model.

An MLP from the push angle, the observable properties x and the centre of mass (the label the PNP
never sees) to a diagonal Gaussian over the block-frame outcome (dx, dy, dyaw), trained by maximum
likelihood on the same pushes (`nll_loss`). For an object family the label is every hidden value,
(com_x, com_y, friction, mass) (`SupervisedConfig.n_hidden` = 4): "coms" below then means these
hidden vectors [..., H]. A particle filter over the COM uses it as its
likelihood: `log_likelihood` scores one push under P COM hypotheses, `history_log_likelihood` a
whole masked history; `sample` draws outcomes for a particle set.

Feature layout (raw units, as in `npdpw.models.pnp`): a COM is (cx, cy) [m] in the block frame, an action
row is (angle [rad],), an outcome (dx [m], dy [m], dyaw [rad]), a history row (angle, dx, dy, dyaw),
properties [P] are the block's observable x (None: the training mean). With
`SupervisedConfig.shape_vertices` V > 0 x is a polygon, (n, x_0, y_0, ..., hz) [2V + 2], read
through `npdpw.models.shape_encoder.ShapeEncoder` (order-free in the vertices); such a model needs x.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import chex
import jax
import jax.numpy as jnp
from flax import nnx, struct

from npdpw.models import checkpoint
from npdpw.models.layers import MLP
from npdpw.models.pnp import (
    ACTION_DIM,
    ACTION_DIMS,
    OUTCOME_DIM,
    FeatureStats,
    Gaussian,
    InferenceBundle,
    PushBatch,
    ReadsProperties,
    float32_constant,
    action_feature_dim,
    action_features,
    batch_actions,
    check_shape_fields,
    default_properties,
    denormalize_outcome,
    history_dim,
    make_shape_encoder,
    module_abstract_params,
    normalize_outcome,
    property_width,
    require_properties,
)

KIND = "supervised"


@dataclasses.dataclass(frozen=True)
class SupervisedConfig:
    """Architecture of the supervised observation model; serialises to JSON beside checkpoints."""

    hidden: int = 128  # width of the hidden layers
    layers: int = 3  # hidden layers
    min_outcome_std: float = 0.01  # std is min + softplus(.), in normalised outcome units
    n_properties: int = 3  # P, length of x
    stats: FeatureStats = FeatureStats()
    n_hidden: int = 2  # H, length of the hidden label: 2 (COM) or 4 (COM, friction, mass)
    # 1: the paper's action, a push angle; 2: (angle, contact offset [m]) (issue 20); absent in
    # checkpoints from before, which means 1.
    action_dim: int = ACTION_DIM
    # 0: flat properties (`property_features`); V > 0: a polygon of at most V vertices read through
    # the ShapeEncoder, its [shape_embed] embedding in place of x (as `PNPConfig.shape_vertices`).
    # Absent in checkpoints from before, which means 0.
    shape_vertices: int = 0
    shape_embed: int = 32

    def __post_init__(self):
        if self.action_dim not in ACTION_DIMS:
            raise ValueError(f"SupervisedConfig.action_dim must be one of {ACTION_DIMS}, got {self.action_dim!r}")
        for name in ("hidden", "layers", "n_properties", "n_hidden", "shape_embed"):
            if getattr(self, name) < 1:
                raise ValueError(f"SupervisedConfig.{name} must be >= 1, got {getattr(self, name)}")
        check_shape_fields("SupervisedConfig", self.shape_vertices, self.n_properties)
        if self.min_outcome_std <= 0.0:
            raise ValueError("SupervisedConfig.min_outcome_std must be > 0")
        if len(self.stats.property_mean) != self.n_properties:
            raise ValueError(
                f"SupervisedConfig.n_properties is {self.n_properties} but stats have "
                f"{len(self.stats.property_mean)} properties"
            )
        if len(self.stats.com_mean) != self.n_hidden:
            raise ValueError(
                f"SupervisedConfig.n_hidden is {self.n_hidden} but stats have {len(self.stats.com_mean)} hidden values"
            )


class ObservationModel(ReadsProperties, nnx.Module):
    """MLP (cos a, sin a[, normalised offset], normalised COM, normalised x) -> Gaussian over
    normalised outcomes; for a polygon model the ShapeEncoder's embedding in place of normalised x."""

    def __init__(self, config: SupervisedConfig, *, rngs: nnx.Rngs):
        self.config = config
        if config.shape_vertices:
            self.shape_encoder = make_shape_encoder(config, rngs)
        sizes = [action_feature_dim(config.action_dim) + config.n_hidden + property_width(config)] + [config.hidden] * config.layers + [2 * OUTCOME_DIM]
        self.net = MLP(sizes, rngs=rngs)

    def __call__(self, com: jax.Array, action: jax.Array, props: jax.Array) -> Gaussian:
        """com [..., H], action features [..., 2 (+1)], props [..., P] (normalised, same leading shape)
        -> Gaussian [..., 3] over normalised outcomes."""
        stats = self.config.stats
        com_n = (com - float32_constant(stats.com_mean)) / float32_constant(stats.com_std)
        mean, raw = jnp.split(self.net(jnp.concatenate([action, com_n, props], axis=-1)), 2, axis=-1)
        return Gaussian(mean, self.config.min_outcome_std + jax.nn.softplus(raw))


def nll_loss(model: ObservationModel, batch: PushBatch, key: jax.Array) -> tuple[jax.Array, dict]:
    """Mean negative log-likelihood of the valid pushes given the true COM (normalised units).

    batch: B objects x K pushes with COM labels; key is unused (deterministic objective).
    """
    del key
    stats, (B, K) = model.config.stats, batch.valid.shape
    props = model.property_input(batch.properties)
    pred = model(
        jnp.broadcast_to(batch.coms[:, None], (B, K, batch.coms.shape[-1])),
        action_features(stats, batch_actions(batch, model.config.action_dim)),
        jnp.broadcast_to(props[:, None], (B, K, props.shape[-1])),
    )
    valid = batch.valid.astype(bool)
    log_lik = jnp.where(valid, pred.log_prob(normalize_outcome(stats, batch.outcomes)), 0.0)
    loss = -jnp.sum(log_lik) / jnp.maximum(jnp.sum(valid), 1)
    return loss, {"loss": loss, "nll": loss}


# --------------------------------------------------------------------------------------------
# Inference bundle and pure functions for particle filters.


@struct.dataclass
class SupervisedInference(InferenceBundle):
    """A trained observation model as a pytree (graphdef and config static, parameters as leaves)."""

    graphdef: nnx.GraphDef = struct.field(pytree_node=False)
    params: Any  # nested dict of arrays: the model's nnx.Param values
    config: SupervisedConfig = struct.field(pytree_node=False)
    module_cls = ObservationModel

    def log_likelihood(self, coms, action, outcome, properties=None) -> jax.Array:
        return log_likelihood(self, coms, action, outcome, properties)

    def sample(self, key, coms, action, properties=None) -> jax.Array:
        return sample(self, key, coms, action, properties)


@jax.jit
def predict(
    sup: SupervisedInference, coms: jax.Array, action: jax.Array, properties: jax.Array | None = None
) -> Gaussian:
    """p(o | a, x, COM) with broadcasting over leading axes.

    Args:
      coms: [..., H] hidden-value hypotheses: COM [m] (H = 2), or COM, friction, mass (H = 4).
      action: [..., A] relative push angles [rad] (A = 1), with contact offsets [m] for a model
        with ``action_dim`` 2; broadcastable against coms[..., :1].
      properties: [..., P] broadcastable, or None for the training mean.
    Returns:
      Gaussian(mean [..., 3], std [..., 3]) over raw outcomes; ... is the broadcast leading shape.
    """
    chex.assert_axis_dimension(coms, -1, sup.config.n_hidden)
    chex.assert_axis_dimension(action, -1, sup.config.action_dim)
    stats = sup.config.stats
    h = sup.config.n_hidden
    require_properties(sup.config, properties)
    props = default_properties(stats, properties, ())
    lead = jnp.broadcast_shapes(coms.shape[:-1], action.shape[:-1], props.shape[:-1])
    model = sup.model()
    x = model.property_input(props)  # once per property row, then broadcast
    pred = model(
        jnp.broadcast_to(jnp.asarray(coms, jnp.float32), (*lead, h)),
        jnp.broadcast_to(action_features(stats, jnp.asarray(action, jnp.float32)),
                         (*lead, action_feature_dim(sup.config.action_dim))),
        jnp.broadcast_to(x, (*lead, x.shape[-1])),
    )
    return denormalize_outcome(stats, pred)


@jax.jit
def log_likelihood(
    sup: SupervisedInference,
    coms: jax.Array,
    action: jax.Array,
    outcome: jax.Array,
    properties: jax.Array | None = None,
) -> jax.Array:
    """log p(outcome | action, x, com_i) for each of P particles.

    coms [P, H], action [A], outcome [3], properties [P_x] or None -> [P] (raw units, nats).
    """
    chex.assert_rank([coms, action, outcome], [2, 1, 1])
    chex.assert_shape(outcome, (OUTCOME_DIM,))
    return predict(sup, coms, action[None], properties).log_prob(outcome)


@jax.jit
def log_likelihood_batch(
    sup: SupervisedInference,
    coms: jax.Array,
    action: jax.Array,
    outcome: jax.Array,
    properties: jax.Array | None = None,
) -> jax.Array:
    """`log_likelihood` for B independent filters at once.

    coms [B, P, H], action [B, A], outcome [B, 3], properties [B, P_x] or None -> [B, P].
    """
    chex.assert_rank([coms, action, outcome], [3, 2, 2])
    chex.assert_equal_shape_prefix([coms, action, outcome], 1)
    props = None if properties is None else properties[:, None]
    return predict(sup, coms, action[:, None], props).log_prob(outcome[:, None])


@jax.jit
def history_log_likelihood(
    sup: SupervisedInference,
    coms: jax.Array,
    history: jax.Array,
    mask: jax.Array,
    properties: jax.Array | None = None,
) -> jax.Array:
    """sum_t mask_t log p(o_t | a_t, x, com_i): the log importance weight of each particle.

    coms [P, H], history [T, A + 3] (angle[, offset], dx, dy, dyaw), mask [T], properties [P_x]
    or None -> [P].
    """
    A = sup.config.action_dim
    chex.assert_rank([coms, history, mask], [2, 2, 1])
    chex.assert_axis_dimension(history, 1, history_dim(A))
    history = jnp.where(mask[:, None], history, 0.0)  # padded rows may hold anything
    pred = predict(sup, coms[:, None], history[None, :, :A], properties)  # [P, T, 3]
    ll = pred.log_prob(history[None, :, A:])
    return jnp.sum(jnp.where(mask[None, :], ll, 0.0), axis=-1)


@jax.jit
def sample(
    sup: SupervisedInference,
    key: jax.Array,
    coms: jax.Array,
    action: jax.Array,
    properties: jax.Array | None = None,
) -> jax.Array:
    """One outcome per particle: coms [P, H], action [A], properties [P_x] or None -> [P, 3]."""
    chex.assert_rank([coms, action], [2, 1])
    return predict(sup, coms, action[None], properties).sample(key)


# --------------------------------------------------------------------------------------------
# Checkpoints.


def save_supervised(path: str | os.PathLike, sup: SupervisedInference, extra_header: dict | None = None) -> None:
    """Write the parameters and config to a checkpoint file (see `npdpw.models.checkpoint`)."""
    header = {"kind": KIND, "config": checkpoint.config_to_dict(sup.config), **(extra_header or {})}
    checkpoint.save_tree(path, {"params": sup.params}, header)


def abstract_params(config: SupervisedConfig) -> tuple[nnx.GraphDef, Any]:
    """(graphdef, params of ShapeDtypeStructs) for `config`, without allocating anything."""
    return module_abstract_params(ObservationModel, config)


def load_supervised(path: str | os.PathLike, config: SupervisedConfig | None = None) -> SupervisedInference:
    """Load from a checkpoint file, a model folder or a run folder (``supervised/best.npz``).

    If `config` is given, the checkpoint's config must equal it. Raises `CheckpointError`.
    """
    file = checkpoint.resolve(path, KIND)
    header = checkpoint.read_header(file)
    if header.get("kind") != KIND:
        raise checkpoint.CheckpointError(f"checkpoint {file} holds a '{header.get('kind')}' model, expected '{KIND}'")
    stored = checkpoint.config_from_dict(SupervisedConfig, header.get("config"), where="config")
    # Fields added since: n_hidden (the object family; 2, the COM only), action_dim and offset_std
    # (the contact offset; 1 and 1.0, the paper's angle-only pushes).
    # shape_vertices and shape_embed (polygons; 0: flat properties).
    expected = checkpoint.without_later_defaults(
        checkpoint.config_to_dict(config if config is not None else stored), header.get("config"),
        checkpoint.config_to_dict(SupervisedConfig()))
    graphdef, template = abstract_params(stored)
    tree, _ = checkpoint.load_tree(file, {"params": template}, kind=KIND, expected_config=expected)
    return SupervisedInference(graphdef, tree["params"], stored)
