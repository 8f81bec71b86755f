"""The block's inertia against its COM: which inertias a block with that COM can have, and blocks
simulated with another inertia than the uniform box's.

A trial's COM is drawn uniformly in the block's footprint, but the MJCF always gives the block a
uniform box's inertia about that COM (`sim.model.block_inertia`). The inertia tensor about the
COM fixes the mass distribution's covariance exactly: Sigma = (tr(I) / 2 - I) / m, so
Var_x = (I_yy + I_zz - I_xx) / 2m = hx^2 / 3 for the uniform box (three diagonal terms, three
variances: no axis can compensate another). Bhatia-Davis bounds a variable in [-h, h] with mean c:
Var <= (h - c)(h + c). So a mass distribution inside the box with the uniform box's inertia about
a COM c exists iff hi^2 / 3 <= hi^2 - ci^2 on every axis: |ci| <= hi sqrt(2/3) (`exact_bound`:
40.8 mm of the default block's 50 mm half-width, along an axis and at a corner alike; sufficient
too: take independent per-axis marginals). `lp_feasible` / `lp_bound` check it by a linear
program over point masses on a grid in the box.

The physically possible inertias beyond the bound (`inertia_nearest`, `inertia_cube`) are
simulated by MuJoCo C through the project's own engine: `make_inertia_engine` is a
`sim.push.CEngine` whose per-COM model is `sim.model.mjcf` with its `<inertial diaginertia=...>`
replaced (`mjcf_with_inertia`); `push_study` pushes them against the uniform box at the same COM.

Used by `benchmarks/bench_physics_consistency.py` (parts a and b; docs/experiment.md, issue 18,
item 4) and tested in tests/test_inertia.py. Units: half extents [3] and COMs [2] (block frame,
from the geometric centre) or [3] (with `sim.model.COM_Z`) in m, inertias [3, 3] (or their
diagonal [3]) about the COM in kg m^2, variances in m^2.
"""

from __future__ import annotations

import copy
import math
import re
import time
from typing import Callable

import numpy as np

from sim import model as sim_model
from sim.config import SimConfig

SQRT_2_3 = math.sqrt(2.0 / 3.0)


# ---------------------------------------------------------------------------------- the bound


def uniform_variances(half) -> np.ndarray:
    """[3] per-axis variances of a uniform box with half extents `half` [3]: h^2 / 3."""
    return np.asarray(half, np.float64) ** 2 / 3.0


def variances_from_inertia(inertia, mass: float) -> np.ndarray:
    """[3, 3] covariance of the mass distribution from its inertia tensor [3, 3] (or diagonal [3])
    about the COM: Sigma = (tr(I) / 2 - I) / m (the second-moment identity, exact)."""
    i = np.asarray(inertia, np.float64)
    if i.ndim == 1:
        i = np.diag(i)
    return (0.5 * np.trace(i) * np.eye(3) - i) / mass


def bd_margin(inertia, mass: float, half, com3) -> np.ndarray:
    """[3] Bhatia-Davis margins (h - c)(h + c) - Var per axis [m^2]: all >= 0 iff some mass
    distribution inside the box with this COM has this inertia (given zero products of inertia in
    the box frame or not: the bound is on the diagonal of the covariance, necessary either way)."""
    var = np.diag(variances_from_inertia(inertia, mass))
    h, c = np.asarray(half, np.float64), np.asarray(com3, np.float64)
    return (h - c) * (h + c) - var


def exact_bound(half) -> float:
    """Largest |c_i| on axis i (any other components within their own bounds) with the uniform box's
    inertia: hi^2 / 3 <= hi^2 - ci^2, i.e. hi sqrt(2/3)."""
    return float(half) * SQRT_2_3


def relaxed_bounds(half) -> dict[str, float]:
    """The bounds one gets by checking each diagonal inertia term alone (each a sum of two
    variances, each variance only capped by Bhatia-Davis), i.e. letting the z variance (or the
    other in-plane one) "compensate": along x, I_yy = m(Var_x + Var_z) gives
    hx^2 - c^2 + hz^2 >= (hx^2 + hz^2) / 3 and I_zz none; at a corner c_x = c_y = c, I_zz gives
    2 (h^2 - c^2) >= 2 h^2 / 3. Not a valid test (the three terms fix the three variances jointly);
    printed because it reproduces the issue's "about 45 mm"."""
    hx, hy, hz = (float(v) for v in half)
    axis_iyy = math.sqrt(2.0 * (hx * hx + hz * hz) / 3.0)
    axis_izz = math.sqrt(2.0 * (hx * hx + hy * hy) / 3.0)  # with c_y = 0: Var_y <= hy^2 compensates
    corner_izz = math.sqrt((hx * hx + hy * hy) / 3.0)  # 2 h^2 - 2 c^2 >= 2 h^2 / 3 (square footprint)
    corner_ixx = math.sqrt(2.0 * (hy * hy + hz * hz) / 3.0)
    return {"axis": min(hx, axis_iyy, axis_izz), "corner": min(hx, corner_izz, corner_ixx)}


