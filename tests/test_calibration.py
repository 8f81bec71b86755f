"""benchmarks/bench_calibration.py: the share measure and the start-noise widening (issue 18, item 3)."""

import importlib.util
import os

import numpy as np
import pytest

from sim.config import angle_wrap
from sim.push import block_frame_outcome, compose

_PATH = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "bench_calibration.py")
_spec = importlib.util.spec_from_file_location("bench_calibration", _PATH)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def test_shares_of_a_calibrated_gaussian_are_68_and_95_percent():
    rng = np.random.default_rng(0)
    std = rng.uniform(0.5, 3.0, (200_000, 3))
    r = bench.shares(rng.normal(size=std.shape) * std, std)
    assert np.allclose(r["within_1sd"], 0.6827, atol=0.005)
    assert np.allclose(r["within_2sd"], 0.9545, atol=0.003)
    assert np.allclose(r["sd_ratio"], 1.0, atol=0.02)
    overconfident = bench.shares(rng.normal(size=std.shape) * std, std / 1.2)
    assert np.all(np.asarray(overconfident["within_1sd"]) < 0.62)


def _f(r):
    """A block-frame outcome that depends on the relative push angle r [N] -> [N, 3] (no noise)."""
    return np.stack([0.10 * np.cos(r) + 0.02 * np.cos(2 * r), 0.08 * np.sin(r), 0.3 * np.sin(r)], -1)


def _df(r):
    return np.stack([-0.10 * np.sin(r) - 0.04 * np.sin(2 * r), 0.08 * np.cos(r), 0.3 * np.cos(r)], -1)


@pytest.mark.parametrize("yaw, angle", [(0.7, 1.1), (-2.0, 0.3), (3.0, 4.5)])
def test_start_noise_widening_matches_a_monte_carlo_of_the_noisy_start_pose(yaw, angle):
    """Closed loop: start and end observed with noise, the relative angle from the noisy start yaw,
    the model queried there. The residual's variance is the end noise (what training saw) plus
    `start_noise_variance` with the angle term; the rotation alone (no angle term) is wrong."""
    sx, sy, n = 0.001, 0.01, 400_000
    rng = np.random.default_rng(1)
    start = np.array([0.3, -0.2, yaw])
    r = angle_wrap(angle - yaw)
    end = compose(start, _f(np.array([r]))[0])
    std = np.array([sx, sx, sy])
    start_obs = start + rng.normal(size=(n, 3)) * std
    end_obs = end + rng.normal(size=(n, 3)) * std
    rel_obs = angle_wrap(angle - start_obs[:, 2])
    residual = block_frame_outcome(start_obs, end_obs) - _f(rel_obs)
    residual[:, 2] = angle_wrap(residual[:, 2])
    mc = residual.var(0)
    mean, dmean = _f(np.array([r]))[0], _df(np.array([r]))[0]
    full = std ** 2 + bench.start_noise_variance(mean, dmean, sx, sy)
    rotation_only = std ** 2 + bench.start_noise_variance(mean, dmean, sx, sy, angle_term=False)
    assert np.allclose(mc, full, rtol=0.02), (mc, full)
    assert np.max(np.abs(rotation_only / mc - 1)) > 0.1, (mc, rotation_only)
    assert np.all(mc > std ** 2 * 1.5)  # the start noise is not small next to the end noise


def test_pft_dpw_scores_a_real_push_with_the_widened_likelihood():
    """PFT-DPW's filter update on a real push (``observed_start``, the presets' default) uses the
    supervised Gaussian widened by the start's observation noise; its tree keeps the trained one.
    Checked against a finite-difference derivative and the numpy formula of the benchmark."""
    import jax.numpy as jnp

    from npdpw import pushing
    from sim.tables import get_table

    models = pushing.load_models(os.path.join(os.path.dirname(__file__), "..", "checkpoints", "default"))
    table = get_table("ring")
    agent = pushing.make_agent("pft10", table, models, dpw=pushing.DEFAULT_DPW.replace(num_simulations=8))
    assert agent.problem.observed_start and agent.observation_model is not agent.belief_model.model
    legacy = pushing.make_agent("pft10", table, models, dpw=pushing.DEFAULT_DPW.replace(num_simulations=8),
                                observed_start=False)
    assert legacy.observation_model is legacy.belief_model.model

    s = jnp.asarray([0.1, -0.2, 0.7, 0.02, -0.03], jnp.float32)  # pose, COM
    a = jnp.asarray([1.9], jnp.float32)
    rel, h = float(angle_wrap(1.9 - 0.7)), 1e-3
    pred = pushing.sup_predict(models.sup, s[3:], jnp.asarray([rel], jnp.float32))
    mean, std = np.asarray(pred.mean[0], np.float64), np.asarray(pred.std[0], np.float64)
    o = jnp.asarray(compose(np.asarray(s[:3], np.float64), mean + 1.5 * std * np.asarray([1.0, -1.0, 1.0])),
                    jnp.float32)  # an observed end pose 1.5 sd off in each component
    ll = float(agent.observation_model.log_likelihood(models.sup, s, a, s, o))
    ll_trained = float(agent.belief_model.model.log_likelihood(models.sup, s, a, s, o))
    g = lambda r: np.asarray(pushing.sup_predict(models.sup, s[3:], jnp.asarray([r], jnp.float32)).mean[0], np.float64)
    dmean = (g(rel + h) - g(rel - h)) / (2 * h)
    noise = models.sim.noise
    var = std ** 2 + bench.start_noise_variance(mean, dmean, noise.obs_xy_std, noise.obs_yaw_std)
    x = np.asarray(block_frame_outcome(np.asarray(s[:3], np.float64), np.asarray(o, np.float64)))
    want = float(np.sum(-0.5 * (x - mean) ** 2 / var - 0.5 * np.log(2 * np.pi * var)))
    assert ll == pytest.approx(want, abs=1e-3) and ll > ll_trained + 0.05  # wider: a 1.5 sd miss costs less


