"""Open-loop CEM over push sequences (`npdpw.pushing.cem`) on the shipped checkpoints and a scripted model."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npdpw.models import pnp as pnp_lib
from npdpw import pushing
from npdpw.pushing import cem
from sim.tables import get_table

RUN = "checkpoints/default"
STRIP = get_table("strip")  # start (-0.75, 0), goal (0.75, 0); a 0.3 m strip for x in [-0.5, 1]


def _forward(hidden, pose, angle):
    """Scripted: a push moves the block 0.1 m along the world angle, whatever the block."""
    mean = jnp.stack([0.1 * jnp.cos(angle - pose[2]), 0.1 * jnp.sin(angle - pose[2]), 0.0 * angle])
    return pnp_lib.Gaussian(mean, jnp.zeros_like(mean))


def test_returns_are_the_discounted_eq1_return_plus_the_leaf_value():
    problem = pushing.PushProblem(STRIP, discount=0.8, leaf_value="geodesic")
    pose = jnp.array([-0.75, 0.0, 0.0], jnp.float32)
    angles = jnp.array([[0.0, 0.0, 0.0], [math.pi / 2] * 3], jnp.float32)  # along the strip; off the pad's side
    ret = jax.jit(lambda a: cem._returns(problem, _forward, jax.random.key(0), pose, jnp.zeros((2, 1)), a))(angles)
    r = [float(problem.reward(jnp.array([x, 0.0]))) for x in (-0.65, -0.55, -0.45)]
    leaf = float(problem.leaf(jnp.array([-0.45, 0.0, 0.0])))
    assert float(ret[0]) == pytest.approx(r[0] + 0.8 * r[1] + 0.64 * r[2] + 0.512 * leaf, rel=1e-4)
    # Sideways from y = 0 on the 0.6 m pad: y = 0.1, 0.2 on it, 0.3 is its edge (the table ends past it).
    side = [float(problem.reward(jnp.array([-0.75, y]))) for y in (0.1, 0.2, 0.3)]
    assert float(ret[1]) < float(ret[0]) and float(ret[1]) <= side[0] + 0.8 * side[1] + 0.64 * side[2] + 0.512 * float(
        problem.leaf(jnp.array([-0.75, 0.3, 0.0]))) + 1e-3


def test_refit_is_circular():
    """Elites around 0 / 2 pi average to 0, not pi; the spread is that of the elites, floored."""
    angles = jnp.array([[0.1], [2 * math.pi - 0.1], [math.pi], [math.pi + 0.1]], jnp.float32)
    mean, std = cem._refit(angles, jnp.array([3.0, 2.0, 0.0, -1.0]), 2, 0.05)
    assert min(float(mean[0]), 2 * math.pi - float(mean[0])) < 1e-5 and 0.05 < float(std[0]) < 0.2
    mean, std = cem._refit(angles, jnp.array([3.0, 0.0, 0.0, 0.0]), 1, 0.05)
    assert float(mean[0]) == pytest.approx(0.1, abs=1e-5) and float(std[0]) == pytest.approx(0.05)


@pytest.mark.parametrize("field,value", [("horizon", 0), ("population", 1), ("elites", 0), ("elites", 500),
                                         ("min_std", 0.0)])
def test_bad_cem_settings_are_refused_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"CEMConfig.{field}"):
        cem.CEMConfig(**{field: value})


def test_cem_agents_plan_towards_the_goal_within_their_budget():
    """nptcem and oraclecem keep their tree planner's belief (and compile none of its search); a
    plan runs the simulation budget in whole iterations, and from the open table's start (goal
    straight ahead, nothing to fall off nearby) the first push goes towards the goal."""
    models = pushing.load_models(RUN)
    table = get_table("open")
    dpw = pushing.DEFAULT_DPW.replace(num_simulations=512, time_budget=None)
    assert pushing.is_planner("nptcem") and pushing.is_planner("pft30cem") and not pushing.is_planner("greedycem")
    for name, base in (("nptcem", pushing.NPTAgent), ("oraclecem", pushing.PFTAgent)):
        agent = pushing.make_agent(name, table, models, dpw=dpw)
        assert agent.name == name and isinstance(agent.base, base)

        def unused(*args, **kwargs):
            raise AssertionError(f"{name} compiled its base's tree search, which CEM never runs")

        agent.base.planner.compile = unused
        belief = agent.reset(None, np.array(table.start, np.float32), np.zeros(2))
        d = agent.act(jax.random.key(0), belief)
        assert d.num_simulations == 512 and d.plan is None
        assert abs(math.remainder(d.action, 2 * math.pi)) < 0.6, (name, d.action)
        new = agent.observe(jax.random.key(1), belief, d.action, np.array([-0.65, 0.0, 0.0], np.float32))
        assert type(new) is type(belief)
