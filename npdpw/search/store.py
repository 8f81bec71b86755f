"""Host-memory stores with one row per tree node, grown by doubling.

The search keeps every node's belief (a pytree) as one row of a per-leaf numpy array, so a batch
of beliefs is gathered with one fancy index per leaf and a batch of new beliefs is written with
one slice assignment per leaf: no per-node `jnp.stack`, no device round trips per node.
"""

from __future__ import annotations

from typing import Any, Sequence

import jax
import numpy as np


class RowStore:
    """A growable [capacity, *shape] numpy array; rows [0, size) are in use."""

    __slots__ = ("data", "size")

    def __init__(self, shape: Sequence[int], dtype: Any, capacity: int = 1024):
        self.data = np.empty((max(int(capacity), 1), *shape), dtype)
        self.size = 0

    def reserve(self, n: int) -> None:
        """Make room for ``n`` more rows."""
        need = self.size + n
        cap = self.data.shape[0]
        if need > cap:
            while cap < need:
                cap *= 2
            new = np.empty((cap, *self.data.shape[1:]), self.data.dtype)
            new[: self.size] = self.data[: self.size]
            self.data = new

    def append(self, rows: np.ndarray) -> int:
        """Append ``rows`` [n, *shape]; returns the index of the first new row."""
        n = rows.shape[0]
        self.reserve(n)
        start = self.size
        self.data[start : start + n] = rows
        self.size = start + n
        return start


class BeliefStore:
    """Beliefs of a tree, one row per belief node.

    Args:
      belief: an example batch of beliefs (pytree, leaves [n, ...]); only structure, trailing
        shapes and dtypes are used.
      capacity: initial number of rows.
    """

    def __init__(self, belief: Any, capacity: int = 1024):
        leaves, self.treedef = jax.tree.flatten(belief)
        self.leaves = [RowStore(np.shape(x)[1:], np.asarray(x).dtype, capacity) for x in leaves]
        self.size = 0

    def append(self, leaves: Sequence[np.ndarray], count: int | None = None) -> int:
        """Append the first ``count`` rows of ``leaves`` (flat list, leaves [n, ...]); returns the
        first new row index."""
        start = self.size
        for store, x in zip(self.leaves, leaves):
            store.append(x if count is None else x[:count])
        self.size = self.leaves[0].size if self.leaves else start
        return start

    def append_rows(self, leaves: Sequence[np.ndarray], rows: np.ndarray) -> int:
        """Append ``leaves[i][rows]`` for every leaf (one fancy index per leaf)."""
        return self.append([x[rows] for x in leaves])

    def set_rows(self, ids: Sequence[int], leaves: Sequence[np.ndarray]) -> None:
        """Overwrite belief rows ``ids`` with ``leaves`` (flat list, leaves [len(ids), ...])."""
        for store, x in zip(self.leaves, leaves):
            store.data[ids] = x

    def gather(self, ids: np.ndarray) -> list[np.ndarray]:
        """Flat list of leaves [len(ids), ...] for belief rows ``ids`` (one fancy index per leaf)."""
        return [store.data[ids] for store in self.leaves]

    def get(self, i: int) -> Any:
        """The belief of row ``i`` as a pytree without batch axis (numpy leaves)."""
        return jax.tree.unflatten(self.treedef, [store.data[i] for store in self.leaves])

    def unflatten(self, leaves: Sequence[Any]) -> Any:
        return jax.tree.unflatten(self.treedef, list(leaves))
