"""Train the learned models: the Pushing Neural Process and the supervised observation model.

    python train.py                          # default preset: data/pushes.npz -> runs/default
    python train.py --preset tiny            # a smoke run in well under a minute
    python train.py --preset box_family      # the object family: data/box_family.npz -> runs/box_family
    python train.py --preset offset          # (angle, contact offset) actions: data/pushes_offset.npz -> runs/offset
    python train.py --preset value           # the leaf value network of checkpoints/default (issue 37)
    python train.py --preset rollout_decoder # a small decoder for NPT-DPW's rollouts, distilled from the PNP (issue 37)
    python train.py --model pnp --resume     # continue an interrupted run exactly
    python train.py --data my.npz --out runs/mine --overwrite

The dataset is generated with the simulator (`sim.datagen.generate`) when the preset's default
file is missing. The run folder layout is described in `npdpw/models/training.py`. The last line printed
is a JSON summary.

``--preset value`` trains no push model: it rolls the lookahead search's rollout out through the
supervised model of the run in ``--out`` (default checkpoints/default) at poses on many tables,
and through its PNP decoder, fits a leaf value network to each model's returns
(`npdpw.models.value_training`) and writes ``value/supervised.npz``, ``value/pnp.npz`` and
``value/metrics.json`` (their calibration on held-out tables) into that run. Planners read
them with ``--search leaf_value=learned`` (``rollout_depth=0``: no rollout at all).

``--preset rollout_decoder`` trains no push model either: it distils the PNP decoder of the run in
``--out`` (default checkpoints/default) into a narrower MLP (`npdpw.models.distilled`) and writes
``rollout_decoder/pnp.npz`` and ``rollout_decoder/metrics.json`` (its error against the PNP's on
held-out inputs). NPT-DPW's rollouts read it with ``--search rollout_model=distilled``.

Exit codes: 0 done, 1 diverged (NaN loss), 2 bad input, 130 interrupted (``--resume`` continues).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import threading


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2
        self.exit(2, f"{self.prog}: error: {message}\n")


def _positive_int(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {s!r}")
    return v


def _positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {s!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {s!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    from npdpw.models.training import PRESETS  # cheap: no jit at import

    p = _Parser(prog="train.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted([*PRESETS, "value", "rollout_decoder"]), default="default",
                   help="model, data and schedule sizes (default: default); value: the leaf value network of the run in "
                        "--out; rollout_decoder: the distilled rollout decoder of the run in --out")
    p.add_argument("--model", choices=["pnp", "supervised", "both"], default="both", help="which model(s) to train (default: both)")
    p.add_argument("--data", help="dataset .npz (default: the preset's, generated if missing)")
    p.add_argument("--out", help="run folder (default: runs/<preset>)")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation, batches and the train/validation split")
    p.add_argument("--steps", type=_positive_int, help="training steps of each model (default: the preset's)")
    p.add_argument("--batch-size", type=_positive_int, help="objects per step (default: the preset's)")
    p.add_argument("--lr", type=_positive_float, help="peak learning rate (default: the preset's)")
    p.add_argument("--latent-dim", type=_positive_int, help="PNP latent size Z (default: the preset's, 5)")
    p.add_argument("--deterministic-path", action="store_true", help="add the ANP deterministic cross-attention path to the PNP")
    p.add_argument("--objects", type=_positive_int, help="objects to simulate when generating the dataset")
    p.add_argument("--pushes", type=_positive_int, help="pushes per object when generating the dataset")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--overwrite", action="store_true", help="replace the results already in --out")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def load_or_generate(path: str, default_path: str, n_objects: int, n_pushes: int, seed: int, progress: bool,
                     sim_preset: str = "default", offset_fraction: float = 0.0, per_shape: int = 1,
                     length_range: tuple[float, float] | None = None):
    """Load `path`; when it is the preset's default file and missing, simulate it first."""
    from sim.dataset import DatasetError, load_dataset, save_dataset

    if os.path.exists(path):
        return load_dataset(path)
    if os.path.abspath(path) != os.path.abspath(default_path):
        raise DatasetError(f"no dataset at {path} (omit --data to generate the preset's dataset)")
    try:  # lazily: the simulator is heavy and optional for training on an existing file
        from sim import datagen
        from sim.config import preset
    except ImportError as e:
        raise DatasetError(f"no dataset at {path} and the simulator cannot generate one ({e})") from None
    print(f"generating {n_objects} objects x {n_pushes} pushes into {path} ...", file=sys.stderr)
    ds = datagen.generate(preset(sim_preset), n_objects, n_pushes, seed, progress=progress,
                          offset_fraction=offset_fraction, per_shape=per_shape, length_range=length_range)
    save_dataset(path, ds)
    return ds


