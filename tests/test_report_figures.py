"""Trajectory figures draw each push where it was made: on its line, offset across by the
commanded contact offset (issue 20), with the hidden COM marked at every pose."""

import math

import numpy as np
import pytest

from npdpw.analysis import report


def _record(offsets=None, trial=0):
    poses = [[-0.9, 0.0, 0.0], [-0.85, 0.01, 0.3], [-0.8, 0.02, 0.5]]
    r = {"table": "strip", "planner": "oracle", "trial": trial, "budget": 1000, "budget_unit": "simulations",
         "steps": 2, "goal": False, "fell": False, "tipped": False, "progress": 0.1, "poses": poses,
         "actions": [0.0, 0.5], "com": [0.04, -0.03]}
    if offsets is not None:
        r["offsets"] = offsets
    return r


def test_a_push_arrow_ends_on_its_offset_line():
    plt = report._plt()
    fig, ax = plt.subplots()
    pose, angle = np.array([0.1, -0.2, 0.7]), 0.5
    d, n = np.array([math.cos(angle), math.sin(angle)]), np.array([-math.sin(angle), math.cos(angle)])
    centre = report._push_arrow(ax, pose, angle)
    left = report._push_arrow(ax, pose, angle, 0.02)  # positive: to the left of the push, as sim.push
    np.testing.assert_allclose(centre.xy, pose[:2] - 0.055 * d)
    np.testing.assert_allclose(np.subtract(left.xy, centre.xy), 0.02 * n, atol=1e-12)
    np.testing.assert_allclose(np.subtract(left.xyann, centre.xyann), 0.02 * n, atol=1e-12)
    plt.close(fig)


@pytest.mark.parametrize("offsets", [None, [0.01, -0.02]])
def test_trajectory_panels_in_rows(tmp_path, offsets):
    """Three records in rows of two: the fourth panel is hidden; angle-only records (no
    ``offsets``) draw through the centre; the COM is plotted at every pose."""
    path = str(tmp_path / "t.png")
    recs = [_record(offsets, trial=i) for i in range(3)]
    report.plot_trajectories(recs, ["a", "b", "c"], path, ncols=2)
    with open(path, "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    plt = report._plt()
    fig, ax = plt.subplots()
    report._draw_trajectory(ax, recs[0], report._table(recs[0]), "t")
    com = [line for line in ax.get_lines() if line.get_label() == "COM"][0]
    poses = np.asarray(recs[0]["poses"])
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    np.testing.assert_allclose(com.get_xdata(), poses[:, 0] + 0.04 * c + 0.03 * s)
    np.testing.assert_allclose(com.get_ydata(), poses[:, 1] + 0.04 * s - 0.03 * c)
    plt.close(fig)


def _trial(table, planner, budget, trial, progress, goal=False, fell=False):
    return {"table": table, "planner": planner, "budget": budget, "budget_unit": "paper", "trial": trial,
            "failed": False, "steps": 3, "progress": progress, "goal": goal, "fell": fell, "tipped": False,
            "plan_time": [0.1] * 3, "wall_time": [0.1] * 3, "simulations": [100] * 3, "tree": []}


def test_results_figure_shows_every_block_and_every_planner_beside_its_rates():
    """Issue 35: each block a dot (filled goal, x fell, open neither) in its planner's own slot, the
    planner's mean as a bar, and goal / fall rates below; two planners with the same blocks stay apart."""
    from npdpw import experiment as ex

    recs = []
    for t in ("strip", "ring"):
        for p in ("npt", "greedy", "pft30"):  # npt and greedy get the same outcomes: one would hide the other
            for b in (1.0, 5.0):
                for i in range(4):
                    recs.append(_trial(t, p, b, i, 0.9 if i < 2 else (-0.2 if i == 2 else 0.4),
                                       goal=i < 2, fell=i == 2))
    rows = ex.summarize(recs, None)
    fig = report.results_figure(rows, recs)
    top, rates = fig.axes[0], fig.axes[2]  # strip's progress and rates panels (column 0)
    dots = [ln for ln in top.get_lines() if ln.get_linestyle() == "None"]
    assert len(dots) == 3 * 2 * 4  # every block of the table, one dot each
    xs = {}
    for ln in dots:
        xs.setdefault(ln.get_color(), []).append(float(ln.get_xdata()[0]))
    assert len(xs) == 3
    first = [[x for x in v if x < 0.5] for v in xs.values()]  # the budget-1 slot, per planner
    spans = sorted((min(v), max(v)) for v in first)
    assert all(a[1] < b[0] for a, b in zip(spans, spans[1:])), "planners' dots overlap"
    assert {ln.get_marker() for ln in dots} == {"o", "x"}
    assert sum(ln.get_markerfacecolor() == "none" for ln in dots) == 3 * 2  # the "neither" blocks
    heights = sorted(round(p.get_height()) for p in rates.patches)
    assert heights == [-25] * 6 + [50] * 6  # fall 1 in 4 down, goal 2 in 4 up, per planner and budget
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    assert {"NPT-DPW", "greedy (PNP)", "PFT-DPW (30)", "reached the goal", "fell", "neither"} <= set(labels)
    report._plt().close(fig)
