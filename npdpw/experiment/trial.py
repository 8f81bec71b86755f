"""One trial: the block's COM and keys from (seed, table, trial), the world, the closed-loop episode."""

from __future__ import annotations

import functools
import json
import time
import zlib
from typing import Any

import numpy as np

from npdpw.experiment.config import ENGINES, ExperimentConfig, TrialSpec, planner_budget


def _name_hash(name: str) -> int:
    return zlib.crc32(name.encode()) & 0x7FFFFFFF


def trial_key(seed: int, table: str, trial: int):
    """The jax key of trial ``trial`` on the table named ``table`` (`Table.name`, not a path): every
    random draw of the trial derives from it."""
    import jax

    return jax.random.fold_in(jax.random.fold_in(jax.random.key(seed), _name_hash(table)), trial)


def trial_com(seed: int, table: str, trial: int, com_range: tuple[float, float]) -> np.ndarray:
    """[2] the trial's true COM, uniform in the footprint box [-hx, hx] x [-hy, hy]."""
    import jax

    u = jax.random.uniform(jax.random.fold_in(trial_key(seed, table, trial), 0), (2,), minval=-1.0, maxval=1.0)
    return np.asarray(u, np.float64) * np.asarray(com_range, np.float64)


def trial_object(seed: int, table: str, trial: int, sim_cfg, user_object: dict | None = None) -> np.ndarray:
    """[7] the trial's object row (`sim.objects`) for an object family: extents, COM, friction and
    mass drawn from the family, seeded by (seed, table, trial); for the shape family its shape row
    [22] (`sim.shapes`). ``user_object`` (`ExperimentConfig.user_object`): that object in every
    trial, the hidden values it leaves out drawn from the shape family, seeded the same way."""
    if user_object is not None:
        from sim import shapes as sim_shapes

        obj = sim_shapes.parse_shape(user_object, source="object")
        return sim_shapes.object_row(obj, sim_cfg, (seed, _name_hash(table), trial))
    from sim.objects import sample_objects

    return sample_objects(sim_cfg, 1, (seed, _name_hash(table), trial))[0]


