"""Shared test setup: JAX's persistent compilation cache and one compiled MJX push per session.

MJX push scans take tens of seconds to compile on the 2-core CI machine, so tests share compiled
functions through session fixtures and keep batch shapes fixed.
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
