"""Checkpoints: flattened pytrees in a plain ``.npz`` (no pickle) with a JSON header.

Format (version 1). A checkpoint is one file ``NAME.npz``, a zip archive holding

  ``__header__``  a 0-d unicode array with a JSON object::

                    {"format": "npdpw-checkpoint", "version": 1, "kind": "pnp",
                     "config": {...model / training config...}, ...any extra fields...}

  one array per leaf of the saved pytree, named by the leaf's tree path joined with ``/``,
  e.g. ``params/encoder/embed/layers/0/kernel`` (what ``jax.tree_util.keystr(path, simple=True,
  separator="/")`` gives for nested dicts, lists and NamedTuples).

The format is the same as `sim.dataset` uses for datasets: ``numpy.load(path, allow_pickle=False)``
reads it without this package. Files are written to a temporary name and renamed (atomic on POSIX),
so an interrupted write never leaves a half-written checkpoint under the final name; the zip CRC of
every member is checked on read, so a truncated or bit-flipped file is reported, not loaded.

Loading needs a *template*: a pytree of the expected structure whose leaves have ``.shape`` and
``.dtype`` (arrays or `jax.ShapeDtypeStruct`, e.g. from `jax.eval_shape`). Every mismatch (kind,
config field, missing / unexpected leaf, shape, dtype) raises `CheckpointError` with a one-line
message naming it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import types
import typing
import zipfile
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

FORMAT = "npdpw-checkpoint"
VERSION = 1
_HEADER = "__header__"


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, of another format / version, or does not fit the config."""


# --------------------------------------------------------------------------------------------
# Frozen-dataclass configs <-> JSON dicts.


def config_to_dict(config: Any) -> dict[str, Any]:
    """A frozen dataclass config (possibly nested) as a JSON-serialisable dict (tuples -> lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def without_later_defaults(expected: dict[str, Any], found: Any, defaults: dict[str, Any]) -> dict[str, Any]:
    """``expected`` without the fields a checkpoint written before they existed lacks: those absent
    from ``found`` (its header config) whose expected value is the default (``defaults``: the
    `config_to_dict` of the config class with its defaults), recursively. So adding a config field
    with a default that keeps the old behaviour leaves every old checkpoint loadable, and a
    checkpoint that needs another value still has to say so."""
    if not isinstance(found, dict) or not isinstance(defaults, dict):
        return expected
    out = {}
    for k, v in expected.items():
        if k not in found and k in defaults and v == defaults[k]:
            continue
        out[k] = without_later_defaults(v, found.get(k), defaults.get(k)) if isinstance(v, dict) else v
    return out


def _coerce(tp: Any, value: Any, where: str) -> Any:
    """Convert a JSON value to the annotated type `tp` (dataclasses, tuples, optionals, scalars)."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return config_from_dict(tp, value, where=where)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _coerce(inner, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise CheckpointError(f"config field '{where}' must be a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, where) for v in value)
        if len(args) != len(value):
            raise CheckpointError(f"config field '{where}' must have {len(args)} entries, got {len(value)}")
        return tuple(_coerce(a, v, where) for a, v in zip(args, value))
    if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if tp in (int, bool, str) and type(value) is not tp:
        raise CheckpointError(f"config field '{where}' must be {tp.__name__}, got {value!r}")
    return value


