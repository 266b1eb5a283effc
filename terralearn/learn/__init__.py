"""The co-evolving GA learner: operators, populations, models, policies, fitness."""

from . import checkpoint, neural
from .fitness import control_fitness, inverse_model, window_dynamics_fitness
from .learner import Estimates, Learner, LearnerConfig, LearnerInfo, LearnerState, OnlineLearner
from .models import FrictionModel, ModelContext, ViscousCoulombModel
from .policies import GainPolicy, SlopeFramePolicy, TrackFramePolicy, gain_weights_for
from .population import Population, PopulationState

__all__ = [
    "Estimates",
    "FrictionModel",
    "GainPolicy",
    "Learner",
    "LearnerConfig",
    "LearnerInfo",
    "LearnerState",
    "ModelContext",
    "OnlineLearner",
    "Population",
    "PopulationState",
    "SlopeFramePolicy",
    "TrackFramePolicy",
    "ViscousCoulombModel",
    "control_fitness",
    "gain_weights_for",
    "inverse_model",
    "checkpoint",
    "neural",
    "window_dynamics_fitness",
]
