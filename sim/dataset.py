"""Push datasets: what `sim.datagen` writes and the models train on.

A dataset holds N objects (blocks with one hidden COM each) and K pushes per object, each push
from rest with the block at the origin, so angles and outcomes are in the block frame of the
pose before the push. Stored as a plain ``.npz`` with no pickled objects; the simulator config
travels beside the arrays as a JSON string.

Fields (shapes in brackets):
  angles:     [N, K] float32  push direction relative to the block's yaw before the push, rad in [0, 2pi)
  offsets:    [N, K] float32  commanded offset of the push line across itself [m] (`sim.push`: along
                              (-sin angle, cos angle), within `sim.push.offset_bound`); the action is
                              (angle, offset). Written only when some offset is non-zero: files
                              without it (angle-only pushes, and every file from before offsets
                              existed) load with zeros
  lengths:    [N, K] float32  the pusher's travel in each push [m] (issue 45: the action (angle,
                              offset, length), shape rows only). Written only when the data was
                              generated with a length range (``config["generation"]["length_range"]``);
                              files without it load with the config's speed x duration
  outcomes:   [N, K, 3] float32  block-frame displacement (dx [m], dy [m], dyaw [rad])
  valid:      [N, K] bool     False where the physics failed; those entries are zero, mask them out
  coms:       [N, 2] float32  COM offset from the geometric centre in the block frame [m] (the label;
                              for the shape family, from the footprint's area centroid)
  properties: [N, P] float32  observable properties x of each object (block half extents hx, hy, hz [m];
                              for the shape family the 18 observable values of a shape row, `sim.shapes`)
  dynamics:   [N, 2] float32  the other hidden values: block-table friction coefficient and mass [kg]
                              (constant but for an object family; files written before the family
                              existed lack it and load with the config's block values)
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import numpy as np

DATASET_VERSION = 1

_ARRAYS = {
    # name: (dtype, rank)
    "angles": (np.float32, 2),
    "outcomes": (np.float32, 3),
    "valid": (np.bool_, 2),
    "coms": (np.float32, 2),
    "properties": (np.float32, 2),
    "dynamics": (np.float32, 2),
    "offsets": (np.float32, 2),
    "lengths": (np.float32, 2),
}
_OPTIONAL = ("dynamics", "offsets", "lengths")


class DatasetError(ValueError):
    """A dataset file is missing, unreadable, of another version, or has inconsistent shapes."""


@dataclasses.dataclass(frozen=True)
class PushDataset:
    """Pushes of N objects, K per object, in the block frame (see the module docstring)."""

    angles: np.ndarray  # [N, K]
    outcomes: np.ndarray  # [N, K, 3]
    valid: np.ndarray  # [N, K]
    coms: np.ndarray  # [N, 2]
    properties: np.ndarray  # [N, P]
    config: dict[str, Any]  # simulator + generation config, JSON-serialisable
    dynamics: np.ndarray | None = None  # [N, 2] (friction, mass); None: the config's block values
    offsets: np.ndarray | None = None  # [N, K] commanded push offsets [m]; None: zeros (angle-only pushes)
    lengths: np.ndarray | None = None  # [N, K] pusher travel [m]; None: the config's speed x duration

    @property
    def n_objects(self) -> int:
        return int(self.angles.shape[0])

    @property
    def n_pushes(self) -> int:
        return int(self.angles.shape[1])

    @property
    def n_invalid(self) -> int:
        return int((~self.valid).sum())

    @property
    def has_offsets(self) -> bool:
        """Whether any push has a non-zero commanded offset (else every push is angle-only)."""
        return bool(np.any(self.offsets != 0))

    @property
    def length_range(self) -> tuple[float, float] | None:
        """(lo, hi) [m] the push lengths were drawn in (issue 45), or None: every push the default."""
        gen = self.config.get("generation", {}) if isinstance(self.config, dict) else {}
        r = gen.get("length_range")
        return None if r is None else (float(r[0]), float(r[1]))

    @property
    def has_lengths(self) -> bool:
        """Whether the pushes have chosen lengths (`length_range`), read by a model with action_dim 3."""
        return self.length_range is not None

    def __post_init__(self):
        if self.dynamics is None:
            block = self.config.get("sim", {}).get("block", {}) if isinstance(self.config, dict) else {}
            row = np.array([block.get("friction", np.nan), block.get("mass", np.nan)], np.float32)
            object.__setattr__(self, "dynamics", np.tile(row, (self.angles.shape[0], 1)))
        if self.offsets is None:
            object.__setattr__(self, "offsets", np.zeros(np.shape(self.angles), np.float32))
        if self.lengths is None:
            pusher = self.config.get("sim", {}).get("pusher", {}) if isinstance(self.config, dict) else {}
            travel = float(pusher.get("speed", 0.1)) * float(pusher.get("duration", 1.5))
            object.__setattr__(self, "lengths", np.full(np.shape(self.angles), travel, np.float32))
        check_shapes(self)

    def hidden(self, dim: int = 2) -> np.ndarray:
        """The hidden values [N, dim] of each object: the COM (dim 2) or COM, friction, mass (dim 4)."""
        if dim == 2:
            return self.coms
        if dim == 4:
            return np.concatenate([self.coms, self.dynamics], axis=1)
        raise DatasetError(f"hidden values have 2 (COM) or 4 (COM, friction, mass) dimensions, not {dim}")

    def subset(self, objects: np.ndarray | slice) -> "PushDataset":
        """The same dataset restricted to some objects (e.g. a train/validation split)."""
        return dataclasses.replace(
            self,
            angles=self.angles[objects],
            outcomes=self.outcomes[objects],
            valid=self.valid[objects],
            coms=self.coms[objects],
            properties=self.properties[objects],
            dynamics=self.dynamics[objects],
            offsets=self.offsets[objects],
            lengths=self.lengths[objects],
        )


def check_shapes(ds: PushDataset) -> None:
    """Raise DatasetError naming the first field whose dtype or shape is inconsistent."""
    for name, (dtype, rank) in _ARRAYS.items():
        a = getattr(ds, name)
        if not isinstance(a, np.ndarray) or a.dtype != dtype or a.ndim != rank:
            raise DatasetError(
                f"dataset field '{name}' must be a rank-{rank} {np.dtype(dtype).name} array, got "
                f"{getattr(a, 'dtype', type(a).__name__)} with shape {getattr(a, 'shape', None)}"
            )
    n, k = ds.angles.shape
    expected = {"outcomes": (n, k, 3), "valid": (n, k), "coms": (n, 2), "dynamics": (n, 2), "offsets": (n, k), "lengths": (n, k)}
    for name, shape in expected.items():
        if getattr(ds, name).shape != shape:
            raise DatasetError(
                f"dataset field '{name}' has shape {getattr(ds, name).shape}, expected {shape} "
                f"for {n} objects x {k} pushes"
            )
    if ds.properties.shape[0] != n:
        raise DatasetError(f"dataset field 'properties' has {ds.properties.shape[0]} rows, expected {n}")
    if not isinstance(ds.config, dict):
        raise DatasetError("dataset field 'config' must be a dict")


def save_dataset(path: str | os.PathLike, ds: PushDataset, *, overwrite: bool = False) -> None:
    """Write `ds` to `path` (.npz, no pickle). Refuses to replace an existing file unless `overwrite`.

    The file is written to a temporary name and renamed, so an interrupted write never leaves a
    half-written dataset under `path`. `offsets` is written only when some offset is non-zero, so an
    angle-only dataset is the same file as before offsets existed.
    """
    path = os.fspath(path)
    if not path.endswith(".npz"):
        raise DatasetError(f"dataset path must end in .npz: {path}")
    if os.path.exists(path) and not overwrite:
        raise DatasetError(f"refusing to overwrite existing dataset {path} (pass overwrite=True)")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path[: -len(".npz")] + ".partial.npz"
    np.savez(
        tmp,
        version=np.array(DATASET_VERSION, np.int64),
        config_json=np.array(json.dumps(ds.config, sort_keys=True)),
        **{name: getattr(ds, name) for name in _ARRAYS
           if (name != "offsets" or ds.has_offsets) and (name != "lengths" or ds.has_lengths)},
    )
    os.replace(tmp, path)


def load_dataset(path: str | os.PathLike) -> PushDataset:
    """Read a dataset written by `save_dataset`; DatasetError says what is wrong with a bad file."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise DatasetError(f"no dataset at {path} (generate one with `python -m sim.datagen`)")
    try:
        with np.load(path, allow_pickle=False) as f:
            files = dict(f.items())
    except Exception as e:  # zipfile / format errors
        raise DatasetError(f"cannot read dataset {path}: {e}") from None
    for name in ["version", "config_json", *_ARRAYS]:
        if name not in files and name not in _OPTIONAL:
            raise DatasetError(f"dataset {path} has no field '{name}'")
    version = int(files["version"])
    if version != DATASET_VERSION:
        raise DatasetError(f"dataset {path} has version {version}, this code reads version {DATASET_VERSION}")
    try:
        config = json.loads(str(files["config_json"]))
    except json.JSONDecodeError as e:
        raise DatasetError(f"dataset {path} has an unreadable config: {e}") from None
    try:
        return PushDataset(config=config, **{name: files[name] for name in _ARRAYS if name in files})
    except DatasetError as e:
        raise DatasetError(f"dataset {path}: {e}") from None
