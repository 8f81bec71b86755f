"""Where a planner's model call spends its time, kernel by kernel (issue 29's fusion study).

    python benchmarks/profile_calls.py                          # npt and pft30, lookahead search
    python benchmarks/profile_calls.py --planners npt --batch 16 --calls 40
    python benchmarks/profile_calls.py --planners npt --set rollout_model=distilled

For each planner, from the open table's start belief, the search's jitted ``expand`` call (and
NPT-DPW's ``prepare``, the encoder) at search batch ``--batch`` is compiled, run ``--calls`` times
under `jax.profiler.trace`, and the XLA CPU kernels' time is summed by kind:
  matmul   the dots (XLA's YNNPACK ``ynn_fusion`` kernels and plain ``dot``),
  GELU     fusions that evaluate a tanh (the MLPs' activations with their bias adds),
  random   the ``rng_bit_generator`` calls (the planners' "unsafe_rbg" keys),
  other    every other fusion: building the model inputs, composing poses, rewards, selection,
  nested   kernels of computations the entry calls (loop bodies, branches), not classified.
Kernel time is summed over XLA's threads, so it can exceed the call's wall time (printed beside
it, measured without the profiler). Each kind's share says what a faster kernel of that kind
could buy at most. Also prints the HLO's kernel count and a digest of the call's outputs, so that
an XLA flag can be checked for speed and exactness alike:

    for f in "" --xla_cpu_use_xnnpack=true --xla_cpu_use_fusion_emitters=false; do
        XLA_FLAGS="$f" python benchmarks/profile_calls.py; done

The machine should be quiet.
"""

from __future__ import annotations

import argparse
import collections
import functools
import glob
import hashlib
import os
import re
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

KINDS = ("matmul", "GELU", "random", "other", "nested")
_CONTAINERS = ("Thunk", "Execute", "Pjit", "$", "Parse", "DevicePut", "end:")  # trace events that are no kernel


def kernel_kinds(hlo: str) -> dict[str, str]:
    """Kind (`KINDS`) of each kernel of a compiled module (its entry and the computations it runs), by name."""
    bodies, name, lines = {}, None, []
    for line in hlo.splitlines():
        m = re.match(r"^(?:ENTRY )?%(\S+) ", line)
        if m and line.rstrip().endswith("{"):
            name, lines = m.group(1), []
        elif name is not None and line.startswith("}"):
            bodies[name] = "\n".join(lines)
            name = None
        elif name is not None:
            lines.append(line)
    # A `call` runs as one kernel whose trace event spans its computation's: those are not counted again.
    called = set(re.findall(r" call\(.*?to_apply=%([^\s,]+)", hlo))
    kinds, current = {}, None
    for line in hlo.splitlines():  # the entry and the computations it runs (loop bodies, branches)
        head = re.match(r"^(?:ENTRY )?%(\S+) ", line)
        if head and line.rstrip().endswith("{"):
            current = head.group(1)
            continue
        if current is None or current.startswith(("fused_", "wrapped_")):  # a fusion's inside: no kernel
            continue
        m = re.match(r"^\s+(?:ROOT )?%(\S+) = .*? (fusion|call|dot|rng-bit-generator)\(", line)
        if not m:
            continue
        if current in called:  # inside a call's span: its time is the call's
            kinds[m.group(1)] = "inside"
            continue
        instr, op = m.groups()
        callee = re.search(r"(?:calls|to_apply)=%([^\s,]+)", line)
        body = bodies.get(callee.group(1), "") if callee else ""
        if op == "dot" or instr.startswith("ynn_fusion") or '"__ynn_fusion"' in line:
            kinds[instr] = "matmul"
        elif op == "rng-bit-generator" or "rng-bit-generator(" in body or re.search(r'op_name="[^"]*/rng_bit_generator"', line):
            kinds[instr] = "random"
        elif "tanh(" in body:
            kinds[instr] = "GELU"
        else:
            kinds[instr] = "other"
    return kinds


