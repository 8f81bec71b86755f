"""sim/falls.py (issue 18, item 4): a recorded trial re-judged by its COM or centre, the pushes near
an edge, and a push's path at every physics step (`Table.edge_distance` with them)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim import falls
from sim import push as push_lib
from sim.config import SimConfig
from sim.tables import strip_table


def _record(poses, com, fell, goal, tipped=False):
    return {"poses": [list(p) for p in poses], "com": list(com), "fell": fell, "goal": goal, "tipped": tipped,
            "steps": len(poses) - 1 + int(tipped), "seed": 0, "table": "strip", "trial": 0}


def test_rejudge_by_the_com_ends_a_trial_where_the_com_leaves_the_table():
    t = strip_table()  # the strip is |y| <= 0.15 for x in [-0.5, 1.0]
    com_out = (0.0, 0.04)  # yaw 0: the COM 40 mm towards +y
    poses = [(-0.75, 0.0, 0.0), (-0.2, 0.0, 0.0), (0.0, 0.13, 0.0), (0.2, 0.16, 0.0)]
    rec = _record(poses, com_out, fell=True, goal=False)
    same = falls.rejudge(rec, t, "centre", 30)
    assert (same["end_step"], same["fell"], same["goal"]) == (3, True, False)
    new = falls.rejudge(rec, t, "com", 30)  # its COM is at y = 0.17 after push 2
    assert (new["end_step"], new["fell"], new["censored"]) == (2, True, False)
    assert new["progress"] == pytest.approx(float(t.progress(np.array([0.0, 0.13]))))
    assert falls.change_kind(rec, new) == "ends earlier: fell"
    # the COM towards the table: the centre left but the block rests; the trial would have gone on
    rec = _record(poses, (0.0, -0.04), fell=True, goal=False)
    new = falls.rejudge(rec, t, "com", 30)
    assert new["censored"] and not new["fell"] and falls.change_kind(rec, new) == "fell -> would go on"
    # a COM that leaves only inside a push (a replayed path) ends the trial there
    rec = _record(poses[:3], (0.0, 0.0), fell=False, goal=False)
    path = np.array([[-0.2, 0.0], [-0.1, 0.2], [0.0, 0.13]])
    new = falls.rejudge(rec, t, "com", 2, mid={1: {"com": path, "centre": path}})
    assert (new["end_step"], new["fell"], new["mid_push"]) == (2, True, True)
    assert new["progress"] == pytest.approx(float(t.progress(path[1])))


def test_the_com_is_composed_onto_the_pose():
    poses = np.array([[0.1, 0.2, 0.0], [0.1, 0.2, math.pi / 2], [0.0, 0.0, math.pi]])
    np.testing.assert_allclose(falls.com_world(poses, (0.04, 0.01)),
                               [[0.14, 0.21], [0.09, 0.24], [-0.04, -0.01]], atol=1e-15)
    assert falls.com_world(np.zeros((4, 5, 3)), (0.01, 0.0)).shape == (4, 5, 2)


def test_edge_distance_and_the_pushes_near_an_edge():
    t = strip_table()  # pad x in [-1.05, -0.45], |y| <= 0.3; strip x in [-0.5, 1.0], |y| <= 0.15
    d = t.edge_distance(np.array([[[0.0, 0.0], [0.5, 0.1]], [[0.95, 0.0], [0.0, 0.2]]]))
    np.testing.assert_allclose(d, [[0.15, 0.05], [0.05, 0.05]], atol=1e-12)
    # the centre goes along the strip's middle; its COM, 40 mm to the left, is 20 mm from the edge
    # at the second pose: the end of push 1 and the start of push 2
    poses = [(0.0, 0.0, 0.0), (0.1, 0.05, 0.0), (0.2, 0.09, 0.0), (0.3, 0.05, 0.0)]
    rec = _record(poses, (0.0, 0.0), fell=False, goal=False)
    assert falls.near_edge_pushes(rec, t, 0.03) == []
    rec["com"] = [0.0, 0.04]
    assert falls.near_edge_pushes(rec, t, 0.03) == [1, 2] and falls.near_edge_pushes(rec, t, 0.015) == []
    assert falls.near_edge_pushes(_record(poses[:1], (0.0, 0.0), False, False), t, 1.0) == []


def test_chord_deviation():
    assert falls.chord_deviation(np.array([[0.0, 0.0], [0.5, 0.1], [1.0, 0.0]])) == pytest.approx(0.1)
    assert falls.chord_deviation(np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 0.0]])) == pytest.approx(1.0)
    assert falls.chord_deviation(np.zeros((3, 2))) == 0.0


def test_a_recorded_push_ends_where_the_engine_says():
    cfg = SimConfig()
    eng = falls.recording_engine(cfg)
    try:
        start = np.array([[0.3, -0.1, 0.4], [0.0, 0.0, 0.0]])
        angles = np.array([0.4, 2.0])
        coms = np.array([[0.02, -0.01], [-0.03, 0.0]])
        res, world = falls.push_paths(eng, start, angles, coms, push_lib.zero_noise(2))
        assert world.shape == (2, cfg.n_steps + 1, 3) and bool(np.all(res.valid))
        np.testing.assert_array_equal(world[:, 0], start)
        np.testing.assert_allclose(world[:, -1, :2], np.asarray(res.pose)[:, :2], atol=1e-12)
        np.testing.assert_allclose(np.cos(world[:, -1, 2] - np.asarray(res.pose)[:, 2]), 1.0, atol=1e-12)
        # the engine's own push, unrecorded, is the same
        with push_lib.CEngine(cfg, nthread=1) as plain:
            np.testing.assert_array_equal(plain.push(start, angles, coms, push_lib.zero_noise(2)).pose, res.pose)
    finally:
        eng.close()
