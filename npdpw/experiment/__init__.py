"""The closed-loop experiment (paper Section V): planners push blocks of unknown COM to the goal.

A *trial* (`run_trial`) is one episode: a COM drawn uniformly in the block's footprint (for an
object family, a whole object: `trial_object`), the block at the table's start pose, then up to ``max_steps`` pushes, each planned by an agent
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
                   table x budget with 95% intervals (`paired_differences`, `mean_interval`)

Re-running the same sweep on the folder skips the finished trials (a killed sweep resumes; a
partial last line from a kill is dropped); another experiment on it is refused (`FolderError`).
Trials are independent tasks: in this process (``workers=0``), on a pool of spawned worker
processes each pinned to its share of the cores (``workers=N``), or on a Ray cluster
(``ray_address``). A trial that raises, whose worker dies, or that runs past ``trial_timeout``
is retried once, then recorded as failed (``"failed": true`` with its error), never dropped
(`npdpw.experiment.runners`).

The package's modules are those parts, lowest first (each imports only those before it, so there
is no import circle): `runners` (in-process, worker pool, Ray), `config` (`ExperimentConfig`,
presets, `TrialSpec`, the paper-equivalent budgets, `planner_budget`), `trial` (keys, COM,
`World`, `run_trial`, `execute`), `folder` (`ResultsFolder`, config.json, results.jsonl),
`checks` (`prepare_sweep`: every check a sweep makes before it starts, giving a `SweepPlan`),
`summary` (`summarize`, `paired_differences`, the claim's verdicts), `sweep` (`run_sweep`,
`run_plan`) and `rejudge` (a folder's trials re-judged with the fall test on the COM,
`rejudge_folder`).
Everything public is importable from ``npdpw.experiment``.
"""

from npdpw.experiment.config import (BUDGET_UNITS, DEFAULT_CHECKPOINT, ENGINES, FALL_TESTS, PAPER_TABLE_I, PRESET_WORKERS,
                                     PRESETS, TABLE_NAMES, ExperimentConfig, TrialSpec, checkpoint_fingerprint,
                                     default_workers, paper_batch_size, paper_simulations, planner_budget, preset,
                                     record_key, resolve_engine)
from npdpw.experiment.checks import SweepPlan, check_lockstep, check_preset_checkpoint, prepare_sweep
from npdpw.experiment.folder import (CONFIG, RESULTS, VERSION, FolderError, ResultsFolder, config_document,
                                     latest_by_trial, read_config, read_records)
from npdpw.experiment.summary import (BOOTSTRAP_RESAMPLES, CLAIM_FIELDS, PAIRED_CSV, PAIRED_FIELDS, SUMMARY_CSV,
                                      SUMMARY_FIELDS, SUMMARY_MD, claim_markdown, claim_verdicts, claim_wide_markdown, holm,
                                      mean_interval,
                                      oriented_progress, paired_differences, paired_markdown, summarize,
                                      summary_markdown, write_summary)
from npdpw.experiment.rejudge import (CENSORED_VARIANTS, REPLAY_TOL, censored_variant, folder_verdicts, rejudge_folder,
                                      replay_pushes)
from npdpw.experiment.sweep import SweepOutcome, run_plan, run_sweep
from npdpw.experiment.trial import (TrialContext, World, execute, execute_lockstep, failed_record, run_trial, support_point, trial_com, trial_key,
                                    trial_object)
