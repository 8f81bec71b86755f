"""Monte Carlo tree search with double progressive widening over a generative belief model.

The algorithm is PFT-DPW (Sunberg & Kochenderfer, ICAPS 2018), which the paper's Algorithm 1
(NPT-DPW) reuses with a neural-process belief; MCTS.jl's DPWSolver is the reference for the
details the pseudo-code leaves open. `_search` is the outline (the round loop); each line is a
method of `_Search`, the state of one plan:

  Simulate(b, d):                                          (Algorithm 1 / PFT-DPW SIMULATE)
    if d = 0 (or b terminal): return 0                     -> `_Search.simulate`, depth check
    a <- ActionProgWiden(b)                                -> `_Search.action_prog_widen`
         if |C(b)| <= k_a N(b)^alpha_a: add NextAction(b)       (`_Search.next_action`; tried first)
         return argmax_a Q(ba) + c sqrt(log N(b) / N(ba))      (UCB; N(ba) = 0 counts as +inf)
    if |C(ba)| <= k_o N(ba)^alpha_o:                       -> `_Search.simulate`, widening test
      o, r, b' <- G(b, a); C(ba) <- C(ba) + {b'}           -> `_Search.generate` (one batched
                                                              model call per round), `add_children`
      total <- r + gamma Rollout(b')                       -> `Transition.value`
    else:
      b', r <- sample uniformly from C(ba)                 -> `_Search.simulate`, uniform over
      total <- r + gamma Simulate(b', d - 1)                  generated children (its loop)
    N(b) += 1; N(ba) += 1; Q(ba) += (total - Q(ba)) / N(ba)  -> `_Search.backup`
    return total
  Plan: repeat Simulate(b0, d_max) within the budget; return argmax_a Q(b0 a).
                                                           -> `_search`: `budget_left`,
                                                              `simulate_round`, `result`

Widening counts *distinct* children; identical observations from one action node are merged
(``merge_repeated_observations``), and existing children are sampled uniformly from the list of
generated samples, so a repeated observation is drawn as often as it was generated (as MCTS.jl)
and a continuous one (all distinct) uniformly over children, never by visit count. A generated
observation equal to an existing child's continues the simulation from that child (MCTS.jl's
``simulate`` on a repeated state), costing one more model call. Rollout values come from the
model, whose rollout depth is its own business (separate from ``max_depth``); a simulation that
reaches depth 0 returns 0 (or the node's stored rollout value with ``value_at_depth_limit``).

Batching (``batch_size`` > 1): each round descends up to ``batch_size`` simulations before any
of their expansions is evaluated, then evaluates all expansions in one jitted, vmapped call
(padded to a power of two, or to ``batch_size`` with ``pad_to_batch_size``). Simultaneous
simulations are kept apart by
  * virtual visits: a descent counts as a visit at once (N(b) and N(ba) include simulations in
    flight), so action widening, observation widening and the UCB bonus all see them;
  * a virtual loss on unevaluated actions: an action whose simulations are all in flight ranks
    below every evaluated one (fewest in flight first), so a round spreads over actions;
  * waiting instead of over-widening: a simulation that finds an action whose only children are
    still being expanded waits for them (it resumes next round), so the widening bound holds.
Q is the mean of *completed* simulations. With ``batch_size=1`` nothing is ever in flight and
the search is exactly the sequential algorithm above (`tests/test_search.py` checks it against a
plain recursive implementation).

The tree lives in flat Python lists indexed by int node ids, plus per-node numpy arrays of child
Q and 1/sqrt(N) for a vectorised UCB argmax at wide nodes (a `NodeState` per visited belief node,
layout in `Tree`); beliefs live in a `BeliefStore`.
There are no jnp calls per node: per round one model dispatch and one np.asarray per output.
"""

from __future__ import annotations

import collections
import functools
import gc
import math
import random
import time
from math import log, sqrt
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from npdpw.search import lockstep
from npdpw.search.base import BeliefModel, DPWConfig, Params, PlanResult, PRNGKey, TreeStats
from npdpw.search.store import BeliefStore, RowStore

_INF = math.inf
_perf = time.perf_counter
_SMALL_UCB = 8  # nodes with at most this many children use a Python loop for UCB

# A belief node's record ``Tree.b_info[h]``, a plain tuple fixed when h is added, indexed by
# these names (module-level ints: a global load costs a few instructions more than a literal
# index, nothing measurable at b_info's few reads per tree level; a NamedTuple costs; `Tree`):
_PARENT = 0  # id of the action node h was generated from (-1 at the root)
_DEPTH = 1  # remaining depth d of Simulate(h, d)
_TERMINAL = 2  # the transition into h ended the episode
_REWARD = 3  # reward of the transition into h
_VALUE = 4  # its rollout value (0 if terminal)
_POOLS = 5  # the action proposals [B, K, A] made with h's batch (None: not yet proposed)
_ROW = 6  # h's row in _POOLS: its own proposals are pools[row]


def _widening_limits(k: float, alpha: float, n: int) -> list[int]:
    """floor(k * N^alpha) for N in [0, n): widen while |C| <= limit[N] (precomputed)."""
    if alpha == 0:
        return [math.floor(k)] * n
    lim = np.floor(k * np.arange(n, dtype=np.float64) ** alpha + 1e-9).astype(np.int64)
    return lim.tolist()


def _key_seed(key: PRNGKey) -> int:
    """An int seed for the host-side RNG (uniform child sampling) derived from a jax key."""
    try:
        if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)
    except AttributeError:
        pass
    return int.from_bytes(np.asarray(key).astype(np.uint32).tobytes(), "little")


