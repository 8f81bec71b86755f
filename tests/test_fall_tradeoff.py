"""benchmarks/fall_tradeoff.py (issue 27, item 2): goal and fall rates per penalty folder, refused
across seeds, and its figure."""

from __future__ import annotations

import json
import os
import sys


sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))

import fall_tradeoff  # noqa: E402


def _folder(path, penalty, outcomes, seed=0):
    os.makedirs(path)
    exp = {"seed": seed, **({} if penalty is None else {"fall_penalty": penalty})}
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump({"experiment": exp}, f)
    with open(os.path.join(path, "results.jsonl"), "w") as f:
        for i, (goal, fell) in enumerate(outcomes):
            f.write(json.dumps({"table": "strip", "planner": "oracle", "budget": 1000.0, "trial": i,
                                "goal": goal, "fell": fell}) + "\n")


def test_rates_per_penalty_and_the_figure(tmp_path, capsys):
    _folder(tmp_path / "p100", None, [(True, False), (False, True), (True, False), (False, True)])
    _folder(tmp_path / "p3000", 3000, [(True, False), (False, False), (False, False), (True, False)])
    rows = fall_tradeoff.rates([str(tmp_path / "p3000"), str(tmp_path / "p100")])
    assert [(r["penalty"], r["goal"], r["fell"], r["trials"]) for r in rows] == [(100.0, 0.5, 0.5, 4), (3000.0, 0.5, 0.0, 4)]
    png = tmp_path / "t.png"
    assert fall_tradeoff.main([str(tmp_path / "p100"), str(tmp_path / "p3000"), "--plot", str(png)]) == 0
    assert png.stat().st_size > 1000 and "| strip | oracle | 3000 | 4 | 50 | 0 |" in capsys.readouterr().out


def test_folders_of_other_blocks_are_refused(tmp_path, capsys):
    _folder(tmp_path / "a", None, [(True, False)], seed=0)
    _folder(tmp_path / "b", 1000, [(True, False)], seed=1)
    assert fall_tradeoff.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 2
    assert "different seeds" in capsys.readouterr().err
