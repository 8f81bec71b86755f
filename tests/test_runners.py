"""The trial runners: the worker pool ends every trial exactly once, whatever its workers do.

The stress tests script trials that kill their worker at random moments (before the trial, while
sending a large result, right after sending it), raise, or hang past the trial timeout, and check
that every trial is reported exactly once (finished or failed), nothing duplicated, in bounded
time. The shared-results-queue pool they replace hung in about 1 run in 8 of the small test below
(issue 9); these scripts hit the window in most runs.
"""

import json
import os
import random
import signal
import threading
import time

import pytest

from npdpw import experiment as ex
from npdpw.experiment import runners

CKPT = os.path.join(os.path.dirname(__file__), "..", "checkpoints", "default")


def small(**kw) -> ex.ExperimentConfig:
    d = dict(tables=("ring",), planners=("random",), budgets=(8,), trials=3, max_steps=1,
             budget_unit="simulations", engine="mujoco", checkpoint=CKPT)
    d.update(kw)
    return ex.ExperimentConfig(**d)


def crash_some_trials(spec, config):
    """Runs in a pool worker (pickled by name): trial 1 raises, trial 2 kills its worker."""
    if spec["trial"] == 1:
        raise RuntimeError("trial 1 always fails")
    if spec["trial"] == 2:
        os._exit(3)
    rec = ex.execute(spec, config)
    rec["worker_cores"] = os.environ.get("NPDPW_WORKER_CORES")
    rec["affinity"] = sorted(os.sched_getaffinity(0))
    return rec


def test_worker_pool_retries_then_records_crashes_and_dead_workers(tmp_path):
    cfg = small()
    res = ex.run_sweep(cfg, str(tmp_path / "w"), workers=2, progress=False, execute_fn=crash_some_trials)
    by = {r["trial"]: r for r in ex.read_records(str(tmp_path / "w"))}
    assert sorted(by) == [0, 1, 2] and res.failed == 2
    assert not by[0]["failed"] and by[0]["steps"] == 1
    assert by[0]["affinity"] == [int(c) for c in by[0]["worker_cores"].split(",")]  # pinned to its share
    assert by[1]["failed"] and by[1]["attempts"] == 2 and "trial 1 always fails" in by[1]["error"]
    assert by[2]["failed"] and by[2]["attempts"] == 2 and "WorkerDied" in by[2]["error"]


