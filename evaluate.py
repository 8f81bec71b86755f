"""Evaluate trained models. Subcommands:

    python evaluate.py context [--run checkpoints/default] [--json]   prediction error vs context pushes

`context` reproduces the paper's figure "error vs context pushes" on the run's held-out objects
(see `npdpw/context_eval.py`), writes a PNG and, with --json, prints the results as the last line.
Bad input (missing or mismatched checkpoint, dataset or numbers) prints one line and exits with 2.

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
    p.add_argument("--particles", type=_int_at_least(1), default=1000, help="COM particles of the filter (default: 1000)")
    p.add_argument("--objects", type=_int_at_least(1), help="evaluate at most this many held-out objects (default: all)")
    p.add_argument("--seed", type=int, default=0, help="seed of push order, z samples and particles")
    p.add_argument("--plot", help="PNG path (default: out/context.png)")
    p.add_argument("--json", action="store_true", help="print the results as JSON on the last line")


def run_context(args: argparse.Namespace) -> int:
    import numpy as np

    from npdpw import checkpoint, context_eval, training
    from npdpw.checkpoint import CheckpointError
    from npdpw.pnp import load_pnp
    from npdpw.supervised import load_supervised
    from sim.cache import enable_compilation_cache
    from sim.dataset import load_dataset

    enable_compilation_cache()  # JAX's persistent cache, shared with the simulator's CLIs
    cfg = context_eval.ContextEvalConfig(
        max_context=args.max_context, latent_samples=args.samples, particles=args.particles,
        max_objects=args.objects, seed=args.seed, goal_context=min(10, args.max_context),
    )
    data_cfg, _, val_objects = training.load_run_split(args.run)
    data_path = args.data or data_cfg.get("path")
    if not data_path:
        raise UsageError(f"{args.run}/data_config.json names no dataset; pass --data")
    if not args.data and not os.path.isabs(data_path):
        data_path = os.path.join(args.run, data_path)  # a shipped run names its dataset relative to itself
    ds = load_dataset(data_path)
    if training.dataset_fingerprint(ds) != data_cfg.get("fingerprint"):
        raise UsageError(f"dataset {data_path} is not the one run {args.run} was trained on (fingerprint differs)")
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
    results = context_eval.evaluate_context(pnp, sup, ds, np.asarray(val_objects), cfg)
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

SUBCOMMANDS: dict[str, tuple[str, Callable, Callable]] = {
    "context": ("prediction error vs number of context pushes (paper figure)", add_context_arguments, run_context),
}


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="evaluate.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (help_text, add_arguments, _) in SUBCOMMANDS.items():
        add_arguments(sub.add_parser(name, help=help_text, description=help_text))
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    from npdpw.checkpoint import CheckpointError
    from sim.dataset import DatasetError

    try:
        return SUBCOMMANDS[args.command][2](args)
    except (UsageError, CheckpointError, DatasetError, ValueError) as e:
        print(f"evaluate.py {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