def belief_leaves(belief: Any) -> tuple[list[np.ndarray], Any]:
    """(flat leaves [1, ...], treedef) of one belief, in JAX's canonical dtypes (as the model
    returns): the argument layout of the planner's model calls (`DPWPlanner.model_functions`)."""
    leaves, treedef = jax.tree.flatten(belief)
    if not leaves:
        raise ValueError("belief must have at least one array leaf")
    return [np.asarray(jnp.asarray(x))[None] for x in leaves], treedef


def _normalized_ucb(q: np.ndarray, inv_sqrt_n: np.ndarray, k: float) -> int:
    """argmax over a node's children of Qn + k / sqrt(N), Qn = (Q - min) / (max - min) over the
    evaluated children (Q > -1e299); children with all simulations in flight keep their virtual
    loss (-1e300 x in flight) and rank below every evaluated one. q, inv_sqrt_n: [m]."""
    valid = q > -1e299
    qv = q[valid]
    lo, hi = (float(qv.min()), float(qv.max())) if qv.size else (0.0, 0.0)
    scale = 1.0 / (hi - lo) if hi > lo else 0.0
    score = np.where(valid, (q - lo) * scale + k * inv_sqrt_n, q)
    return int(score.argmax())


def _final_action(root_q: np.ndarray, root_n: np.ndarray, rule: str) -> int:
    """Index of the root child a plan returns: highest Q ("q") or most completed simulations,
    ties by Q ("visits"); 0 when no child completed a simulation. root_q [C] (nan: none), root_n [C]."""
    if not np.any(root_n > 0):
        return 0
    if rule == "visits":
        top = np.flatnonzero(root_n == root_n.max())
        return int(top[np.nanargmax(root_q[top])])
    return int(np.nanargmax(root_q))


def _bucket(n: int, cap: int) -> int:
    """Padded batch size for n expansions: the next power of two, at most ``cap``."""
    b = 1
    while b < n:
        b *= 2
    return min(b, cap)


class NodeState:
    """The search state of a visited belief node h, ``Tree.b_node[h]`` (None before the first
    visit), updated in place. Its child actions are numbered by slot, their order in
    ``actions``; ``q`` and ``inv_sqrt_n`` hold them by slot for the vectorised UCB argmax
    (`_Search.action_prog_widen`), kept in step with ``Tree.a_q`` and ``Tree.a_visits``."""

    __slots__ = ("actions", "tried", "q", "inv_sqrt_n", "pool", "pool_next")

    def __init__(self, info: tuple):
        """The state at the first visit of the node whose ``Tree.b_info`` record is ``info``:
        no children yet, its action proposals taken from its batch's."""
        self.actions: list[int] = []  # C(h): child action ids, by slot
        self.tried = 0  # slots tried so far (untried ones go first)
        self.q: np.ndarray | None = None  # Q(ha) by slot, float64 [capacity] (-inf: none done)
        self.inv_sqrt_n: np.ndarray | None = None  # 1 / sqrt(N(ha)) by slot, float64 [capacity]
        pools = info[_POOLS]  # the proposals [K, A] NextAction draws from (None: `propose`)
        self.pool: np.ndarray | None = None if pools is None else pools[info[_ROW]]
        self.pool_next = 0  # index of the next unused proposal in ``pool``


class Tree:
    """A DPW search tree: belief nodes (root = 0) and action nodes, as flat lists by int id.

    Belief node ``h``: ``b_visits[h]`` N(h) (in-flight simulations included during a round),
    ``b_info[h]`` a tuple (parent action id or -1, remaining depth d, terminal, reward of the
    transition into h, its rollout value, proposal batch, row), indexed by the module's names
    ``_PARENT``, ``_DEPTH``, ``_TERMINAL``, ``_REWARD``, ``_VALUE``, ``_POOLS``, ``_ROW``;
    ``b_node[h]`` the `NodeState` of a visited node (child action ids C(h) ``actions``, number
    ``tried``, arrays ``q`` and ``inv_sqrt_n`` by slot, proposals ``pool``, next ``pool_next``),
    None until the first visit. Why a plain tuple and a __slots__ class (CPython 3.11, measured
    with benchmarks/bench_dpw_ab.py): a NamedTuple b_info made the search run 1-3 % more
    instructions (built by a Python-level __new__, its fields and indices read slower than a
    plain tuple's indices); a __slots__ attribute reads and writes as fast as a literal list
    index, where a list indexed by named constants cost up to 1 %. Read-only views: `b_depth`,
    `b_terminal`, `b_reward`, `b_value`, `b_parent`, `b_actions`.
    Action node ``ha``: ``a_visits`` N(ha), ``a_done`` completed simulations, ``a_q`` Q(ha)
    (-inf before the first completed one), ``a_parent`` belief id, ``a_slot`` its index in the
    parent's C(h), ``a_children`` distinct child belief ids C(ha), ``a_samples`` generated
    children with repeats (the list sampled from).
    ``actions.data[ha]`` is the action vector, ``observations.data[h]`` the observation that led
    to h (zeros at the root), ``beliefs`` the `BeliefStore` (row h = belief of node h).
    """

    def __init__(self, root_leaves: list[np.ndarray], treedef: Any, max_depth: int,
                 capacity: int = 1024):
        self.beliefs = BeliefStore(jax.tree.unflatten(treedef, root_leaves), capacity)
        self.beliefs.append(root_leaves)
        self.actions: RowStore | None = None
        self.observations: RowStore | None = None
        self.b_visits = [0]
        self.b_info: list[tuple] = [(-1, max_depth, False, 0.0, 0.0, None, 0)]  # _PARENT.._ROW
        self.b_node: list[NodeState | None] = [None]
        self.a_visits: list[int] = []
        self.a_done: list[int] = []
        self.a_q: list[float] = []
        self.a_parent: list[int] = []
        self.a_slot: list[int] = []
        self.a_children: list[list[int]] = []
        self.a_samples: list[list[int]] = []
        self.a_pending: list[int] = []
        self.a_lookup: list[dict | None] = []

    @property
    def num_belief_nodes(self) -> int:
        return len(self.b_visits)

    @property
    def num_action_nodes(self) -> int:
        return len(self.a_visits)

    @property
    def b_parent(self) -> list[int]:
        return [i[_PARENT] for i in self.b_info]

    @property
    def b_depth(self) -> list[int]:
        return [i[_DEPTH] for i in self.b_info]

    @property
    def b_terminal(self) -> list[bool]:
        return [i[_TERMINAL] for i in self.b_info]

    @property
    def b_reward(self) -> list[float]:
        return [i[_REWARD] for i in self.b_info]

    @property
    def b_value(self) -> list[float]:
        return [i[_VALUE] for i in self.b_info]

    @property
    def b_actions(self) -> list[list[int]]:
        return [[] if n is None else list(n.actions) for n in self.b_node]

    def action(self, a: int) -> np.ndarray:
        return self.actions.data[a]

    def observation(self, h: int) -> np.ndarray:
        return self.observations.data[h]

    def belief(self, h: int) -> Any:
        return self.beliefs.get(h)


