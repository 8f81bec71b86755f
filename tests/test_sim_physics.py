"""Physics sanity of the MJX push against quasi-static pushing theory, and MJX against MuJoCo C.

All MJX cases run as one batch of 16 pushes (one compile, one run), each test reading its rows.
Theory (Mason 1986, voting theorem; limit surface): a push whose line passes through the COM
translates the block without turning it; a COM to the left of the push line turns the block
towards the left (counter-clockwise); mirroring the COM mirrors the outcome; outcomes in the block
frame do not depend on where the block is or how it is turned.
"""

import os

import numpy as np
import pytest

from sim import push as sim_push

DEG = np.pi / 180

# (pose x, y, yaw), world push angle, COM (block frame)
CASES = {
    "face_0": ((0.0, 0.0, 0.0), 0.0, (0.0, 0.0)),
    "face_15": ((0.0, 0.0, 15 * DEG), 15 * DEG, (0.0, 0.0)),
    "face_30": ((0.0, 0.0, 30 * DEG), 30 * DEG, (0.0, 0.0)),
    "face_45": ((0.0, 0.0, 45 * DEG), 45 * DEG, (0.0, 0.0)),
    "com_left": ((0.0, 0.0, 0.0), 0.0, (0.0, 0.015)),
    "com_right": ((0.0, 0.0, 0.0), 0.0, (0.0, -0.015)),
    "com_left_moved": ((0.4, -0.3, 1.0), 1.0, (0.0, 0.015)),
}
NAMES = list(CASES)
N_AGREE = 8


def _inputs(cases, names):
    poses = np.array([cases[n][0] for n in names], np.float32)
    angles = np.array([cases[n][1] for n in names], np.float32)
    coms = np.array([cases[n][2] for n in names], np.float32)
    return poses, angles, coms


def well_conditioned_pushes(cfg, n, with_offsets=False):
    """`n` seeded random pushes whose outcome is stable: a 1 um / 1 urad nudge of the COM and angle
    (and the commanded offset) moves it by under 0.02 mm and 0.02 degrees in float64 MuJoCo C.

    Single-point pushing is unstable near the knife edge where the push line passes the COM: there
    a 1 um nudge changes the outcome by millimetres in either engine (docs/simulator.md, "Conditioning"), and
    float32 MJX cannot agree with float64 C to better than that. The engine test uses pushes away
    from that edge; which ones is decided by this criterion, not by hand. `with_offsets`: other
    seeded pushes, each with a commanded offset uniform in 0.8 of its `offset_bound`, as a 4th value.
    """
    rng = np.random.default_rng(4321 if with_offsets else 1234)
    m = 64
    yaw = rng.uniform(-np.pi, np.pi, m)
    poses = np.stack([rng.uniform(-0.5, 0.5, m), rng.uniform(-0.5, 0.5, m), yaw], axis=1)
    angles = yaw + rng.uniform(0, 2 * np.pi, m)
    coms = rng.uniform(-0.04, 0.04, (m, 2))
    if with_offsets:
        bound = sim_push.offset_bound(cfg.block.half, angles.astype(np.float32) - poses[:, 2].astype(np.float32))
        offsets = rng.uniform(-0.8, 0.8, m) * bound
        kw, nudged = {"offsets": offsets}, {"offsets": offsets + 1e-6}
    else:
        kw = nudged = {}
    with sim_push.CEngine(cfg, nthread=2) as eng:
        a = eng.push(poses, angles, coms, sim_push.zero_noise(m), **kw)
        b = eng.push(poses, angles + 1e-6, coms + 1e-6, sim_push.zero_noise(m), **nudged)
    stable = (np.linalg.norm(a.pose[:, :2] - b.pose[:, :2], axis=1) < 2e-5) & (
        np.abs(a.pose[:, 2] - b.pose[:, 2]) < 0.02 * DEG
    ) & a.valid
    idx = np.flatnonzero(stable)
    assert len(idx) >= n, f"only {len(idx)} of {m} candidate pushes are well-conditioned"
    if with_offsets:
        return {f"offset_{k}": (tuple(poses[i]), float(angles[i]), tuple(coms[i]), float(offsets[i]))
                for k, i in enumerate(idx[:n])}
    return {f"agree_{k}": (tuple(poses[i]), float(angles[i]), tuple(coms[i])) for k, i in enumerate(idx[:n])}


@pytest.fixture(scope="module")
def cfg():
    """The shipped models' simulator (`SimConfig()`). Every push here is given its noise (none:
    `zero_noise`), so it is noise-free whatever the config says; and the batch-1 MJX push compiled
    here is the MJX world's own (`test_a_trial_runs_in_the_mjx_world`), not another compile."""
    from sim.config import SimConfig

    return SimConfig()


