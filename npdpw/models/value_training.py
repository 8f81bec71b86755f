"""Data, training and calibration of the leaf value network (`npdpw.models.value`, issue 37).

The data is the search's own play, one level down: at block poses spread over many tables, the
lookahead search's rollout (5 greedy pushes of 8 candidates, the geodesic leaf value after them,
gamma 0.8: `npdpw.pushing.LOOKAHEAD_ROLLOUT`) run through the supervised model at a COM drawn
from the prior, exactly as the oracle's and PFT-DPW's trees run it from a particle, and through
the PNP decoder at a z from N(0, I), as NPT-DPW's runs it from a sampled z. One rollout per pose is
the target; the network's least-squares fit is their mean, the belief-averaged value the rollout
estimates with one sample. So a leaf value costs the search one MLP call instead of 40 model
calls, and carries less noise than the one rollout it replaces.

Tables (`training_tables`): the built-in open, strip and ring, the bend (`sim/tables_json`),
and procedurally drawn ones (`random_table`: corridors with up to two turns, rings, open tables
with the goal elsewhere) so that the features (`leaf_features`, read in the frame of the way to
the goal) are learnt for table geometry in general. Calibration (`calibrate`) is on tables drawn
with another seed, against the mean of many rollouts per pose.

`train_value` is what ``python train.py --preset value`` runs: it writes ``value/supervised.npz``
and ``value/pnp.npz`` into the run folder (refusing to replace one without ``overwrite``) and
``value/metrics.json`` beside them.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from tqdm.auto import tqdm

from npdpw.models import value as value_lib
from sim.tables import Table, get_table


@dataclasses.dataclass(frozen=True)
class ValueTrainConfig:
    """What ``python train.py --preset value`` runs (the defaults) and `tiny` for tests.

    Attributes:
      random_tables: procedurally drawn training tables (besides open, strip, ring and bend).
      builtin_tables: train on open, strip, ring and bend too (False: the drawn tables only).
      poses_per_table: training poses per table (one rollout each).
      heldout_tables: tables drawn with another seed for the calibration.
      heldout_poses: calibration poses per held-out table; heldout_rollouts: rollouts averaged at each.
      steps, batch_size, learning_rate: the optax Adam fit (cosine decay).
      seed: tables, poses, COMs, rollouts and initialisation.
      value: the network (`npdpw.models.value.ValueConfig`).
    """

    random_tables: int = 20
    builtin_tables: bool = True
    poses_per_table: int = 6000
    heldout_tables: int = 6
    heldout_poses: int = 400
    heldout_rollouts: int = 32
    steps: int = 6000
    batch_size: int = 512
    learning_rate: float = 1e-3
    seed: int = 0
    value: value_lib.ValueConfig = value_lib.ValueConfig()


TINY = ValueTrainConfig(random_tables=1, builtin_tables=False, poses_per_table=64, heldout_tables=1, heldout_poses=16, heldout_rollouts=4,
                        steps=20, batch_size=32, value=value_lib.ValueConfig(hidden=(16,)))

BEND = "sim/tables_json/bend.json"


def _rect(x0, y0, x1, y1):
    return ((x0, y0), (x1, y0), (x1, y1), (x0, y1))


def random_table(rng: np.random.Generator, index: int) -> Table:
    """A table drawn from three kinds, by ``index`` mod 3: a corridor from a 0.6 m start pad with
    up to two right-angle turns (width 0.25-0.45 m), a ring (outer radius 0.7-1.0 m, width
    0.25-0.4 m, goal 40-160 degrees round either way), or an open table with the goal elsewhere."""
    kind = index % 3
    pad = _rect(-1.05, -0.3, -0.45, 0.3)
    start = (-0.75, 0.0, 0.0)
    if kind == 0:
        w = rng.uniform(0.25, 0.45)
        polys, (x, y), heading = [pad], (-0.5, 0.0), 0.0
        for seg in range(int(rng.integers(1, 4))):
            length = rng.uniform(0.6, 1.3) if seg == 0 else rng.uniform(0.4, 0.9)
            dx, dy = math.cos(heading), math.sin(heading)
            x1, y1 = x + dx * length, y + dy * length
            hw = w / 2  # each segment's rectangle reaches hw past both its ends: the turns' corners are filled
            polys.append(_rect(min(x, x1) - hw, min(y, y1) - hw, max(x, x1) + hw, max(y, y1) + hw))
            x, y = x1, y1
            heading += rng.choice([-1.0, 1.0]) * math.pi / 2
        goal = (x, y)  # the corridor's end, hw from its last wall
        return Table(f"corridor{index}", tuple(polys), (), start, (round(goal[0], 4), round(goal[1], 4)))
    if kind == 1:
        r_out = rng.uniform(0.7, 1.0)
        width = rng.uniform(0.25, 0.4)
        r_in, r_mid = r_out - width, r_out - width / 2
        n = 72
        outer = tuple((r_out * math.cos(2 * math.pi * k / n), r_out * math.sin(2 * math.pi * k / n)) for k in range(n))
        inner = tuple((r_in * math.cos(2 * math.pi * k / n), r_in * math.sin(2 * math.pi * k / n)) for k in range(n))
        sx = -(r_mid + 0.2)
        ring_pad = _rect(sx - 0.3, -0.3, sx + 0.3, 0.3)
        a = math.radians(rng.uniform(40.0, 160.0)) * rng.choice([-1.0, 1.0])
        goal = (round(r_mid * math.cos(math.pi - a), 4), round(r_mid * math.sin(math.pi - a), 4))
        return Table(f"ring{index}", (outer, ring_pad), (inner,), (sx, 0.0, 0.0), goal)
    while True:
        goal = (rng.uniform(-0.8, 0.85), rng.uniform(-0.45, 0.45))
        if math.dist(goal, start[:2]) > 0.6:
            break
    return Table(f"open{index}", (_rect(-1.0, -0.6, 1.0, 0.6),), (), start, (round(goal[0], 4), round(goal[1], 4)))


def training_tables(n_random: int, seed: int, builtin: bool = True) -> list[Table]:
    """open, strip, ring and the bend (``builtin``), then ``n_random`` `random_table` draws."""
    rng = np.random.default_rng(seed)
    tables = [get_table(n) for n in ("open", "strip", "ring", BEND)] if builtin else []
    return tables + [random_table(rng, i) for i in range(n_random)]


def sample_poses(problem, n: int, rng: np.random.Generator) -> np.ndarray:
    """[n, 3] poses uniform over the table (by rejection in its bounds), not terminal, yaw uniform."""
    table = problem.table
    x0, y0, x1, y1 = table.bounds
    out = []
    while sum(len(o) for o in out) < n:
        xy = np.stack([rng.uniform(x0, x1, 4 * n), rng.uniform(y0, y1, 4 * n)], -1).astype(np.float32)
        pose = np.concatenate([xy, rng.uniform(0, 2 * math.pi, (4 * n, 1)).astype(np.float32)], -1)
        keep = ~np.asarray(problem.terminal(jnp.asarray(pose)))
        out.append(pose[keep])
    return np.concatenate(out)[:n]


def _rollouts(model, problem, kind, key, poses, hidden):
    """[N] one rollout return per pose [N, 3] at hidden values [N, H] under ``model``: the
    supervised model at COMs (``kind`` "supervised", as PFT-DPW's rollout) or the PNP decoder at
    latents z ("pnp", as NPT-DPW's)."""
    from npdpw.models import pnp as pnp_lib
    from npdpw.pushing.model_inputs import sup_predict
    from sim.config import angle_wrap

    def one(k, pose, h):
        def predict(p, actions):  # world angles [K]
            rel = angle_wrap(actions - p[2])
            if kind == "supervised":
                return sup_predict(model, h, rel)
            g = pnp_lib.decode_targets(model, h[None, None], rel[None, :, None])
            return pnp_lib.Gaussian(g.mean[0, 0], g.std[0, 0])
        return problem.rollout(k, pose, predict)

    return jax.vmap(one)(jax.random.split(key, poses.shape[0]), poses, hidden)


_ROLLOUTS = jax.jit(_rollouts, static_argnums=(1, 2))


def prior_hidden(config: value_lib.ValueConfig, key: jax.Array, n: int, com_range) -> jax.Array:
    """[n, H] hidden values from the prior: COMs uniform in the footprint box, or z ~ N(0, I)."""
    from npdpw.pushing.pft import uniform_coms

    if config.model == "supervised":
        return uniform_coms(key, n, com_range)
    return jax.random.normal(key, (n, config.hidden_dim), jnp.float32)


def rollout_targets(model, problem, config, poses: np.ndarray, hidden: jax.Array, key: jax.Array,
                    repeats: int = 1) -> np.ndarray:
    """[N] the mean of ``repeats`` rollout returns at each pose [N, 3] with hidden values [N, H]."""
    total = np.zeros(len(poses), np.float64)
    for r in range(repeats):
        k = jax.random.fold_in(key, r)
        total += np.asarray(_ROLLOUTS(model, problem, config.model, k, jnp.asarray(poses), hidden), np.float64)
    return (total / repeats).astype(np.float32)


def _features(config, problem, poses, hidden):
    return value_lib.leaf_features(config, problem.table, poses, problem.heuristic(poses, "geodesic"), hidden)


_FEATURES = jax.jit(_features, static_argnums=(0, 1))


def table_data(model, problem, config: value_lib.ValueConfig, n: int, seed: int, repeats: int = 1) -> dict[str, np.ndarray]:
    """{"pose" [n, 3], "hidden" [n, H], "features" [n, F], "heuristic" [n], "target" [n]} on one
    problem's table, hidden values from the prior: the target the mean of ``repeats`` rollouts
    (with ``repeats`` > 1 also "one_rollout" [n], one more)."""
    rng = np.random.default_rng(seed)
    poses = sample_poses(problem, n, rng)
    k_h, k_r, k_1 = jax.random.split(jax.random.key(seed), 3)
    hidden = prior_hidden(config, k_h, n, problem.com_range)
    target = rollout_targets(model, problem, config, poses, hidden, k_r, repeats)
    p = jnp.asarray(poses)
    out = {"pose": poses, "hidden": np.asarray(hidden), "features": np.asarray(_FEATURES(config, problem, p, hidden)),
           "heuristic": np.asarray(problem.heuristic(p, "geodesic")), "target": target}
    if repeats > 1:  # one more, independent rollout: the estimate the search has without the network
        out["one_rollout"] = rollout_targets(model, problem, config, poses, hidden, k_1, 1)
    return out


def target_problem(table: Table, com_range=(0.05, 0.05)):
    """The `PushProblem` whose rollout the network learns: the lookahead preset's on ``table``."""
    from npdpw.pushing.presets import LOOKAHEAD_ROLLOUT
    from npdpw.pushing.problem import PushProblem

    keys = ("rollout_depth", "rollout_policy", "rollout_candidates", "leaf_value", "leaf_speed")
    return PushProblem(table, com_range, **{k: LOOKAHEAD_ROLLOUT[k] for k in keys})


def fit(config: value_lib.ValueConfig, features: np.ndarray, residual: np.ndarray, steps: int, batch_size: int,
        learning_rate: float, seed: int, progress: bool = True) -> tuple[Any, list[float]]:
    """Least squares of ``residual`` [N] (returns over ``config.scale``) on ``features`` [N, F]
    with optax Adam (cosine decay); returns (params, loss per 100 steps)."""
    graphdef, params = value_lib.init_params(config, seed)
    opt = optax.adam(optax.cosine_decay_schedule(learning_rate, steps))
    opt_state = opt.init(params)

    @jax.jit
    def step(params, opt_state, x, y):
        def loss_fn(p):
            pred = nnx.merge(graphdef, p)(x)[:, 0]
            return jnp.mean((pred - y) ** 2)
        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    rng = np.random.default_rng(seed)
    x_all, y_all = jnp.asarray(features), jnp.asarray(residual / config.scale)
    losses, run = [], []
    for i in tqdm(range(steps), desc="value", disable=not progress, dynamic_ncols=True, mininterval=0.5):
        idx = rng.integers(0, len(residual), batch_size)
        params, opt_state, loss = step(params, opt_state, x_all[idx], y_all[idx])
        run.append(loss)
        if (i + 1) % 100 == 0 or i + 1 == steps:
            losses.append(float(np.mean(jax.device_get(run))))
            run = []
    return params, losses


def calibrate(net: value_lib.LeafValueNet, data: dict[str, np.ndarray]) -> dict[str, float]:
    """How the network's values compare with rollout means on poses it was not trained on:
    RMSE and bias [return units] of the network and of the geodesic heuristic, R^2 of each."""
    pred = np.asarray(net.residual(jnp.asarray(data["features"]))) + data["heuristic"]
    t, h = data["target"], data["heuristic"]
    var = float(np.var(t))

    def stats(p):
        err = p - t
        return {"rmse": float(np.sqrt(np.mean(err ** 2))), "bias": float(np.mean(err)),
                "r2": float(1 - np.mean(err ** 2) / var) if var > 0 else float("nan")}

    out = {"n": int(len(t)), "network": stats(pred), "heuristic": stats(h), "target_sd": float(np.sqrt(var))}
    if "one_rollout" in data:  # what the search reads without the network: a single rollout
        out["one_rollout"] = stats(data["one_rollout"])
    return out


def train_value(run: str, cfg: ValueTrainConfig = ValueTrainConfig(), *, overwrite: bool = False, progress: bool = True,
                log=print) -> dict[str, Any]:
    """Generate the data on the run's models, fit, calibrate, and write ``value/supervised.npz``
    (PFT-DPW's leaf, at COMs), ``value/pnp.npz`` (NPT-DPW's, at latents z; the decoder with the
    run's closed-loop sd factor, as the lookahead preset plans) and ``value/metrics.json`` into the
    run folder ``run``. Refuses (OutputExistsError) to replace a network already there unless
    ``overwrite``; nothing is written before both are trained."""
    from npdpw.models import checkpoint
    from npdpw.models import pnp as pnp_lib
    from npdpw.models.training import OutputExistsError
    from npdpw.pushing.registry import load_models

    outs = {m: value_lib.value_path(run, m) for m in value_lib.MODELS}
    for out in outs.values():
        if os.path.exists(out) and not overwrite:
            raise OutputExistsError(f"{out} exists; pass --overwrite to replace it")
    models = load_models(run)
    if models.sim.family is not None or models.sim.shapes is not None or models.action_dim != 1:
        raise ValueError(f"{run}: the leaf value network is for the single box with angle-only pushes "
                         "(checkpoints/default); this run has an object family or contact offsets")
    pnp = models.pnp if models.pnp_std_scale is None else pnp_lib.with_std_scale(models.pnp, models.pnp_std_scale)
    planner_models = {"supervised": (models.sup, dataclasses.replace(cfg.value, model="supervised", hidden_dim=2,
                                                                      hidden_scale=float(max(models.sim.com_range)))),
                      "pnp": (pnp, dataclasses.replace(cfg.value, model="pnp", hidden_dim=int(models.pnp.config.latent_dim),
                                                       hidden_scale=1.0))}
    train_tables = training_tables(cfg.random_tables, cfg.seed, cfg.builtin_tables)
    held_tables = training_tables(cfg.heldout_tables, cfg.seed + 1000, builtin=False)
    nets, metrics = {}, {}
    for kind, (model, vcfg) in planner_models.items():
        t0 = time.time()
        parts = [table_data(model, target_problem(t, models.sim.com_range), vcfg, cfg.poses_per_table, cfg.seed * 7919 + i)
                 for i, t in enumerate(tqdm(train_tables, desc=f"{kind} value data", disable=not progress,
                                            dynamic_ncols=True))]
        held = [table_data(model, target_problem(t, models.sim.com_range), vcfg, cfg.heldout_poses,
                           cfg.seed * 7919 + 100000 + i, cfg.heldout_rollouts)
                for i, t in enumerate(tqdm(held_tables, desc=f"{kind} value held-out", disable=not progress,
                                           dynamic_ncols=True))]
        data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        t_data = time.time() - t0
        params, losses = fit(vcfg, data["features"], data["target"] - data["heuristic"], cfg.steps, cfg.batch_size,
                             cfg.learning_rate, cfg.seed, progress)
        info = {"training": {**{k: v for k, v in dataclasses.asdict(cfg).items() if k != "value"},
                             f"{kind}_fingerprint": checkpoint.file_hash(checkpoint.resolve(run, kind)),
                             "pnp_std_scale": None if kind != "pnp" or models.pnp_std_scale is None
                             else [float(v) for v in models.pnp_std_scale],
                             "tables": [t.name for t in train_tables], "heldout": [t.name for t in held_tables],
                             "target": f"the lookahead rollout (5 greedy pushes of 8 candidates + geodesic leaf) under "
                                       f"the {kind} model at a hidden value from the prior"}}
        nets[kind] = value_lib.from_params(vcfg, params, info)
        heldout = {k: np.concatenate([h[k] for h in held]) for k in held[0]}
        metrics[kind] = {"heldout": calibrate(nets[kind], heldout), "train": calibrate(nets[kind], data),
                         "per_heldout_table": {t.name: calibrate(nets[kind], h) for t, h in zip(held_tables, held)},
                         "loss_per_100_steps": losses, "data_s": round(t_data, 1), "total_s": round(time.time() - t0, 1),
                         "fingerprint": nets[kind].fingerprint, "examples": int(len(data["target"]))}
        m = metrics[kind]["heldout"]
        log(f"{kind} value: held-out RMSE {m['network']['rmse']:.0f} against the mean of {cfg.heldout_rollouts} "
            f"rollouts (one rollout {m.get('one_rollout', {}).get('rmse', float('nan')):.0f}, the geodesic heuristic "
            f"{m['heuristic']['rmse']:.0f}), R^2 {m['network']['r2']:.3f}")
    for kind, net in nets.items():
        value_lib.save_value(outs[kind], net)
    with open(os.path.join(os.path.dirname(outs["pnp"]), "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=1)
    return {"out": outs, "fingerprint": {k: n.fingerprint for k, n in nets.items()},
            "heldout": {k: m["heldout"] for k, m in metrics.items()}}

