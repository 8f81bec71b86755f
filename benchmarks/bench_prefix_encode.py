"""Is the PNP encoder over a history's filled prefix the full-width encoder bit for bit, and how
much faster is it? (issue 29's dropped idea, docs/speed.md "What a model call spends its time on")

    python benchmarks/bench_prefix_encode.py                     # the default, offset and family PNPs
    python benchmarks/bench_prefix_encode.py --runs default --seeds 4

Exactness: for each run's PNP, histories of capacity 15 whose real rows fill at most w slots are
encoded at the full width and at width w (each width its own jitted call), over ``--seeds`` seeds x
batches 1, 2, 3, 4, 8, 16, 32, 64 (the search's prepare buckets, and 3); prints how many
batches differ in any bit, per w in 6-14. Speed (first run only): the full width against w = 8 at 16 and 64 nodes with 5 pushes each, best of 7 x 40 calls.
The machine should be quiet for the speed part.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

CAPACITY = 15  # the NPT-DPW agent's default: 10 real pushes + the tree's depth 5
# Batches of the exactness check: until issue 37 only 1, 2, 16 and 64, which hid that at 3-8
# nodes width 8 is not the full width bit for bit (npt_history, docs/speed.md).
BATCHES = (1, 2, 3, 4, 8, 16, 32, 64)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", nargs="+", default=["default", "offset", "box_family"],
                   help="checkpoint runs under checkpoints/ (default: default offset box_family)")
    p.add_argument("--seeds", type=int, default=12, help="random seeds of the exactness check (default: 12)")
    args = p.parse_args(argv)

    import jax
    import numpy as np

    from npdpw.models import pnp as pnp_lib
    from npdpw import pushing
    from npdpw.pushing.model_inputs import model_rows, split_params

    pushing.use_sync_dispatch()
    widths = range(6, CAPACITY)
    for run in args.runs:
        net, x = split_params(pushing.load_models(os.path.join("checkpoints", run)).pnp)

        def encoder(w=None):
            return jax.jit(lambda h, m: pnp_lib.encode(net, h[:, :w], m[:, :w], model_rows(x, h.shape[0])))

        full, cut = encoder(), {w: encoder(w) for w in widths}
        a = net.config.action_dim
        bad = {w: 0 for w in widths}
        total = 0
        for seed in range(args.seeds):
            rng = np.random.default_rng(seed)
            for b in BATCHES:
                hist = (rng.normal(size=(b, CAPACITY, a + 3)) * ([1.0] * a + [0.02, 0.02, 0.1])).astype(np.float32)
                total += 1
                for w in widths:
                    mask = np.arange(CAPACITY)[None] < rng.integers(0, w + 1, (b, 1))
                    h = hist * mask[..., None]
                    f, q = full(h, mask), cut[w](h, mask)
                    bad[w] += not (np.array_equal(np.asarray(q.mean), np.asarray(f.mean))
                                   and np.array_equal(np.asarray(q.std), np.asarray(f.std)))
        print(f"{run}: batches that differ from the full width, of {total}: "
              + ", ".join(f"w={w} {bad[w]}" for w in widths), flush=True)
        if run != args.runs[0]:
            continue
        for b in (16, 64):
            rng = np.random.default_rng(b)
            mask = np.arange(CAPACITY)[None] < np.full((b, 1), 5)
            h = (rng.normal(size=(b, CAPACITY, a + 3)) * 0.05).astype(np.float32) * mask[..., None]
            best = {}
            for name, fn in (("full", full), ("w=8", cut[8])):
                np.asarray(fn(h, mask).mean)
            for _ in range(7):
                for name, fn in (("full", full), ("w=8", cut[8])):
                    t = time.perf_counter()
                    for _ in range(40):
                        np.asarray(fn(h, mask).mean)
                    best[name] = min(best.get(name, float("inf")), (time.perf_counter() - t) / 40)
            print(f"{run}: {b} nodes with 5 pushes: full width {best['full'] * 1e3:.3f} ms, "
                  f"w=8 {best['w=8'] * 1e3:.3f} ms ({best['full'] / best['w=8']:.2f}x)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
