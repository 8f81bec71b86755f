"""A leaf value learned from the search's own rollouts (issue 37): `LeafValueNet`.

One network per belief model: ``model`` "supervised" reads a particle's hidden COM [2] (PFT-DPW,
the oracle, ``centred``: their rollouts run from one particle), "pnp" the PNP latent z [Z] that
NPT-DPW's rollout runs with. Both learn the rollout their planner would have run from that
hidden value, so the value still reads the node's belief through the one sample the rollout
would have drawn from it.

The lookahead search values a new node by a 5-push greedy rollout (8 candidate pushes scored
through the model at every push) plus the geodesic cost-to-go where it stops
(`npdpw.pushing.PushProblem.rollout`, ``leaf``). That rollout is most of a simulation's cost. The
leaf value network predicts what it returns, in expectation, from what the search already has at
a node: the block's pose and the table. With it a simulation needs no rollout
(``--search leaf_value=learned rollout_depth=0``): the node's value is one small MLP call.

What it reads (`leaf_features`, [..., F], table-agnostic so that one network serves every table):
  - the geodesic and straight distances to the goal, their difference, the distance past the
    goal's radius, and the geodesic heuristic the rollout ends with (over ``GOAL_REWARD``);
  - the table around the block: ``probe_directions`` x len(``probe_radii``) points, on the table
    or not, laid out in the frame of the geodesic way to the goal (its descent direction), so that
    "an edge 8 cm to the left of the way" reads the same on every table;
  - the block's yaw in that frame (sin, cos of 1, 2 and 4 times it: a square block's faces).
It predicts the rollout's return minus the geodesic heuristic, over ``scale``
(`LeafValueNet.__call__` adds the heuristic back), so where it knows little it falls back towards
the hand-made value.

And the hidden value the rollout would have run with (above), over ``hidden_scale``. The
targets were rolled out at hidden values drawn from the prior (COMs uniform in the footprint, z
from N(0, I); `npdpw.models.value_training`).

The network is `npdpw.models.layers.MLP` (GELU between linear layers), trained with optax; at
planning time `LeafValueNet` applies the same layers as pure jax over constants (its weights are
numpy arrays, hashed by their fingerprint), so it sits inside the frozen, hashable
`PushProblem`. Checkpoints are `npdpw.models.checkpoint` files (``value/supervised.npz`` and
``value/pnp.npz`` of a run folder, no pickle).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from npdpw.models import checkpoint
from npdpw.models.layers import MLP

KIND = "value"
MODELS = ("supervised", "pnp")  # whose hidden value a network reads (`ValueConfig.model`)
TWO_PI = 2.0 * math.pi
GRADIENT_STEP = 0.01  # [m] central differences of the geodesic distance (its grid's resolution)


@dataclasses.dataclass(frozen=True)
class ValueConfig:
    """Architecture and feature layout of the leaf value network (JSON beside the checkpoint).

    Attributes:
      hidden: widths of the hidden layers.
      probe_radii: [m] rings of table probes around the block's centre.
      probe_directions: probes per ring, evenly spaced from the geodesic descent direction.
      scale: the targets' unit (a return of ``scale`` is 1.0 to the network).
      model: whose hidden value it reads: "supervised" (a COM [2]) or "pnp" (the latent z).
      hidden_dim: the hidden value's size (2, or the PNP's latent size).
      hidden_scale: the hidden value's unit (0.05 m for a COM, 1 for z).
    """

    hidden: tuple[int, ...] = (128, 128)
    probe_radii: tuple[float, ...] = (0.05, 0.1, 0.15, 0.25)
    probe_directions: int = 8
    scale: float = 1000.0
    model: str = "supervised"
    hidden_dim: int = 2
    hidden_scale: float = 0.05

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        object.__setattr__(self, "probe_radii", tuple(float(r) for r in self.probe_radii))
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"ValueConfig.hidden must be widths >= 1, got {self.hidden!r}")
        if not self.probe_radii or min(self.probe_radii) <= 0:
            raise ValueError(f"ValueConfig.probe_radii must be distances > 0, got {self.probe_radii!r}")
        if not (isinstance(self.probe_directions, int) and self.probe_directions >= 1):
            raise ValueError(f"ValueConfig.probe_directions must be an int >= 1, got {self.probe_directions!r}")
        if not self.scale > 0:
            raise ValueError(f"ValueConfig.scale must be > 0, got {self.scale!r}")
        if self.model not in MODELS:
            raise ValueError(f"ValueConfig.model must be one of {MODELS}, got {self.model!r}")
        if not (isinstance(self.hidden_dim, int) and self.hidden_dim >= 0) or not self.hidden_scale > 0:
            raise ValueError(f"ValueConfig.hidden_dim must be an int >= 0 and hidden_scale > 0, got "
                             f"{self.hidden_dim!r}, {self.hidden_scale!r}")

    @property
    def feature_dim(self) -> int:
        return 5 + 6 + self.probe_directions * len(self.probe_radii) + self.hidden_dim

    @property
    def sizes(self) -> list[int]:
        return [self.feature_dim, *self.hidden, 1]


def leaf_features(config: ValueConfig, table, pose: jax.Array, heuristic: jax.Array, hidden: jax.Array) -> jax.Array:
    """Features [..., F] of block poses [..., 3] on ``table`` (a `sim.tables.Table`, position goal),
    with the geodesic heuristic value ``heuristic`` [...] there (`PushProblem.leaf` of "geodesic")
    and the hidden values [..., hidden_dim] the rollout would run with."""
    xy = pose[..., :2]
    g = table.geodesic_distance(xy)
    e = table.goal_distance(xy)
    h = GRADIENT_STEP
    dx, dy = jnp.array([h, 0.0], xy.dtype), jnp.array([0.0, h], xy.dtype)
    grad = jnp.stack([table.geodesic_distance(xy + dx) - table.geodesic_distance(xy - dx),
                      table.geodesic_distance(xy + dy) - table.geodesic_distance(xy - dy)], axis=-1) / (2 * h)
    to_goal = jnp.asarray(table.goal, xy.dtype) - xy
    norm = jnp.linalg.norm(grad, axis=-1, keepdims=True)
    way = jnp.where(norm > 1e-3, -grad, to_goal)  # descent direction; at the goal's seed cells, the goal's
    heading = jnp.arctan2(way[..., 1], way[..., 0])  # [...]
    dirs = heading[..., None] + jnp.arange(config.probe_directions, dtype=xy.dtype) * (TWO_PI / config.probe_directions)
    radii = jnp.asarray(config.probe_radii, xy.dtype)
    unit = jnp.stack([jnp.cos(dirs), jnp.sin(dirs)], -1)  # [..., D, 2]
    probes = xy[..., None, None, :] + radii[:, None, None] * unit[..., None, :, :]  # [..., R, D, 2]
    on = table.on_table(probes).astype(xy.dtype).reshape(*xy.shape[:-1], -1)  # [..., R * D]
    phi = pose[..., 2] - heading
    yaw = jnp.stack([f(k * phi) for k in (1.0, 2.0, 4.0) for f in (jnp.sin, jnp.cos)], axis=-1)
    scalars = jnp.stack([g, e, g - e, jnp.maximum(g - table.goal_radius, 0.0),
                         heuristic / config.scale], axis=-1)
    hidden = jnp.broadcast_to(jnp.asarray(hidden, xy.dtype), (*xy.shape[:-1], config.hidden_dim))
    return jnp.concatenate([scalars, yaw, 2.0 * on - 1.0, hidden / config.hidden_scale], axis=-1)


def apply_layers(kernels, biases, x: jax.Array) -> jax.Array:
    """`npdpw.models.layers.MLP` over weight lists: [..., F] -> [..., out] (GELU between layers)."""
    for i, (k, b) in enumerate(zip(kernels, biases)):
        x = (jax.nn.gelu(x) if i else x) @ jnp.asarray(k) + jnp.asarray(b)
    return x


@dataclasses.dataclass(frozen=True, eq=False)
class FrozenMLP:
    """A trained MLP, frozen and hashable (by its config and weights' fingerprint), so it can sit
    in `npdpw.pushing.PushProblem` and be a constant of the search's jitted calls.

    ``kernels`` / ``biases``: numpy arrays of the MLP's layers ([F, H], [H], ..., [H, out], [out]).
    ``info``: the checkpoint header's extra fields (what it was trained on; not compared).
    """

    config: Any
    kernels: tuple
    biases: tuple
    fingerprint: str
    info: dict = dataclasses.field(default_factory=dict)

    def __hash__(self):
        return hash((self.config, self.fingerprint))

    def __eq__(self, other):
        return type(other) is type(self) and (self.config, self.fingerprint) == (other.config, other.fingerprint)


@dataclasses.dataclass(frozen=True, eq=False)
class LeafValueNet(FrozenMLP):
    """A trained leaf value network (`FrozenMLP` of a `ValueConfig`)."""

    def residual(self, features: jax.Array) -> jax.Array:
        """[..., F] -> [...]: the predicted rollout return minus the heuristic, in returns."""
        return self.config.scale * apply_layers(self.kernels, self.biases, features)[..., 0]

    def __call__(self, table, pose: jax.Array, heuristic: jax.Array, hidden: jax.Array) -> jax.Array:
        """The leaf value [...] at poses [..., 3] on ``table`` with the geodesic heuristic [...]
        there and the hidden values [..., hidden_dim] (a COM, or z: ``config.model``)."""
        return heuristic + self.residual(leaf_features(self.config, table, pose, heuristic, hidden))


def init_params(config: ValueConfig, seed: int = 0) -> tuple[nnx.GraphDef, Any]:
    """(graphdef, params) of a new `npdpw.models.layers.MLP` of ``config.sizes``."""
    return nnx.split(MLP(config.sizes, rngs=nnx.Rngs(seed)), nnx.Param)


def weight_lists(params) -> tuple[tuple, tuple]:
    """(kernels, biases) as numpy arrays from an MLP's nnx params (a State or its pure dict)."""
    d = nnx.to_pure_dict(params) if isinstance(params, nnx.State) else params
    layers = d["layers"]
    keys = sorted(layers, key=int)
    return (tuple(np.asarray(layers[k]["kernel"], np.float32) for k in keys),
            tuple(np.asarray(layers[k]["bias"], np.float32) for k in keys))


def weights_fingerprint(kernels, biases) -> str:
    """16 hex digits of sha256 over an MLP's weight lists (`weight_lists`): what identifies a network."""
    h = hashlib.sha256()
    for a in (*kernels, *biases):
        h.update(np.ascontiguousarray(a, np.float32).tobytes())
    return h.hexdigest()[:16]


def from_params(config: ValueConfig, params, info: dict | None = None) -> LeafValueNet:
    kernels, biases = weight_lists(params)
    return LeafValueNet(config, kernels, biases, weights_fingerprint(kernels, biases), dict(info or {}))


def save_mlp(path: str | os.PathLike, kind: str, config, kernels, biases, info: dict) -> None:
    """Write an MLP's weight lists with its config and ``info`` to a checkpoint file of ``kind``
    (`npdpw.models.checkpoint`): the format of the value and the distilled decoder networks."""
    tree = {"params": {"layers": {str(i): {"kernel": k, "bias": b} for i, (k, b) in enumerate(zip(kernels, biases))}}}
    checkpoint.save_tree(path, tree, {"kind": kind, "config": checkpoint.config_to_dict(config), **info})


def load_mlp(path: str | os.PathLike, kind: str, config_cls) -> tuple[Any, Any, dict]:
    """(config, params, info) of a `save_mlp` file of ``kind``; the config's ``sizes`` give the
    layers' shapes. Raises `npdpw.models.checkpoint.CheckpointError`."""
    file = os.fspath(path)
    header = checkpoint.read_header(file)
    if header.get("kind") != kind:
        raise checkpoint.CheckpointError(f"checkpoint {file} holds a '{header.get('kind')}' model, expected '{kind}'")
    config = checkpoint.config_from_dict(config_cls, header.get("config"), where="config")
    sizes = config.sizes
    template = {"params": {"layers": {str(i): {"kernel": jax.ShapeDtypeStruct((a, b), jnp.float32),
                                               "bias": jax.ShapeDtypeStruct((b,), jnp.float32)}
                                      for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:]))}}}
    tree, header = checkpoint.load_tree(file, template, kind=kind)
    info = {k: v for k, v in header.items() if k not in ("format", "version", "kind", "config")}
    return config, tree["params"], info


def save_value(path: str | os.PathLike, net: LeafValueNet) -> None:
    """Write ``net`` to a checkpoint file (`npdpw.models.checkpoint`, kind "value")."""
    save_mlp(path, KIND, net.config, net.kernels, net.biases, net.info)


def load_value(path: str | os.PathLike) -> LeafValueNet:
    """Load from a checkpoint file. Raises `npdpw.models.checkpoint.CheckpointError`."""
    return from_params(*load_mlp(path, KIND, ValueConfig))


def value_path(run: str | os.PathLike, model: str) -> str:
    """Where a run folder keeps the leaf value network of ``model`` ("supervised" or "pnp")."""
    return os.path.join(os.fspath(run), KIND, f"{model}.npz")
