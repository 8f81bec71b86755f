"""Learning and planning on objects of any flat shape (issue 28), on the shipped checkpoints
(`checkpoints/shapes`: `train.py --preset shapes`; `checkpoints/shapes_offset`: `--preset
shapes_offset`): the models read the outline, PFT-DPW's particles lie in the footprint's
material, centred assumes the area centroid, 2-D actions stay within the outline's extent, and a
trial draws a whole shape."""

from __future__ import annotations

import json
import math
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npdpw import pushing
from npdpw import experiment as ex
from npdpw.pushing.problem import offset_range
from sim import shapes as sh
from sim.tables import get_table

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RUN, OFFSET_RUN = "checkpoints/shapes", "checkpoints/shapes_offset"
DPW = pushing.DEFAULT_DPW.replace(num_simulations=24, time_budget=None, batch_size=1)  # one batch shape to compile


@pytest.fixture(scope="module")
def models():
    return pushing.load_models(RUN)


@pytest.fixture(scope="module")
def offset_models():
    return pushing.load_models(OFFSET_RUN)


@pytest.fixture(scope="module")
def table():
    return get_table("strip")


@pytest.fixture(scope="module")
def obj(models):
    return ex.trial_object(0, "strip", 3, models.sim)


def test_shipped_shape_models(models, offset_models):
    """checkpoints/shapes, shapes4k (the shapes_centre preset's, on twice the objects),
    shapes_offset, shapes_precise (the action (angle, offset, length) on shapes4k's objects, the
    shapes_capsule preset's) and shapes_paddle (the same pushed with a paddle, the shapes preset's
    since issue 45) are trained on the family a robot can finish (issue 36); the
    first family's models are checkpoints/shapes_stress and shapes_stress_offset (its preset)."""
    from npdpw.models.checkpoint import load_run_split
    from npdpw.models.training import PRESETS
    from sim.config import shape_family, shape_family_paddle, shape_family_stress

    stress = [pushing.load_models(os.path.join(ROOT, "checkpoints", name)) for name in ("shapes_stress", "shapes_stress_offset")]
    run4k = os.path.join(ROOT, ex.preset("shapes_centre").checkpoint)
    assert ex.preset("shapes_centre").checkpoint == "checkpoints/shapes4k"
    run_precise = os.path.join(ROOT, ex.preset("shapes_capsule").checkpoint)
    assert ex.preset("shapes_capsule").checkpoint == "checkpoints/shapes_precise"
    run_paddle = os.path.join(ROOT, ex.preset("shapes").checkpoint)
    assert ex.preset("shapes").checkpoint == "checkpoints/shapes_paddle"
    paddle = pushing.load_models(run_paddle)
    assert paddle.sim == shape_family_paddle() and paddle.sim.pusher.width == 0.08 and paddle.length_range == (0.01, 0.25)
    for m, a, family in ((models, 1, shape_family()), (offset_models, 2, shape_family()), (pushing.load_models(run4k), 1, shape_family()),
                         (pushing.load_models(run_precise), 3, shape_family()), (paddle, 3, shape_family()),
                         (stress[0], 1, shape_family_stress()), (stress[1], 2, shape_family_stress())):
        assert m.sim.shapes == family.shapes
        assert m.pnp.config.shape_vertices == sh.SHAPE_VERTICES and m.sup.config.shape_vertices == sh.SHAPE_VERTICES
        assert m.sup.config.n_hidden == 4 and m.action_dim == a
    assert ex.preset("shapes_stress").checkpoint == "checkpoints/shapes_stress"
    # checkpoints/shapes4k, shapes_precise and shapes_paddle are what `train.py --preset shapes4k |
    # shapes_precise | shapes_paddle` make: their data, split and schedules (the same 4,000 objects)
    for run, name in ((run4k, "shapes4k"), (run_precise, "shapes_precise"), (run_paddle, "shapes_paddle")):
        data, train_idx, _ = load_run_split(run)
        p = PRESETS[name]
        gen = data["sim_config"]["generation"]
        assert (gen["n_objects"], gen["n_pushes"], gen["seed"], gen["per_shape"]) == (p.data.n_objects, p.data.n_pushes, p.data.seed, p.data.per_shape)
        assert gen.get("length_range") == (None if p.data.length_range is None else list(p.data.length_range))
        assert gen.get("offset_fraction", 0.0) == p.data.offset_fraction
        assert len(train_idx) == 3600
        for kind in ("pnp", "supervised"):
            trained = json.load(open(os.path.join(run, kind, "config.json")))["train"]
            assert trained["steps"] == getattr(p, f"{kind}_train").steps


