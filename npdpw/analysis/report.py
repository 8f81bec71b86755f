"""Figures and the markdown report of a results folder (`npdpw.experiment`).

  results.png       the paper's "results" figure for a sweep's few blocks: progress per block
                    (a dot each, beside the planner's mean) vs budget per push, every planner side
                    by side, one column per table; below, goal and fall rates per planner
  paired.png        NPT-DPW minus each PFT-DPW per table vs budget: the paired difference of
                    progress over the same blocks, with its 95% interval
  tolerance.png     what a user reads to choose a tolerance (issue 45): per table, the fraction of
                    each planner's trials whose final position error is within r (and, for a pose
                    goal, whose yaw is within the table's tolerance) against r = 1-20 cm
  example_plan.png  the paper's "example plan": one NPT-DPW trial on the ring table, the block's
                    trajectory and each push drawn at the pose it was made from
  episode.gif       the same episode, one frame per push
  report.md         `write_report`: the summary table, the paired differences of the planners
                    with a verdict per pair, the figures, and context.png / throughput.json when
                    the folder has them

All figures use matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np

from npdpw import experiment as ex
from npdpw.experiment.summary import table_resolver, trial_errors

PLANNER_LABELS = {"npt": "NPT-DPW", "oracle": "oracle (true COM)", "greedy": "greedy (PNP)", "random": "random",
                  "nptroot": "NPT-DPW, root belief"}
BLOCK = (0.10, 0.10)


def planner_label(name: str) -> str:
    if name.startswith("pft") and name[3:].isdigit():
        return f"PFT-DPW ({name[3:]})"
    if name.startswith("pft") and name.endswith("rs") and name[3:-2].isdigit():
        return f"PFT-DPW ({name[3:-2]}, resampling)"
    return PLANNER_LABELS.get(name, name)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _xlabel(unit: str | None) -> str:
    """The budget axis' label: the budgets as asked for, in their unit."""
    return {"paper": "paper-equivalent budget per push [s] (Table I simulations)",
            "simulations": "budget per push [simulations]"}.get(unit, "planning budget per push [s]")


def _budget_axis(ax, xs_all) -> None:
    from matplotlib.ticker import FixedLocator, NullLocator

    if xs_all and min(xs_all) > 0 and max(xs_all) / min(xs_all) > 4:
        ax.set_xscale("log")
    ticks = sorted(set(round(v, 3) for v in xs_all))
    if 0 < len(ticks) <= 8:  # the budgets themselves
        ax.xaxis.set_major_locator(FixedLocator(ticks))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xticklabels([f"{v:g}" for v in ticks])


def _yerr(mean, lo, hi):
    """Asymmetric error bars [2, n] from interval bounds (0 where a bound is missing)."""
    return [[m - l if l is not None else 0.0 for m, l in zip(mean, lo)],
            [h - m if h is not None else 0.0 for m, h in zip(mean, hi)]]


