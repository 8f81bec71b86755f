"""Lockstep evaluation (issue 29): N trials' searches in one process, their model calls as one
jitted ``lax.map`` per signature, each member's result the call made alone bit for bit.

The end-to-end check replays committed trials (docs/paper_equiv_cal_seed0, the paper preset at
paper budget 0.5 s in the MuJoCo C world) one at a time and four at a time in lockstep, NPT-DPW and
PFT-DPW(10) side by side: every push must be the committed one. The group is also tested on its
own: shapes that differ, parameters shared or per member, a failing call, members that leave.
"""

from __future__ import annotations

import gc
import json
import os
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npdpw import experiment as ex
from npdpw import pushing
from npdpw.experiment import runners
from npdpw.search import lockstep

COMMITTED = os.path.join(os.path.dirname(__file__), "..", "docs", "paper_equiv_cal_seed0")
# (table, planner, trial): two planners, so one dispatch holds calls of two signatures
TRIALS = [("strip", "pft10", 0), ("strip", "npt", 5), ("strip", "npt", 1), ("strip", "pft10", 14)]
CLOCKS = ("plan_time", "wall_time", "reset_s", "trial_s")


@pytest.fixture(scope="module")
def committed_sweep():
    """(committed records by key, the committed sweep's config as a dict) with this process's
    `TrialContext` of it made once (`npdpw.experiment.trial._context`): both replays below run its
    models, world and compiled searches, the lockstep one through `execute_lockstep`'s own lookup."""
    with open(os.path.join(COMMITTED, "results.jsonl")) as f:
        committed = {ex.record_key(r): r for r in map(json.loads, f)}
    with open(os.path.join(COMMITTED, "config.json")) as f:
        cfg = ex.ExperimentConfig.from_dict(json.load(f)["experiment"])
    cfg = cfg.replace(tables=("strip",), planners=("npt", "pft10"), budgets=(0.5,))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pushing, "use_sync_dispatch", lambda: None)  # no process-wide JAX setting
        try:
            ex.trial._context(cfg.to_dict())
            yield committed, cfg.to_dict()
        finally:
            for ctx in ex.trial._CONTEXTS.values():
                ctx.close()
            ex.trial._CONTEXTS.clear()


@pytest.mark.parametrize("mode", ["sequential", "lockstep"])
def test_trials_push_the_committed_pushes_bit_for_bit(committed_sweep, mode):
    """Committed angle-only trials (the paper preset at 0.5 s, MuJoCo C world), replayed one at a
    time (the first, as a sweep's worker runs it: `execute`) or four at a time in lockstep:
    every record is the committed one, actions, poses, simulation counts and trees, on every key
    but the clocks, and gains only issue 45's final errors (no ``offsets``: the pushes are
    angle-only)."""
    committed, config = committed_sweep
    if mode == "sequential":
        out = [(i, True, ex.execute(ex.TrialSpec(t, p, 0.5, n).to_dict(), config))
               for i, (t, p, n) in enumerate(TRIALS[:1])]
    else:
        specs = [ex.TrialSpec(t, p, 0.5, i).to_dict() for t, p, i in TRIALS]
        out = list(ex.execute_lockstep(specs, config, width=4))
        assert sorted(i for i, _, _ in out) == [0, 1, 2, 3]
    for i, ok, rec in out:
        assert ok, rec
        old = committed[(*TRIALS[i][:2], 0.5, TRIALS[i][2])]
        assert rec["actions"] == old["actions"] and rec["poses"] == old["poses"], TRIALS[i]
        assert rec["simulations"] == old["simulations"] and rec["tree"] == old["tree"]
        new = {"final_error_mm", "goal_push"}  # issue 45's final errors, which the committed records predate
        assert {k: v for k, v in rec.items() if k not in CLOCKS + tuple(new)} == {
            k: v for k, v in old.items() if k not in CLOCKS}
        assert set(rec) == set(old) | new and "offsets" not in rec
        assert rec["goal_push"] == (rec["steps"] if rec["goal"] else None)


def _affine(params, x, k):
    """A model call: params (w [3, 3], b [3]) applied to x [B, 3], plus noise from key k."""
    w, b = params
    return x @ w + b + jax.random.normal(k, x.shape)


def test_group_maps_members_exactly_with_shared_and_own_parameters():
    g = lockstep.Group()
    w = jnp.arange(9.0).reshape(3, 3) / 7
    rng = np.random.default_rng(0)
    xs = [rng.normal(size=(b, 3)).astype(np.float32) for b in (4, 4, 4, 2, 4)]
    bs = [jnp.full(3, 0.1 * i) for i in range(5)]  # per member: mapped, the shared w closed over
    keys = [jax.random.key(i, impl="unsafe_rbg") for i in range(5)]
    alone = jax.jit(_affine)
    want = [np.asarray(alone((w, bs[i]), xs[i], keys[i])) for i in range(5)]
    got = {}

    def task(i, slot):
        got[i] = lockstep.current().call(("affine",), _affine, (w, bs[i]), xs[i], keys[i])
        return i

    out = list(lockstep.run_in_lockstep([lambda s, i=i: task(i, s) for i in range(5)], 5, g))
    assert sorted(i for i, ok, _ in out if ok) == list(range(5))
    for i in range(5):
        np.testing.assert_array_equal(got[i], want[i])
    st = g.stats()
    assert st["dispatches"] == 1 and st["calls"] == 2 and st["members"] == 5  # [4, 3]: 4 of B=4, 1 of B=2
    assert st["padded"] == 0  # 4 members of one signature: a power of two


