"""The paper's baseline controller (Section III.C): P speed control and pure pursuit.

Eq. 11, implemented as written: the commanded wheel rate is proportional to the speed
error, ``omega_w = K_p (V_d - V . b1)``. There is no feed-forward term, so at the desired
speed the command is zero (wheels braked): the closed loop settles below ``V_d`` (for
wheels that grip, near ``V = r_w K_p V_d / (1 + r_w K_p)``) and, with the wheel rate
changing only every control period, it oscillates if ``r_w K_p`` is large. This is the
"coarsely tuned" controller the learner is meant to beat; see ``docs/model.md``.

Eq. 12, pure pursuit: ``phi = atan(2 L sin(alpha) / L_d)`` with ``L = a + b`` the
wheelbase and ``L_d`` the look-ahead distance.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .._types import Action, Scalar
from .observation import Observation


class BaselineParams(eqx.Module):
    """Gains of the baseline controller.

    Attributes
    ----------
    speed_gain : ``K_p`` of Eq. 11 [(rad/s) per (m/s)].
    wheelbase : ``L`` of Eq. 12 [m] (default ``a + b`` of the default vehicle).

    The look-ahead distance ``L_d`` is the scenario's ``look_ahead`` (it also defines the
    ``alpha`` every other controller sees) and reaches the policy in the observation.
    """

    speed_gain: float | Scalar = 7.0
    wheelbase: float | Scalar = 0.32


def baseline_policy(params: BaselineParams, observation: Observation) -> Action:
    """Eqs. 11-12: ``[phi, omega_w]`` from the observation (before actuator limits)."""
    steer = jnp.arctan(2.0 * params.wheelbase * jnp.sin(observation.alpha) / observation.look_ahead)
    wheel_rate = params.speed_gain * observation.speed_error
    return jnp.stack([steer, wheel_rate])
