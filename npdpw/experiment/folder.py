"""The results folder of a sweep: config.json, results.jsonl (append-only), reading them back."""

from __future__ import annotations

import json
import os
import time
from typing import Any, Iterable

from npdpw.experiment.config import (LEGACY_EXPERIMENT, ExperimentConfig, checkpoint_fingerprint, paper_simulations,
                                     planner_budget, record_key)

VERSION = 1
RESULTS, CONFIG = "results.jsonl", "config.json"


class FolderError(ValueError):
    """The output folder cannot be used: unreadable, or it holds another experiment."""



# DPWConfig fields added after folders were written, at the values that reproduce those folders.
LEGACY_DPW = {"prepare_at": 1}
# Rollout keywords added after folders were written, at the values that reproduce those folders.
LEGACY_ROLLOUT = {"leaf_value": "none", "leaf_speed": 0.1, "observed_start": False, "decoder_calibration": False,
                  "offset_fraction": 0.8, "fall_at_com": False, "resample_particles": False, "npt_latent": "sample",
                  "fall_margin": 0.0, "rollout_model": "model",
                  "rollout_draws": "per_push", "npt_history": 0, "aimed_fraction": 0.0}


def action_dim(config_doc: dict[str, Any]) -> int:
    """The push action a folder's planners ran: 1 (world angle), 2 (angle, contact offset) or 3
    (angle, contact offset, length; issue 45);
    config.json's ``action_dim``, absent (1) in folders from before issue 20."""
    return int(config_doc.get("action_dim", 1))


def _filters_real_pushes(planner: str) -> bool:
    """Whether ``planner``'s records depend on ``observed_start``: PFT-DPW with N particles (and its
    CEM variant) weighs particles by the likelihood of a real push; the oracle's one particle, NPT-DPW
    and greedy do not (the oracle's push angles were checked the same with and without)."""
    from npdpw.pushing import base_name, parse_pft

    return parse_pft(base_name(planner) or planner) is not None


def _reads_particle_com(planner: str) -> bool:
    """Whether ``planner``'s records depend on ``fall_at_com``: the tree planners whose particles
    carry a COM other than the centre's (the oracle, PFT-DPW); centred's is the centre, the PNP
    planners have none, and CEM scores its sequences by the centre."""
    from npdpw.pushing import base_name, parse_pft

    return base_name(planner) is None and (planner == "oracle" or parse_pft(planner) is not None)


def _reads_decoder(planner: str) -> bool:
    """Whether ``planner``'s records depend on the PNP decoder's sd (``decoder_calibration``): the
    PNP planners (NPT-DPW, its ablation and CEM variant, greedy) sample outcomes from it."""
    from npdpw.pushing import base_name

    return (base_name(planner) or planner) in ("npt", "nptroot", "greedy")


def _runs_npt_tree(planner: str) -> bool:
    """Whether ``planner``'s records depend on ``prepare_at``, ``rollout_model``, ``rollout_draws``
    and ``npt_history`` (issue 37): NPT-DPW's tree search and its ablation; CEM over the NPT belief
    neither expands nodes nor rolls out, and the particle planners roll out on their own."""
    return planner in ("npt", "nptroot")


def decoder_std_scale(config_doc: dict[str, Any]) -> list[float] | None:
    """The decoder sd factor a folder's PNP planners ran with: ``pnp_std_scale`` in config.json
    (None, or absent in a folder from before, means the decoder as trained)."""
    return config_doc.get("pnp_std_scale")


def _first_difference(a: dict, b: dict) -> str | None:
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            return f"{k}: {b.get(k, '(absent)')!r} here, {a.get(k, '(absent)')!r} in the folder"
    return None


