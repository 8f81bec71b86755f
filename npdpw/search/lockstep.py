"""Lockstep: the model calls of several searches as one jitted call, each as if made alone.

N searches (N closed-loop trials) run in N threads of one process, in a `Group`. A search's jitted
calls (``expand``, ``propose``, ``prepare``; `npdpw.search.dpw`) go to its thread's group instead
of straight to XLA. When every live thread of the group is waiting on a call, the last one to
arrive runs them all: calls with one *signature* (the function and its static arguments, the
parameters' structure and which of their leaves the members share, every argument's shape and
dtype) become one jitted ``jax.lax.map`` over the members, padded to a power of two. Everything
else a trial does (its tree's Python, the world's push, the belief update) runs in its own
thread between calls.

Why ``lax.map`` and not ``vmap`` (measured, 2-core CPU, JAX 0.10.2, issue 29):
  * a member's slice of the ``lax.map`` output equals the call made alone **bit for bit**, so a
    trial's record does not depend on which trials ran beside it (tests/test_lockstep.py);
  * ``vmap`` does not: XLA batches the member matmuls into larger ones and sums in another order
    (differences up to 1.6e-3 in NPT-DPW's rewards with threefry keys), and the batching rule of
    ``rng_bit_generator`` (the planners' "unsafe_rbg" keys) draws every member's bits from the
    *first* member's key, so members would not even be independent;
  * at N = 16, ``lax.map`` of an NPT-DPW expansion runs 6.4x / 4.7x / 1.7x / 1.2x faster than
    16 separate calls at batch 1 / 4 / 16 / 64 (``vmap`` 9.5x / 4.5x / 2.3x / 1.6x): the saving is
    the per-call dispatch and transfer, which dominates the small calls of the paper's budgets.

    group = Group()
    for spec, ok, out in run_in_lockstep(tasks, width=16, group=group):  # tasks: callables
        ...

A thread joins with `Group.join` (the runner does it), and `current` tells a search whether it
runs in one. Nothing here knows about pushing: any `BeliefModel` search runs in lockstep.
"""

from __future__ import annotations

import gc
import queue
import threading
from typing import Any, Callable, Iterable, Iterator

import jax
import jax.numpy as jnp
import numpy as np

_local = threading.local()


def current() -> "Group | None":
    """The group this thread's searches send their model calls to (None: call XLA directly)."""
    return getattr(_local, "group", None)


def _bucket(n: int) -> int:
    b = 1
    while b < n:
        b *= 2
    return b


def _spec(x) -> tuple:
    """Shape and dtype of one argument leaf (a Python int is an int32 scalar, as jit sees it)."""
    if isinstance(x, (int, np.integer)) and not isinstance(x, bool):
        return ((), "int32")
    return (tuple(np.shape(x)), str(x.dtype))


class _KeyData(np.ndarray):
    """The data of a typed PRNG key as a host array, remembering the key's implementation, so
    that members' keys stack on the host (`jnp.stack` of typed keys is a dispatch per call)."""

    impl: str = ""


def _key_data(x: jax.Array) -> np.ndarray:
    d = np.asarray(jax.random.key_data(x)).view(_KeyData)
    d.impl = str(jax.random.key_impl(x))
    return d


def _stack(xs: list) -> np.ndarray:
    """One leaf of every member stacked on a new leading axis."""
    x0 = xs[0]
    if isinstance(x0, (int, np.integer)) and not isinstance(x0, bool):
        return np.asarray(xs, np.int32)
    return np.stack([np.asarray(x) for x in xs])


class _Request:
    __slots__ = ("key", "fn", "params", "p_leaves", "p_sig", "p_def", "args", "a_def", "direct", "result",
                 "error", "done")

    def __init__(self, key, fn, params, p_info, args, direct):
        self.key, self.fn, self.params, self.direct = key, fn, params, direct
        self.p_leaves, self.p_def, self.p_sig = p_info
        leaves, self.a_def = jax.tree.flatten(args)
        self.args = leaves
        self.result = self.error = None
        self.done = False

    def signature(self) -> tuple:
        return (self.key, self.p_sig, self.a_def,
                tuple(_spec(x) + ((x.impl,) if isinstance(x, _KeyData) else ()) for x in self.args))


