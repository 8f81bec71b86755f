"""The world: an MJX block-push simulator (MuJoCo C as a second engine), tables, reward, data.

The simulator's names (`sim.push`: JAX, MuJoCo, MJX) are handed on here on first use, so ``import
sim.tables`` or a results folder's tools do not import JAX.
"""

from sim.cache import enable_compilation_cache
from sim.config import (BlockConfig, FamilyConfig, NoiseConfig, PhysicsConfig, PusherConfig, SimConfig, box_family,
                        box_family_heldout, paper_block, preset)
from sim.dataset import DatasetError, PushDataset, load_dataset, save_dataset
from sim.tables import Table, TableError, get_table, load_table, open_table, ring_table, strip_table

_PUSH = ("CEngine", "PushNoise", "PushResult", "block_frame_outcome", "compose", "make_push_fn", "push_batch",
         "sample_noise")

__all__ = [
    "BlockConfig", "FamilyConfig", "NoiseConfig", "PhysicsConfig", "PusherConfig", "SimConfig", "box_family",
    "box_family_heldout", "paper_block", "preset",
    "DatasetError", "PushDataset", "load_dataset", "save_dataset", *_PUSH,
    "Table", "TableError", "get_table", "load_table", "open_table", "ring_table", "strip_table",
    "enable_compilation_cache",
]


def __getattr__(name: str):
    if name not in _PUSH:
        raise AttributeError(f"module 'sim' has no attribute {name!r}")
    from sim import push

    value = getattr(push, name)
    globals()[name] = value
    return value