class ResultsFolder:
    """An output folder of one experiment: config.json, results.jsonl (append-only), summaries."""

    def __init__(self, path: str):
        self.path = path
        self.results = os.path.join(path, RESULTS)
        self.config_path = os.path.join(path, CONFIG)

    def check(self, config_doc: dict[str, Any]) -> list[dict[str, Any]]:
        """The records already in the folder, after checking it holds this experiment (or nothing).

        Reads only; raises `FolderError` for a folder that is a file, unreadable, or that holds
        another experiment (named by the first field that differs).
        """
        if os.path.exists(self.path) and not os.path.isdir(self.path):
            raise FolderError(f"{self.path} exists and is not a folder")
        if not os.path.exists(self.config_path):
            if os.path.exists(self.results):
                raise FolderError(f"{self.path} has {RESULTS} but no {CONFIG}: not a folder this tool wrote")
            return []
        theirs = read_config(self.path)
        theirs_exp = {**LEGACY_EXPERIMENT, **theirs.get("experiment", {})}  # folders from before `search`, `fall_test`
        mine_exp = config_doc["experiment"]
        if action_dim(theirs) != action_dim(config_doc):
            names = {1: "world angle", 2: "angle and contact offset", 3: "angle, contact offset and push length"}
            raise FolderError(f"{self.path} holds another experiment (action_dim, the push action: "
                              f"{action_dim(config_doc)} ({names.get(action_dim(config_doc), '?')}) here, {action_dim(theirs)} "
                              f"({names.get(action_dim(theirs), '?')}) in the folder); use another --out")
        npt_tree = any(_runs_npt_tree(p) for p in mine_exp.get("planners", ()))
        if "dpw" in theirs and "rollout" in theirs:
            # The search settings that ran, not how they were named: {} in a folder from before the
            # defaults changed means that day's defaults, which its config.json resolved.
            diff = _first_difference({k: v for k, v in theirs_exp.items() if k != "search"},
                                     {k: v for k, v in mine_exp.items() if k != "search"})
            theirs_dpw, mine_dpw = {**LEGACY_DPW, **theirs["dpw"]}, dict(config_doc["dpw"])
            theirs_rollout, mine_rollout = {**LEGACY_ROLLOUT, **theirs["rollout"]}, dict(config_doc["rollout"])
            if not npt_tree:  # issue 37's levers reach NPT-DPW's tree and rollout only
                for d in (theirs_dpw, mine_dpw):
                    d.pop("prepare_at", None)
                for d in (theirs_rollout, mine_rollout):
                    d.pop("rollout_model", None)
                    d.pop("rollout_draws", None)
                    d.pop("npt_history", None)
            diff = diff or _first_difference(theirs_dpw, mine_dpw)
            if not any(_filters_real_pushes(p) for p in mine_exp.get("planners", ())):
                for d in (theirs_rollout, mine_rollout):  # no planner reads it: the records do not depend on it
                    d.pop("observed_start", None)
                    d.pop("resample_particles", None)  # likewise: only PFT-DPW with N particles filters
            if not any(_reads_particle_com(p) for p in mine_exp.get("planners", ())):
                for d in (theirs_rollout, mine_rollout):  # likewise: only particles with a COM read it
                    d.pop("fall_at_com", None)
            for d in (theirs_rollout, mine_rollout):  # what counts is the factor it resolved to, below
                d.pop("decoder_calibration", None)
                if action_dim(config_doc) == 1:  # angle-only planners sample no offsets
                    d.pop("offset_fraction", None)
            diff = diff or _first_difference(theirs_rollout, mine_rollout)
            if diff is None and any(_reads_decoder(p) for p in mine_exp.get("planners", ())):
                theirs_scale, mine_scale = decoder_std_scale(theirs), decoder_std_scale(config_doc)
                if theirs_scale != mine_scale:
                    diff = (f"pnp_std_scale (the PNP decoder's sd factor, `decoder_calibration`): {mine_scale!r} here, "
                            f"{theirs_scale!r} in the folder")
        else:
            diff = _first_difference(theirs_exp, mine_exp)
        if diff is None and theirs.get("value_fingerprint") != config_doc.get("value_fingerprint"):
            diff = (f"value_fingerprint (the leaf value network, leaf_value 'learned'): {config_doc.get('value_fingerprint')!r} "
                    f"here, {theirs.get('value_fingerprint')!r} in the folder")
        if (diff is None and npt_tree
                and theirs.get("rollout_decoder_fingerprint") != config_doc.get("rollout_decoder_fingerprint")):
            diff = (f"rollout_decoder_fingerprint (the distilled rollout decoder, rollout_model 'distilled'): "
                    f"{config_doc.get('rollout_decoder_fingerprint')!r} here, {theirs.get('rollout_decoder_fingerprint')!r} "
                    "in the folder")
        if diff is None and theirs.get("checkpoint_fingerprint") != config_doc["checkpoint_fingerprint"]:
            diff = "the checkpoint files differ from the ones its results were planned with"
        if diff is not None:
            raise FolderError(f"{self.path} holds another experiment ({diff}); use another --out")
        return read_records(self.path)

    def create(self, config_doc: dict[str, Any]) -> None:
        """Write config.json (once) and repair a partial last line left by a killed run."""
        os.makedirs(self.path, exist_ok=True)
        if not os.path.exists(self.config_path):
            tmp = self.config_path + ".tmp"
            with open(tmp, "w") as f:
                json.dump(config_doc, f, indent=2)
                f.write("\n")
            os.replace(tmp, self.config_path)
        if os.path.exists(self.results):
            with open(self.results, "rb+") as f:
                data = f.read()
                if data and not data.endswith(b"\n"):  # a write cut short by a kill: never a finished trial
                    f.truncate(data.rfind(b"\n") + 1)

    def append(self, record: dict[str, Any]) -> None:
        """Append one record as one line, flushed and synced (a kill loses at most this line)."""
        line = json.dumps(record, separators=(",", ":")) + "\n"
        with open(self.results, "a") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())


