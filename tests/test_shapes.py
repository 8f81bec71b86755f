"""Objects of any flat shape (issue 28): polygon geometry, the shape family, users' object files
and pushes of extruded polygons in MuJoCo C and MJX."""

import json
import math
import pathlib

import numpy as np
import pytest

from sim import model as sim_model
from sim import push as sim_push
from sim import shapes as sh
from sim.config import ConfigError, SimConfig, preset

ROOT = pathlib.Path(__file__).resolve().parents[1]

DEG = math.pi / 180
QUIET = dict(contact_offset_std=0.0, friction_rel_std=0.0, obs_xy_std=0.0, obs_yaw_std=0.0)
SQUARE = [[-0.05, -0.05], [0.05, -0.05], [0.05, 0.05], [-0.05, 0.05]]
L_SHAPE = [[0, 0], [0.12, 0], [0.12, 0.05], [0.05, 0.05], [0.05, 0.1], [0, 0.1]]
T_SHAPE = [[0.04, 0], [0.08, 0], [0.08, 0.07], [0.12, 0.07], [0.12, 0.1], [0, 0.1], [0, 0.07], [0.04, 0.07]]


def hexagon(r=0.05):
    a = np.arange(6) * math.pi / 3
    return np.stack([r * np.cos(a), r * np.sin(a)], 1)


# ---------------------------------------------------------------------------------- geometry


def test_square_area_centroid_and_inertia_match_the_box():
    shape, shift = sh.canonical(np.array(SQUARE) + [0.3, -0.2], 0.05)
    np.testing.assert_allclose(shift, [0.3, -0.2], atol=1e-12)
    assert shape.area == pytest.approx(0.01)
    ixx, iyy, izz, ixy, _, _ = sh.shape_inertia(shape, 0.2)
    np.testing.assert_allclose((ixx, iyy, izz), sim_model.block_inertia(SimConfig()), rtol=1e-12)
    assert abs(ixy) < 1e-15


def test_canonical_centres_and_turns_a_clockwise_outline_counter_clockwise():
    shape, shift = sh.canonical(L_SHAPE[::-1], 0.04)
    v = shape.array
    assert sh.signed_area(v) > 0
    np.testing.assert_allclose(sh.centroid(v), 0, atol=1e-12)
    np.testing.assert_allclose(shift, sh.centroid(np.array(L_SHAPE, float)), atol=1e-12)


@pytest.mark.parametrize("outline,parts", [(SQUARE, [4]), (L_SHAPE, [4, 4]), (T_SHAPE, [4, 4]),
                                           (hexagon(), [6])])
def test_convex_parts_are_few_convex_and_cover_the_area(outline, parts):
    shape, _ = sh.canonical(outline, 0.04)
    got = shape.parts()
    assert [len(p) for p in got] == parts
    assert all(sh.is_convex(p) for p in got)
    assert sum(sh.signed_area(p) for p in got) == pytest.approx(shape.area, rel=1e-12)


def test_points_sampled_in_an_l_are_uniform_over_its_material():
    shape, _ = sh.canonical(L_SHAPE, 0.04)
    pts = sh.sample_in_polygon(shape.array, np.random.default_rng(0), 4000)
    assert sh.contains(shape.array, pts).all()
    np.testing.assert_allclose(pts.mean(0), 0, atol=2e-3)  # the area centroid, the frame's origin


def test_offset_range_of_a_box_is_the_box_offset_bound():
    half = (0.05, 0.03, 0.02)
    v = np.array([[-0.05, -0.03], [0.05, -0.03], [0.05, 0.03], [-0.05, 0.03]])
    rel = np.linspace(0, 2 * math.pi, 13)
    lo, hi = sh.offset_range(v, rel)
    bound = sim_push.offset_bound(np.array(half), rel)
    np.testing.assert_allclose(hi, bound, atol=1e-12)
    np.testing.assert_allclose(lo, -bound, atol=1e-12)


def test_the_push_line_meets_the_first_face_and_a_missing_line_meets_none():
    v = np.array(SQUARE)
    assert sh.push_entry(v, 0.0, 0.01) == pytest.approx(-0.05)
    assert math.isnan(sh.push_entry(v, 0.0, 0.06))
    # the pusher's disk touches the face at s = -(hx + rho), and a corner before a face it misses
    assert sh.disk_contact_s(v, 0.0, 0.0, 0.006) == pytest.approx(-0.056)
    s = sh.disk_contact_s(v, 0.0, 0.053, 0.006)  # 3 mm beyond the corner: touches it
    assert s == pytest.approx(-0.05 - math.sqrt(0.006 ** 2 - 0.003 ** 2))


