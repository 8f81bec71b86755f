"""The registry: planners by name (`make_agent`), the search settings they take
(`search_settings`) and the trained models they plan with (`Models`, `load_models`).

The top room of the package: it imports every agent and no agent imports it. Planner names and
the file each lives in:

  npt, nptroot             NPT-DPW and its root-belief ablation   `npdpw.pushing.npt`
  pft<N>, pft<N>rs         PFT-DPW with N particles (resampling)  `npdpw.pushing.pft`
  oracle, centred          the particle search at the true COM / at COM (0, 0)   `npdpw.pushing.pft`
  greedy, random           no search                               `npdpw.pushing.baselines`
  <npt|oracle|pft<N>>cem   that belief, open-loop CEM              `npdpw.pushing.cem`

Used by the experiment (`npdpw.experiment`), `npdpw.analysis.throughput`, `evaluate.py` and the benchmarks,
through the package (``from npdpw import pushing; pushing.make_agent(...)``).
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Any, NamedTuple

from npdpw.models import pnp as pnp_lib
from npdpw.models import supervised as sup_lib
from npdpw.pushing.baselines import GreedyAgent, RandomAgent
from npdpw.pushing.cem import CEMAgent
from npdpw.pushing.npt import NPTAgent
from npdpw.pushing.pft import RESAMPLING_FILTER, PFTAgent
from npdpw.pushing.presets import DEFAULT_SEARCH, SEARCH_PRESETS
from npdpw.pushing.problem import PushProblem
from npdpw.search import DPWConfig, ParticleFilterConfig
from sim.config import SimConfig
from sim.tables import Table


class Models(NamedTuple):
    """Trained models and the simulator config of the data they were trained on."""

    pnp: pnp_lib.PNPInference | None  # as trained; `make_agent` applies pnp_std_scale
    sup: sup_lib.SupervisedInference | None
    sim: SimConfig
    pnp_std_scale: tuple[float, float, float] | None = None  # the run's decoder calibration, if any
    # The run's leaf value networks (`npdpw.models.value.LeafValueNet`), if it has them: the
    # supervised model's (read by the particle planners) and the PNP's (NPT-DPW).
    value_sup: Any = None
    value_pnp: Any = None
    # The run's distilled rollout decoder (`npdpw.models.distilled.RolloutDecoderNet`), if it has
    # one (``rollout_decoder/pnp.npz``) distilled from its PNP: what NPT-DPW's rollouts read with
    # rollout_model "distilled". ``rollout_pnp_note``: why a decoder file there was not taken.
    rollout_pnp: Any = None
    rollout_pnp_note: str | None = None

    @property
    def action_dim(self) -> int:
        """The push action the models read: 1 (angle), 2 (angle, offset; issue 20) or 3 (angle,
        offset, length; issue 45). ValueError
        when the PNP and the supervised model read different ones."""
        dims = sorted({m.config.action_dim for m in (self.pnp, self.sup) if m is not None})
        if len(dims) > 1:
            raise ValueError(f"the run's PNP and supervised models read different push actions (action_dim "
                             f"{self.pnp.config.action_dim} and {self.sup.config.action_dim}); train both on one dataset")
        return dims[0] if dims else 1

    @property
    def length_range(self) -> tuple[float, float] | None:
        """(lo, hi) [m]: the push lengths the models were trained on (3-D actions, issue 45), None
        for the others. ValueError when the PNP and the supervised model were trained on others."""
        ranges = sorted({m.config.stats.length_range for m in (self.pnp, self.sup) if m is not None}, key=str)
        if len(ranges) > 1:
            raise ValueError(f"the run's PNP and supervised models were trained on different push lengths "
                             f"({ranges[0]} and {ranges[1]}); train both on one dataset")
        return ranges[0] if ranges else None

    def planner_pnp(self, problem: "PushProblem") -> pnp_lib.PNPInference | None:
        """The PNP a planner on ``problem`` uses: with the decoder sd factor where
        ``problem.decoder_calibration`` is set and the run has one."""
        if self.pnp is None or not problem.decoder_calibration:
            return self.pnp
        return pnp_lib.with_std_scale(self.pnp, self.pnp_std_scale)


def load_models(run: str | os.PathLike) -> Models:
    """The PNP, supervised model and training `SimConfig` of a training run folder (train.py's output),
    with its leaf value networks where it has them (``value/supervised.npz``, ``value/pnp.npz``:
    `python train.py --preset value`) and its distilled rollout decoder (``rollout_decoder/pnp.npz``:
    `python train.py --preset rollout_decoder`).

    Raises `npdpw.models.checkpoint.CheckpointError` (missing or mismatched files).
    """
    from npdpw.models.checkpoint import CheckpointError, load_run_split

    data_cfg, _, _ = load_run_split(str(run))
    try:
        sim_cfg = SimConfig.from_dict(data_cfg["sim_config"]["sim"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{run}: data_config.json has no readable sim config ({e})") from None
    from npdpw.models import distilled
    from npdpw.models import value as value_lib

    values = [value_lib.load_value(f) if os.path.isfile(f) else None
              for f in (value_lib.value_path(run, m) for m in ("supervised", "pnp"))]
    pnp = pnp_lib.load_pnp(run)
    rollout_file = distilled.distilled_path(run)
    rollout_pnp = distilled.load_distilled(rollout_file) if os.path.isfile(rollout_file) else None
    note = None if rollout_pnp is None else distilled.mismatch(rollout_pnp, pnp, run)
    if note is not None:
        rollout_pnp = None
    return Models(pnp, sup_lib.load_supervised(run), sim_cfg, pnp_lib.load_calibration(run), *values,
                  rollout_pnp, note)


PLANNERS = ("npt", "pft10", "pft30", "pft100", "oracle", "centred", "greedy", "random", "nptroot")


def parse_pft(name: str) -> int | None:
    """N of a PFT-DPW planner name ``pft<N>`` or ``pft<N>rs`` (resampling), else None."""
    core = name[:-2] if name.endswith("rs") else name
    if core.startswith("pft") and core[3:].isdigit() and int(core[3:]) >= 1:
        return int(core[3:])
    return None


def base_name(name: str) -> str | None:
    """The tree planner a ``<base>cem`` name wraps (npt, oracle, pft<N>), else None."""
    if not name.endswith("cem"):
        return None
    base = name[:-3]
    return base if base in ("npt", "oracle") or (parse_pft(base) is not None and not base.endswith("rs")) else None


def is_planner(name: str) -> bool:
    """Whether `make_agent` accepts ``name`` (checked without building an agent)."""
    return name in PLANNERS or parse_pft(name) is not None or base_name(name) is not None


def search_settings(settings: dict[str, Any] | None) -> tuple[DPWConfig, dict[str, Any]]:
    """The `DPWConfig` and `make_agent` rollout keywords of ``settings``: the named set
    ``settings["preset"]`` (`SEARCH_PRESETS`; default `DEFAULT_SEARCH`) with the other fields
    replaced. ValueError names a bad key or value.

    Example: ``search_settings({"preset": "alg1", "k_action": 2.0})``.
    """
    settings = dict(settings or {})
    name = settings.pop("preset", DEFAULT_SEARCH)
    if name not in SEARCH_PRESETS:
        raise ValueError(f"unknown search preset {name!r}; choose from {', '.join(SEARCH_PRESETS)}")
    base_dpw, base_rollout = SEARCH_PRESETS[name]
    dpw_fields = {f.name for f in dataclasses.fields(DPWConfig)} - {"num_simulations", "time_budget"}
    unknown = set(settings) - dpw_fields - set(base_rollout)
    if unknown:
        raise ValueError(f"unknown search setting(s) {sorted(unknown)}; choose from "
                         f"{sorted(dpw_fields | set(base_rollout) | {'preset'})}")
    dpw = base_dpw.replace(**{k: v for k, v in settings.items() if k in dpw_fields})
    rollout = {**base_rollout, **{k: v for k, v in settings.items() if k in base_rollout}}
    PushProblem.check_rollout(**rollout)
    return dpw, rollout


_UNSET = object()  # a `make_agent` rollout keyword not given: the search preset's value


def make_agent(name: str, table: Table, models: Models, budget: float | None = None, dpw: DPWConfig | None = None,
               *, search: str | None = None, rollout_depth: int = _UNSET, rollout_policy: str = _UNSET,
               rollout_candidates: int = _UNSET, rollout_extra: int | None = _UNSET, leaf_value: str = _UNSET,
               leaf_speed: float = _UNSET, observed_start: bool = _UNSET, decoder_calibration: bool = _UNSET,
               fall_at_com: bool = _UNSET, resample_particles: bool = _UNSET,
               offset_fraction: float = _UNSET, npt_latent: str = _UNSET, fall_margin: float = _UNSET,
               rollout_model: str = _UNSET, rollout_draws: str = _UNSET, npt_history: int = _UNSET,
               aimed_fraction: float = _UNSET, max_history: int = 10,
               filter_config: ParticleFilterConfig = ParticleFilterConfig()):
    """An agent by name: ``npt``, ``pft<N>`` (N particles; ``pft<N>rs`` with resampling),
    ``oracle``, ``centred`` (the oracle's search with its one particle at COM (0, 0): a planner
    that assumes a uniform block, the baseline of what a belief is worth), ``greedy``, ``random``,
    ``nptroot`` (NPT-DPW with the root's q(z | h) at every depth: the ablation of the in-tree
    belief update), or ``<npt|oracle|pft<N>>cem``: that planner's belief with open-loop CEM over
    push sequences instead of the tree (`npdpw.pushing.cem`; angle-only actions).

    The action follows the models (`Models.action_dim`): world angles, or (world angle, offset)
    for models trained on contact offsets (``offset_fraction``: the share of the face's reach the
    offsets are sampled in); an object family with offsets is refused.

    ``search`` names the search settings (`SEARCH_PRESETS`: "lookahead", the default, "alg1",
    the paper's Algorithm 1, "lookahead_fast", NPT-DPW's cheaper simulations, or "lookahead_fast2", cheaper again); ``dpw`` replaces its `DPWConfig` and the rollout keywords
    (`PushProblem`'s fields) its rollout. ``budget`` is the planning time per push [s] (overrides
    the budget of ``dpw``). Raises ValueError for an unknown name or a model the planner needs but lacks.
    """
    given = {k: v for k, v in dict(rollout_depth=rollout_depth, rollout_policy=rollout_policy,
                                   rollout_candidates=rollout_candidates, rollout_extra=rollout_extra,
                                   leaf_value=leaf_value, leaf_speed=leaf_speed,
                                   observed_start=observed_start, decoder_calibration=decoder_calibration,
                                   fall_at_com=fall_at_com, resample_particles=resample_particles,
                                   offset_fraction=offset_fraction, npt_latent=npt_latent,
                                   fall_margin=fall_margin, rollout_model=rollout_model,
                                   rollout_draws=rollout_draws, npt_history=npt_history,
                                   aimed_fraction=aimed_fraction).items()
             if v is not _UNSET}
    base = base_name(name)
    if base is not None and given.get("leaf_value") == "learned":
        raise ValueError(f"planner {name!r}: leaf_value 'learned' is for the tree planners (CEM's push sequences "
                         "carry no particle or z to read)")
    if base is not None:  # <tree planner>cem: the same belief, CEM over push sequences instead of the tree
        return CEMAgent(make_agent(base, table, models, budget, dpw, search=search, **given,
                                            max_history=max_history, filter_config=filter_config))
    base_dpw, base_rollout = search_settings(None if search is None else {"preset": search})
    dpw = base_dpw if dpw is None else dpw
    action_dim = models.action_dim
    if action_dim == 2 and models.sim.family is not None:
        raise ValueError(f"planner {name!r}: contact-offset actions (action_dim 2) are not supported for the box object "
                         "family (each object's face reach differs); use a single-block run or the shape family")
    shapes = {} if models.sim.shapes is None else {"yaw_period": 2 * math.pi}  # sampled outlines: no symmetry
    rollout = {**base_rollout, **given}
    if rollout["leaf_value"] == "learned" and name in ("greedy", "random"):
        rollout["leaf_value"] = "geodesic"  # they read no leaf value (greedy scores Eq. 1 one push ahead)
    elif rollout["leaf_value"] == "learned":
        kind = "pnp" if name in ("npt", "nptroot") else "supervised"
        rollout["value_net"] = models.value_pnp if kind == "pnp" else models.value_sup
        if rollout["value_net"] is None:
            raise ValueError(f"planner {name!r}: leaf_value 'learned' needs the run's leaf value network of the "
                             f"{kind} model (value/{kind}.npz; train it with python train.py --preset value)")
    if rollout["rollout_model"] == "distilled" and name in ("npt", "nptroot"):
        rollout["rollout_net"] = models.rollout_pnp
        if models.rollout_pnp is None:
            why = f" ({models.rollout_pnp_note})" if models.rollout_pnp_note else ""
            raise ValueError(f"planner {name!r}: rollout_model 'distilled' needs the run's distilled rollout decoder"
                             f"{why}; train it with python train.py --preset rollout_decoder [--overwrite]")
    elif rollout["rollout_model"] == "distilled":
        rollout["rollout_model"] = "model"  # no PNP rollout to replace: the particle planners and baselines
    if action_dim == 3 and models.sim.shapes is None:
        raise ValueError(f"planner {name!r}: pushes of chosen length (action_dim 3) are for the shape family only")
    lengths = {} if action_dim < 3 else {"length_range": models.length_range}
    problem = PushProblem(table, models.sim.com_range, discount=dpw.discount, action_dim=action_dim,
                          **rollout, **shapes, **lengths)

    def need(model, what):
        if model is None:
            raise ValueError(f"planner {name!r} needs the {what} model")
        return model

    sim = models.sim
    pnp = models.planner_pnp(problem)
    if name in ("npt", "nptroot"):
        return NPTAgent(problem, need(pnp, "PNP"), dpw, budget, max_history, sim=sim,
                        update_in_tree=name == "npt")
    if name == "oracle":
        return PFTAgent(problem, need(models.sup, "supervised"), 1, dpw, budget, filter_config, oracle=True, sim=sim)
    if name == "centred":
        return PFTAgent(problem, need(models.sup, "supervised"), 1, dpw, budget, filter_config, sim=sim, centred=True)
    n = parse_pft(name)
    if n is not None:
        # pft<N>rs resamples; so does pft<N> (N > 1) where the search says so (the lookahead preset,
        # issue 27) and no filter was given, except for a family (the jitter is for COMs only).
        by_setting = (problem.resample_particles and n > 1 and sim.family is None and sim.shapes is None
                      and filter_config == ParticleFilterConfig())
        fcfg = RESAMPLING_FILTER if name.endswith("rs") or by_setting else filter_config
        if name.endswith("rs") and (sim.family is not None or sim.shapes is not None):
            raise ValueError(f"planner {name!r}: the resampling filter's jitter is set for COM particles only, "
                             "not an object family's (COM, friction, mass)")
        agent = PFTAgent(problem, need(models.sup, "supervised"), n, dpw, budget, fcfg, sim=sim)
        agent.name = name
        return agent
    if name == "greedy":
        return GreedyAgent(problem, need(pnp, "PNP"), max_history=max_history, sim=sim)
    if name == "random":
        return RandomAgent(problem)
    raise ValueError(f"unknown planner {name!r}; choose from {', '.join(PLANNERS)} (or pft<N>, pft<N>rs for N particles; npt, oracle or pft<N> + cem for open-loop CEM)")
