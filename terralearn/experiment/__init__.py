"""Closed-loop experiments: the runner, metrics and single runs."""

from .loop import PolicyController, Trace, closed_loop
from .metrics import Metrics, compute_metrics
from .run import RunResult, default_steps, run_baseline, simulate

__all__ = [
    "Metrics",
    "PolicyController",
    "RunResult",
    "Trace",
    "closed_loop",
    "compute_metrics",
    "default_steps",
    "run_baseline",
    "simulate",
]
