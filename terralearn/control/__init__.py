"""Controllers. Every controller is ``policy(params, observation) -> action``."""

from .baseline import BaselineParams, baseline_policy
from .observation import Observation, observe


def takes(controller, argument: str) -> bool:
    """Whether ``controller.step`` takes the keyword ``argument`` beyond the closed loop's
    three (``terralearn.experiment.loop``): its class says so with ``takes_<argument> =
    True``. The learner takes ``measured`` (whether this period's reading arrived),
    ``period`` (the duration of the period that ended, where the periods vary) and
    ``applied`` (what the rover held over it, where :class:`~terralearn.learn.OnlineLearner`
    is told)."""
    return bool(getattr(controller, f"takes_{argument}", False))


__all__ = ["BaselineParams", "Observation", "baseline_policy", "observe", "takes"]