class Group:
    """Threads whose model calls are gathered and run together (module docstring).

    Counters for a throughput report: ``dispatches`` (rounds in which the waiting calls ran),
    ``calls`` (jitted ``lax.map`` calls), ``members`` (searches' calls inside them, padding
    excluded), ``padded`` (padding members).
    """

    def __init__(self):
        self._cv = threading.Condition()
        self._live = 0
        self._pending: list[_Request] = []
        self._jits: dict[tuple, Callable] = {}
        self._params: dict[int, tuple] = {}  # id(params) -> (params, leaves, treedef, signature)
        self.dispatches = self.calls = self.members = self.padded = 0

    # ---- membership ---------------------------------------------------------------------------

    def join(self, counted: bool = False) -> None:
        """This thread's searches send their calls to the group until `leave`. ``counted``: the
        thread was counted in by `expect` before it started (so no call runs without it)."""
        if not counted:
            self.expect(1)
        _local.group = self

    def expect(self, n: int) -> None:
        """Count in ``n`` threads about to `join` (calls wait for them from now on)."""
        with self._cv:
            self._live += n

    def leave(self) -> None:
        """This thread is done: the others no longer wait for it."""
        _local.group = None
        with self._cv:
            self._live -= 1
            if self._pending and len(self._pending) >= self._live:
                self._dispatch()

    # ---- calls ---------------------------------------------------------------------------------

    def call(self, key: tuple, fn: Callable, params: Any, *args: Any, direct: Callable | None = None) -> Any:
        """``fn(params, *args)`` (an unjitted, pure function whose static arguments are bound and
        named by the hashable ``key``), run with the other members' calls of the same signature;
        ``direct`` is its jitted form, called when no other member shares the signature (default:
        ``jax.jit(fn)``). Returns fn's output with numpy leaves."""
        req = _Request(key, fn, params, self._params_info(params), self._host_keys(args), direct)
        with self._cv:
            self._pending.append(req)
            if len(self._pending) >= self._live:
                self._dispatch()
            while not req.done:
                self._cv.wait()
        if req.error is not None:
            raise req.error
        return req.result

    def _params_info(self, params) -> tuple:
        """(leaves, treedef, signature) of a parameters pytree, computed once per object (a
        search passes the same one on every call; flattening a network's weights is not free)."""
        info = self._params.get(id(params))
        if info is None or info[0] is not params:
            if len(self._params) > 4096:  # ids of dead objects are reused: start afresh now and then
                self._params.clear()
            leaves, tdef = jax.tree.flatten(params)
            info = self._params[id(params)] = (params, leaves, tdef, (tdef, tuple(_spec(x) for x in leaves)))
        return info[1:]

    def _host_keys(self, args: tuple) -> tuple:
        """``args`` with typed PRNG keys as `_KeyData` (cached per key object: a search passes one
        key on every call and folds the call's counter into it inside)."""
        out = []
        for a in args:
            if isinstance(a, jax.Array) and jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
                info = self._params.get(id(a))
                if info is None or info[0] is not a:
                    info = self._params[id(a)] = (a, _key_data(a))
                a = info[1]
            out.append(a)
        return tuple(out)

    def _dispatch(self) -> None:
        """Run every waiting call (the lock is held; every live thread is waiting)."""
        pending, self._pending = self._pending, []
        self.dispatches += 1
        try:
            by_sig: dict[tuple, list[_Request]] = {}
            for r in pending:
                by_sig.setdefault(r.signature(), []).append(r)
            for sig, reqs in by_sig.items():
                try:
                    self._run(sig, reqs)
                except Exception as e:  # noqa: BLE001 - each member raises it in its own thread
                    for r in reqs:
                        r.error = e
        except BaseException as e:  # noqa: BLE001 - never leave a member waiting
            for r in pending:
                if r.result is None and r.error is None:
                    r.error = e
        finally:
            for r in pending:
                r.done = True
            self._cv.notify_all()

    def _run(self, sig: tuple, reqs: list[_Request]) -> None:
        n = len(reqs)
        if n == 1:  # alone: the plain jitted call (no map)
            r = reqs[0]
            fn = r.direct or self._jit((sig, "alone"), lambda: jax.jit(r.fn))
            args = [jax.random.wrap_key_data(x.view(np.ndarray), impl=x.impl) if isinstance(x, _KeyData) else x
                    for x in r.args]
            r.result = jax.tree.map(np.asarray, fn(r.params, *jax.tree.unflatten(r.a_def, args)))
            self.calls += 1
            self.members += 1
            return
        size = _bucket(n)
        padded = reqs + [reqs[-1]] * (size - n)
        first = reqs[0].p_leaves
        shared = tuple(all(r.p_leaves[j] is first[j] for r in reqs) for j in range(len(first)))
        impls = tuple(x.impl if isinstance(x, _KeyData) else None for x in reqs[0].args)
        fn = self._jit((sig, shared, size),
                       lambda: jax.jit(_mapped(reqs[0].fn, reqs[0].p_def, reqs[0].a_def, shared, impls)))
        p_shared = [x for x, s in zip(first, shared) if s]
        p_mapped = [_stack([r.p_leaves[j] for r in padded]) for j, s in enumerate(shared) if not s]
        args = [_stack([r.args[j] for r in padded]) for j in range(len(reqs[0].args))]
        out, out_def = jax.tree.flatten(fn(p_shared, p_mapped, args))
        out = [np.asarray(x) for x in out]
        for i, r in enumerate(reqs):
            r.result = jax.tree.unflatten(out_def, [x[i] for x in out])
        self.calls += 1
        self.members += n
        self.padded += size - n

    def _jit(self, key: tuple, make: Callable) -> Callable:
        fn = self._jits.get(key)
        if fn is None:
            fn = self._jits[key] = make()
        return fn

    def stats(self) -> dict:
        """The counters, with the mean number of searches per jitted call."""
        return {"dispatches": self.dispatches, "calls": self.calls, "members": self.members,
                "padded": self.padded, "members_per_call": self.members / max(self.calls, 1)}


