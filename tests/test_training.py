"""Training loop and CLIs: a tiny run lowers the loss, refuses to clobber results, stops on NaN;
`evaluate.py context` reports curves and rejects bad input with exit code 2."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os

import numpy as np
import pytest

import evaluate
import train
from npdpw.models import training
from sim.dataset import save_dataset
from test_pnp import tiny_configs, tiny_dataset


def _digest(path) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """`python train.py --preset tiny` on the synthetic tiny dataset: (data path, run folder)."""
    root = tmp_path_factory.mktemp("tiny")
    data = root / "pushes.npz"
    save_dataset(data, tiny_dataset())
    out = root / "run"
    assert train.main(["--preset", "tiny", "--data", str(data), "--out", str(out), "--no-progress"]) == 0
    return data, out


def _val_losses(path) -> list[float]:
    with open(path) as f:
        return [json.loads(line)["val"]["loss"] for line in f]


def test_tiny_run_writes_checkpoints_and_lowers_the_loss(tiny_run):
    _, out = tiny_run
    for kind in ("pnp", "supervised"):
        for name in ("best.npz", "last.npz", "config.json", "metrics.jsonl"):
            assert (out / kind / name).exists(), (kind, name)
        losses = _val_losses(out / kind / "metrics.jsonl")
        assert losses[-1] < losses[0] - 0.1, (kind, losses)
    split = json.loads((out / "data_config.json").read_text())
    assert len(split["val_objects"]) == 12 and not set(split["val_objects"]) & set(split["train_objects"])


def test_existing_results_are_never_overwritten_silently(tiny_run, capsys):
    data, out = tiny_run
    before = _digest(out / "pnp" / "best.npz")
    assert train.main(["--preset", "tiny", "--data", str(data), "--out", str(out), "--no-progress"]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
    assert len(errors) == 1 and "--resume" in errors[0] and "--overwrite" in errors[0], errors
    assert _digest(out / "pnp" / "best.npz") == before
    # A finished run resumes as a no-op.
    assert train.main(["--preset", "tiny", "--data", str(data), "--out", str(out), "--no-progress", "--resume"]) == 0
    assert _digest(out / "pnp" / "best.npz") == before


def test_nan_loss_stops_the_run_and_keeps_the_good_checkpoint(tmp_path):
    ds = tiny_dataset()
    train_idx, val_idx = training.split_objects(ds.n_objects, 0.25, 0)
    train_ds, val_ds = ds.subset(train_idx), ds.subset(val_idx)
    spec, cfg, tc = training.MODELS["pnp"], tiny_configs()["pnp"], training.PRESETS["tiny"].pnp_train
    out = str(tmp_path / "pnp")
    info = {"fingerprint": "test"}
    summary = training.fit(spec, cfg, tc, train_ds, val_ds, out, data_info=info, progress=False, stop_at_step=8)
    assert summary["steps"] == 8 and not summary["complete"]
    digests = {name: _digest(os.path.join(out, name)) for name in ("best.npz", "last.npz")}
    poisoned = dataclasses.replace(train_ds, outcomes=np.full_like(train_ds.outcomes, np.nan))
    with pytest.raises(training.TrainingDiverged, match="loss is nan at step 8"):
        training.fit(spec, cfg, tc, poisoned, val_ds, out, data_info=info, resume=True, progress=False)
    assert digests == {name: _digest(os.path.join(out, name)) for name in digests}
    # Resuming into another config is refused, naming the difference.
    with pytest.raises(training.CheckpointError, match="learning_rate"):
        training.fit(spec, cfg, dataclasses.replace(tc, learning_rate=1e-4), train_ds, val_ds, out,
                     data_info=info, resume=True, progress=False)


def test_evaluate_context_reports_all_curves(tiny_run, capsys, tmp_path):
    _, out = tiny_run
    plot = tmp_path / "context.png"
    argv = ["context", "--run", str(out), "--max-context", "4", "--samples", "4", "--particles", "64",
            "--plot", str(plot), "--json"]
    assert evaluate.main(argv) == 0
    results = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert results["context"] == [0, 1, 2, 3, 4] and results["n_objects"] == 12
    assert set(results["curves"]) == {"pnp_sample", "pnp_mean", "true_com", "pf"}
    for curve in results["curves"].values():
        assert len(curve["pos_error_mm"]) == 5 and np.all(np.isfinite(curve["pos_error_mm"] + curve["nll"]))
        assert np.all(np.asarray(curve["pos_error_se_mm"]) >= 0)
    assert set(results["goal"]["pnp_mean"]) == {"ratio_to_own_0", "ratio_to_true_com", "met"}
    assert plot.stat().st_size > 1000


def test_bad_input_gives_one_line_and_exit_code_2(tiny_run, tmp_path, capsys):
    _, out = tiny_run
    cases = [
        ["context", "--run", str(tmp_path / "missing")],
        ["context", "--run", str(out), "--pnp", str(out / "supervised" / "best.npz")],
        ["context", "--run", str(out), "--max-context", "10"],  # needs more than 10 pushes per object
    ]
    for argv in cases:
        assert evaluate.main(argv) == 2, argv
        errors = [line for line in capsys.readouterr().err.splitlines() if "error" in line]
        assert len(errors) == 1 and errors[0].startswith("evaluate.py context: error:"), errors
    for argv in (["context", "--max-context", "0"], ["context", "--particles", "x"], ["nope"]):
        with pytest.raises(SystemExit) as e:
            evaluate.main(argv)
        assert e.value.code == 2
        assert len([line for line in capsys.readouterr().err.splitlines() if "error" in line]) == 1
    assert train.main(["--data", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "x")]) == 2
    assert "no dataset" in capsys.readouterr().err


@pytest.mark.parametrize("script,cases", [
    ("train.py", [([], "--resume")]),
    ("evaluate.py", [([], "COMMAND"), (["run"], "--workers"), (["report"], "--no-figures"),
                     (["context"], "--max-context")]),
])
def test_help_of_each_script_and_subcommand_exits_0_with_its_usage(capsys, script, cases):
    """``--help`` prints each command's usage (with one of its own options) and exits with code 0."""
    main = {"train.py": train.main, "evaluate.py": evaluate.main}[script]
    for argv, option in cases:
        with pytest.raises(SystemExit) as e:
            main([*argv, "--help"])
        assert e.value.code == 0, argv
        out = capsys.readouterr().out
        assert out.startswith(f"usage: {' '.join([script, *argv])} ") and option in out, (argv, out[:200])
