"""The distilled rollout decoder (issue 37): its decoder path, checkpoint, training and planning."""

import dataclasses
import json
import math
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npdpw import pushing
from npdpw.models import checkpoint
from npdpw.models import distilled
from npdpw.models import pnp as pnp_lib
from npdpw.models import value as value_lib
from sim.tables import strip_table

RUN = "checkpoints/default"
TINY = distilled.DistillTrainConfig(hidden=(8,), steps=20, batch_size=64, pool=200, heldout=500)


@pytest.fixture(scope="module")
def models():
    return pushing.load_models(RUN)


def _teacher_as_student(pnp) -> distilled.RolloutDecoderNet:
    """The PNP's own decoder MLP as a `RolloutDecoderNet`: the same function, so the student's
    path must give the PNP's decode."""
    kernels, biases = value_lib.weight_lists(pnp.params["decoder"])
    cfg = distilled.DistilledConfig(hidden=tuple(k.shape[1] for k in kernels[:-1]), input_dim=kernels[0].shape[0],
                                    min_outcome_std=pnp.config.min_outcome_std)
    return distilled.RolloutDecoderNet(cfg, kernels, biases, value_lib.weights_fingerprint(kernels, biases))


def test_the_student_path_is_the_pnp_decode_when_the_student_is_the_pnp_decoder(models):
    """Inputs, output scaling and the closed-loop sd factor are the PNP's: with the PNP's own
    decoder weights in the student's place, `distilled.decode_targets` is `pnp.decode_targets`."""
    pnp = pnp_lib.with_std_scale(models.pnp, (1.1, 1.2, 1.3))
    net = _teacher_as_student(pnp)
    key = jax.random.key(3)
    z = jax.random.normal(key, (4, 2, pnp.config.latent_dim))
    actions = jax.random.uniform(jax.random.fold_in(key, 1), (4, 8, 1), minval=-math.pi, maxval=math.pi)
    a, b = distilled.decode_targets(net, pnp, z, actions), pnp_lib.decode_targets(pnp, z, actions)
    assert a.mean.shape == (4, 2, 8, 3)
    np.testing.assert_allclose(a.mean, b.mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.std, b.std, rtol=1e-5, atol=1e-6)


def test_the_shipped_decoder_is_within_the_pnps_own_spread(models):
    """checkpoints/default/rollout_decoder (train.py --preset rollout_decoder): on held-out inputs
    its mean is off the PNP's by well under the PNP's own predicted sd, its sd within 25% of the
    PNP's for the middle 90%, at a quarter of the multiply-adds or fewer."""
    with open(os.path.join(RUN, distilled.KIND, "metrics.json")) as f:
        m = json.load(f)
    assert models.rollout_pnp is not None and models.rollout_pnp.fingerprint == m["fingerprint"]
    for comp in ("dx", "dy", "dyaw"):
        h = m["heldout"][comp]
        assert h["mean_rmse"] < 0.6 * h["teacher_std"], comp
        lo, hi = h["std_ratio_p5_p95"]
        assert 0.75 < lo and hi < 1.3, comp
    assert 4 * m["multiply_adds"]["student"] <= m["multiply_adds"]["teacher"] * 1.05


def test_checkpoint_round_trip_and_refusals(tmp_path, models):
    net = _teacher_as_student(models.pnp)
    path = tmp_path / "d.npz"
    distilled.save_distilled(path, net)
    back = distilled.load_distilled(path)
    assert back == net and back.config == net.config
    value_file = value_lib.value_path(RUN, "pnp")
    with pytest.raises(checkpoint.CheckpointError, match="expected 'rollout_decoder'"):
        distilled.load_distilled(value_file)


