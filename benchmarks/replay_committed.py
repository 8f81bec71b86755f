"""Replay committed trials and check that every push is the committed one, bit for bit.

    python benchmarks/replay_committed.py                       # NPT-DPW, 2 trials per folder
    python benchmarks/replay_committed.py --planners npt pft30 --per-folder 1 --folders docs/shapes_seed0
    git stash; python benchmarks/replay_committed.py --save /tmp/before.jsonl; git stash pop
    python benchmarks/replay_committed.py --against /tmp/before.jsonl   # a change against the code before it

What a speed change that must leave the committed folders' records unchanged (issue 29) is
checked with, beyond the tests' few trials: for each folder under ``docs/`` whose budget unit
replays (``simulations`` or ``paper``; a time budget does not), the ``--per-folder`` shortest
trials of each planner asked for are run again from the folder's own config.json in the MuJoCo C
world, and their actions, poses, simulation counts and tree statistics (the record's own keys)
compared with the record. Prints one line per trial and a summary; exits 1 if any trial differs.

Floating point differs between machines, and several folders were written on other machines or
by earlier code, so not every committed trial replays here (2026-12-19: 43 of 68 with
``--planners npt pft30 --per-folder 2``). ``--save`` / ``--against`` compare a change with the
code before it on this machine instead, which is exact.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

COMPARED = ("actions", "poses", "simulations", "tree")


def differences(new: dict, old: dict) -> list[str]:
    """The fields of ``COMPARED`` that differ; a tree statistic the record predates is not compared
    (the record's ``tree`` is compared on its own keys)."""
    out = [k for k in COMPARED[:3] if new.get(k) != old.get(k)]
    t_new, t_old = new.get("tree") or [], old.get("tree") or []
    if len(t_new) != len(t_old) or any({k: a.get(k) for k in b} != b for a, b in zip(t_new, t_old)):
        out.append("tree")
    return out


def pick(records: list[dict], planners: list[str], per_folder: int) -> list[dict]:
    """The ``per_folder`` records with the fewest pushes of each planner (then by key)."""
    from npdpw import experiment as ex

    out = []
    for p in planners:
        mine = sorted((r for r in records if r["planner"] == p), key=lambda r: (len(r["actions"]), ex.record_key(r)))
        out += mine[:per_folder]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--folders", nargs="+", default=None,
                    help="committed sweep folders (default: every docs/*/ with a replayable budget unit)")
    ap.add_argument("--planners", nargs="+", default=["npt"], help="planners whose trials are replayed (default: npt)")
    ap.add_argument("--per-folder", type=int, default=2, help="shortest trials per planner and folder (default: 2)")
    ap.add_argument("--save", default=None, help="write the replayed records here (JSON lines; refuses an existing file)")
    ap.add_argument("--against", default=None,
                    help="compare with an earlier --save of the same selection instead of the committed records "
                         "(a folder made on another machine may not replay here bit for bit; the same code does)")
    args = ap.parse_args(argv)
    if args.per_folder < 1:
        ap.error(f"--per-folder must be >= 1, got {args.per_folder}")
    if args.save and os.path.exists(args.save):
        ap.error(f"--save {args.save} exists; nothing is overwritten")
    if args.against and not os.path.exists(args.against):
        ap.error(f"--against {args.against} does not exist")
    saved = []

    from npdpw import experiment as ex
    from npdpw import pushing
    from sim.cache import enable_compilation_cache
    from sim.tables import get_table

    enable_compilation_cache()
    pushing.use_sync_dispatch()
    earlier = None
    if args.against:
        with open(args.against) as f:
            earlier = {(r["folder"], *ex.record_key(r)): r for r in map(json.loads, f)}
    folders = args.folders or sorted(os.path.dirname(p) for p in glob.glob(os.path.join(ROOT, "docs", "*", "config.json")))
    bad = total = 0
    t0 = time.perf_counter()
    for folder in folders:
        name = os.path.basename(os.path.normpath(folder))
        cfg_path, res_path = os.path.join(folder, "config.json"), os.path.join(folder, "results.jsonl")
        if not (os.path.exists(cfg_path) and os.path.exists(res_path)):
            print(f"{name}: skipped (no config.json and results.jsonl)", flush=True)
            continue
        with open(cfg_path) as f:
            cfg = ex.ExperimentConfig.from_dict(json.load(f)["experiment"])
        if cfg.budget_unit == "seconds":
            print(f"{name}: skipped (time budgets do not replay)", flush=True)
            continue
        if cfg.engine != "mujoco":
            print(f"{name}: skipped (engine {cfg.engine!r}; this replays the MuJoCo C world)", flush=True)
            continue
        with open(res_path) as f:
            recs = pick([json.loads(line) for line in f], args.planners, args.per_folder)
        if not recs:
            print(f"{name}: skipped (no trial of {' '.join(args.planners)})", flush=True)
            continue
        keys = [ex.record_key(r) for r in recs]
        names = {k[0] for k in keys}  # a config names a table by name or by its file
        sub = cfg.replace(tables=tuple(e for e in cfg.tables if get_table(e).name in names), planners=tuple(sorted({k[1] for k in keys})),
                          budgets=tuple(sorted({k[2] for k in keys})))
        ctx = ex.TrialContext(sub)
        try:
            for r, (t, p, b, i) in zip(recs, keys):
                s = time.perf_counter()
                new = ctx.run(ex.TrialSpec(t, p, b, i))
                saved.append({"folder": name, **new})
                if earlier is not None:
                    r = earlier.get((name, t, p, b, i))
                    if r is None:
                        print(f"{name} {t} {p} {b:g} trial {i}: not in {args.against}", flush=True)
                        bad += 1
                        continue
                diff = differences(new, r)
                total += 1
                bad += bool(diff)
                print(f"{name} {t} {p} {b:g} trial {i}: {len(r['actions'])} pushes, "
                      f"{'equal' if not diff else 'DIFFERS in ' + ' '.join(diff)} ({time.perf_counter() - s:.1f} s)",
                      flush=True)
        finally:
            ctx.close()
    if args.save:
        with open(args.save, "x") as f:
            f.writelines(json.dumps(r) + "\n" for r in saved)
    print(f"{total - bad} of {total} replayed trials equal their {'earlier replays' if earlier else 'records'} ({time.perf_counter() - t0:.0f} s)")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
