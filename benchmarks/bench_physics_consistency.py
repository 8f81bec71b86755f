"""Issue 18, item 4: do the two physics inconsistencies change any result?

1. The inertia. A trial's COM is drawn uniformly in the block's footprint (`trial_com`), but the
   MJCF always gives the block a uniform box's inertia about that COM (`sim.model.block_inertia`).
   The inertia tensor about the COM fixes the mass distribution's covariance exactly:
   Sigma = (tr(I) / 2 - I) / m, so Var_x = (I_yy + I_zz - I_xx) / 2m = hx^2 / 3 for the uniform box
   (three diagonal terms, three variances: no axis can compensate another). Bhatia-Davis bounds a
   variable in [-h, h] with mean c: Var <= (h - c)(h + c). So a mass distribution inside the box
   with the uniform box's inertia about a COM c exists iff hi^2 / 3 <= hi^2 - ci^2 on every axis:
   |ci| <= hi sqrt(2/3) (40.8 mm of the default block's 50 mm half-width, along an axis and at a
   corner alike; sufficient too: take independent per-axis marginals). Part (a) derives it, checks
   it by a linear program over point masses on a grid in the box, and counts the COMs beyond it.
   Part (b) pushes blocks with COMs beyond it (and one inside, as a control) with physically
   possible inertias and compares the outcomes with the uniform-inertia block's.
2. The fall test. A trial ends as fallen when the block's geometric centre leaves the table polygon
   (`run_trial`, `Table.on_table`), but the table is an infinite plane, so nothing tips at an edge.
   Part (c) re-judges every committed trial (`docs/**/results.jsonl`) with the test applied to the
   COM's world position instead, and recomputes the paper claim's verdicts with the re-judged records.

  .venv/bin/python benchmarks/bench_physics_consistency.py                  # all three parts
  .venv/bin/python benchmarks/bench_physics_consistency.py --parts a c      # no simulation
  .venv/bin/python benchmarks/bench_physics_consistency.py --angles 32 --repeats 16 --json out.json

The checks are library code, tested beside it; this script parses the arguments, counts the
COMs of the committed folders and prints. The bound and the physically possible inertias are in
`sim.inertia` (part a: `bound_study`; part b: `push_study`, which runs MuJoCo C through the
project's own engine, `sim.push.CEngine.push`, the "mujoco" world of `npdpw.experiment.trial.World`:
a subclass compiles the MJCF of `sim.model.mjcf` with its `<inertial diaginertia=...>` replaced by
another inertia, `fullinertia` where the construction has products of inertia; the world's MJCF is
not changed). The fall re-judging is in `sim.falls` (a record re-judged, a push's path at every
physics step) and `npdpw.experiment.rejudge` (a folder re-judged, its pushes replayed; part c).
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from npdpw.experiment import latest_by_trial, read_records, rejudge, trial_com  # noqa: E402
from sim import inertia  # noqa: E402
from sim.config import SimConfig  # noqa: E402

CLAIM_FOLDERS = ("docs/paper_1s_seed0", "docs/paper_equiv_seed0", "docs/lookahead_paper_seed0")


def _progress(it, total: int, label: str):
    """A one-line progress bar on stderr (only when it is a terminal)."""
    tty = sys.stderr.isatty()
    t0 = time.perf_counter()
    for i, x in enumerate(it, 1):
        yield x
        if tty:
            frac = i / max(total, 1)
            bar = "#" * int(30 * frac)
            sys.stderr.write(f"\r{label} [{bar:<30}] {i}/{total} {time.perf_counter() - t0:.0f} s")
            sys.stderr.flush()
    if tty:
        sys.stderr.write("\n")


# ---------------------------------------------------------------------------------- (a) the bound


def _record_coms(folders) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per folder, the distinct trials' COMs [N, 2] and footprint half extents [N, 2]."""
    out = {}
    for path in folders:
        seen = {}
        for r in latest_by_trial(read_records(path)).values():
            if r.get("failed"):
                continue
            half = r["object"][:2] if "object" in r else (0.05, 0.05)
            seen[(r["table"], int(r["trial"]), int(r.get("seed", 0)))] = (r["com"], half)
        if seen:
            coms, halves = zip(*(seen[k] for k in sorted(seen)))
            out[path] = (np.asarray(coms, np.float64), np.asarray(halves, np.float64))
    return out


