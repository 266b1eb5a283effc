"""terralearn: learn, while driving, how unknown terrain acts on a rover, with models
that print as physics (Zhu et al., "Learned and Controlled Autonomous Robotic
Exploration in an Extreme, Unknown Environment")."""

from .control import BaselineParams, Observation, baseline_policy, observe
from .dynamics import MoreauStepper, Patches, Physics, Terrain, Vehicle
from .experiment import Metrics, PolicyController, Trace, closed_loop, compute_metrics, simulate
from .learn import Learner, LearnerConfig, OnlineLearner
from .scenario import Scenario, rollout
from .sensing import KalmanFilter, SensorNoise
from .tracks import Track

__version__ = "0.1.0"

__all__ = [
    "BaselineParams",
    "KalmanFilter",
    "Learner",
    "LearnerConfig",
    "Metrics",
    "MoreauStepper",
    "Observation",
    "OnlineLearner",
    "Patches",
    "Physics",
    "PolicyController",
    "Scenario",
    "SensorNoise",
    "Terrain",
    "Trace",
    "Track",
    "Vehicle",
    "baseline_policy",
    "closed_loop",
    "compute_metrics",
    "observe",
    "rollout",
    "simulate",
]