def test_a_square_pushers_path_is_the_boxs():
    cfg = SimConfig()
    row = sh.canonical(SQUARE, 0.05)[0].row()
    for rel, off in ((0.0, 0.0), (0.4, 0.01), (2.5, -0.02)):
        np.testing.assert_allclose(sim_push.shape_pusher_path(cfg, rel, off, row)[:, :2],
                                   sim_push.pusher_path(cfg, np.zeros(3), rel, off)[:, :2], atol=1e-12)


# ------------------------------------------------------------------------- family and files


def test_the_family_samples_valid_rows_of_each_class_and_sizes_in_range():
    """The default family (issue 36): 8-15 cm across, every COM at least 8 mm inside its outline;
    the held-out objects are T brackets or 15-18 cm, under the same rule."""
    cfg = preset("shape_family")
    assert cfg.shapes.size == (0.08, 0.15) and cfg.shapes.com_margin == 0.008
    rows = sh.sample_shapes(cfg, 60, 0)
    sh.check_shape_rows(rows)
    np.testing.assert_array_equal(rows, sh.sample_shapes(cfg, 60, 0))
    d = [sh.shape_from_row(r).diameter for r in rows]
    assert 0.08 <= min(d) and max(d) <= 0.15 + 1e-12
    n = rows[:, 0]
    assert set(n) >= {3, 4, 5, 6, 7, 8}  # convex 3-8 and the L's 6
    assert any(len(sh.signature(r)) == 2 for r in rows)  # L brackets
    inside = [sh.boundary_distance(sh.row_vertices(r), r[sh.SHAPE_COM]) for r in rows]
    assert min(inside) >= 0.008 and all(sh.contains(sh.row_vertices(r), r[sh.SHAPE_COM]) for r in rows)
    many = sh.sample_shapes(cfg, 40, 1, per_shape=4)  # training data: 4 COMs an outline, each 8 mm in
    assert min(sh.boundary_distance(sh.row_vertices(r), r[sh.SHAPE_COM]) for r in many) >= 0.008
    held = sh.sample_shapes(preset("shape_family_heldout"), 40, 0)
    big = [sh.shape_from_row(r).diameter > 0.15 for r in held]
    t_class = [r[0] == 8 and len(sh.signature(r)) == 2 for r in held]
    assert all(b or t for b, t in zip(big, t_class)), "a held-out object is neither a T nor large"
    assert min(sh.boundary_distance(sh.row_vertices(r), r[sh.SHAPE_COM]) for r in held) >= 0.008
    assert SimConfig.from_dict(cfg.to_dict()) == cfg
    assert "shapes" not in SimConfig().to_dict()  # box configs serialise as before


def test_the_stress_family_is_the_first_family_draw_for_draw():
    """`shape_family_stress` (5-15 cm, a COM anywhere in the material) draws the objects the first
    family drew, so the committed folders of issue 28 replay; a config written before `com_margin`
    reads as that family's 0."""
    stress = preset("shape_family_stress")
    assert stress.shapes.size == (0.05, 0.15) and stress.shapes.com_margin == 0.0
    # the first family's objects, as the trials of docs/shapes_seed0 drew them (its config.json's sim)
    from npdpw import experiment as ex

    folder = ROOT / "docs" / "shapes_seed0"
    recs = [json.loads(line) for line in open(folder / "results.jsonl")]
    old = {r["table"]: r for r in recs if r["planner"] == "oracle" and r["trial"] == 3 and not r.get("failed")}
    cfg_old = SimConfig.from_dict(json.loads((folder / "config.json").read_text())["sim"])
    assert cfg_old.shapes.com_margin == 0.0 and cfg_old.shapes == stress.shapes and len(old) == 4
    for name, r in old.items():
        np.testing.assert_allclose(ex.trial_object(0, name, 3, cfg_old), r["object"], atol=1e-6)
    small = min(sh.boundary_distance(sh.row_vertices(r), r[sh.SHAPE_COM]) for r in sh.sample_shapes(stress, 60, 0))
    assert small < 0.008  # the stress family has rim COMs


