"""What a user reads to choose a tolerance (issue 45 item 4): the summary's median final errors and
pushes to the goal, and tolerance.png's fraction of trials within r. Hand-made records, no
simulation: new ones carry ``final_error_mm`` / ``final_yaw_error_deg`` / ``goal_push``, old ones
only ``final_pose`` (and ``yaw_error`` [rad]), from which the errors are derived."""

import csv
import json
import math

import numpy as np
import pytest

from npdpw import experiment as ex
from npdpw.analysis import report
from npdpw.experiment.summary import trial_errors
from sim.tables import get_table

STRIP, RING_POSE = get_table("strip"), get_table("ring_pose")  # goals (0.75, 0) r 0.2; (0.35, 0.6062) r 0.1, 15 deg


def _rec(table, planner, trial, budget=1.0, goal=False, fell=False, steps=5, **fields):
    return {"table": table, "planner": planner, "budget": budget, "budget_unit": "seconds", "trial": trial,
            "failed": False, "progress": 0.5, "goal": goal, "fell": fell, "tipped": False, "steps": steps,
            "simulations": [100] * steps, "plan_time": [0.1] * steps, "wall_time": [0.2] * steps, **fields}


def _records():
    gx, gy = RING_POSE.goal
    return [
        # strip, npt at 1 s: errors 30, 120, 50 (old: derived), 400 mm (fell); goal at push 4 and 6 (old: steps)
        _rec("strip", "npt", 0, goal=True, steps=4, final_error_mm=30.0, goal_push=4, final_pose=[0.72, 0.0, 0.0]),
        _rec("strip", "npt", 1, steps=10, final_error_mm=120.0, goal_push=None),
        _rec("strip", "npt", 2, goal=True, steps=6, final_pose=[0.72, 0.04, 0.1]),  # old: |(-0.03, 0.04)| = 50 mm
        _rec("strip", "npt", 3, fell=True, steps=3, final_error_mm=400.0, goal_push=None),
        {"table": "strip", "planner": "npt", "budget": 1.0, "trial": 4, "failed": True, "error": "x", "attempts": 2},
        _rec("strip", "greedy", 0, goal=True, steps=2, final_error_mm=15.0, goal_push=2),
        # ring_pose, npt at 1 s: (40 mm, 10 deg) goal; (60 mm, 30 deg) yaw out; old (80 mm, 0.1 rad) goal
        _rec("ring_pose", "npt", 0, goal=True, steps=3, final_error_mm=40.0, final_yaw_error_deg=10.0, goal_push=3),
        _rec("ring_pose", "npt", 1, steps=10, final_error_mm=60.0, final_yaw_error_deg=30.0, goal_push=None),
        _rec("ring_pose", "npt", 2, goal=True, steps=7, final_pose=[gx, gy + 0.08, 0.9], yaw_error=0.1),
        # ring_pose, npt at 5 s: a second budget on that table
        _rec("ring_pose", "npt", 0, budget=5.0, goal=True, steps=2, final_error_mm=20.0, final_yaw_error_deg=2.0,
             goal_push=2),
    ]


def test_trial_errors_read_new_records_and_derive_old_ones():
    recs = _records()
    assert trial_errors(recs[0]) == (30.0, None, 4)  # the record's own fields win over final_pose
    assert trial_errors(recs[2], STRIP) == (pytest.approx(50.0), None, 6)
    assert trial_errors(recs[2]) == (None, None, 6)  # no table: no position error
    err, yaw, push = trial_errors(recs[8], RING_POSE)
    assert err == pytest.approx(80.0) and yaw == pytest.approx(math.degrees(0.1), abs=1e-3) and push == 7


def test_summary_rows_carry_the_median_errors_and_goal_push(tmp_path):
    rows = ex.summarize(_records())
    by = {(r["table"], r["planner"], r["budget"]): r for r in rows}
    strip = by[("strip", "npt", 1.0)]
    assert strip["trials"] == 4 and strip["crashed"] == 1
    assert strip["median_error_mm"] == pytest.approx((50 + 120) / 2)  # of 30, 50, 120, 400 (the fallen one too)
    assert strip["median_yaw_error_deg"] is None  # a position goal
    assert strip["median_goal_push"] == pytest.approx(5.0)  # of 4 and 6 (the old record's steps)
    greedy = by[("strip", "greedy", 1.0)]
    assert (greedy["median_error_mm"], greedy["median_goal_push"]) == (15.0, 2.0)
    ring = by[("ring_pose", "npt", 1.0)]
    assert ring["median_error_mm"] == pytest.approx(60.0)  # of 40, 60, 80 (derived)
    assert ring["median_yaw_error_deg"] == pytest.approx(10.0)  # of 10, 30, 5.73 (0.1 rad)
    assert ring["median_goal_push"] == pytest.approx(5.0)  # of 3 and 7
    assert by[("ring_pose", "npt", 5.0)]["median_goal_push"] == 2.0

    # a table that cannot be resolved leaves the derived error None; no goal reached: no goal push
    lost, = ex.summarize([_rec("nowhere", "npt", 0, final_pose=[0.0, 0.0, 0.0])])
    assert lost["median_error_mm"] is None and lost["median_yaw_error_deg"] is None and lost["median_goal_push"] is None
    # a config's tables resolve names that are not built-ins (a table file's)
    path = tmp_path / "mystrip.json"
    path.write_text(json.dumps({**STRIP.to_dict(), "name": "mystrip"}))
    cfg = ex.ExperimentConfig(tables=(str(path),), planners=("npt",), budgets=(1.0,), trials=1, engine="mujoco")
    old = [_rec("mystrip", "npt", 0, final_pose=[0.75, 0.07, 0.0])]
    assert ex.summarize(old)[0]["median_error_mm"] is None
    assert ex.summarize(old, cfg)[0]["median_error_mm"] == pytest.approx(70.0)

    md = ex.summary_markdown(rows)
    assert "| crashed | median error mm | median yaw error ° | median pushes to goal |" in md
    assert "| 1 | 85 | - | 5 |" in md and "| 0 | 60 | 10.0 | 5 |" in md
    ex.write_summary(str(tmp_path), rows)
    got = list(csv.DictReader(open(tmp_path / "summary.csv")))
    assert float(got[0]["median_error_mm"]) == pytest.approx(85.0) and got[0]["median_yaw_error_deg"] == ""
    assert float(got[-2]["median_yaw_error_deg"]) == pytest.approx(10.0)


