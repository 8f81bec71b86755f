"""What every pushing agent shares: the `Agent` interface the closed-loop experiment calls, the
`Decision` it returns, the planners' key type and the CPU dispatch setting.

Each agent of the package (`npt`, `pft`, `baselines`, `cem`) implements `Agent`; the experiment
(`npdpw.experiment.trial`) and `npdpw.analysis.throughput` call it through `npdpw.pushing.make_agent`::

  agent = make_agent("npt", table, models, budget=1.0)     # or pft10/pft30/pft100/oracle/centred/greedy/random
  state = agent.reset(key, pose, true_com)                 # true_com is read by the oracle only
                                                           # (an object family: the object row [7])
  decision = agent.act(key, state)                         # Decision: action, offset, simulations, time
  state = agent.observe(key, state, decision.action, observed_pose, decision.offset)
  # 3-D actions (issue 45): ..., decision.offset, length=decision.length)
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from npdpw.search import PlanResult


class Agent(Protocol):
    """A pushing planner in closed loop (`npdpw.pushing.make_agent` builds one by name).

    ``state`` is the agent's own belief (an `NPTBelief`, a `ParticleBelief`, a pose); the caller
    keeps it and passes it back. ``true_com`` in ``reset`` is read by the oracle only (for an
    object family every agent reads the observable part of the object row).
    """

    name: str

    @property
    def action_dim(self) -> int:
        """1: a world push angle (the paper); 2: (world angle, contact offset [m]), issue 20; 3:
        (world angle, contact offset [m], push length [m]), issue 45."""

    def reset(self, key: jax.Array | None, pose, true_com=None) -> Any:
        """The belief at the start pose [3] of a trial, before any push."""

    def act(self, key: jax.Array, state: Any) -> "Decision":
        """Plan one push from ``state``."""

    def observe(self, key: jax.Array, state: Any, action: float, pose, offset: float = 0.0,
                length: float | None = None) -> Any:
        """The belief after the real push (world angle ``action``, commanded ``offset`` [m], the
        pusher's travel ``length`` [m] with 3-D actions) ended at the observed pose [3]."""


class Decision(NamedTuple):
    """One planned push."""

    action: float  # world push angle [rad]
    num_simulations: int  # search simulations run (0 for the baselines without search)
    elapsed: float  # planning wall-clock seconds
    plan: PlanResult | None = None  # the search's result (None for the baselines)
    offset: float = 0.0  # commanded contact offset [m] (`sim.push`); 0 for angle-only planners
    length: float | None = None  # the pusher's travel [m] with 3-D actions (issue 45); None: the default push


def to_decision(action, num_simulations: int, elapsed: float, plan: PlanResult | None = None) -> Decision:
    """A `Decision` from a planned action [A] (world angle[, offset[, length]]) or a scalar angle."""
    a = np.ravel(np.asarray(action))
    return Decision(float(a[0]), num_simulations, elapsed, plan, float(a[1]) if a.shape[0] > 1 else 0.0,
                    float(a[2]) if a.shape[0] > 2 else None)


# The planners draw their randomness from XLA's RngBitGenerator ("unsafe_rbg") instead of the
# default threefry: on this CPU a batch-1 expansion call drops from about 0.8 to 0.3 ms, because
# threefry's many small kernels dominate a call that small. The statistical quality is fine for
# Monte Carlo search; "unsafe" refers to weaker split/fold_in independence guarantees.
PLANNER_KEY_IMPL = "unsafe_rbg"


def planner_key(key) -> jax.Array:
    """A `PLANNER_KEY_IMPL` key derived from any jax key (typed or raw uint32[2]); None gives key 0."""
    if key is None:
        key = jax.random.key(0)
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        if str(jax.random.key_impl(key)) == PLANNER_KEY_IMPL:
            return key
        key = jax.random.key_data(key)
    data = jnp.ravel(jnp.asarray(key, jnp.uint32))
    data = jnp.concatenate([data, data ^ jnp.uint32(0x9E3779B9)])[:4]
    return jax.random.wrap_key_data(jnp.pad(data, (0, 4 - data.shape[0])), impl=PLANNER_KEY_IMPL)


def use_sync_dispatch() -> None:
    """Run jitted calls synchronously on the CPU (``jax_cpu_enable_async_dispatch=False``).

    The search blocks on every model call, so JAX's asynchronous CPU dispatch only adds a thread
    hand-off: turning it off doubles batch-1 throughput here (NPT-DPW 570 -> 1,140 simulations in
    1 s). A process-wide JAX setting: the CLIs call it; call it yourself before planning.
    """
    jax.config.update("jax_cpu_enable_async_dispatch", False)