@pytest.fixture(scope="module")
def cases(cfg):
    return {**CASES, **well_conditioned_pushes(cfg, N_AGREE)}


@pytest.fixture(scope="module")
def mjx_results(cfg, cases):
    names = list(cases)
    poses, angles, coms = _inputs(cases, names)
    res = sim_push.push_batch(cfg, poses, angles, coms)
    out = sim_push.block_frame_outcome(poses.astype(np.float64), np.asarray(res.pose, np.float64))
    return {n: (out[i], bool(res.valid[i]), np.asarray(res.pose[i])) for i, n in enumerate(names)}


def test_all_pushes_valid(mjx_results):
    assert all(v for _, v, _ in mjx_results.values())


def test_face_on_push_through_the_com_is_the_same_at_every_world_angle(mjx_results):
    """Friction is isotropic: a face-on push through a centred COM at world angles 0, 15, 30 and 45
    degrees translates the block along the push without turning it, the same distance at each."""
    outs = np.array([mjx_results[n][0] for n in ["face_0", "face_15", "face_30", "face_45"]])
    assert np.all(outs[:, 0] > 0.12)  # moved along the push (0.15 m of pusher travel)
    assert np.all(np.abs(outs[:, 1]) < 1e-3)  # no sideways drift (the pyramidal cone drifts 27-50 mm here)
    assert np.all(np.abs(outs[:, 2]) < 1 * DEG)
    assert np.ptp(outs[:, 0]) < 2e-3  # within 2 mm of 147 mm


def test_com_left_of_push_line_turns_block_left(mjx_results):
    left = mjx_results["com_left"][0]
    assert left[2] > 10 * DEG  # counter-clockwise, towards the COM's side


# Float32 MJX outcomes of the same push differ by up to ~0.5 mm / 0.3 degrees with the order of
# floating-point operations (batch slot, world pose); the tests allow 1 mm and 0.5 degrees,
# against displacements of ~130 mm and turns of ~36 degrees.
XY_TOL, YAW_TOL = 1e-3, 0.5 * DEG


def assert_outcome_close(a, b):
    np.testing.assert_allclose(a[:2], b[:2], atol=XY_TOL)
    np.testing.assert_allclose(a[2], b[2], atol=YAW_TOL)


def test_mirrored_com_mirrors_outcome(mjx_results):
    left, right = mjx_results["com_left"][0], mjx_results["com_right"][0]
    assert_outcome_close(right, left * np.array([1, -1, -1]))


def test_block_frame_outcome_independent_of_world_pose(mjx_results):
    assert_outcome_close(mjx_results["com_left_moved"][0], mjx_results["com_left"][0])


# A push alone and the same push in a batch slot round differently in float32; on the AMD EPYC
# machine of 2026-12-25 the turning push "com_left_moved" (36 degrees, 130 mm) came out 1.5 mm and
# 0.8 degrees apart (before issue 45's change too: at 8a649de, the same figures). A batching bug
# (another slot's COM or pose) moves a push by centimetres.
BATCH_XY_TOL, BATCH_YAW_TOL = 3e-3, 1.5 * DEG


def test_vmapped_equals_looped(cfg, cases, mjx_results):
    """The batched push equals pushes simulated one at a time, to float32's rounding."""
    for name in ["agree_0", "com_left_moved"]:
        poses, angles, coms = _inputs(cases, [name])
        res = sim_push.push_batch(cfg, poses, angles, coms)
        a, b = np.asarray(res.pose[0]), mjx_results[name][2]
        np.testing.assert_allclose(a[:2], b[:2], atol=BATCH_XY_TOL)
        np.testing.assert_allclose(a[2], b[2], atol=BATCH_YAW_TOL)


