"""What decides a sweep's results: `ExperimentConfig`, the presets, `TrialSpec`."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
from typing import Any, Iterable

VERSION = 1
ENGINES = ("mjx", "mujoco")  # the worlds; "auto" in a config picks one (`resolve_engine`)
BUDGET_UNITS = ("seconds", "simulations", "paper")
FALL_TESTS = ("com", "centre")  # what leaving the table means (`ExperimentConfig.fall_test`)
# Experiment fields added after folders were written, at the values that reproduce those folders.
LEGACY_EXPERIMENT = {"search": {}, "fall_test": "centre", "fall_penalty": None, "user_object": None}
TABLE_NAMES = ("open", "strip", "ring")
DEFAULT_CHECKPOINT = "checkpoints/default"


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    """Everything that decides a sweep's results (what config.json records and resume compares).

    Attributes:
      tables: what `sim.tables.get_table` loads: open, strip, ring, or a JSON file's path. Trials
        and records use each table's name (`table_names`); two entries with one name (the same
        table twice, or two tables sharing a name) are refused.
      planners: agent names (`npdpw.pushing.make_agent`: npt, pft<N>, oracle, centred, greedy,
        random). The push action they plan follows the checkpoint's models: world angles, or
        (angle, contact offset) for a run trained on offsets (config.json's ``action_dim``).
      budgets: planning budget per push, in ``budget_unit`` (seconds of the planner's clock, or
        search simulations).
      trials: trials per table x planner x budget (trial i of a table is the same block for all).
      seed: seed of the COMs, world noise and agent keys.
      max_steps: pushes per trial at most (the paper's 30).
      budget_unit: "seconds" (wall-clock on this machine), "simulations" (machine-independent), or
        "paper": a budget of t seconds gives each planner the simulations the paper's planner ran
        in t seconds (`paper_simulations`, Table I), with the batch of `paper_batch_size`.
      engine: the world: "mjx", "mujoco" (MuJoCo C; the same physics, tested, 10x faster on a
        CPU), or "auto" (the default): MJX on an accelerator, MuJoCo C on a CPU, resolved when the
        config is made, so config.json records the world that ran.
      checkpoint: training run folder with the PNP and supervised models.
      search: search settings that replace the planners' defaults (`npdpw.pushing.search_settings`:
        a named set ``"preset"``, `DPWConfig` fields and rollout keywords), e.g.
        ``{"preset": "alg1", "k_action": 2.0}``; {} for the defaults (search "lookahead").
      fall_test: when the world says the block fell off. "com" (the default): its centre of mass
        left the table polygon at the end of a push, so it tips over the edge (the simulated
        table is an infinite plane, so the physics itself never drops it). "centre": its
        geometric centre did, whatever the COM (every sweep before issue 18; a block whose COM is
        over the edge then slides on, one whose centre overhangs falls). The planners' own fall
        test is the centre's either way: NPT-DPW cannot see the COM.
      fall_penalty: what a fall costs, replacing every table's `Table.fall_penalty` (Eq. 1's 100
        unless a table file says otherwise), in the world's rewards and the planners' alike; the
        tables keep their names, so sweeps at several penalties push the same blocks (issue 27).
        None: each table's own. config.json records it only when set.
      user_object: a user's flat object (issue 36): what an object file holds (`sim.shapes.load_shape`:
        vertices, height, and optionally the hidden com, friction and mass), pushed in every trial
        in place of the family's draw; hidden values the file leaves out are drawn from the shape
        family per trial (`sim.shapes.object_row`). Needs shape models (``checkpoint``; checked with
        the checkpoint by `npdpw.experiment.prepare_sweep`). config.json records it only when set.
    """

    tables: tuple[str, ...]
    planners: tuple[str, ...]
    budgets: tuple[float, ...]
    trials: int
    seed: int = 0
    max_steps: int = 30
    budget_unit: str = "seconds"
    engine: str = "auto"
    checkpoint: str = DEFAULT_CHECKPOINT
    search: dict = dataclasses.field(default_factory=dict)
    fall_test: str = "com"
    fall_penalty: float | None = None
    user_object: dict | None = None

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

        if self.fall_penalty is not None:
            v = self.fall_penalty
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"fall_penalty must be a number >= 0, got {v!r}")
            object.__setattr__(self, "fall_penalty", float(v))
        loaded: dict[str, tuple[str, Any]] = {}  # table name -> (entry, Table)
        for t in self.tables:
            table = get_table(t)  # raises TableError (a ValueError) naming the table
            if self.fall_penalty is not None:
                table = dataclasses.replace(table, fall_penalty=self.fall_penalty)
            if table.name in loaded:
                first, other = loaded[table.name]
                what = "the same table" if other == table else f"two different tables both named {table.name!r}"
                raise ValueError(f"tables {first!r} and {t!r} are {what}; a sweep names its trials by table name")
            loaded[table.name] = (t, table)
        object.__setattr__(self, "_tables", {name: table for name, (_, table) in loaded.items()})
        if self.user_object is not None:
            from sim import shapes as sim_shapes

            sim_shapes.parse_shape(self.user_object, source="object")  # ConfigError (a ValueError) naming the field
            for name, table in self._tables.items():  # it must fit on every table
                sim_shapes.parse_shape(self.user_object, source=f"object on table {name!r}",
                                       max_size=sim_shapes.table_size(table))
        from npdpw.pushing import PLANNERS, is_planner

        for p in self.planners:
            if not is_planner(p):
                raise ValueError(f"unknown planner {p!r}; choose from {', '.join(PLANNERS)} "
                                 "(or pft<N>, pft<N>rs for N particles; npt, oracle or pft<N> + cem for open-loop CEM)")
        if self.budget_unit not in BUDGET_UNITS:
            raise ValueError(f"budget_unit must be one of {BUDGET_UNITS}, got {self.budget_unit!r}")
        if self.budget_unit == "paper":
            for p in self.planners:
                paper_simulations(p, 1.0)  # ValueError for a planner the paper's Table I cannot price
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
        if not -2 ** 63 <= self.seed < 2 ** 63:  # jax.random.key's range
            raise ValueError(f"seed must fit in 64 bits (-2^63 <= seed < 2^63), got {self.seed}")
        if self.engine not in ("auto",) + ENGINES:
            raise ValueError(f"engine must be one of {('auto',) + ENGINES}, got {self.engine!r}")
        object.__setattr__(self, "engine", resolve_engine(self.engine))
        if self.fall_test not in FALL_TESTS:
            raise ValueError(f"fall_test must be one of {FALL_TESTS}, got {self.fall_test!r}")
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
        if d["fall_penalty"] is None:  # each table's own: config.json as before the field existed
            del d["fall_penalty"]
        if d["user_object"] is None:  # the family's draws: likewise
            del d["user_object"]
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ExperimentConfig":
        """From `to_dict` or a config.json's experiment (written before ``fall_test``: "centre")."""
        return cls(**{**LEGACY_EXPERIMENT, **d})

    def specs(self) -> list["TrialSpec"]:
        """Every trial, grouped by planner and table (agents and compiled code are reused)."""
        return [TrialSpec(t, p, b, i) for p in self.planners for t in self.table_names for b in self.budgets
                for i in range(self.trials)]


