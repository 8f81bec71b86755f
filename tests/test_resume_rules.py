"""The rules of train.py that protect a training run folder (issue 47, item 2): resuming only on the
data and split it was trained on, `--overwrite` clearing the other models' stale results, the
arguments `--preset value|rollout_decoder` refuse, a diverged loss (exit 1) and an interruption,
Ctrl-C or SIGTERM (the last state saved, exit 130).

Every run is `train.main` in this process on the tiny synthetic dataset of tests/test_pnp.py (the
one tests/test_training.py trains on, so the compiled steps are shared), the supervised model only
(its steps compile in about 2 s, the PNP's in 10 to 15: the rules are the same for both), for 4
steps. Interruptions and divergence are made on purpose at a known step by wrapping
`training.train_step`. Each refusal is checked for its exit code, its one-line message and a
folder left as it was (bytes and mtimes).
Already tested elsewhere, not repeated: a folder with results is refused without --resume or
--overwrite, and a finished run resumes as a no-op (test_training.py); a NaN loss raised by
`training.fit`, and resuming into another train config (test_training.py); a resume continues the
run exactly at the function level (test_checkpoint.py); `train_value` and `train_distilled` refuse
an existing network without overwrite as functions (test_value.py, test_distilled.py).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import threading

import jax.numpy as jnp
import numpy as np
import pytest

import train
from npdpw.models import checkpoint, training
from sim.dataset import save_dataset
from test_folder_rules import snapshot  # {relative path: (bytes, mtime_ns)}: nothing changed
from test_pnp import tiny_dataset

TINY = ["--preset", "tiny", "--model", "supervised", "--steps", "4", "--no-progress"]
SHIPPED = os.path.join(os.path.dirname(__file__), "..", "checkpoints")


def error_lines(capsys) -> list[str]:
    return [line for line in capsys.readouterr().err.splitlines() if "error" in line]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """(dataset A, dataset B): the tiny dataset, and the same with one held-out object's first push
    moved by 1 mm: other data (another fingerprint) whose training split, and so its statistics and
    compiled steps, are A's."""
    root = tmp_path_factory.mktemp("data")
    a = tiny_dataset()
    _, val_idx = training.split_objects(a.n_objects, training.PRESETS["tiny"].data.val_fraction, 0)
    outcomes = np.array(a.outcomes)
    outcomes[val_idx[0], 0, 0] += 1e-3
    b = dataclasses.replace(a, outcomes=outcomes)
    assert training.dataset_fingerprint(a) != training.dataset_fingerprint(b)
    save_dataset(root / "a.npz", a)
    save_dataset(root / "b.npz", b)
    return root / "a.npz", root / "b.npz"


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory):
    """A finished tiny run (the supervised model, 4 steps) on dataset A."""
    out = tmp_path_factory.mktemp("trained") / "run"
    assert train.main([*TINY, "--data", str(data[0]), "--out", str(out)]) == 0
    return out


@pytest.fixture
def run(trained, tmp_path):
    """A copy of the finished run (mtimes kept) that a test may change."""
    dst = tmp_path / "run"
    shutil.copytree(trained, dst)
    return dst


# ------------------------------------------------------------------------------------- resume


@pytest.mark.parametrize("case", ["other data", "another split", "no data_config"])
def test_resume_is_refused_on_other_data_another_split_or_without_data_config(run, data, capsys, case):
    argv = [*TINY, "--data", str(data[0]), "--out", str(run), "--resume"]
    if case == "other data":
        argv[argv.index(str(data[0]))] = str(data[1])
        message = "it was trained on other data or another split"
    elif case == "another split":
        argv += ["--seed", "1"]  # the split's seed
        message = "it was trained on other data or another split"
    else:
        os.remove(run / checkpoint.DATA_CONFIG)
        message = f"it has no {checkpoint.DATA_CONFIG}"
    before = snapshot(run)
    assert train.main(argv) == 2
    errors = error_lines(capsys)
    assert len(errors) == 1 and errors[0].startswith("train.py: error: cannot resume") and message in errors[0], errors
    assert snapshot(run) == before