def test_core_shares_and_worker_env(monkeypatch):
    assert runners.core_shares(2, [0, 1, 2, 3]) == [[0, 1], [2, 3]]
    assert runners.core_shares(3, [0, 1]) == [[0], [1], [0]]
    monkeypatch.setenv("XLA_FLAGS", "--xla_a=1")
    monkeypatch.setenv("NPDPW_WORKER_XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    env = runners.worker_env([3])
    assert env["XLA_FLAGS"] == "--xla_a=1 --xla_cpu_multi_thread_eigen=false" and env["OMP_NUM_THREADS"] == "1"
    assert env["NPDPW_WORKER_CORES"] == "3"


# ---------------------------------------------------------------------------------------------- stress

PAD_SIZES = (10, 100_000, 400_000)  # bytes; a pipe buffer holds 64 KB, so large sends take a while


def scripted_record(spec) -> dict:
    """A finished trial's record with the fields the sweep's summary reads (no physics)."""
    return {**spec, "budget_unit": "simulations", "seed": 0, "engine": "mujoco", "failed": False, "steps": 1,
            "progress": 0.01 * spec["trial"], "fell": False, "goal": False, "tipped": False,
            "simulations": [1], "plan_time": [0.0], "wall_time": [0.0], "pid": os.getpid()}


# Trials whose index ends in these digits meet that failure on every attempt, on purpose, so each
# kind occurs in every round however loaded the machine (a round-count-based test once missed one);
# the other trials draw a fresh coin per call.
SCRIPTED = {0: 0.0, 1: 0.15, 2: 0.24, 3: 0.4}  # trial % 10 -> the coin: exit, raise, hang, kill after send


def chaos_trial(spec, config):
    """Runs in a pool worker (pickled by name). A coin decides what happens (scripted for the
    trials of `SCRIPTED`, else fresh per call): the worker exits at once (12%), the trial raises
    (10%), hangs past any timeout (4%), the worker is SIGKILLed by a timer 0-4 ms after the trial
    returns a record of 10 B to 400 KB, so before, while or right after the result is sent (29%),
    or it simply returns (45%)."""
    rng = random.Random(os.urandom(16))
    u = SCRIPTED.get(spec["trial"] % 10, rng.random())
    if u < 0.12:
        os._exit(3)
    if u < 0.22:
        raise RuntimeError("scripted failure")
    if u < 0.26:
        time.sleep(3600)
    rec = scripted_record(spec)
    rec["pad"] = "x" * rng.choice(PAD_SIZES)
    if u < 0.55:
        threading.Timer(rng.uniform(0.0, 0.004), os.kill, (os.getpid(), signal.SIGKILL)).start()
    return rec


EXPECTED_ERRORS = ("WorkerDied", "TrialTimeout", "RuntimeError: scripted failure")
ROUNDS = 1  # pools the chaos test runs end to end; each meets every scripted failure twice (20 trials)


def test_pool_ends_every_trial_exactly_once_while_workers_die_at_random():
    cfg = small(trials=20)
    specs = cfg.specs()
    ok_total = 0
    kinds: set[str] = set()
    for _ in range(ROUNDS):  # a fixed count: what each round covers is scripted, not timed
        pool = runners.PoolRunner(cfg.to_dict(), 2, chaos_trial, trial_timeout=1.0, poll_s=0.2)
        seen: dict[tuple, int] = {}
        try:
            for spec, ok, payload in pool.run(specs):
                seen[spec.key] = seen.get(spec.key, 0) + 1
                if ok:
                    ok_total += 1
                    assert payload["trial"] == spec.trial and len(payload["pad"]) in PAD_SIZES
                else:
                    kind = next((k for k in EXPECTED_ERRORS if payload.startswith(k)), None)
                    assert kind is not None, payload
                    kinds.add(kind)
        finally:
            pool.close()
        assert sorted(seen) == sorted(s.key for s in specs) and set(seen.values()) == {1}
        assert all(not w.proc.is_alive() for w in pool.workers)
        assert set(EXPECTED_ERRORS) <= kinds  # the scripted trials fail in every round, on purpose
    assert ok_total > 0 and set(EXPECTED_ERRORS) <= kinds


def test_sweep_on_a_chaotic_pool_records_each_trial_once(tmp_path):
    cfg = small(trials=10)
    out = str(tmp_path / "chaos")
    res = ex.run_sweep(cfg, out, workers=2, progress=False, execute_fn=chaos_trial, trial_timeout=1.0)
    with open(os.path.join(out, ex.RESULTS)) as f:
        keys = [ex.record_key(json.loads(line)) for line in f]
    assert sorted(keys) == sorted(s.key for s in cfg.specs())  # every trial once: none lost or repeated
    assert res.ran == 10 and res.rows[0]["trials"] + res.rows[0]["crashed"] == 10


def hang_once(spec, config):
    """Trial 0 hangs on its first attempt only (a marker file in the config's folder says so)."""
    marker = os.path.join(os.environ["NPDPW_TEST_MARKERS"], f"t{spec['trial']}")
    if spec["trial"] == 0 and not os.path.exists(marker):
        open(marker, "w").close()
        time.sleep(3600)
    return scripted_record(spec)


def test_trial_timeout_kills_the_hung_worker_and_the_retry_finishes(tmp_path, monkeypatch):
    monkeypatch.setenv("NPDPW_TEST_MARKERS", str(tmp_path))
    cfg = small(trials=2)
    t0 = time.monotonic()
    res = ex.run_sweep(cfg, str(tmp_path / "h"), workers=2, progress=False, execute_fn=hang_once, trial_timeout=1.5)
    assert time.monotonic() - t0 < 60
    by = {r["trial"]: r for r in ex.read_records(str(tmp_path / "h"))}
    assert res.failed == 0 and not by[0]["failed"] and not by[1]["failed"]


def test_trial_timeout_needs_workers(tmp_path):
    with pytest.raises(ValueError, match="trial timeout needs worker processes"):
        ex.run_sweep(small(), str(tmp_path / "x"), workers=0, progress=False, trial_timeout=1.0)
    assert not os.path.exists(tmp_path / "x")


def record_where_and_when(spec, config):
    """Runs in a pool worker: which worker ran the trial, and when (no physics)."""
    t0 = time.time()
    time.sleep(0.02)
    return {"spec": spec, "pid": os.getpid(), "start": t0, "end": time.time()}


def test_block_order_rotates_planners_and_keeps_blocks_together():
    planners = ("npt", "pft10", "oracle")
    specs = small(tables=("ring", "open"), planners=planners, budgets=(1.0,), trials=3).specs()
    order = runners.block_order(specs, planners)
    assert [(s.table, s.trial, s.planner) for s in order[:6]] == [
        ("open", 0, "npt"), ("open", 0, "pft10"), ("open", 0, "oracle"),
        ("open", 1, "pft10"), ("open", 1, "oracle"), ("open", 1, "npt")]
    assert sorted(order, key=lambda s: s.key) == sorted(specs, key=lambda s: s.key)


def test_time_budget_pool_runs_each_blocks_planners_back_to_back_on_one_worker():
    """keep_blocks: every planner of a block runs on the worker that started it, one after another,
    whatever the other worker does, and no trial is lost or run twice. Only once no block is left
    to start may an idle worker help with the block the other one is on (its planners then run at
    the same moment): with 2 workers, at most one block is shared, whichever it is (a worker that
    starts slowly, as under load, may still be on its first)."""
    cfg = small(tables=("ring",), planners=("npt", "pft10", "oracle"), budgets=(1.0,), trials=6, budget_unit="seconds")
    specs = runners.block_order(cfg.specs(), cfg.planners)
    pool = runners.PoolRunner(cfg.to_dict(), 2, record_where_and_when, keep_blocks=True, poll_s=0.05)
    try:
        out = [rec for _, ok, rec in pool.run(specs) if ok]
    finally:
        pool.close()
    assert sorted((r["spec"]["trial"], r["spec"]["planner"]) for r in out) == sorted((s.trial, s.planner) for s in specs)
    by_block: dict = {}
    for r in out:
        by_block.setdefault(r["spec"]["trial"], []).append(r)
    shared = [t for t, rs in by_block.items() if len({r["pid"] for r in rs}) > 1]
    assert len(shared) <= 1, f"blocks {shared} ran on two workers"
    for trial, rs in by_block.items():
        if trial in shared:
            last_start = max(min(x["start"] for x in by_block[t]) for t in by_block)
            assert max(r["start"] for r in rs) >= last_start  # helped only once every block had started
            continue
        rs.sort(key=lambda r: r["start"])
        others = [r for r in out if r["pid"] == rs[0]["pid"] and r["spec"]["trial"] != trial]
        first, last = rs[0]["start"], rs[-1]["end"]
        assert not any(first < o["start"] < last for o in others), f"block {trial} was interleaved"
    assert len({r["pid"] for r in out}) == 2  # both workers took blocks
