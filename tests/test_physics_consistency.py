"""benchmarks/bench_physics_consistency.py (issue 18, item 4): the inertia bound, the physically
possible inertias it builds and the fall re-judging, checked fast (no push is simulated)."""

from __future__ import annotations

import math
import os
import sys

import mujoco
import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import bench_physics_consistency as bpc  # noqa: E402
from sim import model as sim_model  # noqa: E402
from sim.config import SimConfig  # noqa: E402
from sim.tables import strip_table  # noqa: E402

CFG = SimConfig()
HALF = np.asarray(CFG.block.half)


def test_uniform_inertia_is_possible_up_to_h_sqrt_two_thirds_on_each_axis():
    assert bpc.exact_bound(0.05) == pytest.approx(0.05 * math.sqrt(2 / 3))
    var = bpc.uniform_variances(HALF)
    # the covariance the uniform box's inertia implies is the uniform box's, whatever the COM
    np.testing.assert_allclose(np.diag(bpc.variances_from_inertia(sim_model.block_inertia(CFG), CFG.block.mass)), var)
    for c, ok in ((0.040, True), (0.042, False)):
        for com in ((c, 0.0, 0.0), (c, c, 0.0)):
            assert bpc.lp_feasible(HALF, com, var, n=11) is ok
            assert bool(np.all(bpc.bd_margin(sim_model.block_inertia(CFG), CFG.block.mass, HALF, com) >= 0)) is ok
    # the "about 45 mm" is the bound of I_yy alone (the z variance "compensating")
    assert bpc.relaxed_bounds(HALF)["axis"] == pytest.approx(math.sqrt(2 * (0.05 ** 2 + 0.025 ** 2) / 3))
    assert bpc.com_violates([[0.041, 0.0], [0.0, -0.041], [0.04, 0.04]], HALF[:2]).tolist() == [True, True, False]


@pytest.mark.parametrize("com", [(0.045, 0.0), (0.048, 0.0), (0.045, 0.045), (0.03, -0.01)])
def test_the_built_inertias_are_possible_and_compile_as_given(com):
    c3 = (com[0], com[1], sim_model.COM_Z)
    for inertia in (bpc.inertia_nearest(CFG, com), bpc.inertia_cube(CFG, com, 0.003)):
        assert np.all(bpc.bd_margin(inertia, CFG.block.mass, HALF, c3) >= -1e-12)
        m = mujoco.MjModel.from_xml_string(bpc.mjcf_with_inertia(CFG, com, inertia))
        b = sim_model.block_body_id(m)
        np.testing.assert_allclose(m.body_ipos[b], c3, atol=1e-12)
        np.testing.assert_allclose(np.sort(m.body_inertia[b]), np.sort(np.linalg.eigvalsh(inertia)), rtol=1e-6)
    w, p = bpc.cube_weight(CFG, com, 0.003)
    np.testing.assert_allclose(w * p[:2], com)
    assert np.all(np.abs(p[:2]) <= HALF[:2] - 0.0015 + 1e-12)
    if max(abs(v) for v in com) < bpc.exact_bound(HALF[0]):
        np.testing.assert_allclose(bpc.inertia_nearest(CFG, com), np.diag(sim_model.block_inertia(CFG)))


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