def tree_stats(tree: Tree, max_depth: int, prepared: int = 0) -> TreeStats:
    """`TreeStats` of a search tree built with tree depth ``max_depth`` (``prepared``: the plan's
    `PlanResult.num_prepared`). O(nodes) on the host, a few ms for a 20,000-node tree."""
    depth = max_depth - np.fromiter((i[_DEPTH] for i in tree.b_info), np.int64, len(tree.b_info))
    visits = np.asarray(tree.b_visits, np.int64)
    n = max_depth + 1

    def per_depth(sel):
        return np.bincount(depth[sel], minlength=n)[:n].tolist()

    root = [] if tree.b_node[0] is None else tree.b_node[0].actions
    counts = np.fromiter((len(c) for c in tree.a_children), np.int64, len(tree.a_children))
    with_child = counts[counts > 0]
    return TreeStats(
        depth=int(depth.max()), nodes=per_depth(slice(None)), visited=per_depth(visits >= 1),
        revisited=per_depth(visits >= 2), root_actions=len(root),
        outcomes_root=float(counts[root].mean()) if root else 0.0,
        outcomes=float(with_child.mean()) if with_child.size else 0.0, prepared=int(prepared))


class DPWPlanner:
    """MCTS-DPW planner over a `BeliefModel`; jitted model calls are compiled once and reused.

    Args:
      model: implements `npdpw.search.base.BeliefModel`.
      config: a `DPWConfig`.

    Example::

      planner = DPWPlanner(model, DPWConfig(time_budget=1.0, discount=0.8))
      result = planner.plan(params, jax.random.key(0), belief)   # belief: leaves without batch axis
      result.action, result.num_simulations
    """

    def __init__(self, model: BeliefModel, config: DPWConfig = DPWConfig()):
        if not isinstance(config, DPWConfig):
            raise TypeError(f"config must be a DPWConfig, got {type(config).__name__}")
        for name in ("step", "sample_actions"):
            if not callable(getattr(model, name, None)):
                raise TypeError(f"model must implement BeliefModel: no callable `{name}`")
        self.model = model
        self.config = config
        num = config.num_proposed_actions
        # The model calls unjitted, static arguments bound (`model_functions`; a lockstep group maps
        # them over the searches that share a signature, `npdpw.search.lockstep`), then jitted.
        impls = {"expand": functools.partial(_expand_impl, model=model, num=num),
                 "propose": functools.partial(_propose_impl, model=model, num=num),
                 "prepare": functools.partial(_prepare_impl, model=model)}
        try:  # one compilation per (model, num, shapes), shared by planners of the same model
            hash(model)
            ident = model
            self._expand = functools.partial(_expand_jit, model=model, num=num)
            self._propose = functools.partial(_propose_jit, model=model, num=num)
            self._prepare = functools.partial(_prepare_jit, model=model)
        except TypeError:  # an unhashable model: compile per planner
            ident = id(self)
            self._expand, self._propose, self._prepare = (
                jax.jit(impls[name], static_argnames="treedef") for name in ("expand", "propose", "prepare"))
        if not callable(getattr(model, "prepare", None)):
            self._prepare = impls["prepare"] = None
        self._impls = impls
        # what names each call in a lockstep group's signature (with the belief's treedef)
        self._call_keys = {"expand": ("expand", ident, num), "propose": ("propose", ident, num),
                           "prepare": ("prepare", ident)}

    def model_functions(self) -> dict:
        """The planner's model calls unjitted, static arguments bound: ``expand(params, key,
        counter, leaves, actions [B, A], depths [B], *, treedef)``, ``propose(params, key, counter,
        leaves, *, treedef)`` and ``prepare(params, leaves, *, treedef)`` (None without the
        model's ``prepare``); ``leaves`` and ``treedef`` as `belief_leaves` gives them, with a
        leading batch axis. For measuring them (FLOPs, batching) outside a search."""
        return dict(self._impls)

    def lockstep_fns(self, group) -> tuple:
        """(expand, propose, prepare or None) with the signatures of ``_expand`` / ``_propose`` /
        ``_prepare``, whose calls go to ``group`` (a `npdpw.search.lockstep.Group`)."""
        def bind(name, direct):
            key, impl = self._call_keys[name], self._impls[name]

            def call(params, *args, treedef):
                return group.call((*key, treedef), functools.partial(impl, treedef=treedef), params, *args,
                                  direct=functools.partial(direct, treedef=treedef))
            return call

        return (bind("expand", self._expand), bind("propose", self._propose),
                None if self._prepare is None else bind("prepare", self._prepare))

    def buckets(self) -> list[int]:
        """Padded batch sizes of the ``expand`` calls (each compiles once)."""
        return [self.config.batch_size] if self.config.pad_to_batch_size else self._prepare_buckets()

    def _prepare_buckets(self) -> list[int]:
        """Padded sizes of the ``prepare`` calls (always a power of two, or ``batch_size``) and,
        unpadded, of the ``expand`` calls. A round holds at most ``num_simulations`` simulations,
        so under a simulation budget below ``batch_size`` the sizes above its bucket never occur
        and are not compiled."""
        cap = self.config.batch_size
        if self.config.num_simulations is not None:
            cap = _bucket(max(1, min(cap, self.config.num_simulations)), cap)
        out, b = [], 1
        while b < cap:
            out.append(b)
            b *= 2
        return out + [cap]

    def compile(self, params: Params, belief: Any, key: PRNGKey | None = None) -> None:
        """Compile every jitted call for this belief's shapes and ``key``'s type (default
        `jax.random.key`), so that a time budget buys search, not compilation."""
        leaves, treedef = belief_leaves(belief)
        key = jax.random.key(0) if key is None else key
        pool = np.asarray(self._propose(params, key, 0, leaves, treedef=treedef))
        if self._prepare is not None:
            for b in self._prepare_buckets():
                jax.block_until_ready(self._prepare(params, [x[np.zeros(b, np.int64)] for x in leaves],
                                                    treedef=treedef))
        for b in self.buckets():
            rows = np.zeros(b, np.int64)
            out = self._expand(params, key, 0, [x[rows] for x in leaves], pool[0, :1][rows],
                               np.zeros(b, np.int32), treedef=treedef)
            jax.block_until_ready(out)

    def plan(self, params: Params, key: PRNGKey, belief: Any) -> PlanResult:
        """Search from ``belief`` (pytree, leaves without batch axis) and return a `PlanResult`."""
        # The tree is many small lists: Python's cyclic GC would rescan them all repeatedly
        # (pauses of tens of ms on big trees). Nothing in it forms cycles, so pause GC.
        if lockstep.current() is not None:  # its runner pauses GC for all its threads at once
            return _search(self, params, key, belief)
        enabled = gc.isenabled()
        gc.disable()
        try:
            return _search(self, params, key, belief)
        finally:
            if enabled:
                gc.enable()


