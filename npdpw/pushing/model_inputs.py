"""What the planners feed the trained models: a network conditioned on one object, batched
property rows, relative actions, the offset an observed push passes on, and the supervised
model's prediction for one hidden vector.

The lower room that NPT-DPW (`npt`), PFT-DPW and the oracle (`pft`), the greedy baseline
(`baselines`) and open-loop CEM (`cem`) all import, so no planner imports another's helpers.

For an object family (`sim.config.FamilyConfig`) each trial has its own object: the agents
condition on its observable properties x (half extents) through ``params`` =
`Conditioned(network, x)`, and PFT-DPW's particles span every hidden value (COM, friction, mass)
with a uniform prior (`sim.objects.hidden_prior_box`). For the shape family (`sim.shapes`) x is
the outline and height, and the particles' COMs are uniform over the footprint's material
(`sim.shapes.hidden_prior`). With one block, ``params`` is the bare network.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from npdpw.models import supervised as sup_lib
from sim import objects as sim_objects
from sim import shapes as sim_shapes
from sim.config import SimConfig, angle_wrap


class Conditioned(NamedTuple):
    """A network and the observable properties x [P] of the object planned for (an object family).

    The planners' ``params`` when objects differ; x is a leaf, so a new object does not recompile.
    """

    net: Any  # PNPInference or SupervisedInference
    properties: jax.Array  # [P]


def split_params(params) -> tuple[Any, jax.Array | None]:
    """(network, properties [P] or None: the training mean) of a bare network or `Conditioned`."""
    if isinstance(params, Conditioned):
        return params.net, params.properties
    return params, None


def model_rows(x: jax.Array | None, b: int) -> jax.Array | None:
    """Properties [P] as [b, P] (None stays None)."""
    return None if x is None else jnp.broadcast_to(x, (b, x.shape[-1]))


def object_properties(sim: SimConfig, true_object) -> jax.Array | None:
    """The observable properties x of a trial's object: the half extents [3] of an object row [7]
    for a box family, the outline and height [18] of a shape row [22] for the shape family
    (`sim.shapes`); None (the training mean) for a single block."""
    if sim.family is None and sim.shapes is None:
        return None
    layout = sim_objects.row_layout(sim)
    row = np.ravel(np.asarray(true_object, np.float64)) if true_object is not None else None
    if row is None or row.shape != (layout.dim,):
        raise ValueError(f"an object family's agents need the trial's object row [{layout.dim}] "
                         f"(sim.objects, sim.shapes), got {None if row is None else row.shape}")
    return jnp.asarray(row[layout.properties], jnp.float32)


def shape_outline(params):
    """A shape's observable properties [18] (`sim.shapes`) from a planner's ``params`` (a
    `Conditioned` network), for `PushProblem.random_actions`; None for boxes (their x is 3 long,
    or absent). Decided from static shapes, so it costs nothing under jit."""
    x = split_params(params)[1]
    return x if x is not None and x.shape[-1] == sim_shapes.SHAPE_PROPERTY_DIM else None


def conditioned(net, properties):
    """`Conditioned(net, properties)`, or the bare network when properties is None."""
    return net if properties is None else Conditioned(net, properties)


def relative_actions(actions: jax.Array, yaw: jax.Array) -> jax.Array:
    """What the models read of world actions [..., A] (angle, offset[, length]) at yaws [...]:
    (relative angle ``angle_wrap(angle - yaw)``, offset[, length]) [..., A]. (Angle-only actions
    keep their own, older expression at each call site, so their computation is unchanged.)"""
    if actions.shape[-1] == 2:
        return jnp.stack([angle_wrap(actions[..., 0] - yaw), actions[..., 1]], axis=-1)
    return jnp.concatenate([angle_wrap(actions[..., 0] - yaw)[..., None], actions[..., 1:]], axis=-1)


def model_action_dim(model) -> int:
    """``action_dim`` of a network or a `Conditioned` one."""
    return split_params(model)[0].config.action_dim


def length_arg(action_dim: int, length, length_range: tuple[float, float] | None = None) -> float | None:
    """The push length [m] an observed push passes on: None below 3-D actions (ValueError if one is
    given: such a model cannot read it), a float for 3-D ones (ValueError if missing, or outside
    ``length_range``, the lengths the models were trained on)."""
    if action_dim < 3:
        if length is not None:
            raise ValueError(f"a planner whose models read no push length (action_dim {action_dim}) was given a push "
                             f"of length {float(length):g} m (train them with train.py --preset shapes_paddle)")
        return None
    if length is None:
        raise ValueError("a planner with 3-D actions (angle, offset, length) needs each observed push's length")
    length = float(length)
    if length_range is not None and not (length_range[0] - 1e-6 <= length <= length_range[1] + 1e-6):
        raise ValueError(f"push length {length:g} m is outside the lengths the models were trained on "
                         f"[{length_range[0]:g}, {length_range[1]:g}] m")
    return length


def offset_arg(action_dim: int, offset) -> float | None:
    """The offset an observed push passes on: None for angle-only actions (ValueError if it is not
    0: an angle-only model cannot read it), a float for 2-D and 3-D ones."""
    if action_dim == 1:
        if offset is not None and float(offset) != 0.0:
            raise ValueError(f"an angle-only planner (action_dim 1) was given a push with offset {float(offset):g} m; "
                             "its models read the angle only (train them with train.py --preset offset)")
        return None
    return 0.0 if offset is None else float(offset)


def sup_predict(sup, com, rel):
    """p(o | a, x, com) for one hidden vector [H] (the COM, or COM, friction, mass) and relative
    angles [K] (or relative actions [K, 2]: angle, offset) -> Gaussian [K, 3]; ``sup`` is a
    `SupervisedInference` or a `Conditioned` one."""
    net, x = split_params(sup)
    return sup_lib.predict(net, com[None], rel[:, None] if rel.ndim == 1 else rel, x)
