"""Every check a sweep makes before it starts, in one place: `prepare_sweep` reads, never writes.

A sweep's config passes each room once: `ExperimentConfig` checks its own fields when it is made
(tables, planners, budgets and their unit, search settings); `prepare_sweep` then checks how it is
to run (a preset's own checkpoint trained, workers or Ray, the trial timeout, lockstep width,
every planner buildable on every table with the checkpoint and settings, a user's object within
what the models were trained on) and
whether the output folder may take it (`ResultsFolder.check`: empty, or the same experiment, which
resumes), and returns a `SweepPlan` that `npdpw.experiment.run_sweep` runs. Every refusal is a
ValueError of one line (`FolderError`, `npdpw.models.checkpoint.CheckpointError`, or plain).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from npdpw.experiment.config import PRESET_TRAINING, PRESETS, ExperimentConfig
from npdpw.experiment.folder import ResultsFolder, config_document


@dataclasses.dataclass(frozen=True)
class SweepPlan:
    """A checked sweep: what to run, where, and how; nothing is written until it runs."""

    config: ExperimentConfig
    out: str  # the results folder
    folder: ResultsFolder
    document: dict[str, Any]  # config.json's document (`config_document`)
    records: list[dict[str, Any]]  # the records already in the folder (a resume)
    workers: int = 0  # worker processes; 0: this process
    ray_address: str | None = None
    trial_timeout: float | None = None  # seconds; workers only
    lockstep: int = 0  # trials at a time per process; 0: one at a time


def check_preset_checkpoint(name: str, config: ExperimentConfig) -> None:
    """ValueError (one line) when preset ``name`` runs on its own checkpoint and that folder does not
    exist yet, saying how to train it."""
    if name in PRESET_TRAINING and config.checkpoint == PRESETS[name].get("checkpoint") and not os.path.isdir(
            config.checkpoint):
        raise ValueError(f"the {name} preset plans with the models of {config.checkpoint}, which does not exist yet: "
                         f"train them with `{PRESET_TRAINING[name]}`, or pass --run RUN")


def check_lockstep(config: ExperimentConfig, lockstep: int) -> None:
    """ValueError unless ``config`` can run ``lockstep`` trials at a time: N >= 0, and for N > 0 a
    simulation or paper budget (a time budget would buy a search less the others' share)."""
    if lockstep < 0:
        raise ValueError(f"lockstep must be >= 0 trials, got {lockstep}")
    if lockstep and config.budget_unit == "seconds":
        raise ValueError("lockstep needs simulation budgets (--budget-unit simulations or paper), not seconds")


def check_user_object(config: ExperimentConfig, document: dict[str, Any]) -> None:
    """ValueError (one line) unless the models of ``config.checkpoint`` (config.json's ``sim``, as
    `config_document` read it) can plan ``config.user_object``: shape models, and an object no
    wider than the family they were trained on."""
    from sim import shapes as sim_shapes
    from sim.config import SimConfig

    family = SimConfig.from_dict(document["sim"]).shapes
    if family is None:
        raise ValueError(f"an object file needs shape models, and {config.checkpoint} holds models of "
                         "boxes: pass --run checkpoints/shapes4k (or checkpoints/shapes_offset)")
    obj = sim_shapes.parse_shape(config.user_object, source="object")
    if obj.shape.diameter > family.size[1] + 1e-9:
        raise ValueError(f"the object spans {obj.shape.diameter:.3f} m, larger than the objects the models of "
                         f"{config.checkpoint} were trained on (at most {family.size[1]:.3f} m across)")


def check_agents(config: ExperimentConfig, models) -> None:
    """Build every planner on every table with the sweep's search settings, as the trials will
    (`TrialContext.agent`; no compilation), so that what `npdpw.pushing.make_agent` refuses (a
    setting this planner, table or checkpoint cannot plan with, e.g. ``leaf_value=learned`` on a
    pose goal) is refused here in its one line, not as failed trials."""
    from npdpw import pushing
    from npdpw.experiment.config import planner_budget

    dpw, rollout = pushing.search_settings(config.search)
    for name, table in config.tables_by_name.items():
        for planner in config.planners:
            pushing.make_agent(planner, table, models, dpw=planner_budget(dpw, planner, config.budgets[0], config),
                               **rollout)


def prepare_sweep(config: ExperimentConfig, out: str, *, workers: int = 0, ray_address: str | None = None,
                  trial_timeout: float | None = None, lockstep: int = 0, preset: str | None = None) -> SweepPlan:
    """Check everything before writing anything; the `SweepPlan` `run_sweep` runs.

    ``preset``: the preset ``config`` came from, whose own checkpoint must then be trained
    (`check_preset_checkpoint`). Loads the checkpoint (config.json's document records what it is)
    and reads the folder: a folder of another experiment is refused naming the first field that
    differs.
    """
    if workers < 0:
        raise ValueError(f"workers must be >= 0 processes, got {workers}")
    if workers and ray_address:
        raise ValueError("--workers and --ray exclude each other")
    if trial_timeout is not None and (workers <= 0 or ray_address):
        raise ValueError("a trial timeout needs worker processes (--workers N with N >= 1, not --ray)")
    check_lockstep(config, lockstep)
    if preset is not None:
        check_preset_checkpoint(preset, config)
    from npdpw import pushing

    models = pushing.load_models(config.checkpoint)
    check_agents(config, models)
    document = config_document(config, models)
    if config.user_object is not None:
        check_user_object(config, document)
    folder = ResultsFolder(out)
    return SweepPlan(config, out, folder, document, folder.check(document), workers, ray_address, trial_timeout,
                     lockstep)
