"""Training both learned models (PNP and supervised) on a `sim.dataset.PushDataset`.

One generic loop (`fit`) trains any model in `MODELS` with optax (gradient clipping, then AdamW
with a linear-warmup + cosine learning-rate schedule). The train step is a pure `jax.jit`
function of the split NNX state (not `nnx.jit`, see NOTES.md). Everything random is a function of
(seed, step): the batch order of epoch e is `default_rng([seed, e]).permutation`, the step key is
`fold_in(key(seed), step)`, so `--resume` from the last checkpoint continues exactly the run that
would have happened without the interruption.

A run folder (``--out``) holds::

    data_config.json      dataset path, fingerprint, simulator config, train/validation split
    <kind>/config.json    {"kind", "model": model config, "train": TrainConfig, "data": fingerprint}
    <kind>/best.npz       parameters with the best validation loss (see `npdpw.models.checkpoint`)
    <kind>/last.npz       full training state: parameters, optimizer state, step, rng, best-val
    <kind>/metrics.jsonl  one line per validation

`fit` refuses a folder that already holds results unless told to resume or overwrite, stops with
`TrainingDiverged` at the first non-finite loss (no checkpoint is written after it), and writes every
file atomically.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import shutil
import time
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from tqdm.auto import tqdm

from npdpw.models import checkpoint, pnp, supervised
from npdpw.models.checkpoint import DATA_CONFIG, CheckpointError



class TrainingDiverged(RuntimeError):
    """The loss became NaN or infinite; the last good checkpoint is left untouched."""


class OutputExistsError(ValueError):
    """The output folder already holds results and neither resume nor overwrite was asked for."""


# --------------------------------------------------------------------------------------------
# Configs and presets.


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings of one model; serialises to JSON in ``<kind>/config.json``."""

    steps: int = 10000
    batch_size: int = 32  # objects per step (all their pushes)
    learning_rate: float = 1e-3  # peak, after warmup
    warmup_steps: int = 300
    end_lr_fraction: float = 0.02  # cosine decay ends at learning_rate * end_lr_fraction
    weight_decay: float = 0.0  # AdamW; 0 is Adam
    grad_clip: float = 1.0  # global-norm clipping
    eval_every: int = 0  # validate every this many steps; 0: once per epoch
    seed: int = 0  # initialisation and training randomness
    # Turn every object's frame by a random angle at every step (`rotate_frames`): outlines, COMs,
    # push angles and outcomes turn together, the same push in a turned world (friction is
    # isotropic: the elliptic cone). For the shape family, whose models can otherwise learn each
    # training outline's outcomes by heart. A field added after checkpoints were written.
    rotate_frames: bool = False

    def __post_init__(self):
        if self.steps < 1 or self.batch_size < 1 or self.warmup_steps < 0 or self.eval_every < 0:
            raise ValueError(f"invalid TrainConfig {self}")
        if not (self.learning_rate > 0 and self.grad_clip > 0 and 0 <= self.end_lr_fraction <= 1):
            raise ValueError(f"invalid TrainConfig {self}")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Which dataset a preset trains on, and how it is generated when missing."""

    path: str = "data/pushes.npz"
    n_objects: int = 1500
    n_pushes: int = 25
    seed: int = 0  # simulator seed when generating
    val_fraction: float = 0.1  # held-out objects for validation (and `evaluate.py context`)
    sim_preset: str = "default"  # `sim.config.PRESETS` name the data is generated with
    # Commanded contact offsets (issue 20): uniform in [-f, f] x `sim.push.offset_bound` per push
    # (`sim.datagen.generate`'s offset_fraction); 0: the paper's pushes through the centre.
    offset_fraction: float = 0.0
    # The shape family: each outline drawn for this many objects with their own COM, friction and
    # mass (`sim.shapes.sample_shapes`), so that no model can learn an outline's hidden values.
    per_shape: int = 1
    # Push lengths (issue 45, the shape family): each push's pusher travel uniform in (lo, hi) [m]
    # (`sim.datagen.generate`'s length_range); None: speed x duration, the paper's 15 cm.
    length_range: tuple[float, float] | None = None


@dataclasses.dataclass(frozen=True)
class Preset:
    """Everything `train.py` needs, by name; model configs get their FeatureStats from the data."""

    name: str
    data: DataConfig
    pnp: pnp.PNPConfig
    supervised: supervised.SupervisedConfig
    pnp_train: TrainConfig
    supervised_train: TrainConfig
    # 0: the objects' properties are a flat vector (half extents). V > 0: they are polygons of at
    # most V vertices, (n, x_0, y_0, ..., hz) [2V + 2]; both models then read them through the
    # order-free `npdpw.models.shape_encoder.ShapeEncoder` (`model_configs` sets their shape_vertices).
    shape_vertices: int = 0


# The supervised model's label statistics when it reads all four hidden values (COM, friction,
# mass) of a family's objects: raw units (the values are O(0.1-1)).
HIDDEN4_STATS = pnp.FeatureStats(com_mean=(0.0,) * 4, com_std=(1.0,) * 4)

PRESETS: dict[str, Preset] = {
    # Seconds on 2 CPU cores; for tests and smoke runs.
    "tiny": Preset(
        name="tiny",
        data=DataConfig(path="data/pushes_tiny.npz", n_objects=48, n_pushes=10, val_fraction=0.25),
        pnp=pnp.PNPConfig(latent_dim=3, hidden=16, embed_layers=1, attention_layers=1, heads=2, decoder_layers=2),
        supervised=supervised.SupervisedConfig(hidden=16, layers=2),
        pnp_train=TrainConfig(steps=30, batch_size=8, learning_rate=3e-3, warmup_steps=5),
        supervised_train=TrainConfig(steps=30, batch_size=8, learning_rate=3e-3, warmup_steps=5),
    ),
    # Sized for <= 30 min on the 2-core CPU for both models (1350 training objects x 25 pushes):
    # measured 2026-12-13 on simulator data, the PNP took 22 min for 12000 steps while other jobs
    # shared the cores (44 ms/step when they did not) and the supervised model ran 60 steps/s.
    "default": Preset(
        name="default",
        data=DataConfig(),
        pnp=pnp.PNPConfig(),
        supervised=supervised.SupervisedConfig(),
        pnp_train=TrainConfig(steps=12000, batch_size=32, learning_rate=1e-3, warmup_steps=300),
        supervised_train=TrainConfig(steps=6000, batch_size=32, learning_rate=1e-3, warmup_steps=200),
    ),
    # The object family (`sim.config.box_family`): extents observable (x), COM, friction and mass
    # hidden. The PNP is conditioned on x; the supervised model gets x and all 4 hidden values.
    # Same architectures as the default, on 2160 training objects x 20 pushes.
    "box_family": Preset(
        name="box_family",
        data=DataConfig(path="data/box_family.npz", n_objects=2400, n_pushes=20, sim_preset="box_family"),
        pnp=pnp.PNPConfig(),
        supervised=supervised.SupervisedConfig(n_hidden=4, stats=HIDDEN4_STATS),
        # 12000 steps (the default's) ended with the validation loss still falling (-2.75 at 6400,
        # -3.14 at 12000): twice as long, about 20 min.
        pnp_train=TrainConfig(steps=24000, batch_size=32, learning_rate=1e-3, warmup_steps=300),
        # 6000 steps left it underfit (best at the last step, and the PNP below its "limit"); it is
        # PFT-DPW's model, so it gets 5x the steps (about 2.5 min).
        supervised_train=TrainConfig(steps=30000, batch_size=32, learning_rate=1e-3, warmup_steps=200),
    ),
    # The action with a contact offset (issue 20): both models read (angle, offset); the default
    # block, architecture and schedule, on pushes whose line runs up to 0.8 of the contacted
    # face's reach off the centre (`sim.push.offset_bound`).
    "offset": Preset(
        name="offset",
        data=DataConfig(path="data/pushes_offset.npz", offset_fraction=0.8),
        pnp=pnp.PNPConfig(action_dim=2),
        supervised=supervised.SupervisedConfig(action_dim=2),
        pnp_train=TrainConfig(steps=12000, batch_size=32, learning_rate=1e-3, warmup_steps=300),
        supervised_train=TrainConfig(steps=6000, batch_size=32, learning_rate=1e-3, warmup_steps=200),
    ),
    # Objects of any flat shape (issues 28 and 36, `sim.config.shape_family`: 8-15 cm, the COM 8 mm or
    # more inside the outline): polygon outlines and height
    # observable, read by both models through the order-free shape encoder; COM, friction and mass
    # hidden (the supervised model gets all four). The box family's architecture and schedule,
    # the PNP 20,000 steps, on 1,800 training objects x 20 angle-only pushes: 500 outlines, each
    # with 4 COMs, every object's frame turned by a random angle at every step (rotate_frames).
    # Without both (one COM per outline, no turning) the models learnt the training outlines by
    # heart: the PNP's validation loss was least at 9,000 steps (0.10) and 1.12 at 20,000 while
    # its training loss fell to -1.13; the supervised model's least at 4,000 (0.69), 12.2 at 30,000.
    "shapes": Preset(
        name="shapes",
        data=DataConfig(path="data/shapes.npz", n_objects=2000, n_pushes=20, sim_preset="shape_family", per_shape=4),
        pnp=pnp.PNPConfig(),
        supervised=supervised.SupervisedConfig(n_hidden=4, stats=HIDDEN4_STATS),
        pnp_train=TrainConfig(steps=20000, batch_size=32, learning_rate=1e-3, warmup_steps=300, rotate_frames=True),
        supervised_train=TrainConfig(steps=30000, batch_size=32, learning_rate=1e-3, warmup_steps=200,
                                     rotate_frames=True),
        shape_vertices=8,
    ),
    # The shape family with the contact-offset action: both models read (angle, offset), offsets
    # uniform in 0.8 of the footprint's extent across each push (`sim.shapes.offset_range`).
    "shapes_offset": Preset(
        name="shapes_offset",
        data=DataConfig(path="data/shapes_offset.npz", n_objects=2000, n_pushes=20, sim_preset="shape_family",
                        offset_fraction=0.8, per_shape=4),
        pnp=pnp.PNPConfig(action_dim=2),
        supervised=supervised.SupervisedConfig(n_hidden=4, action_dim=2,
                                               stats=HIDDEN4_STATS),
        pnp_train=TrainConfig(steps=20000, batch_size=32, learning_rate=1e-3, warmup_steps=300, rotate_frames=True),
        supervised_train=TrainConfig(steps=30000, batch_size=32, learning_rate=1e-3, warmup_steps=200,
                                     rotate_frames=True),
        shape_vertices=8,
    ),
    # For tests and smoke runs of the shape family: "tiny" on polygons.
    "tiny_shapes": Preset(
        name="tiny_shapes",
        data=DataConfig(path="data/shapes_tiny.npz", n_objects=32, n_pushes=8, val_fraction=0.25,
                        sim_preset="shape_family"),
        pnp=pnp.PNPConfig(latent_dim=3, hidden=16, embed_layers=1, attention_layers=1, heads=2, decoder_layers=2),
        supervised=supervised.SupervisedConfig(hidden=16, layers=2, n_hidden=4,
                                               stats=HIDDEN4_STATS),
        pnp_train=TrainConfig(steps=30, batch_size=8, learning_rate=3e-3, warmup_steps=5),
        supervised_train=TrainConfig(steps=30, batch_size=8, learning_rate=3e-3, warmup_steps=5),
        shape_vertices=8,
    ),
    # For tests and smoke runs of the offset action: "tiny" with (angle, offset) actions.
    "tiny_offset": Preset(
        name="tiny_offset",
        data=DataConfig(path="data/pushes_tiny_offset.npz", n_objects=48, n_pushes=10, val_fraction=0.25,
                        offset_fraction=0.8),
        pnp=pnp.PNPConfig(latent_dim=3, hidden=16, embed_layers=1, attention_layers=1, heads=2, decoder_layers=2,
                          action_dim=2),
        supervised=supervised.SupervisedConfig(hidden=16, layers=2, action_dim=2),
        pnp_train=TrainConfig(steps=30, batch_size=8, learning_rate=3e-3, warmup_steps=5),
        supervised_train=TrainConfig(steps=30, batch_size=8, learning_rate=3e-3, warmup_steps=5),
    ),
}


def _stress_family(preset: Preset) -> Preset:
    """``preset`` on the first shape family (issue 28, `sim.config.shape_family_stress`: 5-15 cm, a
    COM anywhere in the material), kept as a stress test: the same models and schedule (the
    checkpoints shipped as checkpoints/shapes_stress and checkpoints/shapes_stress_offset)."""
    name = preset.name.replace("shapes", "shapes_stress", 1)
    return dataclasses.replace(preset, name=name, data=dataclasses.replace(
        preset.data, path=f"data/{name}.npz", sim_preset="shape_family_stress"))


PRESETS.update({p.name: p for p in map(_stress_family, (PRESETS["shapes"], PRESETS["shapes_offset"]))})

# The shape family on twice the objects (issue 36; checkpoints/shapes4k, the shapes preset's models
# since): "shapes" on 4,000 new objects (1,000 outlines x 4, seed 2, so none is in checkpoints/shapes'
# data nor in its seed-1 test sets), the PNP 40,000 steps (25 min on one core). Its validation loss
# was still falling at 20,000 steps on 2,000; on the shared test set the PNP at 10 pushes is
# 20.3 mm against 21.7 (1.10x the limit against 1.18x), docs/shapes.md.
PRESETS["shapes4k"] = dataclasses.replace(
    PRESETS["shapes"], name="shapes4k",
    data=dataclasses.replace(PRESETS["shapes"].data, path="data/shapes4k.npz", n_objects=4000, seed=2),
    pnp_train=dataclasses.replace(PRESETS["shapes"].pnp_train, steps=40000))

# Precise placement (issue 45; checkpoints/shapes_precise, the shapes preset's models since): the
# action (angle, contact offset, length), offsets in 0.8 of the footprint's extent across each push
# and the pusher's travel uniform in 1-15 cm, on shapes4k's 4,000 objects (seed 2) and schedule.
PRESETS["shapes_precise"] = dataclasses.replace(
    PRESETS["shapes4k"], name="shapes_precise",
    data=dataclasses.replace(PRESETS["shapes4k"].data, path="data/shapes_precise.npz", offset_fraction=0.8,
                             length_range=(0.01, 0.15)),
    pnp=pnp.PNPConfig(action_dim=3),
    supervised=supervised.SupervisedConfig(n_hidden=4, action_dim=3, stats=HIDDEN4_STATS))
# The longer push (issue 45, second try): shapes_precise with the pusher's travel uniform in 1-25 cm
# (checkpoints/shapes_precise25). At 1-15 cm the oracle's median chosen push was the 15 cm cap on
# every precise table and its misses ran out of pushes (docs/precise.md).
PRESETS["shapes_precise25"] = dataclasses.replace(
    PRESETS["shapes_precise"], name="shapes_precise25",
    data=dataclasses.replace(PRESETS["shapes_precise"].data, path="data/shapes_precise25.npz",
                             length_range=(0.01, 0.25)))
# The paddle (issue 45, third try): shapes_precise25 pushed with a flat paddle 8 cm wide
# (`sim.config.shape_family_paddle`) instead of the capsule (checkpoints/shapes_paddle). With the
# capsule a 25 cm push through the COM moves a shape 8-10 cm (it turns off the point contact and
# slides past), and the 25 cm range gained nothing over 15 cm (docs/precise.md).
PRESETS["shapes_paddle"] = dataclasses.replace(
    PRESETS["shapes_precise25"], name="shapes_paddle",
    data=dataclasses.replace(PRESETS["shapes_precise25"].data, path="data/shapes_paddle.npz",
                             sim_preset="shape_family_paddle"))
# For tests and smoke runs of the precise action: "tiny_shapes" with (angle, offset, length) actions.
PRESETS["tiny_precise"] = dataclasses.replace(
    PRESETS["tiny_shapes"], name="tiny_precise",
    data=dataclasses.replace(PRESETS["tiny_shapes"].data, path="data/shapes_tiny_precise.npz", offset_fraction=0.8,
                             length_range=(0.01, 0.15)),
    pnp=dataclasses.replace(PRESETS["tiny_shapes"].pnp, action_dim=3),
    supervised=dataclasses.replace(PRESETS["tiny_shapes"].supervised, action_dim=3))


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """How to build, train, save and load one kind of model."""

    kind: str
    config_cls: type
    module_cls: type  # module_cls(config, rngs=...) -> nnx.Module with .config
    loss: Callable  # loss(module, PushBatch, key) -> (scalar, metrics dict incl. 'loss')
    inference_cls: type  # .from_model(module) -> pytree bundle
    save: Callable  # save(path, bundle, extra_header)
    abstract_params: Callable  # abstract_params(config) -> (graphdef, params template)


MODELS: dict[str, ModelSpec] = {
    "pnp": ModelSpec(
        "pnp", pnp.PNPConfig, pnp.PNP, pnp.elbo_loss, pnp.PNPInference, pnp.save_pnp, pnp.abstract_params
    ),
    "supervised": ModelSpec(
        "supervised",
        supervised.SupervisedConfig,
        supervised.ObservationModel,
        supervised.nll_loss,
        supervised.SupervisedInference,
        supervised.save_supervised,
        supervised.abstract_params,
    ),
}


# --------------------------------------------------------------------------------------------
# Data.


def split_objects(n_objects: int, val_fraction: float, seed: int, group: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Disjoint (train [N_train], validation [N_val]) object indices, sorted, at least one each.

    ``group`` k > 1: consecutive runs of k objects (one outline each, `sim.shapes.sample_shapes`'
    per_shape) go to the same side, so validation outlines are never trained on."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    if group > 1:
        n_groups = -(-n_objects // group)
        g_train, g_val = split_objects(n_groups, val_fraction, seed)
        expand = lambda g: np.array([i for j in g for i in range(j * group, min((j + 1) * group, n_objects))], int)
        return expand(g_train), expand(g_val)
    n_val = min(max(1, int(round(n_objects * val_fraction))), n_objects - 1)
    if n_val < 1:
        raise ValueError(f"need at least 2 objects to split, got {n_objects}")
    perm = np.random.default_rng([seed, 0x5EED]).permutation(n_objects)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def dataset_fingerprint(ds) -> str:
    """sha256 over the dataset's arrays (not its config): identifies the data a model saw. The
    hidden dynamics (friction, mass) count only for an object family (they are constant otherwise,
    and fingerprints from before the family existed stay valid), the contact offsets only where
    some are non-zero."""
    h = hashlib.sha256()
    family = _has_family(ds)
    # The commanded contact offsets (issue 20) count only where some are non-zero, so angle-only
    # datasets keep their fingerprints.
    offsets = getattr(ds, "offsets", None)
    with_offsets = offsets is not None and bool(np.any(np.asarray(offsets) != 0))
    for name in (("angles", "outcomes", "valid", "coms", "properties") + (("dynamics",) if family else ())
                 + (("offsets",) if with_offsets else ()) + (("lengths",) if getattr(ds, "has_lengths", False) else ())):
        a = np.ascontiguousarray(getattr(ds, name))
        h.update(f"{name}{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _config_section(ds, name: str) -> dict:
    """A section ("sim", "generation") of a dataset's config; {} where it has none."""
    return (ds.config.get(name) or {}) if isinstance(ds.config, dict) else {}


