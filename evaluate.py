"""Evaluate trained models and planners. Subcommands:

    python evaluate.py                       the quick closed-loop experiment (= run --preset quick)
    python evaluate.py run [--preset quick|paper|family|lookahead|offset|pose|shapes|shapes_centre|shapes_capsule|precise|precise_capsule] [--maps ...] [--planners ...] [--budgets ...]
                           [--trials N] [--seed S] [--out DIR] [--workers N | --ray ADDRESS] ...
                                             planners push blocks to the goal in the simulated world
    python evaluate.py report DIR            one markdown page (report.md) of a results folder
    python evaluate.py context [--run checkpoints/default] [--json]   prediction error vs context pushes
    python evaluate.py throughput ...        planner throughput (npdpw/analysis/throughput.py)

`run` writes one JSON line per finished trial to DIR/results.jsonl, DIR/config.json, the summary
(DIR/summary.md, .csv) and the figures (results.png, example_plan.png, episode.gif); re-running
the same command on the same folder resumes (see `npdpw/experiment/`). The push action follows the
checkpoint: the paper's world angle, or (angle, contact offset) for models trained on offsets
(`train.py --preset offset`; the offset preset), whose records hold each push's offset. `context` reproduces the
paper's figure "error vs context pushes" on the run's held-out objects (see
`npdpw/analysis/context_eval.py`), writes a PNG and, with --json, prints the results as the last line.
Bad input (unknown names, budgets <= 0, missing or mismatched checkpoint, dataset or results
folder) prints one line and exits with 2, writing nothing.

New subcommands register in SUBCOMMANDS: a name -> (help, add_arguments(parser), run(args) -> int).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Callable


class UsageError(ValueError):
    """Bad command-line input: reported in one line with exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _int_at_least(lo: int) -> Callable[[str], int]:
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {s!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"expected an integer >= {lo}, got {s!r}")
        return v

    return parse


# --------------------------------------------------------------------------------------------
# context


# The default trained checkpoints shipped in the repository (reproduce: `python train.py`, see README).
SHIPPED_RUN = "checkpoints/default"

def add_context_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", default=SHIPPED_RUN,
                   help=f"training run folder (default: {SHIPPED_RUN}, the shipped checkpoints; train.py writes runs/<preset>)")
    p.add_argument("--data", help="dataset .npz (default: the one in the run's data_config.json)")
    p.add_argument("--pnp", help="PNP checkpoint (default: <run>/pnp/best.npz)")
    p.add_argument("--supervised", help="supervised checkpoint (default: <run>/supervised/best.npz)")
    p.add_argument("--no-supervised", action="store_true", help="evaluate the PNP only (no true-COM limit, no particle filter)")
    p.add_argument("--max-context", type=_int_at_least(1), default=20, help="context pushes 0..N (default: 20)")
    p.add_argument("--samples", type=_int_at_least(1), default=16, help="z samples per object for the PNP (default: 16)")
    p.add_argument("--particles", type=_int_at_least(1), nargs="+", default=[1000],
                   help="particles of the filter over the hidden values; several give one curve each "
                        "(pf, pf<N>; default: 1000)")
    p.add_argument("--objects", type=_int_at_least(1), help="evaluate at most this many held-out objects (default: all)")
    p.add_argument("--all-objects", action="store_true",
                   help="--data is a test set the run never saw (e.g. `sim.datagen --preset box_family_heldout`): "
                        "evaluate all its objects, not the run's held-out split")
    p.add_argument("--goal-ratio", type=_positive_float, default=1.2,
                   help="goal: PNP error at 10 context pushes <= this x the true-hidden-values limit (default: 1.2)")
    p.add_argument("--seed", type=int, default=0, help="seed of push order, z samples and particles")
    p.add_argument("--plot", help="PNG path (default: out/context.png)")
    p.add_argument("--json", action="store_true", help="print the results as JSON on the last line")


