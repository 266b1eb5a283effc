"""Controllers. Every controller is ``policy(params, observation) -> action``."""

from .baseline import BaselineParams, baseline_policy
from .observation import Observation, observe


def takes(controller, argument: str) -> bool:
    """Whether ``controller.step`` takes the keyword ``argument`` beyond the closed loop's
    three (``terralearn.experiment.loop``): its class says so with ``takes_<argument> =
    True``. The learner takes ``measured`` (whether this period's reading arrived) and
    ``period`` (the duration of the period that ended, where the periods vary)."""
    return bool(getattr(controller, f"takes_{argument}", False))


__all__ = ["BaselineParams", "Observation", "baseline_policy", "observe", "takes"]
