"""One prepared device run (issue 29): MJX datagen at a large batch, planner throughput at search
batches 64 / 256 / 1,024, and a small lockstep sweep against the pool, figures printed.

    python benchmarks/device_check.py                 # on a machine with a GPU: under 10 minutes
    python benchmarks/device_check.py --small         # a CPU smoke test of the same script (minutes)

It prints the JAX device first, then one block per part, each with its wall time, and writes
everything it printed as JSON to ``--out`` (default: out/device_check.json). Parts:
  1. MJX pushes per second at ``--batch`` (default 8,192) against MuJoCo C on one thread, and
     `sim.datagen.generate` with the MJX backend at that chunk size;
  2. `evaluate.py throughput` rows for NPT-DPW and PFT-DPW(30) at 1 s plans, search batches 64,
     256 and 1,024, with their FLOPs per simulation and the matmul ceiling;
  3. `benchmarks/bench_lockstep.py` on the lookahead preset, 2 trials per table, lockstep 8 against
     a pool of as many workers as the machine has cores (at most 4).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--small", action="store_true", help="tiny sizes: a CPU smoke test of the script")
    p.add_argument("--batch", type=int, help="MJX push batch (default: 8192; --small: 64)")
    p.add_argument("--out", default="out/device_check.json", help="JSON of the figures (default: out/device_check.json)")
    args = p.parse_args(argv)
    import jax

    from sim.cache import enable_compilation_cache

    enable_compilation_cache()
    batch = args.batch or (64 if args.small else 8192)
    report: dict = {"device": str(jax.devices()[0]), "small": args.small}
    print(f"device: {report['device']} ({jax.device_count()} devices), batch {batch}", flush=True)

    # 1. MJX datagen
    t0 = time.perf_counter()
    from sim import bench as sim_bench
    from sim import datagen
    from sim.config import SimConfig

    cfg = SimConfig()
    mjx_rate, mjx_compile = sim_bench.bench_mjx(cfg, batch, min_pushes=batch * (1 if args.small else 4),
                                                min_seconds=0.5 if args.small else 3.0)
    c_rate = sim_bench.bench_c(cfg, 0, 32 if args.small else 256)
    n_obj = max(1, batch // 16)
    t = time.perf_counter()
    datagen.generate(cfg, n_obj, 16, seed=0, backend="mjx", chunk=batch, progress=False)
    gen_s = time.perf_counter() - t
    report["mjx"] = {"batch": batch, "mjx_pushes_per_s": mjx_rate, "mjx_compile_s": mjx_compile,
                     "c_one_thread_pushes_per_s": c_rate, "mjx_over_c": mjx_rate / c_rate,
                     "datagen_pushes_per_s": n_obj * 16 / gen_s, "datagen_s": gen_s}
    print(f"[1] MJX at batch {batch}: {json.dumps(report['mjx'])} ({time.perf_counter() - t0:.0f} s)", flush=True)

    # 2. planner throughput at batches 64 / 256 / 1024
    t0 = time.perf_counter()
    from npdpw.analysis import throughput

    tp_out = os.path.join(os.path.dirname(os.path.abspath(args.out)), "device_throughput.json")
    tp_args = ["--planners", "npt", "pft30", "--budgets", "0.2" if args.small else "1", "--plans", "1" if args.small else "2",
               "--batch", *(["4", "16"] if args.small else ["64", "256", "1024"]), "--out", tp_out]
    throughput.main(tp_args)
    with open(tp_out) as f:
        report["throughput"] = json.load(f)["rows"]
    print(f"[2] throughput ({time.perf_counter() - t0:.0f} s)", flush=True)

    # 3. a small lockstep sweep against the pool
    t0 = time.perf_counter()
    import bench_lockstep

    workers = min(4, len(os.sched_getaffinity(0)))
    ls_args = ["--preset", "lookahead", "--trials", "1" if args.small else "2", "--workers", str(workers),
               "--lockstep", "2" if args.small else "8", "--repeats", "1"]
    if args.small:
        ls_args += ["--budget-unit", "simulations", "--budgets", "20"]
    report["lockstep_rc"] = bench_lockstep.main(ls_args)
    print(f"[3] lockstep sweep ({time.perf_counter() - t0:.0f} s)", flush=True)

    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(report, f, indent=1, default=str)
    print(f"wrote {args.out}")
    return int(report["lockstep_rc"])


if __name__ == "__main__":
    raise SystemExit(main())
