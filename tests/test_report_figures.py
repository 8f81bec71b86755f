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