def config_from_dict(cls: type, data: Any, *, where: str = "") -> Any:
    """Rebuild a frozen dataclass config from `config_to_dict`'s output; unknown keys are an error."""
    if not isinstance(data, dict):
        raise CheckpointError(f"config '{where or cls.__name__}' must be a JSON object, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - fields)
    if unknown:
        raise CheckpointError(f"config '{where or cls.__name__}' has unknown field '{unknown[0]}'")
    kwargs = {k: _coerce(hints[k], v, f"{where}.{k}" if where else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"config '{where or cls.__name__}' is invalid: {e}") from None


def first_mismatch(
    expected: Any, found: Any, prefix: str = "", labels: tuple[str, str] = ("expected", "found")
) -> str | None:
    """The first field where two JSON-like values differ, as ``'a.b: expected X, found Y'``; else None."""
    e_, f_ = labels
    if isinstance(expected, dict) and isinstance(found, dict):
        for key in sorted(set(expected) | set(found)):
            where = f"{prefix}.{key}" if prefix else str(key)
            if key not in found:
                return f"{where}: {e_} {json.dumps(expected[key])}, {f_} no such field"
            if key not in expected:
                return f"{where}: {e_} no such field, {f_} {json.dumps(found[key])}"
            m = first_mismatch(expected[key], found[key], where, labels)
            if m:
                return m
        return None
    if isinstance(expected, (list, tuple)) and isinstance(found, (list, tuple)):
        if len(expected) == len(found) and all(
            first_mismatch(a, b) is None for a, b in zip(expected, found)
        ):
            return None
    elif expected == found:
        return None
    return f"{prefix or 'value'}: {e_} {json.dumps(expected)}, {f_} {json.dumps(found)}"


# --------------------------------------------------------------------------------------------
# Pytrees <-> npz.


def _key(path) -> str:
    return jax.tree_util.keystr(path, simple=True, separator="/")


def flatten_tree(tree: Any) -> dict[str, Any]:
    """``{leaf path: leaf}`` for every leaf of `tree`, in tree order."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    out = {_key(p): leaf for p, leaf in leaves}
    if len(out) != len(leaves):
        raise CheckpointError("pytree has two leaves with the same path")
    if _HEADER in out:
        raise CheckpointError(f"pytree has a leaf named {_HEADER}")
    return out


def save_tree(path: str | os.PathLike, tree: Any, header: dict[str, Any]) -> None:
    """Write `tree` (a pytree of arrays) and `header` (JSON-serialisable) to `path` atomically."""
    path = os.fspath(path)
    if not path.endswith(".npz"):
        raise CheckpointError(f"checkpoint path must end in .npz: {path}")
    arrays = {k: np.asarray(v) for k, v in flatten_tree(tree).items()}
    full_header = {"format": FORMAT, "version": VERSION, **header}
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path[: -len(".npz")] + ".partial.npz"
    with open(tmp, "wb") as f:
        np.savez(f, **{_HEADER: np.array(json.dumps(full_header, sort_keys=True))}, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read(path: str) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    if not os.path.exists(path):
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        with np.load(path, allow_pickle=False) as f:
            files = {name: f[name] for name in f.files}  # reading every member checks its CRC
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as e:
        raise CheckpointError(f"checkpoint {path} is corrupt or unreadable ({type(e).__name__}: {e})") from None
    if _HEADER not in files:
        raise CheckpointError(f"checkpoint {path} has no {_HEADER}; not an {FORMAT} file")
    try:
        header = json.loads(str(files.pop(_HEADER)))
    except json.JSONDecodeError as e:
        raise CheckpointError(f"checkpoint {path} has an unreadable header: {e}") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint {path} is not an {FORMAT} file")
    if header.get("version") != VERSION:
        raise CheckpointError(
            f"checkpoint {path} has format version {header.get('version')}, this code reads version {VERSION}"
        )
    return header, files


def read_header(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON header of a checkpoint (reads and CRC-checks the whole file)."""
    return _read(os.fspath(path))[0]


def load_tree(
    path: str | os.PathLike,
    template: Any,
    *,
    kind: str | None = None,
    expected_config: dict[str, Any] | None = None,
) -> tuple[Any, dict[str, Any]]:
    """Read a checkpoint into the structure of `template`; returns ``(tree, header)``.

    Args:
      path: the ``.npz`` file.
      template: pytree with the expected structure; leaves need ``.shape`` and ``.dtype``.
      kind: if given, the header's ``kind`` must equal it.
      expected_config: if given, the header's ``config`` must equal it; the first differing field is
        named in the error.
    Raises:
      CheckpointError: with a one-line message naming the problem.
    """
    path = os.fspath(path)
    header, files = _read(path)
    if kind is not None and header.get("kind") != kind:
        raise CheckpointError(f"checkpoint {path} holds a '{header.get('kind')}' model, expected '{kind}'")
    if expected_config is not None:
        m = first_mismatch(expected_config, header.get("config"))
        if m:
            raise CheckpointError(f"checkpoint {path} does not match the requested config: {m}")
    wanted = flatten_tree(template)
    for name in files:
        if name not in wanted:
            raise CheckpointError(f"checkpoint {path} has unexpected array '{name}'")
    leaves = []
    for name, spec in wanted.items():
        if name not in files:
            raise CheckpointError(f"checkpoint {path} has no array '{name}'")
        a = files[name]
        if tuple(a.shape) != tuple(spec.shape):
            raise CheckpointError(
                f"checkpoint {path}: array '{name}' has shape {tuple(a.shape)}, expected {tuple(spec.shape)}"
            )
        if a.dtype != np.dtype(spec.dtype):
            raise CheckpointError(f"checkpoint {path}: array '{name}' has dtype {a.dtype}, expected {np.dtype(spec.dtype)}")
        leaves.append(jnp.asarray(a))
    treedef = jax.tree_util.tree_structure(template)
    return jax.tree_util.tree_unflatten(treedef, leaves), header


def file_hash(path: str | os.PathLike) -> str:
    """16 hex digits of sha256 over a file's bytes: which checkpoint file a derived network was fitted to."""
    import hashlib

    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()[:16]


def resolve(path: str | os.PathLike, kind: str, name: str = "best.npz") -> str:
    """Find a model's checkpoint file from a run folder, a model folder or the file itself.

    ``runs/x`` -> ``runs/x/<kind>/<name>``; ``runs/x/<kind>`` -> ``runs/x/<kind>/<name>``; a ``.npz`` as is.
    """
    path = os.fspath(path)
    if path.endswith(".npz"):
        return path
    for candidate in (os.path.join(path, kind, name), os.path.join(path, name)):
        if os.path.isfile(candidate):
            return candidate
    raise CheckpointError(f"no {kind} checkpoint in {path} (looked for {kind}/{name} and {name})")


# --------------------------------------------------------------------------------------------
# Training run folders: what `npdpw.models.training` writes and the planners and evaluations read.
#
#   <run>/data_config.json   the dataset's fingerprint, the simulator config it was made with,
#                            the train / validation object split
#   <run>/<kind>/best.npz    the best checkpoint of model <kind> (pnp, supervised), last.npz beside it

DATA_CONFIG = "data_config.json"


def load_run_split(run: str | os.PathLike) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """(data_config, train objects, validation objects) of training run folder ``run``.

    Raises `CheckpointError` when the folder has no readable data_config.json or lacks the split.
    """
    path = os.path.join(os.fspath(run), DATA_CONFIG)
    if not os.path.exists(path):
        raise CheckpointError(f"{os.fspath(run)} is not a training run (no {DATA_CONFIG})")
    try:
        with open(path) as f:
            cfg = json.load(f)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"cannot read {path}: {e}") from None
    try:
        return cfg, np.asarray(cfg["train_objects"], np.int64), np.asarray(cfg["val_objects"], np.int64)
    except (KeyError, TypeError) as e:
        raise CheckpointError(f"{path} has no field {e}") from None
