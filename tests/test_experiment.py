"""The closed-loop experiment: trials, resumable results folder, summaries, runners, figures, CLI.

Kept small: simulation-count budgets (machine-independent), 1-2 pushes, 1-2 trials, the MuJoCo C
world where the engine does not matter (the MJX world is exercised once, by the CLI run).
"""

import json
import math
import os

import numpy as np
import pytest

import evaluate
from npdpw import pushing
from npdpw import experiment as ex
from npdpw.analysis import report
from npdpw.pushing import Decision
from sim.tables import get_table

CKPT = os.path.join(os.path.dirname(__file__), "..", "checkpoints", "default")
BEND = os.path.join(os.path.dirname(__file__), "..", "sim", "tables_json", "bend.json")
BEND_AGAIN = os.path.join(os.path.dirname(__file__), "..", "sim", "..", "sim", "tables_json", "bend.json")


def small(**kw) -> ex.ExperimentConfig:
    d = dict(tables=("ring",), planners=("random", "oracle"), budgets=(8,), trials=2, max_steps=2,
             budget_unit="simulations", engine="mujoco", checkpoint=CKPT)
    d.update(kw)
    return ex.ExperimentConfig(**d)


def main_code(argv) -> int:
    """evaluate.main's exit code, whether returned or raised by argparse (SystemExit)."""
    try:
        return evaluate.main(argv)
    except SystemExit as e:
        return int(e.code or 0)


def snapshot(path):
    """{file: bytes} of a folder (to show nothing was written)."""
    if not os.path.isdir(path):
        return None
    return {f: open(os.path.join(path, f), "rb").read() for f in sorted(os.listdir(path))}


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """One tiny sweep through the CLI in the MuJoCo C world: NPT-DPW and random, a planner that
    searches and one that does not (the MJX world's trial: tests/test_sim_physics.py)."""
    out = str(tmp_path_factory.mktemp("cli") / "run")
    argv = ["run", "--maps", "ring", "--planners", "npt", "random", "--budgets", "8",
            "--budget-unit", "simulations", "--trials", "1", "--max-steps", "2", "--engine", "mujoco", "--out", out, "--run", CKPT, "--workers", "0",
            "--no-progress"]
    rc = evaluate.main(argv)
    return out, argv, rc


# ---------------------------------------------------------------------------------------------- trials


def test_trial_blocks_depend_only_on_seed_table_and_index():
    a = ex.trial_com(0, "ring", 3, (0.05, 0.05))
    assert np.array_equal(a, ex.trial_com(0, "ring", 3, (0.05, 0.05)))
    assert np.all(np.abs(a) <= 0.05)
    others = [ex.trial_com(0, "ring", 4, (0.05, 0.05)), ex.trial_com(0, "open", 3, (0.05, 0.05)),
              ex.trial_com(1, "ring", 3, (0.05, 0.05))]
    assert all(not np.array_equal(a, b) for b in others)


def test_cli_run_records_every_trial(cli_run):
    out, _, rc = cli_run
    assert rc == 0
    records = ex.read_records(out)
    assert sorted(r["planner"] for r in records) == ["npt", "random"]
    assert len({tuple(r["com"]) for r in records}) == 1  # paired: the same block for every planner
    for r in records:
        assert r["engine"] == "mujoco" and not r["failed"]
        n = r["steps"]
        assert 1 <= n <= 2 and len(r["actions"]) == len(r["plan_time"]) == len(r["wall_time"]) == n
        assert len(r["poses"]) == n + 1 - r["tipped"] and r["poses"][0] == [-0.9, 0.0, 0.0]
        assert r["simulations"] == ([0] * n if r["planner"] == "random" else [8] * n)
        assert all(w >= p for w, p in zip(r["wall_time"], r["plan_time"]))
        from sim.tables import get_table

        assert r["progress"] == pytest.approx(float(get_table("ring").progress(np.asarray(r["final_pose"][:2]))), abs=1e-5)
    doc = json.load(open(os.path.join(out, "config.json")))
    assert doc["experiment"]["planners"] == ["npt", "random"] and "sim" in doc and "dpw" in doc
    for f in ("summary.md", "summary.csv", "results.png", "example_plan.png", "episode.gif"):
        assert os.path.getsize(os.path.join(out, f)) > 0


def test_cli_rerun_skips_finished_trials(cli_run, capsys):
    out, argv, _ = cli_run
    before = open(os.path.join(out, "results.jsonl"), "rb").read()
    assert evaluate.main(argv) == 0
    assert "ran 0 trials, skipped 2" in capsys.readouterr().out
    assert open(os.path.join(out, "results.jsonl"), "rb").read() == before


