"""Prediction error versus number of context pushes (the paper's Fig. "latentincrease").

For each held-out object the valid pushes are shuffled (seeded); the first `max_context` are the
context pool and the rest are targets. For n = 0..max_context the models see the first n context
pushes and predict every target push:

  pnp_sample  PNP with z ~ q(z | x, D_n) (`latent_samples` draws; error averaged over draws,
              NLL of the Monte-Carlo mixture), as the planner uses it.
  pnp_mean    PNP with z at the mean of q(z | x, D_n).
  true_com    the supervised model p(o | a, x, COM) given the true COM: the limit (no context).
              For an object family (a supervised model with `n_hidden` 4): given the true COM,
              friction and mass, "the true-hidden-values limit".
  pf          the supervised model under a particle belief over the COM: `particles` COMs uniform
              over the block footprint, importance-weighted by the likelihood of the n context
              pushes; prediction = weighted mixture. For a family the particles span COM, friction
              and mass (`sim.objects.hidden_prior_box`). (Self-contained and minimal; the project's
              generic particle belief will replace it.)
  pf<N>       the same with N particles, for each N in `more_particles`.

Metrics per target push, averaged per object, then mean and standard error over objects:
position error ||(dx, dy)_pred - (dx, dy)|| [mm] of the predictive mean, yaw error [deg] and the
negative log-likelihood of the outcome (dx, dy, dyaw) in raw units [nats].
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from npdpw.models import pnp as pnp_lib
from npdpw.models import supervised as sup_lib
from sim.objects import HIDDEN_FIELDS

CURVES = ("pnp_sample", "pnp_mean", "true_com", "pf")  # then pf<N> for ContextEvalConfig.more_particles


@dataclasses.dataclass(frozen=True)
class ContextEvalConfig:
    max_context: int = 20  # context pushes 0..max_context
    latent_samples: int = 16  # z draws per object for pnp_sample
    particles: int = 1000  # COM particles of the filter
    max_objects: int | None = None  # evaluate at most this many objects (None: all given)
    seed: int = 0
    goal_context: int = 10  # where the goal ratios are taken
    goal_ratio: float = 1.2  # the PNP's error at goal_context may be this many times the true_com limit
    more_particles: tuple[int, ...] = ()  # further filters, curves pf<N>

    def __post_init__(self):
        object.__setattr__(self, "more_particles", tuple(int(n) for n in self.more_particles))
        if self.max_context < 1 or self.latent_samples < 1 or self.particles < 1 or min(self.more_particles, default=1) < 1:
            raise ValueError("max_context, latent_samples and particles must be >= 1")
        if not self.goal_ratio > 0:
            raise ValueError(f"goal_ratio must be > 0, got {self.goal_ratio}")
        if self.max_objects is not None and self.max_objects < 1:
            raise ValueError("max_objects must be >= 1")
        if not 0 <= self.goal_context <= self.max_context:
            raise ValueError(f"goal_context must be in [0, max_context], got {self.goal_context}")


class EvalData(NamedTuple):
    """N objects, C context pushes and M target pushes each (raw units)."""

    history: jax.Array  # [N, C, 4] context pool rows (angle, dx, dy, dyaw); [N, C, 5] with offsets, [N, C, 6] and lengths
    actions: jax.Array  # [N, M, 1] target push angles; [N, M, 2] (angle, offset) with offsets; [N, M, 3] and lengths
    outcomes: jax.Array  # [N, M, 3] target outcomes
    target_mask: jax.Array  # [N, M] bool
    properties: jax.Array  # [N, P]
    coms: jax.Array  # [N, H] the hidden values: COM (H = 2) or COM, friction, mass (H = 4)


def prepare(ds, objects: np.ndarray, max_context: int, seed: int, max_objects: int | None = None,
            n_hidden: int = 2) -> EvalData:
    """Context pools and targets of `objects` of a `PushDataset` (see the module docstring).

    Objects with fewer than max_context + 1 valid pushes are left out. A dataset with contact
    offsets (`PushDataset.has_offsets`, issue 20) gives rows and actions with the offset after the
    angle, for models with ``action_dim`` 2; one with lengths too (issue 45) the length after the
    offset, for ``action_dim`` 3.
    """
    rng = np.random.default_rng([seed, 0xC0])
    rows, masks, keep = [], [], []
    k = ds.n_pushes
    if k < max_context + 1:
        raise ValueError(f"max_context={max_context} leaves no target push: the dataset has {k} pushes per object, use at most {k - 1}")
    for i in np.asarray(objects):
        idx = np.flatnonzero(ds.valid[i])
        if idx.size < max_context + 1:
            continue
        idx = rng.permutation(idx)
        order = np.concatenate([idx, np.zeros(k - idx.size, np.int64)])
        rows.append(order)
        masks.append(np.arange(k) < idx.size)
        keep.append(i)
        if max_objects is not None and len(keep) >= max_objects:
            break
    if not keep:
        raise ValueError(f"no object has more than {max_context} valid pushes")
    keep, order, valid = np.asarray(keep), np.stack(rows), np.stack(masks)
    angles = np.take_along_axis(ds.angles[keep], order, 1)[..., None]  # [N, K, 1]
    if getattr(ds, "has_offsets", False):  # (angle, offset)
        angles = np.concatenate([angles, np.take_along_axis(ds.offsets[keep], order, 1)[..., None]], -1)
    if getattr(ds, "has_lengths", False):  # (angle, offset, length), issue 45
        angles = np.concatenate([angles, np.take_along_axis(ds.lengths[keep], order, 1)[..., None]], -1)
    outcomes = np.take_along_axis(ds.outcomes[keep], order[..., None], 1)
    c = max_context
    f = lambda a: jnp.asarray(a, jnp.float32)
    return EvalData(
        history=f(np.concatenate([angles[:, :c], outcomes[:, :c]], -1)),
        actions=f(angles[:, c:]),
        outcomes=f(outcomes[:, c:]),
        target_mask=jnp.asarray(valid[:, c:]),
        properties=f(ds.properties[keep]),
        coms=f(ds.hidden(n_hidden)[keep]),
    )


def _errors(mean: jax.Array, outcome: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Position error [m] and |yaw error| [rad]: [..., 3] x [..., 3] -> [...], [...]."""
    d = mean - outcome
    return jnp.linalg.norm(d[..., :2], axis=-1), jnp.abs(d[..., 2])