def _expand_impl(params, key, counter, leaves, actions, depths, *, model, num, treedef):
    """The one model call per round: step B (belief, action) pairs whose new beliefs have
    ``depths`` [B] remaining depth, propose actions at the new beliefs. Returns (observation
    [B, O], [3, B] reward / terminal / value, pool [B, K, A], *leaves of the new beliefs [B, ...])."""
    k_step, k_prop = jax.random.split(jax.random.fold_in(key, counter))
    belief = jax.tree.unflatten(treedef, leaves)
    tr = model.step(params, k_step, belief, actions, depths)
    pool = model.sample_actions(params, k_prop, tr.belief, num)
    new_leaves, new_def = jax.tree.flatten(tr.belief)
    batch = actions.shape[0]
    if new_def != treedef:
        raise ValueError(f"BeliefModel.step changed the belief structure: {treedef} -> {new_def}")
    for x, y in zip(leaves, new_leaves):
        if x.shape != y.shape or x.dtype != y.dtype:
            raise ValueError(f"BeliefModel.step changed a belief leaf: {x.shape} {x.dtype} -> "
                             f"{y.shape} {y.dtype}")
    obs = jnp.asarray(tr.observation)
    if obs.ndim < 1 or obs.shape[0] != batch:
        raise ValueError(f"Transition.observation must have shape [B, O] with B={batch}, got "
                         f"{obs.shape}")
    obs = obs.reshape(batch, -1)
    for name, x in (("reward", tr.reward), ("terminal", tr.terminal), ("value", tr.value)):
        if jnp.shape(x) != (batch,):
            raise ValueError(f"Transition.{name} must have shape [B]=({batch},), got "
                             f"{jnp.shape(x)}")
    if pool.shape != (batch, num, actions.shape[1]):
        raise ValueError(f"sample_actions must return [B, num, A] = [{batch}, {num}, "
                         f"{actions.shape[1]}], got {pool.shape}")
    terminal = jnp.asarray(tr.terminal, bool)
    value = jnp.where(terminal, 0.0, tr.value)
    f = jnp.result_type(float)  # float32, or float64 with jax_enable_x64
    scalars = jnp.stack([jnp.asarray(tr.reward, f), terminal.astype(f), jnp.asarray(value, f)])
    return (obs, scalars, pool.astype(actions.dtype), *new_leaves)


def _propose_impl(params, key, counter, leaves, *, model, num, treedef):
    """Action proposals [B, K, A] at B stored beliefs (root and pool refills)."""
    belief = jax.tree.unflatten(treedef, leaves)
    pool = model.sample_actions(params, jax.random.fold_in(key, counter), belief, num)
    batch = leaves[0].shape[0]
    if pool.ndim != 3 or pool.shape[:2] != (batch, num):
        raise ValueError(f"sample_actions must return [B, num, A] = [{batch}, {num}, A], got "
                         f"{pool.shape}")
    return pool


