"""The push action (angle, offset): a commanded offset of the push line across itself (issue 20).

Angle-only pushes must stay what they were bit for bit: the MuJoCo C poses below were recorded
with the code before offsets existed (commit fca2169) and are compared exactly. (MJX's float32
rounding depends on the CPU XLA compiles for, so its bit-for-bit checks compare the offset path
with the angle-only path in the same process instead: tests/test_sim_physics.py.)
"""

import jax
import numpy as np
import pytest

from sim import push as sim_push
from sim.config import SimConfig, box_family

DEG = np.pi / 180
QUIET = dict(contact_offset_std=0.0, friction_rel_std=0.0, obs_xy_std=0.0, obs_yaw_std=0.0)

# Four pushes of the default block, from four poses, and two of box-family objects.
POSES = np.array([[0.0, 0.0, 0.0], [0.1, -0.2, 0.7], [-0.3, 0.05, -2.0], [0.0, 0.0, 1.2]])
ANGLES = np.array([0.3, 1.9, 4.0, 1.2])
COMS = np.array([[0.01, -0.02], [0.03, 0.0], [-0.015, 0.025], [0.0, 0.02]])
ROWS = np.array([[0.04, 0.06, 0.02, 0.01, -0.02, 0.4, 0.3], [0.06, 0.035, 0.025, -0.03, 0.01, 0.6, 0.2]])

# Recorded at fca2169 (before offsets): CEngine(nthread=1).push of the inputs above.
QUIET_POSE = [  # noise off
    [0.11863212553626612, -0.024440220786925905, -0.5462117686227153],
    [0.08318660324496435, -0.0631761015801949, -0.2015333268340982],
    [-0.291610445130374, -0.051433181118644734, -1.2222053619429762],
    [-0.0017255207377344442, 0.1317480619907046, 1.899216676707858],
]
NOISY_POSE = [  # SimConfig() with sample_noise(SimConfig(), PRNGKey(3), 4)
    [0.12524117989412356, -0.02158438390351619, -0.46636626044641316],
    [0.07871637640211755, -0.059714382727913295, -0.13635654797151298],
    [-0.2916651777339223, -0.0501588606777862, -1.2212064183865339],
    [-0.0076224469605844156, 0.12681082880443284, 1.9587605489331634],
]
NOISY_OBSERVED = [
    [0.12465339846855808, -0.024039529955459493, -0.45242291981707394],
    [0.07924664574831748, -0.058475730455763375, -0.14766249948486299],
    [-0.29176663423986726, -0.050604439623586864, -1.2234939366195947],
    [-0.007578635796806697, 0.12793323711810956, 1.964657432949856],
]
FAMILY_POSE = [  # box_family() with noise off, the first two poses and angles, ROWS
    [0.10281040377301749, -0.030617212995983092, -0.7082282795044632],
    [0.024792195009137902, -0.15059057368674567, 1.5391766539334644],
]


def _numpy_noise(cfg, key, n):
    return sim_push.PushNoise(*(np.asarray(x) for x in sim_push.sample_noise(cfg, key, n)))


@pytest.mark.parametrize("kwargs", [{}, {"offsets": np.zeros(4)}], ids=["offsets_none", "offsets_zero"])
def test_angle_only_c_pushes_are_bit_for_bit_as_recorded(kwargs):
    quiet = SimConfig().replace(noise=QUIET)
    with sim_push.CEngine(quiet, nthread=1) as eng:
        res = eng.push(POSES, ANGLES, COMS, sim_push.zero_noise(4), **kwargs)
    np.testing.assert_array_equal(res.pose, QUIET_POSE)
    assert res.valid.all()
    noisy = SimConfig()
    with sim_push.CEngine(noisy, nthread=1) as eng:
        res = eng.push(POSES, ANGLES, COMS, _numpy_noise(noisy, jax.random.PRNGKey(3), 4), **kwargs)
    np.testing.assert_array_equal(res.pose, NOISY_POSE)
    np.testing.assert_array_equal(res.observed, NOISY_OBSERVED)
    fam = box_family().replace(noise=QUIET)
    with sim_push.CEngine(fam, nthread=1) as eng:
        res = eng.push(POSES[:2], ANGLES[:2], ROWS, sim_push.zero_noise(2),
                       **{k: v[:2] for k, v in kwargs.items()})
    np.testing.assert_array_equal(res.pose, FAMILY_POSE)


def test_offset_bound_is_the_footprint_seen_along_the_push():
    half = (0.05, 0.03, 0.02)
    np.testing.assert_allclose(sim_push.offset_bound(half, 0.0), 0.03)  # face-on to the x face: +-hy
    np.testing.assert_allclose(sim_push.offset_bound(half, np.pi / 2), 0.05)
    np.testing.assert_allclose(sim_push.offset_bound(half, np.array([np.pi, -np.pi / 2])), [0.03, 0.05])
    np.testing.assert_allclose(sim_push.offset_bound(half, np.pi / 4), 0.08 / np.sqrt(2))  # through a corner
    rows = np.array([[0.05, 0.03, 0.02], [0.02, 0.06, 0.02]])  # per-object extents
    np.testing.assert_allclose(sim_push.offset_bound(rows, np.array([0.0, np.pi / 2])), [0.03, 0.02])
    import jax.numpy as jnp

    b = sim_push.offset_bound(jnp.asarray(rows, jnp.float32), jnp.array([0.0, np.pi / 2], jnp.float32))
    assert isinstance(b, jax.Array)
    np.testing.assert_allclose(np.asarray(b), [0.03, 0.02], rtol=1e-6)


@pytest.mark.parametrize("offset, message", [(0.0501, "push 1: offset 0.0501 m at relative angle 0 rad"),
                                             (np.nan, "push 1: offset nan m"), (-np.inf, "push 1: offset -inf m")])