def lp_feasible(half, com3, variances, n: int = 21) -> bool:
    """Is there a distribution of point masses on an n^3 grid in the box (faces included) with mean
    `com3` [3] and covariance diag(`variances`) (so the box frame is principal)? Linear program."""
    from scipy.optimize import linprog

    h = np.asarray(half, np.float64)
    g = [np.linspace(-h[k], h[k], n) for k in range(3)]
    x, y, z = (a.ravel() for a in np.meshgrid(*g, indexing="ij"))
    c = np.asarray(com3, np.float64)
    dx, dy, dz = x - c[0], y - c[1], z - c[2]
    a_eq = np.stack([np.ones_like(x), dx, dy, dz, dx * dx, dy * dy, dz * dz, dx * dy, dx * dz, dy * dz])
    b_eq = np.array([1.0, 0, 0, 0, *np.asarray(variances, np.float64), 0, 0, 0])
    scale = np.array([1.0, *(1 / h), *(1 / h ** 2), 1 / (h[0] * h[1]), 1 / (h[0] * h[2]), 1 / (h[1] * h[2])])
    res = linprog(np.zeros(x.size), A_eq=a_eq * scale[:, None], b_eq=b_eq * scale, bounds=(0, None),
                  method="highs")
    return res.status == 0


def lp_bound(half, direction, n: int = 21, tol: float = 1e-5) -> float:
    """Largest t with COM t * direction [2] (in the footprint) for which `lp_feasible` holds with
    the uniform box's variances (bisection; `tol` in m)."""
    d = np.asarray([*direction, 0.0], np.float64)
    var = uniform_variances(half)
    lo, hi = 0.0, float(np.min(np.asarray(half[:2]) / np.maximum(np.abs(d[:2]), 1e-12)))
    if lp_feasible(half, hi * d + [0, 0, sim_model.COM_Z], var, n):
        return hi
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if lp_feasible(half, mid * d + [0, 0, sim_model.COM_Z], var, n):
            lo = mid
        else:
            hi = mid
    return lo


def com_violates(coms, half) -> np.ndarray:
    """[N] True where a block-frame COM [N, 2] (half extents [N, 2] or [2]) is beyond the exact bound."""
    c = np.abs(np.asarray(coms, np.float64))
    return np.any(c > np.asarray(half, np.float64) * SQRT_2_3, axis=-1)


def bound_study(half, lp_grid: int = 21, samples: int = 1_000_000) -> dict:
    """The bound of a block with half extents `half` [3], in mm: exact (along an axis and at a
    corner), by the linear program on an `lp_grid`^3 grid (and the seconds it took), the per-term
    relaxation, and the share of COMs uniform in the footprint beyond it (analytic, and Monte Carlo
    over `samples` COMs of a seed-0 generator)."""
    half = np.asarray(half)
    relaxed = relaxed_bounds(half)
    t0 = time.perf_counter()
    lp_axis = lp_bound(half, (1.0, 0.0), lp_grid)
    lp_corner = lp_bound(half, (1.0, 1.0), lp_grid)
    lp_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    u = rng.uniform(-1, 1, (samples, 2))
    share_mc = float(com_violates(u * half[:2], half[:2]).mean())
    return {"half_mm": (1000 * half).tolist(), "exact_axis_mm": 1000 * exact_bound(half[0]),
            "exact_corner_mm": 1000 * min(exact_bound(half[0]), exact_bound(half[1])),
            "lp_axis_mm": 1000 * lp_axis, "lp_corner_mm": 1000 * lp_corner, "lp_grid": lp_grid, "lp_s": lp_s,
            "relaxed_axis_mm": 1000 * relaxed["axis"], "relaxed_corner_mm": 1000 * relaxed["corner"],
            "share_analytic": 1 - 2 / 3, "share_mc": share_mc}


# ------------------------------------------------------------------ physically possible inertias


def inertia_uniform(cfg: SimConfig, com2) -> np.ndarray:
    """The project's inertia: a uniform box about the COM, whatever the COM ([3, 3])."""
    return np.diag(sim_model.block_inertia(cfg))