def plot_results(rows: list[dict[str, Any]], path: str, records: list[dict[str, Any]] | None = None) -> None:
    """`results_figure` written to ``path`` (PNG)."""
    plt = _plt()
    fig = results_figure(rows, records)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def results_figure(rows: list[dict[str, Any]], records: list[dict[str, Any]] | None = None):
    """The paper's Fig. results, drawn for the few blocks a sweep has: one column per table.

    Top: progress [%] per block against the budget, every planner side by side at each budget
    (none hidden under another), one dot per block (filled: reached the goal; x: fell; open:
    neither) beside the planner's mean (a bar), means joined across budgets. Bottom: goal and fall
    rates [%] per planner and budget (goal up, fall down). ``records``: the trials behind ``rows``
    (without them, each mean with its 95% interval, `mean_interval`, in place of the dots).
    """
    plt = _plt()
    tables = list(dict.fromkeys(r["table"] for r in rows))
    planners = list(dict.fromkeys(r["planner"] for r in rows))
    budgets = sorted({float(r["budget"]) for r in rows})
    unit = rows[0].get("budget_unit")
    colours = {p: f"C{i % 10}" for i, p in enumerate(planners)}
    width = 0.8 / max(len(planners), 1)  # each budget's slot [-0.4, 0.4] shared by the planners
    by_cell: dict[tuple, list[dict[str, Any]]] = {}
    for r in records or ():
        if not r.get("failed"):
            by_cell.setdefault((r["table"], r["planner"], float(r["budget"])), []).append(r)
    rng = np.random.default_rng(0)  # the dots' spread within a slot: the same picture every time
    slots = len(planners) * len(budgets)
    ncols = len(tables) if slots <= 12 else 1  # many budgets x planners: one table per row of panels
    nrows = -(-len(tables) // ncols)
    fig, axes = plt.subplots(2 * nrows, ncols, squeeze=False, sharey="row",
                             figsize=(min(max(4.6, 1.2 + 0.45 * slots), 14.0) * ncols, 3.2 + 3.2 * nrows),
                             gridspec_kw={"height_ratios": [2.2, 1] * nrows})
    for k in range(len(tables), nrows * ncols):  # panels no table fills
        axes[2 * (k // ncols)][k % ncols].set_visible(False)
        axes[2 * (k // ncols) + 1][k % ncols].set_visible(False)
    for k, t in enumerate(tables):
        ax, rates = axes[2 * (k // ncols)][k % ncols], axes[2 * (k // ncols) + 1][k % ncols]
        for i, p in enumerate(planners):
            c = colours[p]
            xs, means = [], []
            for j, b in enumerate(budgets):
                row = next((r for r in rows if r["table"] == t and r["planner"] == p and float(r["budget"]) == b), None)
                if row is None or row["progress_mean"] is None:
                    continue
                x = j + (i - (len(planners) - 1) / 2) * width
                xs.append(x)
                means.append(row["progress_mean"])
                trials = by_cell.get((t, p, b), [])
                if trials:
                    jitter = rng.uniform(-0.3, 0.3, len(trials)) * width
                    for r, dx in zip(trials, jitter):
                        kw = (dict(marker="o", color=c) if r["goal"] else dict(marker="x", color=c) if r["fell"]
                              else dict(marker="o", mfc="none", color=c))
                        ax.plot(x + dx, 100.0 * r["progress"], ls="none", ms=4, alpha=0.7, mew=1.0, **kw)
                elif row.get("progress_lo") is not None:
                    ax.plot([x, x], [row["progress_lo"], row["progress_hi"]], color=c, lw=1.2)
                ax.plot([x - 0.4 * width, x + 0.4 * width], [row["progress_mean"]] * 2, color="k", lw=2.2,
                        solid_capstyle="butt")
                goal, fall = row.get("goal_rate"), row.get("fall_rate")
                if goal is not None:
                    rates.bar(x, 100.0 * goal, width * 0.9, color=c)
                if fall:
                    rates.bar(x, -100.0 * fall, width * 0.9, color=c, alpha=0.45, hatch="///", edgecolor=c)
            if xs:
                ax.plot(xs, means, color=c, lw=1.0, alpha=0.8, label=planner_label(p))
        ax.set_title(t)
        ax.axhline(100, color="0.7", lw=0.8, ls="--")
        ax.grid(axis="y", alpha=0.3)
        rates.axhline(0, color="0.3", lw=0.8)
        rates.grid(axis="y", alpha=0.3)
        for a in (ax, rates):
            a.set_xticks(range(len(budgets)))
            a.set_xticklabels([f"{b:g}" for b in budgets])
            a.set_xlim(-0.5, len(budgets) - 0.5)
        rates.set_xlabel(_xlabel(unit), fontsize=8)
    n = max((len(v) for v in by_cell.values()), default=0)
    for row in range(nrows):
        axes[2 * row][0].set_ylabel(f"progress to goal [%]\n(dots: {n} blocks each; bar: mean)" if records
                                    else "progress to goal [%] (mean, 95% CI)")
        axes[2 * row + 1][0].set_ylabel("goal % (up) / fell % (down)", fontsize=8)
        axes[2 * row + 1][0].set_ylim(-100, 100)
    handles, labels = axes[0][0].get_legend_handles_labels()
    if records:
        from matplotlib.lines import Line2D

        handles += [Line2D([], [], ls="none", marker="o", color="0.3", ms=4),
                    Line2D([], [], ls="none", marker="x", color="0.3", ms=4),
                    Line2D([], [], ls="none", marker="o", mfc="none", color="0.3", ms=4)]
        labels += ["reached the goal", "fell", "neither"]
    fig.legend(handles, labels, fontsize=8, loc="upper center", ncol=min(len(labels), 5), frameon=False)
    fig.tight_layout(rect=(0, 0, 1, 1 - (0.08 if len(labels) <= 5 else 0.12) / nrows))
    return fig


def plot_paired(paired: list[dict[str, Any]], path: str, treatment: str = "npt") -> bool:
    """``treatment`` minus each PFT-DPW per table (panels) vs budget, the mean paired difference of
    progress with its 95% interval; False (nothing drawn) without such pairs."""
    rows = []
    for r in paired:
        if treatment not in (r["planner_a"], r["planner_b"]):
            continue
        base, diff, lo, hi = ex.oriented_progress(r, treatment)
        if base.startswith("pft") and diff is not None:
            rows.append((r["table"], base, float(r["budget"]), diff, lo, hi, r["budget_unit"]))
    if not rows:
        return False
    plt = _plt()
    tables = list(dict.fromkeys(r[0] for r in rows))
    bases = list(dict.fromkeys(r[1] for r in rows))
    fig, axes = plt.subplots(1, len(tables), figsize=(4.2 * len(tables), 3.6), squeeze=False, sharey=True)
    for ax, t in zip(axes[0], tables):
        xs_all = []
        for k, base in enumerate(bases):
            rs = sorted((r for r in rows if r[0] == t and r[1] == base), key=lambda r: r[2])
            if not rs:
                continue
            x = [r[2] * (1 + 0.04 * (k - (len(bases) - 1) / 2)) for r in rs]  # dodge the lines apart
            xs_all += [r[2] for r in rs]
            m = [r[3] for r in rs]
            ax.errorbar(x, m, yerr=_yerr(m, [r[4] for r in rs], [r[5] for r in rs]), marker="o", ms=4, capsize=3,
                        label=f"minus {planner_label(base)}")
        ax.axhline(0, color="k", lw=0.8)
        ax.set_title(t)
        ax.set_xlabel(_xlabel(rows[0][6]), fontsize=8)
        ax.grid(alpha=0.3)
        _budget_axis(ax, xs_all)
    axes[0][0].set_ylabel(f"{planner_label(treatment)} minus baseline\nprogress [points] (paired, 95% CI)")
    axes[0][-1].legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def plot_sims(records: list[dict[str, Any]], path: str) -> bool:
    """At time budgets, what each planner got: simulations per push over all pushes (left, per
    planner and budget), and each trial's first-push simulations over its planner's median,
    block by block (right: the first push plans from the same start in every trial, so only load
    and the search's own randomness move the lines; under `npdpw.experiment.runners.block_order`
    load moves a block's planners together). False (nothing drawn) without time-budget records
    with a search."""
    ok = [r for r in records if not r.get("failed") and r.get("budget_unit") == "seconds"
          and r.get("simulations") and max(r["simulations"]) > 0]
    if not ok:
        return False
    plt = _plt()
    cells = list(dict.fromkeys((r["planner"], float(r["budget"])) for r in ok))
    blocks = sorted({(r["table"], float(r["budget"]), int(r["trial"])) for r in ok})
    pos = {b: i for i, b in enumerate(blocks)}
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [1, 1.6]})
    data = [[v for r in ok if (r["planner"], float(r["budget"])) == c for v in r["simulations"]] for c in cells]
    left.boxplot(data, whis=(10, 90), showfliers=False)
    left.set_xticks(range(1, len(cells) + 1), [f"{planner_label(p)}\n{b:g} s" for p, b in cells], fontsize=7)
    left.set_yscale("log")
    left.set_ylabel("simulations per push\n(box: quartiles; whiskers 10-90%)")
    left.grid(alpha=0.3, axis="y")
    for p, b in cells:
        rs = sorted((r for r in ok if (r["planner"], float(r["budget"])) == (p, b)),
                    key=lambda r: pos[(r["table"], float(r["budget"]), int(r["trial"]))])
        first = np.asarray([r["simulations"][0] for r in rs], np.float64)
        right.plot([pos[(r["table"], float(r["budget"]), int(r["trial"]))] for r in rs], first / np.median(first),
                   marker="o", ms=2.5, lw=0.8, label=f"{planner_label(p)} {b:g} s")
    right.axhline(1.0, color="k", lw=0.6)
    for lim in (0.85, 1.15):
        right.axhline(lim, color="k", lw=0.5, ls=":")
    starts = [i for i, b in enumerate(blocks) if i == 0 or b[0] != blocks[i - 1][0]]
    right.set_xticks(starts, [blocks[i][0] for i in starts], fontsize=7)
    right.set_xlabel("block (table, trial), in run order within each table")
    right.set_ylabel("first push simulations\nover the planner's median")
    right.grid(alpha=0.3)
    right.legend(fontsize=6, ncol=2, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


TOLERANCE_RADII = np.round(np.linspace(0.01, 0.20, 191), 6)  # [m]: 1 to 20 cm, 1 mm apart
_BUDGET_UNIT = {"seconds": " s", "paper": " paper-s", "simulations": " sims"}


def tolerance_curve(records: list[dict[str, Any]], radii_m, yaw_tolerance: float | None = None,
                    table=None) -> np.ndarray:
    """[len(radii_m)] the fraction of ``records``' finished trials (failed ones are left out) that
    end within each radius r [m] of the goal centre and, given ``yaw_tolerance`` [rad], within it of
    the goal yaw: fallen trials, and trials whose error is unknown, count as misses. Errors are
    `npdpw.experiment.summary.trial_errors`' (``table`` derives them for records from before
    ``final_error_mm``). NaN everywhere without finished trials."""
    radii_mm = 1000.0 * np.asarray(radii_m, np.float64)
    ok = [r for r in records if not r.get("failed")]
    if not ok:
        return np.full(radii_mm.shape, np.nan)
    hits = np.zeros(radii_mm.shape)
    tol_deg = None if yaw_tolerance is None else math.degrees(yaw_tolerance)
    for r in ok:
        err, yaw, _ = trial_errors(r, table)
        if r.get("fell") or err is None:
            continue
        if tol_deg is not None and (yaw is None or yaw > tol_deg + 1e-6):
            continue
        hits += err <= radii_mm + 1e-6  # the records' errors are rounded to 1 um (1e-3 deg)
    return hits / len(ok)


def _tolerance_panels(records: list[dict[str, Any]], tables: dict[str, Any] | None = None) -> list[tuple]:
    """[(table name, table or None, yaw tolerance [rad] or None, usable records)] per table, in
    first-seen order: the latest record of each finished trial whose final errors are known
    (`trial_errors`); a pose-goal table (a resolved table's ``goal_yaw``, else records with a yaw
    error) needs its table for the tolerance and is left out without it."""
    resolve = table_resolver(tables)
    by_table: dict[str, list[dict[str, Any]]] = {}
    for r in ex.latest_by_trial(records).values():
        if not r.get("failed"):
            by_table.setdefault(r["table"], []).append(r)
    panels = []
    for name, rs in by_table.items():
        table = resolve(name)
        errs = [trial_errors(r, table) for r in rs]
        pose = table.pose_goal if table is not None else any(e[1] is not None for e in errs)
        if pose and table is None:
            continue
        usable = [r for r, e in zip(rs, errs) if e[0] is not None and (not pose or e[1] is not None)]
        if usable:
            panels.append((name, table, table.yaw_tolerance if pose else None, usable))
    return panels


def plot_tolerance(records: list[dict[str, Any]], path: str, tables: dict[str, Any] | None = None) -> bool:
    """What a user reads to choose a tolerance (issue 45): one panel per table, the fraction of a
    planner's trials whose final position error is <= r against r = 1-20 cm (`tolerance_curve`;
    for a pose goal its final yaw error must also be within the table's ``yaw_tolerance``, as the
    panel's title says), fallen trials counting as misses. One curve per planner, or per planner
    and budget where the table has several budgets; the table's goal radius dashed. ``tables``:
    {name: `sim.tables.Table`} for tables that are not built-ins (e.g. `folder_tables`). False
    (nothing written) without usable records (finished trials with a known final error)."""
    fig = tolerance_figure(records, tables)
    if fig is None:
        return False
    fig.savefig(path, dpi=120)
    _plt().close(fig)
    return True


def tolerance_figure(records: list[dict[str, Any]], tables: dict[str, Any] | None = None):
    """`plot_tolerance`'s figure (None without usable records)."""
    panels = _tolerance_panels(records, tables)
    if not panels:
        return None
    plt = _plt()
    planners = list(dict.fromkeys(r["planner"] for *_, rs in panels for r in rs))
    colours = {p: f"C{i % 10}" for i, p in enumerate(planners)}
    styles = ("-", "--", "-.", ":")
    ncols = min(len(panels), 3)
    nrows = -(-len(panels) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 3.8 * nrows), squeeze=False, sharey=True)
    cm = 100.0 * TOLERANCE_RADII
    for ax, (name, table, yaw_tol, rs) in zip(axes.ravel(), panels):
        budgets = sorted({float(r["budget"]) for r in rs})
        for p in planners:
            for j, b in enumerate(budgets):
                cell = [r for r in rs if r["planner"] == p and float(r["budget"]) == b]
                if not cell:
                    continue
                label = planner_label(p)
                if len(budgets) > 1:
                    label += f", {b:g}{_BUDGET_UNIT.get(cell[0].get('budget_unit'), '')}"
                ax.plot(cm, tolerance_curve(cell, TOLERANCE_RADII, yaw_tol, table), color=colours[p],
                        ls=styles[j % len(styles)], lw=1.5, label=f"{label} (n={len(cell)})")
        if table is not None and cm[0] <= 100.0 * table.goal_radius <= cm[-1]:
            ax.axvline(100.0 * table.goal_radius, color="0.45", lw=0.9, ls="--",
                       label=f"goal radius ({100.0 * table.goal_radius:g} cm)")
        title = name
        if yaw_tol is not None:
            title += f" (yaw within {f'{math.degrees(yaw_tol):.1f}'.rstrip('0').rstrip('.')}°)"
        ax.set_title(title, fontsize=10)
        ax.set_xlim(cm[0] - 0.3, cm[-1] + 0.3)  # the paper's 20 cm goal radius stays in sight
        ax.set_ylim(0.0, 1.02)
        ax.set_xlabel("tolerance radius r [cm]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    for row in axes:
        row[0].set_ylabel("fraction of trials ending within r\n(fallen trials: misses)")
    for ax in axes.ravel()[len(panels):]:
        ax.set_visible(False)
    fig.tight_layout()
    return fig


def pick_example(records: list[dict[str, Any]], table: str = "ring", planner: str = "npt") -> dict[str, Any] | None:
    """The trial to draw: on ``table`` by ``planner`` at its largest budget, the best progress;
    falling back to any planner on the table, then to any trial."""
    ok = [r for r in records if not r.get("failed") and r.get("steps", 0) > 0]
    for cands in ([r for r in ok if r["table"] == table and r["planner"] == planner],
                  [r for r in ok if r["table"] == table], ok):
        if cands:
            top = max(r["budget"] for r in cands)
            return max((r for r in cands if r["budget"] == top), key=lambda r: (r["progress"], -r["trial"]))
    return None


def _footprint(record: dict[str, Any]):
    """(width, depth) [m] of the record's block: its object's (an object family), else `BLOCK`;
    for the shape family its outline [n, 2] (`sim.shapes`)."""
    from sim import shapes as sim_shapes

    obj = record.get("object")
    if obj and sim_shapes.is_shape_rows(obj):
        return sim_shapes.row_vertices(obj)
    return (2 * obj[0], 2 * obj[1]) if obj else BLOCK


def _block(ax, pose, size=BLOCK, **kw):
    """The block at ``pose`` [3]: a (width, depth) rectangle, or an outline [n, 2] (a shape)."""
    from matplotlib.patches import Polygon, Rectangle
    from matplotlib.transforms import Affine2D

    if np.ndim(size) == 2:
        rect = Polygon(np.asarray(size), closed=True, **kw)
    else:
        w, h = size
        rect = Rectangle((-w / 2, -h / 2), w, h, **kw)
    rect.set_transform(Affine2D().rotate(pose[2]).translate(pose[0], pose[1]) + ax.transData)
    ax.add_patch(rect)
    return rect


def _push_arrow(ax, pose, angle, offset=0.0, **kw):
    """The push as an arrow ending near the block's edge, along the world angle on the push line:
    through the centre, or offset across it by the commanded ``offset`` [m] (positive to the left
    of the push, as `sim.push`)."""
    d = np.array([math.cos(angle), math.sin(angle)])
    n = np.array([-d[1], d[0]])
    tip = np.asarray(pose[:2]) + offset * n - 0.055 * d
    tail = tip - 0.09 * d
    return ax.annotate("", xy=tip, xytext=tail, arrowprops=dict(arrowstyle="->", lw=1.2, **kw))


def _title(r: dict[str, Any]) -> str:
    end = "reached the goal" if r["goal"] else "fell off" if r["fell"] else "tipped" if r["tipped"] else "out of pushes"
    unit = {"seconds": "s", "paper": " paper-s"}.get(r.get("budget_unit", "seconds"), " sims")
    return (f"{planner_label(r['planner'])}, {r['budget']:g}{unit}/push, trial {r['trial']}: {r['steps']} pushes, "
            f"{end}, progress {100 * r['progress']:.0f}%")


def _table(record: dict[str, Any], table=None):
    """The record's table: ``table`` if given, else the built-in table of that name."""
    from sim.tables import get_table

    return table if table is not None else get_table(record["table"])


def folder_tables(path: str) -> dict[str, Any]:
    """{table name: `sim.tables.Table`} of results folder ``path``'s experiment ({} when its
    config.json or a table file it names cannot be read)."""
    try:
        cfg = ex.ExperimentConfig.from_dict(ex.read_config(path)["experiment"])
    except (TypeError, ValueError):  # FolderError and TableError are ValueErrors
        return {}
    return cfg.tables_by_name


def plot_example(record: dict[str, Any], path: str, table=None) -> None:
    """The block's trajectory on its table (``table``, else the built-in of the record's table
    name) and each push at the pose it was made from."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    _draw_trajectory(ax, record, _table(record, table))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _draw_trajectory(ax, record: dict[str, Any], table, title: str | None = None) -> None:
    """One trial on axes ``ax``: the table, the block at every pose, each push as an arrow."""
    from sim.maps import draw_table

    draw_table(ax, table, _footprint(record))
    poses = np.asarray(record["poses"])
    ax.plot(poses[:, 0], poses[:, 1], "-", color="#b03030", lw=1.2, label="block centre")
    for i, p in enumerate(poses[1:]):
        _block(ax, p, _footprint(record), facecolor="none", edgecolor="#b03030", lw=0.7,
               alpha=0.4 + 0.6 * (i + 1) / len(poses))
    offsets = record.get("offsets") or [0.0] * len(record["actions"])
    for p, a, o in zip(poses, record["actions"], offsets):
        _push_arrow(ax, p, a, o, color="k")
    com = record.get("com")
    if com is not None:  # the hidden COM, in the world, at every pose
        from sim.push import compose

        xy = compose(poses, np.array([com[0], com[1], 0.0]))[:, :2]
        ax.plot(xy[:, 0], xy[:, 1], ".", color="#2060c0", ms=3, label="COM")
    ax.set_title((title or _title(record)) + (f"\nCOM ({1000 * com[0]:.0f}, {1000 * com[1]:.0f}) mm" if com else ""),
                 fontsize=9)
    ax.legend(loc="upper right", fontsize=8)


def plot_trajectories(records: list[dict[str, Any]], titles: list[str], path: str, table=None,
                      ncols: int | None = None) -> None:
    """Trials side by side (e.g. one block under two planners): ``titles`` one per record, in rows
    of ``ncols`` panels (default: one row). ``table``: one table for all, a list of one per record,
    or None (each record's built-in table)."""
    plt = _plt()
    ncols = ncols or len(records)
    nrows = -(-len(records) // ncols)
    tables = table if isinstance(table, (list, tuple)) else [table] * len(records)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 4.6 * nrows), squeeze=False)
    for ax, r, t, tb in zip(axes.ravel(), records, titles, tables):
        _draw_trajectory(ax, r, _table(r, tb), t)
    for ax in axes.ravel()[len(records):]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def animate_episode(record: dict[str, Any], path: str, fps: float = 2.0, table=None) -> None:
    """A GIF of the episode: one frame per pose, the next push drawn as an arrow (``table`` as in
    `plot_example`)."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    from sim.maps import draw_table

    plt = _plt()
    table = _table(record, table)
    poses = np.asarray(record["poses"])
    actions = record["actions"]
    offsets = record.get("offsets") or [0.0] * len(actions)
    fig, ax = plt.subplots(figsize=(5.0, 4.2))
    draw_table(ax, table, _footprint(record))
    ax.set_title(_title(record), fontsize=7)
    (trail,) = ax.plot([], [], "-", color="#b03030", lw=1.0)
    artists: list[Any] = []

    def frame(i):
        for a in artists:
            a.remove()
        artists.clear()
        trail.set_data(poses[: i + 1, 0], poses[: i + 1, 1])
        artists.append(_block(ax, poses[i], _footprint(record), facecolor="#b03030", edgecolor="k", lw=0.8, alpha=0.8))
        if i < len(actions):
            artists.append(_push_arrow(ax, poses[i], actions[i], offsets[i], color="k"))
        artists.append(ax.text(0.02, 0.02, f"push {i}/{len(actions)}", transform=ax.transAxes, fontsize=8))
        return [trail, *artists]

    # one frame per pose; a tipped last push has no pose after it, so its arrow shows on the last frame
    anim = FuncAnimation(fig, frame, frames=len(poses), blit=False)
    anim.save(path, writer=PillowWriter(fps=fps), dpi=90)
    plt.close(fig)


def write_figures(path: str, rows: list[dict[str, Any]], records: list[dict[str, Any]],
                  tables: dict[str, Any] | None = None, paired: list[dict[str, Any]] | None = None) -> list[str]:
    """results.png, paired.png, sims.png (time budgets), tolerance.png, example_plan.png and
    episode.gif in folder ``path``; returns the files written. ``tables`` maps the records' table names to tables (default: the folder's
    `folder_tables`); ``paired`` is the records' `paired_differences` (computed when None)."""
    written = []
    if tables is None:
        tables = folder_tables(path)
    if any(r["progress_mean"] is not None for r in rows):
        plot_results(rows, os.path.join(path, "results.png"), records)
        written.append("results.png")
    if plot_paired(ex.paired_differences(records) if paired is None else paired, os.path.join(path, "paired.png")):
        written.append("paired.png")
    if plot_sims(records, os.path.join(path, "sims.png")):
        written.append("sims.png")
    if plot_tolerance(records, os.path.join(path, "tolerance.png"), tables):
        written.append("tolerance.png")
    example = pick_example(records)
    if example is not None:
        table = tables.get(example["table"])
        plot_example(example, os.path.join(path, "example_plan.png"), table)
        animate_episode(example, os.path.join(path, "episode.gif"), table=table)
        written += ["example_plan.png", "episode.gif"]
    return written


def _throughput_section(path: str) -> list[str]:
    """throughput.json as a table when it is a list of flat rows (or has one under "rows"), else JSON."""
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        return [f"(throughput.json unreadable: {e})", ""]
    rows = doc.get("rows") if isinstance(doc, dict) else doc
    if isinstance(rows, list) and rows and all(isinstance(r, dict) for r in rows):
        cols = list(dict.fromkeys(k for r in rows for k, v in r.items() if not isinstance(v, (dict, list))))
        out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for r in rows:
            out.append("| " + " | ".join(_cell(r.get(c)) for c in cols) + " |")
        return out + [""]
    return ["```json", json.dumps(doc, indent=2)[:20000], "```", ""]


def _cell(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "" if v is None else str(v)


def paired_verdicts(paired: list[dict[str, Any]]) -> list[str]:
    """One markdown line per `npdpw.experiment.paired_differences` row: which planner makes more
    progress on the same blocks, or "undecided" when the 95% interval contains 0."""
    out = []
    for r in paired:
        unit = {"seconds": "s", "paper": " paper-s"}.get(r["budget_unit"], " sims")
        ci = "" if r["progress_lo"] is None else f" [{r['progress_lo']:+.1f}, {r['progress_hi']:+.1f}]"
        diff = "no pairs" if r["progress_diff"] is None else f"{r['progress_diff']:+.1f} pp{ci}, {r['pairs']} pairs"
        out.append(f"- {r['table']}, {r['budget']:g}{unit}: {r['planner_a']} vs {r['planner_b']}: "
                   f"**{r['verdict']}** (progress {diff})")
    return out


def write_report(path: str, figures: bool = True) -> str:
    """Assemble results folder ``path`` into ``path``/report.md (figures redrawn from its results).

    Raises `npdpw.experiment.FolderError` when the folder is not a readable results folder.
    """
    doc = ex.read_config(path)
    records = list(ex.latest_by_trial(ex.read_records(path)).values())
    try:
        cfg = ex.ExperimentConfig.from_dict(doc["experiment"])
    except (TypeError, ValueError) as e:
        raise ex.FolderError(f"{path}/{ex.CONFIG} has an unreadable experiment ({e})") from None
    rows = ex.summarize(records, cfg)
    paired = ex.paired_differences(records, cfg)
    claim = ex.claim_verdicts(records, cfg, paired=paired)
    ex.write_summary(path, rows, paired, claim)
    made = write_figures(path, rows, records, cfg.tables_by_name, paired) if figures else []
    e = doc["experiment"]
    n_failed = sum(1 for r in records if r.get("failed"))
    names = [n if n == t else f"{n} ({t})" for n, t in zip(cfg.table_names, cfg.tables)]
    lines = [
        "# Closed-loop pushing results", "",
        f"Tables {', '.join(names)}; planners {', '.join(planner_label(p) for p in e['planners'])}; "
        f"budgets {', '.join(f'{b:g}' for b in e['budgets'])} {e['budget_unit']} per push; {e['trials']} trials each "
        f"(seed {e['seed']}, at most {e['max_steps']} pushes, world {e['engine']}, checkpoint `{e['checkpoint']}` "
        f"{doc.get('checkpoint_fingerprint', '')}).",
        f"{len(records)} of {len(cfg.specs())} trials recorded" + (f", {n_failed} crashed." if n_failed else "."), "",
        "Progress: percent of the start-to-goal distance covered at the end of the trial (a fallen block where it",
        "fell), mean ± standard error over trials. Every planner faces the same blocks (COM and world noise",
        "derive from seed, table and trial index). A push that tips the block ends the trial (tipped).", "",
        ex.summary_markdown(rows),
    ]
    if claim:
        lines += [ex.claim_markdown(claim)]
    if "paired.png" in made:
        lines += ["![paired differences](paired.png)", ""]
    if paired:
        lines += [ex.paired_markdown(paired),
                  "Verdicts on progress (A better: the interval lies above 0; B better: below 0):", "",
                  *paired_verdicts(paired), ""]
    if "results.png" in made:
        lines += ["## Progress vs budget", "", "![results](results.png)", ""]
    if "tolerance.png" in made:
        lines += ["## Final error vs tolerance", "",
                  "The fraction of each planner's trials that end within r of the goal centre (and, for a pose goal, "
                  "with the yaw within the table's tolerance), fallen trials counting as misses. The planners aimed "
                  "at the table's own goal and a trial ends on reaching it, so below the goal radius (dashed) this is "
                  "where they stopped, not what they would reach if asked for r. The summary's last columns give the "
                  "medians.", "",
                  "![tolerance](tolerance.png)", ""]
    if "example_plan.png" in made:
        lines += ["## Example plan", "", "![example plan](example_plan.png)", "", "![episode](episode.gif)", ""]
    if os.path.exists(os.path.join(path, "context.png")):
        lines += ["## Prediction error vs context pushes", "", "![context](context.png)", ""]
    if os.path.exists(os.path.join(path, "throughput.json")):
        lines += ["## Planner throughput", ""] + _throughput_section(os.path.join(path, "throughput.json"))
    out = os.path.join(path, "report.md")
    with open(out, "w") as f:
        f.write("\n".join(lines))
    return out