# Presets. The paper's experiment and its smaller versions (quick, paper, family) plan with the
# paper's Algorithm 1 (`npdpw.pushing.SEARCH_PRESETS` "alg1"), so the reproduction stays one;
# lookahead runs the default planners at 1,000 simulations per push in the MuJoCo C world on strip,
# ring and the bend, 16 blocks per table (about 3 minutes on 2 cores), with the search
# "lookahead_fast2" (issue 37, docs/speed.md: NPT-DPW's simulations about 2.3x cheaper than under
# "lookahead", PFT-DPW's rollouts 4 candidates a step, not 8; judged on seed 0 at 1,000
# simulations for npt, pft30 and the oracle, and for NPT-DPW at 0.1 s). Its folders from before
# issue 37 resume with ``--search preset=lookahead``, those of "lookahead_fast" (issue 37's first
# step; the particle planners plan there exactly as with "lookahead") with
# ``--search preset=lookahead_fast``.
# quick: the README's main job, about 3 minutes on the 2-core CPU with a warm compilation cache
# (measured; docs/experiment.md): paper-equivalent budgets in the C world, so the paired intervals
# mean something. paper: the paper's tables, planners (and the oracle and greedy as ceiling and
# floor), budgets and trial count, in paper-equivalent budgets; `--budget-unit seconds` for
# real time on this machine. family: the object family (`sim.config.box_family`, checkpoints
# trained by `train.py --preset box_family`): every trial a new box with hidden COM, friction and
# mass; NPT-DPW against PFT-DPW(10 / 30 / 100) at paper budgets 1 and 5 s. offset (issue 20): the
# action (angle, contact offset) with the models of checkpoints/offset (`train.py --preset
# offset`), the lookahead search at 1,000 simulations per push in the MuJoCo C world on the four
# tables, 16 blocks each; beside the oracle and greedy, ``centred`` (the same search on the
# supervised model at COM (0, 0)) shows what a belief over the COM is worth when the planner can
# choose where to push. The other presets keep the paper's action: their checkpoints are angle-only.
# pose (issue 27): the task a user sets, a goal pose: the lookahead planners at 1,000 simulations
# on the four tables with goal yaw 45 degrees from the start's (the farthest a square block's
# 90-degree symmetry allows) within 15 degrees and 0.1 m (`sim.tables.with_goal_pose`); centred
# beside the oracle says what the COM is worth for turning. Angle-only models by default;
# `--run checkpoints/offset` for the contact-offset action.
# shapes (issues 28, 36): objects of any flat shape, the shape family's models (train.py --preset
# shapes4k, checkpoints/shapes4k): the lookahead planners at 1,000 simulations on the four tables, a new object per trial
# (convex polygons and L brackets, 8-15 cm across, the COM 8 mm or more inside the outline);
# position goals, or pose goals with --maps open_pose strip_pose ring_pose
# sim/tables_json/bend_pose.json. NPT-DPW's rollouts read the mean of q(z | h) there (npt_latent
# rollout_mean, issue 36: over the drawn z, +2.9 [-0.8, +6.8] progress and +14.6 [+2.6, +28.6] goal
# points on seed 1, where it was chosen; +1.5 [-2.7, +6.5] and +4.2 [-7.8, +16.9], 6.2 fall points
# fewer, on seed 0; docs/shapes.md). shapes_stress: the first shape family (5-15 cm, a COM anywhere in
# the material) with its models (checkpoints/shapes_stress) and the drawn z: where the committed
# folders of issue 28 resume.
# Worker processes a preset runs on by default (capped at the usable cores; 0: in this process).
PRESET_WORKERS = {"quick": 2, "paper": 2, "family": 2, "lookahead": 2, "offset": 2, "pose": 2, "shapes": 2,
                  "shapes_centre": 2, "shapes_stress": 2, "precise": 2, "shapes_capsule": 2, "precise_capsule": 2}