def inertia_nearest(cfg: SimConfig, com2) -> np.ndarray:
    """The feasible diagonal inertia [3, 3] nearest the uniform box's: each axis variance capped at
    its Bhatia-Davis bound hi^2 - ci^2 (the largest any distribution with that COM has; realised by
    putting that axis's mass on its two faces, in the ratio (h + c) : (h - c)). Equals the uniform
    box's inside the bound."""
    h = np.asarray(cfg.block.half)
    c = np.array([com2[0], com2[1], sim_model.COM_Z])
    v = np.minimum(uniform_variances(h), (h - c) * (h + c))
    m = cfg.block.mass
    return np.diag([m * (v[1] + v[2]), m * (v[0] + v[2]), m * (v[0] + v[1])])


def cube_weight(cfg: SimConfig, com2, side: float) -> tuple[float, np.ndarray]:
    """(w, p [3]): the smallest mass fraction w of a dense cube of side `side` [m], centred at p
    inside the box (its faces at most flush with the block's), with w p = COM (the rest of the mass
    a uniform box centred at the origin). ValueError where no such cube exists."""
    h = np.asarray(cfg.block.half)
    c = np.array([com2[0], com2[1], 0.0])
    room = h - side / 2
    w = float(np.max(np.abs(c[:2]) / room[:2]))
    if not 0 < w < 1:
        raise ValueError(f"no cube of side {1000 * side:g} mm inside the block puts the COM at "
                         f"{1000 * c[:2]} mm with a mass fraction below 1 (w = {w:.3f})")
    return w, c / w


def inertia_cube(cfg: SimConfig, com2, side: float) -> np.ndarray:
    """[3, 3] inertia about the COM of a uniform box of mass (1 - w) m plus a dense cube of mass w m
    at p (`cube_weight`), by the parallel-axis theorem (products of inertia included)."""
    m = cfg.block.mass
    w, p = cube_weight(cfg, com2, side)
    c = np.array([com2[0], com2[1], 0.0])

    def shift(mass, r):
        return mass * (np.dot(r, r) * np.eye(3) - np.outer(r, r))

    box = (1 - w) * np.diag(sim_model.block_inertia(cfg)) + shift((1 - w) * m, -c)
    cube = w * m * side * side / 6 * np.eye(3) + shift(w * m, p - c)
    return box + cube


def mjcf_with_inertia(cfg: SimConfig, com2, inertia) -> str:
    """`sim.model.mjcf` of this COM [2] with the `<inertial>`'s inertia replaced by `inertia` [3, 3]
    (`diaginertia` when diagonal, else `fullinertia`: Ixx Iyy Izz Ixy Ixz Iyz)."""
    xml = sim_model.mjcf(cfg, com2)
    i = np.asarray(inertia, np.float64)
    if np.allclose(i, np.diag(np.diag(i)), rtol=0, atol=1e-15):
        attr = 'diaginertia="{} {} {}"'.format(*(repr(float(v)) for v in np.diag(i)))
    else:
        vals = (i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2])
        attr = 'fullinertia="{}"'.format(" ".join(repr(float(v)) for v in vals))
    new, n = re.subn(r'diaginertia="[^"]*"', attr, xml)
    if n != 1:
        raise RuntimeError("sim.model.mjcf no longer writes exactly one diaginertia attribute")
    return new


def make_inertia_engine(cfg: SimConfig, inertia_fn):
    """A `sim.push.CEngine` (its `push`, rollout, pusher path and validity test unchanged, one
    thread) whose per-COM model is compiled from `mjcf_with_inertia(cfg, com, inertia_fn(com))`;
    it takes COMs [B, 2], not object rows."""
    import mujoco

    from sim import push as push_lib

    class InertiaEngine(push_lib.CEngine):
        def _model(self, com, friction_scale):
            key = tuple(float(v) for v in com)
            if len(key) != 2:
                raise ValueError("the inertia engine takes COMs [B, 2], not object rows")
            base = self._by_com.get(key)
            if base is None:
                base = mujoco.MjModel.from_xml_string(mjcf_with_inertia(self.cfg, key, inertia_fn(key)))
                self._by_com[key] = base
            m = copy.copy(base)
            m.pair_friction[:] = sim_model.pair_friction(self.cfg, friction_scale)
            return m

    return InertiaEngine(cfg, nthread=1)


# ------------------------------------------------------------------------- the inertia in pushes