def test_trial_shapes_are_seeded_and_in_the_family(models, obj):
    assert obj.shape == (sh.SHAPE_ROW_DIM,)
    np.testing.assert_array_equal(obj, ex.trial_object(0, "strip", 3, models.sim))
    assert not np.array_equal(obj, ex.trial_object(0, "strip", 4, models.sim))
    sh.check_shape_rows(obj[None])
    assert 0.08 <= sh.shape_from_row(obj).diameter <= 0.15
    assert sh.boundary_distance(sh.row_vertices(obj), obj[sh.SHAPE_COM]) >= 0.008


def test_particles_lie_in_the_footprint_and_baselines_read_the_row(models, table, obj):
    agent = pushing.make_agent("pft16", table, models, dpw=DPW)
    agent.precompile = False  # only the belief is looked at: no search to compile
    belief = agent.reset(jax.random.key(0), np.asarray(table.start), obj)
    parts = np.asarray(belief.particles)
    assert parts.shape == (16, 7)
    assert sh.contains(sh.row_vertices(obj), parts[:, 3:5]).all()
    f = models.sim.shapes
    assert np.all((parts[:, 5] >= f.friction[0]) & (parts[:, 5] <= f.friction[1]))
    assert np.ptp(parts[:, 6]) > 0.05  # mass is uncertain
    oracle, centred = (pushing.make_agent(name, table, models, dpw=DPW) for name in ("oracle", "centred"))
    oracle.precompile = centred.precompile = False
    oracle = oracle.reset(None, np.asarray(table.start), obj)
    np.testing.assert_allclose(np.asarray(oracle.particles)[0, 3:], obj[sh.SHAPE_HIDDEN], rtol=1e-6)
    centred = centred.reset(None, np.asarray(table.start), obj)
    np.testing.assert_allclose(np.asarray(centred.particles)[0, 3:], sh.prior_middle(models.sim), atol=1e-7)


def test_npt_conditions_on_the_outline(models, table):
    """The same empty history, a triangle and an L of one size: q(z | x) and the predictions differ."""
    agent = pushing.make_agent("npt", table, models, dpw=DPW)
    agent.precompile = False  # only the belief is looked at: no search to compile
    tri = sh.canonical([[0, 0], [0.1, 0], [0.05, 0.08]], 0.04)[0].row((0.0, 0.01), 0.5, 0.3)
    ell = sh.canonical([[0, 0], [0.1, 0], [0.1, 0.03], [0.03, 0.03], [0.03, 0.08], [0, 0.08]], 0.04)[0].row(
        (0.0, 0.0), 0.5, 0.3)
    a = agent.reset(None, np.asarray(table.start), tri)
    b = agent.reset(None, np.asarray(table.start), ell)
    assert not np.allclose(np.asarray(a.z_mean), np.asarray(b.z_mean), atol=1e-3)


