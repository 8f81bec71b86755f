"""JAX's persistent compilation cache, shared by every CLI and the tests.

An MJX push scan takes seconds to minutes to compile; with the cache a second run loads it.
"""

from __future__ import annotations

import os

DEFAULT_CACHE_DIR = os.path.join(os.path.expanduser("~"), ".cache", "npdpw-jax")


def enable_compilation_cache(path: str | None = None) -> str:
    """Turn the cache on at `path` (default: $NPDPW_JAX_CACHE or ~/.cache/npdpw-jax); returns the path."""
    import jax

    path = path or os.environ.get("NPDPW_JAX_CACHE", DEFAULT_CACHE_DIR)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    return path
