"""The task a user sets (issue 27): goal poses (a yaw counted modulo the block's symmetry, the
orientation term, the leaf value's turning part) and the fall penalty as a table setting. Tables
without a goal yaw keep Eq. 1 bit for bit."""

from __future__ import annotations

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from npdpw.experiment import preset
from npdpw.pushing import PushProblem
from sim.tables import (DEFAULT_YAW_TOLERANCE, DISTANCE_WEIGHT, GOAL_REWARD, YAW_ARM, Table, TableError, get_table,
                        load_table, with_goal_pose, yaw_error, yaw_symmetry)

SQUARE = math.pi / 2


def test_symmetry_and_yaw_error():
    assert yaw_symmetry((0.05, 0.05)) == SQUARE and yaw_symmetry((0.05, 0.03, 0.02)) == math.pi
    e = yaw_error(np.array([0.0, math.pi / 4, math.pi / 2, -0.1, 3 * math.pi / 4 + 0.05]), math.pi / 4, SQUARE)
    np.testing.assert_allclose(e, [math.pi / 4, 0.0, math.pi / 4, math.pi / 4 - 0.1, 0.05], atol=1e-12)
    assert float(yaw_error(math.pi / 4 + math.pi, math.pi / 4, math.pi)) == pytest.approx(0.0, abs=1e-12)
    assert float(yaw_error(math.pi / 4 + math.pi / 2, math.pi / 4, math.pi)) == pytest.approx(math.pi / 2)
    assert np.all(e <= SQUARE / 2 + 1e-12)


def test_position_tables_keep_eq1_and_their_dicts():
    t = get_table("strip")
    xy = np.array([[0.75, 0.0], [0.5, 0.1], [0.0, 0.5], [0.7, 0.14]])
    d = np.sqrt(np.sum((xy - np.array([0.75, 0.0])) ** 2, axis=-1))
    on = np.asarray(t.on_table(xy))
    expected = -10.0 * d - 100.0 * ~on + 10000.0 * ((d <= 0.2) & on)
    np.testing.assert_array_equal(t.reward(xy), expected)
    assert set(t.to_dict()) == {"name", "polygons", "holes", "start", "goal", "goal_radius"}
    assert not t.pose_goal and Table.from_dict(t.to_dict()) == t


def test_the_fall_penalty_is_a_table_setting():
    t = Table.from_dict({**get_table("strip").to_dict(), "fall_penalty": 3000})
    off = np.array([0.0, 0.5])
    assert float(t.reward(off)) == pytest.approx(-10.0 * math.hypot(0.75, 0.5) - 3000.0)
    assert t.to_dict()["fall_penalty"] == 3000.0 and Table.from_dict(t.to_dict()) == t


def test_a_pose_goal_needs_position_and_yaw_modulo_the_symmetry():
    t = get_table("open_pose")
    assert t.pose_goal and t.goal_radius == 0.1 and t.goal_yaw == pytest.approx(math.pi / 4)
    assert t.yaw_tolerance == pytest.approx(DEFAULT_YAW_TOLERANCE)
    g = np.array(t.goal)
    assert bool(t.in_goal(g, yaw=math.pi / 4 + 0.2, symmetry=SQUARE))
    assert bool(t.in_goal(g, yaw=math.pi / 4 + 3 * SQUARE, symmetry=SQUARE))  # a square's 90 degrees
    assert not bool(t.in_goal(g, yaw=math.pi / 4 + SQUARE, symmetry=math.pi))  # a rectangle's 180
    assert not bool(t.in_goal(g, yaw=0.0, symmetry=SQUARE))
    assert not bool(t.in_goal(g + [0.15, 0.0], yaw=math.pi / 4, symmetry=SQUARE))  # 0.1 m, not 0.2
    assert float(t.reward(g, yaw=math.pi / 4 + 0.1, symmetry=SQUARE)) == pytest.approx(
        GOAL_REWARD - DISTANCE_WEIGHT * YAW_ARM * 0.1)
    assert float(t.reward(g, yaw=0.0, symmetry=SQUARE)) == pytest.approx(-DISTANCE_WEIGHT * YAW_ARM * math.pi / 4)
    with pytest.raises(ValueError, match="pose goal"):
        t.reward(g)


@pytest.mark.parametrize("field,value,match", [("goal_yaw", "north", "goal_yaw"), ("goal_yaw", float("inf"), "goal_yaw"),
                                               ("yaw_tolerance", 0.0, "yaw_tolerance"),
                                               ("fall_penalty", -1.0, "fall_penalty"),
                                               ("fall_penalty", True, "fall_penalty")])
def test_bad_task_fields_are_refused_in_one_line(tmp_path, field, value, match):
    d = {**get_table("strip").to_dict(), "goal_yaw": 0.5, field: value}
    path = tmp_path / "t.json"
    path.write_text(json.dumps(d))
    with pytest.raises(TableError, match=match) as e:
        load_table(path)
    assert "\n" not in str(e.value)


def test_a_yaw_tolerance_without_a_goal_yaw_is_refused():
    with pytest.raises(TableError, match="needs a 'goal_yaw'"):
        Table.from_dict({**get_table("strip").to_dict(), "yaw_tolerance": 0.2})


def test_the_bend_pose_file_is_the_bend_with_a_pose_goal():
    bend, pose = get_table("sim/tables_json/bend.json"), get_table("sim/tables_json/bend_pose.json")
    assert pose == with_goal_pose(bend, name="bend_pose")


