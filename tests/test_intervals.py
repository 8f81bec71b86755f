"""The intervals behind every verdict (`npdpw.experiment.summary.mean_interval`, `holm`): do they
cover a known mean about 95% of the time at the sweeps' 15 blocks, for skewed and heavy-tailed
paired differences too, and does Holm keep the per-table verdicts honest?"""

import numpy as np
import pytest

from npdpw import experiment as ex
from npdpw.experiment.summary import holm, mean_interval

N, REPEATS = 15, 800


def _percentile(x, resamples=2000):
    """The percentile bootstrap the summaries used before (for contrast)."""
    idx = np.random.default_rng(0).integers(0, len(x), size=(resamples, len(x)))
    return np.percentile(x[idx].mean(axis=1), [2.5, 97.5])


def _heavy(rng, size):
    """Like our per-block differences: mostly small, now and then a fall or a stuck block (-60 or +70
    points; kurtosis about 8)."""
    u = rng.random(size)
    return np.where(u < 0.07, -60.0, np.where(u < 0.12, 70.0, rng.normal(4.0, 6.0, size)))


POPULATIONS = {  # name: (draw(rng, shape), the true mean)
    "normal": (lambda rng, s: rng.normal(3.0, 10.0, s), 3.0),
    "exponential (skew 2)": (lambda rng, s: rng.exponential(10.0, s) - 8.0, 2.0),
    "60% zeros, exponential tail": (lambda rng, s: np.where(rng.random(s) < 0.6, 0.0, rng.exponential(30.0, s)), 12.0),
    "heavy tails, both signs": (_heavy, 0.07 * -60 + 0.05 * 70 + 0.88 * 4.0),
}


@pytest.mark.parametrize("name", list(POPULATIONS))
def test_interval_covers_a_known_mean_95_percent_of_the_time_at_15_pairs(name):
    draw, mu = POPULATIONS[name]
    x = draw(np.random.default_rng(list(POPULATIONS).index(name)), (REPEATS, N))  # seeded: no chance
    covered = p_below = 0
    for row in x:
        (lo,), (hi,), (p,) = mean_interval(row[:, None])
        covered += lo <= mu <= hi
        p_below += (p < 0.05) == (lo <= 0 <= hi)  # p and interval disagree on excluding 0
    # 800 repeats: the binomial sd of a 95% coverage is 0.8 points
    assert 0.925 <= covered / REPEATS <= 0.985, f"{name}: covered {covered / REPEATS:.3f}"
    assert p_below <= 0.01 * REPEATS  # (they may differ where the bootstrap quantiles interpolate)


def test_the_percentile_bootstrap_undercovers_skewed_differences():
    """The coverage test has teeth: the interval we used before fails it at 15 pairs."""
    draw, mu = POPULATIONS["exponential (skew 2)"]
    x = draw(np.random.default_rng(1), (REPEATS, N))
    covered = sum(lo <= mu <= hi for lo, hi in (_percentile(row) for row in x))
    assert covered / REPEATS < 0.91


def test_intervals_are_reproducible_and_columns_independent():
    d = np.random.default_rng(3).normal(size=(15, 3)) + [0.0, 1.0, -1.0]
    a, b = mean_interval(d), mean_interval(d)
    assert a == b
    one = mean_interval(d[:, 1:2])
    assert one[0][0] == pytest.approx(a[0][1]) and one[1][0] == pytest.approx(a[1][1])
    assert a[1][1] > 0 and a[1][2] < 0 and a[2][1] < 0.05  # clear effects of +1 and -1 sd
    assert mean_interval(d[:1]) == ([None] * 3, [None] * 3, [None] * 3)
    assert mean_interval(np.full((5, 1), 2.0)) == ([2.0], [2.0], [0.0])  # all equal: known exactly


def test_holm_adjusts_step_down():
    assert holm([0.01, 0.04, 0.03, None, 0.005]) == pytest.approx([0.03, 0.06, 0.06, None, 0.02], abs=1e-12)
    assert holm([0.5, 0.9]) == [1.0, 1.0] and holm([]) == []


def _rec(table, planner, trial, progress):
    return {"table": table, "planner": planner, "budget": 1.0, "budget_unit": "seconds", "trial": trial,
            "attempt": 1, "failed": False, "progress": progress, "fell": False, "goal": False}


def test_a_per_table_verdict_that_only_one_test_in_nine_would_pass_stays_undecided():
    """Three tables, three baselines: a per-table difference whose own interval excludes 0 but does
    not survive Holm over the 9 per-table rows is undecided; the pooled (primary) rows are read
    from their own intervals."""
    rng = np.random.default_rng(1)  # seeded: this draw gives open vs pft10 p 0.022, Holm 0.20
    records = []
    for t in ("open", "strip", "ring"):
        for i in range(15):
            base = rng.uniform(0.2, 0.6)
            records.append(_rec(t, "npt", i, base))
            for b in ("pft10", "pft30", "pft100"):
                noise = rng.normal(0.0, 0.05)
                shift = 0.03 if (t, b) == ("open", "pft10") else 0.0  # a small effect on one row
                records.append(_rec(t, b, i, base - shift + noise))
    rows = ex.claim_verdicts(records)
    row = next(r for r in rows if (r["table"], r["baseline"]) == ("open", "pft10"))
    assert row["test"] == "per table (Holm)" and row["progress_p"] < 0.05 <= row["progress_p_holm"]
    assert row["progress_lo"] > 0 and row["verdict"] == "undecided"
    primary = [r for r in rows if r["table"] == "all"]
    assert [r["test"] for r in primary] == ["primary"] * 3 and all(r["progress_p_holm"] is None for r in primary)
    md = ex.claim_markdown(rows)
    assert md.index("| primary | all | pft10 |") < md.index("| per table | open | pft10 |")
