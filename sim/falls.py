"""Falls judged by the block's COM or its centre: a recorded trial re-judged, and a push's path at
every physics step.

The world's table is an infinite plane: nothing tips at an edge, so where a block falls is a rule
applied to a point of the block. Before issue 18 the rule was the geometric centre leaving the
table polygon; since, the COM's world position (`com_world`; the world's test is
`npdpw.experiment.support_point`). `rejudge` re-judges a trial's recorded true poses with either
rule; `near_edge_pushes` picks the pushes whose COM passes near an edge, and a
`recording_engine`'s `push_paths` re-simulates them with the pose at every physics step, so a COM
that leaves the table inside a push is seen.

A trial record here is plain data with the fields `npdpw.experiment.run_trial` writes: poses
[n + 1, 3] (the start pose first, then the true pose after each push), com [2] (block frame),
steps, fell, goal, tipped (sim imports nothing of npdpw). Poses are (x, y, yaw) [m, m, rad].

Used by `npdpw.experiment.rejudge` (the committed folders re-judged) and
`benchmarks/bench_physics_consistency.py` part c; tested in tests/test_falls.py.
"""

from __future__ import annotations

import numpy as np

from sim.config import SimConfig


def com_world(poses, com) -> np.ndarray:
    """[..., 2] world position of the block-frame COM [2] at poses [..., 3] (`sim.push.compose`)."""
    from sim.push import compose

    c = np.asarray(com, np.float64)
    return np.asarray(compose(np.asarray(poses, np.float64), np.array([c[0], c[1], 0.0])), np.float64)[..., :2]


def chord_deviation(path) -> float:
    """Largest distance [m] of a path [T, 2] from the segment between its ends."""
    a, b = path[0], path[-1]
    e = b - a
    t = np.clip((path - a) @ e / max(float(e @ e), 1e-18), 0.0, 1.0)
    return float(np.max(np.linalg.norm(path - (a + t[:, None] * e), axis=1)))


def near_edge_pushes(record: dict, table, margin: float) -> list[int]:
    """Pushes k (pose k to pose k + 1) whose COM chord (start COM to end COM, 11 points) comes
    within `margin` [m] of a table edge (`Table.edge_distance`): the pushes worth re-simulating
    step by step (`push_paths`)."""
    poses = np.asarray(record["poses"], np.float64)
    if len(poses) < 2:
        return []
    c = com_world(poses, record["com"])
    s = np.linspace(0.0, 1.0, 11)
    pts = c[:-1, None] + (c[1:, None] - c[:-1, None]) * s[None, :, None]  # [n, 11, 2]
    d = table.edge_distance(pts).min(1)
    return [int(k) for k in np.flatnonzero(d < margin)]


def rejudge(record: dict, table, rule: str, max_steps: int, mid: dict | None = None) -> dict:
    """The trial's end, judged on its recorded true poses with the fall test on `rule`'s point:
    "centre" (the geometric centre: `run_trial`'s test before issue 18, reproduces such a record)
    or "com" (the COM's world position, `com_world`). A block is on the table where that point is;
    it reached the goal where its centre is within the goal radius and it is on the table.

    `mid` (rule "com"): per push k, the COM and centre world paths [T + 1, 2] at every physics step
    of that push (`push_paths`): a COM that leaves the table at any step ends the trial there,
    scored where the centre was at that step. Without it (or for pushes not in it) the test sees
    the poses after each push only: approximate, as a COM that crosses the edge and comes back
    within one push is missed, and one that leaves is scored where the push ended.

    Returns end_step (pushes), fell, goal, progress (at the centre, as `run_trial`), censored: the
    rule does not end the trial where the record ended by a fall or the goal, so the trial would
    have gone on and its true end is unknown (its progress is left as at the recorded end), and
    mid_push: the end was found inside a push.
    """
    poses = np.asarray(record["poses"], np.float64)  # [n + 1, 3], the start pose first
    after = poses[1:]
    n = len(after)
    mid = mid or {}
    for k in range(n):
        centre = after[k, :2]
        pt = centre if rule == "centre" else com_world(after[k], record["com"]) if rule == "com" else None
        if pt is None:
            raise ValueError(rule)
        if rule == "com" and k in mid:
            off = ~np.asarray(table.on_table(mid[k]["com"]), bool)
            if off.any():
                t = int(np.argmax(off))
                return {"end_step": k + 1, "fell": True, "goal": False, "censored": False,
                        "progress": float(table.progress(mid[k]["centre"][t])), "mid_push": t < len(off) - 1}
        on = bool(table.on_table(pt))
        goal = on and bool(table.goal_distance(centre) <= table.goal_radius)
        if not on or goal:
            return {"end_step": k + 1, "fell": not on, "goal": goal, "censored": False,
                    "progress": float(table.progress(centre)), "mid_push": False}
    ended_by_rule = (record["fell"] or record["goal"]) and not record["tipped"]
    return {"end_step": n + int(record["tipped"]), "fell": False, "goal": False,
            "progress": float(table.progress(poses[-1, :2])), "censored": bool(ended_by_rule and n < max_steps),
            "mid_push": False}