FAMILY_CHECKPOINT = "checkpoints/box_family"
# checkpoints/shapes4k (issue 36): the same family and models on twice the objects; the folders of
# checkpoints/shapes (docs/shapes36_* before it) resume with ``--run checkpoints/shapes``.
SHAPES_CENTRE_CHECKPOINT = "checkpoints/shapes4k"
# checkpoints/shapes_paddle (issue 45): the shape family pushed with a flat paddle 8 cm wide
# (`sim.config.shape_family_paddle`), the action (angle, offset, length 1-25 cm); the shapes and
# precise presets' models since. checkpoints/shapes_precise, the capsule with the same action
# (1-15 cm), is the shapes_capsule and precise_capsule presets', where the folders made with it
# resume; the centre push is the shapes_centre preset (checkpoints/shapes4k).
SHAPES_CHECKPOINT = "checkpoints/shapes_paddle"
SHAPES_CAPSULE_CHECKPOINT = "checkpoints/shapes_precise"
PRECISE_TABLES = ("open_precise", "strip_precise", "ring_precise")
# The shapes and precise presets' search (issue 45): the shapes preset's, with half the sampled
# pushes aimed at the goal (aimed_fraction 0.5; tuned on seed 1: with all of them uniform the
# oracle reached 14 of 32 precise goals on open and strip, aimed 30 of 32, docs/precise.md).
PRECISE_SEARCH = {"preset": "lookahead", "npt_latent": "rollout_mean", "aimed_fraction": 0.5}
SHAPES_STRESS_CHECKPOINT = "checkpoints/shapes_stress"
OFFSET_CHECKPOINT = "checkpoints/offset"
BEND_TABLE = "sim/tables_json/bend.json"
BEND_POSE_TABLE = "sim/tables_json/bend_pose.json"
ALG1 = {"preset": "alg1"}
PRESETS: dict[str, dict[str, Any]] = {
    "quick": dict(tables=("strip", "ring"), planners=("npt", "pft30", "pft100", "oracle", "greedy"),
                  budgets=(1.0, 5.0), budget_unit="paper", trials=10, max_steps=30, search=ALG1),
    "paper": dict(tables=TABLE_NAMES, planners=("npt", "pft10", "pft30", "pft100", "oracle", "greedy"),
                  budgets=(0.5, 1.0, 2.0, 3.0, 5.0, 10.0), budget_unit="paper", trials=15, max_steps=30, search=ALG1),
    "family": dict(tables=("strip", "ring"), planners=("npt", "pft10", "pft30", "pft100", "oracle", "greedy"),
                   budgets=(1.0, 5.0), budget_unit="paper", trials=30, max_steps=30, checkpoint=FAMILY_CHECKPOINT,
                   search=ALG1),
    "lookahead": dict(tables=("strip", "ring", BEND_TABLE), planners=("npt", "pft30", "oracle", "greedy"),
                      budgets=(1000,), budget_unit="simulations", trials=16, max_steps=30, engine="mujoco",
                      search={"preset": "lookahead_fast2"}),
    "offset": dict(tables=("open", "strip", "ring", BEND_TABLE),
                   planners=("oracle", "npt", "pft30", "pft100", "centred", "greedy"),
                   budgets=(1000,), budget_unit="simulations", trials=16, max_steps=30, engine="mujoco",
                   checkpoint=OFFSET_CHECKPOINT, search={"preset": "lookahead"}),
    "pose": dict(tables=("open_pose", "strip_pose", "ring_pose", BEND_POSE_TABLE),
                 planners=("oracle", "npt", "pft30", "centred", "greedy"),
                 budgets=(1000,), budget_unit="simulations", trials=16, max_steps=30, engine="mujoco",
                 search={"preset": "lookahead"}),
    "shapes": dict(tables=("open", "strip", "ring", BEND_TABLE), planners=("oracle", "npt", "pft30", "centred", "greedy"),
                   budgets=(1000,), budget_unit="simulations", trials=16, max_steps=30, engine="mujoco",
                   checkpoint=SHAPES_CHECKPOINT, search=PRECISE_SEARCH),
    "shapes_centre": dict(tables=("open", "strip", "ring", BEND_TABLE),
                          planners=("oracle", "npt", "pft30", "centred", "greedy"),
                          budgets=(1000,), budget_unit="simulations", trials=16, max_steps=30, engine="mujoco",
                          checkpoint=SHAPES_CENTRE_CHECKPOINT, search={"preset": "lookahead", "npt_latent": "rollout_mean"}),
    "precise": dict(tables=PRECISE_TABLES, planners=("oracle", "npt", "pft30", "centred", "greedy"),
                    budgets=(1000,), budget_unit="simulations", trials=16, max_steps=30, engine="mujoco",
                    checkpoint=SHAPES_CHECKPOINT, search=PRECISE_SEARCH),
    "shapes_stress": dict(tables=("open", "strip", "ring", BEND_TABLE),
                          planners=("oracle", "npt", "pft30", "centred", "greedy"), budgets=(1000,),
                          budget_unit="simulations", trials=16, max_steps=30, engine="mujoco",
                          checkpoint=SHAPES_STRESS_CHECKPOINT, search={"preset": "lookahead"}),
}

