"""The closed-loop experiment (paper Section V): planners push blocks of unknown COM to the goal.

A *trial* (`run_trial`) is one episode: a COM drawn uniformly in the block's footprint, the block
at the table's start pose, then up to ``max_steps`` pushes, each planned by an agent
(`npdpw.pushing.make_agent`) within its budget, executed in the world (MJX by default, the true COM
and the simulator's noise) and observed; the agent updates its belief from the observation. The
trial ends when the block is off the table (fell), in the goal, tipped (a push with
``valid == False``: the physics failed or the block tipped; the pose stays the start pose of that
push) or after ``max_steps`` pushes. Its progress is `Table.progress` of the final block position,
a fallen block scored where it fell, unclipped.

Paired comparison: a trial's COM, the world noise of each push and the agents' keys derive only
from (seed, table name, trial index), so every planner and budget faces the same blocks. A table is
named by its `Table.name` (a built-in's name, or the "name" of a JSON file), never by how its path
was written: trials, records and summaries use the name. `paired_differences` compares planners
trial by trial.

A *sweep* (`run_sweep`) runs every (table, planner, budget, trial) of an `ExperimentConfig` into an
output folder (`ResultsFolder`):

  config.json      the experiment, the checkpoint's fingerprint, the simulator and search configs
  results.jsonl    one JSON line per finished trial, appended and flushed as each finishes
  summary.md/.csv  mean progress +- standard error, fall / goal / tipped rates, simulations and
                   planning time per step, per table x planner x budget (`summarize`); then, in
                   summary.md and paired.csv, the paired differences of every two planners per
                   table x budget with bootstrap intervals (`paired_differences`)

Re-running the same sweep on the folder skips the finished trials (a killed sweep resumes; a
partial last line from a kill is dropped); another experiment on it is refused (`FolderError`).
Trials are independent tasks: in this process (``workers=0``), on a pool of spawned worker
processes each pinned to its share of the cores (``workers=N``), or on a Ray cluster
(``ray_address``). A trial that raises, whose worker dies, or that runs past ``trial_timeout``
is retried once, then recorded as failed (``"failed": true`` with its error), never dropped
(`npdpw.runners`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
import zlib
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from npdpw import runners

VERSION = 1
ENGINES = ("mjx", "mujoco")
BUDGET_UNITS = ("seconds", "simulations")
TABLE_NAMES = ("open", "strip", "ring")
DEFAULT_CHECKPOINT = "checkpoints/default"
RESULTS, CONFIG, SUMMARY_MD, SUMMARY_CSV = "results.jsonl", "config.json", "summary.md", "summary.csv"
PAIRED_CSV = "paired.csv"


class FolderError(ValueError):
    """The output folder cannot be used: unreadable, or it holds another experiment."""


# ----------------------------------------------------------------------------------------------
# Configuration.


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Everything that decides a sweep's results (what config.json records and resume compares).

    Attributes:
      tables: what `sim.tables.get_table` loads: open, strip, ring, or a JSON file's path. Trials
        and records use each table's name (`table_names`); two entries with one name (the same
        table twice, or two tables sharing a name) are refused.
      planners: agent names (`npdpw.pushing.make_agent`: npt, pft<N>, oracle, greedy, random).
      budgets: planning budget per push, in ``budget_unit`` (seconds of the planner's clock, or
        search simulations).
      trials: trials per table x planner x budget (trial i of a table is the same block for all).
      seed: seed of the COMs, world noise and agent keys.
      max_steps: pushes per trial at most (the paper's 30).
      budget_unit: "seconds" (the paper's) or "simulations" (machine-independent, for tests).
      engine: the world: "mjx" (the default) or "mujoco" (MuJoCo C, same physics, faster on a CPU).
      checkpoint: training run folder with the PNP and supervised models.
      search: search settings that replace the planners' defaults (`npdpw.pushing.search_settings`:
        `DPWConfig` fields and rollout keywords), e.g. ``{"k_action": 1.0}``; {} for the defaults.
    """

    tables: tuple[str, ...]
    planners: tuple[str, ...]
    budgets: tuple[float, ...]
    trials: int
    seed: int = 0
    max_steps: int = 30
    budget_unit: str = "seconds"
    engine: str = "mjx"
    checkpoint: str = DEFAULT_CHECKPOINT
    search: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        for name in ("tables", "planners", "budgets"):
            v = getattr(self, name)
            if isinstance(v, str) or not isinstance(v, Iterable):
                raise ValueError(f"{name} must be a list, got {v!r}")
            object.__setattr__(self, name, tuple(v))
            if not getattr(self, name):
                raise ValueError(f"{name} must not be empty")
            if len(set(getattr(self, name))) != len(getattr(self, name)):
                raise ValueError(f"{name} has repeated entries: {list(getattr(self, name))}")
        from sim.tables import get_table

        loaded: dict[str, tuple[str, Any]] = {}  # table name -> (entry, Table)
        for t in self.tables:
            table = get_table(t)  # raises TableError (a ValueError) naming the table
            if table.name in loaded:
                first, other = loaded[table.name]
                what = "the same table" if other == table else f"two different tables both named {table.name!r}"
                raise ValueError(f"tables {first!r} and {t!r} are {what}; a sweep names its trials by table name")
            loaded[table.name] = (t, table)
        object.__setattr__(self, "_tables", {name: table for name, (_, table) in loaded.items()})
        from npdpw.pushing import PLANNERS, is_planner

        for p in self.planners:
            if not is_planner(p):
                raise ValueError(f"unknown planner {p!r}; choose from {', '.join(PLANNERS)} "
                                 "(or pft<N>, pft<N>rs for N particles)")
        if self.budget_unit not in BUDGET_UNITS:
            raise ValueError(f"budget_unit must be one of {BUDGET_UNITS}, got {self.budget_unit!r}")
        budgets = []
        for b in self.budgets:
            if isinstance(b, bool) or not isinstance(b, (int, float)) or not math.isfinite(b) or b <= 0:
                raise ValueError(f"budgets must be numbers > 0, got {b!r}")
            if self.budget_unit == "simulations" and float(b) != int(b):
                raise ValueError(f"a simulation budget must be a whole number, got {b!r}")
            budgets.append(float(b))
        object.__setattr__(self, "budgets", tuple(budgets))
        for name, lo in (("trials", 1), ("max_steps", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {self.engine!r}")
        if not isinstance(self.search, dict):
            raise ValueError(f"search must be a dict of search settings, got {self.search!r}")
        from npdpw.pushing import search_settings

        search_settings(self.search)  # raises ValueError naming a bad setting
        object.__setattr__(self, "search", dict(sorted(self.search.items())))

    @property
    def table_names(self) -> tuple[str, ...]:
        """The tables' names (`Table.name`), in ``tables`` order: what trials and records use."""
        return tuple(self._tables)

    def table(self, name: str):
        """The `sim.tables.Table` named ``name`` (KeyError if the sweep has none)."""
        return self._tables[name]

    @property
    def tables_by_name(self) -> dict[str, Any]:
        """{`Table.name`: `sim.tables.Table`} of the sweep's tables, in ``tables`` order (a copy)."""
        return dict(self._tables)

    def replace(self, **changes) -> "ExperimentConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ExperimentConfig":
        return cls(**d)

    def specs(self) -> list["TrialSpec"]:
        """Every trial, grouped by planner and table (agents and compiled code are reused)."""
        return [TrialSpec(t, p, b, i) for p in self.planners for t in self.table_names for b in self.budgets
                for i in range(self.trials)]


# Presets. quick: the README's main job, about 10 minutes on the 2-core CPU from a cold start
# (measured; see the README). paper: the paper's budgets and trial count.
# Worker processes a preset runs on by default (capped at the usable cores; 0: in this process).
PRESET_WORKERS = {"quick": 2, "paper": 0}
PRESETS: dict[str, dict[str, Any]] = {
    "quick": dict(tables=TABLE_NAMES, planners=("npt", "pft10", "pft30", "pft100", "oracle"),
                  budgets=(0.1, 0.3), trials=2, max_steps=30),
    "paper": dict(tables=TABLE_NAMES, planners=("npt", "pft10", "pft30", "pft100", "oracle"),
                  budgets=(0.5, 1.0, 2.0, 3.0, 5.0, 10.0), trials=15, max_steps=30),
}


def default_workers(preset_name: str) -> int:
    """The preset's worker processes on this machine: PRESET_WORKERS capped at the usable cores
    (0, in this process, when only one core is usable)."""
    n = min(PRESET_WORKERS.get(preset_name, 0), len(os.sched_getaffinity(0)))
    return n if n >= 2 else 0


def preset(name: str, **overrides) -> ExperimentConfig:
    """The named preset with ``overrides`` (None values are ignored). ValueError on an unknown name."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    d = dict(PRESETS[name])
    d.update({k: v for k, v in overrides.items() if v is not None})
    return ExperimentConfig(**d)


@dataclasses.dataclass(frozen=True, order=True)
class TrialSpec:
    """One trial of a sweep: which block (table name, trial index) and which agent (planner, budget)."""

    table: str
    planner: str
    budget: float
    trial: int

    @property
    def key(self) -> tuple[str, str, float, int]:
        return (self.table, self.planner, float(self.budget), int(self.trial))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def record_key(record: dict[str, Any]) -> tuple[str, str, float, int]:
    return (record["table"], record["planner"], float(record["budget"]), int(record["trial"]))


def checkpoint_fingerprint(run: str) -> str:
    """sha256 over the PNP and supervised checkpoint files of a run (what the planners load)."""
    from npdpw import checkpoint

    h = hashlib.sha256()
    for kind in ("pnp", "supervised"):
        with open(checkpoint.resolve(run, kind), "rb") as f:
            h.update(f.read())
    return h.hexdigest()[:16]


# ----------------------------------------------------------------------------------------------
# One trial.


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


class World:
    """The real system of a trial: one push at a time with the true COM (MJX or MuJoCo C)."""

    def __init__(self, sim_cfg, engine: str = "mjx"):
        from sim import push

        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
        self.cfg, self.engine = sim_cfg, engine
        self._push = push.make_push_fn(sim_cfg) if engine == "mjx" else push.CEngine(sim_cfg, nthread=1).push

    def push(self, key, pose: np.ndarray, angle: float, com: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """(true pose [3], observed pose [3], valid) after pushing the block at ``pose`` along ``angle``."""
        from sim import push

        noise = push.sample_noise(self.cfg, key, 1)
        f = np.float32 if self.engine == "mjx" else np.float64
        res = self._push(np.asarray(pose, f)[None], np.asarray([angle], f), np.asarray(com, f)[None], noise)
        return (np.asarray(res.pose[0], np.float64), np.asarray(res.observed[0], np.float64), bool(res.valid[0]))


def _floats(x, nd=6):
    return [round(float(v), nd) for v in np.ravel(x)]


def run_trial(spec: TrialSpec, agent, world: World, table, config: ExperimentConfig, com_range) -> dict[str, Any]:
    """Run one closed-loop episode and return its record (one results.jsonl line).

    Per step: the pose before and after (``poses`` [steps + 1, 3], the true pose), the observation
    (``observed``), the world push angle (``actions``), Eq. 1 reward at the new pose, planning time
    (the planner's own clock), wall time of the step (planning, simulation and belief update) and
    search simulations. Per trial: progress, fell, goal, tipped, steps.
    """
    import jax

    if table.name != spec.table:
        raise ValueError(f"trial of table {spec.table!r} given the table named {table.name!r}")
    t_start = time.perf_counter()
    key = trial_key(config.seed, spec.table, spec.trial)
    k_world, k_reset, k_act, k_obs = (jax.random.fold_in(key, i) for i in (1, 2, 3, 4))
    com = trial_com(config.seed, spec.table, spec.trial, com_range)
    pose = np.asarray(table.start, np.float64)
    t0 = time.perf_counter()
    state = agent.reset(k_reset, pose, com)
    reset_s = time.perf_counter() - t0
    poses, observed, actions, rewards, plan_t, wall_t, sims = [_floats(pose)], [], [], [], [], [], []
    fell = goal = tipped = False
    for step in range(config.max_steps):
        t0 = time.perf_counter()
        d = agent.act(jax.random.fold_in(k_act, step), state)
        new_pose, obs, valid = world.push(jax.random.fold_in(k_world, step), pose, d.action, com)
        actions.append(round(float(d.action), 6))
        plan_t.append(round(float(d.elapsed), 6))
        sims.append(int(d.num_simulations))
        if not valid:  # tipped or the physics failed: the trial ends, the block stays where it was
            tipped = True
            wall_t.append(round(time.perf_counter() - t0, 6))
            break
        pose = new_pose
        xy = pose[:2]
        poses.append(_floats(pose))
        observed.append(_floats(obs))
        rewards.append(round(float(table.reward(xy)), 4))
        fell, goal = not bool(table.on_table(xy)), bool(table.in_goal(xy))
        if not (fell or goal) and step + 1 < config.max_steps:
            state = agent.observe(jax.random.fold_in(k_obs, step), state, d.action, obs)
        wall_t.append(round(time.perf_counter() - t0, 6))
        if fell or goal:
            break
    return {
        **spec.to_dict(), "budget_unit": config.budget_unit, "seed": config.seed, "engine": config.engine,
        "failed": False, "com": _floats(com), "steps": len(actions),
        "progress": round(float(table.progress(np.asarray(pose[:2]))), 6), "fell": fell, "goal": goal,
        "tipped": tipped, "final_pose": _floats(pose), "poses": poses, "observed": observed, "actions": actions,
        "rewards": rewards, "plan_time": plan_t, "wall_time": wall_t, "simulations": sims,
        "reset_s": round(reset_s, 4), "trial_s": round(time.perf_counter() - t_start, 4),
    }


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
        self._agents: dict[tuple, Any] = {}

    def agent(self, spec: TrialSpec):
        from npdpw import pushing

        k = (spec.table, spec.planner, spec.budget)
        if k not in self._agents:
            table = self.tables[spec.table]
            dpw, rollout = pushing.search_settings(self.config.search)
            if self.config.budget_unit == "seconds":
                dpw = dpw.replace(time_budget=float(spec.budget), num_simulations=None)
            else:
                dpw = dpw.replace(num_simulations=int(spec.budget), time_budget=None)
            self._agents[k] = pushing.make_agent(spec.planner, table, self.models, dpw=dpw, **rollout)
        return self._agents[k]

    def run(self, spec: TrialSpec) -> dict[str, Any]:
        return run_trial(spec, self.agent(spec), self.world, self.tables[spec.table], self.config,
                         self.models.sim.com_range)


_CONTEXTS: dict[str, TrialContext] = {}


def execute(spec: dict[str, Any], config: dict[str, Any]) -> dict[str, Any]:
    """Run one trial from plain dicts (what workers receive), with a per-process `TrialContext`."""
    cfg = ExperimentConfig.from_dict(config)
    k = json.dumps(cfg.to_dict(), sort_keys=True)
    if k not in _CONTEXTS:
        from sim.cache import enable_compilation_cache

        enable_compilation_cache()
        _CONTEXTS.clear()
        _CONTEXTS[k] = TrialContext(cfg)
    return _CONTEXTS[k].run(TrialSpec(**spec))


# ----------------------------------------------------------------------------------------------
# The results folder.


def _first_difference(a: dict, b: dict) -> str | None:
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            return f"{k}: {b.get(k, '(absent)')!r} here, {a.get(k, '(absent)')!r} in the folder"
    return None


class ResultsFolder:
    """An output folder of one experiment: config.json, results.jsonl (append-only), summaries."""

    def __init__(self, path: str):
        self.path = path
        self.results = os.path.join(path, RESULTS)
        self.config_path = os.path.join(path, CONFIG)

    def check(self, config_doc: dict[str, Any]) -> list[dict[str, Any]]:
        """The records already in the folder, after checking it holds this experiment (or nothing).

        Reads only; raises `FolderError` for a folder that is a file, unreadable, or that holds
        another experiment (named by the first field that differs).
        """
        if os.path.exists(self.path) and not os.path.isdir(self.path):
            raise FolderError(f"{self.path} exists and is not a folder")
        if not os.path.exists(self.config_path):
            if os.path.exists(self.results):
                raise FolderError(f"{self.path} has {RESULTS} but no {CONFIG}: not a folder this tool wrote")
            return []
        theirs = read_config(self.path)
        theirs_exp = {"search": {}, **theirs.get("experiment", {})}  # folders from before `search`
        diff = _first_difference(theirs_exp, config_doc["experiment"])
        if diff is None and theirs.get("checkpoint_fingerprint") != config_doc["checkpoint_fingerprint"]:
            diff = "the checkpoint files differ from the ones its results were planned with"
        if diff is not None:
            raise FolderError(f"{self.path} holds another experiment ({diff}); use another --out")
        return read_records(self.path)

    def create(self, config_doc: dict[str, Any]) -> None:
        """Write config.json (once) and repair a partial last line left by a killed run."""
        os.makedirs(self.path, exist_ok=True)
        if not os.path.exists(self.config_path):
            tmp = self.config_path + ".tmp"
            with open(tmp, "w") as f:
                json.dump(config_doc, f, indent=2)
                f.write("\n")
            os.replace(tmp, self.config_path)
        if os.path.exists(self.results):
            with open(self.results, "rb+") as f:
                data = f.read()
                if data and not data.endswith(b"\n"):  # a write cut short by a kill: never a finished trial
                    f.truncate(data.rfind(b"\n") + 1)

    def append(self, record: dict[str, Any]) -> None:
        """Append one record as one line, flushed and synced (a kill loses at most this line)."""
        line = json.dumps(record, separators=(",", ":")) + "\n"
        with open(self.results, "a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())


def read_config(path: str) -> dict[str, Any]:
    """config.json of a results folder; `FolderError` if missing or unreadable."""
    p = os.path.join(path, CONFIG)
    try:
        with open(p) as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise FolderError(f"{path} is not a results folder (no {CONFIG})") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FolderError(f"{p} is unreadable ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("experiment"), dict):
        raise FolderError(f"{p} is not an experiment config (no 'experiment' object)")
    return doc


def read_records(path: str) -> list[dict[str, Any]]:
    """The records of results.jsonl (empty when absent). A partial last line (a killed write) is
    skipped; any other bad line raises `FolderError` naming it."""
    p = os.path.join(path, RESULTS)
    if not os.path.exists(p):
        return []
    try:
        with open(p, "rb") as f:
            data = f.read()
    except OSError as e:
        raise FolderError(f"{p} is unreadable ({e})") from None
    lines = data.split(b"\n")
    complete = lines[:-1]  # the last element is "" after a final newline, else a partial line
    records = []
    for i, line in enumerate(complete, 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
            record_key(r)
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError):
            raise FolderError(f"{p} line {i} is not a trial record") from None
        records.append(r)
    return records


def latest_by_trial(records: Iterable[dict[str, Any]]) -> dict[tuple, dict[str, Any]]:
    """The last record of each trial (a failed trial re-run with --retry-failed has two)."""
    out: dict[tuple, dict[str, Any]] = {}
    for r in records:
        out[record_key(r)] = r
    return out


def config_document(config: ExperimentConfig) -> dict[str, Any]:
    """What config.json holds: the experiment (compared on resume), checkpoint fingerprint, and
    for the record the simulator config of the models and the search settings."""
    from npdpw import pushing

    models_sim = pushing.load_models(config.checkpoint).sim
    dpw, rollout = pushing.search_settings(config.search)
    return {
        "version": VERSION,
        "experiment": config.to_dict(),
        "checkpoint_fingerprint": checkpoint_fingerprint(config.checkpoint),
        "sim": models_sim.to_dict(),
        "dpw": dpw.to_dict(),
        "rollout": rollout,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


# ----------------------------------------------------------------------------------------------
# Summary.


SUMMARY_FIELDS = ("table", "planner", "budget", "budget_unit", "trials", "crashed", "progress_mean", "progress_se",
                  "fall_rate", "goal_rate", "tipped_rate", "steps_mean", "sims_per_step", "plan_time_per_step",
                  "wall_time_per_step")


def summarize(records: Iterable[dict[str, Any]], config: ExperimentConfig | None = None) -> list[dict[str, Any]]:
    """One row per table x planner x budget (config order if given, else first-seen order).

    ``trials`` counts finished trials (crashed ones are in ``crashed`` and excluded from the rest).
    Progress is in percent of the start-to-goal distance; ``progress_se`` is the standard error of
    the mean (sample std / sqrt(n), None for n < 2); rates are fractions of finished trials;
    per-step figures are means over all pushes of the finished trials.
    """
    latest = latest_by_trial(records)
    groups: dict[tuple, list[dict]] = {}
    if config is not None:
        for t in config.table_names:
            for p in config.planners:
                for b in config.budgets:
                    groups[(t, p, float(b))] = []
    for r in latest.values():
        groups.setdefault((r["table"], r["planner"], float(r["budget"])), []).append(r)
    rows = []
    for (t, p, b), rs in groups.items():
        ok = [r for r in rs if not r.get("failed")]
        prog = np.asarray([100.0 * r["progress"] for r in ok], np.float64)
        n = len(ok)
        steps = sum(r["steps"] for r in ok)

        def per_step(field):
            vals = [v for r in ok for v in r[field]]
            return float(np.mean(vals)) if vals else None

        unit = rs[0].get("budget_unit") if rs else (config.budget_unit if config else None)
        rows.append({
            "table": t, "planner": p, "budget": b, "budget_unit": unit, "trials": n,
            "crashed": len(rs) - n,
            "progress_mean": float(prog.mean()) if n else None,
            "progress_se": float(prog.std(ddof=1) / math.sqrt(n)) if n >= 2 else None,
            "fall_rate": sum(r["fell"] for r in ok) / n if n else None,
            "goal_rate": sum(r["goal"] for r in ok) / n if n else None,
            "tipped_rate": sum(r["tipped"] for r in ok) / n if n else None,
            "steps_mean": steps / n if n else None,
            "sims_per_step": per_step("simulations"),
            "plan_time_per_step": per_step("plan_time"),
            "wall_time_per_step": per_step("wall_time"),
        })
    return rows


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


_UNIT = {"seconds": "s", "simulations": "sims"}


def summary_markdown(rows: list[dict[str, Any]]) -> str:
    """The summary as a markdown table (progress in % +- standard error, rates in %)."""
    unit = _UNIT
    out = ["| table | planner | budget | trials | progress % | fell % | goal % | tipped % | steps | sims / step "
           "| plan s / step | wall s / step | crashed |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        prog = _fmt(r["progress_mean"], ".1f") + ("" if r["progress_se"] is None else f" ± {r['progress_se']:.1f}")
        pct = [_fmt(None if r[k] is None else 100 * r[k], ".0f") for k in ("fall_rate", "goal_rate", "tipped_rate")]
        out.append(f"| {r['table']} | {r['planner']} | {r['budget']:g} {unit.get(r['budget_unit'], '')} | {r['trials']} "
                   f"| {prog} | {' | '.join(pct)} | {_fmt(r['steps_mean'], '.1f')} | {_fmt(r['sims_per_step'], '.0f')} "
                   f"| {_fmt(r['plan_time_per_step'], '.3f')} | {_fmt(r['wall_time_per_step'], '.2f')} | {r['crashed']} |")
    return "\n".join(out) + "\n"


PAIRED_FIELDS = ("table", "budget", "budget_unit", "planner_a", "planner_b", "pairs", "progress_diff",
                 "progress_lo", "progress_hi", "fall_diff", "fall_lo", "fall_hi", "goal_diff", "goal_lo", "goal_hi",
                 "verdict")
BOOTSTRAP_RESAMPLES = 2000


def paired_differences(records: Iterable[dict[str, Any]], config: ExperimentConfig | None = None,
                       resamples: int = BOOTSTRAP_RESAMPLES) -> list[dict[str, Any]]:
    """Planner A minus planner B, trial by trial, per table x budget (trial i is the same block).

    One row per table x budget and pair of planners both present there (A before B in config
    order if given, else first-seen order), over the trials both finished (``pairs``; crashed
    trials are left out): the mean per-trial difference of progress (``progress_diff``,
    percentage points of the start-to-goal distance), of fell and of goal (``fall_diff``,
    ``goal_diff``: differences of rates in percentage points), each with a 95% percentile
    bootstrap interval (``*_lo``, ``*_hi``; ``resamples`` resamples of the pairs, the same for
    the three, from ``numpy.random.default_rng(0)`` per row, so reproducible; None for fewer than
    2 pairs). ``verdict`` reads the progress interval: "<A> better" when it lies above 0,
    "<B> better" below 0, else "undecided".
    """
    latest = list(latest_by_trial(records).values())
    cells: dict[tuple, list[dict]] = {}
    for r in latest:
        cells.setdefault((r["table"], float(r["budget"]), r["planner"]), []).append(r)

    def ordered(seen, first):
        return list(dict.fromkeys([*first, *seen]))

    tables = ordered((r["table"] for r in latest), config.table_names if config else ())
    budgets = ordered((float(r["budget"]) for r in latest), config.budgets if config else ())
    planners = ordered((r["planner"] for r in latest), config.planners if config else ())
    rows = []
    for t in tables:
        for b in budgets:
            present = [p for p in planners if (t, b, p) in cells]
            for i, a in enumerate(present):
                for other in present[i + 1:]:
                    rows.append(_paired_row(t, b, a, other, cells[(t, b, a)], cells[(t, b, other)], resamples))
    return rows


def _paired_row(table, budget, a, b, records_a, records_b, resamples) -> dict[str, Any]:
    fin_a = {int(r["trial"]): r for r in records_a if not r.get("failed")}
    fin_b = {int(r["trial"]): r for r in records_b if not r.get("failed")}
    common = sorted(set(fin_a) & set(fin_b))
    d = 100.0 * np.asarray([[float(fin_a[i][k]) - float(fin_b[i][k]) for k in ("progress", "fell", "goal")]
                            for i in common], np.float64).reshape(-1, 3)  # [pairs, 3] percentage points
    n = len(common)
    mean = d.mean(axis=0).tolist() if n else [None] * 3
    lo = hi = [None] * 3
    if n >= 2:
        idx = np.random.default_rng(0).integers(0, n, size=(resamples, n))
        lo, hi = (v.tolist() for v in np.percentile(d[idx].mean(axis=1), [2.5, 97.5], axis=0))
    verdict = "undecided"
    if lo[0] is not None and lo[0] > 0:
        verdict = f"{a} better"
    elif hi[0] is not None and hi[0] < 0:
        verdict = f"{b} better"
    unit = (records_a + records_b)[0].get("budget_unit")
    row = {"table": table, "budget": budget, "budget_unit": unit, "planner_a": a, "planner_b": b, "pairs": n}
    for k, name in enumerate(("progress", "fall", "goal")):
        row.update({f"{name}_diff": mean[k], f"{name}_lo": lo[k], f"{name}_hi": hi[k]})
    return {**row, "verdict": verdict}


def _interval(row: dict[str, Any], name: str) -> str:
    """"+12.3 [+3.1, +20.5]*": the mean difference, its interval, * when the interval excludes 0."""
    m, lo, hi = row[f"{name}_diff"], row[f"{name}_lo"], row[f"{name}_hi"]
    if lo is None:
        return _fmt(m, "+.1f")
    return f"{m:+.1f} [{lo:+.1f}, {hi:+.1f}]" + ("*" if lo > 0 or hi < 0 else "")


def paired_markdown(rows: list[dict[str, Any]]) -> str:
    """The paired differences (`paired_differences`) as a markdown section."""
    out = ["## Paired differences (A minus B)", "",
           "Per trial, A minus B over the trials both finished, in percentage points: mean [95% bootstrap "
           "interval]; * marks an interval that excludes 0.", "",
           "| table | budget | A | B | pairs | progress pp | fell pp | goal pp |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['table']} | {r['budget']:g} {_UNIT.get(r['budget_unit'], '')} | {r['planner_a']} "
                   f"| {r['planner_b']} | {r['pairs']} | {_interval(r, 'progress')} | {_interval(r, 'fall')} "
                   f"| {_interval(r, 'goal')} |")
    return "\n".join(out) + "\n"


def _write_csv(path: str, fields: tuple[str, ...], rows: list[dict[str, Any]]) -> None:
    import csv

    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r[k] is None else r[k] for k in fields})


def write_summary(path: str, rows: list[dict[str, Any]], paired: list[dict[str, Any]] | None = None) -> None:
    """summary.md and summary.csv in results folder ``path``; with ``paired`` (`paired_differences`)
    also paired.csv and the paired section of summary.md (after the per-cell table)."""
    md = summary_markdown(rows)
    if paired:
        md += "\n" + paired_markdown(paired)
    with open(os.path.join(path, SUMMARY_MD), "w") as f:
        f.write(md)
    _write_csv(os.path.join(path, SUMMARY_CSV), SUMMARY_FIELDS, rows)
    if paired is not None:
        _write_csv(os.path.join(path, PAIRED_CSV), PAIRED_FIELDS, paired)


# ----------------------------------------------------------------------------------------------
# The sweep.


@dataclasses.dataclass
class SweepOutcome:
    rows: list[dict[str, Any]]  # the summary (`summarize`) of every record in the folder
    ran: int  # trials run by this call
    skipped: int  # trials already finished in the folder
    failed: int  # trials of this call recorded as failed after the retry
    records: list[dict[str, Any]]  # every record in the folder (latest per trial)
    paired: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # `paired_differences` of the records


def prepare_sweep(config: ExperimentConfig, out: str) -> tuple[ResultsFolder, dict[str, Any], list[dict]]:
    """Check everything before writing anything: the checkpoint loads, the folder is usable.

    Returns the folder, config.json's document and the records already there. Raises
    `npdpw.checkpoint.CheckpointError` or `FolderError` (both ValueErrors).
    """
    doc = config_document(config)
    folder = ResultsFolder(out)
    return folder, doc, folder.check(doc)


def run_sweep(config: ExperimentConfig, out: str, *, workers: int = 0, ray_address: str | None = None,
              progress: bool = True, retry_failed: bool = False, execute_fn: Callable | None = None,
              prepared: tuple | None = None, trial_timeout: float | None = None) -> SweepOutcome:
    """Run the trials of ``config`` not yet in folder ``out``; return the folder's summary.

    ``workers`` 0 runs in this process, N > 0 on N pinned worker processes; ``ray_address`` runs on
    Ray instead. A trial that fails is retried once, then recorded as failed with its error.
    ``retry_failed`` also re-runs trials the folder has as failed. ``execute_fn(spec, config)``
    replaces `execute` (tests; for workers it must be importable by name). ``trial_timeout``
    (seconds, workers only) kills a worker whose trial runs longer and fails that trial.
    """
    if trial_timeout is not None and (workers <= 0 or ray_address):
        raise ValueError("a trial timeout needs worker processes (--workers N with N >= 1, not --ray)")
    folder, doc, records = prepared or prepare_sweep(config, out)
    latest = latest_by_trial(records)
    todo = [s for s in config.specs() if s.key not in latest or (retry_failed and latest[s.key].get("failed"))]
    skipped = len(config.specs()) - len(todo)
    runner = None
    if todo:  # before anything is written: a Ray that cannot start is bad input
        fn = execute_fn or execute
        if ray_address:
            runner = runners.RayRunner(config.to_dict(), ray_address, fn)
        elif workers > 0:
            runner = runners.PoolRunner(config.to_dict(), workers, fn, trial_timeout)
        else:
            runner = runners.InProcessRunner(config.to_dict(), fn)
    failed = ran = 0
    bar = _progress_bar(len(config.specs()), skipped, progress) if runner is not None else None
    attempts: dict[tuple, int] = {}
    try:
        folder.create(doc)
        queue_: list[TrialSpec] = list(todo)
        while queue_ and runner is not None:
            retry: list[TrialSpec] = []
            for spec, ok, payload in runner.run(queue_):
                attempts[spec.key] = attempts.get(spec.key, 0) + 1
                if not ok and attempts[spec.key] < 2:
                    print(f"trial {spec.key} failed, retrying once: {payload.splitlines()[0][:200]}", file=sys.stderr)
                    retry.append(spec)
                    continue
                record = payload if ok else failed_record(spec, config, payload, attempts[spec.key])
                folder.append(record)
                latest[spec.key] = record
                ran += 1
                failed += not ok
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(_postfix(record), refresh=False)
            queue_ = retry
    finally:
        if runner is not None:
            runner.close()
        if bar is not None:
            bar.close()
    rows = summarize(latest.values(), config)
    paired = paired_differences(latest.values(), config)
    write_summary(out, rows, paired)
    return SweepOutcome(rows, ran, skipped, failed, list(latest.values()), paired)


def _postfix(r: dict[str, Any]) -> str:
    if r.get("failed"):
        return f"{r['table']} {r['planner']} {r['budget']:g}: FAILED"
    end = "goal" if r["goal"] else "fell" if r["fell"] else "tipped" if r["tipped"] else f"{r['steps']} pushes"
    return f"{r['table']} {r['planner']} {r['budget']:g}: {100 * r['progress']:.0f}% ({end})"


def _progress_bar(total: int, done: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=done, unit="trial", desc="trials", dynamic_ncols=True, file=sys.stderr,
                bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}] {postfix}")