def test_a_failing_call_fails_its_members_only_and_members_may_leave_early():
    g = lockstep.Group()

    def bad(params, x):
        raise ValueError("bad call")

    def task(i, slot):
        grp = lockstep.current()
        if i == 0:
            return "left"  # leaves at once: nobody waits for it
        if i == 1:
            return grp.call(("bad",), bad, None, np.zeros(2, np.float32))
        for _ in range(3):
            y = grp.call(("ok",), lambda p, x: x + 1, None, np.zeros(2, np.float32))
        return float(y[0])

    before = threading.active_count()
    out = {i: (ok, r) for i, ok, r in lockstep.run_in_lockstep([lambda s, i=i: task(i, s) for i in range(4)], 4, g)}
    assert out[0] == (True, "left")
    assert not out[1][0] and isinstance(out[1][1], ValueError)
    assert out[2] == (True, 1.0) and out[3] == (True, 1.0)
    # the group's 4 threads are joined once the generator is done, and the paused collector is back on
    assert lockstep.current() is None and threading.active_count() == before and gc.isenabled()
    assert not [t.name for t in threading.enumerate() if t.name.startswith("lockstep-")]


def test_the_pool_runs_lockstep_chunks_and_fails_only_a_dead_workers_unfinished_trials(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("NPDPW_TEST_DIE_ONCE", str(tmp_path / "died"))  # the spawned worker reads it
    cfg = ex.preset("quick", budget_unit="simulations", budgets=(5,), trials=5, tables=("open",), planners=("greedy",))
    res = ex.run_sweep(cfg, str(tmp_path / "l"), workers=1, progress=False, execute_fn=scripted_lockstep, lockstep=2)
    assert res.ran == 5 and res.failed == 0
    recs = {r["trial"]: r for r in res.records}
    assert sorted(recs) == [0, 1, 2, 3, 4] and all(r["lockstep"] for r in recs.values())
    assert recs[3]["lockstep"] == 1  # retried alone: the only trial the dead worker had not finished
    retries = [line for line in capsys.readouterr().err.splitlines() if "retrying once" in line]
    assert len(retries) == 1 and "3" in retries[0].split("failed")[0] and "WorkerDied" in retries[0]
    with pytest.raises(ValueError, match="simulation budgets"):
        ex.run_sweep(ex.preset("quick", budget_unit="seconds", budgets=(0.1,)), str(tmp_path / "s"), lockstep=2)


def scripted_lockstep(specs, config):
    """A lockstep group's function for the pool (importable by name): one record per spec, in
    reverse order, trial 3 last; the first time trial 3 comes, it kills its worker once the
    others' records are sent."""
    for i in sorted(range(len(specs)), key=lambda i: (specs[i]["trial"] == 3, -i)):
        s = specs[i]
        marker = os.environ["NPDPW_TEST_DIE_ONCE"]
        if s["trial"] == 3 and not os.path.exists(marker):
            open(marker, "w").close()
            os._exit(3)
        yield i, True, {**s, "budget_unit": "simulations", "seed": 0, "engine": "mujoco", "failed": False,
                        "progress": 0.5, "fell": False, "goal": False, "tipped": False, "steps": 1,
                        "simulations": [1], "plan_time": [0.0], "wall_time": [0.0], "lockstep": len(specs)}


def test_lockstep_runner_reports_a_group_that_fails_as_its_unfinished_trials():
    def group(specs, config):
        yield 0, True, {"ok": 1}
        raise RuntimeError("group died")

    specs = [ex.TrialSpec("open", "greedy", 5.0, i) for i in range(3)]
    out = list(runners.LockstepRunner({}, group).run(specs))
    assert [ok for _, ok, _ in out] == [True, False, False]
    assert "group died" in out[1][2]


def test_flop_count_of_matmuls_scans_and_elementwise():
    from npdpw.analysis import flops

    w = np.ones((8, 16), np.float32)

    def f(x):  # [4, 8] @ [8, 16], a scan of 3 such (vmapped, so batched dots), then tanh
        def body(c, _):
            return jnp.tanh(c @ w @ w.T), None
        y, _ = jax.lax.scan(body, x, None, length=3)
        return jax.vmap(lambda r: r @ w)(y)

    d = flops.count_flops(f, np.ones((4, 8), np.float32))
    assert d["matmul"] == 2 * 4 * 8 * 16 * (2 * 3 + 1)
    assert d["dots"] == {(4, 8, 16): 4, (4, 16, 8): 3}
    assert d["elementwise"] == 3 * 4 * 8  # the tanh, three times
    secs, rates = flops.matmul_seconds({(64, 96, 96): 10})
    assert secs > 0 and rates[(64, 96, 96)] > 1e6


def test_a_caller_that_stops_early_starts_no_new_task():
    started, gate = [], threading.Event()

    def task(i, slot):
        started.append(i)
        if i:  # every task but the first holds its thread until the caller has stopped
            gate.wait(10)
        return i

    gen = lockstep.run_in_lockstep([lambda s, i=i: task(i, s) for i in range(50)], 2)
    assert next(gen)[0] == 0
    threading.Timer(0.2, gate.set).start()  # opens after close() has emptied the queue
    gen.close()  # the threads finish the tasks they hold and start no other
    assert set(started) <= {0, 1, 2}