# The capsule with a chosen length (checkpoints/shapes_precise): the shapes and precise presets
# with their models before the paddle, where the folders made with them resume.
PRESETS["shapes_capsule"] = {**PRESETS["shapes"], "checkpoint": SHAPES_CAPSULE_CHECKPOINT}
PRESETS["precise_capsule"] = {**PRESETS["precise"], "checkpoint": SHAPES_CAPSULE_CHECKPOINT}

# How a preset's own checkpoint is made, for the error when it is not there yet.
PRESET_TRAINING = {"family": f"python train.py --preset box_family --out {FAMILY_CHECKPOINT}",
                   "offset": f"python train.py --preset offset --out {OFFSET_CHECKPOINT}",
                   "shapes": f"python train.py --preset shapes_paddle --out {SHAPES_CHECKPOINT}",
                   "precise": f"python train.py --preset shapes_paddle --out {SHAPES_CHECKPOINT}",
                   "shapes_capsule": f"python train.py --preset shapes_precise --out {SHAPES_CAPSULE_CHECKPOINT}",
                   "precise_capsule": f"python train.py --preset shapes_precise --out {SHAPES_CAPSULE_CHECKPOINT}",
                   "shapes_centre": f"python train.py --preset shapes4k --out {SHAPES_CENTRE_CHECKPOINT}",
                   "shapes_stress": f"python train.py --preset shapes_stress --out {SHAPES_STRESS_CHECKPOINT}"}