def test_the_problem_reads_the_yaw_for_terminal_reward_and_leaf():
    t = get_table("strip_pose")
    p = PushProblem(t, leaf_value="geodesic", leaf_speed=0.1)
    assert p.symmetry == SQUARE
    at = jnp.array([0.75, 0.0, math.pi / 4], jnp.float32)
    assert bool(p.terminal(at)) and not bool(p.terminal(at.at[2].set(0.0)))
    assert float(p.reward(at)) == pytest.approx(GOAL_REWARD)
    # The same position: the further the yaw from the goal's, the more pushes to the goal, the lower V.
    leaf = [float(p.leaf(jnp.array([0.6, 0.0, y], jnp.float32))) for y in (math.pi / 4, 0.5, 0.2, 0.0)]
    assert leaf[0] > leaf[1] > leaf[2] > leaf[3]
    # Far from the goal the position takes longer than the turn: the yaw only adds its small term.
    far = [float(p.leaf(jnp.array([-0.75, 0.0, y], jnp.float32))) for y in (math.pi / 4, 0.0)]
    assert 0 < far[0] - far[1] < 1.0
    # A position table's leaf is the closed form of issue 17 (no yaw read).
    q = PushProblem(get_table("strip"), leaf_value="euclidean", leaf_speed=0.1)
    g, v, gam = 0.55, 0.1, 0.8
    n = (g - 0.2) / v
    s0 = (1 - gam ** n) / (1 - gam)
    s1 = (1 - (n + 1) * gam ** n + n * gam ** n * gam) / (1 - gam) ** 2
    expected = GOAL_REWARD * gam ** (n - 1) - DISTANCE_WEIGHT * (g * s0 - v * s1)
    assert float(q.leaf(jnp.array([0.2, 0.0, 1.0], jnp.float32))) == pytest.approx(expected, rel=1e-5)


def test_the_pose_preset():
    cfg = preset("pose")
    tables = cfg.tables_by_name
    assert list(tables) == ["open_pose", "strip_pose", "ring_pose", "bend_pose"]
    assert all(t.pose_goal and t.goal_radius == 0.1 for t in tables.values())
    assert cfg.planners == ("oracle", "npt", "pft30", "centred", "greedy") and cfg.budgets == (1000.0,)
    assert cfg.engine == "mujoco" and cfg.trials == 16


def test_the_experiment_fall_penalty_replaces_every_tables_and_is_recorded_only_when_set():
    cfg = preset("lookahead", fall_penalty=3000)
    assert all(t.fall_penalty == 3000.0 for t in cfg.tables_by_name.values())
    assert [t.name for t in cfg.tables_by_name.values()] == ["strip", "ring", "bend"]  # same names: same blocks
    assert cfg.to_dict()["fall_penalty"] == 3000.0
    from npdpw.experiment import ExperimentConfig

    assert ExperimentConfig.from_dict(cfg.to_dict()) == cfg
    assert "fall_penalty" not in preset("lookahead").to_dict()  # config.json as before the field
    with pytest.raises(ValueError, match="fall_penalty"):
        preset("lookahead", fall_penalty=-5)


def test_particle_models_judge_a_simulated_fall_at_the_particles_com():
    """Issue 27, item 3: with ``fall_at_com`` a particle whose centre is
    on the strip but whose COM is over its edge has fallen, as the world's COM test says."""
    from npdpw.pushing import pft_model, search_settings

    strip = get_table("strip")
    s = jnp.array([0.5, 0.13, 0.0, 0.0, 0.04, ], jnp.float32)  # centre 2 cm in, COM 2 cm out (y = 0.17)
    safe = s.at[4].set(-0.04)
    centre, com = (pft_model(PushProblem(strip, fall_at_com=f)) for f in (False, True))
    assert not bool(centre.is_terminal(None, s)) and bool(com.is_terminal(None, s))
    assert not bool(com.is_terminal(None, safe))
    assert float(com.reward(None, safe, None, s)) == pytest.approx(float(strip.reward(np.array([0.5, 0.13]), fallen=True)))
    # Off by default: it did not reduce falls in closed loop (docs/task.md).
    assert search_settings({"preset": "lookahead"})[1]["fall_at_com"] is False
    assert search_settings({"preset": "lookahead", "fall_at_com": True})[1]["fall_at_com"] is True


def test_the_lookahead_pft_dpw_resamples_and_the_paper_preset_does_not():
    """Issue 27, item 3: particle depletion was why PFT-DPW fell more than the oracle on narrow
    tables; the lookahead preset's pft<N> plans with the resampling filter (as pft<N>rs), alg1's
    and the one-particle planners' do not."""
    from npdpw import pushing

    models = pushing.load_models("checkpoints/default")
    strip = get_table("strip")
    assert pushing.make_agent("pft30", strip, models).filter_config == pushing.RESAMPLING_FILTER
    assert pushing.make_agent("pft30", strip, models, search="alg1").filter_config != pushing.RESAMPLING_FILTER
    assert pushing.make_agent("pft30", strip, models, resample_particles=False).filter_config != pushing.RESAMPLING_FILTER
    for one in ("oracle", "centred"):
        assert pushing.make_agent(one, strip, models).filter_config != pushing.RESAMPLING_FILTER
