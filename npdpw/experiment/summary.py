"""Summaries of a sweep's records: per-cell means, paired differences with bootstrap intervals."""

from __future__ import annotations

import math
import warnings
import os
from typing import Any, Iterable

import numpy as np

from npdpw.experiment.config import ExperimentConfig
from npdpw.experiment.folder import latest_by_trial

SUMMARY_MD, SUMMARY_CSV, PAIRED_CSV = "summary.md", "summary.csv", "paired.csv"


SUMMARY_FIELDS = ("table", "planner", "budget", "budget_unit", "trials", "crashed", "progress_mean", "progress_se",
                  "progress_lo", "progress_hi",
                  "fall_rate", "goal_rate", "tipped_rate", "steps_mean", "sims_per_step", "plan_time_per_step",
                  "wall_time_per_step", "us_per_sim", "sims_p10", "sims_p90", "sims_first_median", "sims_first_cv",
                  *(f"tree_{k}" for k in ("depth", "visited", "revisited",
                                                                               "root_actions", "outcomes", "prepared")),
                  "median_error_mm", "median_yaw_error_deg", "median_goal_push")
# What the search built, per plan (records' ``tree``, `npdpw.search.TreeStats`): the mean deepest
# node, belief nodes below the root that a simulation went on from (visited) and that two or more
# did (revisited), root actions, outcome children per root action, and encoder calls (prepared).
_TREE = {"depth": lambda t: t["depth"], "visited": lambda t: sum(t["visited"][1:]),
         "revisited": lambda t: sum(t["revisited"][1:]), "root_actions": lambda t: t["root_actions"],
         "outcomes": lambda t: t["outcomes_root"], "prepared": lambda t: t["prepared"]}


def table_resolver(tables: dict[str, Any] | None = None):
    """name -> `sim.tables.Table` or None: ``tables`` ({name: table}, e.g. a config's
    ``tables_by_name``) first, else `sim.tables.get_table` (a built-in name or a JSON path), None
    where neither knows it; each name is looked up once."""
    cache: dict[str, Any] = dict(tables or {})

    def resolve(name: str):
        if name not in cache:
            from sim.tables import get_table

            try:
                cache[name] = get_table(name)
            except (ValueError, OSError, KeyError, TypeError):  # TableError is a ValueError
                cache[name] = None
        return cache[name]

    return resolve


def trial_errors(record: dict[str, Any], table=None) -> tuple[float | None, float | None, int | None]:
    """What a user reads to choose a tolerance (issue 45), of one finished trial's record: (final
    position error [mm] of the block's centre from the goal centre, final yaw error [deg] or None
    without a pose goal, push at which the goal was first reached (1-based) or None).

    Read from the record's ``final_error_mm`` / ``final_yaw_error_deg`` / ``goal_push``
    (`npdpw.experiment.trial.final_errors`); records from before them derive the position error
    from ``final_pose`` and ``table``'s goal (None without a table), the yaw error from ``yaw_error``
    [rad] where they have it, and the goal push from ``steps`` where the trial reached the goal (a
    trial ends there)."""
    err = record.get("final_error_mm")
    if err is None and table is not None and record.get("final_pose") is not None:
        from npdpw.experiment.trial import final_error_mm

        err = final_error_mm(table, record["final_pose"])
    yaw = record.get("final_yaw_error_deg")
    if yaw is None and record.get("yaw_error") is not None:
        yaw = round(math.degrees(float(record["yaw_error"])), 3)
    if "goal_push" in record:
        push = record["goal_push"]
    else:
        push = int(record["steps"]) if record.get("goal") and record.get("steps") is not None else None
    return (None if err is None else float(err), None if yaw is None else float(yaw),
            None if push is None else int(push))


def _median(values) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.median(vals)) if vals else None