def _has_family(ds) -> bool:
    """Whether a dataset's objects are sampled whole (the box or the shape family: friction and
    mass hidden and varying)."""
    sim = _config_section(ds, "sim")
    return sim.get("family") is not None or sim.get("shapes") is not None


def check_data_for_preset(ds, preset: Preset) -> None:
    """ValueError when a preset whose supervised model reads all hidden values (the object family)
    is given a dataset without a family, whose friction and mass never vary, or when the preset's
    action (angle, or angle and contact offset) is not the data's, or when the preset reads polygons
    (shape_vertices V > 0) and the data's properties are not [2V + 2] long."""
    family = _has_family(ds)
    has_offsets = bool(getattr(ds, "has_offsets", False))
    n_props, V = int(ds.properties.shape[1]), preset.shape_vertices
    if V and n_props != 2 * V + 2:
        raise ValueError(f"preset {preset.name!r} reads polygons of at most {V} vertices ({2 * V + 2} properties: "
                         f"n, x_0, y_0, ..., hz), but this dataset's objects have {n_props} properties")
    has_lengths = bool(getattr(ds, "has_lengths", False))
    if preset.pnp.action_dim == 3 and not (has_offsets and has_lengths):
        raise ValueError(f"preset {preset.name!r} learns from (angle, contact offset, length) actions, but this "
                         f"dataset's pushes have no {'lengths' if has_offsets else 'contact offsets'} (generate one "
                         f"with `python -m sim.datagen --offset-fraction 0.8 --length-range 0.01 0.15`)")
    if preset.pnp.action_dim < 3 and has_lengths:
        raise ValueError(f"preset {preset.name!r} learns from pushes of one length, but this dataset's pushes have "
                         f"chosen lengths (train it with --preset shapes_precise)")
    if preset.pnp.action_dim == 2 and not has_offsets:
        raise ValueError(f"preset {preset.name!r} learns from (angle, contact offset) actions, but every push of this "
                         f"dataset runs through the centre (generate one with `python -m sim.datagen "
                         f"--offset-fraction 0.8`)")
    if preset.pnp.action_dim == 1 and has_offsets:
        raise ValueError(f"preset {preset.name!r} learns from push angles alone, but this dataset's pushes have "
                         f"contact offsets (train it with --preset offset)")
    if preset.supervised.n_hidden > 2 and not family:
        raise ValueError(f"preset {preset.name!r} learns from friction and mass as well as the COM, but this "
                         f"dataset's objects have no family (generate one with `python -m sim.datagen --preset "
                         f"{preset.data.sim_preset}`)")