def test_train_writes_refuses_and_plans(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    for name in ("data_config.json", "pnp", "supervised", "pushes.npz"):
        src = os.path.join(RUN, name)
        (shutil.copytree if os.path.isdir(src) else shutil.copy)(src, run / name)
    models = pushing.load_models(str(run))
    dpw = pushing.LOOKAHEAD_DPW.replace(num_simulations=16, time_budget=None, batch_size=8)
    with pytest.raises(ValueError, match="train.py --preset rollout_decoder"):
        pushing.make_agent("npt", strip_table(), models, dpw=dpw, rollout_model="distilled")
    res = distilled.train_distilled(str(run), TINY, progress=False, log=lambda s: None)
    assert os.path.isfile(res["out"]) and os.path.isfile(run / distilled.KIND / "metrics.json")
    before = (run / distilled.KIND / "pnp.npz").read_bytes()
    with pytest.raises(ValueError, match="--overwrite"):
        distilled.train_distilled(str(run), TINY, progress=False, log=lambda s: None)
    assert (run / distilled.KIND / "pnp.npz").read_bytes() == before  # nothing lost
    models = pushing.load_models(str(run))
    assert models.rollout_pnp.fingerprint == res["fingerprint"]

    key = jax.random.key(0)
    agent = pushing.make_agent("npt", strip_table(), models, dpw=dpw, rollout_model="distilled")
    assert agent.problem.rollout_net == models.rollout_pnp
    state = agent.reset(key, np.array([-0.75, 0.0, 0.0], np.float32))
    decision = agent.act(key, state)
    assert 0.0 <= float(decision.action) < 2 * math.pi and decision.num_simulations == 16
    # The particle planners have no PNP rollout: the setting leaves them as they are.
    pft = pushing.make_agent("pft10", strip_table(), models, dpw=dpw, rollout_model="distilled")
    assert pft.problem.rollout_model == "model" and pft.problem.rollout_net is None


def test_distilling_refuses_a_run_it_does_not_apply_to(tmp_path):
    with pytest.raises(ValueError, match="single box"):
        distilled.train_distilled("checkpoints/shapes4k", TINY, progress=False, log=lambda s: None)
    assert not os.path.exists(distilled.distilled_path("checkpoints/shapes4k"))
    with pytest.raises(ValueError, match="rollout_model must be one of"):
        pushing.search_settings({"rollout_model": "tiny"})


def test_a_folder_records_the_decoder_and_resumes_only_with_it(tmp_path, models):
    from npdpw import experiment as ex
    from npdpw.experiment.folder import FolderError, ResultsFolder, config_document

    cfg = ex.preset("lookahead", planners=("npt",), trials=1, search={"rollout_model": "distilled"})
    doc = config_document(cfg, models)
    assert doc["rollout_decoder_fingerprint"] == models.rollout_pnp.fingerprint
    folder = ResultsFolder(str(tmp_path / "f"))
    folder.create(doc)
    assert folder.check(doc) == []
    other = dict(doc, rollout_decoder_fingerprint="0" * 16)
    with pytest.raises(FolderError, match="rollout_decoder_fingerprint"):
        folder.check(other)


def test_the_fast_preset_is_the_lookahead_with_three_levers():
    """`--search preset=lookahead_fast` (issue 37) is the lookahead preset with prepare_at 2, the
    distilled rollout decoder and batched rollout draws, and nothing else changed."""
    dpw, rollout = pushing.search_settings({"preset": "lookahead_fast"})
    base_dpw, base_rollout = pushing.search_settings({"preset": "lookahead"})
    assert dpw == base_dpw.replace(prepare_at=2)
    assert rollout == {**base_rollout, "rollout_model": "distilled", "rollout_draws": "batched"}
    assert base_dpw.prepare_at == 1 and base_rollout["rollout_model"] == "model"
    assert base_rollout["rollout_draws"] == "per_push"


def test_the_fast2_preset_is_the_fast_one_with_three_more_levers():
    """`--search preset=lookahead_fast2` (issue 37) is lookahead_fast with prepare_at 3, 4 rollout
    candidates and the tree's history cut to 8 slots, and nothing else changed."""
    dpw, rollout = pushing.search_settings({"preset": "lookahead_fast2"})
    fast_dpw, fast_rollout = pushing.search_settings({"preset": "lookahead_fast"})
    assert dpw == fast_dpw.replace(prepare_at=3)
    assert rollout == {**fast_rollout, "rollout_candidates": 4, "npt_history": 8}
    assert fast_rollout["rollout_candidates"] == 8 and fast_rollout["npt_history"] == 0


def test_a_decoder_distilled_from_another_pnp_is_not_taken(tmp_path, models):
    """A PNP retrained after its rollout decoder was distilled: load_models does not pair them,
    and asking for the decoder says why in one line."""
    run = tmp_path / "run"
    run.mkdir()
    for name in ("data_config.json", "pnp", "supervised"):
        src = os.path.join(RUN, name)
        (shutil.copytree if os.path.isdir(src) else shutil.copy)(src, run / name)
    stale = dataclasses.replace(models.rollout_pnp, info={"training": {"pnp_fingerprint": "0" * 16}})
    (run / distilled.KIND).mkdir()
    distilled.save_distilled(distilled.distilled_path(run), stale)
    loaded = pushing.load_models(str(run))
    assert loaded.rollout_pnp is None and "another PNP" in loaded.rollout_pnp_note
    assert distilled.mismatch(models.rollout_pnp, models.pnp, RUN) is None
    dpw = pushing.LOOKAHEAD_DPW.replace(num_simulations=16, time_budget=None, batch_size=8)
    with pytest.raises(ValueError, match="distilled from another PNP") as e:
        pushing.make_agent("npt", strip_table(), loaded, dpw=dpw, rollout_model="distilled")
    assert "\n" not in str(e.value)


def test_the_lookahead_presets_old_folders_resume_one_setting_away(tmp_path, models):
    """The lookahead experiment plans with lookahead_fast2 (issue 37): a folder of it from before
    issue 37 is refused naming the first setting that differs (prepare_at with NPT-DPW; the
    particle planners' rollout_candidates, the one lever that reaches them) and resumes with
    preset=lookahead; one of lookahead_fast resumes with preset=lookahead_fast."""
    from npdpw import experiment as ex
    from npdpw.experiment.folder import FolderError, ResultsFolder, config_document

    cases = ((("npt", "pft30"), "lookahead", "prepare_at: 3 here, 1 in the folder"),
             (("pft30", "oracle"), "lookahead", "rollout_candidates: 4 here, 8 in the folder"),
             (("npt",), "lookahead_fast", "prepare_at: 3 here, 2 in the folder"))
    for planners, search, refusal in cases:
        old = config_document(ex.preset("lookahead", planners=planners, search={"preset": search}), models)
        for d in (old["dpw"], old["rollout"]):  # as written before the fields existed
            for k in ("npt_history",) + (("prepare_at", "rollout_model", "rollout_draws") if search == "lookahead" else ()):
                d.pop(k, None)
        folder = ResultsFolder(str(tmp_path / f"{search}_{'_'.join(planners)}"))
        folder.create(old)
        now = config_document(ex.preset("lookahead", planners=planners), models)
        with pytest.raises(FolderError, match=refusal):
            folder.check(now)
        again = config_document(ex.preset("lookahead", planners=planners, search={"preset": search}), models)
        assert folder.check(again) == []