def test_out_of_reach_or_non_finite_offsets_are_refused(offset, message):
    """Both engines refuse before simulating; MJX's check runs before anything is compiled."""
    quiet = SimConfig().replace(noise=QUIET)
    offsets = np.array([0.05, offset])  # the first exactly at the bound (default block, face-on): allowed
    with sim_push.CEngine(quiet, nthread=1) as eng, pytest.raises(ValueError, match=message) as e:
        eng.push(np.zeros((2, 3)), np.zeros(2), np.zeros((2, 2)), sim_push.zero_noise(2), offsets=offsets)
    assert "+-0.05 m" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ValueError, match=message):
        sim_push.push_batch(quiet, np.zeros((2, 3)), np.zeros(2), np.zeros((2, 2)), offsets=offsets)
    rows = np.array([ROWS[0], ROWS[0]])  # an object's own extents: hy 0.06 m face-on
    with sim_push.CEngine(box_family().replace(noise=QUIET), nthread=1) as eng:
        with pytest.raises(ValueError, match="push 1: offset 0.07 m .* reach \\+-0.06 m"):
            eng.push(np.zeros((2, 3)), np.zeros(2), rows, sim_push.zero_noise(2), offsets=np.array([0.0, 0.07]))
    with pytest.raises(ValueError, match="offsets must be"):
        sim_push.push_batch(quiet, np.zeros((2, 3)), np.zeros(2), np.zeros((2, 2)), offsets=np.zeros(3))


def test_commanded_offset_and_contact_noise_add_up():
    """The pusher's line lies at offsets + noise.contact_offset: a commanded offset with no noise is
    the same push as that offset drawn as noise."""
    quiet = SimConfig().replace(noise=QUIET)
    offsets = np.array([0.012, -0.03])
    noise = sim_push.zero_noise(2)
    as_noise = sim_push.PushNoise(offsets, np.asarray(noise.friction_scale), np.asarray(noise.obs))
    half = np.array([0.006, -0.004])
    half_noise = sim_push.PushNoise(offsets - half, np.asarray(noise.friction_scale), np.asarray(noise.obs))
    with sim_push.CEngine(quiet, nthread=1) as eng:
        a = eng.push(POSES[:2], ANGLES[:2], COMS[:2], noise, offsets=offsets)
        b = eng.push(POSES[:2], ANGLES[:2], COMS[:2], as_noise)
        c = eng.push(POSES[:2], ANGLES[:2], COMS[:2], half_noise, offsets=half)
    np.testing.assert_array_equal(a.pose, b.pose)
    np.testing.assert_allclose(c.pose, a.pose, atol=1e-9)  # (o - h) + h rounds to o within an ulp


def _main_face_range(half, rel):
    """(lo, hi) offsets [m] whose push line meets the face most squarely facing the push (the x face
    where |cos rel| >= |sin rel|, else the y face); the rest of `offset_bound`'s range meets the
    neighbouring face, at more than 45 degrees from its normal, where the pusher slides along it."""
    hx, hy = half[0], half[1]
    c, s = np.cos(rel), np.sin(rel)
    centre, reach = (np.sign(c) * hx * s, hy * abs(c)) if abs(c) >= abs(s) else (-np.sign(s) * hy * c, hx * abs(s))
    return centre - reach, centre + reach


# COM (block frame), pose yaw, push angle relative to the block
SWEEPS = {
    "com_left_face_on": ((0.0, 0.02), 0.0, 0.0),
    "com_right_face_on_turned_block": ((0.0, -0.015), 0.7, 0.0),
    "com_off_axis_30deg": ((0.01, 0.02), -0.4, 30 * DEG),
}


@pytest.mark.parametrize("name", list(SWEEPS))
def test_push_through_the_com_turns_the_block_least(name):
    """Quasi-static pushing (Mason 1986): a push line through the COM translates the block, one to the
    right of the COM turns it counter-clockwise, one to its left clockwise. Commanded offsets from
    -40 to 40 mm (where they meet the face that faces the push) in MuJoCo C without noise: |dyaw| is
    least within 10 mm of the COM's own offset across the push line, and dyaw changes sign there."""
    com, yaw, rel = SWEEPS[name]
    quiet = SimConfig().replace(noise=QUIET)
    half = quiet.block.half
    com_across = -np.sin(rel) * com[0] + np.cos(rel) * com[1]  # the COM's offset along n
    lo, hi = _main_face_range(half, rel)
    offsets = np.arange(-8, 9) * 0.005
    offsets = offsets[(offsets >= lo) & (offsets <= hi)]
    n = len(offsets)
    poses = np.tile([0.2, -0.1, yaw], (n, 1))
    with sim_push.CEngine(quiet, nthread=1) as eng:
        res = eng.push(poses, np.full(n, yaw + rel), np.tile(com, (n, 1)), sim_push.zero_noise(n), offsets=offsets)
    assert res.valid.all()
    dyaw = sim_push.block_frame_outcome(poses, res.pose)[:, 2]
    print(f"\n{name}: COM {1e3 * com_across:.1f} mm across the push line; offset [mm] -> dyaw [deg]: "
          + ", ".join(f"{1e3 * o:.0f}: {d / DEG:.1f}" for o, d in zip(offsets, dyaw)))
    least = offsets[np.argmin(np.abs(dyaw))]
    assert abs(least - com_across) <= 0.010, (least, com_across)
    left, right = offsets < com_across - 0.005, offsets > com_across + 0.005
    assert (dyaw[left] > 0).all() and (dyaw[right] < 0).all(), dyaw
    assert dyaw[left].max() > 10 * DEG and dyaw[right].min() < -10 * DEG  # a real turn either side