def test_sample_com_keeps_its_margin_and_says_when_there_is_no_room():
    rng = np.random.default_rng(0)
    square = np.array([[-0.05, -0.05], [0.05, -0.05], [0.05, 0.05], [-0.05, 0.05]])
    c = sh.sample_com(square, rng, 500, 0.02)
    assert c.shape == (500, 2) and np.abs(c).max() <= 0.03 + 1e-12 and np.abs(c).max() > 0.025
    sliver = np.array([[-0.05, -0.005], [0.05, -0.005], [0.05, 0.005], [-0.05, 0.005]])  # 1 cm thick
    assert sh.sample_com(sliver, rng, 1, 0.008) is None
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    np.testing.assert_array_equal(sh.sample_com(square, a, 5, 0.0), sh.sample_in_polygon(square, b, 5))


def _write(tmp_path, d):
    p = tmp_path / "obj.json"
    p.write_text(json.dumps(d))
    return p


def test_a_users_object_file_loads_centred_with_its_com(tmp_path):
    com = [0.03, 0.02]
    obj = sh.load_shape(_write(tmp_path, {"vertices": L_SHAPE, "height": 0.04, "com": com, "mass": 0.3}))
    shift = sh.centroid(np.array(L_SHAPE, float))
    np.testing.assert_allclose(obj.com, np.array(com) - shift, atol=1e-12)
    row = obj.row()
    assert row[sh.SHAPE_DYNAMICS][1] == 0.3
    sh.check_shape_rows(row[None])


@pytest.mark.parametrize("d,field", [
    ({"vertices": [[0, 0], [1e-2, 0]], "height": 0.04}, "vertices must number 3"),
    ({"vertices": [[0, 0], [0.1, 0.1], [0.1, 0], [0, 0.1]], "height": 0.04}, "self-intersecting"),
    ({"vertices": [[0, 0], [0.1, float("nan")], [0, 0.1]], "height": 0.04}, "finite"),
    ({"vertices": [[0, 0], [0.1, 0], [0, 0.1]], "height": -1}, "height"),
    ({"vertices": [[0, 0], [0.1, 0], [0, 0.1]]}, "missing field 'height'"),
    ({"vertices": [[0, 0], [0.1, 0], [0, 0.1]], "height": 0.04, "com": [0.09, 0.09]}, "field 'com'"),
    ({"vertices": [[0, 0], [0.1, 0], [0, 0.1]], "height": 0.04, "colour": "red"}, "unknown field"),
    ({"vertices": [[0, 0], [2.0, 0], [0, 2.0]], "height": 0.04}, "larger than the table"),
])
def test_a_bad_object_file_is_refused_in_one_line_naming_the_field(tmp_path, d, field):
    from sim.tables import get_table

    p = tmp_path / "obj.json"
    p.write_text(json.dumps(d))  # NaN is written as NaN, which Python's json reads back
    with pytest.raises(ConfigError) as e:
        sh.load_shape(p, max_size=sh.table_size(get_table("strip")))
    msg = str(e.value)
    assert field in msg and "\n" not in msg and str(p) in msg


# ------------------------------------------------------------------------------------ physics


def _c_push(cfg, rows, rel, offsets):
    n = len(rows)
    with sim_push.CEngine(cfg, nthread=1) as eng:
        return eng.push(np.zeros((n, 3)), np.asarray(rel, float), rows, sim_push.zero_noise(n), offsets=offsets)


def test_a_square_shape_pushes_like_the_box_of_its_size():
    """The same block as a convex mesh and as a box geom, in MuJoCo C: the colliders differ (the
    order of their contacts too), so pushes that slide along a face part by a few mm. At these six
    relative angles, against about 120 mm of travel: end positions within 10 mm (median under 3 mm;
    measured 7.6 mm worst, 1.8 mm median) and yaws within 5 degrees (median under 1.5; measured
    3.7 and 1.2)."""
    cfg = SimConfig().replace(noise=QUIET)
    com = np.array([0.02, -0.015])
    row = sh.canonical(SQUARE, 0.05)[0].row(com, cfg.block.friction, cfg.block.mass)
    rel = np.array([0.0, 0.3, 1.2, 2.0, 3.5, 5.0])
    res = _c_push(cfg, np.tile(row, (6, 1)), rel, None)
    with sim_push.CEngine(cfg, nthread=1) as eng:
        box = eng.push(np.zeros((6, 3)), rel, np.tile(com, (6, 1)), sim_push.zero_noise(6))
    assert res.valid.all()
    d = res.pose - box.pose
    xy = np.hypot(d[:, 0], d[:, 1])
    print("\nmesh - box [mm]:", np.round(1e3 * xy, 2), "yaw [deg]:", np.round(d[:, 2] / DEG, 2))
    assert np.median(xy) < 3e-3 and xy.max() < 10e-3  # against ~120 mm of travel
    assert np.median(np.abs(d[:, 2])) < 1.5 * DEG and np.abs(d[:, 2]).max() < 5 * DEG


