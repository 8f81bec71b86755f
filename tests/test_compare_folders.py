"""benchmarks/compare_folders.py: paired per block, and the gap between two folders' gaps."""

import json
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


def test_blocks_split_by_the_hidden_coms_offset_and_planners_across_folders():
    a = _index({("npt", 0): 0.5, ("npt", 1): 0.9, ("npt", 2): 0.7, ("oracle", 0): 0.9, ("oracle", 1): 0.9,
                ("oracle", 2): 0.9})
    for (t, p, b, i), r in a.items():
        r["com"] = [[0.01, 0.0], [0.0, 0.02], [0.03, 0.04]][i]  # 10, 20, 50 mm from the reference point
    offsets = cf.com_offsets(a)
    assert offsets == {("strip", 0): pytest.approx(0.01), ("strip", 1): pytest.approx(0.02), ("strip", 2): pytest.approx(0.05)}
    assert [r[0] for r in cf.com_ranges([0.025, 0.015])] == ["COM 0-15 mm", "COM 15-25 mm", "COM >= 25 mm"]
    near = cf.paired(a, a, "npt", "oracle", [1000.0], keep=lambda k: offsets[k] < 0.025)
    np.testing.assert_allclose(near[:, 0], [-40.0, 0.0])
    b = _index({("oracle", 0): 0.8, ("oracle", 1): 0.7})  # another folder's oracle, blocks 0 and 1
    np.testing.assert_allclose(cf.paired(a, b, "npt", "oracle", [1000.0])[:, 0], [-30.0, 20.0])


def test_by_com_takes_positive_edges(capsys):
    with pytest.raises(SystemExit):
        cf.main(["docs/shapes36_4k_seed0", "--within", "npt:oracle", "--by-com", "0"])
    assert "--by-com takes positive edges" in capsys.readouterr().err


def test_pool_adds_another_seeds_blocks_to_every_row(capsys):
    one = ["docs/shapes36_4k_seed0", "--within", "npt:oracle", "--json"]
    assert cf.main(one) == 0 and cf.main(one + ["--pool", "docs/shapes36_4k_seed1"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("[")]
    assert [r[0]["blocks"] for r in rows] == [48, 96]
    with pytest.raises(SystemExit):  # with folder B, --pool takes pairs
        cf.main(["docs/shapes36_4k_seed0", "docs/shapes36_seed0", "--pool", "docs/shapes36_4k_seed1"])
    assert "--pool takes folder pairs" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a pair of two seeds' folders is not paired
        cf.main(["docs/shapes36_4k_seed0", "docs/shapes36_seed0", "--pool", "docs/shapes36_4k_seed1", "docs/shapes36_seed0"])
    assert "different seeds" in capsys.readouterr().err


def test_pushes_table_counts_pushes_where_both_reached_and_returns_everywhere(capsys):
    """`--pushes`: pushes to the goal over the blocks both planners reached it on, and Eq. 1's
    discounted return over every block, by hand: block 0 both reach the goal (3 pushes against 2),
    block 1 only B: returns (1 + 0.5 x 2) - (4) = -2 and (0 + 0) - (1 + 0.5) = -1.5."""
    rec = lambda steps, goal, rewards: {"progress": 1.0, "fell": False, "goal": goal, "steps": steps, "rewards": rewards}
    a = {("strip", "npt", 1000.0, 0): rec(3, True, [1.0, 2.0, 0.0]), ("strip", "npt", 1000.0, 1): rec(2, False, [0.0, 0.0])}
    b = {("strip", "pft30", 1000.0, 0): rec(2, True, [4.0, 0.0]), ("strip", "pft30", 1000.0, 1): rec(2, True, [1.0, 1.0])}
    a[("strip", "npt", 1000.0, 2)] = rec(4, True, [0.0] * 4)  # a block B has not: left out
    assert cf.discounted_return(a[("strip", "npt", 1000.0, 0)], 0.5) == pytest.approx(2.0)
    cf.print_pushes([(a, b)], [("npt", "pft30")], [1000.0], 0.5)
    row = capsys.readouterr().out.strip().splitlines()[-1]
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == "npt - pft30" and cells[1] == "1" and cells[2] == "(fewer than 2)"
    assert cells[3] == "2" and cells[4].startswith("-2 [")  # mean of -2 and -1.5 = -1.75, printed to 0 decimals
