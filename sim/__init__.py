"""The world: an MJX block-push simulator (MuJoCo C as a second engine), tables, reward, data."""

from sim.cache import enable_compilation_cache
from sim.config import (BlockConfig, FamilyConfig, NoiseConfig, PhysicsConfig, PusherConfig, SimConfig, box_family,
                        box_family_heldout, paper_block, preset)
from sim.dataset import DatasetError, PushDataset, load_dataset, save_dataset
from sim.push import CEngine, PushNoise, PushResult, block_frame_outcome, compose, make_push_fn, push_batch, sample_noise
from sim.tables import Table, TableError, get_table, load_table, open_table, ring_table, strip_table

__all__ = [
    "BlockConfig", "FamilyConfig", "NoiseConfig", "PhysicsConfig", "PusherConfig", "SimConfig", "box_family",
    "box_family_heldout", "paper_block", "preset",
    "DatasetError", "PushDataset", "load_dataset", "save_dataset",
    "CEngine", "PushNoise", "PushResult", "block_frame_outcome", "compose", "make_push_fn", "push_batch",
    "sample_noise", "Table", "TableError", "get_table", "load_table", "open_table", "ring_table", "strip_table",
    "enable_compilation_cache",
]