def change_kind(record: dict, new: dict) -> str:
    """How a re-judged end `new` (`rejudge`) differs from the record's: "unchanged", "ends earlier:
    fell" / "ends earlier: goal", "fell -> would go on" / "goal -> would go on" (censored), or
    "<before> -> <after>" among fell, goal and neither."""
    if new["censored"]:
        return "fell -> would go on" if record["fell"] else "goal -> would go on"
    if new["end_step"] < record["steps"]:
        return "ends earlier: fell" if new["fell"] else "ends earlier: goal"
    if (new["fell"], new["goal"]) != (record["fell"], record["goal"]):
        a = "fell" if record["fell"] else "goal" if record["goal"] else "neither"
        b = "fell" if new["fell"] else "goal" if new["goal"] else "neither"
        return f"{a} -> {b}"
    return "unchanged"


# ------------------------------------------------------------------ a push at every physics step


class _CaptureRollout:
    """Stands in for a `sim.push.CEngine`'s `mujoco.rollout.Rollout`: runs it and keeps the
    full-physics states of every physics step (so the engine's `push` is reused unchanged)."""

    def __init__(self, inner):
        self.inner, self.states = inner, []

    def rollout(self, *args, **kw):
        self.inner.rollout(*args, **kw)
        self.states.append(np.array(kw["state"]))

    def close(self):
        self.inner.close()


def recording_engine(sim_cfg: SimConfig):
    """The "mujoco" world's engine (a one-thread `sim.push.CEngine`, as `World(sim_cfg, "mujoco")`
    builds it), recording every physics step of its pushes for `push_paths`."""
    from sim import push as push_lib

    eng = push_lib.CEngine(sim_cfg, nthread=1)
    eng._rollout = _CaptureRollout(eng._rollout)
    return eng


def push_paths(engine, start, angles, objects, noise):
    """Push B blocks with a `recording_engine` (inputs as `CEngine.push`: start poses [B, 3],
    angles [B], COMs [B, 2] or object rows [B, 7], a `PushNoise`) and return (its `PushResult`,
    the block's world poses [B, T + 1, 3] at the start and after every physics step)."""
    from sim import push as push_lib

    start = np.asarray(start, np.float64)
    engine._rollout.states.clear()
    res = engine.push(start, angles, objects, noise)
    qpos = np.concatenate(engine._rollout.states)[:, :, 1:8]  # [B, T, 7], block frame of the start pose
    local = np.concatenate([qpos[..., :2], push_lib.yaw_from_quat(qpos[..., 3:7])[..., None]], axis=-1)
    local = np.concatenate([np.zeros((len(start), 1, 3)), local], axis=1)  # the start itself
    return res, np.asarray(push_lib.compose(start[:, None], local))
