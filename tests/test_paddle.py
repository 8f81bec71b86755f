"""The flat paddle pusher (issue 45, `PusherConfig.width`, the shape_family_paddle preset): MJX
against MuJoCo C, how far it carries a shape, its first touch by hand, and its config rules. Its
own file, so that xdist (``--dist loadfile``) schedules its one MJX compile beside the others."""

import dataclasses
import math

import numpy as np
import pytest

from sim import model as sim_model
from sim import push as sim_push
from sim import shapes as sh
from sim.config import ConfigError, SimConfig, preset
from test_shapes import DEG, QUIET, quad_push_case


def test_mjx_and_mujoco_c_agree_on_paddle_pushes():
    """Issue 45's paddle (`PusherConfig.width`, the shape_family_paddle preset): at three lengths
    and three offsets, float32 MJX within 8 mm and 7 degrees of MuJoCo C in one batch (measured
    worst: 6.2 mm and 6.0 degrees, at 25 cm off the centre; the capsule's agree to 3 mm and 2).
    The paddle squares the object's face to itself, so a 25 cm push carries it about 22 cm,
    whatever the offset, where the capsule's point contact lets it turn off and slide past."""
    cfg = preset("shape_family_paddle").replace(noise=QUIET)
    rel = 0.4
    row, offsets = quad_push_case(rel)
    lengths = np.repeat([0.02, 0.10, 0.25], 3)
    offs = np.tile(offsets, 3)
    rows = np.tile(row, (9, 1))
    with sim_push.CEngine(cfg, nthread=1) as eng:
        c = eng.push(np.zeros((9, 3)), np.full(9, rel), rows, sim_push.zero_noise(9), offsets=offs, lengths=lengths)
    m = sim_push.push_batch(cfg, np.zeros((9, 3)), np.full(9, rel), rows, noise=sim_push.zero_noise(9),
                            offsets=offs, lengths=lengths)
    d = np.asarray(m.pose, np.float64) - c.pose
    assert np.asarray(m.valid).all() and c.valid.all()
    assert np.hypot(d[:, 0], d[:, 1]).max() < 8e-3 and np.abs(d[:, 2]).max() < 7 * DEG, d
    moved = np.hypot(c.pose[:, 0], c.pose[:, 1]).reshape(3, 3)  # [length, offset]
    assert (moved[0] < 0.02).all() and (moved[1] < 0.10).all() and (moved[2] > 0.20).all(), moved


def test_the_paddle_starts_at_its_first_touch_and_is_for_shapes_only():
    """`sim.shapes.paddle_contact_s` by hand: a 10 cm square pushed along +x. A paddle 2 cm
    across centred on the axis first meets the back face at x = -0.05; one off the square
    (offset 0.07, half width 0.01) misses it; across the corner (a diamond) the rearmost point in
    the strip |y - 0.01| <= 0.01 is on the edge x + |y| = -0.05 at y = 0.02 (x = -0.03) or on the
    axis vertex x = -0.05."""
    sq = np.array([[-0.05, -0.05], [0.05, -0.05], [0.05, 0.05], [-0.05, 0.05]])
    assert sh.paddle_contact_s(sq, 0.0, 0.0, 0.01, 0.006) == pytest.approx(-0.056)
    assert math.isnan(sh.paddle_contact_s(sq, 0.0, 0.07, 0.01, 0.006))
    diamond = np.array([[0.0, -0.05], [0.05, 0.0], [0.0, 0.05], [-0.05, 0.0]])
    assert sh.paddle_contact_s(diamond, 0.0, 0.01, 0.01, 0.0) == pytest.approx(-0.05)
    assert sh.paddle_contact_s(diamond, 0.0, 0.03, 0.01, 0.0) == pytest.approx(-0.03)
    # a paddle is for the shape family only; a capsule's config serialises as before the paddle
    with pytest.raises(ConfigError, match="pusher.width 0.08 .* shape family only"):
        preset("default").replace(pusher=dataclasses.replace(preset("default").pusher, width=0.08))
    with pytest.raises(ConfigError, match="pusher.width must be >= 0"):
        preset("shape_family").replace(pusher=dataclasses.replace(preset("shape_family").pusher, width=-0.01))
    assert "width" not in preset("shape_family").to_dict()["pusher"]
    paddle = preset("shape_family_paddle")
    assert paddle.to_dict()["pusher"]["width"] == 0.08 and SimConfig.from_dict(paddle.to_dict()) == paddle
    assert 'type="box"' in sim_model.shape_mjcf(paddle, sh.canonical(sq, 0.04)[0].row())