def com_cases(offsets_mm, control_mm: float) -> list[tuple[str, np.ndarray]]:
    """(label, COM [2] in m) along x and at corners (x = y): the control offset, then each offset [mm]."""
    cases = []
    for o in [control_mm, *offsets_mm]:
        cases.append((f"axis {o:g}", np.array([o, 0.0]) / 1000))
    for o in [control_mm, *offsets_mm]:
        cases.append((f"corner {o:g}", np.array([o, o]) / 1000))
    return cases


def push_study(cfg: SimConfig, model: Callable, offsets_mm, control_mm: float, n_angles: int, repeats: int,
               cube_mm: float, seed: int, progress: Callable | None = None) -> dict:
    """Per COM case (`com_cases`) and inertia variant ("nearest", "cube" of side `cube_mm`):
    noise-free outcome differences against the uniform inertia over `n_angles` relative push angles
    (the block at the origin, yaw 0), and with the world's noise (`repeats` draws per angle from
    `seed`, the same draws for every variant) the shift of the mean outcome against its spread and
    a model's fit to each variant's observed outcomes. MuJoCo C on one thread per engine.

    `model(com [2], angles [A])` -> (mean [A, 3], sd [A, 3]): a Gaussian over the block-frame
    outcome (dx, dy, dyaw) at the true COM (the supervised model, `npdpw.models.supervised.predict`).
    `progress(iterable, total, label)`, if given, wraps the loop over the cases (a progress bar).

    Returns {"angles", "repeats", "cube_mm", "s", "rows": one dict of figures per (case, variant),
    "pushes": the noise-free outcomes per push}."""
    import jax

    from sim import push as push_lib

    side = cube_mm / 1000
    inertia = {"uniform": lambda c: inertia_uniform(cfg, c), "nearest": lambda c: inertia_nearest(cfg, c),
               "cube": lambda c: inertia_cube(cfg, c, side)}
    variants = ("nearest", "cube")
    engines = {k: make_inertia_engine(cfg, f) for k, f in inertia.items()}
    plain = push_lib.CEngine(cfg, nthread=1)  # the project's own engine: must equal "uniform"
    angles = 2 * math.pi * np.arange(n_angles) / n_angles  # relative push angles (the block at yaw 0)
    a = n_angles
    poses = np.zeros((a, 3))
    noises = [push_lib.sample_noise(cfg, jax.random.fold_in(jax.random.key(seed), r), a) for r in range(repeats)]
    cases = com_cases(offsets_mm, control_mm)
    h = np.asarray(cfg.block.half)
    rows, per_push = [], []
    t0 = time.perf_counter()
    for label, com in cases if progress is None else progress(cases, len(cases), "(b) pushes"):
        coms = np.tile(com, (a, 1))
        c3 = np.array([com[0], com[1], sim_model.COM_Z])
        mean_m, sd_m = (np.asarray(x, np.float64) for x in model(com, angles))  # [A, 3]
        free, valid, noisy, nll, within2 = {}, {}, {}, {}, {}
        for name, eng in engines.items():
            res = eng.push(poses, angles, coms, push_lib.zero_noise(a))
            free[name] = np.asarray(push_lib.block_frame_outcome(poses, np.asarray(res.pose)))
            valid[name] = np.asarray(res.valid)
            outs, ll, w2 = [], [], []
            for nz in noises:
                res = eng.push(poses, angles, coms, nz)
                ok = np.asarray(res.valid)
                o = np.asarray(push_lib.block_frame_outcome(poses, np.asarray(res.pose)))
                obs = np.asarray(push_lib.block_frame_outcome(poses, np.asarray(res.observed)))
                o[~ok] = np.nan
                obs[~ok] = np.nan
                outs.append(o)
                z = (obs - mean_m) / sd_m
                ll.append(np.sum(-0.5 * z * z - np.log(sd_m) - 0.5 * math.log(2 * math.pi), -1))
                w2.append(np.abs(z) <= 2)
            noisy[name] = np.stack(outs)  # [R, A, 3]
            nll[name] = -float(np.nanmean(np.stack(ll))) if repeats else float("nan")
            ok_all = np.isfinite(np.stack(ll))
            within2[name] = float(np.stack(w2)[ok_all].mean()) if repeats else float("nan")
        ref = plain.push(poses, angles, coms, push_lib.zero_noise(a))
        same_as_project = float(np.max(np.abs(np.asarray(ref.pose) - np.asarray(free["uniform"]))))
        iu = inertia["uniform"](tuple(com))
        uni = noisy["uniform"]
        spread_xy = np.sqrt(np.nanmean(np.sum((uni[..., :2] - np.nanmean(uni[..., :2], 0)) ** 2, -1), 0))  # [A]
        spread_yaw = np.nanstd(uni[..., 2], 0)
        for name in variants:
            iv = inertia[name](tuple(com))
            ok = valid[name] & valid["uniform"]
            d = free[name] - free["uniform"]
            dxy, dyaw = np.linalg.norm(d[:, :2], axis=1), np.abs(d[:, 2])
            shift = np.nanmean(noisy[name], 0) - np.nanmean(uni, 0)  # [A, 3] shift of the mean outcome
            shift_xy, shift_yaw = np.linalg.norm(shift[:, :2], axis=1), np.abs(shift[:, 2])
            paired = noisy[name] - uni  # same noise draw, the two inertias
            w = cube_weight(cfg, com, side)[0] if name == "cube" else None
            nan = None

            def m(x, f=np.nanmean):
                return 1000 * float(f(x)) if np.isfinite(x).any() else nan

            rows.append({
                "com": label, "com_mm": (1000 * com).tolist(), "variant": name, "cube_fraction": w,
                "beyond_bound": bool(com_violates(com[None], h[:2])[0]),
                "uniform_feasible": bool(np.all(bd_margin(iu, cfg.block.mass, h, c3) >= -1e-12)),
                "variant_feasible": bool(np.all(bd_margin(iv, cfg.block.mass, h, c3) >= -1e-12)),
                "inertia_ratio": (np.diag(iv) / np.diag(iu)).tolist(),
                "products_over_izz": float(np.max(np.abs(iv - np.diag(np.diag(iv)))) / iv[2, 2]),
                "pushes": int(a), "valid_uniform": int(valid["uniform"].sum()), "valid_variant": int(valid[name].sum()),
                "dxy_mm_mean": m(np.where(ok, dxy, np.nan)), "dxy_mm_max": m(np.where(ok, dxy, np.nan), np.nanmax),
                "dyaw_mrad_mean": m(np.where(ok, dyaw, np.nan)),
                "dyaw_mrad_max": m(np.where(ok, dyaw, np.nan), np.nanmax),
                "free_max_over_obs_noise": float(max(np.nanmax(np.where(ok, dxy, np.nan)) / cfg.noise.obs_xy_std,
                                                     np.nanmax(np.where(ok, dyaw, np.nan)) / cfg.noise.obs_yaw_std)),
                "free_mean_over_model_sd": float(np.nanmean(np.where(ok[:, None], np.abs(d) / sd_m, np.nan))),
                "free_max_over_model_sd": float(np.nanmax(np.where(ok[:, None], np.abs(d) / sd_m, np.nan))),
                "paired_dxy_mm_median": m(np.linalg.norm(paired[..., :2], axis=-1), np.nanmedian),
                "paired_dyaw_mrad_median": m(np.abs(paired[..., 2]), np.nanmedian),
                "shift_xy_mm": m(shift_xy), "shift_yaw_mrad": m(shift_yaw),
                "spread_xy_mm": m(spread_xy), "spread_yaw_mrad": m(spread_yaw),
                "shift_over_spread_xy": float(np.nanmean(shift_xy) / np.nanmean(spread_xy)),
                "shift_over_spread_yaw": float(np.nanmean(shift_yaw) / np.nanmean(spread_yaw)),
                "shift_over_spread_max": float(np.nanmax(np.maximum(shift_xy / spread_xy, shift_yaw / spread_yaw))),
                "model_sd_mm": 1000 * float(np.mean(sd_m[:, :2])), "model_sd_mrad": 1000 * float(np.mean(sd_m[:, 2])),
                "nll_uniform": nll["uniform"], "nll_variant": nll[name],
                "within2_uniform": within2["uniform"], "within2_variant": within2[name],
                "motion_mm": 1000 * float(np.linalg.norm(free["uniform"][:, :2], axis=1).mean()),
                "turn_mrad": 1000 * float(np.abs(free["uniform"][:, 2]).mean()),
                "uniform_vs_project_engine": same_as_project,
            })
            per_push.append({"com": label, "variant": name, "angles": angles.tolist(),
                             "uniform": free["uniform"].tolist(), "variant_outcome": free[name].tolist(),
                             "valid_uniform": valid["uniform"].tolist(), "valid_variant": valid[name].tolist()})
    for e in (*engines.values(), plain):
        e.close()
    return {"angles": n_angles, "repeats": repeats, "cube_mm": cube_mm, "s": time.perf_counter() - t0,
            "rows": rows, "pushes": per_push}
