"""sim/inertia.py (issue 18, item 4): the inertia bound, the physically possible inertias it builds,
and the push study's engines (the uniform inertia reproduces the project's engine)."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from sim import inertia
from sim import model as sim_model
from sim.config import SimConfig

CFG = SimConfig()
HALF = np.asarray(CFG.block.half)


def test_uniform_inertia_is_possible_up_to_h_sqrt_two_thirds_on_each_axis():
    assert inertia.exact_bound(0.05) == pytest.approx(0.05 * math.sqrt(2 / 3))
    var = inertia.uniform_variances(HALF)
    # the covariance the uniform box's inertia implies is the uniform box's, whatever the COM
    np.testing.assert_allclose(np.diag(inertia.variances_from_inertia(sim_model.block_inertia(CFG), CFG.block.mass)),
                               var)
    for c, ok in ((0.040, True), (0.042, False)):
        for com in ((c, 0.0, 0.0), (c, c, 0.0)):
            assert inertia.lp_feasible(HALF, com, var, n=11) is ok
            assert bool(np.all(inertia.bd_margin(sim_model.block_inertia(CFG), CFG.block.mass, HALF, com) >= 0)) is ok
    # the "about 45 mm" is the bound of I_yy alone (the z variance "compensating")
    assert inertia.relaxed_bounds(HALF)["axis"] == pytest.approx(math.sqrt(2 * (0.05 ** 2 + 0.025 ** 2) / 3))
    assert inertia.com_violates([[0.041, 0.0], [0.0, -0.041], [0.04, 0.04]], HALF[:2]).tolist() == [True, True, False]


@pytest.mark.parametrize("com", [(0.045, 0.0), (0.048, 0.0), (0.045, 0.045), (0.03, -0.01)])
def test_the_built_inertias_are_possible_and_compile_as_given(com):
    c3 = (com[0], com[1], sim_model.COM_Z)
    for i in (inertia.inertia_nearest(CFG, com), inertia.inertia_cube(CFG, com, 0.003)):
        assert np.all(inertia.bd_margin(i, CFG.block.mass, HALF, c3) >= -1e-12)
        m = mujoco.MjModel.from_xml_string(inertia.mjcf_with_inertia(CFG, com, i))
        b = sim_model.block_body_id(m)
        np.testing.assert_allclose(m.body_ipos[b], c3, atol=1e-12)
        np.testing.assert_allclose(np.sort(m.body_inertia[b]), np.sort(np.linalg.eigvalsh(i)), rtol=1e-6)
    w, p = inertia.cube_weight(CFG, com, 0.003)
    np.testing.assert_allclose(w * p[:2], com)
    assert np.all(np.abs(p[:2]) <= HALF[:2] - 0.0015 + 1e-12)
    if max(abs(v) for v in com) < inertia.exact_bound(HALF[0]):
        np.testing.assert_allclose(inertia.inertia_nearest(CFG, com), np.diag(sim_model.block_inertia(CFG)))


def test_no_cube_puts_the_com_beyond_its_reach():
    with pytest.raises(ValueError, match="no cube"):
        inertia.cube_weight(CFG, (0.0495, 0.0), 0.003)


def test_the_bound_study_finds_the_exact_bound_by_the_linear_program():
    a = inertia.bound_study(HALF, lp_grid=11, samples=10_000)
    assert a["exact_axis_mm"] == pytest.approx(1000 * 0.05 * math.sqrt(2 / 3))
    assert a["exact_corner_mm"] == a["exact_axis_mm"]
    # an 11^3 grid (5 mm spacing) reaches the bound within a grid step
    assert abs(a["lp_axis_mm"] - a["exact_axis_mm"]) < 5 and abs(a["lp_corner_mm"] - a["exact_corner_mm"]) < 5
    assert a["share_mc"] == pytest.approx(1 / 3, abs=0.02) and a["share_analytic"] == pytest.approx(1 / 3)


def test_the_push_study_uniform_engine_is_the_project_engine():
    """Two angles, two noise draws, a COM inside the bound (30 mm) and one beyond (45 mm), along x
    and at a corner: the uniform inertia's engine pushes exactly as `sim.push.CEngine`, and the
    nearest feasible inertia is the uniform one inside the bound (so pushes the same)."""

    def model(com, angles):
        return np.zeros((len(angles), 3)), np.full((len(angles), 3), 0.01)

    b = inertia.push_study(CFG, model, [45.0], 30.0, n_angles=2, repeats=2, cube_mm=3.0, seed=0)
    rows = {(r["com"], r["variant"]): r for r in b["rows"]}
    assert sorted(rows) == sorted((c, v) for c in ("axis 30", "axis 45", "corner 30", "corner 45")
                                  for v in ("nearest", "cube"))
    assert len(b["pushes"]) == len(rows) and b["angles"] == 2 and b["repeats"] == 2
    for (com, variant), r in rows.items():
        assert r["uniform_vs_project_engine"] == 0.0
        assert r["beyond_bound"] is com.endswith("45") and r["uniform_feasible"] is not r["beyond_bound"]
        assert r["variant_feasible"] and r["pushes"] == 2
        assert math.isfinite(r["nll_uniform"]) and math.isfinite(r["nll_variant"])
    for com in ("axis 30", "corner 30"):
        assert rows[(com, "nearest")]["dxy_mm_max"] == 0.0 and rows[(com, "nearest")]["shift_xy_mm"] == 0.0
        assert rows[(com, "cube")]["cube_fraction"] is not None
