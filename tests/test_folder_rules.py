"""The rules of `evaluate.py run` that protect a results folder (issue 47, item 2), through the
command line (`evaluate.main` in this process): a folder is refused once the checkpoint files or
the leaf value networks it was planned with have changed; crashed trials exit with code 1 and
`--retry-failed` runs them again; bad --lockstep, --trial-timeout, --retry-failed, --fall-penalty
and --seed values are refused with exit code 2 and one line, before anything is written.

One sweep is run for the module: the random planner (it compiles nothing), 1 trial of 1 push in
the MuJoCo C world, on a copy of checkpoints/default named by a relative path, so that each test
works on its own copy of (checkpoint, folder) that is still the same experiment. Already tested
elsewhere, not repeated: another experiment's flags on a folder (test_experiment.py's
test_cli_refuses_another_experiment_on_the_folder), the distilled decoder's fingerprint
(test_distilled.py), lockstep with time budgets and the trial timeout without workers as keyword
arguments of `run_sweep` (test_lockstep.py, test_runners.py), a failed trial retried once then
recorded, and ``retry_failed=True`` (test_experiment.py).
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

import evaluate
from npdpw import experiment as ex
from npdpw.experiment import sweep
from npdpw.models import value as value_lib

SHIPPED = os.path.join(os.path.dirname(__file__), "..", "checkpoints", "default")
RUN = ["run", "--run", "ckpt", "--maps", "ring", "--planners", "random", "--budgets", "5", "--budget-unit",
       "simulations", "--trials", "1", "--max-steps", "1", "--engine", "mujoco", "--workers", "0", "--no-progress",
       "--no-figures", "--search", "leaf_value=learned", "rollout_depth=0"]


def code(argv) -> int:
    """evaluate.main's exit code, returned or raised (argparse's SystemExit)."""
    try:
        return evaluate.main(argv)
    except SystemExit as e:
        return int(e.code or 0)


def snapshot(root) -> dict[str, tuple[bytes, int]] | None:
    """{relative path: (bytes, mtime_ns)} of every file under ``root``; None if it does not exist."""
    if not os.path.exists(root):
        return None
    out = {}
    for d, _, files in os.walk(root):
        for f in files:
            p = os.path.join(d, f)
            out[os.path.relpath(p, root)] = (open(p, "rb").read(), os.stat(p).st_mtime_ns)
    return out


def error_lines(capsys) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    """A folder holding ckpt/ (checkpoints/default's models and leaf value networks) and out/ (the
    module's sweep, planned with leaf_value=learned so that config.json records the networks)."""
    root = tmp_path_factory.mktemp("folder")
    (root / "ckpt").mkdir()
    shutil.copy2(os.path.join(SHIPPED, "data_config.json"), root / "ckpt" / "data_config.json")
    for sub in ("pnp", "supervised", "value"):
        shutil.copytree(os.path.join(SHIPPED, sub), root / "ckpt" / sub)
    with pytest.MonkeyPatch.context() as m:
        m.chdir(root)
        assert evaluate.main([*RUN, "--out", "out"]) == 0
    doc = json.loads((root / "out" / "config.json").read_text())
    assert doc["experiment"]["checkpoint"] == "ckpt" and set(doc["value_fingerprint"]) == {"pnp", "supervised"}
    return root


@pytest.fixture
def work(base, tmp_path, monkeypatch):
    """This test's copy of the module's checkpoint and folder (mtimes kept), as the working directory."""
    dst = tmp_path / "w"
    shutil.copytree(base, dst)
    monkeypatch.chdir(dst)
    return dst


def resumes(capsys) -> None:
    """The unchanged command on this copy resumes (so a refusal below is the change's doing)."""
    assert evaluate.main([*RUN, "--out", "out"]) == 0
    assert "ran 0 trials, skipped 1 finished, 0 failed" in capsys.readouterr().out


# ------------------------------------------------------------------------------------- changed models


@pytest.mark.parametrize("kind", ["pnp", "supervised"])
def test_a_folder_whose_checkpoint_files_changed_is_refused(work, capsys, kind):
    """The model's best.npz rewritten with one more header field (the same weights, other bytes)."""
    resumes(capsys)
    before = snapshot("out")
    path = os.path.join("ckpt", kind, "best.npz")
    with np.load(path, allow_pickle=False) as f:
        files = {name: f[name] for name in f.files}
    header = json.loads(str(files["__header__"]))
    files["__header__"] = np.array(json.dumps({**header, "retouched": True}, sort_keys=True))
    with open(path, "wb") as f:
        np.savez(f, **files)
    assert code([*RUN, "--out", "out"]) == 2
    err = error_lines(capsys)
    assert len(err) == 1 and err[0].startswith("evaluate.py run: error: out holds another experiment") and \
        "the checkpoint files differ from the ones its results were planned with" in err[0], err
    assert snapshot("out") == before


@pytest.mark.parametrize("model", ["pnp", "supervised"])
def test_a_folder_whose_value_networks_changed_is_refused(work, capsys, model):
    """One bias of a leaf value network moved: its fingerprint, not the checkpoint's, changes."""
    resumes(capsys)
    before = snapshot("out")
    path = value_lib.value_path("ckpt", model)
    net = value_lib.load_value(path)
    biases = list(net.biases)
    biases[-1] = biases[-1] + np.float32(0.01)
    value_lib.save_value(path, value_lib.LeafValueNet(net.config, net.kernels, tuple(biases),
                                                      value_lib.weights_fingerprint(net.kernels, biases), net.info))
    assert code([*RUN, "--out", "out"]) == 2
    err = error_lines(capsys)
    assert len(err) == 1 and err[0].startswith("evaluate.py run: error: out holds another experiment (value_fingerprint") \
        and f"'{model}': '{value_lib.load_value(path).fingerprint}'" in err[0], err
    assert snapshot("out") == before


# ------------------------------------------------------------------------------------- crashed trials


def test_crashed_trials_exit_1_and_retry_failed_runs_them_again(work, capsys, monkeypatch):
    """Every trial raising: exit 1 and a line saying so, the trial recorded failed. Without
    --retry-failed a rerun leaves results.jsonl as it is; with it the trial runs again and its
    record is appended."""
    def crash(spec, config):
        raise RuntimeError("boom")

    with monkeypatch.context() as m:
        m.setattr(sweep, "execute", crash)
        assert code([*RUN, "--out", "crash"]) == 1
    err = error_lines(capsys)
    assert err[-1] == "evaluate.py run: 1 trials crashed twice and are recorded as failed in crash/results.jsonl", err
    (r,) = ex.read_records("crash")
    assert r["failed"] and r["attempts"] == 2 and "RuntimeError: boom" in r["error"]
    lines = open("crash/results.jsonl", "rb").read()

    assert code([*RUN, "--out", "crash"]) == 0
    assert "ran 0 trials, skipped 1 finished, 0 failed" in capsys.readouterr().out
    assert open("crash/results.jsonl", "rb").read() == lines

    assert code([*RUN, "--out", "crash", "--retry-failed"]) == 0
    assert "ran 1 trials, skipped 0 finished, 0 failed" in capsys.readouterr().out
    now = open("crash/results.jsonl", "rb").read()
    assert now.startswith(lines)  # append-only
    first, again = ex.read_records("crash")
    assert first["failed"] and not again["failed"] and again["steps"] == 1


# ------------------------------------------------------------------------------------- bad values


@pytest.mark.parametrize("args, message", [
    (["--lockstep", "-1"], "argument --lockstep: expected an integer >= 0, got '-1'"),
    (["--lockstep", "x"], "argument --lockstep: expected an integer >= 0, got 'x'"),
    (["--lockstep", "2", "--budget-unit", "seconds", "--budgets", "0.1"], "lockstep needs simulation budgets"),
    (["--trial-timeout", "0"], "argument --trial-timeout: expected a number > 0, got '0'"),
    (["--trial-timeout", "nan"], "argument --trial-timeout: expected a number > 0, got 'nan'"),
    (["--trial-timeout", "5"], "a trial timeout needs worker processes"),  # RUN has --workers 0
    (["--retry-failed=yes"], "argument --retry-failed: ignored explicit argument 'yes'"),
    (["--fall-penalty", "-5"], "fall_penalty must be a number >= 0, got -5.0"),
    (["--fall-penalty", "nan"], "fall_penalty must be a number >= 0, got nan"),
    (["--fall-penalty", "inf"], "fall_penalty must be a number >= 0, got inf"),
    (["--fall-penalty", "x"], "argument --fall-penalty: invalid float value: 'x'"),
    (["--seed", "1.5"], "argument --seed: invalid int value: '1.5'"),
    (["--seed", "x"], "argument --seed: invalid int value: 'x'"),
])
def test_bad_values_are_one_line_exit_2_and_write_nothing(work, capsys, args, message):
    """On a new folder (none is made) and on the module's folder (left as it was)."""
    before = snapshot("out")
    for out in ("new", "out"):
        assert code([*RUN, "--out", out, *args]) == 2, (out, args)
        err = error_lines(capsys)
        assert len(err) == 1 and err[0].startswith("evaluate.py run: error: ") and message in err[0], err
    assert not os.path.exists("new")
    assert snapshot("out") == before


@pytest.mark.parametrize("seed", [str(2 ** 63), str(-(2 ** 63) - 1)])
def test_a_seed_beyond_64_bits_is_refused_before_anything_is_written(work, capsys, seed):
    assert code([*RUN, "--out", "new", "--seed", seed]) == 2
    err = error_lines(capsys)
    assert len(err) == 1 and "seed" in err[0], err
    assert not os.path.exists("new")