def test_cli_refuses_another_experiment_on_the_folder(cli_run, capsys):
    out, argv, _ = cli_run
    before = snapshot(out)
    bad = [a if a != "1" else "2" for a in argv]  # --trials 2
    assert evaluate.main(bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "another experiment" in err[0] and "trials" in err[0]
    assert snapshot(out) == before


def test_a_folder_resumes_on_the_search_that_ran_not_on_its_name(tmp_path):
    """A folder written with ``search: {}`` when the default was Algorithm 1 resumes under
    ``{"preset": "alg1"}`` (the same settings), and is refused under today's {} (lookahead),
    naming the setting that differs; so a committed sweep is never continued with another planner."""
    out = str(tmp_path / "old")
    cfg = small(search={"preset": "alg1"})

    def scripted(spec, config):  # what the records hold is not what resuming reads: no planner runs
        return {**_rec(spec["planner"], spec["trial"], 0.5), **spec, "budget_unit": "simulations"}

    ex.run_sweep(cfg, out, workers=0, progress=False, execute_fn=scripted)
    doc = json.load(open(os.path.join(out, "config.json")))
    doc["experiment"]["search"] = {}  # as a folder from before the default changed records it
    json.dump(doc, open(os.path.join(out, "config.json"), "w"))
    assert len(ex.ResultsFolder(out).check(ex.config_document(cfg))) == cfg.trials * 2
    with pytest.raises(ex.FolderError, match="another experiment.*(alpha_observation|max_depth|leaf_value)"):
        ex.ResultsFolder(out).check(ex.config_document(small()))
    with pytest.raises(ex.FolderError, match="k_action"):
        ex.ResultsFolder(out).check(ex.config_document(small(search={"preset": "alg1", "k_action": 2.0})))
    legacy = {k: v for k, v in doc["rollout"].items() if k not in ("leaf_value", "leaf_speed")}
    json.dump({**doc, "rollout": legacy}, open(os.path.join(out, "config.json"), "w"))  # before leaf values
    assert len(ex.ResultsFolder(out).check(ex.config_document(cfg))) == cfg.trials * 2
    # before issue 18 PFT-DPW's likelihood ignored the start pose's noise: such a folder is refused
    # by today's presets and resumes with observed_start=false
    legacy = {k: v for k, v in doc["rollout"].items() if k != "observed_start"}
    json.dump({**doc, "rollout": legacy}, open(os.path.join(out, "config.json"), "w"))
    assert len(ex.ResultsFolder(out).check(ex.config_document(cfg))) == cfg.trials * 2  # no PFT-DPW here
    doc["experiment"]["planners"] = [*cfg.planners, "pft10"]
    json.dump({**doc, "rollout": legacy}, open(os.path.join(out, "config.json"), "w"))
    with_pft = small(search={"preset": "alg1"}, planners=(*cfg.planners, "pft10"))
    with pytest.raises(ex.FolderError, match="observed_start: True here, False in the folder"):
        ex.ResultsFolder(out).check(ex.config_document(with_pft))
    old = small(search={"preset": "alg1", "observed_start": False}, planners=(*cfg.planners, "pft10"))
    assert len(ex.ResultsFolder(out).check(ex.config_document(old))) == cfg.trials * 2
    # before issue 18 a fall was the centre's: such a folder resumes only with fall_test "centre"
    doc = json.load(open(os.path.join(out, "config.json")))
    doc["experiment"].pop("fall_test")
    json.dump(doc, open(os.path.join(out, "config.json"), "w"))
    with pytest.raises(ex.FolderError, match="fall_test: 'com' here, 'centre' in the folder"):
        ex.ResultsFolder(out).check(ex.config_document(old))
    assert len(ex.ResultsFolder(out).check(ex.config_document(old.replace(fall_test="centre")))) == cfg.trials * 2
    # before issue 18's fix the PNP decoder's sd was as trained: such a folder (no pnp_std_scale)
    # resumes while no planner reads the decoder, is refused with one that does, and resumes with
    # decoder_calibration=false
    doc = json.load(open(os.path.join(out, "config.json")))
    assert doc["pnp_std_scale"] == list(pushing.load_models(CKPT).pnp_std_scale)
    doc.pop("pnp_std_scale")
    doc["rollout"].pop("decoder_calibration")
    json.dump(doc, open(os.path.join(out, "config.json"), "w"))
    old = old.replace(fall_test="centre")
    assert len(ex.ResultsFolder(out).check(ex.config_document(old))) == cfg.trials * 2  # random, oracle, pft10
    doc["experiment"]["planners"] = [*doc["experiment"]["planners"], "greedy"]
    json.dump(doc, open(os.path.join(out, "config.json"), "w"))
    with_greedy = old.replace(planners=(*old.planners, "greedy"))
    with pytest.raises(ex.FolderError, match=r"pnp_std_scale .*\[1\.07, 1\.1, 1\.08\] here, None in the folder"):
        ex.ResultsFolder(out).check(ex.config_document(with_greedy))
    uncalibrated = with_greedy.replace(search={**with_greedy.search, "decoder_calibration": False})
    assert len(ex.ResultsFolder(out).check(ex.config_document(uncalibrated))) == cfg.trials * 2


class ScriptedAgent:
    """An agent that always pushes along 0.5 rad and remembers what it observed."""

    def __init__(self):
        self.observed = []

    def reset(self, key, pose, true_com=None):
        return "belief"

    def act(self, key, state):
        return Decision(action=0.5, num_simulations=7, elapsed=0.01)

    def observe(self, key, state, action, pose):
        self.observed.append(np.asarray(pose).tolist())
        return state


class ScriptedWorld:
    """A world that moves the block to the scripted (x, y) of each push, with a valid flag; the
    observation is the true pose shifted by 1 mm."""

    def __init__(self, outcomes):
        self.outcomes, self.starts = list(outcomes), []

    def push(self, key, pose, angle, com):
        self.starts.append(np.asarray(pose).tolist())
        (x, y), valid = self.outcomes.pop(0)
        return np.array([x, y, 0.1]), np.array([x + 0.001, y, 0.1]), valid


# On 'strip' the goal disc (0.75, 0), radius 0.2, overlaps the 0.3 m wide strip's edge at |y| = 0.15.
@pytest.mark.parametrize("case, outcomes, max_steps, flags", [
    ("goal", [((0.0, 0.0), True), ((0.75, 0.05), True)], 5, dict(fell=False, goal=True, tipped=False)),
    ("fell in the goal disc", [((0.75, 0.18), True)], 5, dict(fell=True, goal=False, tipped=False)),
    ("tipped", [((0.0, 0.0), True), ((5.0, 5.0), False)], 5, dict(fell=False, goal=False, tipped=True)),
    ("out of pushes", [((-0.6, 0.0), True), ((-0.4, 0.0), True), ((-0.2, 0.0), True)], 3,
     dict(fell=False, goal=False, tipped=False)),
])
def test_run_trial_flags_and_rewards_with_a_scripted_world(case, outcomes, max_steps, flags):
    table = get_table("strip")
    cfg = small(tables=("strip",), planners=("random",), trials=1, max_steps=max_steps, fall_test="centre")
    agent, world = ScriptedAgent(), ScriptedWorld(outcomes)
    r = ex.run_trial(ex.TrialSpec("strip", "random", 8.0, 0), agent, world, table, cfg, (0.05, 0.05))
    assert {k: r[k] for k in flags} == flags
    valid_xy = [xy for xy, ok in outcomes if ok]
    assert r["steps"] == len(outcomes) and not world.outcomes  # every scripted push was made, no more
    assert r["poses"] == [[-0.75, 0.0, 0.0]] + [[x, y, 0.1] for x, y in valid_xy]  # a tipped push adds no pose
    assert r["final_pose"] == r["poses"][-1] and world.starts == [p for p in r["poses"][:len(outcomes)]]
    assert r["actions"] == [0.5] * r["steps"] and r["simulations"] == [7] * r["steps"]
    assert r["rewards"] == pytest.approx([float(table.reward(np.asarray(xy))) for xy in valid_xy], abs=1e-4)
    assert r["progress"] == pytest.approx(float(table.progress(np.asarray(r["final_pose"][:2]))), abs=1e-6)
    # the agent observes every push but the last (after which the trial ends), noisy poses not true ones
    n_obs = len(valid_xy) - (1 if r["fell"] or r["goal"] or r["steps"] == max_steps else 0)
    assert agent.observed == [[x + 0.001, y, 0.1] for x, y in valid_xy[:n_obs]]
    if case == "goal":
        assert r["rewards"][-1] == pytest.approx(10000 - 10 * 0.05, abs=1e-4)
    if case == "fell in the goal disc":
        xy = np.asarray(valid_xy[0])
        assert table.goal_distance(xy) < table.goal_radius and not table.on_table(xy)  # the premise
        assert r["rewards"] == pytest.approx([-100 - 10 * 0.18], abs=1e-4)  # fallen, never the goal reward


@pytest.mark.parametrize("fall_test", ["com", "centre"])
def test_a_block_falls_when_its_com_leaves_the_table_not_its_centre(fall_test):
    """fall_test "com": a block whose centre is on the strip but whose COM is over its edge falls
    (it would tip); one whose centre overhangs but whose COM is on the table slides on.
    "centre" (before issue 18) judges the same pushes the other way round."""
    table = get_table("strip")  # edges at y = +-0.15
    cfg = small(tables=("strip",), planners=("random",), trials=1, max_steps=2, fall_test=fall_test)
    com = ex.trial_com(cfg.seed, "strip", 0, (0.05, 0.05))
    wy = math.sin(0.1) * com[0] + math.cos(0.1) * com[1]  # the COM's y offset at the scripted yaw 0.1
    assert abs(wy) > 0.005  # the premise: this block's COM is off its centre across the strip
    edge = 0.15 * np.sign(wy)
    com_over = edge - wy / 2  # centre on the strip, COM |wy| / 2 beyond its edge
    centre_over = -edge - wy / 2  # centre |wy| / 2 beyond the other edge, COM |wy| / 2 inside it
    assert table.on_table(np.asarray([0.0, com_over])) and not table.on_table(np.asarray([0.0, centre_over]))
    world = ScriptedWorld([((0.0, com_over), True), ((0.0, 0.0), True)])
    r = ex.run_trial(ex.TrialSpec("strip", "random", 8.0, 0), ScriptedAgent(), world, table, cfg, (0.05, 0.05))
    assert r["fell"] == (fall_test == "com") and r["fall_test"] == fall_test
    assert r["steps"] == (1 if fall_test == "com" else 2)
    if r["fell"]:
        assert r["rewards"][0] == pytest.approx(float(-10 * table.goal_distance(np.asarray([0.0, com_over])) - 100), abs=1e-3)
    world = ScriptedWorld([((0.0, centre_over), True), ((0.0, 0.0), True)])
    r = ex.run_trial(ex.TrialSpec("strip", "random", 8.0, 0), ScriptedAgent(), world, table, cfg, (0.05, 0.05))
    assert r["fell"] == (fall_test == "centre") and r["steps"] == (2 if fall_test == "com" else 1)
    assert ex.support_point([0.0, com_over, 0.1], com, "com")[1] == pytest.approx(com_over + wy)


def test_run_trial_refuses_a_table_of_another_name():
    with pytest.raises(ValueError, match="ring"):
        ex.run_trial(ex.TrialSpec("strip", "random", 8.0, 0), ScriptedAgent(), ScriptedWorld([]), get_table("ring"),
                     small(), (0.05, 0.05))


# ---------------------------------------------------------------------------------------------- JSON tables


def test_json_table_trials_are_named_by_the_table_not_the_path(tmp_path):
    cfg = small(tables=(BEND, "ring"), planners=("random",), max_steps=1)
    again = small(tables=(BEND_AGAIN,), planners=("random",), max_steps=1)
    assert cfg.table_names == ("bend", "ring") and again.table_names == ("bend",)
    assert cfg.tables == (BEND, "ring")  # what the user wrote, to load them
    assert {s.table for s in cfg.specs()} == {"bend", "ring"}
    res = ex.run_sweep(cfg, str(tmp_path / "a"), progress=False)
    res_again = ex.run_sweep(again, str(tmp_path / "b"), progress=False)
    assert res.ran == 4 and res_again.ran == 2 and res.failed == res_again.failed == 0
    bend = {r["trial"]: r for r in res.records if r["table"] == "bend"}
    assert sorted(bend) == [0, 1] and {r["table"] for r in res.records} == {"bend", "ring"}
    for r in res_again.records:  # the same blocks and the same pushes, however the path is written
        assert r["table"] == "bend"
        assert r["com"] == bend[r["trial"]]["com"] and r["poses"] == bend[r["trial"]]["poses"]
        assert r["com"] == pytest.approx(ex.trial_com(0, "bend", r["trial"], (0.05, 0.05)).tolist(), abs=1e-6)
    assert [(row["table"], row["trials"]) for row in res.rows] == [("bend", 2), ("ring", 2)]
    # resume finds the finished trials by name
    resumed = ex.run_sweep(cfg, str(tmp_path / "a"), progress=False)
    assert (resumed.ran, resumed.skipped) == (0, 4) and len(ex.read_records(str(tmp_path / "a"))) == 4
    # the figures draw the JSON table, found through the folder's config (its name is not a built-in)
    assert report.folder_tables(str(tmp_path / "a"))["bend"] == get_table(BEND)
    made = report.write_figures(str(tmp_path / "a"), res.rows, list(bend.values()))
    assert made == ["results.png", "tolerance.png", "example_plan.png", "episode.gif"]
    report.write_report(str(tmp_path / "a"), figures=False)
    assert "Tables bend (" in open(tmp_path / "a" / "report.md").read()


def _table_file(tmp_path, name, geometry_of):
    d = get_table(geometry_of).to_dict()
    path = tmp_path / f"{name}_{os.path.basename(geometry_of)}.json"
    path.write_text(json.dumps({**d, "name": name}))
    return str(path)


@pytest.mark.parametrize("which, message", [
    ("path twice", "the same table"), ("builtin as JSON", "the same table"),
    ("another table named ring", "two different tables both named 'ring'"),
])
def test_two_entries_with_one_table_name_are_refused(tmp_path, which, message):
    tables = {"path twice": (BEND, BEND_AGAIN), "builtin as JSON": ("ring", _table_file(tmp_path, "ring", "ring")),
              "another table named ring": ("ring", _table_file(tmp_path, "ring", BEND))}[which]
    with pytest.raises(ValueError, match=message) as e:
        small(tables=tables)
    assert all(repr(t) in str(e.value) for t in tables)


# ---------------------------------------------------------------------------------------------- resume


def test_resume_after_interruption_loses_and_duplicates_nothing(tmp_path):
    cfg = small(planners=("random",), trials=4)  # real trials in the C world; random compiles nothing
    out = str(tmp_path / "r")
    calls = []

    def interrupted(spec, config):  # the sweep is "killed" while running its second trial
        calls.append(spec)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return ex.execute(spec, config)

    with pytest.raises(KeyboardInterrupt):
        ex.run_sweep(cfg, out, progress=False, execute_fn=interrupted)
    assert len(ex.read_records(out)) == 1
    with open(os.path.join(out, "results.jsonl"), "a") as f:
        f.write('{"table": "ring", "planner": "rand')  # a write cut short by the kill
    res = ex.run_sweep(cfg, out, progress=False)
    assert (res.ran, res.skipped, res.failed) == (3, 1, 0)
    keys = [ex.record_key(r) for r in ex.read_records(out)]
    assert len(keys) == 4 and sorted(keys) == sorted(s.key for s in cfg.specs())
    again = ex.run_sweep(cfg, out, progress=False)
    assert again.ran == 0 and len(ex.read_records(out)) == 4


def test_failed_trial_is_retried_once_then_recorded(tmp_path):
    cfg = small(planners=("random",), max_steps=1)
    seen = []

    def flaky(spec, config):  # trial 0 fails once, trial 1 always
        seen.append(spec["trial"])
        if spec["trial"] == 1 or seen.count(0) == 1:
            raise RuntimeError(f"boom {spec['trial']}")
        return ex.execute(spec, config)

    res = ex.run_sweep(cfg, str(tmp_path / "f"), progress=False, execute_fn=flaky)
    assert sorted(seen) == [0, 0, 1, 1] and res.failed == 1
    by_trial = {r["trial"]: r for r in ex.read_records(str(tmp_path / "f"))}
    assert not by_trial[0]["failed"]
    assert by_trial[1]["failed"] and by_trial[1]["attempts"] == 2 and "RuntimeError: boom 1" in by_trial[1]["error"]
    row = res.rows[0]
    assert row["trials"] == 1 and row["crashed"] == 1
    # --retry-failed runs it again (a fresh record; the summary uses the latest)
    again = ex.run_sweep(cfg, str(tmp_path / "f"), progress=False, retry_failed=True)
    assert again.ran == 1 and again.rows[0]["trials"] == 2 and again.rows[0]["crashed"] == 0


def test_ray_runner_on_a_local_instance(tmp_path):
    pytest.importorskip("ray", reason="Ray is the optional extra: pip install -e '.[ray]'")
    cfg = small(planners=("random",), trials=1, max_steps=1)
    res = ex.run_sweep(cfg, str(tmp_path / "ray"), ray_address="auto", progress=False)
    (r,) = ex.read_records(str(tmp_path / "ray"))
    assert res.ran == 1 and not r["failed"] and r["steps"] == 1
    # the same trial in this process gives the same record (same block, same noise)
    local = ex.run_sweep(cfg, str(tmp_path / "local"), progress=False)
    (q,) = ex.read_records(str(tmp_path / "local"))
    assert local.ran == 1 and q["poses"] == r["poses"] and q["actions"] == r["actions"]


# ---------------------------------------------------------------------------------------------- summary


def _rec(planner, trial, progress, fell=False, goal=False, tipped=False, sims=(10, 20), plan=(0.1, 0.3), failed=False):
    r = {"table": "open", "planner": planner, "budget": 1.0, "trial": trial, "budget_unit": "seconds"}
    if failed:
        return {**r, "failed": True, "error": "x", "attempts": 2}
    return {**r, "failed": False, "progress": progress, "fell": fell, "goal": goal, "tipped": tipped,
            "steps": len(sims), "simulations": list(sims), "plan_time": list(plan), "wall_time": [p + 1 for p in plan]}


def test_summary_numbers_from_known_records(tmp_path):
    records = [_rec("npt", 0, 0.2, fell=True), _rec("npt", 1, 0.5), _rec("npt", 2, 1.0, goal=True, sims=(30,), plan=(0.2,)),
               _rec("npt", 3, 0, failed=True), _rec("oracle", 0, 0.1, failed=True), _rec("oracle", 0, 0.9, tipped=True)]
    rows = ex.summarize(records)
    npt, oracle = rows
    assert npt["trials"] == 3 and npt["crashed"] == 1
    assert npt["progress_mean"] == pytest.approx(100 * (0.2 + 0.5 + 1.0) / 3)
    assert npt["progress_se"] == pytest.approx(np.std([20, 50, 100], ddof=1) / math.sqrt(3))
    assert npt["fall_rate"] == pytest.approx(1 / 3) and npt["goal_rate"] == pytest.approx(1 / 3)
    assert npt["tipped_rate"] == 0 and npt["steps_mean"] == pytest.approx(5 / 3)
    assert npt["sims_per_step"] == pytest.approx((10 + 20 + 10 + 20 + 30) / 5)
    assert npt["plan_time_per_step"] == pytest.approx((0.1 + 0.3) * 2 / 5 + 0.2 / 5)
    # the oracle's trial 0 was re-run after failing: the latest record counts
    assert oracle["trials"] == 1 and oracle["crashed"] == 0 and oracle["progress_se"] is None
    assert oracle["tipped_rate"] == 1.0
    md = ex.summary_markdown(rows)
    assert "| open | npt | 1 s | 3 | 56.7 ± 23.3 | 33 | 33 | 0 |" in md
    ex.write_summary(str(tmp_path), rows)
    import csv

    got = list(csv.DictReader(open(tmp_path / "summary.csv")))
    assert [g["planner"] for g in got] == ["npt", "oracle"] and float(got[0]["progress_mean"]) == pytest.approx(56.6667, 1e-4)
    # planning time per simulation, pooled over pushes: (0.1 + 0.3) * 2 + 0.2 s over 90 simulations
    assert npt["us_per_sim"] == pytest.approx(1e6 * 1.0 / 90)
    assert npt["tree_depth"] is None  # these records have no tree statistics


def test_time_budget_summary_shows_what_the_budget_bought(tmp_path):
    """First-push simulations (median, cv over trials; flagged above 15%) and the 10-90% range over
    all pushes, for time budgets only; sims.png draws them."""
    records = [_rec("npt", i, 0.5, sims=(1000 + 100 * i, 500)) for i in range(4)]
    records += [_rec("pft30", i, 0.5, sims=(1000, 900)) for i in range(4)]
    rows = ex.summarize(records)
    npt, pft = rows
    assert npt["sims_first_median"] == pytest.approx(1150) and npt["sims_first_cv"] == pytest.approx(
        np.std([1000, 1100, 1200, 1300], ddof=1) / 1150)
    assert pft["sims_first_cv"] == 0 and (npt["sims_p10"], npt["sims_p90"]) == (500, pytest.approx(1230))
    md = ex.summary_markdown(rows)
    assert "| open | npt | 1 s | 1150 | 11% |" in md and "| open | pft30 | 1 s | 1000 | 0% |" in md
    assert "Simulations per push at the time budget" not in ex.summary_markdown(
        [{**r, "budget_unit": "simulations"} for r in rows])
    assert report.plot_sims(records, str(tmp_path / "sims.png")) and os.path.getsize(tmp_path / "sims.png") > 0
    assert not report.plot_sims([{**r, "budget_unit": "simulations"} for r in records], str(tmp_path / "no.png"))


def test_summary_reports_what_the_search_built():
    """The tree columns are per-plan means of the records' `TreeStats` (visited / revisited below the root)."""
    tree = lambda d, v, rv, outc: {"depth": d, "nodes": [1, 9, 3, 0], "visited": [1, *v], "revisited": [1, *rv],
                                   "root_actions": 4, "outcomes_root": outc, "outcomes": 2.0, "prepared": 1 + sum(v)}
    a = {**_rec("npt", 0, 0.5), "tree": [tree(1, [0, 0, 0], [0, 0, 0], 9.0), tree(2, [3, 0, 0], [1, 0, 0], 7.0)]}
    b = {**_rec("npt", 1, 0.5), "tree": [tree(3, [4, 2, 0], [2, 1, 0], 2.0)]}
    row, = ex.summarize([a, b])
    assert row["tree_depth"] == pytest.approx(2.0) and row["tree_visited"] == pytest.approx(3.0)
    assert row["tree_revisited"] == pytest.approx(4 / 3) and row["tree_outcomes"] == pytest.approx(6.0)
    assert row["tree_prepared"] == pytest.approx(4.0) and row["tree_root_actions"] == 4
    assert "| open | npt | 1 s | 2.00 | 3.0 | 1.3 | 4.0 | 6.0 | 4.0 |" in ex.summary_markdown([row])


def test_paired_differences_from_known_records(tmp_path):
    # progress per trial: npt 20 50 100 (trial 3 crashed); oracle 40 50 60 90; random only on trial 0
    records = [_rec("npt", 0, 0.2, fell=True), _rec("npt", 1, 0.5), _rec("npt", 2, 1.0, goal=True),
               _rec("npt", 3, 0, failed=True), _rec("oracle", 0, 0.4), _rec("oracle", 1, 0.5), _rec("oracle", 2, 0.6),
               _rec("oracle", 3, 0.9), _rec("random", 0, 0.1)]
    cfg = small(tables=("open",), planners=("oracle", "greedy", "npt", "random"), budgets=(1.0,), budget_unit="seconds")
    rows = ex.paired_differences(records, cfg)
    assert [(r["planner_a"], r["planner_b"], r["pairs"]) for r in rows] == [  # config order; greedy has no records
        ("oracle", "npt", 3), ("oracle", "random", 1), ("npt", "random", 1)]
    on = rows[0]  # oracle minus npt over trials 0-2: progress +20 0 -40, fell 0 0 -100 pp, goal 0 0 -100 pp
    assert on["progress_diff"] == pytest.approx(-20 / 3) and on["fall_diff"] == pytest.approx(-100 / 3)
    assert on["goal_diff"] == pytest.approx(-100 / 3) and on["budget_unit"] == "seconds"
    # bootstrap-t (`mean_interval`): at 3 pairs the interval may reach past the data, but holds the mean
    assert on["progress_lo"] < -40 < on["progress_diff"] < on["progress_hi"] and on["verdict"] == "undecided"
    assert on["fall_lo"] <= on["fall_diff"] <= on["fall_hi"] and 0.5 < on["progress_p"] <= 1
    assert ex.paired_differences(records, cfg) == rows  # a fixed seed: the same intervals every time
    assert rows[1]["progress_diff"] == pytest.approx(30) and rows[1]["progress_lo"] is None  # one pair: no interval
    assert rows[1]["verdict"] == "undecided"
    # without a config: first-seen order, the same numbers
    assert [(r["planner_a"], r["planner_b"]) for r in ex.paired_differences(records)][0] == ("npt", "oracle")
    assert ex.paired_differences(records)[0]["progress_diff"] == pytest.approx(20 / 3)

    # an interval above 0 says A is better, below 0 that B is; the summary marks both
    clear = [_rec(p, i, 0.5 + (0.1 * i + 0.2 if p == "npt" else 0)) for p in ("pft30", "npt") for i in range(4)]
    (c,) = ex.paired_differences(clear)
    assert (c["planner_a"], c["planner_b"], c["verdict"]) == ("pft30", "npt", "npt better")
    assert c["progress_hi"] < 0 and c["progress_diff"] == pytest.approx(-35)
    (c,) = ex.paired_differences(clear[4:] + clear[:4])
    assert c["verdict"] == "npt better" and c["progress_lo"] > 0

    ex.write_summary(str(tmp_path), ex.summarize(records, cfg), rows)
    md = open(tmp_path / "summary.md").read()
    assert md.index("| open | npt | 1 s | 3 |") < md.index("## Paired differences (A minus B)")
    assert "| open | 1 s | oracle | npt | 3 | -6.7 [" in md and "| open | 1 s | oracle | random | 1 | +30.0 | +0.0 | +0.0 |" in md
    assert md.count("]*") == 0  # no interval here excludes 0
    ex.write_summary(str(tmp_path), ex.summarize(clear), ex.paired_differences(clear))
    assert "| pft30 | npt | 4 | -35.0 [" in open(tmp_path / "summary.md").read() and "]*" in open(tmp_path / "summary.md").read()
    import csv

    got = list(csv.DictReader(open(tmp_path / "paired.csv")))
    assert len(got) == 1 and got[0]["verdict"] == "npt better" and float(got[0]["progress_diff"]) == pytest.approx(-35)


def test_sweep_and_report_carry_the_paired_differences(tmp_path):
    cfg = small(tables=("open",), planners=("random", "oracle"))

    def scripted(spec, config):  # the oracle makes 10 points more progress on every block
        r = _rec(spec["planner"], spec["trial"], 0.3 + 0.2 * spec["trial"] + (0.1 if spec["planner"] == "oracle" else 0))
        return {**r, "budget": spec["budget"], "budget_unit": "simulations", "steps": 1, "poses": [[-0.75, 0, 0], [-0.6, 0, 0]],
                "actions": [0.0], "com": [0.0, 0.0], "final_pose": [-0.6, 0, 0]}

    out = str(tmp_path / "p")
    res = ex.run_sweep(cfg, out, progress=False, execute_fn=scripted)
    (row,) = res.paired
    assert (row["planner_a"], row["planner_b"], row["pairs"]) == ("random", "oracle", 2)
    assert row["progress_diff"] == pytest.approx(-10) and row["verdict"] == "oracle better"
    assert "## Paired differences (A minus B)" in open(os.path.join(out, "summary.md")).read()
    assert len(open(os.path.join(out, "paired.csv")).read().splitlines()) == 2
    report.write_report(out, figures=False)
    md = open(os.path.join(out, "report.md")).read()
    assert md.index("| open | random | 8 sims | 2 |") < md.index("## Paired differences (A minus B)")
    assert "- open, 8 sims: random vs oracle: **oracle better** (progress -10.0 pp [-10.0, -10.0], 2 pairs)" in md


def _claim_records(diffs_by_table, budgets=(0.5, 1.0, 5.0), trials=6, unit="paper"):
    """npt and pft30 records on each table, npt ahead of pft30 by diffs_by_table[t](trial) points
    at budgets >= 1 and 50 points behind at 0.5 (below the claim's budgets)."""
    out = []
    for t, diff in diffs_by_table.items():
        for b in budgets:
            for i in range(trials):
                base = 0.2 + 0.05 * i
                d = -0.5 if b < 1 else diff(i) / 100
                for p, prog in (("pft30", base), ("npt", base + d)):
                    out.append({**_rec(p, i, prog), "table": t, "budget": b, "budget_unit": unit})
    return out


def test_claim_verdicts_hold_fail_or_stay_undecided():
    records = _claim_records({"open": lambda i: 10 + i, "strip": lambda i: -5 - i, "ring": lambda i: (-1) ** i * 20})
    rows = ex.claim_verdicts(records)
    by = {r["table"]: r for r in rows}
    assert [r["table"] for r in rows] == ["open", "strip", "ring", "all"] and {r["baseline"] for r in rows} == {"pft30"}
    assert by["open"]["budgets"] == [1.0, 5.0]  # 0.5 s is below the claim's 1 s, so npt's -50 there is left out
    assert by["open"]["verdict"] == "holds" and by["open"]["progress_diff"] == pytest.approx(12.5)
    assert by["open"]["progress_lo"] > 0 and (by["open"]["better_at"], by["open"]["worse_at"], by["open"]["cells"]) == (2, 0, 2)
    assert by["strip"]["verdict"] == "fails" and by["strip"]["progress_hi"] < 0 and by["strip"]["worse_at"] == 2
    assert by["ring"]["verdict"] == "undecided" and by["ring"]["progress_diff"] == pytest.approx(0)
    assert by["all"]["pairs"] == 18 and by["all"]["cells"] == 6
    assert by["all"]["progress_diff"] == pytest.approx((12.5 - 7.5 + 0) / 3)
    md = ex.claim_markdown(rows)
    assert "npt >= PFT-DPW(N) at >= 1 s per push" in md and "| per table | open | pft30 | 6 | +12.5 [" in md and md.index("| primary | all |") < md.index("| per table | open |") and "**fails**" in md
    # simulation budgets: every budget counts
    sims = ex.claim_verdicts(_claim_records({"open": lambda i: 10}, unit="simulations"))
    assert sims[0]["budgets"] == [0.5, 1.0, 5.0] and sims[0]["progress_diff"] == pytest.approx((10 + 10 - 50) / 3)
    # a block a planner did not finish at every budget is left out; no npt, no verdicts
    assert ex.claim_verdicts([r for r in records if not (r["trial"] == 0 and r["budget"] == 5.0 and r["planner"] == "npt")
                              ])[0]["pairs"] == 5
    assert ex.claim_verdicts([r for r in records if r["planner"] != "npt"]) == []


def test_sweep_and_report_carry_the_claim_and_its_figure(tmp_path):
    cfg = small(tables=("open", "strip"), planners=("npt", "pft30"), budget_unit="paper", budgets=(1, 5), trials=3)

    def scripted(spec, config):  # npt 10 points ahead on open, 10 behind on strip, at both budgets
        sign = 1 if spec["table"] == "open" else -1
        prog = 0.3 + 0.1 * spec["trial"] + (sign * 0.1 if spec["planner"] == "npt" else 0)
        r = _rec(spec["planner"], spec["trial"], prog)
        return {**r, "table": spec["table"], "budget": spec["budget"], "budget_unit": "paper", "steps": 1,
                "poses": [[-0.75, 0, 0], [-0.6, 0, 0]], "actions": [0.0], "com": [0.0, 0.0], "final_pose": [-0.6, 0, 0]}

    out = str(tmp_path / "claim")
    res = ex.run_sweep(cfg, out, progress=False, execute_fn=scripted)
    assert [(r["table"], r["verdict"]) for r in res.claim] == [("open", "holds"), ("strip", "fails"), ("all", "undecided")]
    assert "## The paper's claim: npt >= PFT-DPW(N) at >= 1 s per push" in open(os.path.join(out, "summary.md")).read()
    report.write_report(out)
    md = open(os.path.join(out, "report.md")).read()
    assert "| per table | open | pft30 | 3 | +10.0 [+10.0, +10.0]* n=3 | <0.001 | <0.001 | 2 / 0 of 2 | **holds** |" in md and "![paired differences](paired.png)" in md
    assert os.path.getsize(os.path.join(out, "paired.png")) > 0 and os.path.getsize(os.path.join(out, "results.png")) > 0


def test_paper_budgets_follow_table_i():
    ps = ex.paper_simulations
    for planner, counts in ex.PAPER_TABLE_I.items():  # Table I's own points, rounded
        assert [ps(planner, t) for t in (1, 5, 10)] == [round(c) for c in counts]
    assert [ps("npt", t) for t in (0.5, 2, 3)] == [163, 817, 1308]  # linear through (0, 0) and the points
    assert ps("pft100", 0.5) == 15 and ps("pft100", 2) == 103 and ps("npt", 20) == 9839  # 5-10 s extended
    assert ps("oracle", 3) == ps("npt", 3) and ps("pft30rs", 2) == ps("pft30", 2)
    assert ps("greedy", 1) == ps("random", 10) == 0 and ps("pft100", 0.01) == 1
    with pytest.raises(ValueError, match="'pft50'"):
        ps("pft50", 1)
    with pytest.raises(ValueError, match="paper budget unit has no simulation count for planner 'pft50'"):
        small(planners=("npt", "pft50"), budget_unit="paper", budgets=(1,))
    for n in (1, 15, 16, 63, 64, 255, 256, 1023, 1024, 4807, 100000):
        b = ex.paper_batch_size(n)
        assert b in (1, 4, 16, 64) and (b == 1 or n / b >= 16) and (b == 64 or n / (4 * b) < 16)


def test_a_paper_budget_plans_the_paper_count_at_its_batch():
    from npdpw.experiment.trial import planner_budget
    from npdpw.pushing import DEFAULT_DPW

    cfg = small(planners=("pft100", "npt", "greedy"), budget_unit="paper", budgets=(0.5, 10))
    d = planner_budget(DEFAULT_DPW, "pft100", 0.5, cfg)
    assert (d.num_simulations, d.time_budget, d.batch_size) == (15, None, 1)
    d = planner_budget(DEFAULT_DPW, "npt", 10, cfg)
    assert (d.num_simulations, d.batch_size) == (4807, 64)
    assert planner_budget(DEFAULT_DPW, "npt", 10, cfg.replace(search={"batch_size": 8})).batch_size == 8
    assert planner_budget(DEFAULT_DPW, "npt", 2, small(budget_unit="seconds", budgets=(2,))).time_budget == 2.0


def test_a_paper_budget_sweep_records_the_paper_count(tmp_path):
    cfg = small(planners=("oracle",), budget_unit="paper", budgets=(0.05,), trials=1, max_steps=1)
    res = ex.run_sweep(cfg, str(tmp_path / "paper"), progress=False)
    (r,) = res.records
    assert r["budget_unit"] == "paper" and r["simulations"] == [16] * r["steps"]  # round(325.3 * 0.05)
    assert "0.05 paper-s" in open(tmp_path / "paper" / "summary.md").read()
    doc = json.load(open(tmp_path / "paper" / "config.json"))
    assert doc["paper_budgets"] == {"oracle": {"0.05": {"num_simulations": 16, "batch_size": 1}}}
    from npdpw import pushing  # config.json records the resolved settings: here the default search

    assert doc["rollout"] == pushing.DEFAULT_ROLLOUT and doc["dpw"]["max_depth"] == pushing.DEFAULT_DPW.max_depth
    assert doc["dpw"]["num_simulations"] == pushing.DEFAULT_DPW.num_simulations  # budgets are set per planner


def test_engine_auto_is_the_c_world_on_a_cpu():
    import jax

    cfg = small(engine="auto")
    assert cfg.engine == ("mujoco" if jax.default_backend() == "cpu" else "mjx")
    assert ex.ExperimentConfig.from_dict(cfg.to_dict()).engine == cfg.engine  # recorded resolved
    assert ex.ExperimentConfig(tables=("ring",), planners=("random",), budgets=(1,), trials=1).engine == cfg.engine
    with pytest.raises(ValueError, match="engine must be one of"):
        small(engine="bullet")


def test_results_folder_rejects_corrupt_lines(tmp_path):
    out = tmp_path / "c"
    out.mkdir()
    (out / "results.jsonl").write_text('{"table": "ring"}\n')
    with pytest.raises(ex.FolderError, match="no config.json"):
        ex.ResultsFolder(str(out)).check({"experiment": {}, "checkpoint_fingerprint": ""})
    (out / "results.jsonl").write_text('not json\n{"a": 1}\n')
    with pytest.raises(ex.FolderError, match="line 1"):
        ex.read_records(str(out))


# ---------------------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("args, message", [
    (["--maps", "moon"], "unknown table"),
    (["--planners", "npt", "alphago"], "unknown planner"),
    (["--preset", "huge"], "unknown preset"),
    (["--budgets", "0"], "--budgets"),
    (["--budgets", "1", "-2"], "--budgets"),
    (["--budgets", "1"], "needs --budget-unit: the quick preset counts budgets in paper"),  # not silently paper-s
    (["--preset", "lookahead", "--budgets", "1"], "needs --budget-unit"),
    (["--run", "/nonexistent/run"], "not a training run"),
    (["--trials", "0"], "--trials"),
    (["--workers", "1", "--ray", "auto"], "exclude"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, args, message):
    out = str(tmp_path / "out")
    assert main_code(["run", "--out", out] + args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not os.path.exists(out)


@pytest.mark.parametrize("kind", ["file", "corrupt", "bad-config"])
def test_unreadable_results_folder_is_exit_2_and_untouched(tmp_path, capsys, kind):
    out = tmp_path / "out"
    if kind == "file":
        out.write_text("x")
    else:
        out.mkdir()
        (out / "config.json").write_text("{not json" if kind == "bad-config" else json.dumps(
            ex.config_document(ex.preset("quick", checkpoint=CKPT))))
        (out / "results.jsonl").write_text("garbage\n")
    before = snapshot(str(out)) if out.is_dir() else out.read_bytes()
    assert evaluate.main(["run", "--out", str(out), "--run", CKPT]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "error" in err[0]
    assert (snapshot(str(out)) if out.is_dir() else out.read_bytes()) == before


def test_no_arguments_is_the_quick_preset(monkeypatch):
    seen = {}
    monkeypatch.setitem(evaluate.SUBCOMMANDS, "run", (*evaluate.SUBCOMMANDS["run"][:2], lambda a: seen.setdefault("a", a) and 0))
    assert evaluate.main([]) == 0
    assert seen["a"].command == "run" and seen["a"].preset == "quick" and seen["a"].out is None
    q = ex.preset("quick")
    assert q.budget_unit == "paper" and {"npt", "oracle", "greedy"} <= set(q.planners) and q.trials >= 6
    p = ex.preset("paper")
    assert p.budgets == (0.5, 1.0, 2.0, 3.0, 5.0, 10.0) and p.trials == 15 and p.budget_unit == "paper"
    assert set(p.tables) == {"open", "strip", "ring"} and p.planners[:5] == ("npt", "pft10", "pft30", "pft100", "oracle")


def test_throughput_subcommand_without_its_module(monkeypatch, capsys):
    monkeypatch.setattr(evaluate, "_throughput_module", lambda: None)
    assert evaluate.main(["throughput"]) == 2
    assert "throughput" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- report


def test_report_assembles_figures_context_and_throughput(cli_run, capsys):
    out, _, _ = cli_run
    for f in ("results.png", "example_plan.png", "episode.gif"):
        os.remove(os.path.join(out, f))
    open(os.path.join(out, "context.png"), "wb").write(open(os.path.join(out, "summary.md"), "rb").read())
    json.dump({"rows": [{"planner": "npt", "batch": 16, "sims_per_s": 1234.5}]}, open(os.path.join(out, "throughput.json"), "w"))
    assert evaluate.main(["report", out]) == 0
    md = open(os.path.join(out, "report.md")).read()
    for needle in ("![results](results.png)", "![example plan](example_plan.png)", "episode.gif",
                   "![context](context.png)", "| npt | 16 | 1234 |", "| ring | npt | 8 sims | 1 |"):
        assert needle in md, needle
    from PIL import Image

    gif = Image.open(os.path.join(out, "episode.gif"))
    assert gif.n_frames >= 2
    ex_trial = report.pick_example(ex.read_records(out))
    assert ex_trial["planner"] == "npt" and ex_trial["table"] == "ring"


def test_report_of_a_non_results_folder_is_exit_2(tmp_path, capsys):
    assert evaluate.main(["report", str(tmp_path)]) == 2
    assert "not a results folder" in capsys.readouterr().err


def test_world_close_releases_the_c_engine_and_contexts_are_closed_when_replaced(monkeypatch):
    import jax

    from npdpw import pushing
    from npdpw.experiment import trial

    world = ex.World(pushing.load_models(CKPT).sim, "mujoco")
    pose, _, valid = world.push(jax.random.key(0), np.zeros(3), 0.0, np.zeros(2))
    assert valid and pose[0] > 0.05  # pushed along +x
    engine = world._engine
    world.close()
    world.close()  # idempotent
    assert world._engine is None and engine._rollout is None
    # `execute` for another experiment closes the context it replaces.
    closed = []
    old = trial.TrialContext.__new__(trial.TrialContext)
    monkeypatch.setattr(trial.TrialContext, "close", lambda self: closed.append(self))
    monkeypatch.setattr(trial, "_CONTEXTS", {"another experiment": old})

    class FakeContext:
        def __init__(self, cfg):
            pass

        def run(self, spec):
            return {"ran": spec.trial}

    monkeypatch.setattr(trial, "TrialContext", FakeContext)
    assert trial.execute(ex.TrialSpec("ring", "random", 8.0, 0).to_dict(), small().to_dict()) == {"ran": 0}
    assert closed == [old] and "another experiment" not in trial._CONTEXTS


def test_repeated_search_options_add_up_and_fall_test_parses():
    """`--search preset=alg1 ... --search observed_start=false` keeps both (how docs/experiment.md resumes
    the folders from before issue 18); --fall-test takes com or centre only."""
    p = evaluate.build_parser("run")
    a = p.parse_args(["run", "--search", "preset=alg1", "--fall-test", "centre", "--search", "observed_start=false"])
    assert a.search == [("preset", "alg1"), ("observed_start", False)] and a.fall_test == "centre"
    with pytest.raises(SystemExit):
        p.parse_args(["run", "--fall-test", "edge"])