class World:
    """The real system of a trial: one push at a time with the true COM or object (MJX or MuJoCo C)."""

    def __init__(self, sim_cfg, engine: str = "mjx"):
        from sim import push

        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        self.cfg, self.engine = sim_cfg, engine
        self._engine = None  # the MuJoCo C engine (its native rollout threads), closed by `close`
        if engine == "mjx":
            self._push = lambda *a, offsets=None, lengths=None: push.push_batch(sim_cfg, *a[:3], noise=a[3],
                                                                                offsets=offsets, lengths=lengths)
        else:
            self._engine = push.CEngine(sim_cfg, nthread=1)
            self._push = self._engine.push

    def close(self) -> None:
        """Release the C engine (idempotent); the world cannot push after it."""
        if self._engine is not None:
            self._engine.close()
            self._engine = None
            self._push = None

    def push(self, key, pose: np.ndarray, angle: float, com: np.ndarray,
             offset: float | None = None, length: float | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
        """(true pose [3], observed pose [3], valid) after pushing the block at ``pose`` along ``angle``;
        ``com`` is the true COM [2] or, for an object family, the object row [7].

        ``offset`` [m]: the commanded contact offset of a 2-D action (None: the angle-only push, the
        old code path). A planner bounds it by the face's reach at the yaw it observed; the world
        clips it to the reach at the true yaw (`sim.push.offset_bound`; a shape's extent across the
        push, `sim.shapes.offset_range`), which only differs for a yaw error beyond the planner's
        slack (`PushProblem.offset_fraction`). Not for the box family. ``length`` [m]: the pusher's
        travel of a 3-D action (issue 45; a shape only, `sim.push`), None: the default push."""
        from sim import push

        noise = push.sample_noise(self.cfg, key, 1)
        f = np.float32 if self.engine == "mjx" else np.float64
        args = (np.asarray(pose, f)[None], np.asarray([angle], f), np.asarray(com, f)[None], noise)
        if offset is None:
            res = self._push(*args)
        else:
            from sim import shapes as sim_shapes

            rel = float(args[1][0]) - float(args[0][0, 2])
            if sim_shapes.is_shape_rows(np.ravel(com)):  # a shape: its extent across the push at the true yaw
                lo, hi = sim_shapes.offset_range(sim_shapes.row_vertices(np.ravel(com)), rel)
            elif np.size(com) != 2:
                raise ValueError("the world pushes with a contact offset only for a single block (a COM [2]) or a "
                                 f"shape (a shape row [22]), not an object row [{np.size(com)}]")
            else:
                hi = float(push.offset_bound(np.asarray(self.cfg.block.half, np.float64), rel))
                lo = -hi
            extra = {} if length is None else {"lengths": np.asarray([length], f)}
            res = self._push(*args, offsets=np.asarray([np.clip(offset, lo, hi)], f), **extra)
        return (np.asarray(res.pose[0], np.float64), np.asarray(res.observed[0], np.float64), bool(res.valid[0]))


def support_point(pose, com, fall_test: str = "com") -> np.ndarray:
    """The point [2] whose leaving the table is a fall (`ExperimentConfig.fall_test`): the COM's
    world position for "com" (``com`` [2] in the block frame, composed with ``pose`` [3]), the
    block's centre for "centre"."""
    from sim.falls import com_world

    pose = np.asarray(pose, np.float64)
    if fall_test == "centre":
        return pose[:2]
    return com_world(pose, com)


def _floats(x, nd=6):
    return [round(float(v), nd) for v in np.ravel(x)]


def run_trial(spec: TrialSpec, agent, world: World, table, config: ExperimentConfig, com_range) -> dict[str, Any]:
    """Run one closed-loop episode and return its record (one results.jsonl line).

    ``com_range``: the footprint half extents (hx, hy) the trial's COM is drawn in, or the
    `SimConfig`: with a family, the trial draws a whole object (`trial_object`), the agents and
    the world get its row [7] and the record its ``object``.

    Per step: the pose before and after (``poses`` [steps + 1, 3], the true pose), the observation
    (``observed``), the world push angle (``actions``), with 2-D actions (an agent whose
    ``action_dim`` is 2) the commanded contact offset [m] (``offsets``; angle-only records have no
    such key, as before), with 3-D actions also the pusher's travel [m] (``lengths``), Eq. 1 reward at the new pose, planning time
    (the planner's own clock), wall time of the step (planning, simulation and belief update),
    search simulations and what the search built (``tree``: `npdpw.search.TreeStats` as a dict per
    push; empty for greedy and random). Per trial: progress, fell, goal, tipped, steps; with a
    pose goal (`Table.pose_goal`) also the final ``yaw_error`` [rad] (modulo the true block's
    symmetry, which the goal test and the rewards use too).
    """
    import jax

    if table.name != spec.table:
        raise ValueError(f"trial of table {spec.table!r} given the table named {table.name!r}")
    t_start = time.perf_counter()
    key = trial_key(config.seed, spec.table, spec.trial)
    k_world, k_reset, k_act, k_obs = (jax.random.fold_in(key, i) for i in (1, 2, 3, 4))
    from sim.config import SimConfig
    from sim.tables import yaw_error, yaw_symmetry

    from sim import shapes as sim_shapes

    from sim.objects import row_layout

    obj = layout = None
    if isinstance(com_range, SimConfig):
        if com_range.family is not None or com_range.shapes is not None:
            obj = trial_object(config.seed, spec.table, spec.trial, com_range, config.user_object)
            layout = row_layout(com_range)
        com_range = com_range.com_range
    shaped = obj is not None and sim_shapes.is_shape_rows(obj)
    com = trial_com(config.seed, spec.table, spec.trial, com_range) if obj is None else obj[layout.com]
    truth = com if obj is None else obj
    pose = np.asarray(table.start, np.float64)
    # the true block's: what its yaw counts modulo
    sym = (yaw_symmetry(com_range if obj is None else obj[:2]) if not shaped else sim_shapes.yaw_period(obj))
    yaw_goal = {}  # a pose goal's goal test and reward read the yaw (`Table.pose_goal`); Eq. 1 does not
    t0 = time.perf_counter()
    state = agent.reset(k_reset, pose, truth)
    reset_s = time.perf_counter() - t0
    poses, observed, actions, rewards, plan_t, wall_t, sims = [_floats(pose)], [], [], [], [], [], []
    offsets = []  # per push, the commanded contact offset [m] (2-D and 3-D actions only)
    lengths = []  # per push, the pusher's travel [m] (3-D actions only)
    dim = getattr(agent, "action_dim", 1)
    two_d, three_d = dim >= 2, dim == 3
    trees = []  # per push, what the search built (`TreeStats`); empty for planners without search
    fell = goal = tipped = False
    for step in range(config.max_steps):
        t0 = time.perf_counter()
        d = agent.act(jax.random.fold_in(k_act, step), state)
        if two_d:
            new_pose, obs, valid = world.push(jax.random.fold_in(k_world, step), pose, d.action, truth, offset=d.offset,
                                              length=d.length if three_d else None)
            offsets.append(round(float(d.offset), 6))
            if three_d:
                lengths.append(round(float(d.length), 6))
        else:
            new_pose, obs, valid = world.push(jax.random.fold_in(k_world, step), pose, d.action, truth)
        actions.append(round(float(d.action), 6))
        plan_t.append(round(float(d.elapsed), 6))
        sims.append(int(d.num_simulations))
        if d.plan is not None and d.plan.stats is not None:
            trees.append(d.plan.stats.to_dict())
        if not valid:  # tipped or the physics failed: the trial ends, the block stays where it was
            tipped = True
            wall_t.append(round(time.perf_counter() - t0, 6))
            break
        pose = new_pose
        xy = pose[:2]
        if table.pose_goal:
            yaw_goal = {"yaw": float(pose[2]), "symmetry": sym}
        poses.append(_floats(pose))
        observed.append(_floats(obs))
        fell = not bool(table.on_table(support_point(pose, com, config.fall_test)))
        goal = not fell and bool(table.in_goal(xy, **yaw_goal))
        rewards.append(round(float(table.reward(xy, fallen=fell, **yaw_goal)), 4))
        if not (fell or goal) and step + 1 < config.max_steps:
            if two_d:
                state = agent.observe(jax.random.fold_in(k_obs, step), state, d.action, obs, d.offset,
                                      **({"length": d.length} if three_d else {}))
            else:
                state = agent.observe(jax.random.fold_in(k_obs, step), state, d.action, obs)
        wall_t.append(round(time.perf_counter() - t0, 6))
        if fell or goal:
            break
    return {
        **spec.to_dict(), "budget_unit": config.budget_unit, "seed": config.seed, "engine": config.engine,
        "fall_test": config.fall_test,
        "failed": False, "com": _floats(com), **({} if obj is None else {"object": _floats(obj)}),
        "steps": len(actions),
        "progress": round(float(table.progress(np.asarray(pose[:2]))), 6), "fell": fell, "goal": goal,
        **({"yaw_error": round(float(yaw_error(pose[2], table.goal_yaw, sym)), 6)} if table.pose_goal else {}),
        **final_errors(table, pose, sym, goal, len(actions)),
        "tipped": tipped, "final_pose": _floats(pose), "poses": poses, "observed": observed, "actions": actions,
        **({"offsets": offsets} if two_d else {}), **({"lengths": lengths} if three_d else {}),
        "rewards": rewards, "plan_time": plan_t, "wall_time": wall_t, "simulations": sims, "tree": trees,
        "reset_s": round(reset_s, 4), "trial_s": round(time.perf_counter() - t_start, 4),
    }


def final_error_mm(table, pose) -> float:
    """The distance [mm, rounded to 1 um] of a final pose's [3] centre from ``table``'s goal centre."""
    return round(1000.0 * float(table.goal_distance(np.asarray(pose[:2], np.float64))), 3)


def final_errors(table, pose, symmetry: float, goal: bool, steps: int) -> dict[str, Any]:
    """What a user reads to choose a tolerance (issue 45): the final position error
    ``final_error_mm`` [mm] from the goal centre, with a pose goal the final yaw error
    ``final_yaw_error_deg`` [deg] (modulo the block's ``symmetry``), and ``goal_push``, the push at
    which the goal was first reached (1-based; None where it never was: a trial ends at the goal)."""
    from sim.tables import yaw_error

    out = {"final_error_mm": final_error_mm(table, pose)}
    if table.pose_goal:
        out["final_yaw_error_deg"] = round(float(np.degrees(yaw_error(pose[2], table.goal_yaw, symmetry))), 3)
    out["goal_push"] = steps if goal else None
    return out


def failed_record(spec: TrialSpec, config: ExperimentConfig, error: str, attempts: int) -> dict[str, Any]:
    """The record of a trial that crashed on every attempt."""
    return {**spec.to_dict(), "budget_unit": config.budget_unit, "seed": config.seed, "engine": config.engine,
            "failed": True, "error": error, "attempts": attempts}


class TrialContext:
    """What one process needs to run trials: models, tables, the world, agents (all cached).

    Agent construction and ``reset`` compile jitted code once per (table, planner) in a process,
    so agents are kept per (table, planner, budget) and reused across trials.
    """

    def __init__(self, config: ExperimentConfig):
        from npdpw import pushing

        pushing.use_sync_dispatch()  # the search blocks on every call: async dispatch only costs
        self.config = config
        self.models = pushing.load_models(config.checkpoint)
        self.tables = config.tables_by_name
        self.world = World(self.models.sim, config.engine)
        self._worlds: dict[int, World] = {}  # lockstep slots' own worlds (slot 0 is ``world``)
        self._agents: dict[tuple, Any] = {}

    def agent(self, spec: TrialSpec, slot: int = 0):
        """The agent of ``spec``'s (table, planner, budget); lockstep slots (`execute_lockstep`)
        each keep their own, as an agent holds its trial's state between pushes."""
        from npdpw import pushing

        k = (spec.table, spec.planner, spec.budget) + ((slot,) if slot else ())
        if k not in self._agents:
            table = self.tables[spec.table]
            dpw, rollout = pushing.search_settings(self.config.search)
            dpw = planner_budget(dpw, spec.planner, spec.budget, self.config)
            self._agents[k] = pushing.make_agent(spec.planner, table, self.models, dpw=dpw, **rollout)
        return self._agents[k]

    def run(self, spec: TrialSpec, slot: int = 0) -> dict[str, Any]:
        """One trial's record; ``slot`` > 0: with that lockstep slot's own agent and world."""
        if slot and slot not in self._worlds:
            self._worlds[slot] = World(self.models.sim, self.config.engine)
        world = self._worlds[slot] if slot else self.world
        return run_trial(spec, self.agent(spec, slot), world, self.tables[spec.table], self.config, self.models.sim)

    def close(self) -> None:
        """Release the worlds' engines and drop the agents."""
        self.world.close()
        for w in self._worlds.values():
            w.close()
        self._worlds.clear()
        self._agents.clear()


_CONTEXTS: dict[str, TrialContext] = {}


def _context(config: dict[str, Any]) -> TrialContext:
    """This process's `TrialContext` of a sweep's config (plain dict), made once."""
    cfg = ExperimentConfig.from_dict(config)
    k = json.dumps(cfg.to_dict(), sort_keys=True)
    if k not in _CONTEXTS:
        from sim.cache import enable_compilation_cache

        enable_compilation_cache()
        for ctx in _CONTEXTS.values():  # another sweep's context in this process: release it first
            ctx.close()
        _CONTEXTS.clear()
        _CONTEXTS[k] = TrialContext(cfg)
    return _CONTEXTS[k]


def execute(spec: dict[str, Any], config: dict[str, Any]) -> dict[str, Any]:
    """Run one trial from plain dicts (what workers receive), with a per-process `TrialContext`."""
    return _context(config).run(TrialSpec(**spec))


def execute_lockstep(specs: list[dict[str, Any]], config: dict[str, Any], width: int):
    """Run trials (plain dicts) ``width`` at a time in lockstep (`npdpw.search.lockstep`): their
    searches' model calls go together, each equal bit for bit to the call made alone, so every
    record equals its one-at-a-time record but for the clocks (``plan_time``, ``wall_time``,
    ``reset_s``, ``trial_s``: a lockstep trial's clocks run while the others' work runs too).
    Yields ``(index in specs, ok, record or error text)`` as trials finish. Simulation budgets
    only (a time budget would buy a search less the others' share of the machine): the sweep
    checked that before it sent any trial (`npdpw.experiment.prepare_sweep`)."""
    from npdpw.experiment.runners import error_text
    from npdpw.search import lockstep

    ctx = _context(config)
    tasks = [functools.partial(_run_slot, ctx, TrialSpec(**s)) for s in specs]
    for i, ok, out in lockstep.run_in_lockstep(tasks, width):
        yield i, ok, out if ok else error_text(out)


def _run_slot(ctx: TrialContext, spec: TrialSpec, slot: int) -> dict[str, Any]:
    return ctx.run(spec, slot + 1)

