"""Does resampling with jitter help PFT-DPW's particle filter? Filter accuracy on held-out pushes.

For the held-out objects of a training run, run the sequential COM filter of PFT-DPW
(`npdpw.pushing.pft_model`, the supervised model as likelihood, particles under 1e-9 switched off)
over each object's first pushes, with and without systematic resampling plus Gaussian jitter
(ESS below half the particles), and report after 1, 3, 5 and 10 pushes:
  * the COM error of the posterior mean [mm],
  * the error of the predicted next push (posterior-weighted mean outcome) [mm],
  * the number of active particles.

  .venv/bin/python benchmarks/bench_resampling.py                  # 10/30/100 particles, 3 filters
  .venv/bin/python benchmarks/bench_resampling.py --particles 30 --objects 50 --json
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from npdpw import pushing  # noqa: E402
from npdpw.models import supervised as sup_lib  # noqa: E402
from npdpw.search import ParticleFilterConfig  # noqa: E402
from npdpw.search import particles as pf  # noqa: E402
from npdpw.models.checkpoint import load_run_split  # noqa: E402
from sim.dataset import load_dataset  # noqa: E402
from sim.push import compose  # noqa: E402
from sim.tables import open_table  # noqa: E402

FILTERS = {
    "off (paper)": ParticleFilterConfig(),
    "resample, jitter 1 mm": ParticleFilterConfig(resample=True, jitter_scale=(0, 0, 0, 0.001, 0.001)),
    "resample, jitter 3 mm": ParticleFilterConfig(resample=True, jitter_scale=(0, 0, 0, 0.003, 0.003)),
}
REPORT_AT = (1, 3, 5, 10)


def run_filter(sup, model, fcfg, key, n_particles, com_range, angles, outcomes):
    """One object: angles [K], outcomes [K, 3] -> per step (com [K, 2], predicted next outcome [K, 3], active [K])."""
    k_init, key = jax.random.split(key)
    coms = pushing.uniform_coms(k_init, n_particles, com_range)
    belief = pf.init(pushing.particle_states(jnp.zeros(3), coms))

    def body(carry, x):
        belief, pose = carry
        k, angle, outcome, next_angle = x
        new = compose(pose, outcome)
        belief = pf.update(sup, k, belief, (angle + pose[2])[None], new, model=model, config=fcfg)
        w = pf.weights(belief)
        pred = sup_lib.predict(sup, belief.particles[:, 3:], next_angle[None, None]).mean  # [P, 3]
        return (belief, new), (pf.mean(belief)[3:], jnp.einsum("p,pk->k", w, pred), pf.num_active(belief))

    keys = jax.random.split(key, angles.shape[0])
    next_angles = jnp.concatenate([angles[1:], angles[-1:]])
    _, out = jax.lax.scan(body, (belief, jnp.zeros(3)), (keys, angles, outcomes, next_angles))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", default="checkpoints/default", help="training run (default: the shipped checkpoints)")
    p.add_argument("--particles", nargs="+", type=int, default=[10, 30, 100], help="particle counts (default: 10 30 100)")
    p.add_argument("--objects", type=int, default=149, help="held-out objects (default: all 149)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the results as JSON on the last line")
    args = p.parse_args(argv)

    models = pushing.load_models(args.run)
    data_cfg, _, val = load_run_split(args.run)
    ds = load_dataset(os.path.join(args.run, data_cfg.get("path") or "pushes.npz"))
    k = max(REPORT_AT) + 1
    objs = [o for o in val if ds.valid[o, :k].all()][: args.objects]
    angles = jnp.asarray(ds.angles[objs, :k])
    outcomes = jnp.asarray(ds.outcomes[objs, :k])
    coms = np.asarray(ds.coms[objs])
    problem = pushing.PushProblem(open_table(), models.sim.com_range)
    model = pushing.pft_model(problem)
    results = []
    print(f"{len(objs)} held-out objects; errors in mm after n pushes ({', '.join(map(str, REPORT_AT))})")
    print("| particles | filter | COM error | next-push error | active particles |")
    print("|---|---|---|---|---|")
    for n in args.particles:
        for name, fcfg in FILTERS.items():
            fn = jax.jit(jax.vmap(lambda key, a, o: run_filter(models.sup, model, fcfg, key, n, problem.com_range, a, o)))
            keys = jax.random.split(jax.random.key(args.seed), len(objs))
            com_est, pred, active = (np.asarray(x) for x in fn(keys, angles, outcomes))
            com_err = 1e3 * np.linalg.norm(com_est - coms[:, None], axis=-1)  # [N, K]
            next_err = 1e3 * np.linalg.norm(pred[:, :-1, :2] - np.asarray(outcomes)[:, 1:, :2], axis=-1)  # [N, K-1]
            row = {
                "particles": n, "filter": name,
                "com_error_mm": [float(com_err[:, t - 1].mean()) for t in REPORT_AT],
                "next_push_error_mm": [float(next_err[:, t - 1].mean()) for t in REPORT_AT],
                "active": [float(active[:, t - 1].mean()) for t in REPORT_AT],
            }
            results.append(row)
            fmt = lambda xs: " / ".join(f"{x:.1f}" for x in xs)  # noqa: E731
            print(f"| {n} | {name} | {fmt(row['com_error_mm'])} | {fmt(row['next_push_error_mm'])} | {fmt(row['active'])} |",
                  flush=True)
    if args.json:
        print(json.dumps({"report_at": REPORT_AT, "objects": len(objs), "rows": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
