"""Controllers. Every controller is ``policy(params, observation) -> action``."""

from .baseline import BaselineParams, baseline_policy
from .observation import Observation, observe

__all__ = ["BaselineParams", "Observation", "baseline_policy", "observe"]
