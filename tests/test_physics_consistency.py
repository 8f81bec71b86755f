"""benchmarks/bench_physics_consistency.py (issue 18, item 4) as a driver: its arguments, and part
(a)'s count of the COMs beyond the bound printed for a committed folder. The checks it calls are
tested beside them: tests/test_inertia.py (`sim.inertia`), tests/test_falls.py (`sim.falls`) and
tests/test_rejudge.py (`npdpw.experiment.rejudge`)."""

from __future__ import annotations

import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import bench_physics_consistency as bpc  # noqa: E402
from sim.config import SimConfig  # noqa: E402


def test_the_driver_refuses_bad_arguments(capsys):
    with pytest.raises(SystemExit) as e:
        bpc.main(["--help"])
    assert e.value.code == 0 and "--parts" in capsys.readouterr().out
    for bad in (["--angles", "0"], ["--cube", "10"], ["--parts", "d"]):
        with pytest.raises(SystemExit) as e:
            bpc.main(bad)
        assert e.value.code == 2


def test_part_a_counts_and_prints_the_coms_beyond_the_bound(capsys):
    folder = os.path.join(ROOT, "docs", "paper_1s_seed0")
    a = bpc.part_a(SimConfig(), [folder], os.path.join(ROOT, "checkpoints", "default"), lp_grid=5)
    assert [r["coms"] for r in a["coms"]] == [90, 45, 1500]  # trial_com, the folder's 45 blocks, the training data
    assert all(0 < r["violating"] < r["coms"] for r in a["coms"])
    bpc.print_a(a)
    out = capsys.readouterr().out
    assert "| along an axis (c_y = 0), largest c_x | 40.82 |" in out and f"| {folder} | 45 |" in out
