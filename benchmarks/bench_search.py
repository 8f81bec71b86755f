"""Speed of the DPW search: simulations per second at a time budget, and where the time goes.

  .venv/bin/python benchmarks/bench_search.py                    # batch 1 and the default batch
  .venv/bin/python benchmarks/bench_search.py --batch 1 8 16 64 --budget 1.0
  .venv/bin/python benchmarks/bench_search.py --numpy-model      # the tree's own overhead only
  .venv/bin/python benchmarks/bench_search.py --particles 100    # PFT-DPW, 100 particles
  .venv/bin/python benchmarks/bench_search.py --attention        # an NN-sized belief model
  .venv/bin/python benchmarks/bench_search.py --profile --batch 16   # cProfile, top 25

The trivial model: belief x [B, 1]; o = x + a + 0.1 * noise; r = -|o|; value = 0. Its jitted call
still costs tens to hundreds of microseconds on this CPU (dispatch plus JAX's threefry PRNG), so
at batch 1 sims/s measures mostly that call, at larger batches mostly the Python tree.
``--numpy-model`` swaps the jitted call for numpy code with the same outputs, so "Python tree"
is what the search itself costs per simulation. Each line prints the Python-tree time per
simulation (elapsed minus time inside model calls) and the mean model-call time.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from npdpw.search import (
    DPWConfig,
    DPWPlanner,
    ParticleBeliefModel,
    ParticleModel,
    Transition,
    particles,
)


class TrivialModel:
    def step(self, params, key, belief, action, depth=None):
        x = belief["x"]
        o = x + action + 0.1 * jax.random.uniform(key, x.shape, x.dtype, -1.0, 1.0)
        r = -jnp.abs(o[:, 0])
        return Transition(o, r, {"x": o}, jnp.zeros(r.shape, bool), jnp.zeros_like(r))

    def sample_actions(self, params, key, belief, num):
        b = belief["x"].shape[0]
        return jax.random.uniform(key, (b, num, 1), belief["x"].dtype, -1.0, 1.0)


class AttentionModel:
    """A stand-in for the NN belief (NPT-DPW): the belief is a history of H pushes; each step
    encodes it (an MLP and 2 self-attention layers, 128 wide, as NOTES.md's overhead table),
    samples a latent, decodes an outcome and appends (action, outcome) to the history."""

    H, W, Z = 16, 128, 5

    @classmethod
    def init_params(cls, seed: int = 0):
        rng = np.random.default_rng(seed)
        w = lambda *shape: (rng.normal(size=shape) / np.sqrt(shape[0])).astype(np.float32)
        return {"embed": w(4, cls.W), "attn": [(w(cls.W, cls.W), w(cls.W, cls.W), w(cls.W, cls.W))
                                              for _ in range(2)],
                "latent": w(cls.W, 2 * cls.Z), "dec1": w(cls.Z + 1, cls.W),
                "dec2": w(cls.W, cls.W), "out": w(cls.W, 6)}

    def step(self, params, key, belief, action, depth=None):
        hist, count = belief["history"], belief["count"]  # [B, H, 4], [B]
        mask = jnp.arange(self.H)[None, :] < count[:, None]  # [B, H]
        x = jax.nn.relu(hist @ params["embed"])
        for wq, wk, wv in params["attn"]:
            att = jnp.einsum("bhw,bgw->bhg", x @ wq, x @ wk) / np.sqrt(self.W)
            att = jax.nn.softmax(jnp.where(mask[:, None, :], att, -1e9), axis=-1)
            x = x + jnp.einsum("bhg,bgw->bhw", att, x @ wv)
        pooled = jnp.sum(x * mask[..., None], 1) / jnp.maximum(count[:, None], 1)
        mu, logstd = jnp.split(pooled @ params["latent"], 2, axis=-1)
        k1, k2 = jax.random.split(key)
        z = mu + jnp.exp(logstd) * jax.random.normal(k1, mu.shape)
        y = jax.nn.relu(jnp.concatenate([z, action], -1) @ params["dec1"])
        y = jax.nn.relu(y @ params["dec2"]) @ params["out"]
        obs = y[:, :3] + jnp.exp(y[:, 3:]) * jax.random.normal(k2, y[:, :3].shape)
        row = jnp.concatenate([action, obs], -1)  # [B, 4]
        slot = jnp.minimum(count, self.H - 1)
        new_hist = jnp.where((jnp.arange(self.H)[None, :] == slot[:, None])[..., None],
                             row[:, None, :], hist)
        reward = -10.0 * jnp.linalg.norm(obs[:, :2], axis=-1)
        zeros = jnp.zeros_like(reward)
        return Transition(obs, reward, {"history": new_hist, "count": count + 1},
                          zeros.astype(bool), zeros)

    def sample_actions(self, params, key, belief, num):
        b = belief["count"].shape[0]
        return jax.random.uniform(key, (b, num, 1), jnp.float32, 0.0, 2 * np.pi)


def particle_model(rollout_depth: int) -> ParticleBeliefModel:
    """PFT-DPW on a 1-D random walk (s' = s + a + noise, o = s' + noise, r = -|s'|)."""

    def generate(params, key, s, a):
        k1, k2 = jax.random.split(key)
        s2 = s + a + 0.1 * jax.random.normal(k1, s.shape)
        return s2, s2 + 0.1 * jax.random.normal(k2, s.shape)

    model = ParticleModel(
        generate=generate,
        log_likelihood=lambda p, s, a, s2, o: jnp.sum(-0.5 * ((o - s2) / 0.1) ** 2),
        reward=lambda p, s, a, s2: -jnp.sum(jnp.abs(s2)),
        sample_action=lambda p, k, b: jax.random.uniform(k, (1,), minval=-1.0, maxval=1.0),
    )
    return ParticleBeliefModel(model, rollout_depth=rollout_depth)


def install_numpy_model(planner: DPWPlanner, seed: int = 0) -> None:
    """Replace the planner's jitted calls by numpy ones (same outputs as TrivialModel): what is
    left of the time is the search's own Python overhead."""
    rng = np.random.default_rng(seed)
    num = planner.config.num_proposed_actions

    def expand(params, key, counter, leaves, actions, depths, treedef):
        x = leaves[0]
        o = (x + actions + 0.1 * rng.uniform(-1, 1, x.shape)).astype(np.float32)
        r = -np.abs(o[:, 0])
        pool = rng.uniform(-1, 1, (x.shape[0], num, 1)).astype(np.float32)
        scalars = np.stack([r, np.zeros_like(r), np.zeros_like(r)])
        return o, scalars, pool, o

    def propose(params, key, counter, leaves, treedef):
        return rng.uniform(-1, 1, (leaves[0].shape[0], num, 1)).astype(np.float32)

    planner._expand, planner._propose = expand, propose


def run(batch: int, budget: float, depth: int, repeats: int, profile: bool = False,
        key_impl: str | None = None, numpy_model: bool = False, num_particles: int = 0,
        rollout_depth: int = 0, attention: bool = False, **overrides) -> float:
    cfg = DPWConfig(num_simulations=None, time_budget=budget, batch_size=batch, max_depth=depth,
                    **overrides)
    params = None
    if num_particles:
        planner = DPWPlanner(particle_model(rollout_depth), cfg)
        rng = np.random.default_rng(0)
        belief = particles.init(rng.normal(0.7, 0.1, (num_particles, 1)).astype(np.float32))
    elif attention:
        planner = DPWPlanner(AttentionModel(), cfg)
        params = AttentionModel.init_params()
        belief = {"history": np.zeros((AttentionModel.H, 4), np.float32), "count": np.int32(3)}
    else:
        planner = DPWPlanner(TrivialModel(), cfg)
        belief = {"x": np.full((1,), 0.7, np.float32)}
    if numpy_model:
        install_numpy_model(planner)
    else:
        planner.compile(params, belief, jax.random.key(0, impl=key_impl))
    planner.plan(params, jax.random.key(0, impl=key_impl), belief)  # warm caches
    rates = []
    prof = cProfile.Profile() if profile else None
    for i in range(repeats):
        if prof:
            prof.enable()
        res = planner.plan(params, jax.random.key(i + 1, impl=key_impl), belief)
        if prof:
            prof.disable()
        rates.append(res.num_simulations / res.elapsed)
        tree_us = (res.elapsed - res.model_time) / res.num_simulations * 1e6
        call_us = res.model_time / max(res.num_model_calls, 1) * 1e6
        print(f"batch {batch:3d}: {res.num_simulations:6d} sims in {res.elapsed:.3f} s "
              f"= {rates[-1]:7.0f} sims/s | Python tree {tree_us:5.1f} us/sim, "
              f"{res.num_model_calls} model calls of {call_us:5.0f} us | tree "
              f"{res.num_belief_nodes}/{res.num_action_nodes} nodes, best a={res.action[0]:+.3f}")
    if prof:
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
    return float(np.median(rates))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, DPWConfig().batch_size])
    ap.add_argument("--budget", type=float, default=1.0, help="seconds per plan")
    ap.add_argument("--depth", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--k-action", type=float, default=10.0)
    ap.add_argument("--k-observation", type=float, default=10.0)
    ap.add_argument("--key-impl", default=None, help="jax PRNG impl, e.g. rbg")
    ap.add_argument("--numpy-model", action="store_true",
                    help="replace the jitted model by numpy: measures the tree's own overhead")
    ap.add_argument("--particles", type=int, default=0,
                    help="benchmark PFT-DPW with this many particles instead of the trivial model")
    ap.add_argument("--rollout-depth", type=int, default=0, help="with --particles")
    ap.add_argument("--attention", action="store_true",
                    help="benchmark an NN-sized belief model (attention encoder + MLP decoder)")
    ap.add_argument("--profile", action="store_true")
    args = ap.parse_args()
    print(f"jax {jax.__version__}, devices {jax.devices()}")
    med = {}
    for b in args.batch:
        med[b] = run(b, args.budget, args.depth, args.repeats, args.profile, args.key_impl,
                     args.numpy_model, args.particles, args.rollout_depth, args.attention,
                     k_action=args.k_action, k_observation=args.k_observation)
    print("median sims/s:", {b: round(v) for b, v in med.items()})
    if 1 in med:
        print("speed-up over batch 1:", {b: round(v / med[1], 1) for b, v in med.items()})


if __name__ == "__main__":
    t = time.perf_counter()
    main()
    print(f"total {time.perf_counter() - t:.1f} s")