def test_tolerance_curve_counts_trials_within_r():
    recs = _records()
    strip = [r for r in recs if r["table"] == "strip" and r["planner"] == "npt"]  # 4 finished, 1 failed
    radii = np.array([0.02, 0.03, 0.05, 0.10, 0.20])
    # 30 mm from r = 3 cm, 50 mm (old) from 5 cm, 120 mm from 20 cm; the fallen one never: of 4
    np.testing.assert_array_equal(report.tolerance_curve(strip, radii, None, STRIP), [0, 0.25, 0.5, 0.5, 0.75])
    np.testing.assert_array_equal(report.tolerance_curve(strip, radii), [0, 0.25, 0.25, 0.25, 0.5])  # old: a miss

    ring = [r for r in recs if r["table"] == "ring_pose" and r["budget"] == 1.0]
    radii = np.array([0.03, 0.04, 0.06, 0.08, 0.20])
    # within 15 deg: (40 mm, 10 deg) and (80 mm, 5.7 deg); (60 mm, 30 deg) never
    np.testing.assert_allclose(report.tolerance_curve(ring, radii, RING_POSE.yaw_tolerance, RING_POSE),
                               [0, 1 / 3, 1 / 3, 2 / 3, 2 / 3], rtol=0, atol=1e-15)
    np.testing.assert_allclose(report.tolerance_curve(ring, radii, None, RING_POSE), [0, 1 / 3, 2 / 3, 1, 1],
                               rtol=0, atol=1e-15)  # position only
    assert np.isnan(report.tolerance_curve(recs[4:5], radii)).all()  # only a crashed trial


def test_tolerance_figure_one_panel_per_table_one_curve_per_planner_and_budget(tmp_path):
    recs = _records()
    fig = report.tolerance_figure(recs)
    strip_ax, ring_ax = [ax for ax in fig.axes if ax.get_visible()]
    assert strip_ax.get_title() == "strip" and ring_ax.get_title() == "ring_pose (yaw within 15°)"
    curves = {ln.get_label(): ln for ln in strip_ax.get_lines()}
    assert set(curves) == {"NPT-DPW (n=4)", "greedy (PNP) (n=1)", "goal radius (20 cm)"}  # one budget: per planner
    x = curves["NPT-DPW (n=4)"].get_xdata()
    assert x[0] == pytest.approx(1.0) and x[-1] == pytest.approx(20.0)  # r in cm
    i = {r: int(np.argmin(np.abs(x - r))) for r in (2.9, 3.0, 5.0, 11.9, 12.0, 20.0)}
    y = curves["NPT-DPW (n=4)"].get_ydata()
    assert [y[i[r]] for r in (2.9, 3.0, 5.0, 11.9, 12.0, 20.0)] == [0, 0.25, 0.5, 0.5, 0.75, 0.75]
    curves = {ln.get_label(): ln for ln in ring_ax.get_lines()}
    assert set(curves) == {"NPT-DPW, 1 s (n=3)", "NPT-DPW, 5 s (n=1)", "goal radius (10 cm)"}  # two budgets
    y = curves["NPT-DPW, 1 s (n=3)"].get_ydata()
    assert (y[i[3.0]], y[i[5.0]], y[i[20.0]]) == (0, pytest.approx(1 / 3), pytest.approx(2 / 3))
    report._plt().close(fig)

    path = tmp_path / "tolerance.png"
    assert report.plot_tolerance(recs, str(path))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_usable_records_no_figure(tmp_path):
    path = tmp_path / "tolerance.png"
    crashed = {"table": "strip", "planner": "npt", "budget": 1.0, "trial": 0, "failed": True}
    unknown = _rec("nowhere", "npt", 0, final_pose=[0.0, 0.0, 0.0])  # no table: no error
    old_progress_only = _rec("strip", "npt", 1)  # neither final_error_mm nor final_pose
    assert not report.plot_tolerance([], str(path))
    assert not report.plot_tolerance([crashed, unknown, old_progress_only], str(path))
    assert not path.exists()