def _mixture_data(factor, n=20_000, s=8, seed=0):
    """Synthetic predictive: S latent draws per push, each N(mean, std); outcomes drawn from one
    of the S components with sd ``factor`` * std (a decoder overconfident by ``factor``)."""
    rng = np.random.default_rng(seed)
    mean = rng.normal(size=(n, s, 3)) * 0.5
    std = rng.uniform(0.5, 2.0, (n, s, 3))
    pick = rng.integers(0, s, n)
    rows = np.arange(n)
    out = mean[rows, pick] + factor * std[rows, pick] * rng.normal(size=(n, 3))
    return mean, std, out


@pytest.mark.parametrize("factor", [1.0, 1.3])
def test_fit_std_scale_recovers_the_decoders_overconfidence(factor):
    """With Gaussian components both criteria find the factor the outcomes were drawn with: the
    likelihood exactly (a proper scoring rule), the coverage one within its moment matching."""
    from npdpw.models import pnp as pnp_lib

    mean, std, out = _mixture_data(factor)
    ml, _ = pnp_lib.fit_std_scale(mean, std, out, criterion="loglik")
    cov, dev = pnp_lib.fit_std_scale(mean, std, out, criterion="coverage")
    assert np.allclose(ml, factor, atol=0.03), ml
    assert np.allclose(cov, factor, atol=0.1), cov
    assert np.all(dev < 0.03)  # the moment-matched Gaussian of a mixture is not exactly Gaussian
    with pytest.raises(ValueError, match="criterion"):
        pnp_lib.fit_std_scale(mean, std, out, criterion="nll")


def test_the_decoder_calibration_scales_the_sd_the_pnp_planners_sample_from(tmp_path):
    """``decoder_calibration`` (the presets' default) gives NPT-DPW and greedy the checkpoint's sd
    factor, exactly on the decoder's sd and nowhere else; with it false NPT-DPW keeps the decoder
    as trained, and with it true PFT-DPW and the oracle plan with the supervised model as loaded
    (the factor is the PNP's). The calibration file round-trips, refuses to be overwritten, and
    bad values are refused by name."""
    import shutil

    import jax.numpy as jnp

    from npdpw import pushing
    from npdpw.models import checkpoint
    from npdpw.models import pnp as pnp_lib
    from sim.tables import get_table

    run = os.path.join(os.path.dirname(__file__), "..", "checkpoints", "default")
    models = pushing.load_models(run)
    assert models.pnp_std_scale == pnp_lib.load_calibration(run) and len(models.pnp_std_scale) == 3
    table, dpw = get_table("ring"), pushing.DEFAULT_DPW.replace(num_simulations=8)
    assert pushing.make_agent("npt", table, models, dpw=dpw).pnp.std_scale == models.pnp_std_scale
    assert pushing.make_agent("greedy", table, models).pnp.std_scale == models.pnp_std_scale
    assert pushing.make_agent("npt", table, models, dpw=dpw, decoder_calibration=False).pnp.std_scale is None
    assert pushing.make_agent("npt", table, models, dpw=dpw, search="alg1").problem.decoder_calibration
    for name in ("pft10", "oracle"):
        agent = pushing.make_agent(name, table, models, dpw=dpw)
        assert agent.problem.decoder_calibration and agent.sup is models.sup and agent.params is models.sup
        assert not hasattr(agent, "pnp")

    z = jnp.zeros((2, 3, models.pnp.config.latent_dim)).at[1].set(0.7)
    actions = jnp.asarray([[[0.3], [2.0]], [[-1.0], [4.0]]])
    raw = pnp_lib.decode_targets(models.pnp, z, actions)
    cal = pnp_lib.decode_targets(pnp_lib.with_std_scale(models.pnp, (1.5, 2.0, 0.5)), z, actions)
    assert np.array_equal(np.asarray(cal.mean), np.asarray(raw.mean))
    assert np.allclose(np.asarray(cal.std), np.asarray(raw.std) * np.asarray([1.5, 2.0, 0.5]), rtol=1e-6)
    with pytest.raises(ValueError, match="std_scale"):
        pnp_lib.with_std_scale(models.pnp, (1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="decoder_calibration"):
        pushing.PushProblem(table, decoder_calibration="yes")

    copy = tmp_path / "run"
    shutil.copytree(os.path.join(run, "pnp"), copy / "pnp", ignore=shutil.ignore_patterns(pnp_lib.CALIBRATION))
    assert pnp_lib.load_calibration(copy) is None
    pnp_lib.save_calibration(copy, (1.1, 1.2, 1.3), fitted_on=["somewhere"])
    assert pnp_lib.load_calibration(copy) == (1.1, 1.2, 1.3)
    with pytest.raises(FileExistsError, match="calibration.json exists"):
        pnp_lib.save_calibration(copy, (1.0, 1.0, 1.0))
    (copy / "pnp" / pnp_lib.CALIBRATION).write_text('{"std_scale": [1.0, 0.0, 1.0]}')
    with pytest.raises(checkpoint.CheckpointError, match="calibration.json: not a readable PNP calibration"):
        pnp_lib.load_calibration(copy)