def test_a_trial_runs_in_the_mjx_world():
    """The MJX world (`npdpw.experiment.World`, the default on an accelerator) pushes one block at a
    time with the trial's own noise (`sample_noise` of the trial's world key): a closed-loop trial's
    record is what MJX gives for those pushes, with ``engine`` "mjx"."""
    import jax

    from npdpw import experiment as ex

    ckpt = os.path.join(os.path.dirname(__file__), "..", "checkpoints", "default")
    config = ex.ExperimentConfig(tables=("ring",), planners=("random",), budgets=(8,), budget_unit="simulations",
                                 trials=1, max_steps=2, engine="mjx", checkpoint=ckpt)
    ctx = ex.TrialContext(config)
    calls, inner = [], ctx.world._push

    def spy(*args, offsets=None):
        calls.append(args)
        return inner(*args, offsets=offsets)

    ctx.world._push = spy
    try:
        rec = ctx.run(ex.TrialSpec("ring", "random", 8.0, 0))
    finally:
        ctx.close()
    assert rec["engine"] == "mjx" and not rec["failed"] and rec["steps"] == len(calls) == 2 and not rec["tipped"]
    k_world = jax.random.fold_in(ex.trial_key(0, "ring", 0), 1)
    for step, (poses, angles, coms, noise) in enumerate(calls):
        mine = sim_push.sample_noise(ctx.models.sim, jax.random.fold_in(k_world, step), 1)
        jax.tree.map(np.testing.assert_array_equal, noise, mine)
        assert [round(float(v), 6) for v in poses[0]] == rec["poses"][step]
        res = sim_push.push_batch(ctx.models.sim, poses, angles, coms, noise=noise)
        assert [round(float(v), 6) for v in res.pose[0]] == rec["poses"][step + 1]
        assert [round(float(v), 6) for v in res.observed[0]] == rec["observed"][step]


def test_mjx_and_mujoco_c_agree(cfg, cases, mjx_results):
    """MuJoCo C (mujoco.rollout) on the same MJCF: outcomes within 1.5 mm mean (of about 110 mm).

    float32 MJX's rounding depends on the CPU XLA compiles for: these 8 well-conditioned pushes
    agreed to 0.2 mm mean on the machines of earlier sessions and to 1.03 mm (at most 2.1 mm) on
    an AMD EPYC (2026-12-17, the same on the commit before that session's changes). 1.5 mm keeps
    the test about agreement (1.4% of the displacement), not about one CPU's last bits."""
    AGREE = [n for n in cases if n.startswith("agree_")]
    poses, angles, coms = _inputs(cases, AGREE)
    with sim_push.CEngine(cfg, nthread=2) as eng:
        res = eng.push(poses, angles, coms, sim_push.zero_noise(len(AGREE)))
    assert res.valid.all()
    mjx_pose = np.array([mjx_results[n][2] for n in AGREE])
    err = np.linalg.norm(mjx_pose[:, :2] - res.pose[:, :2], axis=1)
    assert err.mean() < 1.5e-3, err
    assert np.abs(mjx_pose[:, 2] - res.pose[:, 2]).mean() < 1 * DEG


@pytest.fixture(scope="module")
def mjx_offset_results(cfg, cases):
    """One MJX batch with commanded offsets, of `mjx_results`' size (one more compile, one run):
    the first rows are `CASES` in their slots with offset 0, the rest `N_AGREE` well-conditioned
    pushes with offsets (up to 0.8 of `offset_bound`) in place of the `agree_` pushes."""
    offset_cases = well_conditioned_pushes(cfg, N_AGREE, with_offsets=True)
    names = list(CASES) + list(offset_cases)
    assert len(names) == len(cases) and list(cases)[: len(CASES)] == list(CASES)
    all_cases = {**CASES, **offset_cases}
    poses, angles, coms = _inputs(all_cases, names)
    offsets = np.array([0.0] * len(CASES) + [c[3] for c in offset_cases.values()], np.float32)
    res = sim_push.push_batch(cfg, poses, angles, coms, offsets=offsets)
    return {"names": names, "poses": poses, "angles": angles, "coms": coms, "offsets": offsets,
            "pose": np.asarray(res.pose), "valid": np.asarray(res.valid)}


def test_mjx_zero_offsets_are_the_angle_only_push_bit_for_bit(mjx_results, mjx_offset_results):
    """Offsets of 0 take the other compiled path (line = offsets + noise) and give the same bits as
    angle-only pushes in the same batch slots."""
    r, k = mjx_offset_results, len(CASES)
    np.testing.assert_array_equal(r["pose"][:k], np.array([mjx_results[n][2] for n in CASES]))
    np.testing.assert_array_equal(r["valid"][:k], [mjx_results[n][1] for n in CASES])


def test_mjx_and_mujoco_c_agree_on_offset_pushes(cfg, mjx_offset_results):
    """As `test_mjx_and_mujoco_c_agree`, for well-conditioned pushes with commanded offsets: 1.5 mm
    mean, 1 degree mean."""
    r, k = mjx_offset_results, len(CASES)
    poses, angles, coms, offsets = r["poses"][k:], r["angles"][k:], r["coms"][k:], r["offsets"][k:]
    with sim_push.CEngine(cfg, nthread=2) as eng:
        ref = eng.push(poses, angles, coms, sim_push.zero_noise(len(offsets)), offsets=offsets)
    assert ref.valid.all() and r["valid"][k:].all()
    mjx_pose = r["pose"][k:].astype(np.float64)
    err = np.linalg.norm(mjx_pose[:, :2] - ref.pose[:, :2], axis=1)
    yaw_err = np.abs(mjx_pose[:, 2] - ref.pose[:, 2])
    bound = sim_push.offset_bound(cfg.block.half, angles - poses[:, 2])
    print(f"\noffset pushes, MJX vs C: xy {1e3 * err.mean():.2f} mm mean ({1e3 * err.max():.2f} max), "
          f"yaw {yaw_err.mean() / DEG:.2f} deg mean; offset / bound {np.round(offsets / bound, 2)}")
    assert err.mean() < 1.5e-3, err
    assert yaw_err.mean() < 1 * DEG