def summarize(records: Iterable[dict[str, Any]], config: ExperimentConfig | None = None) -> list[dict[str, Any]]:
    """One row per table x planner x budget (config order if given, else first-seen order).

    ``trials`` counts finished trials (crashed ones are in ``crashed`` and excluded from the rest).
    Progress is in percent of the start-to-goal distance; ``progress_se`` is the standard error of
    the mean (sample std / sqrt(n), None for n < 2) and ``progress_lo`` / ``progress_hi`` its 95%
    interval (`mean_interval`: bootstrap-t and Student's t, the wider; as `paired_differences`);
    rates are fractions of finished trials;
    per-step figures are means over all pushes of the finished trials: ``us_per_sim`` is planning
    time per simulation [us] (the cost a deeper look pays), ``tree_*`` what the search built per
    plan (`_TREE`; None for planners without search or records from before they were kept).
    ``sims_p10`` / ``sims_p90``: percentiles of the simulations per push over all pushes;
    ``sims_first_median`` / ``sims_first_cv``: the median and coefficient of variation (sd / mean)
    over trials of the first push's simulations. Every trial's first push plans from the same start
    on a fresh belief, so at a time budget only load and the search's own randomness move it
    (`budget_markdown`; on `docs/paper_1s_fair_seed0` mostly the latter).
    What a user reads to choose a tolerance (issue 45; `trial_errors`), medians over the finished
    trials (fallen ones included, where they fell): ``median_error_mm``, the final distance [mm] of
    the block's centre from the goal centre; ``median_yaw_error_deg``, the final yaw error [deg]
    (None without a pose goal); ``median_goal_push``, the push at which the goal was first reached,
    over the trials that reached it (None if none did). Records from before these were kept derive
    them from ``final_pose`` and the table (``config``'s tables, else `sim.tables.get_table`; None
    where the table cannot be found).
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
    resolve = table_resolver(config.tables_by_name if config is not None else None)
    rows = []
    for (t, p, b), rs in groups.items():
        ok = [r for r in rs if not r.get("failed")]
        errors = [trial_errors(r, resolve(r["table"]) if r.get("final_error_mm") is None else None) for r in ok]
        prog = np.asarray([100.0 * r["progress"] for r in ok], np.float64)
        n = len(ok)
        steps = sum(r["steps"] for r in ok)

        def per_step(field):
            vals = [v for r in ok for v in r[field]]
            return float(np.mean(vals)) if vals else None

        unit = rs[0].get("budget_unit") if rs else (config.budget_unit if config else None)
        trees = [t for r in ok for t in r.get("tree", ())]
        sims_total = sum(v for r in ok for v in r["simulations"])
        plan_total = sum(v for r in ok for v in r["plan_time"])
        lo, hi, _ = mean_interval(prog[:, None])
        all_sims = np.asarray([v for r in ok for v in r["simulations"]], np.float64)
        first = np.asarray([r["simulations"][0] for r in ok if r["simulations"]], np.float64)
        searched = all_sims.size and all_sims.max() > 0
        rows.append({
            "table": t, "planner": p, "budget": b, "budget_unit": unit, "trials": n,
            "crashed": len(rs) - n,
            "progress_mean": float(prog.mean()) if n else None,
            "progress_se": float(prog.std(ddof=1) / math.sqrt(n)) if n >= 2 else None,
            "progress_lo": lo[0], "progress_hi": hi[0],
            "fall_rate": sum(r["fell"] for r in ok) / n if n else None,
            "goal_rate": sum(r["goal"] for r in ok) / n if n else None,
            "tipped_rate": sum(r["tipped"] for r in ok) / n if n else None,
            "steps_mean": steps / n if n else None,
            "sims_per_step": per_step("simulations"),
            "plan_time_per_step": per_step("plan_time"),
            "wall_time_per_step": per_step("wall_time"),
            "us_per_sim": 1e6 * plan_total / sims_total if sims_total else None,
            "sims_p10": float(np.percentile(all_sims, 10)) if searched else None,
            "sims_p90": float(np.percentile(all_sims, 90)) if searched else None,
            "sims_first_median": float(np.median(first)) if searched and first.size else None,
            "sims_first_cv": float(first.std(ddof=1) / first.mean()) if searched and first.size >= 2 else None,
            **{f"tree_{k}": float(np.mean([f(t) for t in trees])) if trees else None for k, f in _TREE.items()},
            "median_error_mm": _median(e[0] for e in errors),
            "median_yaw_error_deg": _median(e[1] for e in errors),
            "median_goal_push": _median(e[2] for e in errors),
        })
    return rows


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


_UNIT = {"seconds": "s", "simulations": "sims", "paper": "paper-s"}


def summary_markdown(rows: list[dict[str, Any]]) -> str:
    """The summary as a markdown table (progress in % +- standard error, rates in %; last, the
    medians of the final position error [mm], yaw error [deg] and pushes to the goal, `summarize`)."""
    unit = _UNIT
    out = ["| table | planner | budget | trials | progress % | fell % | goal % | tipped % | steps | sims / step "
           "| plan s / step | wall s / step | crashed | median error mm | median yaw error ° | median pushes to goal |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        prog = _fmt(r["progress_mean"], ".1f") + ("" if r["progress_se"] is None else f" ± {r['progress_se']:.1f}")
        pct = [_fmt(None if r[k] is None else 100 * r[k], ".0f") for k in ("fall_rate", "goal_rate", "tipped_rate")]
        out.append(f"| {r['table']} | {r['planner']} | {r['budget']:g} {unit.get(r['budget_unit'], '')} | {r['trials']} "
                   f"| {prog} | {' | '.join(pct)} | {_fmt(r['steps_mean'], '.1f')} | {_fmt(r['sims_per_step'], '.0f')} "
                   f"| {_fmt(r['plan_time_per_step'], '.3f')} | {_fmt(r['wall_time_per_step'], '.2f')} | {r['crashed']} "
                   f"| {_fmt(r.get('median_error_mm'), '.0f')} | {_fmt(r.get('median_yaw_error_deg'), '.1f')} "
                   f"| {_fmt(r.get('median_goal_push'), 'g')} |")
    out = "\n".join(out) + "\n"
    if any(r.get("tree_depth") is not None or r.get("us_per_sim") is not None for r in rows):
        out += "\n" + tree_markdown(rows)
    if any(r["budget_unit"] == "seconds" and r.get("sims_first_cv") is not None for r in rows):
        out += "\n" + budget_markdown(rows)
    return out


FAIR_CV = 0.15  # issue 18: at a time budget a planner's simulations per push should vary by <= 15%


def budget_markdown(rows: list[dict[str, Any]]) -> str:
    """What a time budget bought each planner (`summarize`'s sims_*): the spread of simulations on the
    first push, which every trial plans from the same start (so only load and the search's own
    randomness move it), and over all pushes (which also follow the belief: PFT-DPW's particle count
    shrinks, trees differ)."""
    out = [f"Simulations per push at the time budget. First push: the same start and a fresh belief in every trial, "
           f"so only load and the search's own randomness move it (cv = sd / mean over trials; marked ! above "
           f"{FAIR_CV:.0%}). All pushes: 10th-90th percentile (they also follow the belief).", "",
           "| table | planner | budget | first push: median | first push: cv | all pushes: p10-p90 |",
           "|---|---|---|---|---|---|"]
    for r in rows:
        if r["budget_unit"] != "seconds" or r.get("sims_first_cv") is None:
            continue
        cv = r["sims_first_cv"]
        out.append(f"| {r['table']} | {r['planner']} | {r['budget']:g} s | {r['sims_first_median']:.0f} "
                   f"| {100 * cv:.0f}%{' !' if cv > FAIR_CV else ''} | {r['sims_p10']:.0f}-{r['sims_p90']:.0f} |")
    return "\n".join(out) + "\n"


def tree_markdown(rows: list[dict[str, Any]]) -> str:
    """What the searches built, per planner and budget (means per plan; `summarize`'s tree_*)."""
    out = ["What the search built, mean per plan: the deepest belief node (root 0), belief nodes below the root "
           "that a simulation went on from (visited) and that two or more did (revisited), root actions, "
           "outcome children per root action, encoder calls (NPT-DPW's `prepare`), and planning time per "
           "simulation.", "",
           "| table | planner | budget | depth | visited below root | revisited | root actions | outcomes / root action "
           "| encoder calls | µs / simulation |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r.get("tree_depth") is None and r.get("us_per_sim") is None:
            continue  # no search (greedy, random)
        out.append(f"| {r['table']} | {r['planner']} | {r['budget']:g} {_UNIT.get(r['budget_unit'], '')} "
                   f"| {_fmt(r['tree_depth'], '.2f')} | {_fmt(r['tree_visited'], '.1f')} "
                   f"| {_fmt(r['tree_revisited'], '.1f')} | {_fmt(r['tree_root_actions'], '.1f')} "
                   f"| {_fmt(r['tree_outcomes'], '.1f')} | {_fmt(r['tree_prepared'], '.1f')} "
                   f"| {_fmt(r['us_per_sim'], '.0f')} |")
    return "\n".join(out) + "\n"


PAIRED_FIELDS = ("table", "budget", "budget_unit", "planner_a", "planner_b", "pairs", "progress_diff",
                 "progress_lo", "progress_hi", "progress_p", "fall_diff", "fall_lo", "fall_hi", "goal_diff", "goal_lo", "goal_hi",
                 "verdict")
BOOTSTRAP_RESAMPLES = 2000


def paired_differences(records: Iterable[dict[str, Any]], config: ExperimentConfig | None = None,
                       resamples: int = BOOTSTRAP_RESAMPLES) -> list[dict[str, Any]]:
    """Planner A minus planner B, trial by trial, per table x budget (trial i is the same block).

    One row per table x budget and pair of planners both present there (A before B in config
    order if given, else first-seen order), over the trials both finished (``pairs``; crashed
    trials are left out): the mean per-trial difference of progress (``progress_diff``,
    percentage points of the start-to-goal distance), of fell and of goal (``fall_diff``,
    ``goal_diff``: differences of rates in percentage points), each with a 95% interval
    (``*_lo``, ``*_hi``; `mean_interval`, bootstrap-t and Student's t, the wider: ``resamples``
    resamples of the pairs, the same for the three, from ``numpy.random.default_rng(0)`` per row,
    so reproducible; None for fewer than 2 pairs), and the progress difference's two-sided p-value (``progress_p``). ``verdict``
    reads the progress interval: "<A> better" when it lies above 0, "<B> better" below 0, else
    "undecided". These are descriptive, one budget at a time and not corrected for their number:
    `claim_verdicts` is the test.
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
    lo, hi, p = mean_interval(d, resamples)
    verdict = "undecided"
    if lo[0] is not None and lo[0] > 0:
        verdict = f"{a} better"
    elif hi[0] is not None and hi[0] < 0:
        verdict = f"{b} better"
    unit = (records_a + records_b)[0].get("budget_unit")
    row = {"table": table, "budget": budget, "budget_unit": unit, "planner_a": a, "planner_b": b, "pairs": n}
    for k, name in enumerate(("progress", "fall", "goal")):
        row.update({f"{name}_diff": mean[k], f"{name}_lo": lo[k], f"{name}_hi": hi[k]})
    row["progress_p"] = p[0]
    return {**row, "verdict": verdict}


def mean_interval(d: np.ndarray, resamples: int = BOOTSTRAP_RESAMPLES, level: float = 0.95
                  ) -> tuple[list, list, list]:
    """A 95% interval and two-sided p-value of the column means of ``d`` [n, k]: (lo [k], hi [k],
    p [k]); Nones for n < 2.

    The interval is the union of two: the studentized bootstrap (bootstrap-t) one and Student's t
    one, and p is the larger of their p-values, so a difference counts only where both exclude 0.
    Bootstrap-t: each resample (rows drawn with ``numpy.random.default_rng(0)``, so reproducible)
    gives t* = (mean* - mean) / se*, se the standard error (sample sd / sqrt n); the interval is
    [mean - t*_(1-a/2) se, mean - t*_(a/2) se] and p = 2 min(P(t* >= t), P(t* <= t)) with
    t = mean / se. Why both (`tests/test_intervals.py`; at n = 15, 600-1,000 repeats each):
      * the percentile bootstrap we used before covers the mean 85-91% of the time (normal,
        exponential, 60%-zero and heavy-tailed differences), the union 94.6-96.6%;
      * bootstrap-t alone covers 92-96% on normal, exponential and 60%-zero differences, where
        Student's t covers only 86-90% of the skewed ones;
      * but on populations made of our own sweeps' per-block differences (heavy tails: kurtosis
        up to 12) bootstrap-t covers as little as 84% where Student's t covers 95%;
      * their union covers 92.5-98.5% on all of these (median width 7% above bootstrap-t's).
    A column whose values are all equal has the point interval [mean, mean] and p 0 (1 when the
    mean is 0); resamples whose values are all equal have no t* (se* = 0) and are left out (at
    n = 15 that is rare: 0.05% of them even when 60% of the differences are 0; at n = 3 it is 1 in
    9, and the interval is rough, as any is there).
    """
    from scipy import stats

    n, k = d.shape
    if n < 2:
        return [None] * k, [None] * k, [None] * k
    idx = np.random.default_rng(0).integers(0, n, size=(resamples, n))
    mean, se = d.mean(axis=0), d.std(axis=0, ddof=1) / math.sqrt(n)
    boot = d[idx]  # [resamples, n, k]
    mb, seb = boot.mean(axis=1), boot.std(axis=1, ddof=1) / math.sqrt(n)
    a = 1.0 - level
    with np.errstate(divide="ignore", invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns are the flat ones
        t = np.where(seb > 0, (mb - mean) / seb, np.nan)  # a resample with one value: no t, left out
        q_lo, q_hi = np.nanquantile(t, [a / 2, 1 - a / 2], axis=0)
        t_obs = np.where(se > 0, mean / se, 0.0)
    valid = np.isfinite(t).sum(axis=0)
    tail = np.minimum((t >= t_obs).sum(axis=0), (t <= t_obs).sum(axis=0))
    p_boot = np.minimum(1.0, 2 * (tail + 1) / (valid + 1))
    q = stats.t.ppf(1 - a / 2, n - 1)
    lo = np.minimum(mean - q_hi * se, mean - q * se)
    hi = np.maximum(mean - q_lo * se, mean + q * se)
    p = np.maximum(p_boot, 2 * stats.t.sf(np.abs(t_obs), n - 1))
    flat = se == 0  # every value the same: the mean is known
    lo, hi = np.where(flat, mean, lo), np.where(flat, mean, hi)
    p = np.where(flat, np.where(mean == 0, 1.0, 0.0), p)
    return lo.tolist(), hi.tolist(), p.tolist()


def holm(p: list[float | None]) -> list[float | None]:
    """Holm's step-down adjusted p-values (family-wise error of the whole list; Nones stay None):
    the i-th smallest of m becomes max over j <= i of min(1, (m - j + 1) p_(j))."""
    known = sorted((v, i) for i, v in enumerate(p) if v is not None)
    m, out, running = len(known), list(p), 0.0
    for j, (v, i) in enumerate(known):
        running = max(running, min(1.0, (m - j) * v))
        out[i] = running
    return out


def _interval(row: dict[str, Any], name: str, with_n: bool = True) -> str:
    """"+12.3 [+3.1, +20.5]* n=15": the mean difference, its interval, * when the interval excludes
    0, and (``with_n``; tables with an n column just before leave it out) the number of pairs
    (``row["pairs"]``) it is over."""
    m, lo, hi = row[f"{name}_diff"], row[f"{name}_lo"], row[f"{name}_hi"]
    n = f" n={row['pairs']}" if with_n and "pairs" in row else ""
    if lo is None:
        return _fmt(m, "+.1f") + n
    def bound(v):  # a bound that is not 0 but rounds to it keeps its sign in two decimals
        return f"{v:+.2f}" if v != 0 and abs(v) < 0.05 else f"{v:+.1f}"

    return f"{m:+.1f} [{bound(lo)}, {bound(hi)}]" + ("*" if lo > 0 or hi < 0 else "") + n


def _p(v: float | None) -> str:
    return "-" if v is None else "<0.001" if v < 0.001 else f"{v:.3f}"


def paired_markdown(rows: list[dict[str, Any]]) -> str:
    """The paired differences (`paired_differences`) as a markdown section."""
    out = ["## Paired differences (A minus B)", "",
           "Per trial, A minus B over the n trials both finished, in percentage points: mean [95% interval: "
           "bootstrap-t and Student's t, the wider]; * marks an interval that excludes 0. One budget at a time "
           "and not corrected for how many there are: descriptive (the claim's section above is the test).", "",
           "| table | budget | A | B | n (pairs) | progress pp | fell pp | goal pp |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['table']} | {r['budget']:g} {_UNIT.get(r['budget_unit'], '')} | {r['planner_a']} "
                   f"| {r['planner_b']} | {r['pairs']} | {_interval(r, 'progress', False)} "
                   f"| {_interval(r, 'fall', False)} | {_interval(r, 'goal', False)} |")
    return "\n".join(out) + "\n"


def _write_csv(path: str, fields: tuple[str, ...], rows: list[dict[str, Any]]) -> None:
    import csv

    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: "" if r[k] is None else r[k] for k in fields})


def write_summary(path: str, rows: list[dict[str, Any]], paired: list[dict[str, Any]] | None = None,
                  claim: list[dict[str, Any]] | None = None) -> None:
    """summary.md and summary.csv in results folder ``path``; with ``paired`` (`paired_differences`)
    also paired.csv and the paired section of summary.md (after the per-cell table); with
    ``claim`` (`claim_verdicts`) the verdicts section before it."""
    md = summary_markdown(rows)
    if claim:
        md += "\n" + claim_markdown(claim)
    if paired:
        md += "\n" + paired_markdown(paired)
    with open(os.path.join(path, SUMMARY_MD), "w") as f:
        f.write(md)
    _write_csv(os.path.join(path, SUMMARY_CSV), SUMMARY_FIELDS, rows)
    if paired is not None:
        _write_csv(os.path.join(path, PAIRED_CSV), PAIRED_FIELDS, paired)



# ----------------------------------------------------------------------------------------------
# The paper's claim: NPT-DPW makes more progress than PFT-DPW(N) once it has >= 1 s per push.

CLAIM_FIELDS = ("table", "treatment", "baseline", "budgets", "budget_unit", "pairs", "progress_diff", "progress_lo",
                "progress_hi", "progress_p", "progress_p_holm", "test", "cells", "better_at", "worse_at", "verdict")
CLAIM_LEVEL = 0.95  # the intervals' level; 1 - it is the family-wise error of the per-table verdicts


def oriented_progress(row: dict[str, Any], planner: str) -> tuple[str, float | None, float | None, float | None]:
    """A `paired_differences` row seen from ``planner``'s side (one of its two planners): (the other
    planner, ``planner`` minus it in progress points, the interval's lo, hi)."""
    if row["planner_a"] == planner:
        return row["planner_b"], row["progress_diff"], row["progress_lo"], row["progress_hi"]
    flip = (lambda v: None if v is None else -v)
    return row["planner_a"], flip(row["progress_diff"]), flip(row["progress_hi"]), flip(row["progress_lo"])


def claim_verdicts(records: Iterable[dict[str, Any]], config: ExperimentConfig | None = None,
                   treatment: str = "npt", min_budget: float = 1.0,
                   resamples: int = BOOTSTRAP_RESAMPLES,
                   paired: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Does ``treatment`` make more progress than each PFT-DPW baseline at budgets >= ``min_budget``?

    One row per table and baseline (every ``pft*`` planner in the records), then one per baseline
    pooled over all tables (table "all"). The budgets are those >= ``min_budget`` for seconds and
    paper budgets, all of them for simulation budgets. A unit is one block (table, trial) that both
    planners finished at every one of those budgets; its difference is the mean over the budgets of
    treatment minus baseline progress (percentage points), and the interval is the 95% interval over
    blocks (`mean_interval`: bootstrap-t and Student's t, the wider), with its two-sided p-value
    ``progress_p``.

    The pooled rows are the primary tests (``test`` "primary"): ``verdict`` "holds" when the
    interval lies above 0, "fails" when it lies below 0, else "undecided". The per-table rows are
    secondary: their ``progress_p_holm`` is Holm-adjusted over every per-table row (all tables and
    baselines), and their verdict holds or fails (by the sign of the mean) only where that is
    below 5%, so the family of per-table verdicts has at most a 5% chance of one false verdict.
    ``better_at`` / ``worse_at`` count the budgets whose own paired
    interval (`paired_differences`; pass its rows as ``paired`` when already computed) lies above /
    below 0. Empty when the treatment is absent.
    """
    latest = [r for r in latest_by_trial(records).values() if not r.get("failed")]
    if not any(r["planner"] == treatment for r in latest):
        return []
    unit = next((r.get("budget_unit") for r in latest), None)
    budgets = sorted({float(r["budget"]) for r in latest})
    if unit in ("seconds", "paper"):
        budgets = [b for b in budgets if b >= min_budget]
    planners = list(dict.fromkeys([*(config.planners if config else ()), *(r["planner"] for r in latest)]))
    baselines = [p for p in planners if p.startswith("pft") and p != treatment]
    tables = list(dict.fromkeys([*(config.table_names if config else ()), *(r["table"] for r in latest)]))
    prog = {(r["table"], r["planner"], float(r["budget"]), int(r["trial"])): 100.0 * float(r["progress"])
            for r in latest}
    per_budget = {(r["table"], r["budget"], r["planner_a"], r["planner_b"]): r
                  for r in (paired if paired is not None else paired_differences(latest, config, resamples))}
    rows = []
    for base in baselines:
        pooled: list[float] = []
        for t in [*tables, "all"]:
            if t == "all":
                diffs, counts = pooled, [rw for rw in rows if rw["baseline"] == base]
                better = sum(rw["better_at"] for rw in counts)
                worse = sum(rw["worse_at"] for rw in counts)
                cells = sum(rw["cells"] for rw in counts)
            else:
                trials = sorted({k[3] for k in prog if k[0] == t})
                diffs = [float(np.mean([prog[(t, treatment, b, i)] - prog[(t, base, b, i)] for b in budgets]))
                         for i in trials if budgets and all((t, p, b, i) in prog for p in (treatment, base)
                                                            for b in budgets)]
                pooled += diffs
                better = worse = cells = 0
                for b in budgets:
                    pr = per_budget.get((t, b, treatment, base)) or per_budget.get((t, b, base, treatment))
                    if pr is None or pr["progress_lo"] is None:
                        continue
                    cells += 1
                    better += pr["verdict"] == f"{treatment} better"
                    worse += pr["verdict"] == f"{base} better"
            d = np.asarray(diffs, np.float64)[:, None]
            lo, hi, p = mean_interval(d, resamples)
            verdict = "undecided"
            if lo[0] is not None and lo[0] > 0:
                verdict = "holds"
            elif hi[0] is not None and hi[0] < 0:
                verdict = "fails"
            rows.append({"table": t, "treatment": treatment, "baseline": base, "budgets": budgets,
                         "budget_unit": unit, "pairs": len(diffs),
                         "progress_diff": float(d.mean()) if len(diffs) else None,
                         "progress_lo": lo[0], "progress_hi": hi[0], "progress_p": p[0], "progress_p_holm": None,
                         "test": "primary" if t == "all" else "per table (Holm)",
                         "cells": int(cells), "better_at": int(better), "worse_at": int(worse), "verdict": verdict})
    # The pooled rows are the primary tests, each read from its 95% interval: the claim "beats every
    # PFT-DPW(N)" holds only if every one of them holds (an intersection-union test, which needs no
    # correction). The per-table rows are secondary: their verdicts come from Holm-adjusted p-values
    # over all per-table rows of the sweep (family-wise error 5%), so 9 of them are not 9 chances.
    secondary = [r for r in rows if r["table"] != "all"]
    for r, adj in zip(secondary, holm([r["progress_p"] for r in secondary])):
        r["progress_p_holm"] = adj
        r["verdict"] = ("undecided" if adj is None or adj >= 1.0 - CLAIM_LEVEL or r["progress_diff"] == 0
                        else "holds" if r["progress_diff"] > 0 else "fails")
    return rows


def claim_markdown(rows: list[dict[str, Any]]) -> str:
    """The verdicts of `claim_verdicts` as a markdown section."""
    if not rows:
        return ""
    r0 = rows[0]
    unit = _UNIT.get(r0["budget_unit"], "")
    budgets = ", ".join(f"{b:g}" for b in r0["budgets"])
    at = "at >= 1 s per push" if r0["budget_unit"] in ("seconds", "paper") else "over the budgets"
    out = [f"## The paper's claim: {r0['treatment']} >= PFT-DPW(N) {at}", "",
           f"Per block, {r0['treatment']} minus the baseline's progress averaged over the budgets {budgets} {unit}, "
           "in percentage points: mean [95% interval over the n blocks: bootstrap-t and Student's t, the wider] "
           "and its two-sided p. The pooled rows (all tables) are the primary tests: holds where the interval lies above 0, fails where below, else "
           "undecided; the claim against every baseline holds only if each of them does. The per-table rows are "
           "secondary: Holm-adjusted over all of them (p Holm), they hold or fail only where that is below 0.05. "
           "Budgets won / lost: budgets whose own paired interval lies above / below 0 (uncorrected).", "",
           "| test | table | baseline | blocks | progress pp | p | p Holm | budgets won / lost | verdict |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: r["table"] != "all"):  # primary rows first, else in order
        test = "primary" if r["table"] == "all" else "per table"
        out.append(f"| {test} | {r['table']} | {r['baseline']} | {r['pairs']} | {_interval(r, 'progress')} "
                   f"| {_p(r.get('progress_p'))} | {_p(r.get('progress_p_holm'))} "
                   f"| {r['better_at']} / {r['worse_at']} of {r['cells']} | **{r['verdict']}** |")
    return "\n".join(out) + "\n"


def claim_wide_markdown(rows: list[dict[str, Any]]) -> str:
    """The verdicts of `claim_verdicts` as one row per table (pooled first) and one column per
    baseline: "+8.7 [+4.7, +13.4]* n=45 **holds**", with Holm's p on the per-table rows."""
    if not rows:
        return ""
    bases = list(dict.fromkeys(r["baseline"] for r in rows))
    tables = sorted(dict.fromkeys(r["table"] for r in rows), key=lambda t: t != "all")
    by = {(r["table"], r["baseline"]): r for r in rows}
    out = ["| table | " + " | ".join(f"minus {b}" for b in bases) + " |", "|---|" + "---|" * len(bases)]
    for t in tables:
        cells = []
        for b in bases:
            r = by.get((t, b))
            if r is None:
                cells.append("-")
                continue
            p = "" if t == "all" else f" (p Holm {_p(r['progress_p_holm'])})"
            v = f"**{r['verdict']}**" if r["verdict"] != "undecided" else "undecided"
            cells.append(f"{_interval(r, 'progress')} {v}{p}")
        out.append(f"| {'pooled (primary)' if t == 'all' else t} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"