@pytest.mark.parametrize("name", ["npt", "pft16", "oracle", "centred", "greedy"])
def test_each_planner_plans_a_shape_with_offsets_inside_its_extent(offset_models, table, obj, name):
    agent = pushing.make_agent(name, table, offset_models, dpw=DPW)
    pose = np.asarray(table.start, np.float64)
    belief = agent.reset(jax.random.key(0), pose, obj)
    d = agent.act(jax.random.key(1), belief)
    lo, hi = sh.offset_range(sh.row_vertices(obj), d.action - pose[2])
    assert lo - 1e-6 <= d.offset <= hi + 1e-6, (d.offset, lo, hi)


def test_the_jitted_offset_range_is_the_geometrys():
    row = sh.canonical([[0, 0], [0.1, 0], [0.1, 0.03], [0.03, 0.03], [0.03, 0.08], [0, 0.08]], 0.04)[0].row()
    rel = np.linspace(-3, 3, 11)
    lo, hi = offset_range(jnp.asarray(row[sh.SHAPE_PROPERTIES], jnp.float32), jnp.asarray(rel, jnp.float32))
    want = sh.offset_range(sh.row_vertices(row), rel)
    np.testing.assert_allclose(lo, want[0], atol=1e-6)
    np.testing.assert_allclose(hi, want[1], atol=1e-6)


def test_yaw_period_counts_a_shapes_symmetry():
    square = sh.canonical([[0, 0], [0.1, 0], [0.1, 0.1], [0, 0.1]], 0.04)[0].row()
    hexagon = sh.canonical([[math.cos(k * math.pi / 3), math.sin(k * math.pi / 3)] for k in range(6)], 0.04)[0]
    ell = sh.canonical([[0, 0], [0.1, 0], [0.1, 0.03], [0.03, 0.03], [0.03, 0.08], [0, 0.08]], 0.04)[0].row()
    assert sh.yaw_period(square) == pytest.approx(math.pi / 2)
    assert sh.yaw_period(hexagon.row()) == pytest.approx(math.pi / 3)
    assert sh.yaw_period(ell) == pytest.approx(2 * math.pi)


def test_a_shape_trial_runs_in_the_mujoco_world(models, tmp_path):
    config = ex.ExperimentConfig(tables=("strip",), planners=("oracle",), budgets=(24,), budget_unit="simulations",
                                 trials=1, max_steps=2, engine="mujoco", checkpoint=RUN,
                                 search={"preset": "lookahead", "batch_size": 1})
    ctx = ex.TrialContext(config)
    try:
        rec = ctx.run(ex.TrialSpec("strip", "oracle", 24.0, 0))
    finally:
        ctx.close()
    assert len(rec["object"]) == sh.SHAPE_ROW_DIM and rec["steps"] >= 1
    np.testing.assert_allclose(rec["com"], np.asarray(rec["object"])[sh.SHAPE_COM], atol=1e-6)


