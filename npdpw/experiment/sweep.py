"""The sweep: every trial of an `ExperimentConfig` not yet in its folder, on a runner, retried once."""

from __future__ import annotations

import dataclasses
import functools
import sys
from typing import Any, Callable

from npdpw.experiment import runners
from npdpw.experiment.checks import SweepPlan, prepare_sweep
from npdpw.experiment.config import ExperimentConfig, TrialSpec
from npdpw.experiment.folder import latest_by_trial
from npdpw.experiment.summary import claim_verdicts, paired_differences, summarize, write_summary
from npdpw.experiment.trial import execute, execute_lockstep, failed_record


@dataclasses.dataclass
class SweepOutcome:
    rows: list[dict[str, Any]]  # the summary (`summarize`) of every record in the folder
    ran: int  # trials run by this call
    skipped: int  # trials already finished in the folder
    failed: int  # trials of this call recorded as failed after the retry
    records: list[dict[str, Any]]  # every record in the folder (latest per trial)
    paired: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # `paired_differences` of the records
    claim: list[dict[str, Any]] = dataclasses.field(default_factory=list)  # `claim_verdicts` of the records


def run_sweep(config: ExperimentConfig, out: str, *, workers: int = 0, ray_address: str | None = None,
              trial_timeout: float | None = None, lockstep: int = 0, progress: bool = True,
              retry_failed: bool = False, execute_fn: Callable | None = None) -> SweepOutcome:
    """Run the trials of ``config`` not yet in folder ``out``; return the folder's summary.

    ``workers`` 0 runs in this process, N > 0 on N pinned worker processes; ``ray_address`` runs on
    Ray instead. ``trial_timeout`` (seconds, workers only) kills a worker whose trial runs longer
    and fails that trial. ``lockstep`` N > 0 (simulation or paper budgets): each process runs N
    trials at a time in lockstep (`npdpw.experiment.execute_lockstep`); the records are the
    one-at-a-time ones bit for bit but for their clocks. Everything is checked before anything
    is written (`prepare_sweep`); then `run_plan`.
    """
    plan = prepare_sweep(config, out, workers=workers, ray_address=ray_address, trial_timeout=trial_timeout,
                         lockstep=lockstep)
    return run_plan(plan, progress=progress, retry_failed=retry_failed, execute_fn=execute_fn)


def run_plan(plan: SweepPlan, *, progress: bool = True, retry_failed: bool = False,
             execute_fn: Callable | None = None) -> SweepOutcome:
    """Run a checked sweep (`prepare_sweep`): its trials not yet in its folder.

    A trial that fails is retried once, then recorded as failed with its error. ``retry_failed``
    also re-runs trials the folder has as failed. ``execute_fn(spec, config)`` replaces `execute`
    (tests; for workers it must be importable by name; with lockstep, a function of a list of
    specs like `execute_lockstep`). At time budgets (``budget_unit`` "seconds") the trials run
    block by block, each block's planners back to back on one worker (`runners.block_order`,
    ``keep_blocks``), so that load falls on all planners alike; other budgets do not depend on
    load and go by compilation.
    """
    config, folder, lockstep = plan.config, plan.folder, plan.lockstep
    latest = latest_by_trial(plan.records)
    todo = [s for s in config.specs() if s.key not in latest or (retry_failed and latest[s.key].get("failed"))]
    fair = config.budget_unit == "seconds"  # time budgets: each block's planners back to back (`block_order`)
    if fair:
        todo = runners.block_order(todo, config.planners)
    skipped = len(config.specs()) - len(todo)
    runner = None
    if todo:  # before anything is written: a Ray that cannot start is bad input
        fn = execute_fn or (functools.partial(execute_lockstep, width=lockstep) if lockstep else execute)
        if plan.ray_address:
            runner = runners.RayRunner(config.to_dict(), plan.ray_address, fn, lockstep=lockstep)
        elif plan.workers > 0:
            runner = runners.PoolRunner(config.to_dict(), plan.workers, fn, plan.trial_timeout, keep_blocks=fair,
                                        lockstep=lockstep)
        elif lockstep:
            runner = runners.LockstepRunner(config.to_dict(), fn)
        else:
            runner = runners.InProcessRunner(config.to_dict(), fn)
    failed = ran = 0
    bar = _progress_bar(len(config.specs()), skipped, progress) if runner is not None else None
    attempts: dict[tuple, int] = {}
    try:
        folder.create(plan.document)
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
    claim = claim_verdicts(latest.values(), config, paired=paired)
    write_summary(plan.out, rows, paired, claim)
    return SweepOutcome(rows, ran, skipped, failed, list(latest.values()), paired, claim)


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