def part_a(cfg: SimConfig, folders, run: str, lp_grid: int) -> dict:
    """`sim.inertia.bound_study` of the block, and how many COMs of the trials, the committed
    folders and the run's training data are beyond the bound (`sim.inertia.com_violates`)."""
    half = np.asarray(cfg.block.half)
    out = inertia.bound_study(half, lp_grid)
    rows = []
    # the trials' COMs as `trial_com` draws them, for the committed sweeps' (seed, table, trial)
    trials = [(t, i) for t in ("open", "strip", "ring") for i in range(30)]
    coms = np.stack([trial_com(0, t, i, cfg.com_range) for t, i in trials])
    rows.append({"source": "trial_com(seed 0, open/strip/ring, trials 0-29)", "coms": len(coms),
                 "violating": int(inertia.com_violates(coms, half[:2]).sum())})
    groups: dict[bytes, list] = {}  # folders that drew the same blocks (same seed, tables, trials)
    for path, (c, h) in _record_coms(folders).items():
        groups.setdefault(np.concatenate([c, h], 1).tobytes(), [path, c, h, 0])[3] += 1
    for path, c, h, n in groups.values():
        rows.append({"source": path + ("" if n == 1 else f" (and {n - 1} more folders with the same blocks)"),
                     "coms": len(c), "violating": int(inertia.com_violates(c, h).sum())})
    data = os.path.join(run, "pushes.npz")
    if os.path.exists(data):
        d = np.load(data)
        h = d["properties"][:, :2] if "properties" in d.files else half[:2]
        rows.append({"source": f"{data} (training objects)", "coms": len(d["coms"]),
                     "violating": int(inertia.com_violates(d["coms"], h).sum())})
    for r in rows:
        r["share"] = r["violating"] / r["coms"]
    return {**out, "coms": rows}


def print_a(a: dict) -> None:
    hx, hy, hz = a["half_mm"]
    print(f"## (a) The bound: default block, half extents {hx:g} x {hy:g} x {hz:g} mm\n")
    print("Uniform box inertia about COM c is feasible iff hi^2/3 <= hi^2 - ci^2 per axis "
          "(the three diagonal terms fix the three variances: Sigma = (tr I / 2 - I) / m).\n")
    print("| COM direction | exact bound: h sqrt(2/3) [mm] | LP check (point masses on a grid) [mm] "
          "| 'per-term' relaxation [mm] (not valid) |")
    print("|---|---|---|---|")
    print(f"| along an axis (c_y = 0), largest c_x | {a['exact_axis_mm']:.2f} | {a['lp_axis_mm']:.2f} "
          f"| {a['relaxed_axis_mm']:.2f} |")
    print(f"| corner (c_x = c_y), largest c_x | {a['exact_corner_mm']:.2f} "
          f"(radius {math.sqrt(2) * a['exact_corner_mm']:.1f}) | {a['lp_corner_mm']:.2f} "
          f"| {a['relaxed_corner_mm']:.2f} |")
    print(f"\nLP: {a['lp_grid']}^3 grid, mean and all six second central moments matched, "
          f"bisection to 0.01 mm, {a['lp_s']:.1f} s.")
    print(f"Share of COMs uniform in the footprint beyond the bound: analytic 1 - (2/3) = "
          f"{100 * a['share_analytic']:.1f}%, Monte Carlo (1e6) {100 * a['share_mc']:.2f}%.\n")
    print("| COMs of | COMs | beyond the bound | share |")
    print("|---|---|---|---|")
    for r in a["coms"]:
        print(f"| {r['source']} | {r['coms']} | {r['violating']} | {100 * r['share']:.1f}% |")
    print()


# --------------------------------------------------------------------- (b) the inertia in pushes


def part_b(models, offsets_mm, control_mm: float, n_angles: int, repeats: int, cube_mm: float, seed: int) -> dict:
    """`sim.inertia.push_study` of the run's simulator, the supervised model (at the true COM)
    scoring each variant's observed outcomes."""
    from npdpw.models import supervised as sup_lib

    def fit(com, angles):
        g = sup_lib.predict(models.sup, np.asarray(com, np.float32)[None], np.asarray(angles, np.float32)[:, None])
        return g.mean, g.std

    return inertia.push_study(models.sim, fit, offsets_mm, control_mm, n_angles, repeats, cube_mm, seed,
                              progress=_progress)