def test_c_engine_matches_python_step_loop(quiet_cfg):
    """`mujoco.rollout` with the mocap path as control equals a plain mj_step loop."""
    import mujoco

    from sim import model as sim_model

    pose, angle, com = np.array([0.1, -0.1, 0.5]), 0.9, np.array([0.02, 0.01])
    with sim_push.CEngine(quiet_cfg, nthread=1) as eng:
        res = eng.push(pose[None], np.array([angle]), com[None], sim_push.zero_noise(1))
    m = sim_model.model_for(quiet_cfg, com)
    d = mujoco.MjData(m)
    d.qpos[:3] = (pose[0], pose[1], quiet_cfg.block.half[2])
    d.qpos[3:7] = (np.cos(pose[2] / 2), 0, 0, np.sin(pose[2] / 2))
    for p in sim_push.pusher_path(quiet_cfg, pose, angle, 0.0):
        d.mocap_pos[0] = p
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(res.pose[0, :2], d.qpos[:2], atol=1e-6)


def test_tipped_block_is_invalid(quiet_cfg):
    """A tall block pushed near its top on a grippy table tips (friction * push height > half width):
    valid is False and the pose stays the start pose. Pushed low, the same block slides."""
    tall = dict(size=(0.05, 0.05, 0.15), friction=1.0)
    results = []
    for height in (0.9, 0.1):
        cfg = quiet_cfg.replace(pusher=dict(height=height), block=tall)
        with sim_push.CEngine(cfg, nthread=1) as eng:
            results.append(eng.push(np.zeros((1, 3)), np.zeros(1), np.zeros((1, 2)), sim_push.zero_noise(1)))
    high, low = results
    assert not high.valid[0]
    np.testing.assert_array_equal(high.pose[0], np.zeros(3))
    assert low.valid[0] and low.pose[0, 0] > 0.1


def test_finish_flags_nan_and_launch(quiet_cfg):
    start = np.zeros((3, 3))
    hz = quiet_cfg.block.half[2]
    qpos = np.array([[0.1, 0, hz, 1, 0, 0, 0], [np.nan, 0, hz, 1, 0, 0, 0], [0.1, 0, 3 * hz, 1, 0, 0, 0]])
    res = sim_push._finish(quiet_cfg, start, qpos, np.zeros((3, 3)))
    np.testing.assert_array_equal(res.valid, [True, False, False])
    assert np.isfinite(res.pose).all()


def test_noise_is_seeded_and_zero_when_off(quiet_cfg):
    import jax

    from sim.config import SimConfig

    cfg = SimConfig()
    a = sim_push.sample_noise(cfg, jax.random.PRNGKey(3), 5)
    b = sim_push.sample_noise(cfg, jax.random.PRNGKey(3), 5)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert float(np.std(np.asarray(a.contact_offset))) > 0
    z = sim_push.sample_noise(quiet_cfg, jax.random.PRNGKey(3), 5)
    np.testing.assert_array_equal(np.asarray(z.contact_offset), 0)
    np.testing.assert_array_equal(np.asarray(z.friction_scale), 1)
    np.testing.assert_array_equal(np.asarray(z.obs), 0)


def test_bad_shapes_are_refused(quiet_cfg):
    with pytest.raises(ValueError, match="angles"):
        sim_push.push_batch(quiet_cfg, np.zeros((2, 3)), np.zeros(3), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="poses"):
        sim_push.push_batch(quiet_cfg, np.zeros((2, 2)), np.zeros(2), np.zeros((2, 2)))


def test_compose_inverts_block_frame_outcome():
    rng = np.random.default_rng(0)
    start = rng.normal(size=(10, 3))
    end = rng.normal(size=(10, 3))
    end[:, 2] = start[:, 2] + rng.uniform(-3, 3, 10)
    out = sim_push.block_frame_outcome(start, end)
    np.testing.assert_allclose(sim_push.compose(start, out), end, atol=1e-12)
