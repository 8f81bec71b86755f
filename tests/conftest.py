"""Shared test setup: JAX's persistent compilation cache and a noise-free simulator config.

MJX push scans take tens of seconds to compile on the 2-core CI machine. `sim.push.make_push_fn`
caches its jitted push per simulator config in a process (an xdist worker runs whole files), so
tests share a compile by pushing with the same config and batch shape (a module fixture pushes a
file's cases as one batch, as tests/test_sim_physics.py does); the persistent cache keeps
compiles between runs. There is no session fixture of a compiled push.
"""

import os

import pytest

from sim.cache import enable_compilation_cache

enable_compilation_cache(os.environ.get("NPDPW_JAX_CACHE", os.path.join(os.path.dirname(__file__), "..", ".jax_cache")))


@pytest.fixture(scope="session")
def quiet_cfg():
    """The default simulator with all noise off: deterministic physics for sanity tests."""
    from sim.config import SimConfig

    return SimConfig().replace(noise=dict(contact_offset_std=0.0, friction_rel_std=0.0, obs_xy_std=0.0, obs_yaw_std=0.0))
