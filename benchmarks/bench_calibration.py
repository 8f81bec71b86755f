"""Are the learned models calibrated on closed-loop transitions? (issue 18, item 3)

Training outcomes run from the exact origin to a noisy end pose (`sim.datagen`): one observation
noise. In closed loop a belief update scores the push from the previous *observed* pose to the new
observed pose (`npdpw.pushing.npt_observe` for the PNP, `_pft_model`'s ``log_likelihood`` via
`block_frame_outcome` for PFT-DPW and the oracle), and the relative push angle is taken from the
noisy yaw: two observation noises, and a block frame rotated by a noisy yaw.

For every transition k of the committed sweep records (``results.jsonl``) this script builds, from
``poses`` (true, steps + 1), ``observed`` and ``actions``:

  observed   previous observed pose (k = 0: the exact start ``poses[0]``) -> ``observed[k]``, relative
             angle ``angle_wrap(actions[k] - prev_yaw)``: exactly what the planners score;
  true+1obs  true pose -> true end pose plus one fresh observation noise (seeded): what training saw;
  true       true pose -> true pose (no observation noise), for reference;

and reports the share of outcome components within 1 and 2 predicted sd (dx, dy, dyaw; a calibrated
Gaussian gives 68.3 / 95.4%) for

  * the supervised model at the record's true COM (the Gaussian of PFT-DPW's likelihood, the oracle's
    model), on the three kinds and on the held-out pushes of the training run (its own split);
  * the PNP at 10 pushes: at every transition with at least ``max_history`` earlier pushes, the
    belief q(z | h) built from the trial's observed pushes by `npt_observe` as NPTAgent builds it
    (it keeps the first ``max_history`` pushes), predicting the next push with the mean z, with
    sampled z (``--z-samples`` draws, each judged against its own Gaussian, share averaged over
    draws) and with the z mixture (the moment-matched Gaussian of those draws: the predictive the
    planner samples from, z ~ q then o ~ p); the true+1obs / true kinds build their history from
    that kind's rows. Plus the held-out reference: 10 context pushes (`npdpw.analysis.context_eval.prepare`,
    seed 0), the object's other pushes as targets;
  * a candidate fix without retraining (rows ``+widen``): the observed kind scored with the predicted
    variance widened by the start pose's observation noise carried into the block frame
    (`start_noise_variance`), to first order, with and without the angle-input term.

The fix that ships (issue 18): one factor per outcome component on the PNP decoder's sd
(`npdpw.models.pnp.fit_std_scale`), chosen so that the z mixture's shares within 1 and 2 sd on closed-loop
pushes come closest to a Gaussian's. ``--fit`` fits it on the folders given (tune on seed 1's
sweeps, judge on seed 0's), ``--save`` writes it beside the checkpoint (``pnp/calibration.json``,
which the presets' ``decoder_calibration`` applies); rows ``observed, calibrated`` score the
checkpoint's factor (or the one just fitted). The maximum-likelihood factor is printed beside it:
with the mixture's heavy tails it overshoots the 1-sd share.

  .venv/bin/python benchmarks/bench_calibration.py --fit --save docs/tuning/seed1/* docs/tuning17/seed1/* \
      docs/tuning17_cem/seed1/geo_deep

The supervised model is also scored on the PNP rows' transitions (k >= ``max_history``: long
trials only, a harder subset). Columns: n, the shares within 1 and 2 sd, the share beyond 3 sd
(0.27% for a Gaussian; the JSON also has beyond 4 sd) and median(|residual| / sd) / 0.6745.

Identical trials (greedy ignores the budget, so a sweep holds the same trial once per budget) are
counted once. The whole run takes about 40 s on one core.

  .venv/bin/python benchmarks/bench_calibration.py
  .venv/bin/python benchmarks/bench_calibration.py docs/paper_1s_seed0 --json /tmp/calibration.json
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import math
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from npdpw.analysis import context_eval  # noqa: E402
from npdpw.models import pnp as pnp_lib  # noqa: E402
from npdpw import pushing  # noqa: E402
from npdpw.models import supervised as sup_lib  # noqa: E402
from npdpw.models.checkpoint import load_run_split  # noqa: E402
from npdpw.experiment.folder import read_config, read_records  # noqa: E402
from sim import shapes as sim_shapes  # noqa: E402
from sim.config import angle_wrap  # noqa: E402
from sim.dataset import load_dataset  # noqa: E402
from sim.push import block_frame_outcome  # noqa: E402
from sim.tables import open_table  # noqa: E402

DEFAULT_FOLDERS = ("docs/paper_equiv_seed0", "docs/paper_1s_seed0", "docs/tuning17/seed0/alg1")
COMPONENTS = ("dx", "dy", "dyaw")
PAD = 32  # pushes per trial, padded (max_steps is 30): one compiled shape
# NPTAgent's (and make_agent's) default: how many real pushes the PNP belief keeps.
MAX_HISTORY = inspect.signature(pushing.NPTAgent.__init__).parameters["max_history"].default


# ----------------------------------------------------------------------------------------------
# Calibration measures (pure numpy, tested in tests/test_calibration.py).


def shares(residual, std, weight_axis=None) -> dict[str, list[float]]:
    """Share of |residual| <= 1 sd and <= 2 sd per component; residual and std [..., N, 3].

    With ``weight_axis`` (e.g. an axis of z draws) the share is averaged over that axis first, so
    every transition counts once. Also the shares outside 3 and 4 sd (the tails a particle filter's
    pruning sees) and the robust sd ratio median(|r| / sd) / 0.6745 (1 when calibrated, > 1:
    overconfident).
    """
    z = np.abs(np.asarray(residual, np.float64) / np.asarray(std, np.float64))
    inside = {c: (z <= c).astype(np.float64) for c in (1.0, 2.0, 3.0, 4.0)}
    if weight_axis is not None:
        inside = {c: v.mean(weight_axis) for c, v in inside.items()}
        z = np.moveaxis(z, weight_axis, 0)
    z = z.reshape(-1, 3)
    share = {c: v.reshape(-1, 3).mean(0) for c, v in inside.items()}
    return {
        "n": int(inside[1.0].reshape(-1, 3).shape[0]),
        "within_1sd": [float(v) for v in share[1.0]],
        "within_2sd": [float(v) for v in share[2.0]],
        "outside_3sd": [float(1 - v) for v in share[3.0]],  # 0.27% for a Gaussian
        "outside_4sd": [float(1 - v) for v in share[4.0]],  # 0.006%
        "sd_ratio": [float(v) for v in np.median(z, axis=0) / 0.674490],
    }


def mixture(mean, std):
    """Moment-matched Gaussian of an equal-weight mixture over axis 1: mean, std [N, S, 3] -> [N, 3]
    each (the planner's predictive: z ~ q, then o ~ p(o | z))."""
    m = mean.mean(1)
    return m, np.sqrt((std ** 2).mean(1) + mean.var(1))


def start_noise_variance(mean, dmean, obs_xy_std: float, obs_yaw_std: float, angle_term: bool = True):
    """`npdpw.pushing.start_noise_variance` (the widening PFT-DPW's filter uses) in float64 numpy;
    ``angle_term`` False drops mu' (the rotation of the displacement alone: sy^2 dy^2 to dx,
    sy^2 dx^2 to dy, sy^2 to dyaw), for comparison."""
    from npdpw.pushing import start_noise_variance as widen

    mean, dmean = np.asarray(mean, np.float64), np.asarray(dmean, np.float64)
    d = dmean if angle_term else np.zeros_like(dmean)
    return widen(mean, d, obs_xy_std, obs_yaw_std)


# ----------------------------------------------------------------------------------------------
# Transitions from sweep records.


def read_trials(folders, checkpoint_path: str, sim_cfg) -> tuple[list[dict], dict]:
    """Unique trials with at least one transition from ``folders`` whose checkpoint is
    ``checkpoint_path``, and counts (trials, failed, duplicates, skipped folders)."""
    trials, seen, info = [], set(), {"folders": [], "skipped_folders": [], "records": 0, "failed": 0,
                                     "duplicates": 0, "no_transition": 0}
    want = os.path.normpath(checkpoint_path)
    for folder in folders:
        cfg = read_config(folder)
        ck = cfg["experiment"].get("checkpoint")
        if ck is None or os.path.normpath(ck) != want:
            info["skipped_folders"].append(f"{folder} (checkpoint {ck})")
            continue
        if (cfg.get("sim") or {}).get("family") is not None:
            info["skipped_folders"].append(f"{folder} (an object family)")
            continue
        if cfg.get("action_dim", 1) != 1:
            info["skipped_folders"].append(f"{folder} (the contact-offset action)")
            continue
        noise = (cfg.get("sim") or {}).get("noise")
        if noise is not None and noise != {k: getattr(sim_cfg.noise, k) for k in noise}:
            raise SystemExit(f"{folder}: its world noise {noise} is not the checkpoint's data noise")
        info["folders"].append(folder)
        for r in read_records(folder):
            info["records"] += 1
            if r.get("failed"):
                info["failed"] += 1
                continue
            if not r["observed"]:
                info["no_transition"] += 1
                continue
            ident = hashlib.sha256(json.dumps([r["seed"], r["table"], r["trial"], r["com"], r["actions"],
                                               r["observed"], r["poses"]]).encode()).hexdigest()
            if ident in seen:
                info["duplicates"] += 1
                continue
            seen.add(ident)
            hidden = r["com"] if sim_cfg.shapes is None else r["object"][sim_shapes.SHAPE_HIDDEN]
            props = None if sim_cfg.shapes is None else np.asarray(r["object"][sim_shapes.SHAPE_PROPERTIES], np.float32)
            trials.append({"folder": folder, "planner": r["planner"], "table": r["table"], "com": hidden,
                           "properties": props,
                           "poses": np.asarray(r["poses"], np.float64),
                           "observed": np.asarray(r["observed"], np.float64),
                           "actions": np.asarray(r["actions"][: len(r["observed"])], np.float64)})
    info["trials"] = len(trials)
    return trials, info


def transitions(trial: dict, rng: np.random.Generator, obs_std: np.ndarray) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{kind: (relative angles [K], outcomes [K, 3])} of one trial's K transitions (module docstring)."""
    poses, obs, act = trial["poses"], trial["observed"], trial["actions"]
    k = len(obs)
    prev = np.concatenate([poses[:1], obs[:-1]])  # what the belief's pose is before push k
    fresh = poses[1:] + rng.normal(size=(k, 3)) * obs_std
    return {
        "observed": (angle_wrap(act - prev[:, 2]), block_frame_outcome(prev, obs)),
        "true+1obs": (angle_wrap(act - poses[:-1, 2]), block_frame_outcome(poses[:-1], fresh)),
        "true": (angle_wrap(act - poses[:-1, 2]), block_frame_outcome(poses[:-1], poses[1:])),
    }


def _pad(a: np.ndarray, n: int = PAD) -> np.ndarray:
    return np.concatenate([a, np.zeros((n - a.shape[0], *a.shape[1:]), a.dtype)])


# ----------------------------------------------------------------------------------------------
# Model predictions (and their derivative in the relative angle, for the widening).


@jax.jit
def _sup_trials(sup, coms, rels, properties=None):
    """Supervised Gaussians at the true hidden values for T trials: coms [T, H] (the COM, or for a
    shape COM, friction and mass), rels [T, K], a shape's properties [T, P] (None: a block) -> mean,
    std, d mean / d angle [T, K, 3], through `pushing.sup_predict` (PFT-DPW's likelihood)."""

    def one(com, rel, x):
        params = sup if x is None else pushing.Conditioned(sup, x)
        f = lambda r: pushing.sup_predict(params, com, r)
        g, dg = jax.jvp(f, (rel,), (jnp.ones_like(rel),))
        return g.mean, g.std, dg.mean

    if properties is None:
        return jax.vmap(lambda c, r: one(c, r, None))(coms, rels)
    return jax.vmap(one)(coms, rels, properties)


@jax.jit
def _pnp_predict(pnp, z, rel, properties=None):
    """Decoder Gaussians for z [N, S, Z], relative angles [N, 1] and a shape's properties [N, P]
    (None: a block) -> mean, std, d mean / d angle [N, S, 3]."""
    f = lambda r: pnp_lib.decode_targets(pnp, z, jnp.broadcast_to(r[:, None, None], (z.shape[0], 1, 1)), properties)
    g, dg = jax.jvp(f, (rel[:, 0],), (jnp.ones_like(rel[:, 0]),))
    return g.mean[:, :, 0], g.std[:, :, 0], dg.mean[:, :, 0]


def check_pft_likelihood(sup, trial: dict, rel: np.ndarray, out: np.ndarray) -> float:
    """Max |difference| between PFT-DPW's own particle log-likelihood (`_pft_model`, particle at
    the true COM, pose = previous observed pose) and the Gaussian log-density this script scores,
    over one trial's observed transitions: the outcome is the one the filter sees."""
    model = pushing.pft_model(pushing.PushProblem(open_table()))
    poses, obs, act = trial["poses"], trial["observed"], trial["actions"]
    prev = np.concatenate([poses[:1], obs[:-1]])
    com = jnp.asarray(trial["com"], jnp.float32)
    worst = 0.0
    for k in range(len(obs)):
        s = jnp.concatenate([jnp.asarray(prev[k], jnp.float32), com])
        ll = float(model.log_likelihood(sup, s, jnp.asarray([act[k]], jnp.float32), None,
                                        jnp.asarray(obs[k], jnp.float32)))
        mine = float(pushing.sup_predict(sup, com, jnp.asarray([rel[k]], jnp.float32)).log_prob(
            jnp.asarray(out[k][None], jnp.float32))[0])
        worst = max(worst, abs(ll - mine))
    return worst


def planner_belief(pnp, trial: dict, max_history: int, capacity: int):
    """NPTAgent's belief after the trial's first ``max_history`` real pushes: `empty_belief` at the
    start pose, then `npt_observe` with each world angle and observed pose (a shape's PNP conditioned
    on its outline, as NPTAgent conditions it)."""
    pnp = pushing.conditioned(pnp, None if trial["properties"] is None else jnp.asarray(trial["properties"]))
    belief = pushing.empty_belief(pnp, trial["poses"][0], capacity)
    for k in range(max_history):
        belief = pushing.npt_observe(pnp, belief, float(trial["actions"][k]), trial["observed"][k], max_history)
    return belief


# ----------------------------------------------------------------------------------------------


def run(args) -> dict:
    t_start = time.perf_counter()
    models = pushing.load_models(args.checkpoint)
    sup, pnp, sim_cfg = models.sup, models.pnp, models.sim
    sx, sy = sim_cfg.noise.obs_xy_std, sim_cfg.noise.obs_yaw_std
    obs_std = np.asarray([sx, sx, sy])
    trials, info = read_trials(args.folders, args.checkpoint, sim_cfg)
    if not trials:
        raise SystemExit("no usable trial in the folders given")
    rng = np.random.default_rng([args.seed, 0xCA11])
    kinds = [transitions(t, rng, obs_std) for t in trials]
    n_trans = sum(len(t["observed"]) for t in trials)
    sub = None
    if args.max_transitions is not None and n_trans > args.max_transitions:
        sub = np.sort(np.random.default_rng([args.seed, 0x5B]).choice(n_trans, args.max_transitions, replace=False))
    rows: dict[str, dict] = {}

    def keep(x):  # the seeded subsample of the flattened closed-loop transitions
        return x if sub is None else x[sub]

    # --- supervised model at the true COM -------------------------------------------------------
    coms = jnp.asarray(np.stack([t["com"] for t in trials]), jnp.float32)
    shaped = sim_cfg.shapes is not None  # the models read each trial's outline (its properties)
    props = jnp.asarray(np.stack([t["properties"] for t in trials])) if shaped else None
    lengths = np.asarray([len(t["observed"]) for t in trials])
    valid = np.arange(PAD)[None] < lengths[:, None]
    late = valid & (np.arange(PAD)[None] >= args.max_history)  # the PNP rows' transitions
    sup_pred = {}
    for kind in ("observed", "true+1obs", "true"):
        rel = jnp.asarray(np.stack([_pad(k[kind][0]) for k in kinds]), jnp.float32)
        out = np.stack([_pad(k[kind][1]) for k in kinds])
        sup_pred[kind] = tuple(np.asarray(a, np.float64) for a in _sup_trials(sup, coms, rel, props)) + (out,)
    for kind, (mean, std, dmean, out) in sup_pred.items():
        if kind == "true+1obs":  # average over --noise-draws fresh end noises (draw 0 is the PNP's)
            R = args.noise_draws
            draws = [np.stack([_pad(k["true+1obs"][1]) for k in kinds])]
            for _ in range(1, R):
                draws.append(np.stack([_pad(block_frame_outcome(t["poses"][:-1], t["poses"][1:] + rng.normal(
                    size=t["observed"].shape) * obs_std)) for t in trials]))
            fresh = np.stack(draws)  # [R, T, PAD, 3]
            res = np.moveaxis(fresh - mean[None], 0, 2)[valid]  # [N, R, 3]
            sd = np.repeat(std[valid][:, None], R, 1)
            rows[f"supervised, true COM | {kind}"] = shares(keep(res), keep(sd), weight_axis=1)
        else:
            rows[f"supervised, true COM | {kind}"] = shares(keep((out - mean)[valid]), keep(std[valid]))
    mean, std, dmean, out = sup_pred["observed"]
    for label, angle_term in (("+widen", True), ("+widen, no angle term", False)):
        wide = np.sqrt(std ** 2 + start_noise_variance(mean, dmean, sx, sy, angle_term))
        rows[f"supervised, true COM | observed {label}"] = shares(keep((out - mean)[valid]), keep(wide[valid]))
    rows[f"supervised, true COM | observed, PNP rows' subset (k >= {args.max_history})"] = shares(
        (out - mean)[late], std[late])
    # (the check builds a box's particle; for shapes it is not made)
    info["pft_likelihood_check"] = float("nan") if shaped else check_pft_likelihood(sup, trials[0], *kinds[0]["observed"])

    _, _, val_objects = load_run_split(args.checkpoint)
    ds = load_dataset(os.path.join(args.checkpoint, "pushes.npz"))
    v = ds.subset(val_objects)
    m = v.valid
    per_push = lambda a: jnp.asarray(np.repeat(a[:, None], v.n_pushes, 1)[m])
    hidden = v.coms if sup.config.n_hidden == 2 else np.concatenate([v.coms, v.dynamics], axis=1)
    g = sup_lib.predict(sup, per_push(hidden), jnp.asarray(v.angles[m][:, None]), per_push(v.properties))
    rows["supervised, true COM | held-out dataset"] = shares(v.outcomes[m] - np.asarray(g.mean), np.asarray(g.std))

    # --- PNP at max_history pushes ----------------------------------------------------------------
    h = args.max_history
    # The decoder sd factor (`pnp_lib.fit_std_scale`): fitted here with --fit, else the checkpoint's own.
    scale = None if args.fit else pnp_lib.load_calibration(args.checkpoint)
    info["std_scale"] = None if scale is None else list(scale)
    long = [i for i, t in enumerate(trials) if len(t["observed"]) > h]
    capacity = h + pushing.DEFAULT_DPW.max_depth  # NPTAgent's; rows past the mask are ignored
    key = jax.random.key(args.seed)
    from tqdm.auto import tqdm

    per_kind = {kind: {"z_mean": [], "z_std": [], "rel": [], "out": [], "x": []} for kind in kinds[0]}
    for i in tqdm(long, desc="PNP beliefs", unit="trial", disable=args.quiet, dynamic_ncols=True):
        t, kd = trials[i], kinds[i]
        for kind, (rel, out) in kd.items():
            if kind == "observed":  # exactly the planner's: npt_observe from the observed poses
                b = planner_belief(pnp, t, h, capacity)
            else:  # this kind's own first h rows
                hist = np.zeros((capacity, 4), np.float32)
                hist[:h] = np.concatenate([rel[:h, None], out[:h]], axis=1)
                net = pnp if t["properties"] is None else pushing.Conditioned(pnp, jnp.asarray(t["properties"]))
                b = pushing.npt_belief(net, jnp.asarray(t["poses"][h], jnp.float32), jnp.asarray(hist),
                                       jnp.arange(capacity) < h)
            n = len(rel) - h
            d = per_kind[kind]
            d["z_mean"].append(np.repeat(np.asarray(b.z_mean)[None], n, 0))
            d["z_std"].append(np.repeat(np.asarray(b.z_std)[None], n, 0))
            d["rel"].append(rel[h:])
            d["out"].append(out[h:])
            if shaped:
                d["x"].append(np.repeat(t["properties"][None], n, 0))
    if long:
        # The planner re-encodes the same (first h) rows after every later push: check that its belief
        # at the last push equals the one used for every transition past h.
        t = trials[long[0]]
        last = planner_belief(pnp, t, h, capacity)
        net = pushing.conditioned(pnp, None if t["properties"] is None else jnp.asarray(t["properties"]))
        for k in range(h, len(t["observed"])):
            last = pushing.npt_observe(net, last, float(t["actions"][k]), t["observed"][k], h)
        first = planner_belief(pnp, t, h, capacity)
        info["pnp_belief_check"] = float(np.max(np.abs(np.asarray(last.z_mean) - np.asarray(first.z_mean))))
        small = planner_belief(pnp, t, h, h)  # GreedyAgent's capacity: padding must not matter
        info["pnp_capacity_check"] = float(np.max(np.abs(np.asarray(small.z_mean) - np.asarray(first.z_mean))))
        info["pnp_trials"], S = len(long), args.z_samples
        for j, (kind, d) in enumerate(per_kind.items()):
            zm, zs = np.concatenate(d["z_mean"]), np.concatenate(d["z_std"])
            rel, out = np.concatenate(d["rel"]), np.concatenate(d["out"])
            xs = jnp.asarray(np.concatenate(d["x"])) if shaped else None
            eps = np.asarray(jax.random.normal(jax.random.fold_in(key, j),
                                               (zm.shape[0], S, zm.shape[1])))
            z = np.concatenate([zm[:, None], zm[:, None] + zs[:, None] * eps], axis=1)  # [N, 1 + S, Z]
            mean, std, dmean = (np.asarray(a, np.float64) for a in _pnp_predict(
                pnp, jnp.asarray(z, jnp.float32), jnp.asarray(rel[:, None], jnp.float32), xs))
            r = out[:, None] - mean
            rows[f"PNP {h} pushes, mean z | {kind}"] = shares(r[:, 0], std[:, 0])
            rows[f"PNP {h} pushes, sampled z | {kind}"] = shares(r[:, 1:], std[:, 1:], weight_axis=1)
            mix_mean, mix_std = mixture(mean[:, 1:], std[:, 1:])
            rows[f"PNP {h} pushes, z mixture | {kind}"] = shares(out - mix_mean, mix_std)
            if kind == "observed" and args.fit:  # the decoder sd factor of the planner's predictive
                fitted, dev = pnp_lib.fit_std_scale(mean[:, 1:], std[:, 1:], out, criterion="coverage")
                ml, ll = pnp_lib.fit_std_scale(mean[:, 1:], std[:, 1:], out, criterion="loglik")
                _, ll1 = pnp_lib.fit_std_scale(mean[:, 1:], std[:, 1:], out, grid=np.ones(1), criterion="loglik")
                ll_fit = [pnp_lib.fit_std_scale(mean[:, 1:], std[:, 1:], out, grid=[f], criterion="loglik")[1][c]
                          for c, f in enumerate(fitted)]  # the log-likelihood at the fitted factor
                info["fit"] = {"std_scale": [float(v) for v in fitted], "worst_share_deviation": [float(v) for v in dev],
                               "criterion": "coverage", "loglik_per_push": [float(v) for v in ll_fit],
                               "loglik_per_push_uncalibrated": [float(v) for v in ll1],
                               "max_likelihood_std_scale": [float(v) for v in ml],
                               "loglik_per_push_at_max_likelihood": [float(v) for v in ll]}
                scale = fitted
            if kind == "observed" and scale is not None:  # the planners' predictive, calibrated
                sc = np.asarray(scale)
                rows[f"PNP {h} pushes, mean z | observed, calibrated"] = shares(r[:, 0], std[:, 0] * sc)
                rows[f"PNP {h} pushes, sampled z | observed, calibrated"] = shares(r[:, 1:], std[:, 1:] * sc,
                                                                                   weight_axis=1)
                cal_mean, cal_std = mixture(mean[:, 1:], std[:, 1:] * sc)
                rows[f"PNP {h} pushes, z mixture | observed, calibrated"] = shares(out - cal_mean, cal_std)
            if kind == "observed":
                for label, angle_term in (("+widen", True), ("+widen, no angle term", False)):
                    wide = np.sqrt(std ** 2 + start_noise_variance(mean, dmean, sx, sy, angle_term))
                    rows[f"PNP {h} pushes, mean z | observed {label}"] = shares(r[:, 0], wide[:, 0])
                    rows[f"PNP {h} pushes, sampled z | observed {label}"] = shares(r[:, 1:], wide[:, 1:],
                                                                                   weight_axis=1)
                    mix_wide = np.sqrt(mix_std ** 2 + start_noise_variance(mix_mean, dmean[:, 1:].mean(1), sx, sy,
                                                                           angle_term))
                    rows[f"PNP {h} pushes, z mixture | observed {label}"] = shares(out - mix_mean, mix_wide)
                info["pnp_transitions"] = int(rel.shape[0])

    data = context_eval.prepare(ds, val_objects, h, 0)
    q = pnp_lib.encode(pnp, data.history, jnp.ones(data.history.shape[:2], bool), data.properties)
    eps = jax.random.normal(jax.random.fold_in(key, 99), (q.mean.shape[0], args.z_samples, q.mean.shape[1]))
    z = jnp.concatenate([q.mean[:, None], q.mean[:, None] + q.std[:, None] * eps], axis=1)
    g = pnp_lib.decode_targets(pnp, z, data.actions, data.properties)  # [N, 1 + S, M, 3]
    tm = np.asarray(data.target_mask)
    r = (np.asarray(data.outcomes)[:, None] - np.asarray(g.mean))  # [N, 1 + S, M, 3]
    sd = np.asarray(g.std)
    rm, sm = np.moveaxis(r, 1, 2)[tm], np.moveaxis(sd, 1, 2)[tm]  # [T, 1 + S, 3]
    rows[f"PNP {h} pushes, mean z | held-out dataset"] = shares(rm[:, 0], sm[:, 0])
    rows[f"PNP {h} pushes, sampled z | held-out dataset"] = shares(rm[:, 1:], sm[:, 1:], weight_axis=1)
    gm = np.moveaxis(np.asarray(g.mean), 1, 2)[tm]  # [T, 1 + S, 3]
    mix_mean, mix_std = mixture(gm[:, 1:], sm[:, 1:])
    rows[f"PNP {h} pushes, z mixture | held-out dataset"] = shares(np.asarray(data.outcomes)[tm] - mix_mean, mix_std)

    info.update(transitions=n_trans, used_transitions=n_trans if sub is None else len(sub),
                subsampled=sub is not None, max_history=h, z_samples=args.z_samples, seed=args.seed,
                obs_xy_std=sx, obs_yaw_std=sy, heldout_objects=int(len(val_objects)),
                seconds=round(time.perf_counter() - t_start, 1))
    return {"info": info, "rows": rows}


def markdown(result: dict) -> str:
    pct = lambda v: f"{100 * v:.1f}"
    lines = ["| model | transitions | n | 1 sd dx | 1 sd dy | 1 sd dyaw | 2 sd dx | 2 sd dy | 2 sd dyaw |"
             " > 3 sd % dx / dy / dyaw | sd ratio dx / dy / dyaw |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in result["rows"].items():
        model, kind = name.split(" | ")
        lines.append(f"| {model} | {kind} | {r['n']:,} | " + " | ".join(map(pct, r["within_1sd"] + r["within_2sd"]))
                     + " | " + " / ".join(f"{100 * v:.2f}" for v in r["outside_3sd"])
                     + " | " + " / ".join(f"{v:.2f}" for v in r["sd_ratio"]) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("folders", nargs="*", default=list(DEFAULT_FOLDERS),
                   help=f"results folders (default: {' '.join(DEFAULT_FOLDERS)}); those of another checkpoint "
                        "or an object family are skipped")
    p.add_argument("--checkpoint", default="checkpoints/default", help="training run folder (default %(default)s)")
    p.add_argument("--max-history", type=int, default=MAX_HISTORY,
                   help="pushes the PNP belief keeps (default %(default)s, NPTAgent's)")
    p.add_argument("--z-samples", type=int, default=16,
                   help="z draws per transition for 'sampled z' and 'z mixture' (default %(default)s)")
    p.add_argument("--max-transitions", type=int, default=None,
                   help="score a seeded random subset of this many closed-loop transitions for the supervised rows "
                        "(default: all)")
    p.add_argument("--noise-draws", type=int, default=16,
                   help="fresh end-noise draws per transition for the supervised true+1obs row (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fresh noise, z draws and subsample (default 0)")
    p.add_argument("--fit", action="store_true",
                   help="fit the PNP decoder's sd factor per component on these folders' closed-loop pushes "
                        "(maximum likelihood of the z mixture, `npdpw.models.pnp.fit_std_scale`) and print the rows with it; "
                        "without --fit the 'calibrated' rows use the checkpoint's pnp/calibration.json, if any")
    p.add_argument("--save", action="store_true",
                   help="with --fit: write the factor to <checkpoint>/pnp/calibration.json (refused if one exists)")
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON to PATH")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.max_history < 1 or args.z_samples < 1 or args.noise_draws < 1:
        p.error("--max-history, --z-samples and --noise-draws must be >= 1")
    if args.save and not args.fit:
        p.error("--save needs --fit")
    if args.save and os.path.exists(pnp_lib.calibration_path(args.checkpoint)):
        p.error(f"{pnp_lib.calibration_path(args.checkpoint)} exists; remove it first to refit")
    result = run(args)
    i = result["info"]
    print(f"{i['trials']} unique trials from {', '.join(i['folders'])} ({i['duplicates']} duplicate trials dropped, "
          f"{i['failed']} failed, skipped: {i['skipped_folders'] or 'none'}); {i['transitions']:,} closed-loop "
          f"transitions" + (f", {i['used_transitions']:,} used (seeded subsample)" if i["subsampled"] else "")
          + f"; PNP: {i.get('pnp_transitions', 0):,} transitions with >= {i['max_history']} earlier pushes in "
          f"{i.get('pnp_trials', 0)} trials; held-out: {i['heldout_objects']} objects. obs noise "
          f"{1000 * i['obs_xy_std']:g} mm, {i['obs_yaw_std']:g} rad. {i['seconds']} s.")
    pft = i["pft_likelihood_check"]
    pft = "not checked (a shape's filter reads its outline)" if math.isnan(pft) else f"{pft:.2e} nats"
    print(f"checks: PFT-DPW's own log-likelihood vs this script's, max |diff| {pft}; "
          f"PNP belief after all pushes vs after {i['max_history']}: max |dz| "
          f"{i.get('pnp_belief_check', float('nan')):.2e}, capacity {i['max_history']} vs {i['max_history']} + depth: "
          f"{i.get('pnp_capacity_check', float('nan')):.2e}")
    print()
    print(markdown(result))
    if "fit" in i:
        f = i["fit"]
        print(f"\nfitted decoder sd factor (dx, dy, dyaw; criterion: 1- and 2-sd shares of the z mixture): "
              f"{' / '.join(f'{v:.2f}' for v in f['std_scale'])}, worst share deviation "
              f"{' / '.join(f'{100 * v:.1f}' for v in f['worst_share_deviation'])} pts; z-mixture log-likelihood per "
              f"push {' / '.join(f'{v:+.3f}' for v in f['loglik_per_push'])} (uncalibrated "
              f"{' / '.join(f'{v:+.3f}' for v in f['loglik_per_push_uncalibrated'])}; the maximum-likelihood factor "
              f"{' / '.join(f'{v:.2f}' for v in f['max_likelihood_std_scale'])} gives "
              f"{' / '.join(f'{v:+.3f}' for v in f['loglik_per_push_at_max_likelihood'])})")
        if args.save:
            path = pnp_lib.save_calibration(
                args.checkpoint, f["std_scale"], fitted_on=list(i["folders"]), transitions=i.get("pnp_transitions"),
                trials=i.get("pnp_trials"), z_samples=i["z_samples"], seed=i["seed"], max_history=i["max_history"],
                criterion=f["criterion"], worst_share_deviation=f["worst_share_deviation"],
                loglik_per_push=f["loglik_per_push"], loglik_per_push_uncalibrated=f["loglik_per_push_uncalibrated"],
                max_likelihood_std_scale=f["max_likelihood_std_scale"],
                command="python benchmarks/bench_calibration.py --fit --save " + " ".join(i["folders"]))
            print(f"wrote {path}")
    elif i.get("std_scale") is not None:
        print(f"\n'calibrated' rows: the checkpoint's decoder sd factor {' / '.join(f'{v:.2f}' for v in i['std_scale'])}")
    print("\nCalibrated: 68.3 / 95.4%, 0.27% beyond 3 sd. sd ratio: median(|residual| / sd) / 0.6745 "
          "(> 1: overconfident).")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)
            f.write("\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
