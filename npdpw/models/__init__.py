"""The learned models of the paper (Section IV): the Pushing Neural Process and the supervised model.

One room per part, lowest first; each module imports only those above it, so there is no import
circle:

  checkpoint.py     the safe (npz + JSON header) files and run folders training writes and
                    planning reads (`CheckpointError`, `save_tree`, `load_tree`, `resolve`,
                    `load_run_split`)
  layers.py         the networks' building blocks (`MLP`, `AttentionBlock`)
  shape_encoder.py  the order-free polygon encoder the shape models read an outline through
  pnp.py            the PNP: `PNPConfig`, encoder q(z | history), decoder p(outcome | z, action),
                    ELBO, the jitted inference functions (`encode`, `decode`, `sample_outcome`),
                    the decoder's closed-loop sd factor (`fit_std_scale`)
  supervised.py     the PFT-DPW observation model p(outcome | COM, action) and its likelihoods
  training.py       training both with optax on simulator data (`fit`, `train_run`, the run
                    presets of `train.py`)
  value.py          the leaf value network the search can read instead of a rollout (issue 37):
                    its features, `LeafValueNet`, its checkpoint
  value_training.py its data (the lookahead rollout from many poses and tables), fit and
                    calibration (`train_value`, ``train.py --preset value``). The one module here
                    that reads `npdpw.pushing` (lazily, inside its functions): its targets are
                    the search's own rollouts, `PushProblem.rollout`

The jitted inference functions are also importable from ``npdpw`` itself (``npdpw.encode``).
"""