def _mapped(fn, p_def, a_def, shared, impls):
    """The jittable map of ``fn`` over members: shared parameter leaves are closed over, the
    others and every argument sliced per member; key data are wrapped back into typed keys."""
    def run(p_shared, p_mapped, args):
        def body(xs):
            m_leaves, a = xs
            it_s, it_m = iter(p_shared), iter(m_leaves)
            leaves = [next(it_s) if s else next(it_m) for s in shared]
            a = [x if impl is None else jax.random.wrap_key_data(x, impl=impl) for x, impl in zip(a, impls)]
            return fn(jax.tree.unflatten(p_def, leaves), *jax.tree.unflatten(a_def, a))
        return jax.lax.map(body, (p_mapped, args))
    return run


def run_in_lockstep(tasks: Iterable[Callable[[int], Any]], width: int,
                    group: Group | None = None) -> Iterator[tuple[int, bool, Any]]:
    """Run ``tasks`` (callables of the thread's slot 0..width-1) on ``width`` threads of one
    `Group`; yields ``(index, ok, result or exception)`` per task in the order they finish.

    A slot is a thread: it runs one task after another (so per-slot state, an agent or a world,
    is never used by two tasks at once) and stays in the group until no task is left. Python's
    cyclic garbage collector is paused meanwhile (the searches' trees are large and acyclic;
    `DPWPlanner.plan` pauses it per plan otherwise, which threads cannot share)."""
    if width < 1:
        raise ValueError(f"lockstep width must be >= 1, got {width}")
    group = group or Group()
    todo: queue.Queue = queue.Queue()
    tasks = list(tasks)
    for i, t in enumerate(tasks):
        todo.put((i, t))
    done: queue.Queue = queue.Queue()
    width = max(1, min(width, len(tasks)))

    def worker(slot: int) -> None:
        group.join(counted=True)
        try:
            while True:
                try:
                    i, t = todo.get_nowait()
                except queue.Empty:
                    return
                try:
                    done.put((i, True, t(slot)))
                except BaseException as e:  # noqa: BLE001 - a failed task is reported, never dropped
                    done.put((i, False, e))
        finally:
            group.leave()

    enabled = gc.isenabled()
    gc.disable()
    threads = [threading.Thread(target=worker, args=(k,), daemon=True, name=f"lockstep-{k}") for k in range(width)]
    group.expect(width)  # all of them, before the first can call alone
    try:
        for th in threads:
            th.start()
        for _ in range(len(tasks)):
            yield done.get()
    finally:  # the caller stopped early (or is done): no new task starts, running ones finish
        while True:
            try:
                todo.get_nowait()
            except queue.Empty:
                break
        for th in threads:
            th.join()
        if enabled:
            gc.enable()