def test_resume_is_refused_on_another_validation_fraction(run, data):
    """The split is (val_fraction, split_seed): the fraction train.py takes from the preset, so
    through `train_run`."""
    ds = tiny_dataset()
    before = snapshot(run)
    tc = {"supervised": dataclasses.replace(training.PRESETS["tiny"].supervised_train, steps=4)}
    with pytest.raises(checkpoint.CheckpointError, match="other data or another split"):
        training.train_run(ds, str(run), kinds=("supervised",), train_configs=tc, preset=training.PRESETS["tiny"],
                           data_path=str(data[0]), val_fraction=0.5, resume=True, progress=False, log=lambda s: None)
    assert snapshot(run) == before


# ------------------------------------------------------------------------------------- overwrite


def test_resume_with_overwrite_is_refused(run, data, capsys):
    before = snapshot(run)
    assert train.main([*TINY, "--data", str(data[0]), "--out", str(run), "--resume", "--overwrite"]) == 2
    errors = error_lines(capsys)
    assert errors == ["train.py: error: --resume and --overwrite exclude each other"], errors
    assert snapshot(run) == before


def test_overwrite_on_other_data_deletes_the_other_models_stale_results(run, data):
    """`--model supervised --overwrite` retrains the supervised model; on the run's own data the
    PNP is kept as it was, on other data it is deleted (it was trained on data the run no longer
    names). The PNP: checkpoints/default's, copied in (what it holds does not matter to the rule)."""
    def fingerprint(path):
        return json.loads(path.read_text())["fingerprint"]

    shutil.copytree(os.path.join(SHIPPED, "default", "pnp"), run / "pnp")
    pnp_before = {k: v for k, v in snapshot(run).items() if k.startswith("pnp" + os.sep)}
    assert pnp_before
    argv = [*TINY, "--out", str(run), "--overwrite"]
    sup_before = (run / "supervised" / "best.npz").stat().st_mtime_ns
    assert train.main([*argv, "--data", str(data[0])]) == 0
    assert (run / "supervised" / "best.npz").stat().st_mtime_ns != sup_before  # retrained
    assert {k: v for k, v in snapshot(run).items() if k.startswith("pnp" + os.sep)} == pnp_before
    fp_a = fingerprint(run / checkpoint.DATA_CONFIG)

    assert train.main([*argv, "--data", str(data[1])]) == 0
    assert not (run / "pnp").exists()
    fp_b = fingerprint(run / checkpoint.DATA_CONFIG)
    assert fp_b != fp_a
    sup = json.loads((run / "supervised" / "config.json").read_text())
    assert sup["data"]["fingerprint"] == fp_b
    assert checkpoint.read_header(run / "supervised" / "best.npz")["data"]["fingerprint"] == fp_b


# ------------------------------------------------------------------------------------- derived presets


def copy_run(tmp_path, name: str, *extra: str):
    """A copy of checkpoints/<name>'s data_config.json, models and ``extra`` folders (mtimes kept)."""
    run = tmp_path / name
    run.mkdir()
    shutil.copy2(os.path.join(SHIPPED, name, checkpoint.DATA_CONFIG), run / checkpoint.DATA_CONFIG)
    for sub in ("pnp", "supervised", *extra):
        shutil.copytree(os.path.join(SHIPPED, name, sub), run / sub)
    return run


@pytest.mark.parametrize("preset", ["value", "rollout_decoder"])
@pytest.mark.parametrize("extra", [["--resume"], ["--model", "pnp"], ["--data", "x.npz"]], ids=["resume", "model", "data"])
def test_derived_presets_refuse_resume_model_and_data(run, capsys, preset, extra):
    before = snapshot(run)
    assert train.main(["--preset", preset, "--out", str(run), "--no-progress", *extra]) == 2
    errors = error_lines(capsys)
    assert errors == [f"train.py: error: --preset {preset} takes --out, --seed, --steps, --batch-size, --lr, "
                      "--overwrite only"], errors
    assert snapshot(run) == before


@pytest.mark.parametrize("preset, network", [("value", "value"), ("rollout_decoder", "rollout_decoder")])
def test_derived_presets_refuse_a_run_that_has_the_network_without_overwrite(tmp_path, capsys, preset, network):
    run = copy_run(tmp_path, "default", network)
    before = snapshot(run)
    assert train.main(["--preset", preset, "--out", str(run), "--no-progress", "--steps", "4"]) == 2
    errors = error_lines(capsys)
    assert len(errors) == 1 and "exists; pass --overwrite to replace it" in errors[0], errors
    assert snapshot(run) == before


