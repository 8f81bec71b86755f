"""A small decoder for NPT-DPW's rollouts, distilled from the PNP's (issue 37): `RolloutDecoderNet`.

The lookahead search's rollout scores 8 candidate pushes through the PNP decoder at each of its
5 pushes: 40 decoder calls per simulation, most of an NPT-DPW expansion's matmuls. The PNP's
decoder is an MLP of 3 hidden layers of 96 over (z, the push's angle features, the object's
property input). This module fits a narrower MLP (by default 2 hidden layers of 64, a quarter of
the multiply-adds) to the same inputs and outputs, the normalised outcome mean and sd, and
`decode_targets` runs it in place of the PNP's decoder, with the PNP's own input features,
output scaling and closed-loop sd factor. Only the rollout reads it
(``--search rollout_model=distilled``): the tree's outcomes and beliefs stay the PNP's.

Training (`train_distilled`, ``python train.py --preset rollout_decoder``) needs no simulator:
inputs are drawn as the rollout meets them, z from the prior N(0, I) (half of each batch) and
from q(z | h) of pushes of the run's own dataset (contexts of 0-10 pushes), angles uniform;
targets are the PNP's decoder outputs at the same inputs. Loss: squared error of the mean plus
squared error of the log sd, in normalised units, optax Adam with cosine decay.

The network is applied as pure jax over numpy constants (`npdpw.models.value.apply_layers`), and
it is frozen and hashable by its weights' fingerprint, so it sits in the frozen
`npdpw.pushing.PushProblem` like the leaf value network. Checkpoint: ``rollout_decoder/pnp.npz``
of a run folder (`npdpw.models.checkpoint` format, no pickle) with ``metrics.json`` beside it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from npdpw.models import checkpoint
from npdpw.models import pnp as pnp_lib
from npdpw.models import value as value_lib

KIND = "rollout_decoder"


@dataclasses.dataclass(frozen=True)
class DistilledConfig:
    """Architecture of the distilled rollout decoder (JSON beside the checkpoint).

    Attributes:
      hidden: widths of the hidden layers.
      input_dim: the PNP decoder's input size (Z + angle features + property input).
      min_outcome_std: the floor of the sd in normalised units (the PNP's).
    """

    hidden: tuple[int, ...] = (64, 64)
    input_dim: int = 10
    min_outcome_std: float = 0.01

    def __post_init__(self):
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"DistilledConfig.hidden must be widths >= 1, got {self.hidden!r}")
        if not (isinstance(self.input_dim, int) and self.input_dim >= 1):
            raise ValueError(f"DistilledConfig.input_dim must be an int >= 1, got {self.input_dim!r}")

    @property
    def sizes(self) -> list[int]:
        return [self.input_dim, *self.hidden, 2 * pnp_lib.OUTCOME_DIM]


@dataclasses.dataclass(frozen=True, eq=False)
class RolloutDecoderNet(value_lib.FrozenMLP):
    """A trained distilled decoder (`npdpw.models.value.FrozenMLP` of a `DistilledConfig`)."""

    def normalised(self, inputs: jax.Array) -> pnp_lib.Gaussian:
        """The PNP decoder's input rows [..., input_dim] -> Gaussian over normalised outcomes [..., 3]."""
        mean, raw = jnp.split(value_lib.apply_layers(self.kernels, self.biases, inputs), 2, axis=-1)
        return pnp_lib.Gaussian(mean, self.config.min_outcome_std + jax.nn.softplus(raw))


def check_teacher(pnp: pnp_lib.PNPInference, where: str = "the PNP") -> None:
    """ValueError where a PNP has no decoder of the kind distilled here (a deterministic path)."""
    if pnp.config.deterministic_path:
        raise ValueError(f"{where} has a deterministic path; the distilled rollout decoder reads z, the push and x only")


def decoder_inputs(pnp: pnp_lib.PNPInference, z: jax.Array, actions: jax.Array,
                   properties: jax.Array | None = None) -> jax.Array:
    """What the PNP's decoder MLP reads, as `npdpw.models.pnp.decode_targets` builds it: latents
    z [B, S, Z], relative actions [B, M, A], properties [B, P] or None -> [B, S, M, input_dim]."""
    stats, model = pnp.config.stats, pnp.model()
    (B, S, _), M = z.shape, actions.shape[1]
    props = model.property_input(pnp_lib.default_properties(stats, properties, (B,)))
    act = pnp_lib.action_features(stats, jnp.asarray(actions, jnp.float32))
    return jnp.concatenate([jnp.broadcast_to(z[:, :, None], (B, S, M, z.shape[-1])),
                            jnp.broadcast_to(act[:, None], (B, S, M, act.shape[-1])),
                            jnp.broadcast_to(props[:, None, None], (B, S, M, props.shape[-1]))], axis=-1)


def decode_targets(net: RolloutDecoderNet, pnp: pnp_lib.PNPInference, z: jax.Array, actions: jax.Array,
                   properties: jax.Array | None = None) -> pnp_lib.Gaussian:
    """`npdpw.models.pnp.decode_targets` with ``net`` in place of the PNP's decoder MLP: z [B, S, Z],
    actions [B, M, A], properties [B, P] or None -> Gaussian(mean [B, S, M, 3], std [B, S, M, 3]) in
    raw units, the sd times ``pnp.std_scale`` where set."""
    g = pnp_lib.denormalize_outcome(pnp.config.stats, net.normalised(decoder_inputs(pnp, z, actions, properties)))
    if pnp.std_scale is not None:
        g = pnp_lib.Gaussian(g.mean, g.std * pnp_lib.float32_constant(pnp.std_scale))
    return g


def mismatch(net: RolloutDecoderNet, pnp: pnp_lib.PNPInference, run: str | os.PathLike) -> str | None:
    """Why ``net`` cannot stand in for the decoder of the PNP ``pnp`` of run folder ``run``: a
    deterministic path, another input width, or another PNP file than it was distilled from
    (its header's ``pnp_fingerprint``); None where it can."""
    if pnp.config.deterministic_path:
        return "the run's PNP has a deterministic path"
    width = int(pnp.model().decoder.layers[0].in_features)
    if net.config.input_dim != width:
        return f"its input is {net.config.input_dim} wide, the PNP decoder's {width}"
    recorded = net.info.get("training", {}).get("pnp_fingerprint")
    actual = checkpoint.file_hash(checkpoint.resolve(run, "pnp"))
    if recorded != actual:
        return f"rollout_decoder/pnp.npz was distilled from another PNP ({recorded}, the run's is {actual})"
    return None


def from_params(config: DistilledConfig, params, info: dict | None = None) -> RolloutDecoderNet:
    kernels, biases = value_lib.weight_lists(params)
    return RolloutDecoderNet(config, kernels, biases, value_lib.weights_fingerprint(kernels, biases), dict(info or {}))


def save_distilled(path: str | os.PathLike, net: RolloutDecoderNet) -> None:
    """Write ``net`` to a checkpoint file (`npdpw.models.checkpoint`, kind "rollout_decoder")."""
    value_lib.save_mlp(path, KIND, net.config, net.kernels, net.biases, net.info)


def load_distilled(path: str | os.PathLike) -> RolloutDecoderNet:
    """Load from a checkpoint file. Raises `npdpw.models.checkpoint.CheckpointError`."""
    return from_params(*value_lib.load_mlp(path, KIND, DistilledConfig))


def distilled_path(run: str | os.PathLike) -> str:
    """Where a run folder keeps its distilled rollout decoder."""
    return os.path.join(os.fspath(run), KIND, "pnp.npz")


# ----------------------------------------------------------------------------------------------
# Distillation.


@dataclasses.dataclass(frozen=True)
class DistillTrainConfig:
    """What `train_distilled` fits (recorded in the checkpoint's header).

    Attributes:
      hidden: the student's hidden widths.
      steps, batch_size, learning_rate: the optax Adam fit (cosine decay), fresh inputs each step.
      prior_fraction: the share of each batch whose z is drawn from N(0, I); the rest from
        q(z | h) of the run's dataset (``pool`` contexts of 0 to ``max_context`` pushes).
      heldout: examples of the held-out check (other keys, other dataset objects' contexts).
    """

    hidden: tuple[int, ...] = (64, 64)
    steps: int = 8000
    batch_size: int = 4096
    learning_rate: float = 3e-3
    seed: int = 0
    prior_fraction: float = 0.5
    pool: int = 20000
    max_context: int = 10
    heldout: int = 50000


def latent_pool(pnp: pnp_lib.PNPInference, data: dict[str, np.ndarray], objects: np.ndarray, n: int,
                max_context: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(mean [n, Z], std [n, Z]) of q(z | h) over contexts of 0-``max_context`` first pushes of
    dataset objects ``objects`` (angles [N, T], outcomes [N, T, 3], valid [N, T])."""
    rng = np.random.default_rng(seed)
    rows = rng.choice(objects, n)
    k = rng.integers(0, max_context + 1, n)
    hist = np.asarray(pnp_lib.make_history(jnp.asarray(data["angles"][rows]), jnp.asarray(data["outcomes"][rows])))
    mask = (np.arange(hist.shape[1])[None] < k[:, None]) & data["valid"][rows]
    enc = jax.jit(lambda h, m: pnp_lib.encode(pnp, h, m))
    means, stds = [], []
    for i in range(0, n, 2000):
        q = enc(jnp.asarray(hist[i:i + 2000, :max_context]), jnp.asarray(mask[i:i + 2000, :max_context]))
        means.append(np.asarray(q.mean))
        stds.append(np.asarray(q.std))
    return np.concatenate(means), np.concatenate(stds)


def _examples(pnp, key, pool_mean, pool_std, n: int, prior_fraction: float):
    """(decoder inputs [n, F], teacher mean [n, 3], teacher log sd [n, 3]) in normalised units."""
    k_p, k_e, k_z, k_a = jax.random.split(key, 4)
    z_dim = pool_mean.shape[1]
    idx = jax.random.randint(k_p, (n,), 0, pool_mean.shape[0])
    from_q = pool_mean[idx] + pool_std[idx] * jax.random.normal(k_e, (n, z_dim))
    prior = jax.random.normal(k_z, (n, z_dim))
    z = jnp.where((jnp.arange(n) < int(round(prior_fraction * n)))[:, None], prior, from_q)
    angles = jax.random.uniform(k_a, (n, 1, 1), jnp.float32, -jnp.pi, jnp.pi)
    x = decoder_inputs(pnp, z[:, None], angles)[:, 0, 0]
    mean, raw = jnp.split(pnp.model().decoder(x), 2, axis=-1)
    std = pnp.config.min_outcome_std + jax.nn.softplus(raw)
    return x, mean, jnp.log(std)


def fit(pnp: pnp_lib.PNPInference, config: DistilledConfig, cfg: DistillTrainConfig, pool, progress: bool = True
        ) -> tuple[Any, list[float]]:
    """The student's params (optax Adam, cosine decay, fresh examples each step) and its loss per 100 steps."""
    import optax
    from flax import nnx
    from tqdm.auto import tqdm

    from npdpw.models.layers import MLP

    graphdef, params = nnx.split(MLP(config.sizes, rngs=nnx.Rngs(cfg.seed)), nnx.Param)
    opt = optax.adam(optax.cosine_decay_schedule(cfg.learning_rate, cfg.steps))
    opt_state = opt.init(params)
    pool_mean, pool_std = (jnp.asarray(a) for a in pool)
    s = config.min_outcome_std

    @jax.jit
    def step(params, opt_state, key):
        x, mean_t, log_std_t = _examples(pnp, key, pool_mean, pool_std, cfg.batch_size, cfg.prior_fraction)

        def loss_fn(p):
            mean, raw = jnp.split(nnx.merge(graphdef, p)(x), 2, axis=-1)
            return jnp.mean((mean - mean_t) ** 2) + jnp.mean((jnp.log(s + jax.nn.softplus(raw)) - log_std_t) ** 2)

        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    key = jax.random.key(cfg.seed)
    losses, run = [], []
    for i in tqdm(range(cfg.steps), desc="rollout decoder", disable=not progress, dynamic_ncols=True, mininterval=0.5):
        params, opt_state, loss = step(params, opt_state, jax.random.fold_in(key, i))
        run.append(loss)
        if (i + 1) % 100 == 0 or i + 1 == cfg.steps:
            losses.append(float(np.mean(jax.device_get(run))))
            run = []
    return params, losses


def heldout_metrics(net: RolloutDecoderNet, pnp: pnp_lib.PNPInference, pool, n: int, seed: int,
                    prior_fraction: float) -> dict[str, Any]:
    """How close the student is to the PNP's decoder on ``n`` fresh examples (other keys, other
    objects' contexts), in raw units: per outcome component the RMSE of the mean, the teacher's
    mean sd beside it (the error is small where it is a fraction of that), and the sd ratio."""
    key = jax.random.key(10_000 + seed)
    x, mean_t, log_std_t = jax.jit(lambda k: _examples(pnp, k, *(jnp.asarray(a) for a in pool), n, prior_fraction))(key)
    g_s = net.normalised(x)
    stats = pnp.config.stats
    t = pnp_lib.denormalize_outcome(stats, pnp_lib.Gaussian(mean_t, jnp.exp(log_std_t)))
    s = pnp_lib.denormalize_outcome(stats, g_s)
    names, unit = ("dx", "dy", "dyaw"), (1000.0, 1000.0, 180.0 / np.pi)
    out = {}
    for i, name in enumerate(names):
        err = np.asarray(s.mean[:, i] - t.mean[:, i]) * unit[i]
        ratio = np.asarray(s.std[:, i] / t.std[:, i])
        out[name] = {"mean_rmse": float(np.sqrt(np.mean(err ** 2))), "mean_abs_p95": float(np.percentile(np.abs(err), 95)),
                     "teacher_std": float(np.mean(np.asarray(t.std[:, i]) * unit[i])),
                     "std_ratio_median": float(np.median(ratio)), "std_ratio_p5_p95": [float(np.percentile(ratio, 5)),
                                                                                       float(np.percentile(ratio, 95))]}
    out["units"] = "mm, mm, deg"
    out["examples"] = int(n)
    return out


def train_distilled(run: str, cfg: DistillTrainConfig = DistillTrainConfig(), *, overwrite: bool = False,
                    progress: bool = True, log=print) -> dict[str, Any]:
    """Distil the PNP decoder of the run folder ``run`` into ``rollout_decoder/pnp.npz`` with
    ``metrics.json`` beside it. Refuses (OutputExistsError) to replace one unless ``overwrite``;
    ValueError for a run it does not apply to (a family, shapes, contact offsets, a deterministic
    path); nothing is written before the fit is done."""
    from npdpw.models.training import OutputExistsError
    from sim.config import SimConfig

    out = distilled_path(run)
    if os.path.exists(out) and not overwrite:
        raise OutputExistsError(f"{out} exists; pass --overwrite to replace it")
    data_cfg, _, _ = checkpoint.load_run_split(run)
    try:
        sim = SimConfig.from_dict(data_cfg["sim_config"]["sim"])
    except (KeyError, TypeError, ValueError) as e:
        raise checkpoint.CheckpointError(f"{run}: data_config.json has no readable sim config ({e})") from None
    pnp = pnp_lib.load_pnp(run)
    if sim.family is not None or sim.shapes is not None or pnp.config.action_dim != 1:
        raise ValueError(f"{run}: the distilled rollout decoder is for the single box with angle-only pushes "
                         "(checkpoints/default); this run has an object family, shapes or contact offsets")
    check_teacher(pnp, f"{run}'s PNP")
    data_file = os.path.join(run, "pushes.npz")
    if not os.path.isfile(data_file):
        raise ValueError(f"{run} has no pushes.npz: the latents are drawn from q(z | h) of the run's own pushes")
    with np.load(data_file, allow_pickle=False) as d:
        data = {k: np.asarray(d[k]) for k in ("angles", "outcomes", "valid")}
    n_obj = len(data["angles"])
    perm = np.random.default_rng(cfg.seed).permutation(n_obj)
    train_obj, held_obj = perm[: int(0.8 * n_obj)], perm[int(0.8 * n_obj):]
    t0 = time.time()
    pool = latent_pool(pnp, data, train_obj, cfg.pool, cfg.max_context, cfg.seed)
    held_pool = latent_pool(pnp, data, held_obj, max(cfg.pool // 4, 1), cfg.max_context, cfg.seed + 1)
    config = DistilledConfig(hidden=cfg.hidden, input_dim=int(pnp.model().decoder.layers[0].in_features),
                             min_outcome_std=float(pnp.config.min_outcome_std))
    params, losses = fit(pnp, config, cfg, pool, progress)
    info = {"training": {**dataclasses.asdict(cfg), "pnp_fingerprint": checkpoint.file_hash(checkpoint.resolve(run, "pnp")),
                         "teacher": "the run's PNP decoder (3 x 96 GELU), its normalised outputs"}}
    net = from_params(config, params, info)
    metrics = {"heldout": heldout_metrics(net, pnp, held_pool, cfg.heldout, cfg.seed, cfg.prior_fraction),
               "loss_per_100_steps": losses, "total_s": round(time.time() - t0, 1), "fingerprint": net.fingerprint,
               "multiply_adds": {"student": _macs(config.sizes),
                                 "teacher": _macs([l.in_features for l in pnp.model().decoder.layers]
                                                  + [pnp.model().decoder.layers[-1].out_features])}}
    h = metrics["heldout"]
    log(f"rollout decoder: held-out mean RMSE {h['dx']['mean_rmse']:.2f} / {h['dy']['mean_rmse']:.2f} mm, "
        f"{h['dyaw']['mean_rmse']:.2f} deg (the PNP's sd {h['dx']['teacher_std']:.1f} / {h['dy']['teacher_std']:.1f} mm, "
        f"{h['dyaw']['teacher_std']:.1f} deg); {metrics['multiply_adds']['student']} multiply-adds against "
        f"{metrics['multiply_adds']['teacher']}")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    save_distilled(out, net)
    with open(os.path.join(os.path.dirname(out), "metrics.json"), "w") as f:
        json.dump(metrics, f, indent=1)
    return {"out": out, "fingerprint": net.fingerprint, "heldout": metrics["heldout"]}


def _macs(sizes) -> int:
    return int(sum(a * b for a, b in zip(sizes[:-1], sizes[1:])))

