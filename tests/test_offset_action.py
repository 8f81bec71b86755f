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


@pytest.mark.parametrize("kwargs", [{}], ids=["angle_only"])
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