def _prepare_impl(params, leaves, *, model, treedef):
    """`BeliefModel.prepare` on B stored beliefs: leaves of the prepared beliefs [B, ...]."""
    new_leaves, new_def = jax.tree.flatten(model.prepare(params, jax.tree.unflatten(treedef, leaves)))
    if new_def != treedef or any(x.shape != y.shape or x.dtype != y.dtype for x, y in zip(leaves, new_leaves)):
        raise ValueError("BeliefModel.prepare must return beliefs of the same structure, shapes and dtypes")
    return new_leaves


_prepare_jit = jax.jit(_prepare_impl, static_argnames=("model", "treedef"))
_expand_jit = jax.jit(_expand_impl, static_argnames=("model", "num", "treedef"))
_propose_jit = jax.jit(_propose_impl, static_argnames=("model", "num", "treedef"))


def _search(planner: DPWPlanner, params: Params, key: PRNGKey, belief: Any) -> PlanResult:
    """Plan: repeat Simulate(b0, d_max) within the budget; return argmax_a Q(b0 a).

    A round runs up to ``batch_size`` simulations down the tree until each needs a new
    observation (or ends), then generates all those observations with one batched model call
    and backs the simulations up; see the module docstring for the algorithm line by line."""
    search = _Search(planner, params, key, belief)  # root prepared, its actions proposed
    while search.budget_left():  # time budget / num_simulations; abandons unfinished ones
        search.simulate_round()  # Simulate(b0, d_max) x batch, down to a widened observation
        if search.expansions:
            out = search.generate()  # o, r, b' <- G(b, a) for the round's expansions at once
            search.add_children(out)  # C(ba) <- C(ba) + {b'}; total <- r + gamma Rollout(b')
    return search.result()  # argmax_a Q(b0 a)


