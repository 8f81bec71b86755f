"""benchmarks/compare_folders.py: paired per block, and the gap between two folders' gaps."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "benchmarks"))
import compare_folders as cf  # noqa: E402


def _index(progress: dict[tuple, float]) -> dict[tuple, dict]:
    """{(table, planner, budget, trial): record} from {(planner, trial): progress}."""
    return {("strip", p, 1000.0, i): {"progress": v, "fell": False, "goal": v > 0.8} for (p, i), v in progress.items()}


def test_gap_difference_is_the_per_block_difference_of_the_two_gaps():
    a = _index({("oracle", 0): 0.9, ("centred", 0): 0.5, ("oracle", 1): 0.8, ("centred", 1): 0.7,
                ("oracle", 2): 0.9})  # block 2 has no centred trial: left out
    b = _index({("oracle", 0): 0.9, ("centred", 0): 0.6, ("oracle", 1): 0.9, ("centred", 1): 0.4,
                ("oracle", 2): 0.9, ("centred", 2): 0.1})
    d = cf.gap_difference(a, b, "oracle", "centred", [1000.0])
    np.testing.assert_allclose(d[:, 0], [(40 - 30), (10 - 50)])
    np.testing.assert_allclose(d[:, 2], [(100 - 100), (0 - 100)])
    assert cf.paired(a, b, "centred", "centred", [1000.0])[:, 0].tolist() == pytest.approx([-10.0, 30.0])


def test_gap_needs_two_folders_and_pairs_of_planners(capsys):
    with pytest.raises(SystemExit):
        cf.main(["docs/offset_seed0", "--within", "oracle:centred", "--gap", "oracle:centred"])
    assert "--gap compares two folders" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cf.main(["docs/offset_seed0", "docs/angle_centred_seed0", "--gap", "oracle"])
    assert "expected P:Q" in capsys.readouterr().err