def read_config(path: str) -> dict[str, Any]:
    """config.json of a results folder; `FolderError` if missing or unreadable."""
    p = os.path.join(path, CONFIG)
    try:
        with open(p) as f:
            doc = json.load(f)
    except FileNotFoundError:
        raise FolderError(f"{path} is not a results folder (no {CONFIG})") from None
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FolderError(f"{p} is unreadable ({e})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("experiment"), dict):
        raise FolderError(f"{p} is not an experiment config (no 'experiment' object)")
    return doc


def read_records(path: str) -> list[dict[str, Any]]:
    """The records of results.jsonl (empty when absent). A partial last line (a killed write) is
    skipped; any other bad line raises `FolderError` naming it."""
    p = os.path.join(path, RESULTS)
    if not os.path.exists(p):
        return []
    try:
        with open(p, "rb") as f:
            data = f.read()
    except OSError as e:
        raise FolderError(f"{p} is unreadable ({e})") from None
    lines = data.split(b"\n")
    complete = lines[:-1]  # the last element is "" after a final newline, else a partial line
    records = []
    for i, line in enumerate(complete, 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
            record_key(r)
        except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError):
            raise FolderError(f"{p} line {i} is not a trial record") from None
        records.append(r)
    return records


def latest_by_trial(records: Iterable[dict[str, Any]]) -> dict[tuple, dict[str, Any]]:
    """The last record of each trial (a failed trial re-run with --retry-failed has two)."""
    out: dict[tuple, dict[str, Any]] = {}
    for r in records:
        out[record_key(r)] = r
    return out


def config_document(config: ExperimentConfig, models=None) -> dict[str, Any]:
    """What config.json holds: the experiment (compared on resume), checkpoint fingerprint, the push
    action (``action_dim``, compared on resume), and for the record the simulator config of the
    models and the search settings. ``models``: the checkpoint's `npdpw.pushing.Models` where the
    caller has loaded them (None: loaded here)."""
    from npdpw import pushing

    models = models if models is not None else pushing.load_models(config.checkpoint)
    models_sim = models.sim
    dpw, rollout = pushing.search_settings(config.search)
    scale = models.pnp_std_scale if rollout.get("decoder_calibration") else None
    extra = {}
    if rollout.get("leaf_value") == "learned":  # the leaf value network the planners read (compared on resume)
        extra["value_fingerprint"] = {m: None if net is None else net.fingerprint
                                      for m, net in (("supervised", models.value_sup), ("pnp", models.value_pnp))}
    if rollout.get("rollout_model") == "distilled":  # the network NPT-DPW's rollouts read (compared on resume)
        extra["rollout_decoder_fingerprint"] = None if models.rollout_pnp is None else models.rollout_pnp.fingerprint
    if config.budget_unit == "paper":  # what each planner ran: simulations and batch per budget
        extra["paper_budgets"] = {p: {f"{b:g}": {"num_simulations": paper_simulations(p, b),
                                                 "batch_size": planner_budget(dpw, p, b, config).batch_size}
                                          for b in config.budgets} for p in config.planners}
    return {
        "version": VERSION,
        "experiment": config.to_dict(),
        "checkpoint_fingerprint": checkpoint_fingerprint(config.checkpoint),
        # The push action the models read and the planners plan (compared on resume): 1 the world
        # angle (the paper), 2 (angle, contact offset [m]) with offsets recorded per push, 3 (angle,
        # offset, length [m]) with offsets and lengths recorded per push (issue 45).
        "action_dim": models.action_dim,
        # The push lengths the planners sample in (3-D actions; compared on resume through the checkpoint).
        **({"length_range": list(models.length_range)} if models.action_dim == 3 else {}),
        "sim": models_sim.to_dict(),
        "dpw": dpw.to_dict(),
        "rollout": rollout,
        # The PNP decoder's sd factor the PNP planners run with (None: as trained; compared on resume).
        "pnp_std_scale": None if scale is None else [float(v) for v in scale],
        **extra,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }

