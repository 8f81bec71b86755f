"""Open-loop CEM under its old name: it lives in `npdpw.pushing.cem` (issue 26); this module
hands its public names on, so ``from npdpw import shooting`` keeps working."""

from npdpw.pushing.cem import CEMAgent, CEMConfig, cem_iteration
from npdpw.pushing.registry import base_name

__all__ = ["CEMAgent", "CEMConfig", "base_name", "cem_iteration"]