def test_the_value_preset_refuses_a_run_of_offset_models(tmp_path, capsys):
    run = copy_run(tmp_path, "offset")
    before = snapshot(run)
    assert train.main(["--preset", "value", "--out", str(run), "--no-progress", "--steps", "4"]) == 2
    errors = error_lines(capsys)
    assert len(errors) == 1 and "the leaf value network is for the single box with angle-only pushes" in errors[0], errors
    assert snapshot(run) == before


# ------------------------------------------------------------------------------------- divergence, interruption


def patched_step(monkeypatch, at: int, action):
    """Wrap `training.train_step` so that its call number ``at`` (0-based, counted over the patched
    run) does ``action(state, metrics) -> metrics`` after the real step (or raises from it)."""
    real, calls = training.train_step, []

    def step(*args, **kwargs):
        new_state, metrics = real(*args, **kwargs)
        calls.append(int(args[3].step))
        if len(calls) - 1 == at:
            metrics = action(metrics)
        return new_state, metrics

    monkeypatch.setattr(training, "train_step", step)
    return calls


def interrupt(how: str):
    def action(metrics):
        if how == "ctrl-c":
            raise KeyboardInterrupt
        # train.main's handler turns SIGTERM into KeyboardInterrupt; never send it to a process
        # whose handler is the default one (it would end the test run).
        assert signal.getsignal(signal.SIGTERM) is train._terminate
        os.kill(os.getpid(), signal.SIGTERM)  # the handler runs before os.kill returns
        raise AssertionError("SIGTERM did not interrupt the step")

    return action


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
def test_an_interruption_saves_the_last_state_exits_130_and_resumes_the_same_run(trained, data, tmp_path, capsys,
                                                                                  monkeypatch, how):
    """Interrupted at the third step (step 2): exit 130, a last line naming --resume, last.npz at
    step 2, SIGTERM's handler given back; `--resume` then finishes with the checkpoint of the
    uninterrupted run, bit for bit."""
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("train.py installs its SIGTERM handler only in the main thread")
    out = tmp_path / "run"
    argv = [*TINY, "--data", str(data[0]), "--out", str(out)]
    original = signal.getsignal(signal.SIGTERM)

    def outer(signum, frame):  # the handler train.py must give back (it passes the signal on)
        signal.signal(signum, original)
        os.kill(os.getpid(), signum)

    signal.signal(signal.SIGTERM, outer)
    try:
        with monkeypatch.context() as m:
            calls = patched_step(m, 2, interrupt(how))
            assert train.main(argv) == 130
        assert signal.getsignal(signal.SIGTERM) is outer
    finally:
        signal.signal(signal.SIGTERM, original)
    assert calls == [0, 1, 2]
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"train.py: interrupted; the last state is saved, continue with --resume --out {out}", err
    assert checkpoint.read_header(out / "supervised" / "last.npz")["step"] == 2

    assert train.main([*argv, "--resume"]) == 0
    assert checkpoint.read_header(out / "supervised" / "last.npz")["step"] == 4
    assert (out / "supervised" / "best.npz").read_bytes() == (trained / "supervised" / "best.npz").read_bytes()


def test_a_diverged_loss_exits_1_and_changes_nothing(data, tmp_path, capsys, monkeypatch):
    """A run interrupted at step 2, resumed with a loss that turns NaN at its first step: exit 1,
    one line naming the step, and the run's files as the interruption left them."""
    out = tmp_path / "run"
    argv = [*TINY, "--data", str(data[0]), "--out", str(out)]
    with monkeypatch.context() as m:
        patched_step(m, 2, interrupt("ctrl-c"))
        assert train.main(argv) == 130
    before = snapshot(out)
    capsys.readouterr()
    with monkeypatch.context() as m:
        calls = patched_step(m, 0, lambda metrics: dict(metrics, loss=jnp.float32(jnp.nan)))
        assert train.main([*argv, "--resume"]) == 1
    assert calls == [2]
    errors = error_lines(capsys)
    assert len(errors) == 1 and errors[0].startswith("train.py: error: supervised: loss is nan at step 2"), errors
    after = snapshot(out)
    # train_run rewrites data_config.json (the same bytes) before it trains; the models' files are untouched.
    assert {k: v[0] for k, v in after.items()} == {k: v[0] for k, v in before.items()}
    assert {k: v for k, v in after.items() if k != checkpoint.DATA_CONFIG} == \
        {k: v for k, v in before.items() if k != checkpoint.DATA_CONFIG}