def _face_on(v, k):
    """Relative angle of a push face-on onto edge k (against its outward normal) and the range of
    offsets whose lines meet that edge."""
    a, b = v[k], v[(k + 1) % len(v)]
    e = b - a
    nrm = np.array([e[1], -e[0]]) / np.hypot(*e)
    rel = math.atan2(-nrm[1], -nrm[0])
    _, n = sh.push_frame(rel)
    lo, hi = sorted((float(a @ n), float(b @ n)))
    return rel, lo, hi


@pytest.mark.parametrize("outline,edge,along,depth", [(L_SHAPE, 0, 0.3, 0.02), (hexagon(), 2, 0.6, 0.02),
                                                     (T_SHAPE, 5, 0.45, 0.01), (T_SHAPE, 0, 0.5, 0.04)])
def test_the_turn_follows_the_side_of_the_com_and_vanishes_through_it(outline, edge, along, depth):
    """As for the box (tests/test_offset_action.py): face-on pushes at offsets across one face in
    MuJoCo C without noise; the turn changes direction once, within 10 mm of the COM's offset
    across the push line (a line through the COM does not turn the object), and it is
    counter-clockwise left of it, clockwise right of it."""
    cfg = preset("shape_family").replace(noise=QUIET)
    shape, _ = sh.canonical(outline, 0.04)
    v = shape.array
    a, b = v[edge], v[(edge + 1) % len(v)]
    inward = np.array([-(b - a)[1], (b - a)[0]]) / np.hypot(*(b - a))
    com = a + along * (b - a) + depth * inward  # `depth` behind the pushed face
    assert sh.contains(v, com)
    row = shape.row(com, 0.5, 0.3)
    rel, lo, hi = _face_on(shape.array, edge)
    _, n = sh.push_frame(rel)
    across = float(com @ n)
    offsets = np.arange(lo + 0.004, hi - 0.004, 0.005)
    res = _c_push(cfg, np.tile(row, (len(offsets), 1)), np.full(len(offsets), rel), offsets)
    assert res.valid.all()
    dyaw = res.pose[:, 2]
    print(f"\nCOM {1e3 * across:.1f} mm across; offset -> dyaw: "
          + ", ".join(f"{1e3 * o:.0f}: {d / DEG:.1f}" for o, d in zip(offsets, dyaw)))
    flips = np.flatnonzero(np.sign(dyaw[:-1]) != np.sign(dyaw[1:]))
    assert len(flips) == 1, dyaw  # one change of direction, where the line crosses the COM
    crossing = 0.5 * (offsets[flips[0]] + offsets[flips[0] + 1])
    assert abs(crossing - across) <= 0.010, (crossing, across)
    left, right = offsets < across - 0.006, offsets > across + 0.006
    assert left.sum() >= 1 and right.sum() >= 1
    assert (dyaw[left] > 0).all() and (dyaw[right] < 0).all(), dyaw


def test_a_push_that_misses_the_object_is_refused():
    cfg = preset("shape_family")
    row = sh.canonical(hexagon(), 0.04)[0].row()
    with pytest.raises(ValueError, match="misses the object"):
        _c_push(cfg, row[None], [0.0], np.array([0.06]))