def run_context(args: argparse.Namespace) -> int:
    import numpy as np

    from npdpw.analysis import context_eval
    from npdpw.models import checkpoint, training
    from npdpw.models.checkpoint import CheckpointError
    from npdpw.models.pnp import load_pnp
    from npdpw.models.supervised import load_supervised
    from sim.cache import enable_compilation_cache
    from sim.dataset import load_dataset

    enable_compilation_cache()  # JAX's persistent cache, shared with the simulator's CLIs
    cfg = context_eval.ContextEvalConfig(
        max_context=args.max_context, latent_samples=args.samples, particles=args.particles[0],
        more_particles=tuple(args.particles[1:]), max_objects=args.objects, seed=args.seed,
        goal_context=min(10, args.max_context), goal_ratio=args.goal_ratio,
    )
    if args.all_objects and not args.data:
        raise UsageError("--all-objects needs --data (a test set)")
    data_cfg, _, val_objects = checkpoint.load_run_split(args.run)
    data_path = args.data or data_cfg.get("path")
    if not data_path:
        raise UsageError(f"{args.run}/data_config.json names no dataset; pass --data")
    if not args.data and not os.path.isabs(data_path):
        data_path = os.path.join(args.run, data_path)  # a shipped run names its dataset relative to itself
    ds = load_dataset(data_path)
    from sim.config import ConfigError, SimConfig

    try:  # a family's gives the particle filter its friction and mass prior
        sim_cfg = SimConfig.from_dict(data_cfg["sim_config"]["sim"])
    except (KeyError, TypeError, ConfigError):
        sim_cfg = None  # data not from the simulator (e.g. synthetic): COM particles only
    if args.all_objects:
        if training.dataset_fingerprint(ds) == data_cfg.get("fingerprint"):
            raise UsageError(f"--all-objects: {data_path} is the run's training data; omit --all-objects "
                             "to evaluate its held-out split")
        val_objects = np.arange(ds.n_objects)
    elif training.dataset_fingerprint(ds) != data_cfg.get("fingerprint"):
        raise UsageError(f"dataset {data_path} is not the one run {args.run} was trained on (fingerprint differs; "
                         "pass --all-objects to evaluate it as a test set)")
    if val_objects.size == 0 or val_objects.max() >= ds.n_objects:
        raise UsageError(f"{args.run}/data_config.json has held-out objects outside the dataset")
    pnp = load_pnp(args.pnp or args.run)
    sup = None if args.no_supervised else load_supervised(args.supervised or args.run)
    for kind, path in [("pnp", args.pnp)] + ([] if args.no_supervised else [("supervised", args.supervised)]):
        header = checkpoint.read_header(checkpoint.resolve(path or args.run, kind))
        trained_on = (header.get("data") or {}).get("fingerprint")
        if trained_on is not None and trained_on != data_cfg.get("fingerprint"):
            raise UsageError(f"{kind} checkpoint {path or args.run} was trained on other data than run {args.run}")
    for name, model in (("pnp", pnp), ("supervised", sup)):
        if model is not None and model.config.n_properties != ds.properties.shape[1]:
            raise CheckpointError(
                f"{name} checkpoint expects {model.config.n_properties} properties, the dataset has {ds.properties.shape[1]}"
            )
    if sup is not None and sup.config.n_hidden == 4 and (sim_cfg is None or (sim_cfg.family is None and sim_cfg.shapes is None)):
        raise UsageError(f"supervised checkpoint reads friction and mass but run {args.run} has no object family")
    results = context_eval.evaluate_context(pnp, sup, ds, np.asarray(val_objects), cfg, sim_cfg)
    plot = args.plot or os.path.join("out", "context.png")
    os.makedirs(os.path.dirname(os.path.abspath(plot)), exist_ok=True)
    context_eval.plot_context(results, plot)
    results = {"command": "context", "run": args.run, "data": data_path, "plot": plot, **results}

    names = list(results["curves"])
    print("context  " + "  ".join(f"{n + ' [mm]':>22}" for n in names), file=sys.stderr if args.json else sys.stdout)
    for i, n in enumerate(results["context"]):
        cells = [f"{results['curves'][k]['pos_error_mm'][i]:9.2f} +- {results['curves'][k]['pos_error_se_mm'][i]:5.2f}" for k in names]
        print(f"{n:7d}  " + "  ".join(f"{c:>22}" for c in cells), file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(results))
    return 0


# --------------------------------------------------------------------------------------------
# run: the closed-loop experiment


