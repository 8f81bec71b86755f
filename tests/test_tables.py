"""Tables: on_table geometry, the paper's reward (Eq. 1), table JSON files, and the map picture."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sim import maps
from sim.tables import TABLES, TableError, get_table, load_table, open_table, ring_table, strip_table


@pytest.mark.parametrize("name", list(TABLES))
def test_start_and_goal_on_table_and_reachable_in_about_15_pushes(name):
    t = get_table(name)
    assert t.on_table(np.asarray(t.start[:2])) and t.on_table(np.asarray(t.goal))
    d = np.hypot(t.start[0] - t.goal[0], t.start[1] - t.goal[1])
    assert 1.0 < d < 1.7  # ~0.11 m per push: 10-15 pushes


def test_on_table_open():
    t = open_table()
    pts = np.array([[0, 0], [0.99, 0.59], [1.01, 0], [0, -0.61]])
    np.testing.assert_array_equal(t.on_table(pts), [True, True, False, False])


def test_on_table_strip_is_narrow():
    t = strip_table()
    pts = np.array([[0.3, 0.0], [0.3, 0.14], [0.3, 0.16], [-0.75, 0.28], [-0.75, 0.31]])
    np.testing.assert_array_equal(t.on_table(pts), [True, True, False, True, False])


def test_on_table_ring_has_a_hole():
    t = ring_table()
    pts = np.array([[0, 0], [0, 0.7], [0.7, 0], [0, 0.9], [-0.9, 0.0]])
    np.testing.assert_array_equal(t.on_table(pts), [False, True, True, False, True])


def test_on_table_vectorised_and_jittable():
    t = ring_table()
    pts = np.random.default_rng(0).uniform(-1.2, 1.2, (5, 7, 2))
    ref = np.array([[t.on_table(p) for p in row] for row in pts])
    np.testing.assert_array_equal(t.on_table(pts), ref)
    jitted = jax.jit(t.on_table)(jnp.asarray(pts, jnp.float32))
    np.testing.assert_array_equal(np.asarray(jitted), ref)


def test_reward_is_paper_eq_1():
    t = open_table()
    g = np.array(t.goal)
    pts = np.array([g + [0.1, 0.0], g - [0.3, 0.0], [0.0, 5.0]])
    d = np.linalg.norm(pts - g, axis=1)
    expected = -10 * d - 100 * np.array([0, 0, 1]) + 10000 * np.array([1, 0, 0])
    np.testing.assert_allclose(t.reward(pts), expected)
    np.testing.assert_allclose(np.asarray(jax.jit(t.reward)(jnp.asarray(pts))), expected, rtol=1e-6)


def test_progress():
    """1 - d(goal) / d(start, goal): open's start (-0.75, 0) and goal (0.75, 0) are 1.5 m apart. At
    (0, 0.4) the goal is sqrt(0.75^2 + 0.4^2) = 0.85 m away: 1 - 0.85 / 1.5 = 0.4333; behind the
    start at (-1, 0), 1.75 m away: 1 - 1.75 / 1.5 = -1/6."""
    t = open_table()
    assert t.progress(np.asarray(t.start[:2])) == pytest.approx(0.0)
    assert t.progress(np.asarray(t.goal)) == pytest.approx(1.0)
    assert t.progress(np.array([0.0, 0.4])) == pytest.approx(0.65 / 1.5, abs=1e-12)
    assert t.progress(np.array([-1.0, 0.0])) == pytest.approx(-1 / 6, abs=1e-12)
    np.testing.assert_allclose(t.progress(np.array([[0.0, 0.4], [-1.0, 0.0], [0.75, 0.0]])),
                               [0.65 / 1.5, -1 / 6, 1.0], atol=1e-12)  # per row of [N, 2]


def _write(tmp_path, d):
    p = tmp_path / "t.json"
    p.write_text(json.dumps(d))
    return str(p)


def test_table_json_roundtrip(tmp_path):
    t = ring_table()
    loaded = load_table(_write(tmp_path, t.to_dict()))
    pts = np.random.default_rng(1).uniform(-1, 1, (100, 2))
    np.testing.assert_array_equal(loaded.on_table(pts), t.on_table(pts))
    assert loaded.goal == t.goal and loaded.goal_radius == t.goal_radius
    assert get_table(_write(tmp_path, t.to_dict())).name == "ring"


GOOD = {"name": "x", "polygons": [[[0, 0], [1, 0], [1, 1], [0, 1]]], "start": [0.2, 0.2, 0], "goal": [0.8, 0.8]}


@pytest.mark.parametrize(
    "change, field",
    [
        ({"polygons": None}, "polygons"),
        ({"polygons": [[[0, 0], [1, 0]]]}, "polygons[0]"),
        ({"start": [0.2, 0.2]}, "start"),
        ({"start": [5, 5, 0]}, "start"),
        ({"goal": "here"}, "goal"),
        ({"goal_radius": -1}, "goal_radius"),
        ({"colour": "red"}, "colour"),
        ({"holes": [[[0, 0], [1, 0], ["a", 1]]]}, "holes[0][2]"),
    ],
)
def test_bad_table_file_names_the_field(tmp_path, change, field):
    d = {**GOOD, **change}
    d = {k: v for k, v in d.items() if v is not None}
    with pytest.raises(TableError, match=field.replace("[", r"\[").replace("]", r"\]")):
        load_table(_write(tmp_path, d))


def test_unreadable_table_file(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(TableError, match="not valid JSON"):
        load_table(str(p))
    with pytest.raises(TableError, match="unknown table"):
        get_table("nope")


def test_maps_cli_draws_pngs_and_refuses_overwrite(tmp_path, capsys):
    out = tmp_path / "maps"
    assert maps.main(["--out", str(out)]) == 0
    for name in TABLES:
        png = out / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert maps.main(["--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert maps.main(["--out", str(out), "--table", "nope"]) == 2


def test_geodesic_distance_goes_round_bends_and_holes():
    """Within 3% of the true shortest path on the table (16-connected 1 cm grid), equal to the
    straight line where it is clear, and longer than it where a hole or a bend is in the way."""
    import jax
    import jax.numpy as jnp

    open_t, ring, bend = get_table("open"), get_table("ring"), get_table("sim/tables_json/bend.json")
    pts = np.array([[-0.75, 0.0], [0.0, 0.3], [0.6, -0.5], [0.75, 0.0]])
    assert np.allclose(open_t.geodesic_distance(pts), open_t.goal_distance(pts), rtol=0.03, atol=0.01)
    # The bend: from the start the way runs past the inner corner (0.15, 0.15) to the goal.
    start, corner, goal = np.array([-0.75, 0.0]), np.array([0.15, 0.15]), np.array(bend.goal)
    true = np.linalg.norm(corner - start) + np.linalg.norm(goal - corner)
    geo = float(bend.geodesic_distance(start))
    assert true <= geo <= 1.03 * true and geo > 1.15 * float(bend.goal_distance(start))
    # The ring: opposite the goal, round the hole (an arc of at least the inner radius), not across it.
    across = np.array([-0.7 * np.cos(np.radians(60)), -0.7 * np.sin(np.radians(60))])
    arc = 0.55 * np.pi  # half way round at the inner radius: a lower bound of the way round
    assert float(ring.geodesic_distance(across)) >= arc > 1.2 * float(ring.goal_distance(across))
    # Jittable, float32, and equal to numpy.
    got = jax.jit(ring.geodesic_distance)(jnp.asarray(pts, jnp.float32))
    assert got.dtype == jnp.float32 and np.allclose(got, ring.geodesic_distance(pts), atol=1e-5)
