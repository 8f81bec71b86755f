"""Learning and planning: the Pushing Neural Process, the supervised model, beliefs and search.

The paper's parts, one package each: `models` (the PNP, the supervised model, training, checkpoints),
`search` (the problem-agnostic MCTS-DPW core and particle beliefs), `pushing` (NPT-DPW, PFT-DPW and
the baselines on the pushing POMDP) and `experiment` (the closed-loop sweeps); `analysis` measures
them (figures, context error, throughput, FLOPs).

The jitted inference functions a planner imports (pure functions of split NNX state; shapes in
`npdpw.models.pnp` and `npdpw.models.supervised`) are handed on here by name, loaded on first use:
``import npdpw.experiment`` (a CLI's or a pool worker's start) does not import JAX and Flax.
"""

# name -> (module, attribute): what ``npdpw.<name>`` hands on, imported when first read (PEP 562).
_PNP = ("ACTION_DIM", "HISTORY_DIM", "OUTCOME_DIM", "FeatureStats", "Gaussian", "PNPConfig", "PNPInference", "decode",
        "decode_targets", "encode", "load_pnp", "make_history", "sample_outcome", "save_pnp")
_SUPERVISED = ("SupervisedConfig", "SupervisedInference", "history_log_likelihood", "load_supervised", "log_likelihood",
               "log_likelihood_batch")
_EXPORTS = {**{n: ("npdpw.models.pnp", n) for n in _PNP}, **{n: ("npdpw.models.supervised", n) for n in _SUPERVISED},
            "sample_observation": ("npdpw.models.supervised", "sample"),
            "CheckpointError": ("npdpw.models.checkpoint", "CheckpointError")}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'npdpw' has no attribute {name!r}")
    import importlib

    module, attr = _EXPORTS[name]
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value  # read once: later reads are plain attribute reads
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
