"""The convergence study and the benchmark CLI run and report what they claim."""

import json

from sim import bench, convergence
from sim.config import PhysicsConfig, SimConfig


def test_convergence_reference_is_4x_finer_and_10x_iterations():
    ref = convergence.reference_of(PhysicsConfig())
    assert ref.timestep == PhysicsConfig().timestep / 4
    assert ref.iterations == 10 * PhysicsConfig().iterations
    assert ref.ls_iterations == 10 * PhysicsConfig().ls_iterations


def test_convergence_study_rows(capsys):
    rows = convergence.study(SimConfig(), [PhysicsConfig()], n_pushes=3, seed=0)
    (row,) = rows
    assert row["valid"] == 3 and row["displacement_mm"] > 50
    assert row["xy_mean_mm"] <= row["xy_max_mm"]
    assert row["ok"] == (row["xy_rel"] <= 0.05 and row["yaw_mean_deg"] <= 2.0)
    assert "| 2 | 20 | 10 | elliptic |" in convergence.format_table(rows)


def test_convergence_cli_refuses_bad_input(capsys):
    assert convergence.main(["--pushes", "0"]) == 2
    assert convergence.main(["--preset", "nope"]) == 2


def test_bench_cli_json_last_line(capsys):
    assert bench.main(["--skip-mjx", "--c-pushes", "2", "--datagen", "1x2", "--json"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    out = json.loads(last)
    assert out["c_pushes_per_s"] > 0 and out["datagen_pushes_per_s"] > 0
    assert out["datagen_backend"] in ("mujoco", "mjx")
    assert bench.main(["--batches", "0"]) == 2
