"""npdpw/experiment/rejudge.py (issue 18, item 4): a committed sweep re-judged by the COM, its
pushes replayed as the trials ran them, and the bounds on the trials that would have gone on."""

from __future__ import annotations

import os

import numpy as np
import pytest

from npdpw.experiment import read_config, read_records, rejudge
from sim import falls
from sim.config import SimConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER_1S = os.path.join(ROOT, "docs", "paper_1s_seed0")


def test_the_centre_rule_reproduces_a_committed_sweep():
    res = rejudge.rejudge_folder(PAPER_1S)  # raises where it does not
    assert res["summary"]["trials"] == 270 and len(res["end_pose"]) == len(res["records"])


def test_a_replayed_trial_ends_its_pushes_where_the_record_says():
    sim_cfg = SimConfig.from_dict(read_config(PAPER_1S)["sim"])
    rec = next(r for r in read_records(PAPER_1S) if not r.get("failed") and len(r["poses"]) > 3)
    eng = falls.recording_engine(sim_cfg)
    try:
        out = rejudge.replay_pushes(eng, sim_cfg, rec, [0, 2, len(rec["poses"])])  # the last has no recorded end
    finally:
        eng.close()
    assert sorted(out) == [0, 2]
    for k, m in out.items():
        assert m["end_error"] <= rejudge.REPLAY_TOL
        np.testing.assert_allclose(m["centre"][0], rec["poses"][k][:2])
        # the COM path is the centre path with the COM (the record's, to its rounding) turned with the block
        np.testing.assert_allclose(np.linalg.norm(m["com"] - m["centre"], axis=1), np.linalg.norm(rec["com"]),
                                   rtol=0, atol=3e-6)


def test_censored_variants_bound_the_trials_that_would_have_gone_on():
    recs = [{"planner": "npt", "progress": 0.5, "censored": True},
            {"planner": "pft30", "progress": 0.4, "censored": True},
            {"planner": "npt", "progress": 0.2, "censored": False}]
    assert [r.get("failed", False) for r in rejudge.censored_variant(recs, "dropped")] == [True, True, False]
    assert [r["progress"] for r in rejudge.censored_variant(recs, "worst for npt")] == [0.5, 1.0, 0.2]
    assert [r["progress"] for r in rejudge.censored_variant(recs, "best for npt")] == [1.0, 0.4, 0.2]
    assert rejudge.CENSORED_VARIANTS == ("dropped", "worst for npt", "best for npt")
    with pytest.raises(ValueError):
        rejudge.censored_variant(recs, "other")
