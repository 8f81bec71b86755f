"""Learning and planning: the Pushing Neural Process, the supervised model, beliefs, search, planners."""