def to_batch(ds, n_hidden: int = 2) -> pnp.PushBatch:
    """The whole dataset as one `PushBatch` of float32 / bool device arrays, with the hidden label
    of `n_hidden` dimensions (`PushDataset.hidden`)."""
    return pnp.PushBatch(
        angles=jnp.asarray(ds.angles, jnp.float32),
        outcomes=jnp.asarray(ds.outcomes, jnp.float32),
        valid=jnp.asarray(ds.valid, bool),
        coms=jnp.asarray(ds.hidden(n_hidden), jnp.float32),
        properties=jnp.asarray(ds.properties, jnp.float32),
        offsets=None if getattr(ds, "offsets", None) is None else jnp.asarray(ds.offsets, jnp.float32),
        lengths=jnp.asarray(ds.lengths, jnp.float32) if getattr(ds, "has_lengths", False) else None,
    )


def batch_indices(seed: int, step: int, n: int, batch_size: int, _cache: dict | None = None) -> np.ndarray:
    """Objects of training step `step`: a slice of epoch `step // (n // batch_size)`'s permutation."""
    per_epoch = n // batch_size
    epoch, i = divmod(step, per_epoch)
    if _cache is not None and _cache.get("epoch") == epoch:
        perm = _cache["perm"]
    else:
        perm = np.random.default_rng([seed, epoch]).permutation(n)
        if _cache is not None:
            _cache.update(epoch=epoch, perm=perm)
    return perm[i * batch_size : (i + 1) * batch_size]