def parse_setting(s: str) -> tuple[str, Any]:
    """A ``KEY=VALUE`` search setting from the command line: the value read as JSON (numbers,
    true/false, null), else kept as text. argparse's ``type`` for ``--search``."""
    import argparse
    import json

    key, sep, value = s.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {s!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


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
    search = overrides.pop("search", None)
    d.update({k: v for k, v in overrides.items() if v is not None})
    if search is not None:  # settings given on top of the preset's own (its named search set stays)
        d["search"] = {**d.get("search", {}), **search}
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
    from npdpw.models import checkpoint

    h = hashlib.sha256()
    for kind in ("pnp", "supervised"):
        with open(checkpoint.resolve(run, kind), "rb") as f:
            h.update(f.read())
    return h.hexdigest()[:16]


def resolve_engine(engine: str) -> str:
    """The world for ``engine``: "auto" is "mjx" when JAX's default backend is an accelerator, else
    "mujoco" (on a CPU a MuJoCo C push costs about 0.03 s against MJX's 0.4 s at batch 1)."""
    if engine != "auto":
        return engine
    import jax

    return "mujoco" if jax.default_backend() == "cpu" else "mjx"


# The paper's Table I: simulations per plan of each planner at 1, 5 and 10 s of planning.
PAPER_SECONDS = (1.0, 5.0, 10.0)
PAPER_TABLE_I = {
    "npt": (325.3, 2291.0, 4807.0),
    "pft10": (157.6, 806.6, 1910.0),
    "pft30": (62.8, 646.0, 1410.0),
    "pft100": (30.2, 322.2, 977.1),
}
# Planners the paper did not run: the oracle gets NPT-DPW's count (the most any planner got, so the
# oracle stays the ceiling at equal compute), and so does ``centred`` (the oracle's one-particle
# search); greedy and random do not search.
PAPER_SAME_AS = {"oracle": "npt", "nptroot": "npt", "centred": "npt"}
PAPER_NO_SEARCH = ("greedy", "random")


def paper_simulations(planner: str, seconds: float) -> int:
    """Simulations per plan the paper's ``planner`` ran in ``seconds`` (paper Table I).

    Piecewise linear in the budget through (0 s, 0) and Table I's points at 1, 5 and 10 s, the
    5-10 s segment extended beyond 10 s; rounded, at least 1 (0 for greedy and random, which do not
    search). 0.5 / 2 / 3 s give NPT-DPW 163 / 817 / 1,308, PFT-DPW(100) 15 / 103 / 176.
    ``pft<N>rs`` is priced as ``pft<N>``; the oracle and centred as NPT-DPW. ValueError for other planners.
    """
    if planner in PAPER_NO_SEARCH:
        return 0
    base = planner[:-2] if planner.startswith("pft") and planner.endswith("rs") else planner
    base = PAPER_SAME_AS.get(base, base)
    if base not in PAPER_TABLE_I:
        raise ValueError(f"the paper budget unit has no simulation count for planner {planner!r}: "
                         f"its Table I has {', '.join(PAPER_TABLE_I)} (and oracle, centred, greedy, random)")
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"a paper budget must be seconds > 0, got {seconds!r}")
    xs, ys = (0.0, *PAPER_SECONDS), (0.0, *PAPER_TABLE_I[base])
    i = next((k for k in range(1, len(xs)) if seconds <= xs[k]), len(xs) - 1)  # its segment; past 10 s the last
    x0, x1, y0, y1 = xs[i - 1], xs[i], ys[i - 1], ys[i]
    return max(1, int(round(y0 + (y1 - y0) * (seconds - x0) / (x1 - x0))))


def paper_batch_size(num_simulations: int, largest: int = 64) -> int:
    """The search batch for a paper budget of ``num_simulations``: the largest power of 4 (1, 4,
    16, 64, capped at ``largest``) that leaves at least 16 rounds of simulations.

    The paper's planners ran one simulation at a time; a round of B simulations descends before
    any of them is evaluated, so 30 simulations in one round of 64 would be a flat Monte Carlo,
    not a tree search. At least 16 rounds keeps the tree close to the sequential one (tested
    exactly equal at batch 1); a few powers of 4 keep the compiled shapes few.
    """
    b = 1
    while b * 4 <= min(largest, num_simulations / 16):
        b *= 4
    return b


def planner_budget(dpw, planner: str, budget: float, config: ExperimentConfig):
    """``dpw`` (a `DPWConfig`) with the budget of one planner's push under ``config.budget_unit``:
    a time budget in seconds, a simulation count, or the paper's count (`paper_simulations`) at a
    batch of `paper_batch_size` unless the sweep's search settings fix ``batch_size``."""
    if config.budget_unit == "seconds":
        return dpw.replace(time_budget=float(budget), num_simulations=None)
    if config.budget_unit == "simulations":
        return dpw.replace(num_simulations=int(budget), time_budget=None)
    n = paper_simulations(planner, float(budget))
    if n == 0:  # greedy / random: no search, the budget is not used
        return dpw.replace(num_simulations=1, time_budget=None)
    batch = config.search.get("batch_size") or paper_batch_size(n)
    return dpw.replace(num_simulations=n, time_budget=None, batch_size=int(batch))