class _Search:
    """The state of one `DPWPlanner.plan` call: the tree, the host RNG, the simulations in flight
    and the counters; its methods are the algorithm's steps (module docstring). The hot ones
    (`simulate`, `action_prog_widen`, `backup`) unpack the tree's lists into locals on entry."""

    def __init__(self, planner: DPWPlanner, params: Params, key: PRNGKey, belief: Any):
        self.t0 = t0 = time.perf_counter()
        self.cfg = cfg = planner.config
        self.params, self.key = params, key
        self.deadline = t0 + cfg.time_budget if cfg.time_budget is not None else _INF
        self.max_sims = cfg.num_simulations if cfg.num_simulations is not None else (1 << 62)
        self.batch = batch = cfg.batch_size
        self.max_depth = cfg.max_depth
        self.gamma = float(cfg.discount)
        self.c = float(cfg.exploration)
        self.widen_actions = cfg.action_widening
        self.merge = cfg.merge_repeated_observations
        self.depth_value = cfg.value_at_depth_limit
        self.normalize = cfg.normalize_q
        group = lockstep.current()
        if group is None:
            self.expand_fn, self.propose_fn, prepare_fn = planner._expand, planner._propose, planner._prepare
        else:  # calls go with the other searches' of its lockstep group (results the same, bit for bit)
            self.expand_fn, self.propose_fn, prepare_fn = planner.lockstep_fns(group)
        self.prepare_fn = prepare_fn

        root_leaves, treedef = belief_leaves(belief)
        self.treedef = treedef
        prepare_time = 0.0
        if prepare_fn is not None:  # the root is prepared before the search (and counted in time)
            root_leaves = [np.asarray(x) for x in prepare_fn(params, root_leaves, treedef=treedef)]
            prepare_time = time.perf_counter() - t0
        self.cap = cap = (1024 if cfg.num_simulations is None
                          else min(max(cfg.num_simulations + 1, 16), 1 << 16))
        self.tree = tree = Tree(root_leaves, treedef, cfg.max_depth, capacity=cap)
        self.rand = random.Random(_key_seed(key)).random
        self.counter = 0  # jitted calls so far (folded into the key)
        lim_len = min(self.max_sims, 4095) + 1  # extended on demand (IndexError below)
        self.a_lim = _widening_limits(cfg.k_action, cfg.alpha_action, lim_len)
        self.o_lim = _widening_limits(cfg.k_observation, cfg.alpha_observation, lim_len)
        self.beliefs = tree.beliefs
        self.model_time = prepare_time  # seconds inside model calls (dispatch + compute + transfer)
        self.prepared = [True]  # per belief node: BeliefModel.prepare has run on its stored belief
        self.prepare_at = cfg.prepare_at
        self.expanded = collections.Counter()  # expansions so far per unprepared node (prepare_at > 1)
        self.propose_time = 0.0

        self.root_pool = root_pool = self.propose(0)
        tree.b_info[0] = (-1, cfg.max_depth, False, 0.0, 0.0, root_pool[None], 0)
        self.act_store = tree.actions = RowStore(root_pool.shape[1:], root_pool.dtype, cap)
        self.obs_store = None
        self.expansions: list = []  # queued expansions: (path, rewards, action id, child depth)
        self.resumed: list = []  # simulations to go on next round: (path, rewards, h, d, a or -1)
        self.started = 0
        self.num_expansions = 0
        self.buckets = [batch if cfg.pad_to_batch_size else _bucket(n, batch)
                        for n in range(batch + 1)]
        # What the hot methods unpack into locals (one attribute load, then list indexing only).
        self._simulate_locals = (
            tree.b_visits, tree.b_info, tree.b_node, tree.a_visits, tree.a_done, tree.a_q,
            tree.a_children, tree.a_samples, tree.a_pending, self.o_lim, self.expansions,
            self.resumed, self.rand)
        self._backup_locals = (self.gamma, tree.a_done, tree.a_q, tree.a_parent, tree.a_slot,
                               tree.b_node)
        self._generate_locals = (self.expansions, tree.a_parent, self.beliefs, params, treedef,
                                 batch, self.buckets, prepare_fn, self.prepared, key)
        self._add_locals = (tree, self.expansions, self.resumed, tree.b_visits, tree.b_info,
                            tree.b_node, tree.a_children, tree.a_samples, tree.a_pending,
                            tree.a_lookup, self.prepared, self.merge, prepare_fn is None)

    # ---- the round loop ------------------------------------------------------------------

    def budget_left(self) -> bool:
        """Plan's "within the budget": False once the deadline has passed (simulations still
        waiting are abandoned, `rollback`) or ``num_simulations`` have started and finished."""
        if _perf() >= self.deadline:
            for path, _, _, _, _ in self.resumed:  # abandoned: not counted as simulations
                self.rollback(path)
                self.started -= 1
            self.resumed.clear()
            return False
        return self.started < self.max_sims or bool(self.resumed)

    def simulate_round(self) -> None:
        """Plan's "repeat Simulate(b0, d_max)", one round: resume the simulations that waited
        (or met a repeated observation) last round, then start new ones up to ``batch_size``."""
        resumed = self.resumed
        todo = ()
        if resumed:
            todo = resumed[:]
            resumed.clear()
        simulate = self.simulate
        for path, rewards, h, d, a in todo:
            simulate(path, rewards, h, d, a)
        n_new = min(self.batch - len(todo), self.max_sims - self.started)
        max_depth = self.max_depth
        for _ in range(n_new):
            simulate([], [], 0, max_depth)
        self.started += n_new

    # ---- Simulate(b, d) --------------------------------------------------------------------

    def simulate(self, path: list, rewards: list, h: int, d: int, a: int = -1) -> None:
        """Simulate(h, d) down the tree, from belief node h at depth d (or from the observation
        step of action a, already selected): ActionProgWiden, then the observation widening
        test; "else: b', r <- sample uniformly from C(ba); Simulate(b', d - 1)" is the loop.
        Queues the simulation's expansion (G(b, a), next `generate`), or backs it up when it
        ends without one (d = 0 or b' terminal). ``path``/``rewards``: action ids and rewards
        so far. N(b), N(ba) count the visit at once (virtual visits, module docstring)."""
        (b_visits, b_info, b_node, a_visits, a_done, a_q, a_children, a_samples, a_pending,
         o_lim, expansions, resumed, rand) = self._simulate_locals
        while True:
            if a < 0:
                if d == 0:  # Simulate(h, 0) = 0
                    self.backup(path, rewards, b_info[h][_VALUE] if self.depth_value else 0.0)
                    return
                node = b_node[h]
                if node is None:
                    node = b_node[h] = NodeState(b_info[h])
                n_h = b_visits[h]
                slot = self.action_prog_widen(h, node, n_h)  # a <- ActionProgWiden(h)
                a = node.actions[slot]
                n_a = a_visits[a]
                a_visits[a] = n_a + 1
                b_visits[h] = n_h + 1
                node.inv_sqrt_n[slot] = 1.0 / sqrt(n_a + 1)
                if a_done[a] == 0:  # all its simulations in flight: rank below evaluated ones,
                    a_q[a] = node.q[slot] = -1e300 * (n_a + 1)  # fewest in flight first
                path.append(a)
            else:
                n_a = a_visits[a] - 1  # resumed: this simulation's visit is already counted
            # Observation widening: a new observation while |C(ha)| <= k_o N(ha)^alpha_o,
            # expansions in flight counted.
            try:
                lim = o_lim[n_a]
            except IndexError:
                cfg = self.cfg
                o_lim[:] = _widening_limits(cfg.k_observation, cfg.alpha_observation,
                                            2 * n_a + 2)
                lim = o_lim[n_a]
            samples = a_samples[a]
            if len(a_children[a]) + a_pending[a] <= lim:
                a_pending[a] += 1
                expansions.append((path, rewards, a, d - 1))
                return
            if not samples:  # only in-flight children: wait for them (next round)
                resumed.append((path, rewards, h, d, a))
                return
            h = samples[int(rand() * len(samples))]  # uniform over generated children
            info = b_info[h]
            rewards.append(info[_REWARD])
            if info[_TERMINAL]:  # terminal: Simulate returns 0
                self.backup(path, rewards, 0.0)
                return
            d -= 1
            a = -1

    def action_prog_widen(self, h: int, node: NodeState, n_h: int) -> int:
        """ActionProgWiden(h) at belief node h with N(h) = n_h: add NextAction(h) while
        |C(h)| <= k_a N(h)^alpha_a (tried at once), else an untried action, else the UCB argmax
        Q(ha) + c sqrt(log N(h) / N(ha)). Returns the action's slot in C(h) = node.actions."""
        acts = node.actions
        m = len(acts)
        if self.widen_actions:
            a_lim = self.a_lim
            try:
                new = m <= a_lim[n_h]
            except IndexError:
                cfg = self.cfg
                a_lim[:] = _widening_limits(cfg.k_action, cfg.alpha_action, 2 * n_h + 2)
                new = m <= a_lim[n_h]
        else:
            if m == 0:  # all actions at once (a finite action set)
                for _ in range(self.cfg.num_proposed_actions):
                    self.next_action(h, node)
                m = len(acts)
            new = False
        if new:  # a new action is tried at once (N(ha) = 0 scores +inf)
            self.next_action(h, node)
            node.tried = m + 1
            return m
        slot = node.tried
        if slot < m:  # untried actions first (N(ha) = 0 scores +inf)
            node.tried = slot + 1
            return slot
        k = self.c * sqrt(log(n_h)) if n_h > 1 else 0.0
        if self.normalize:  # UCB on Q min-max normalised over the node's evaluated children
            return _normalized_ucb(node.q[:m], node.inv_sqrt_n[:m], k)
        # UCB: argmax Q(ha) + c sqrt(log N(h)) / sqrt(N(ha))
        if m <= _SMALL_UCB:
            a_q, a_visits = self.tree.a_q, self.tree.a_visits
            best, slot = -_INF, 0
            for j in range(m):
                aj = acts[j]
                v = a_q[aj] + k * (1.0 / sqrt(a_visits[aj]))
                if v > best:
                    best, slot = v, j
            return slot
        if k == 0.0:
            return int(node.q.argmax())
        return int((node.q + k * node.inv_sqrt_n).argmax())

    def next_action(self, h: int, node: NodeState) -> int:
        """NextAction(h): add the next proposed action of node h to C(h) (refilling its pool,
        `propose`) as a new action node; returns its id."""
        pool = node.pool
        j = node.pool_next
        if pool is None or j >= pool.shape[0]:
            pool = node.pool = self.propose(h)
            j = 0
        node.pool_next = j + 1
        tree, act_store = self.tree, self.act_store
        a = len(tree.a_visits)
        if a >= act_store.data.shape[0]:
            act_store.reserve(a + 1 - act_store.size)
        act_store.data[a] = pool[j]
        act_store.size = a + 1
        acts = node.actions
        m = len(acts)
        acts.append(a)
        q = node.q
        if q is None:
            node.q = np.full(8, -_INF)
            node.inv_sqrt_n = np.zeros(8)
        elif m >= q.shape[0]:
            node.q = np.concatenate([q, np.full(m, -_INF)])
            node.inv_sqrt_n = np.concatenate([node.inv_sqrt_n, np.zeros(m)])
        tree.a_visits.append(0)
        tree.a_done.append(0)
        tree.a_q.append(-_INF)
        tree.a_parent.append(h)
        tree.a_slot.append(m)
        ch = []
        tree.a_children.append(ch)
        tree.a_samples.append(ch)
        tree.a_pending.append(0)
        tree.a_lookup.append(None)
        return a

    def propose(self, h: int) -> np.ndarray:
        """The actions NextAction draws from at belief node h: one `BeliefModel.sample_actions`
        call, [K, A] (the root's, and a node's refill once its pool is used up)."""
        t_call = time.perf_counter()
        pool = self.propose_fn(self.params, self.key, self.counter, self.beliefs.gather([h]),
                               treedef=self.treedef)
        self.counter += 1
        pool = np.asarray(pool)[0]
        self.propose_time += time.perf_counter() - t_call
        return pool

    # ---- o, r, b' <- G(b, a); C(ba) <- C(ba) + {b'} -----------------------------------------

    def generate(self) -> list[np.ndarray]:
        """o, r, b' <- G(b, a) for every expansion queued this round, in one batched model call
        padded to a bucket size (parents expanded for the first, or ``prepare_at``-th, time are
        prepared first).
        Returns [observation [B, O], [3, B] reward / terminal / value, pool, *new leaves]."""
        (expansions, a_parent, beliefs, params, treedef, batch, buckets, prepare_fn, prepared,
         key) = self._generate_locals
        n = len(expansions)
        aids = [a for _, _, a, _ in expansions]
        size = buckets[n]
        if size > n:
            aids += [aids[-1]] * (size - n)
        parents = [a_parent[a] for a in aids]
        t_call = _perf()
        if prepare_fn is not None:  # nodes expanded for the first (prepare_at-th) time: prepare them, once
            if self.prepare_at == 1:
                todo_ids = sorted({p for p in parents if not prepared[p]})
            else:
                expanded, at, todo = self.expanded, self.prepare_at, set()
                for p in parents[:n]:  # counted for unprepared nodes only: the count is read until prepared
                    if not prepared[p]:
                        c = expanded[p] = expanded[p] + 1
                        if c >= at:
                            todo.add(p)
                todo_ids = sorted(todo)
            if todo_ids:
                m = len(todo_ids)
                ids = todo_ids + [todo_ids[-1]] * (_bucket(m, batch) - m)  # always a power of two
                prep = prepare_fn(params, beliefs.gather(ids), treedef=treedef)
                beliefs.set_rows(todo_ids, [np.asarray(x)[:m] for x in prep])
                for p in todo_ids:
                    prepared[p] = True
                self.counter += 1
        depths = [d for _, _, _, d in expansions]
        depths = np.asarray(depths + [depths[-1]] * (size - n), np.int32)
        out = self.expand_fn(params, key, self.counter, beliefs.gather(parents),
                             self.act_store.data[aids], depths, treedef=treedef)
        self.counter += 1
        out = [np.asarray(x) for x in out]
        self.model_time += _perf() - t_call
        return out

    def add_children(self, out: list[np.ndarray]) -> None:
        """C(ba) <- C(ba) + {b'} for each expansion of the round (``out`` from `generate`) and
        "total <- r + gamma Rollout(b')" backed up; an observation equal to an existing child's
        (``merge_repeated_observations``) adds a sample of that child instead and the
        simulation goes on from it next round."""
        (tree, expansions, resumed, b_visits, b_info, b_node, a_children, a_samples, a_pending,
         a_lookup, prepared, merge, unprepared) = self._add_locals
        backup = self.backup
        obs, scalars, pool = out[:3]
        new_leaves = out[3:]
        rew_l, term_l, val_l = scalars.tolist()
        obs_store = self.obs_store
        if obs_store is None:
            obs_store = self.obs_store = tree.observations = RowStore(obs.shape[1:], obs.dtype,
                                                                      self.cap)
            obs_store.append(np.zeros((1, *obs.shape[1:]), obs.dtype))
        if merge:
            obs_bytes = obs.tobytes()
            width = obs.itemsize * obs.shape[1]
        n = len(expansions)
        self.num_expansions += n
        new_rows = None  # row indices of new nodes, once a row merged
        for j in range(n):
            path, rewards, a, dc = expansions[j]
            a_pending[a] -= 1
            r = rew_l[j]
            t = term_l[j] > 0.5
            v = val_l[j]
            rewards.append(r)
            if merge:
                okey = obs_bytes[j * width:(j + 1) * width]
                lookup = a_lookup[a]
                if lookup is None:
                    lookup = a_lookup[a] = {}
                old = lookup.get(okey)
                if old is not None:  # a repeated observation: go on from the existing child
                    samples = a_samples[a]
                    if samples is a_children[a]:
                        samples = a_samples[a] = list(samples)
                    samples.append(old)
                    if new_rows is None:
                        new_rows = list(range(j))
                    if t or b_info[old][_TERMINAL]:
                        backup(path, rewards, 0.0)
                    else:
                        resumed.append((path, rewards, old, dc, -1))
                    continue
                lookup[okey] = len(b_visits)
            h = len(b_visits)
            b_visits.append(0)
            prepared.append(unprepared)
            b_info.append((a, dc, t, r, v, pool, j))  # _PARENT, _DEPTH, ... _POOLS, _ROW
            b_node.append(None)
            ch = a_children[a]
            ch.append(h)
            samples = a_samples[a]
            if samples is not ch:
                samples.append(h)
            if new_rows is not None:
                new_rows.append(j)
            backup(path, rewards, v)  # total <- r + gamma Rollout(b') (value is 0 if terminal)
        if new_rows is None:
            self.beliefs.append(new_leaves, n)
            obs_store.append(obs[:n])
        elif new_rows:
            rows = np.asarray(new_rows)
            self.beliefs.append_rows(new_leaves, rows)
            obs_store.append(obs[rows])
        expansions.clear()

    # ---- N(b) += 1; N(ba) += 1; Q(ba) += (total - Q(ba)) / N(ba) ----------------------------

    def backup(self, path: list, rewards: list, total: float) -> None:
        """Algorithm 1 / PFT-DPW: total <- r + gamma total; N(ha) += 1; Q += (total - Q) / N,
        up ``path`` from the leaf (N(h), N(ha) were counted on the way down)."""
        gamma, a_done, a_q, a_parent, a_slot, b_node = self._backup_locals
        for i in range(len(path) - 1, -1, -1):
            a = path[i]
            total = rewards[i] + gamma * total
            n = a_done[a] + 1
            a_done[a] = n
            q = total if n == 1 else a_q[a] + (total - a_q[a]) / n
            a_q[a] = q
            b_node[a_parent[a]].q[a_slot[a]] = q

    def rollback(self, path: list) -> None:
        """Undo the virtual visits of a simulation abandoned at the deadline."""
        tree = self.tree
        a_visits, a_parent, a_slot, b_visits, b_node = (tree.a_visits, tree.a_parent,
                                                        tree.a_slot, tree.b_visits, tree.b_node)
        for a in path:
            n = a_visits[a] - 1
            a_visits[a] = n
            h = a_parent[a]
            b_visits[h] -= 1
            b_node[h].inv_sqrt_n[a_slot[a]] = 1.0 / sqrt(n) if n > 0 else 0.0

    # ---- Plan: return argmax_a Q(b0 a) -------------------------------------------------------

    def result(self) -> PlanResult:
        """The `PlanResult`: the root action chosen by ``final_action`` and the search's counts."""
        elapsed = time.perf_counter() - self.t0
        tree, act_store, a_done, a_q = self.tree, self.act_store, self.tree.a_done, self.tree.a_q
        root = [] if tree.b_node[0] is None else tree.b_node[0].actions
        root_n = np.asarray([a_done[a] for a in root], np.int64)
        root_q = np.asarray([a_q[a] if a_done[a] > 0 else math.nan for a in root], np.float64)
        best = _final_action(root_q, root_n, self.cfg.final_action)
        root_actions = act_store.data[np.asarray(root, np.int64)] if root else act_store.data[:0]
        if tree.observations is None:
            tree.observations = RowStore((0,), np.float32, 1)
            tree.observations.append(np.zeros((1, 0), np.float32))
        prepared = sum(self.prepared) if self.prepare_fn is not None else 0
        return PlanResult(
            action=np.array(root_actions[best]) if root else np.array(self.root_pool[0]),
            action_index=best,
            root_actions=np.array(root_actions),
            root_q=root_q,
            root_n=root_n,
            num_simulations=self.started,
            elapsed=elapsed,
            num_belief_nodes=len(tree.b_visits),
            num_action_nodes=len(tree.a_visits),
            num_expansions=self.num_expansions,
            num_model_calls=self.counter,
            num_prepared=prepared,
            model_time=self.model_time + self.propose_time,
            tree=tree,
            stats=tree_stats(tree, self.max_depth, prepared),  # after the clock: not in `elapsed`
        )