def test_the_readme_shape_snippet_runs():
    """The README's shape block runs, continuing the first block's names (its imports, models and
    table: the first block as a whole runs in tests/test_pushing.py)."""
    text = open(os.path.join(ROOT, "README.md")).read()
    first = re.search(r"<!-- library-snippet -->\s*```python\n(.*?)```", text, re.S).group(1)
    m = re.search(r"<!-- shape-snippet -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README has no shape snippet"
    setup = first.split("\nagent = ")[0]  # up to the first block's agent: what the shape block continues
    assert "table = " in setup and "pushing" in setup
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        scope = {}
        small = "dpw=pushing.DEFAULT_DPW.replace(num_simulations=8, time_budget=None, batch_size=1)"
        assert m.group(1).count("budget=0.5") == 1
        # 8 simulations one at a time in place of 0.5 s, whose search compiles every batch size up to 64
        exec(compile(setup, "README.md", "exec"), scope)
        exec(compile(m.group(1).replace("budget=0.5", small), "README.md", "exec"), scope)
    finally:
        os.chdir(cwd)
    assert 0.0 <= float(scope["decision"].action) < 2 * math.pi


# ---------------------------------------------------------------------------------------------- a user's object

L_BRACKET = os.path.join(ROOT, "sim", "objects_json", "l_bracket.json")


def _run(argv):
    import evaluate

    return evaluate.main(["run", *argv, "--maps", "strip", "--budgets", "8", "--budget-unit", "simulations",
                          "--max-steps", "2", "--workers", "0", "--no-progress", "--no-figures",
                          "--search", "batch_size=1"])


def test_a_users_object_is_pushed_in_every_trial_from_the_command_line(tmp_path, capsys):
    """`evaluate.py run --object FILE` (the shapes preset and its models unless told otherwise):
    every trial pushes the file's object with its hidden COM; config.json records the object."""
    out = str(tmp_path / "mine")
    assert _run(["--object", L_BRACKET, "--planners", "oracle", "--trials", "2", "--out", out]) == 0
    obj = sh.load_shape(L_BRACKET)
    want = obj.shape.row(obj.com, 0.0, 0.0)
    records = ex.read_records(out)
    assert len(records) == 2 and all(not r["failed"] for r in records)
    for r in records:
        np.testing.assert_allclose(np.asarray(r["object"])[:sh.SHAPE_DYNAMICS.start], want[:sh.SHAPE_DYNAMICS.start],
                                   atol=1e-6)
    doc = ex.read_config(out)
    assert doc["experiment"]["user_object"] == json.load(open(L_BRACKET))
    assert doc["experiment"]["checkpoint"] == ex.preset("shapes").checkpoint and doc["experiment"]["budget_unit"] == "simulations"


def test_hidden_values_a_file_leaves_out_are_the_familys_draw_per_trial(models):
    """No COM, friction or mass in the file: each trial draws them from the family (the COM 8 mm or
    more inside the outline), seeded by the trial, the outline always the file's."""
    d = {k: v for k, v in json.load(open(L_BRACKET)).items() if k not in ("com",)}
    rows = [ex.trial_object(0, "strip", i, models.sim, d) for i in range(4)]
    assert len({tuple(r[sh.SHAPE_COM]) for r in rows}) == 4
    assert len({tuple(r[sh.SHAPE_DYNAMICS]) for r in rows}) == 4
    for r in rows:
        np.testing.assert_array_equal(r[:sh.SHAPE_COM.start], rows[0][:sh.SHAPE_COM.start])
        assert sh.boundary_distance(sh.row_vertices(r), r[sh.SHAPE_COM]) >= models.sim.shapes.com_margin
    np.testing.assert_array_equal(rows[2], ex.trial_object(0, "strip", 2, models.sim, d))
    given = ex.trial_object(0, "strip", 2, models.sim, {**d, "friction": 0.45})
    assert given[sh.SHAPE_DYNAMICS][0] == 0.45 and given[sh.SHAPE_DYNAMICS][1] == rows[2][sh.SHAPE_DYNAMICS][1]


@pytest.mark.parametrize("change,run,message", [
    ({"colour": "red"}, None, "unknown field"),
    ({"com": [0.09, 0.07]}, None, "'com' .* lies outside the footprint"),
    ({"scale": 1.5}, None, "larger than the objects the models of checkpoints/shapes_paddle were trained on"),
    ({}, "checkpoints/default", "needs shape models"),
])
def test_a_bad_object_is_refused_in_one_line_before_anything_is_written(tmp_path, capsys, change, run, message):
    d = json.load(open(L_BRACKET))
    scale = change.pop("scale", 1.0)
    d = {**d, "vertices": [[scale * x, scale * y] for x, y in d["vertices"]], **change}
    if scale != 1.0:
        d["com"] = [scale * c for c in d["com"]]
    path = tmp_path / "obj.json"
    path.write_text(json.dumps(d))
    out = tmp_path / "out"
    assert _run(["--object", str(path), "--planners", "oracle", "--trials", "1", "--out", str(out)]
                + (["--run", run] if run else [])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and re.search(message, err[0]), err
    assert not out.exists()