def _train_derived(args) -> int:
    """``--preset value`` (the leaf value networks) or ``--preset rollout_decoder`` (the distilled
    rollout decoder): a network fitted to the models of the run folder --out (checkpoints/default),
    written into it."""
    from npdpw.models.checkpoint import CheckpointError
    from npdpw.models.training import OutputExistsError

    if args.preset == "value":
        from npdpw.models import value_training
        cfg, train = value_training.ValueTrainConfig(seed=args.seed), value_training.train_value
    else:
        from npdpw.models import distilled
        cfg, train = distilled.DistillTrainConfig(seed=args.seed), distilled.train_distilled
    if args.resume or args.model != "both" or args.data:
        print(f"train.py: error: --preset {args.preset} takes --out, --seed, --steps, --batch-size, --lr, --overwrite only",
              file=sys.stderr)
        return 2
    run = args.out or "checkpoints/default"
    overrides = {k: v for k, v in (("steps", args.steps), ("batch_size", args.batch_size), ("learning_rate", args.lr))
                 if v is not None}
    cfg = dataclasses.replace(cfg, **overrides)
    try:
        result = train(run, cfg, overwrite=args.overwrite, progress=not args.no_progress,
                       log=lambda s: print(s, file=sys.stderr))
    except (CheckpointError, OutputExistsError, ValueError) as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({"out": result["out"], "preset": args.preset, "fingerprint": result["fingerprint"],
                      "heldout": result["heldout"]}))
    return 0


def _terminate(signum, frame):  # SIGTERM saves the last state like Ctrl-C
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.resume and args.overwrite:
        print("train.py: error: --resume and --overwrite exclude each other", file=sys.stderr)
        return 2

    from npdpw.models import training
    from npdpw.models.checkpoint import CheckpointError
    from sim.cache import enable_compilation_cache
    from sim.dataset import DatasetError

    enable_compilation_cache()  # JAX's persistent cache, shared with the simulator's CLIs
    if args.preset in ("value", "rollout_decoder"):
        return _train_derived(args)
    preset = training.PRESETS[args.preset]
    data_path = args.data or preset.data.path
    out = args.out or os.path.join("runs", preset.name)
    kinds = ("pnp", "supervised") if args.model == "both" else (args.model,)
    progress = not args.no_progress
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if in_main_thread else None
    try:
        ds = load_or_generate(
            data_path, preset.data.path, args.objects or preset.data.n_objects, args.pushes or preset.data.n_pushes,
            preset.data.seed, progress, preset.data.sim_preset, preset.data.offset_fraction, preset.data.per_shape,
            preset.data.length_range,
        )
        training.check_data_for_preset(ds, preset)
        overrides = {k: v for k, v in (("steps", args.steps), ("batch_size", args.batch_size), ("learning_rate", args.lr)) if v is not None}
        train_configs = {
            kind: dataclasses.replace(getattr(preset, f"{kind}_train"), seed=args.seed, **overrides) for kind in kinds
        }
        pnp_overrides = {}
        if args.latent_dim is not None:
            pnp_overrides["latent_dim"] = args.latent_dim
        if args.deterministic_path:
            pnp_overrides["deterministic_path"] = True
        preset = dataclasses.replace(preset, pnp=dataclasses.replace(preset.pnp, **pnp_overrides))
        results = training.train_run(
            ds, out, kinds=kinds, train_configs=train_configs, preset=preset, data_path=data_path,
            val_fraction=preset.data.val_fraction, split_seed=args.seed, resume=args.resume,
            overwrite=args.overwrite, progress=progress, log=lambda s: print(s, file=sys.stderr),
        )
    except (DatasetError, CheckpointError, training.OutputExistsError, ValueError) as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 2
    except training.TrainingDiverged as e:
        print(f"train.py: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"train.py: interrupted; the last state is saved, continue with --resume --out {out}", file=sys.stderr)
        return 130
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)
    print(json.dumps({"out": out, "data": data_path, "preset": args.preset, "models": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