def print_b(b: dict) -> None:
    def f(v, spec=".1f"):
        return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)

    print(f"## (b) The inertia in pushes: MuJoCo C, {b['angles']} relative push angles per COM\n")
    print("Inertias against the project's uniform box at the same COM: *nearest*: each axis variance capped at "
          "its Bhatia-Davis bound h^2 - c^2 (the feasible diagonal inertia closest to the uniform box's; equal to "
          f"it inside the bound); *cube*: a uniform box of mass (1-w)m plus a dense {b['cube_mm']:g} mm cube of "
          "mass wm flush with the face(s), w the smallest fraction that puts the COM there (parallel-axis "
          "theorem, full tensor with products of inertia). 'I ratio': the variant's I_xx, I_yy, I_zz (block frame) "
          "over the uniform box's; 'products': the largest |product of inertia| over I_zz. Outcomes (dx, dy, dyaw) in the block frame.\n")
    print("Noise off (one push per angle):\n")
    print("| COM [mm] | beyond bound | variant | w | I ratio | products | valid (unif / var) | Δxy mm mean / max "
          "| Δyaw mrad mean / max | max Δ / obs noise (1 mm, 10 mrad) | Δ / model sd: mean / max "
          "| model sd mm / mrad | push moves mm / turns mrad |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in b["rows"]:
        ratio = ", ".join(f"{v:.2f}" for v in r["inertia_ratio"])
        w = "-" if r["cube_fraction"] is None else f"{r['cube_fraction']:.2f}"
        print(f"| {r['com']} | {'yes' if r['beyond_bound'] else 'no'} | {r['variant']} | {w} | {ratio} | {r['products_over_izz']:.2f} "
              f"| {r['valid_uniform']} / {r['valid_variant']} | {f(r['dxy_mm_mean'])} / {f(r['dxy_mm_max'])} "
              f"| {f(r['dyaw_mrad_mean'])} / {f(r['dyaw_mrad_max'])} | {f(r['free_max_over_obs_noise'])} "
              f"| {f(r['free_mean_over_model_sd'], '.2f')} / {f(r['free_max_over_model_sd'], '.2f')} "
              f"| {r['model_sd_mm']:.1f} / {r['model_sd_mrad']:.0f} | {r['motion_mm']:.0f} / {r['turn_mrad']:.0f} |")
    print(f"\nWith the world's noise ({b['repeats']} draws of contact offset and friction per angle, the same draws "
          "for both inertias): the shift of the mean outcome and the uniform block's spread (RMS xy distance "
          "from its mean, yaw sd), each averaged over the angles, their ratio, and the largest ratio at one angle "
          "(xy or yaw); the median paired difference (same draw); "
          "the supervised model at the true COM scoring the observed outcomes (1 mm / 0.01 rad observation noise "
          "added): NLL per push and share of components within 2 sd.\n")
    print("| COM [mm] | variant | mean shift xy mm / yaw mrad | spread xy mm / yaw mrad | shift / spread xy / yaw "
          "| worst angle | paired Δ median xy mm / yaw mrad | model NLL unif / var | within 2 sd unif / var |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in b["rows"]:
        print(f"| {r['com']} | {r['variant']} | {f(r['shift_xy_mm'])} / {f(r['shift_yaw_mrad'], '.0f')} "
              f"| {f(r['spread_xy_mm'])} / {f(r['spread_yaw_mrad'], '.0f')} "
              f"| {f(r['shift_over_spread_xy'], '.2f')} / {f(r['shift_over_spread_yaw'], '.2f')} "
              f"| {f(r['shift_over_spread_max'], '.2f')} "
              f"| {f(r['paired_dxy_mm_median'])} / {f(r['paired_dyaw_mrad_median'], '.0f')} "
              f"| {f(r['nll_uniform'], '.2f')} / {f(r['nll_variant'], '.2f')} "
              f"| {100 * r['within2_uniform']:.0f}% / {100 * r['within2_variant']:.0f}% |")
    worst = max(r["uniform_vs_project_engine"] for r in b["rows"])
    print(f"\nThe test engine with the uniform inertia reproduces the project's CEngine to {worst:.1e} m/rad "
          f"(largest pose difference). {b['s']:.0f} s.\n")


# ------------------------------------------------------------------ (c) falls by the COM or centre


def part_c(folders, claim_folders, replay_folders, replay_margin: float) -> dict:
    """`npdpw.experiment.rejudge_folder` of every folder (replaying the near-edge pushes of
    `replay_folders`), and the claim verdicts of `claim_folders` recomputed from the re-judged records."""
    folders_out, claims, paired_flips = [], [], []
    claim_set = {c.rstrip("/") for c in claim_folders}
    replay_set = {c.rstrip("/") for c in replay_folders}
    t0 = time.perf_counter()
    for path in _progress(folders, len(folders), "(c) folders"):
        key = path.rstrip("/")
        res = rejudge.rejudge_folder(path, replay_margin if key in replay_set else None, progress=_progress)
        folders_out.append(res["summary"])
        if key not in claim_set:
            continue
        main_name = "replayed" if res["replayed"] is not None else "end_pose"
        main = res[main_name]
        sets = {"recorded": res["records"], "end_pose": res["end_pose"], main_name: main}
        sets.update({how: rejudge.censored_variant(main, how) for how in rejudge.CENSORED_VARIANTS})
        got = {name: rejudge.folder_verdicts(recs, path) for name, recs in sets.items()}
        for i, x in enumerate(got["recorded"][0]):
            row = {"folder": path, "table": x["table"], "baseline": x["baseline"], "pairs": x["pairs"],
                   "main": main_name}
            for name, (cl, _) in got.items():
                y = cl[i]
                assert (x["table"], x["baseline"]) == (y["table"], y["baseline"])
                row[name] = {"diff": y["progress_diff"], "lo": y["progress_lo"], "hi": y["progress_hi"],
                             "p_holm": y.get("progress_p_holm"), "verdict": y["verdict"], "pairs": y["pairs"]}
            claims.append(row)
        pb, pa = got["recorded"][1], got[main_name][1]
        flips = [(p1["table"], p1["budget"], p1["planner_a"], p1["planner_b"], p1["verdict"], p2["verdict"])
                 for p1, p2 in zip(pb, pa) if p1["verdict"] != p2["verdict"]]
        paired_flips.append({"folder": path, "rows": len(pb), "changes": flips})
    return {"folders": folders_out, "claims": claims, "paired": paired_flips, "s": time.perf_counter() - t0}


def _mean_min(v) -> str:
    return "-" if not v else f"{np.mean(v):+.1f}, {np.min(v):+.1f}"


def print_c(c: dict) -> None:
    print("## (c) Falls judged by the COM instead of the centre\n")
    print("Every committed trial re-judged with the fall test on the COM's world position (the pose composed "
          "with the block-frame COM); the goal as before (centre within the radius) and also needing the COM on "
          "the table; progress at the centre where the re-judged trial ends (`Table.progress`). *end poses*: "
          "judged on the recorded poses after each push (approximate: a COM that leaves and comes back within a "
          "push is missed; one that leaves is scored where the push ended). *replayed*: the pushes whose COM "
          "chord passes near an edge re-simulated exactly as the trial ran them (MuJoCo C, the trial's COM and "
          "world-noise keys) and the COM judged at every physics step, the trial scored where the centre was "
          "when the COM left. 'would go on': the COM rule does not end the trial where the record did (its "
          "centre left the table, its COM had not), so its real continuation is unknown: its progress is left "
          "as recorded, fell cleared. The centre rule reproduces every record's end, fell, goal and progress "
          "(checked).\n")
    kinds = sorted({k for f in c["folders"] for v in ("end_pose", "replayed") if v in f
                    for k in f[v]["counts"] if k != "unchanged"})
    print("| folder | judged on | trials | changed | " + " | ".join(kinds)
          + " | fell before / after | goal before / after | Δprogress pp of changed: mean, min |")
    print("|---|---|---|---|" + "---|" * len(kinds) + "---|---|---|")
    for f in c["folders"]:
        for v in ("end_pose", "replayed"):
            if v not in f:
                continue
            g = f[v]
            d = g["progress_changes_pp"]
            dp = "-" if not d else f"{np.mean(d):+.1f}, {np.min(d):+.1f}"
            print(f"| {f['folder']} | {v.replace('_', ' ')} | {f['trials']} | {g['changed']} | "
                  + " | ".join(str(g["counts"].get(k, 0)) for k in kinds)
                  + f" | {f['fell_before']} / {g['fell_after']} | {f['goal_before']} / {g['goal_after']} | {dp} |")
    tot = sum(f["trials"] for f in c["folders"])
    ch = sum(f["end_pose"]["changed"] for f in c["folders"])
    print(f"\nAll folders, end poses: {ch} of {tot} trials change ({100 * ch / max(tot, 1):.1f}%).\n")
    reps = [f for f in c["folders"] if "replay" in f]
    if reps:
        print("| replayed folder | pushes replayed / all | end pose vs record: > 1e-5 / diverged (> 1 mm) / largest "
              "| COM path off its chord: max, 99th pct [mm] | pushes with the COM off only mid-push | off at the end "
              "| trials ending mid-push (progress there minus at the push's end: mean, min pp) "
              "| trials ending otherwise (step, fell, goal) than on end poses |")
        print("|---|---|---|---|---|---|---|---|")
        for f in reps:
            r = f["replay"]
            print(f"| {f['folder']} | {r['pushes']} / {r['pushes_total']} | {r['off_1e-5']} / {r['diverged']} / "
                  f"{r['end_error_max']:.1e} "
                  f"| {1000 * r['chord_dev_max']:.1f}, {1000 * r['chord_dev_p99']:.1f} | {r['transient']} "
                  f"| {r['off_at_end']} | {r['mid_push_ends']} ({_mean_min(r['mid_push_shift_pp'])}) "
                  f"| {r['trials_differ']} |")
        print(f"\n(Pushes replayed: those whose COM chord comes within {1000 * reps[0]['replay']['margin']:g} mm of "
              "an edge; the chord deviation bounds how far a COM path strays from its chord.)\n")
    for f in c["folders"]:
        v = "replayed" if "replayed" in f else "end_pose"
        if any(p["folder"] == f["folder"] for p in c["paired"]):
            print(f"- {f['folder']} ({v.replace('_', ' ')}), per planner (changed / trials, summed Δprogress pp): "
                  + "; ".join(f"{p} {x['changed']}/{x['trials']} {x['dprog']:+.1f}"
                              for p, x in f[v]["per_planner"].items()))
    print()
    for p in c["paired"]:
        print(f"- {p['folder']}, `paired_differences`: {len(p['changes'])} of {p['rows']} "
              "per-budget verdicts change" + ("" if not p["changes"] else ": " + "; ".join(
                  f"{t} {b:g} {a} vs {o}: {v0} -> {v1}" for t, b, a, o, v0, v1 in p["changes"])))

    def iv(x):
        if x is None:
            return "-"
        if x["lo"] is None:
            return "-"
        return f"{x['diff']:+.2f} [{x['lo']:+.2f}, {x['hi']:+.2f}]"

    def vd(x, ref):
        if x is None:
            return "-"
        return x["verdict"] if x["verdict"] == ref["verdict"] else f"**{x['verdict']}**"

    rows = c["claims"]
    if rows:
        mains = sorted({r["main"].replace("_", " ") for r in rows})
        print("\nThe paper claim's verdicts (`npdpw.experiment.claim_verdicts` as it is in this tree: npt minus "
              "baseline, pp [95% interval]; the pooled rows read from their interval, the per-table rows from "
              f"Holm-adjusted p-values); re-judged on the {' or '.join(mains)} (per folder as in the table "
              "above; 'end poses' repeats the verdict judged on the end poses only). The last three columns bound the "
              "trials that would have gone on: dropped, or set to progress 1 for the baselines (worst for npt) or "
              "for npt (best for npt). Bold: a verdict that differs from the recorded one.\n")
        sens = [s for s in rejudge.CENSORED_VARIANTS if s in rows[0]]
        both = any(r["main"] != "end_pose" for r in rows)
        head = "| folder | table | baseline | blocks | recorded | verdict | re-judged by COM | verdict |"
        if both:
            head += " end poses |"
        head += "".join(f" would-go-on {s} |" for s in sens)
        print(head)
        print("|" + "---|" * (head.count("|") - 1))
        for r in rows:
            rec = r["recorded"]
            main = r["main"]
            line = (f"| {r['folder']} | {r['table']} | {r['baseline']} | {r['pairs']} | {iv(rec)} | {rec['verdict']} "
                    f"| {iv(r[main])} | {vd(r[main], rec)} |")
            if both:
                line += f" {vd(r['end_pose'], rec)} |"
            line += "".join(f" {vd(r[s], rec)} |" for s in sens)
            print(line)
        n = sum(r[r["main"]]["verdict"] != r["recorded"]["verdict"] for r in rows)
        print(f"\n{n} of {len(rows)} claim verdicts change.")
    print(f"\n(c) took {c['s']:.0f} s.\n")


# ---------------------------------------------------------------------------------------- main


def default_folders() -> list[str]:
    """The committed folders judged by the centre rule: every ``docs/**/results.jsonl`` whose
    config.json does not say ``"fall_test": "com"`` (folders recorded since issue 18 already judge
    a fall by the COM, and the centre rule cannot replay them)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = []
    for p in sorted(glob.glob(os.path.join(root, "docs", "**", "results.jsonl"), recursive=True)):
        cfg = os.path.join(os.path.dirname(p), "config.json")
        if os.path.exists(cfg):
            with open(cfg) as f:
                if json.load(f).get("experiment", {}).get("fall_test", "centre") == "com":
                    continue
        out.append(os.path.relpath(os.path.dirname(p), os.getcwd()))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--parts", nargs="+", choices=("a", "b", "c"), default=["a", "b", "c"],
                   help="which parts to run (default all)")
    p.add_argument("--run", default="checkpoints/default", help="training run: sim config and supervised model")
    p.add_argument("--results", nargs="*", default=None, metavar="DIR",
                   help="results folders to re-judge (default: every docs/**/results.jsonl folder)")
    p.add_argument("--claim-folders", nargs="*", default=list(CLAIM_FOLDERS), metavar="DIR",
                   help="folders whose claim verdicts are recomputed (default: the three paper sweeps)")
    p.add_argument("--replay", nargs="*", default=None, metavar="DIR",
                   help="folders whose near-edge pushes are re-simulated step by step (default: the claim folders)")
    p.add_argument("--replay-margin", type=float, default=30.0, metavar="MM",
                   help="re-simulate the pushes whose COM chord comes this close to an edge [mm] (default 30)")
    p.add_argument("--offsets", nargs="+", type=float, default=[42.0, 45.0, 48.0], metavar="MM",
                   help="COM offsets beyond the bound, along x and at corners [mm] (default 42 45 48)")
    p.add_argument("--control", type=float, default=30.0, metavar="MM",
                   help="a COM offset inside the bound, as a control [mm] (default 30)")
    p.add_argument("--angles", type=int, default=24, help="relative push angles per COM (default 24)")
    p.add_argument("--repeats", type=int, default=8,
                   help="world-noise draws per push angle (default 8; 0: off)")
    p.add_argument("--cube", type=float, default=3.0, metavar="MM", help="side of the dense cube [mm] (default 3)")
    p.add_argument("--lp-grid", type=int, default=21, help="grid points per axis of the LP check (default 21)")
    p.add_argument("--seed", type=int, default=0, help="seed of the world-noise repeats (default 0)")
    p.add_argument("--json", metavar="PATH", help="write every figure to this JSON file")
    args = p.parse_args(argv)
    if args.angles < 1:
        p.error("--angles must be >= 1")
    if not 0 < args.cube < 10:
        p.error("--cube must be in (0, 10) mm")
    folders = default_folders() if args.results is None else args.results
    t0 = time.perf_counter()
    from npdpw import pushing

    models = pushing.load_models(args.run)
    out = {"args": vars(args)}
    if "a" in args.parts:
        out["a"] = part_a(models.sim, folders, args.run, args.lp_grid)
        print_a(out["a"])
    if "b" in args.parts:
        out["b"] = part_b(models, args.offsets, args.control, args.angles, args.repeats, args.cube, args.seed)
        print_b(out["b"])
    if "c" in args.parts:
        replay_folders = args.claim_folders if args.replay is None else args.replay
        out["c"] = part_c(folders, args.claim_folders, replay_folders, args.replay_margin / 1000)
        print_c(out["c"])
    out["seconds"] = time.perf_counter() - t0
    print(f"Total {out['seconds']:.0f} s.")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1, default=float)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