def _positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {s!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {s!r}")
    return v


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    from npdpw.experiment import BUDGET_UNITS, ENGINES, FALL_TESTS, PRESETS, TABLE_NAMES
    from npdpw.experiment.config import parse_setting

    p.add_argument("--preset", default=None,
                   help=f"experiment preset: {', '.join(PRESETS)} (default: quick, or shapes with --object; quick: strip "
                        "and ring, paper budgets 1 and 5 s, "
                        "10 trials, about 8 min on a 2-core CPU; paper: open, strip, ring, paper budgets "
                        "0.5 1 2 3 5 10 s, 15 trials, about 45 min; family: the object family's checkpoints "
                        "(checkpoints/box_family), strip and ring, npt pft10 pft30 pft100 oracle greedy, paper budgets "
                        "1 and 5 s, 30 trials, about 25 min; all three plan with the paper's Algorithm 1, search "
                        "preset alg1; lookahead: the default planners, search preset lookahead_fast2 (cheaper "
                        "simulations; its folders from before issue 37 resume with --search preset=lookahead, those of "
                        "lookahead_fast with --search preset=lookahead_fast), on strip, ring and "
                        "sim/tables_json/bend.json, npt pft30 oracle greedy, 1000 simulations per push in the "
                        "MuJoCo C world, 16 trials, about 3 min; offset: the action (angle, contact offset), the "
                        "models of checkpoints/offset (train.py --preset offset), open strip ring bend, oracle npt "
                        "pft30 pft100 centred greedy, search preset lookahead, 1000 simulations per push in the "
                        "MuJoCo C world, 16 trials; pose: goal poses (yaw 45 degrees within 15, position within "
                        "0.1 m; tables open_pose strip_pose ring_pose sim/tables_json/bend_pose.json), oracle npt "
                        "pft30 centred greedy, search preset lookahead, 1000 simulations per push in the MuJoCo C "
                        "world, 16 trials; shapes: objects of any flat shape, a new one per trial (convex polygons "
                        "and L brackets 8-15 cm across, COM at least 8 mm inside the outline), pushed with the action "
                        "(angle, contact offset, length 1-25 cm) with a flat paddle 8 cm wide, the models of "
                        "checkpoints/shapes_paddle (train.py --preset shapes_paddle), open strip ring bend, oracle npt pft30 "
                        "centred greedy, search preset lookahead with npt_latent rollout_mean, 1000 simulations per "
                        "push in the MuJoCo C world, 16 trials; shapes_centre: the same with the 15 cm push through "
                        "the centre and checkpoints/shapes4k (where shapes folders from before issue 45 resume); "
                        "precise: the shapes preset on goal poses within 2 cm and 0.1 rad (open_precise strip_precise "
                        "ring_precise); shapes_capsule, precise_capsule: the same with the capsule pusher and lengths "
                        "1-15 cm (checkpoints/shapes_precise); shapes_stress: the first shape family (5-15 cm, COM "
                        "anywhere in the material; checkpoints/shapes_stress); pose goals with --maps open_pose strip_pose ring_pose "
                        "sim/tables_json/bend_pose.json). The action follows the checkpoint: models trained on contact "
                        "offsets plan (world angle, offset [m]), the offset sampled uniform in +-0.8 (search setting "
                        "offset_fraction) of the contacted face's reach hx|sin r| + hy|cos r| at the block's relative "
                        "angle r, and results.jsonl records each push's offset; the paper's checkpoints plan the "
                        "angle only. The flags below override the preset")
    p.add_argument("--maps", nargs="+", metavar="TABLE", help=f"tables ({', '.join(TABLE_NAMES)} or a JSON file)")
    p.add_argument("--planners", nargs="+", metavar="NAME",
                   help="planners: npt, pft<N> (e.g. pft10 pft30 pft100; pft<N>rs resamples), oracle, centred (the "
                        "oracle's search with its one particle at COM (0, 0): a planner that assumes a uniform block), "
                        "greedy, random")
    p.add_argument("--budgets", nargs="+", type=_positive_float, metavar="B",
                   help="planning budgets per push, in --budget-unit, which must be given with them (the presets "
                        "count in paper-s: quick, paper, family, or simulations: lookahead)")
    p.add_argument("--budget-unit", choices=BUDGET_UNITS,
                   help="unit of --budgets: seconds of planning on this machine, simulations per push, or paper: "
                        "the simulations the paper's planner ran in that many seconds (Table I, interpolated; "
                        "default: the preset's, seconds unless it says otherwise)")
    p.add_argument("--trials", type=_int_at_least(1), help="trials per table x planner x budget")
    p.add_argument("--seed", type=int, help="seed of the blocks (COM), world noise and planners (default: 0)")
    p.add_argument("--max-steps", type=_int_at_least(1), help="pushes per trial at most (default: 30)")
    p.add_argument("--engine", choices=("auto",) + ENGINES,
                   help="the world: auto (default: MJX on an accelerator, MuJoCo C on a CPU), mjx, or mujoco "
                        "(MuJoCo C; the same physics, about 10x faster on a CPU)")
    p.add_argument("--search", nargs="+", action="extend", type=parse_setting, metavar="KEY=VALUE",
                   help="search settings on top of the preset's, e.g. preset=alg1 (the paper's Algorithm 1) or "
                        "preset=lookahead (the default's named set), k_action=1 final_action=visits "
                        "rollout_extra=0 leaf_value=geodesic (DPWConfig fields and rollout_depth / rollout_policy / "
                        "rollout_candidates / rollout_extra / leaf_value / leaf_speed / observed_start / "
                        "decoder_calibration (false: the PNP decoder's sd as trained, as every sweep before issue 18's "
                        "fix; true, the presets': times the checkpoint's pnp/calibration.json) / offset_fraction (with "
                        "offset models: the share of the face's reach offsets are sampled in, default 0.8) / fall_at_com (the oracle's and "
                        "PFT-DPW's simulated falls at the particle's COM, as the world's; default false) / resample_particles (PFT-DPW's "
                        "filter resamples, as pft<N>rs; lookahead true, alg1 false) / npt_latent (how NPT-DPW's tree reads the "
                        "PNP's latent: sample, Algorithm 1's z ~ q per step, kept by its rollout; mean: q's mean in both; "
                        "rollout_mean: a drawn z in the step, q's mean in the rollout, the shapes presets') / fall_margin (m: "
                        "a simulated fall once a point that far from the centre leaves the table, for planners "
                        "without a COM; default 0, the centre's test); leaf_value=learned reads the checkpoint's leaf value "
                        "networks (value/*.npz, train.py --preset value; box models, position goals, tree planners), "
                        "with rollout_depth=0 in place of the rollout; rollout_model=distilled: NPT-DPW's rollouts predict "
                        "with the checkpoint's distilled decoder (rollout_decoder/pnp.npz, train.py --preset "
                        "rollout_decoder; default model, the PNP's own) / rollout_draws (batched: a rollout's random "
                        "numbers drawn at once; default per_push); prepare_at=2 encodes an NPT-DPW node at its second "
                        "expansion; preset=lookahead_fast is the lookahead with those three; npt_history=8: NPT-DPW's tree "
                        "beliefs hold 8 history slots while a trial's real pushes and the tree's depth fit (default 0: "
                        "all); preset=lookahead_fast2 is lookahead_fast with prepare_at=3 rollout_candidates=4 "
                        "npt_history=8, the lookahead experiment's; aimed_fraction (with the shape models' action "
                        "(angle, offset, length)): the share of sampled pushes aimed at the goal, their angle about the "
                        "way there and their length about the distance left (0 samples all uniform); values are "
                        "JSON: numbers, true/false, null, or text; repeated --search options add up)")
    p.add_argument("--fall-test", choices=FALL_TESTS,
                   help="when the block fell off: com (default: its centre of mass left the table, so it tips over "
                        "the edge) or centre (its geometric centre did: every sweep before issue 18; resume those "
                        "folders with it)")
    p.add_argument("--fall-penalty", type=float, metavar="P",
                   help="what a fall costs, in the world's rewards and the planners' (default: each table's own, "
                        "Eq. 1's 100); the tables keep their names, so sweeps at several penalties push the same blocks")
    p.add_argument("--run", dest="checkpoint",
                   help=f"training run folder with the models (default: the preset's; {SHIPPED_RUN} for quick)")
    p.add_argument("--object", metavar="FILE",
                   help="push your own flat object in every trial: a JSON file of its outline (vertices [m]), height "
                        "and optionally its hidden com, friction and mass (the format of sim/objects_json/l_bracket.json; "
                        "hidden values left out are drawn from the shape family per trial); planned with the shape "
                        "models (the shapes preset's checkpoints/shapes_paddle: the action (angle, offset, length) with "
                        "a flat paddle; --preset shapes_capsule, shapes_centre or --run checkpoints/shapes_offset for "
                        "the others)")
    p.add_argument("--out", help="results folder (default: out/<preset>); an existing one of the same experiment resumes")
    p.add_argument("--workers", type=_int_at_least(0),
                   help="worker processes, each pinned to its share of the cores; 0: in this process "
                        "(default: 2 for the quick preset on a machine with 2+ cores, else 0)")
    p.add_argument("--ray", metavar="ADDRESS", help="run trials on a Ray cluster (auto: the running one, else a local one)")
    p.add_argument("--lockstep", type=_int_at_least(0), default=0, metavar="N",
                   help="run N trials at a time in each process, their searches' model calls as one jitted call "
                        "per round (records equal the one-at-a-time ones bit for bit, but for their clocks); "
                        "simulation or paper budgets only (default: 0, one trial at a time)")
    p.add_argument("--trial-timeout", type=_positive_float, metavar="SECONDS",
                   help="with --workers: a trial running longer is failed and its worker killed and replaced "
                        "(count a planner's first compilation, tens of seconds; default: no limit)")
    p.add_argument("--retry-failed", action="store_true", help="also re-run trials the folder has recorded as failed")
    p.add_argument("--no-figures", action="store_true", help="skip results.png, example_plan.png and episode.gif")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary rows as JSON on the last line")


def _budget_line(cfg) -> str:
    """What the budgets are, resolved: seconds of planning, simulations, or each planner's paper count."""
    from npdpw.experiment import paper_simulations

    budgets = " ".join(f"{b:g}" for b in cfg.budgets)
    if cfg.budget_unit == "seconds":
        return f"budgets {budgets} s of planning per push"
    if cfg.budget_unit == "simulations":
        return f"budgets {budgets} simulations per push"
    def count(p, b):
        try:
            return str(paper_simulations(p, b))
        except ValueError:  # a planner the paper has no count for (refused when its trials run)
            return "?"

    counts = ", ".join(f"{p} {'/'.join(count(p, b) for b in cfg.budgets)}" for p in cfg.planners)
    return f"budgets {budgets} paper-s per push: simulations {counts}"


def _object_file(path: str) -> dict:
    """The JSON object of a user's object file, checked (`sim.shapes.load_shape`: one line naming the
    file and the field that is wrong)."""
    from sim import shapes as sim_shapes

    document = sim_shapes.read_object_file(path)
    sim_shapes.parse_shape(document, source=path)  # ConfigError naming the file and the field
    return document


def run_run(args: argparse.Namespace) -> int:
    from npdpw import experiment
    from npdpw.analysis import report
    from sim.cache import enable_compilation_cache

    user_object = _object_file(args.object) if args.object else None
    preset_unit = experiment.PRESETS.get(args.preset, {}).get("budget_unit", "seconds")
    if args.budgets and args.budget_unit is None and preset_unit != "seconds":
        # a bare number reads as seconds to a new user; the preset's unit is something else
        raise UsageError(f"--budgets {' '.join(f'{b:g}' for b in args.budgets)} needs --budget-unit: the "
                         f"{args.preset} preset counts budgets in {preset_unit} "
                         f"({'the paper Table I simulations of that many seconds' if preset_unit == 'paper' else 'search simulations per push'}); "
                         "say --budget-unit seconds, simulations or paper")
    cfg = experiment.preset(args.preset, tables=args.maps, planners=args.planners, budgets=args.budgets,
                            budget_unit=args.budget_unit, trials=args.trials, seed=args.seed,
                            max_steps=args.max_steps, engine=args.engine, checkpoint=args.checkpoint,
                            search=dict(args.search) if args.search else None, fall_test=args.fall_test,
                            fall_penalty=args.fall_penalty, user_object=user_object)
    out = args.out or os.path.join("out", args.preset)
    workers = experiment.default_workers(args.preset) if args.workers is None and not args.ray else (args.workers or 0)
    # every check (the preset's own models trained, workers, lockstep, the checkpoint, the folder) before anything is written
    plan = experiment.prepare_sweep(cfg, out, workers=workers, ray_address=args.ray, trial_timeout=args.trial_timeout,
                                    lockstep=args.lockstep, preset=args.preset)
    enable_compilation_cache()  # JAX's persistent cache, shared with the simulator's CLIs
    n = len(cfg.specs())
    print(f"{n} trials ({len(cfg.tables)} tables x {len(cfg.planners)} planners x {len(cfg.budgets)} budgets x "
          f"{cfg.trials}), {len(plan.records)} already in {out}; "
          f"{f'{workers} worker processes' if workers else 'Ray' if args.ray else 'in this process'}"
          f"{f', {args.lockstep} trials in lockstep each' if args.lockstep else ''}; "
          f"{_budget_line(cfg)}", file=sys.stderr)
    outcome = experiment.run_plan(plan, progress=not args.no_progress, retry_failed=args.retry_failed)
    figures = [] if args.no_figures else report.write_figures(out, outcome.rows, outcome.records, paired=outcome.paired)
    stream = sys.stderr if args.json else sys.stdout
    print(experiment.summary_markdown(outcome.rows), file=stream, end="")
    if outcome.paired:
        print("\n" + experiment.paired_markdown(outcome.paired), file=stream, end="")
    if outcome.claim:
        print("\n" + experiment.claim_markdown(outcome.claim), file=stream, end="")
    print(f"ran {outcome.ran} trials, skipped {outcome.skipped} finished, {outcome.failed} failed; wrote "
          f"{', '.join([experiment.RESULTS, experiment.SUMMARY_MD, experiment.SUMMARY_CSV] + figures)} in {out}",
          file=stream)
    if args.json:
        print(json.dumps({"command": "run", "out": out, "ran": outcome.ran, "skipped": outcome.skipped,
                          "failed": outcome.failed, "rows": outcome.rows, "paired": outcome.paired,
                          "claim": outcome.claim}))
    if outcome.failed:
        print(f"evaluate.py run: {outcome.failed} trials crashed twice and are recorded as failed in "
              f"{os.path.join(out, experiment.RESULTS)}", file=sys.stderr)
        return 1
    return 0


# --------------------------------------------------------------------------------------------
# report


def add_report_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", metavar="DIR", help="results folder of `evaluate.py run` (context.png, throughput.json "
                                              "in it are included)")
    p.add_argument("--no-figures", action="store_true", help="do not redraw the figures")


def run_report(args: argparse.Namespace) -> int:
    from npdpw.analysis import report

    print(report.write_report(args.dir, figures=not args.no_figures))
    return 0


# --------------------------------------------------------------------------------------------
# throughput (npdpw/analysis/throughput.py owns its arguments; imported only when this command is chosen)


def _throughput_module():
    import importlib

    try:
        return importlib.import_module("npdpw.analysis.throughput")
    except ModuleNotFoundError as e:
        if e.name != "npdpw.analysis.throughput":
            raise
        return None


def add_throughput_arguments(p: argparse.ArgumentParser) -> None:
    mod = _throughput_module()
    if mod is not None:
        mod.add_arguments(p)


def run_throughput(args: argparse.Namespace) -> int:
    mod = _throughput_module()
    if mod is None:
        raise UsageError("the throughput benchmark (npdpw/analysis/throughput.py) is not in this tree yet")
    return mod.run(args)


# --------------------------------------------------------------------------------------------

SUBCOMMANDS: dict[str, tuple[str, Callable, Callable]] = {
    "run": ("closed-loop experiment: planners push blocks to the goal (paper Fig. results)", add_run_arguments, run_run),
    "report": ("assemble a results folder into one markdown page with its figures", add_report_arguments, run_report),
    "context": ("prediction error vs number of context pushes (paper figure)", add_context_arguments, run_context),
    "throughput": ("planner throughput: simulations per second (npdpw/analysis/throughput.py)", add_throughput_arguments,
                   run_throughput),
}
# Subcommands whose arguments come from a module that is slow to import: added only when chosen.
LAZY = {"throughput"}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    p = _Parser(prog="evaluate.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (help_text, add_arguments, _) in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if name not in LAZY or name == command:
            add_arguments(sp)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(command)
    args = parser.parse_args(argv or ["run"])  # no arguments: the quick experiment, the README's main job
    if args.command is None:
        parser.print_help()
        return 0
    if args.command == "run" and args.preset is None:  # a user's object plans with the shape models
        args.preset = "shapes" if args.object else "quick"
    from npdpw.models.checkpoint import CheckpointError
    from sim.dataset import DatasetError

    try:
        return SUBCOMMANDS[args.command][2](args)
    except (UsageError, CheckpointError, DatasetError, ValueError) as e:
        print(f"evaluate.py {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