# --------------------------------------------------------------------------------------------
# Optimisation.


def schedule(cfg: TrainConfig) -> optax.Schedule:
    """Linear warmup from 0 to `learning_rate`, then cosine decay to `end_lr_fraction` of it."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=cfg.learning_rate,
        warmup_steps=cfg.warmup_steps,
        decay_steps=max(cfg.steps, cfg.warmup_steps + 1),
        end_value=cfg.learning_rate * cfg.end_lr_fraction,
    )


class OptimizerConfig(NamedTuple):
    """The part of TrainConfig the compiled step depends on (the schedule is fed per step)."""

    grad_clip: float
    weight_decay: float

    @classmethod
    def of(cls, cfg: TrainConfig) -> "OptimizerConfig":
        return cls(cfg.grad_clip, cfg.weight_decay)


def make_optimizer(cfg: TrainConfig | OptimizerConfig) -> optax.GradientTransformation:
    """AdamW without its learning rate: clip_by_global_norm, scale_by_adam, add_decayed_weights.

    `train_step` multiplies the result by -schedule(cfg)(step) (= optax.adamw on the schedule), so
    the compiled step does not depend on the schedule's settings.
    """
    return optax.chain(
        optax.clip_by_global_norm(cfg.grad_clip),
        optax.scale_by_adam(),
        optax.add_decayed_weights(cfg.weight_decay),
    )


class TrainState(NamedTuple):
    params: Any  # nested dict of arrays (nnx.Param values)
    opt_state: Any  # optax state of `make_optimizer`
    step: jax.Array  # [] int32, steps taken


def rotate_frames(batch: pnp.PushBatch, key: jax.Array) -> pnp.PushBatch:
    """Each object of a batch of shapes (properties [B, 18]: n, outline, hz; `sim.shapes`) in its
    frame turned by its own random angle theta [B]: the outline's vertices and the COM (the
    label's first two values) turn by theta, relative push angles gain theta, outcomes' (dx, dy)
    turn by theta; dyaw, offsets (along the turned push's normal), friction and mass stay."""
    th = jax.random.uniform(key, batch.angles.shape[:1], jnp.float32, 0.0, 2 * np.pi)
    c, s = jnp.cos(th), jnp.sin(th)

    def turn(x, y, cc, ss):
        return cc * x - ss * y, ss * x + cc * y

    dx, dy = turn(batch.outcomes[..., 0], batch.outcomes[..., 1], c[:, None], s[:, None])
    outcomes = jnp.stack([dx, dy, batch.outcomes[..., 2]], axis=-1)
    vx, vy = turn(batch.properties[:, 1:-1:2], batch.properties[:, 2:-1:2], c[:, None], s[:, None])
    verts = jnp.stack([vx, vy], axis=-1).reshape(vx.shape[0], -1)
    properties = jnp.concatenate([batch.properties[:, :1], verts, batch.properties[:, -1:]], axis=1)
    cx, cy = turn(batch.coms[:, 0], batch.coms[:, 1], c, s)
    coms = jnp.concatenate([jnp.stack([cx, cy], axis=1), batch.coms[:, 2:]], axis=1)
    return batch._replace(angles=batch.angles + th[:, None], outcomes=outcomes, properties=properties, coms=coms)


@functools.partial(jax.jit, static_argnames=("spec", "optimizer", "rotate"))
def train_step(
    spec: ModelSpec,
    optimizer: OptimizerConfig,
    graphdef: nnx.GraphDef,
    state: TrainState,
    data: pnp.PushBatch,
    idx: jax.Array,
    base_key: jax.Array,
    learning_rate: jax.Array,
    rotate: bool = False,
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimiser step on the objects `idx` [B] of `data` (the whole training split on device).

    learning_rate: [] this step's learning rate, `schedule(cfg)(state.step)`. rotate: turn each
    object's frame by a random angle first (`rotate_frames`, `TrainConfig.rotate_frames`).
    """
    tx = make_optimizer(optimizer)
    key = jax.random.fold_in(base_key, state.step)
    batch = jax.tree.map(lambda a: a[idx], data)
    if rotate:
        batch = rotate_frames(batch, jax.random.fold_in(key, 0x707))

    def loss_of(params):
        return spec.loss(nnx.merge(graphdef, params), batch, key)

    (_, metrics), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = jax.tree.map(lambda p, u: p - learning_rate * u, state.params, updates)
    metrics = dict(metrics, grad_norm=optax.tree.norm(grads))
    return TrainState(params, opt_state, state.step + 1), metrics


@functools.partial(jax.jit, static_argnames=("spec",))
def eval_step(spec: ModelSpec, graphdef: nnx.GraphDef, params: Any, data: pnp.PushBatch, key: jax.Array) -> dict:
    """The training objective's metrics on `data` (e.g. the validation split) with a fixed key."""
    return spec.loss(nnx.merge(graphdef, params), data, key)[1]


# --------------------------------------------------------------------------------------------
# The loop.


def _write_json(path: str, obj: Any) -> None:
    tmp = path + ".partial"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.write("\n")
    os.replace(tmp, path)


def _read_json(path: str) -> Any:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"cannot read {path}: {e}") from None


def _finite(x: float) -> bool:
    return math.isfinite(x)


def fit(
    spec: ModelSpec,
    model_config: Any,
    train_config: TrainConfig,
    train_data,
    val_data,
    model_dir: str,
    *,
    data_info: dict[str, Any] | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    stop_at_step: int | None = None,
) -> dict[str, Any]:
    """Train one model; checkpoints and metrics go to `model_dir`.

    Args:
      spec: which model (`MODELS[kind]`).
      model_config: its config, with FeatureStats of the training split.
      train_config: optimisation settings.
      train_data, val_data: `PushDataset`s (training objects, held-out objects).
      model_dir: output folder of this model (``<out>/<kind>``).
      data_info: JSON facts about the data (fingerprint...), stored with every checkpoint and
        checked on resume.
      resume: continue from ``last.npz`` if there is one (a fresh start otherwise).
      overwrite: delete an existing `model_dir` first.
      progress: show a tqdm bar.
      stop_at_step: stop (saving ``last.npz``) once this many steps are done, as if interrupted.
    Returns:
      A JSON-able summary: steps, best_val, best_step, seconds, steps_per_second, complete.
    Raises:
      OutputExistsError, CheckpointError (resume into a different config / data), TrainingDiverged.
    """
    data_info = data_info or {}
    if train_data.n_objects < train_config.batch_size:
        raise ValueError(
            f"batch_size {train_config.batch_size} exceeds the {train_data.n_objects} training objects"
        )
    config_json = {
        "kind": spec.kind,
        "model": checkpoint.config_to_dict(model_config),
        "train": checkpoint.config_to_dict(train_config),
        "data": data_info,
    }
    config_path = os.path.join(model_dir, "config.json")
    last_path = os.path.join(model_dir, "last.npz")
    best_path = os.path.join(model_dir, "best.npz")
    metrics_path = os.path.join(model_dir, "metrics.jsonl")

    has_results = os.path.isdir(model_dir) and bool(os.listdir(model_dir))
    resuming = resume and os.path.exists(last_path)
    if resuming:
        m = checkpoint.first_mismatch(_read_json(config_path), config_json, labels=("the run has", "now"))
        if m:
            raise CheckpointError(f"cannot resume {model_dir} with another config: {m}")
    elif has_results:
        if overwrite:
            shutil.rmtree(model_dir)
        elif resume:
            raise CheckpointError(f"cannot resume {model_dir}: it has no last.npz (pass --overwrite to start again)")
        else:
            raise OutputExistsError(
                f"{model_dir} already holds results; pass --resume to continue or --overwrite to replace them"
            )
    os.makedirs(model_dir, exist_ok=True)

    tx, opt_cfg = make_optimizer(train_config), OptimizerConfig.of(train_config)
    lr_table = np.asarray(schedule(train_config)(np.arange(train_config.steps + 1)), np.float32)
    graphdef, abstract = spec.abstract_params(model_config)
    base_key = jax.random.fold_in(jax.random.key(train_config.seed), 1)
    best_val, best_step, elapsed0 = math.inf, -1, 0.0

    if resuming:
        template = {
            "state": TrainState(abstract, jax.eval_shape(tx.init, abstract), jax.ShapeDtypeStruct((), jnp.int32)),
            "key": jax.ShapeDtypeStruct(jax.random.key_data(base_key).shape, jnp.uint32),
        }
        tree, header = checkpoint.load_tree(last_path, template, kind=f"train_state/{spec.kind}", expected_config=config_json)
        state = tree["state"]
        base_key = jax.random.wrap_key_data(tree["key"])
        best_val = math.inf if header["best_val"] is None else float(header["best_val"])
        best_step, elapsed0 = int(header["best_step"]), float(header["elapsed_s"])
    else:
        params = pnp.init_params(spec.module_cls, model_config, train_config.seed)
        state = TrainState(params, tx.init(params), jnp.zeros((), jnp.int32))
        _write_json(config_path, config_json)
        open(metrics_path, "w").close()

    n_hidden = getattr(model_config, "n_hidden", 2)
    train = to_batch(train_data, n_hidden)
    val = to_batch(val_data, n_hidden)
    val_key = jax.random.key(0x7A1)
    n_train, bs = train_data.n_objects, train_config.batch_size
    per_epoch = n_train // bs
    eval_every = train_config.eval_every or per_epoch
    total = train_config.steps
    step = int(state.step)
    perm_cache: dict = {}
    t0 = time.perf_counter()
    run_loss, run_n = 0.0, 0

    def elapsed() -> float:
        return elapsed0 + time.perf_counter() - t0

    def save_last(state: TrainState) -> None:
        header = {
            "kind": f"train_state/{spec.kind}",
            "config": config_json,
            "step": int(state.step),
            "best_val": None if not _finite(best_val) else best_val,
            "best_step": best_step,
            "elapsed_s": elapsed(),
        }
        checkpoint.save_tree(last_path, {"state": state, "key": jax.random.key_data(base_key)}, header)

    def validate(state: TrainState) -> dict[str, float]:
        nonlocal best_val, best_step, run_loss, run_n
        metrics = {k: float(v) for k, v in eval_step(spec, graphdef, state.params, val, val_key).items()}
        s = int(state.step)
        if not _finite(metrics["loss"]):
            raise TrainingDiverged(f"{spec.kind}: validation loss is {metrics['loss']} at step {s}; kept {best_path}")
        record = {
            "step": s,
            "epoch": s / per_epoch,
            "train_loss": run_loss / run_n if run_n else None,
            "val": metrics,
            "lr": float(lr_table[min(s, total)]),
            "elapsed_s": round(elapsed(), 3),
        }
        run_loss, run_n = 0.0, 0
        if metrics["loss"] < best_val:
            best_val, best_step = metrics["loss"], s
            model = nnx.merge(graphdef, state.params)
            spec.save(best_path, spec.inference_cls.from_model(model), {"step": s, "val": metrics, "data": data_info})
        record["best_val"] = best_val
        with open(metrics_path, "a") as f:
            f.write(json.dumps(record) + "\n")
        save_last(state)
        return metrics

    if not resuming:
        validate(state)

    bar = tqdm(total=total, initial=step, desc=spec.kind, disable=not progress, dynamic_ncols=True, mininterval=0.5)
    ema, steps_run, t_loop = None, 0, time.perf_counter()
    try:
        while step < total and (stop_at_step is None or step < stop_at_step):
            idx = jnp.asarray(batch_indices(train_config.seed, step, n_train, bs, perm_cache))
            new_state, metrics = train_step(spec, opt_cfg, graphdef, state, train, idx, base_key, lr_table[step],
                                            train_config.rotate_frames)
            loss = float(metrics["loss"])
            if not _finite(loss):
                raise TrainingDiverged(
                    f"{spec.kind}: loss is {loss} at step {step}; stopped without saving (last good checkpoint: {last_path})"
                )
            state, step, steps_run = new_state, step + 1, steps_run + 1
            run_loss, run_n = run_loss + loss, run_n + 1
            ema = loss if ema is None else 0.98 * ema + 0.02 * loss
            if step % eval_every == 0 or step == total:
                val_metrics = validate(state)
                bar.set_postfix(loss=f"{ema:.3f}", val=f"{val_metrics['loss']:.3f}", best=f"{best_val:.3f}")
            elif step % 10 == 0:
                bar.set_postfix(loss=f"{ema:.3f}", best=f"{best_val:.3f}")
            bar.update(1)
        if step < total:
            save_last(state)
    except KeyboardInterrupt:
        save_last(state)
        raise
    finally:
        bar.close()
    loop_s = time.perf_counter() - t_loop
    return {
        "kind": spec.kind,
        "steps": step,
        "complete": step >= total,
        "best_val": best_val if _finite(best_val) else None,
        "best_step": best_step,
        "seconds": round(elapsed(), 2),
        "steps_per_second": round(steps_run / loop_s, 2) if steps_run and loop_s > 0 else None,
        "model_dir": model_dir,
    }


# --------------------------------------------------------------------------------------------
# A whole run: split, statistics, both models.


def data_info(ds, data_path: str | None, val_fraction: float, split_seed: int) -> dict[str, Any]:
    """The data facts stored in ``data_config.json`` (without the split arrays)."""
    return {
        "path": None if data_path is None else os.path.abspath(data_path),
        "fingerprint": dataset_fingerprint(ds),
        "n_objects": ds.n_objects,
        "n_pushes": ds.n_pushes,
        "n_properties": int(ds.properties.shape[1]),
        "val_fraction": val_fraction,
        "split_seed": split_seed,
    }


def model_configs(preset: Preset, stats: pnp.FeatureStats, n_properties: int, **pnp_overrides) -> dict[str, Any]:
    """The preset's model configs with the data's statistics (and the preset's shape_vertices) filled in."""
    shape = {"shape_vertices": preset.shape_vertices} if preset.shape_vertices else {}
    return {
        "pnp": dataclasses.replace(preset.pnp, stats=stats, n_properties=n_properties, **shape, **pnp_overrides),
        "supervised": dataclasses.replace(preset.supervised, stats=stats, n_properties=n_properties, **shape),
    }


def train_run(
    ds,
    out_dir: str,
    *,
    kinds: tuple[str, ...] = ("pnp", "supervised"),
    configs: dict[str, Any] | None = None,
    train_configs: dict[str, TrainConfig],
    preset: Preset | None = None,
    data_path: str | None = None,
    val_fraction: float = 0.1,
    split_seed: int = 0,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    stop_at_step: int | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Split `ds`, write ``data_config.json`` and `fit` each model kind into ``out_dir/<kind>``.

    `configs` maps kind -> model config; when None they come from `preset` with the training split's
    statistics. Returns {kind: fit summary}.
    """
    info = data_info(ds, data_path, val_fraction, split_seed)
    dc_path = os.path.join(out_dir, DATA_CONFIG)
    if os.path.exists(dc_path):
        stored = _read_json(dc_path)
        same = stored.get("fingerprint") == info["fingerprint"] and stored.get("val_fraction") == val_fraction and stored.get("split_seed") == split_seed
        if resume and not same:
            raise CheckpointError(
                f"cannot resume {out_dir}: it was trained on other data or another split "
                f"(fingerprint {stored.get('fingerprint', '?')[:12]}, now {info['fingerprint'][:12]})"
            )
        if not resume and not overwrite:
            raise OutputExistsError(
                f"{out_dir} already holds results; pass --resume to continue or --overwrite to replace them"
            )
        if overwrite and not same:  # results of the other models would be stale
            for kind in MODELS:
                shutil.rmtree(os.path.join(out_dir, kind), ignore_errors=True)
    elif resume and any(os.path.exists(os.path.join(out_dir, k)) for k in MODELS):
        raise CheckpointError(f"cannot resume {out_dir}: it has no {DATA_CONFIG}")
    per_shape = int(_config_section(ds, "generation").get("per_shape", 1))
    train_idx, val_idx = split_objects(ds.n_objects, val_fraction, split_seed, group=per_shape)
    os.makedirs(out_dir, exist_ok=True)
    _write_json(dc_path, {**info, "sim_config": ds.config, "train_objects": train_idx.tolist(), "val_objects": val_idx.tolist()})
    train_ds, val_ds = ds.subset(train_idx), ds.subset(val_idx)
    if configs is None:
        if preset is None:
            raise ValueError("pass configs or a preset")
        stats = pnp.FeatureStats.from_dataset(train_ds, preset.supervised.n_hidden)
        configs = model_configs(preset, stats, int(ds.properties.shape[1]))
    fingerprint = {"fingerprint": info["fingerprint"], "val_fraction": val_fraction, "split_seed": split_seed}
    results = {}
    for kind in kinds:
        log(f"training {kind}: {train_ds.n_objects} objects ({val_ds.n_objects} held out) x {ds.n_pushes} pushes, "
            f"{train_configs[kind].steps} steps of {train_configs[kind].batch_size}")
        results[kind] = fit(
            MODELS[kind], configs[kind], train_configs[kind], train_ds, val_ds, os.path.join(out_dir, kind),
            data_info=fingerprint, resume=resume, overwrite=overwrite, progress=progress, stop_at_step=stop_at_step,
        )
    return results
