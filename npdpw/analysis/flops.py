"""FLOPs of a jitted function, counted from its jaxpr, and this machine's matmul FLOP rate.

`count_flops(fn, *args)` traces ``fn`` and counts, per primitive, 2 M N K for every
``dot_general`` (batch dimensions multiplied in) and one FLOP per output element of the
elementwise arithmetic and transcendental primitives; a ``scan`` counts its body ``length``
times, a ``cond`` its most expensive branch, a ``while`` its body once (its trip count is not
in the jaxpr: none of the planners' hot paths has one). XLA's own ``cost_analysis`` counts a
scan's body once, which undercounts the rollouts (a scan of 3-5 pushes) several times over.

`matmul_rate(m, k, n)` is the measured float32 rate of [m, k] @ [k, n] on this machine's
default device, run many times inside one jitted scan (no dispatch counted): the ceiling a
network of that layer width can reach here.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

# elementwise primitives counted as one FLOP per output element (comparisons and selects are not)
_ELEMENTWISE = {
    "add", "sub", "mul", "div", "neg", "max", "min", "abs", "sign", "floor", "ceil", "round", "rem", "pow",
    "integer_pow", "sqrt", "rsqrt", "cbrt", "exp", "exp2", "log", "log1p", "expm1", "tanh", "logistic",
    "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "erf", "erfc", "erf_inv", "square",
    "reduce_sum", "reduce_max", "reduce_min", "cumsum", "cummax", "argmax", "argmin",
}


def _size(aval) -> int:
    return int(math.prod(getattr(aval, "shape", ()) or ()))


def _dot_shape(eqn) -> tuple[int, int, int]:
    """(M, K, N) of a dot_general as one matmul: batch and free lhs dims in M, free rhs dims in N."""
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    lhs, rhs = eqn.invars[0].aval.shape, eqn.invars[1].aval.shape
    k = math.prod(lhs[d] for d in lc)
    n = math.prod(rhs[d] for d in range(len(rhs)) if d not in rc and d not in rb)
    return _size(eqn.outvars[0].aval) // max(n, 1), k, n


def jaxpr_flops(jaxpr) -> dict[str, Any]:
    """{"matmul": FLOPs of dot_generals, "elementwise": the rest, "dots": {(M, K, N): matmuls of
    that shape}} of a (closed) jaxpr."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    total = {"matmul": 0, "elementwise": 0, "dots": {}}

    def add(d, times=1):
        total["matmul"] += times * d["matmul"]
        total["elementwise"] += times * d["elementwise"]
        for shape, c in d["dots"].items():
            total["dots"][shape] = total["dots"].get(shape, 0) + times * c

    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            m, k, n = _dot_shape(eqn)
            total["matmul"] += 2 * m * k * n
            total["dots"][(m, k, n)] = total["dots"].get((m, k, n), 0) + 1
        elif name == "scan":
            add(jaxpr_flops(eqn.params["jaxpr"]), int(eqn.params["length"]))
        elif name == "cond":
            branches = [jaxpr_flops(b) for b in eqn.params["branches"]]
            add(max(branches, key=lambda d: d["matmul"] + d["elementwise"]))
        elif name == "while":
            add(jaxpr_flops(eqn.params["body_jaxpr"]))
            add(jaxpr_flops(eqn.params["cond_jaxpr"]))
        elif name in _ELEMENTWISE:
            total["elementwise"] += sum(_size(v.aval) for v in eqn.outvars) if not name.startswith("reduce") \
                else _size(eqn.invars[0].aval)
        else:  # pjit, closed_call, custom_jvp_call, custom_vjp_call, remat, ...: recurse into sub-jaxprs
            for v in eqn.params.values():
                for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                    if hasattr(sub, "eqns") or hasattr(getattr(sub, "jaxpr", None), "eqns"):
                        add(jaxpr_flops(sub))
    return total


def count_flops(fn: Callable, *args: Any, **kwargs: Any) -> dict[str, Any]:
    """FLOPs of one call ``fn(*args, **kwargs)``: {"matmul", "elementwise", "total", "dots"}."""
    d = jaxpr_flops(jax.make_jaxpr(fn)(*args, **kwargs))
    d["total"] = d["matmul"] + d["elementwise"]
    return d


def matmul_seconds(dots: dict, rates: dict | None = None) -> tuple[float, dict]:
    """The least time the matmuls ``dots`` ({(M, K, N): count}) take at this machine's measured
    rate for each shape (`matmul_rate`, measured once per shape into ``rates``): the ceiling of a
    call whose other work were free. Returns (seconds, rates)."""
    rates = {} if rates is None else rates
    t = 0.0
    for shape, c in dots.items():
        if shape not in rates:
            rates[shape] = matmul_rate(*shape, seconds=0.05)
        t += c * 2.0 * math.prod(shape) / rates[shape]
    return t, rates


def matmul_rate(m: int, k: int, n: int, seconds: float = 0.3) -> float:
    """Measured float32 FLOP/s of [m, k] @ [k, n] on the default device: ``reps`` of them in one
    jitted scan (each on its own lhs, summed into the carry), so that neither the dispatch of a
    call nor its transfers count, only the matmul as it runs inside a planner's XLA program.
    Best of the repeats within ``seconds``, after one warm-up call."""
    reps = max(1, min(4096, int(5e7 // max(2 * m * k * n, 1))))  # about 0.05 GFLOP per call (a few ms)
    rng = np.random.default_rng(0)
    a = jax.device_put(rng.normal(size=(reps, m, k)).astype(np.float32))
    b = jax.device_put(rng.normal(size=(k, n)).astype(np.float32))

    @jax.jit
    def f(a, b):
        def body(c, x):
            return c + x @ b, None
        return jax.lax.scan(body, jnp.zeros((m, n), jnp.float32), a)[0]

    f(a, b).block_until_ready()
    best, t_end = math.inf, time.perf_counter() + seconds
    while time.perf_counter() < t_end or best == math.inf:
        t = time.perf_counter()
        f(a, b).block_until_ready()
        best = min(best, time.perf_counter() - t)
    return 2.0 * reps * m * k * n / best