def test_mjx_and_mujoco_c_agree_on_a_shape():
    """Two pushes of one quadrilateral (one compiled MJX structure): float32 MJX within 3 mm and 2
    degrees of MuJoCo C (benchmarks/bench_shape_agreement.py measures many shapes)."""
    cfg = preset("shape_family").replace(noise=QUIET)
    quad = [[-0.04, -0.03], [0.05, -0.035], [0.045, 0.04], [-0.035, 0.03]]
    row = sh.canonical(quad, 0.04)[0].row((0.01, -0.01), 0.5, 0.3)
    rows = np.tile(row, (2, 1))
    rel = np.array([0.1, 1.8])
    c = _c_push(cfg, rows, rel, None)
    m = sim_push.push_batch(cfg, np.zeros((2, 3)), rel, rows, noise=sim_push.zero_noise(2))
    d = np.asarray(m.pose, np.float64) - c.pose
    assert np.asarray(m.valid).all() and c.valid.all()
    assert np.hypot(d[:, 0], d[:, 1]).max() < 3e-3 and np.abs(d[:, 2]).max() < 2 * DEG
    assert np.hypot(c.pose[:, 0], c.pose[:, 1]).min() > 0.05  # they moved


def quad_push_case(rel: float = 0.4):
    """(shape row [22], offsets [3]) of the pushes-of-chosen-length tests (here and
    tests/test_paddle.py): a skewed quad 4 cm high, COM (10, -10) mm, pushed at relative angle
    ``rel`` at the middle of its extent across the push and 0.6 of the half extent to each side."""
    quad = [[-0.04, -0.03], [0.05, -0.035], [0.045, 0.04], [-0.035, 0.03]]
    row = sh.canonical(quad, 0.04)[0].row((0.01, -0.01), 0.5, 0.3)
    lo, hi = sh.offset_range(sh.row_vertices(row), rel)
    return row, [0.5 * (lo + hi) + f * 0.5 * (hi - lo) for f in (-0.6, 0.0, 0.6)]


def test_mjx_and_mujoco_c_agree_on_pushes_of_chosen_length():
    """Issue 45's push (angle, offset, length): at three lengths (2, 10 and 25 cm) and three offsets each, float32
    MJX within 3 mm and 2 degrees of MuJoCo C (batches of 2, the compile of the test above), a
    longer push moves the object further, and a push of the default length is the push without one."""
    cfg = preset("shape_family").replace(noise=QUIET)
    rel = 0.4
    row, offsets = quad_push_case(rel)
    cases = [(L, o) for L in (0.02, 0.10, 0.25) for o in offsets]  # 25 cm: checkpoints/shapes_precise25
    cases.append(cases[-1])  # an even count: batches of 2
    rows = np.tile(row, (2, 1))
    moved = {}
    for i in range(0, len(cases), 2):
        lengths = np.array([c[0] for c in cases[i:i + 2]])
        offs = np.array([c[1] for c in cases[i:i + 2]])
        with sim_push.CEngine(cfg, nthread=1) as eng:
            c = eng.push(np.zeros((2, 3)), np.full(2, rel), rows, sim_push.zero_noise(2), offsets=offs, lengths=lengths)
        m = sim_push.push_batch(cfg, np.zeros((2, 3)), np.full(2, rel), rows, noise=sim_push.zero_noise(2),
                                offsets=offs, lengths=lengths)
        d = np.asarray(m.pose, np.float64) - c.pose
        assert np.asarray(m.valid).all() and c.valid.all()
        assert np.hypot(d[:, 0], d[:, 1]).max() < 3e-3 and np.abs(d[:, 2]).max() < 2 * DEG, (lengths, offs, d)
        for j in range(2):
            moved[cases[i + j]] = float(np.hypot(*c.pose[j, :2]))
    for o in offsets:  # the pusher's travel less the gap it closes; off the centre a long push turns the
        assert 0.0 < moved[(0.02, o)] < 0.02 and moved[(0.02, o)] < moved[(0.10, o)]  # object and slides off it
    centre = offsets[1]
    assert moved[(0.10, centre)] < moved[(0.25, centre)]
    plain = _c_push(cfg, rows[:1], [rel], np.array([offsets[0]]))
    with sim_push.CEngine(cfg, nthread=1) as eng:
        full = eng.push(np.zeros((1, 3)), np.array([rel]), rows[:1], sim_push.zero_noise(1), offsets=np.array([offsets[0]]),
                        lengths=np.array([sim_push.default_length(cfg)]))
    np.testing.assert_allclose(full.pose, plain.pose, atol=1e-9)


@pytest.mark.parametrize("lengths, message", [([0.0], r"length 0 m must be finite and in \(0, 0.3\]"),
                                              ([0.31], "length 0.31 m"), ([float("nan")], "length nan"),
                                              ([0.05, 0.05], r"lengths must be \[B\] = \[1\]")])
