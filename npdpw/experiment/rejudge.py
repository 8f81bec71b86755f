"""A results folder's trials re-judged with the fall test on the COM (issue 18, item 4).

Before issue 18 a trial ended as fallen when the block's geometric centre left the table polygon;
the table is an infinite plane, so nothing tips at an edge. `rejudge_folder` re-judges every trial
of such a folder with the test applied to the COM's world position instead (`sim.falls.rejudge`),
on the recorded end poses and, for MuJoCo C trials, on the pushes near an edge re-simulated exactly
as the trial ran them (`replay_pushes`: the trial's truth and world-noise keys, `sim.falls.push_paths`).
`censored_variant` bounds the trials that would have gone on; `folder_verdicts` recomputes the
paper claim's verdicts of a folder from (re-judged) records.

Used by `benchmarks/bench_physics_consistency.py` part c; tested in tests/test_rejudge.py.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from npdpw.experiment.config import ExperimentConfig
from npdpw.experiment.folder import latest_by_trial, read_config, read_records
from npdpw.experiment.summary import claim_verdicts, paired_differences
from npdpw.experiment.trial import trial_com, trial_key, trial_object
from sim import falls
from sim.config import SimConfig

# A replayed push is trusted where it ends within this of its recorded pose [m, rad]. Nearly all end
# within 1e-6 (the records' rounding); a few chaotic pushes amplify that rounding (the record keeps
# poses and angles to 1e-6) into millimetres: those are judged on their end poses instead.
REPLAY_TOL = 1e-3
# How `censored_variant` treats the trials that would have gone on.
CENSORED_VARIANTS = ("dropped", "worst for npt", "best for npt")


def replay_pushes(engine, sim_cfg: SimConfig, record: dict, pushes: list[int]) -> dict[int, dict]:
    """Re-simulate pushes `pushes` of a MuJoCo C trial exactly as `run_trial` ran them (its truth
    from `trial_com` / `trial_object`, the world noise from its key, the recorded start pose and
    angle) on a `sim.falls.recording_engine` and return per push k: the centre and COM world paths
    [T + 1, 2] at every physics step, and the largest difference of the replayed end pose from the
    recorded one (`end_error`; NaN where the replayed push is not valid)."""
    import jax

    from sim import push as push_lib

    pushes = [k for k in pushes if k + 1 < len(record["poses"])]  # a tipped push has no recorded end
    if not pushes:
        return {}
    seed, name, trial = int(record["seed"]), record["table"], int(record["trial"])
    if sim_cfg.family is not None:
        truth = trial_object(seed, name, trial, sim_cfg)
        com = truth[3:5]
    else:
        truth = com = trial_com(seed, name, trial, sim_cfg.com_range)
    if np.max(np.abs(np.asarray(com) - np.asarray(record["com"]))) > 2e-6:
        raise RuntimeError(f"{name} trial {trial}: the drawn COM {com} is not the record's {record['com']}")
    k_world = jax.random.fold_in(trial_key(seed, name, trial), 1)  # as `run_trial`
    noises = [push_lib.sample_noise(sim_cfg, jax.random.fold_in(k_world, k), 1) for k in pushes]
    noise = push_lib.PushNoise(*(np.concatenate([np.asarray(getattr(n, f), np.float64) for n in noises])
                                 for f in push_lib.PushNoise._fields))
    poses = np.asarray(record["poses"], np.float64)
    start = poses[pushes]
    angles = np.asarray(record["actions"], np.float64)[pushes]
    res, world = falls.push_paths(engine, start, angles, np.tile(np.asarray(truth, np.float64), (len(pushes), 1)),
                                  noise)
    comw = falls.com_world(world, com)
    out = {}
    for i, k in enumerate(pushes):
        err = float(np.max(np.abs(np.asarray(res.pose[i]) - poses[k + 1]))) if bool(res.valid[i]) else float("nan")
        out[k] = {"centre": world[i, :, :2], "com": comw[i], "end_error": err}
    return out


def rejudge_folder(path: str, replay_margin: float | None = None, progress: Callable | None = None) -> dict:
    """Re-judge one results folder by the COM; with `replay_margin` [m], the pushes whose COM chord
    comes within that distance of an edge (`sim.falls.near_edge_pushes`) are re-simulated (`replay_pushes`)
    and their COM paths judged at every physics step. Raises if the centre rule does not reproduce
    every record's end, fell, goal and progress (a folder whose world judged falls by the COM does
    not), or more than 5% of the replayed pushes do not reproduce their recorded end poses (to
    `REPLAY_TOL`). `progress(iterable, total, label)`, if given, wraps the loop over the records when
    replaying (a progress bar).

    Returns {"records", "end_pose": re-judged copies on the end poses, "replayed": on the replayed
    paths (None without a margin), "summary"}."""
    doc = read_config(path)
    cfg = ExperimentConfig.from_dict(doc["experiment"])
    tables = cfg.tables_by_name
    records = list(latest_by_trial(read_records(path)).values())
    engine = None
    if replay_margin is not None:
        if cfg.engine != "mujoco":
            raise RuntimeError(f"{path}: its world is {cfg.engine!r}; only MuJoCo C trials replay exactly")
        sim_cfg = SimConfig.from_dict(doc["sim"])
        engine = falls.recording_engine(sim_cfg)
    mismatch = 0
    variants = {"end_pose": [], "replayed": [] if engine else None}
    counts = {"end_pose": {}, "replayed": {}}
    dprog = {"end_pose": [], "replayed": []}
    rep = {"pushes": 0, "pushes_total": 0, "end_error_max": 0.0, "off_1e-5": 0, "diverged": 0, "chord_dev": [],
           "transient": 0,
           "off_at_end": 0, "mid_push_ends": 0, "trials_differ": 0, "mid_push_shift_pp": []}
    it = records if engine is None or progress is None else progress(records, len(records), f"(c) replaying {path}")
    for r in it:
        if r.get("failed"):
            for v in variants.values():
                if v is not None:
                    v.append(r)
            continue
        t = tables[r["table"]]
        same = falls.rejudge(r, t, "centre", cfg.max_steps)
        if (same["end_step"] != r["steps"] or same["fell"] != r["fell"] or same["goal"] != r["goal"]
                or abs(same["progress"] - r["progress"]) > 2e-6):
            mismatch += 1
        judged = {"end_pose": falls.rejudge(r, t, "com", cfg.max_steps)}
        if engine is not None:
            ks = falls.near_edge_pushes(r, t, replay_margin)
            mid = replay_pushes(engine, sim_cfg, r, ks)
            rep["pushes"] += len(mid)
            rep["pushes_total"] += len(r["poses"]) - 1
            for k in list(mid):
                err = mid[k]["end_error"]
                rep["end_error_max"] = max(rep["end_error_max"], err)
                rep["off_1e-5"] += err > 1e-5
                if not err <= REPLAY_TOL:  # chaotic: the record's rounded pose and angle ran another push
                    rep["diverged"] += 1
                    del mid[k]
            for k, m in mid.items():
                rep["chord_dev"].append(falls.chord_deviation(m["com"]))
                off = ~np.asarray(t.on_table(m["com"]), bool)
                rep["transient"] += bool(off[:-1].any() and not off[-1])
                rep["off_at_end"] += bool(off[-1])
            judged["replayed"] = falls.rejudge(r, t, "com", cfg.max_steps, mid)
            rep["mid_push_ends"] += judged["replayed"]["mid_push"]
            a, b = judged["end_pose"], judged["replayed"]
            rep["trials_differ"] += (a["end_step"], a["fell"], a["goal"]) != (b["end_step"], b["fell"], b["goal"])
            if b["mid_push"]:
                rep["mid_push_shift_pp"].append(100 * (b["progress"] - a["progress"]))
        for name, new in judged.items():
            kind = falls.change_kind(r, new)
            counts[name][kind] = counts[name].get(kind, 0) + 1
            m = dict(r)
            m.update(fell=new["fell"], goal=new["goal"], progress=round(new["progress"], 6),
                     rejudged=kind, censored=new["censored"])
            if kind != "unchanged":
                dprog[name].append(100 * (new["progress"] - r["progress"]))
            variants[name].append(m)
    if engine is not None:
        engine.close()
        if rep["diverged"] > 0.05 * max(rep["pushes"], 1):
            raise RuntimeError(f"{path}: {rep['diverged']} of {rep['pushes']} replayed pushes end more than "
                               f"{REPLAY_TOL} from their recorded poses: the replay does not reproduce the trials")
    if mismatch:
        raise RuntimeError(f"{path}: the centre rule reproduces {len(records) - mismatch} of {len(records)} records")
    finished = [r for r in records if not r.get("failed")]
    summary = {"folder": path, "trials": len(finished), "fell_before": sum(r["fell"] for r in finished),
               "goal_before": sum(r["goal"] for r in finished)}
    for name, v in variants.items():
        if v is None:
            continue
        ok = [m for m in v if not m.get("failed")]
        summary[name] = {"counts": counts[name], "changed": sum(n for k, n in counts[name].items() if k != "unchanged"),
                         "progress_changes_pp": dprog[name], "fell_after": sum(m["fell"] for m in ok),
                         "goal_after": sum(m["goal"] for m in ok)}
        per = {}
        for r, m in zip(records, v):
            if r.get("failed"):
                continue
            pp = per.setdefault(r["planner"], {"trials": 0, "changed": 0, "dprog": 0.0})
            pp["trials"] += 1
            pp["changed"] += m["rejudged"] != "unchanged"
            pp["dprog"] += 100 * (m["progress"] - r["progress"])
        summary[name]["per_planner"] = per
    if engine is not None:
        dev = np.asarray(rep.pop("chord_dev"))
        rep.update(margin=replay_margin, chord_dev_max=float(dev.max()) if dev.size else None,
                   chord_dev_p99=float(np.percentile(dev, 99)) if dev.size else None)
        summary["replay"] = rep
    return {"records": records, "end_pose": variants["end_pose"], "replayed": variants["replayed"],
            "summary": summary}


def folder_verdicts(records, path: str):
    """(`claim_verdicts`, `paired_differences`) of `records` under the experiment of the folder at
    `path` (its config.json)."""
    cfg = ExperimentConfig.from_dict(read_config(path)["experiment"])
    paired = paired_differences(records, cfg)
    return claim_verdicts(records, cfg, paired=paired), paired


def censored_variant(records, how: str, treatment: str = "npt"):
    """Copies of re-judged records with the trials that would have gone on ('censored') dropped
    (marked failed), or set to progress 1 (the goal's centre: the most any continuation could reach)
    for the baselines ("worst for npt") or for the treatment ("best for npt"); `how` is one of
    `CENSORED_VARIANTS`."""
    out = []
    for r in records:
        if not r.get("censored"):
            out.append(r)
        elif how == "dropped":
            out.append({**r, "failed": True})
        elif how == "worst for npt":
            out.append(r if r["planner"] == treatment else {**r, "progress": 1.0})
        elif how == "best for npt":
            out.append({**r, "progress": 1.0} if r["planner"] == treatment else r)
        else:
            raise ValueError(how)
    return out