def profile(fn, args, calls: int) -> tuple[dict[str, float], float, int, str]:
    """(kernel ms per call by kind, wall ms per call, kernels in the module, sha1 of the outputs' bytes)
    of jitted ``fn``."""
    import jax
    import numpy as np

    kinds = kernel_kinds(fn.lower(*args).compile().as_text())
    run = lambda: [np.asarray(x) for x in jax.tree_util.tree_leaves(fn(*args))]  # noqa: E731
    digest = hashlib.sha1(b"".join(x.tobytes() for x in run())).hexdigest()[:12]
    for _ in range(5):
        run()
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(calls):
            run()
        best = min(best, (time.perf_counter() - t) / calls)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            for _ in range(calls):
                run()
        data = jax.profiler.ProfileData.from_file(glob.glob(os.path.join(d, "**", "*.xplane.pb"), recursive=True)[0])
        per = collections.defaultdict(float)
        for plane in data.planes:
            for line in plane.lines:
                for ev in line.events:
                    kind = kinds.get(ev.name)
                    if kind is None and line.name != "python" and not any(t in ev.name for t in _CONTAINERS):
                        kind = "nested"  # a kernel inside a called computation (a loop body, a branch)
                    if kind is not None and kind != "inside":
                        per[kind] += ev.duration_ns / 1e6 / calls
    return dict(per), best * 1e3, sum(k != "inside" for k in kinds.values()), digest


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--planners", nargs="+", default=["npt", "pft30"])
    p.add_argument("--search", default="lookahead", help="search preset (default: lookahead)")
    p.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                   help="search settings replacing the preset's, as evaluate.py --search (e.g. rollout_model=distilled)")
    p.add_argument("--batch", type=int, default=64, help="search batch of the calls (default: 64)")
    p.add_argument("--prepare-batch", type=int, default=16, help="nodes per prepare call (default: 16)")
    p.add_argument("--calls", type=int, default=30, help="calls timed and profiled (default: 30)")
    args = p.parse_args(argv)

    import jax
    import numpy as np

    from npdpw import pushing
    from npdpw.experiment.config import parse_setting
    from npdpw.search.dpw import belief_leaves
    from npdpw.analysis.throughput import start_agent
    from sim.cache import enable_compilation_cache

    enable_compilation_cache()
    pushing.use_sync_dispatch()
    models = pushing.load_models("checkpoints/default")
    for name in args.planners:
        agent, belief = start_agent(name, models, {"preset": args.search, **dict(map(parse_setting, args.set))})
        fns = agent.planner.model_functions()
        leaves, treedef = belief_leaves(belief)
        calls = []
        if fns["prepare"] is not None:
            prep = jax.jit(functools.partial(fns["prepare"], treedef=treedef))
            rows = np.zeros(args.prepare_batch, np.int64)
            calls.append((f"prepare at {args.prepare_batch} nodes", prep, (agent.params, [x[rows] for x in leaves])))
            leaves = [np.asarray(x) for x in prep(agent.params, leaves)]
        b = args.batch
        rows = np.zeros(b, np.int64)
        acts = np.random.default_rng(b).uniform(0, 2 * np.pi, (b, agent.action_dim)).astype(np.float32)
        expand = jax.jit(functools.partial(fns["expand"], treedef=treedef))
        key = pushing.planner_key(jax.random.key(1))
        calls.append((f"expand at batch {b}", expand,
                      (agent.params, key, 0, [x[rows] for x in leaves], acts, np.full(b, 2, np.int32))))
        for label, fn, a in calls:
            per, wall, n, digest = profile(fn, a, args.calls)
            total = sum(per.values())
            shares = ", ".join(f"{k} {per.get(k, 0.0):.2f} ms ({100 * per.get(k, 0.0) / total:.0f}%)" for k in KINDS)
            print(f"{name} {args.search} {label}: {wall:.2f} ms a call, {n} kernels, kernel time {total:.2f} ms "
                  f"(summed over threads): {shares}; outputs sha1 {digest}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