def test_bad_push_lengths_are_refused_in_one_line(lengths, message):
    cfg = preset("shape_family")
    row = sh.canonical(hexagon(), 0.04)[0].row()
    with sim_push.CEngine(cfg, nthread=1) as eng, pytest.raises(ValueError, match=message):
        eng.push(np.zeros((1, 3)), np.zeros(1), row[None], sim_push.zero_noise(1), lengths=np.asarray(lengths))
    with pytest.raises(ValueError, match="for shape rows"):
        sim_push.push_batch(preset("default"), np.zeros((1, 3)), np.zeros(1), np.zeros((1, 2)), lengths=[0.05])


def test_a_turned_object_frame_is_the_same_push_turned():
    """What `npdpw.models.training.rotate_frames` assumes (friction is isotropic): the outline and COM
    turned by theta in the object frame, pushed at the relative angle + theta, give the outcome's
    (dx, dy) turned by theta and the same dyaw (MuJoCo C, no noise)."""
    cfg = preset("shape_family").replace(noise=QUIET)
    shape, _ = sh.canonical(L_SHAPE, 0.04)
    com = np.array([0.012, -0.008])
    rows, rel, turns = [], [], [0.0, 0.7, 2.4]
    for th in turns:
        c, s = math.cos(th), math.sin(th)
        rot = np.array([[c, -s], [s, c]])
        turned = sh.Shape(tuple(map(tuple, (shape.array @ rot.T).tolist())), shape.height)
        rows.append(turned.row(rot @ com, 0.5, 0.3))
        rel.append(0.4 + th)
    res = _c_push(cfg, np.stack(rows), rel, None)
    out = sim_push.block_frame_outcome(np.zeros((3, 3)), res.pose)
    for k, th in enumerate(turns):
        c, s = math.cos(th), math.sin(th)
        np.testing.assert_allclose(out[k, :2], np.array([[c, -s], [s, c]]) @ out[0, :2], atol=2e-3)
        assert abs(out[k, 2] - out[0, 2]) < 1.5 * DEG


def test_rotate_frames_turns_outline_com_angles_and_outcomes_together():
    import jax
    import jax.numpy as jnp

    from npdpw.models import pnp, training

    shape, _ = sh.canonical(L_SHAPE, 0.04)
    row = shape.row((0.01, -0.005), 0.5, 0.3)
    batch = pnp.PushBatch(angles=jnp.array([[0.3, 1.0]]), outcomes=jnp.array([[[0.05, 0.02, 0.3], [0.0, -0.04, -0.1]]]),
                          valid=jnp.ones((1, 2), bool), coms=jnp.asarray(row[sh.SHAPE_HIDDEN][None], jnp.float32),
                          properties=jnp.asarray(row[sh.SHAPE_PROPERTIES][None], jnp.float32))
    out = training.rotate_frames(batch, jax.random.key(3))
    th = float(out.angles[0, 0] - batch.angles[0, 0])
    assert 0.05 < th < 2 * math.pi - 0.05  # the key's turn, drawn in [0, 2 pi): a real one, not none
    np.testing.assert_allclose(out.angles - batch.angles, th, atol=1e-6)
    c, s = math.cos(th), math.sin(th)
    # the outcomes' (dx, dy) turned counter-clockwise by th: (0.05, 0.02) -> (0.05 c - 0.02 s,
    # 0.05 s + 0.02 c) and (0, -0.04) -> (0.04 s, -0.04 c); dyaw kept
    np.testing.assert_allclose(out.outcomes[0, :, :2], [[0.05 * c - 0.02 * s, 0.05 * s + 0.02 * c],
                                                        [0.04 * s, -0.04 * c]], atol=1e-7)
    np.testing.assert_allclose(out.outcomes[..., 2], batch.outcomes[..., 2])
    v = np.asarray(out.properties[0, 1:17]).reshape(8, 2)[:6]
    np.testing.assert_allclose(v, shape.array @ np.array([[c, -s], [s, c]]).T, atol=1e-6)
    np.testing.assert_allclose(out.coms[0, :2], np.array([[c, -s], [s, c]]) @ np.array([0.01, -0.005]), atol=1e-6)
    np.testing.assert_allclose(out.coms[0, 2:], batch.coms[0, 2:])
    assert out.properties[0, 0] == 6 and out.properties[0, -1] == batch.properties[0, -1]
