"""benchmarks/bench_physics_consistency.py (issue 18, item 4): the fall re-judging, checked fast (no
push is simulated). The inertia bound and the inertias it builds are `sim.inertia`, tested in
tests/test_inertia.py."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import bench_physics_consistency as bpc  # noqa: E402
from sim.tables import strip_table  # noqa: E402


def _record(poses, com, fell, goal, tipped=False):
    return {"poses": [list(p) for p in poses], "com": list(com), "fell": fell, "goal": goal, "tipped": tipped,
            "steps": len(poses) - 1 + int(tipped), "seed": 0, "table": "strip", "trial": 0}


def test_rejudge_by_the_com_ends_a_trial_where_the_com_leaves_the_table():
    t = strip_table()  # the strip is |y| <= 0.15 for x in [-0.5, 1.0]
    com_out = (0.0, 0.04)  # yaw 0: the COM 40 mm towards +y
    poses = [(-0.75, 0.0, 0.0), (-0.2, 0.0, 0.0), (0.0, 0.13, 0.0), (0.2, 0.16, 0.0)]
    rec = _record(poses, com_out, fell=True, goal=False)
    same = bpc.rejudge(rec, t, "centre", 30)
    assert (same["end_step"], same["fell"], same["goal"]) == (3, True, False)
    new = bpc.rejudge(rec, t, "com", 30)  # its COM is at y = 0.17 after push 2
    assert (new["end_step"], new["fell"], new["censored"]) == (2, True, False)
    assert new["progress"] == pytest.approx(float(t.progress(np.array([0.0, 0.13]))))
    assert bpc._classify(rec, new) == "ends earlier: fell"
    # the COM towards the table: the centre left but the block rests; the trial would have gone on
    rec = _record(poses, (0.0, -0.04), fell=True, goal=False)
    new = bpc.rejudge(rec, t, "com", 30)
    assert new["censored"] and not new["fell"] and bpc._classify(rec, new) == "fell -> would go on"
    # a COM that leaves only inside a push (a replayed path) ends the trial there
    rec = _record(poses[:3], (0.0, 0.0), fell=False, goal=False)
    path = np.array([[-0.2, 0.0], [-0.1, 0.2], [0.0, 0.13]])
    new = bpc.rejudge(rec, t, "com", 2, mid={1: {"com": path, "centre": path}})
    assert (new["end_step"], new["fell"], new["mid_push"]) == (2, True, True)
    assert new["progress"] == pytest.approx(float(t.progress(path[1])))


def test_the_centre_rule_reproduces_a_committed_sweep():
    res = bpc.rejudge_folder(os.path.join(ROOT, "docs", "paper_1s_seed0"))  # raises where it does not
    assert res["summary"]["trials"] == 270 and len(res["end_pose"]) == len(res["records"])