def _per_object(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean over the last axis (targets [..., M]) where mask [N, M] (broadcast from the right)."""
    m = mask.astype(x.dtype)
    return jnp.sum(x * m, -1) / jnp.maximum(jnp.sum(m, -1), 1.0)


@functools.partial(jax.jit, static_argnames=("samples",))
def pnp_metrics(pnp: pnp_lib.PNPInference, data: EvalData, key: jax.Array, samples: int) -> dict[str, jax.Array]:
    """Per-object metrics of the PNP for every context size: {name: [C + 1, N]}."""
    n_obj, c = data.history.shape[:2]

    def at(n):
        mask = jnp.broadcast_to(jnp.arange(c) < n, (n_obj, c))
        q = pnp_lib.encode(pnp, data.history, mask, data.properties)
        eps = jax.random.normal(jax.random.fold_in(key, n), (n_obj, samples, q.mean.shape[-1]))
        z = jnp.concatenate([q.mean[:, None], q.mean[:, None] + q.std[:, None] * eps], axis=1)  # [N, 1+S, Z]
        context = (data.history, mask) if pnp.config.deterministic_path else None
        pred = pnp_lib.decode_targets(pnp, z, data.actions, data.properties, context)  # [N, 1+S, M, 3]
        o = data.outcomes[:, None]
        pos, yaw = _errors(pred.mean, o)  # [N, 1+S, M]
        logp = pred.log_prob(o)  # [N, 1+S, M]
        mixture = jax.nn.logsumexp(logp[:, 1:], axis=1) - math.log(samples)  # [N, M]
        tm = data.target_mask
        return {
            "pnp_mean/pos": _per_object(pos[:, 0], tm),
            "pnp_mean/yaw": _per_object(yaw[:, 0], tm),
            "pnp_mean/nll": _per_object(-logp[:, 0], tm),
            "pnp_sample/pos": _per_object(jnp.mean(pos[:, 1:], 1), tm),
            "pnp_sample/yaw": _per_object(jnp.mean(yaw[:, 1:], 1), tm),
            "pnp_sample/nll": _per_object(-mixture, tm),
        }

    return jax.lax.map(at, jnp.arange(c + 1))


@jax.jit
def true_com_metrics(sup: sup_lib.SupervisedInference, data: EvalData) -> dict[str, jax.Array]:
    """Per-object metrics of the supervised model given the true COM: {name: [N]}."""
    pred = sup_lib.predict(sup, data.coms[:, None], data.actions, data.properties[:, None])  # [N, M, 3]
    pos, yaw = _errors(pred.mean, data.outcomes)
    tm = data.target_mask
    return {
        "true_com/pos": _per_object(pos, tm),
        "true_com/yaw": _per_object(yaw, tm),
        "true_com/nll": _per_object(-pred.log_prob(data.outcomes), tm),
    }


def uniform_particles(seed: int, half_extent: np.ndarray, n: int) -> jax.Array:
    """COM particles uniform over each footprint: half_extent [N, 2] -> [N, n, 2] (numpy RNG)."""
    half_extent = np.asarray(half_extent, np.float32)
    u = np.random.default_rng([seed, 0xF1]).uniform(-1.0, 1.0, (half_extent.shape[0], n, 2))
    return jnp.asarray(u * half_extent[:, None, :], jnp.float32)


def prior_particles(seed: int, data: EvalData, n: int, sim_cfg) -> jax.Array:
    """Particles [N, n, H] from each object's uniform prior: the COM in its footprint (H = 2,
    `uniform_particles`), or for a family COM, friction and mass (`sim.objects.hidden_prior_box`;
    for the shape family the COM uniform over the footprint's material, `sim.shapes.hidden_prior`)."""
    if sim_cfg is not None and sim_cfg.shapes is not None:  # a shape: the COM over its material
        from sim.shapes import hidden_prior

        props = np.asarray(data.properties, np.float64)
        rng = np.random.default_rng([seed, 0xF3])
        parts = np.stack([hidden_prior(sim_cfg, p, rng, n) for p in props])
        return jnp.asarray(parts if data.coms.shape[-1] == 4 else parts[..., :2], jnp.float32)
    if sim_cfg is None or sim_cfg.family is None or data.coms.shape[-1] == 2:
        return uniform_particles(seed, footprint(data), n)
    from sim.objects import hidden_prior_box

    props = np.asarray(data.properties, np.float64)
    lo, hi = (np.stack(v) for v in zip(*(hidden_prior_box(sim_cfg, p) for p in props)))
    u = np.random.default_rng([seed, 0xF2]).uniform(0.0, 1.0, (props.shape[0], n, lo.shape[1]))
    return jnp.asarray(lo[:, None] + (hi - lo)[:, None] * u, jnp.float32)


@jax.jit
def particle_filter_metrics(
    sup: sup_lib.SupervisedInference, data: EvalData, particles: jax.Array
) -> dict[str, jax.Array]:
    """Per-object metrics of the supervised model under an importance-weighted particle belief.

    particles: [N, P, H] prior samples of the hidden values. Returns {name: [C + 1, N]}.
    """

    def one(args):
        history, actions, outcomes, tm, props, parts = args
        # log p(o_t | a_t, com_i) of each context push: [P, C]; log weights after n pushes: [C + 1, P].
        a = sup.config.action_dim
        ctx = sup_lib.predict(sup, parts[:, None], history[None, :, :a], props).log_prob(history[None, :, a:])
        logw = jnp.concatenate([jnp.zeros((1, parts.shape[0])), jnp.cumsum(ctx, axis=1).T], axis=0)
        logw = jax.nn.log_softmax(logw, axis=-1)  # [C + 1, P]
        pred = sup_lib.predict(sup, parts[:, None], actions[None], props)  # [P, M, 3]
        w = jnp.exp(logw)
        mean = jnp.einsum("np,pmd->nmd", w, pred.mean)  # mixture mean [C + 1, M, 3]
        pos, yaw = _errors(mean, outcomes[None])
        logp = pred.log_prob(outcomes[None])  # [P, M]
        nll = -jax.nn.logsumexp(logw[:, :, None] + logp[None], axis=1)  # [C + 1, M]
        return {"pf/pos": _per_object(pos, tm[None]), "pf/yaw": _per_object(yaw, tm[None]), "pf/nll": _per_object(nll, tm[None])}

    out = jax.lax.map(one, (data.history, data.actions, data.outcomes, data.target_mask, data.properties, particles))
    return {k: v.T for k, v in out.items()}  # [N, C + 1] -> [C + 1, N]


def _summary(x: np.ndarray, scale: float) -> tuple[list[float], list[float]]:
    """Mean and standard error over objects (last axis) of [..., N]."""
    x = np.asarray(x, np.float64) * scale
    n = x.shape[-1]
    se = x.std(-1, ddof=1) / math.sqrt(n) if n > 1 else np.zeros(x.shape[:-1])
    return np.round(x.mean(-1), 6).tolist(), np.round(se, 6).tolist()


def footprint(data: EvalData, fallback: np.ndarray | None = None) -> jax.Array:
    """Half extents (hx, hy) [N, 2] of each block: properties[:, :2] (PushDataset's x), else fallback."""
    if data.properties.shape[-1] >= 2:
        return data.properties[:, :2]
    if fallback is None:
        raise ValueError("properties have no half extents; pass the COM prior's half extents")
    return jnp.broadcast_to(jnp.asarray(fallback, jnp.float32), (data.properties.shape[0], 2))


def evaluate_context(
    pnp: pnp_lib.PNPInference,
    sup: sup_lib.SupervisedInference | None,
    ds,
    objects: np.ndarray,
    cfg: ContextEvalConfig = ContextEvalConfig(),
    sim_cfg=None,
) -> dict[str, Any]:
    """All curves for `objects` of `ds`; a JSON-able dict (see the module docstring).

    `sim_cfg`: the training data's `SimConfig`; a family's gives the particles' friction and mass
    prior (None: the COM only)."""
    n_hidden = sup.config.n_hidden if sup is not None else 2
    data = prepare(ds, objects, cfg.max_context, cfg.seed, cfg.max_objects, n_hidden)
    n_obj, c = data.history.shape[:2]
    key = jax.random.key(cfg.seed)
    raw = {k: np.asarray(v) for k, v in pnp_metrics(pnp, data, jax.random.fold_in(key, 1), cfg.latent_samples).items()}
    if sup is not None:
        tc = {k: np.asarray(v) for k, v in true_com_metrics(sup, data).items()}
        raw.update({k: np.broadcast_to(v, (c + 1, n_obj)) for k, v in tc.items()})
        for n in (cfg.particles, *cfg.more_particles):
            parts = prior_particles(cfg.seed, data, n, sim_cfg)
            name = "pf" if n == cfg.particles else f"pf{n}"
            out = particle_filter_metrics(sup, data, parts)
            raw.update({f"{name}/{k.split('/')[1]}": np.asarray(v) for k, v in out.items()})
    curves: dict[str, dict[str, list[float]]] = {}
    for name in (*CURVES, *(f"pf{n}" for n in cfg.more_particles if n != cfg.particles)):
        if f"{name}/pos" not in raw:
            continue
        pos, pos_se = _summary(raw[f"{name}/pos"], 1000.0)
        yaw, yaw_se = _summary(raw[f"{name}/yaw"], 180.0 / math.pi)
        nll, nll_se = _summary(raw[f"{name}/nll"], 1.0)
        curves[name] = {
            "pos_error_mm": pos, "pos_error_se_mm": pos_se,
            "yaw_error_deg": yaw, "yaw_error_se_deg": yaw_se,
            "nll": nll, "nll_se": nll_se,
        }
    g = cfg.goal_context
    goal = {}
    for name in ("pnp_mean", "pnp_sample"):
        err = curves[name]["pos_error_mm"]
        entry = {"ratio_to_own_0": round(err[g] / err[0], 4) if err[0] > 0 else None}
        if "true_com" in curves:
            entry["ratio_to_true_com"] = round(err[g] / curves["true_com"]["pos_error_mm"][g], 4)
            entry["met"] = bool(entry["ratio_to_true_com"] <= cfg.goal_ratio and (entry["ratio_to_own_0"] or 9) <= 0.6)
        goal[name] = entry
    return {
        "context": list(range(c + 1)),
        "n_objects": int(n_obj),
        "n_targets": int(np.asarray(data.target_mask).sum()),
        "hidden": list(HIDDEN_FIELDS[:n_hidden]),
        "config": dataclasses.asdict(cfg),
        "curves": curves,
        "goal": {"context": g, "criteria": f"error <= {cfg.goal_ratio:g} x true_com and <= 0.6 x own 0-context error",
                 **goal},
    }


def plot_context(results: dict[str, Any], path: str, title: str | None = None) -> str:
    """Position error and NLL versus context pushes, with standard-error bars, to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    x = np.asarray(results["context"])
    style = {
        "pnp_sample": ("PNP, z ~ q(z|D_t)", "C0", "o"),
        "pnp_mean": ("PNP, z = mean", "C1", "s"),
        "pf": (f"supervised + particle filter ({results['config']['particles']})", "C2", "^"),
        "true_com": ("supervised, true " + ("COM" if len(results.get("hidden", "xy")) == 2 else "COM, friction, mass")
                     + " (limit)", "k", None),
    }
    for i, n in enumerate(results["config"].get("more_particles") or ()):
        style.setdefault(f"pf{n}", (f"supervised + particle filter ({n})", f"C{3 + i}", "v"))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, (metric, se, label) in zip(
        axes, [("pos_error_mm", "pos_error_se_mm", "position error [mm]"), ("nll", "nll_se", "NLL [nats]")]
    ):
        for name, curve in results["curves"].items():
            text, color, marker = style[name]
            y, e = np.asarray(curve[metric]), np.asarray(curve[se])
            if name == "true_com":
                ax.axhline(y[0], color=color, ls="--", label=text)
                ax.axhspan(y[0] - e[0], y[0] + e[0], color=color, alpha=0.1)
            else:
                ax.errorbar(x, y, yerr=e, color=color, marker=marker, ms=3, capsize=2, label=text)
        ax.set_xlabel("context pushes")
        ax.set_ylabel(label)
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    axes[1].set_yscale("symlog", linthresh=10.0)  # z = mean has a huge NLL for short histories
    axes[0].legend(fontsize=8)
    fig.suptitle(title or f"prediction error vs context pushes ({results['n_objects']} held-out objects)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
