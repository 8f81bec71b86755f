"""Learning and planning: the Pushing Neural Process, the supervised model, beliefs and search.

The jitted inference functions a planner imports (pure functions of split NNX state; shapes in
`npdpw.pnp` and `npdpw.supervised`), and the problem-agnostic search in `npdpw.search`.
"""

from npdpw.checkpoint import CheckpointError
from npdpw.pnp import (
    ACTION_DIM,
    HISTORY_DIM,
    OUTCOME_DIM,
    FeatureStats,
    Gaussian,
    PNPConfig,
    PNPInference,
    decode,
    decode_targets,
    encode,
    load_pnp,
    make_history,
    sample_outcome,
    save_pnp,
)
from npdpw.supervised import (
    SupervisedConfig,
    SupervisedInference,
    history_log_likelihood,
    load_supervised,
    log_likelihood,
    log_likelihood_batch,
)
from npdpw.supervised import sample as sample_observation

__all__ = [
    "ACTION_DIM", "HISTORY_DIM", "OUTCOME_DIM", "CheckpointError", "FeatureStats", "Gaussian", "PNPConfig",
    "PNPInference", "decode", "decode_targets", "encode", "load_pnp", "make_history", "sample_outcome", "save_pnp",
    "SupervisedConfig", "SupervisedInference", "history_log_likelihood", "load_supervised", "log_likelihood",
    "log_likelihood_batch", "sample_observation",
]
