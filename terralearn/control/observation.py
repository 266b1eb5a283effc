"""What every controller sees: the state estimate and its relation to the track.

All controllers share one signature, ``policy(params, observation) -> action``
(``docs/model.md``). The observation is computed once per control period from the state
estimate by :func:`observe`; the runner never needs to know which controller it drives.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from .._types import Point, Scalar, State
from ..sensing import wrap_angle
from ..tracks import Track, nearest, point_at


class Observation(eqx.Module):
    """Controller inputs for one control period.

    Attributes
    ----------
    state : state estimate ``[x, y, vx, vy, psi, omega]`` (plane frame).
    alpha : path intersection angle ``alpha`` of Eqs. 12 and 16: angle from the body axis
        ``b1`` to the line from the rear axle to the look-ahead point [rad].
    speed_error : ``Delta V = V_d - V . b1`` of Eqs. 11 and 16 [m/s].
    slope : slope ``delta`` the controller assumes (Eq. 16) [rad].
    distance : signed distance of the centre of mass to the track, positive left [m].
    heading_error : track tangent angle minus heading, wrapped [rad].
    look_ahead_point : the pure-pursuit target [m], plane frame.
    rear_axle : rear-axle position [m], plane frame.
    look_ahead : look-ahead distance ``L_d`` [m].
    reference_bearing : what ``alpha`` would be on the track: the bearing of the
        look-ahead point from the track point nearest the rear axle, relative to the track
        tangent there [rad] (zero on a straight, about ``kappa L_d / 2`` on a curve).
    """

    state: State
    alpha: Scalar
    speed_error: Scalar
    slope: Scalar
    distance: Scalar
    heading_error: Scalar
    look_ahead_point: Point
    rear_axle: Point
    look_ahead: Scalar
    reference_bearing: Scalar


def observe(
    track: Track,
    estimate: State,
    desired_speed: Scalar,
    look_ahead_distance: Scalar,
    slope: Scalar,
    cg_to_rear: Scalar,
) -> Observation:
    """Build the :class:`Observation` from a state estimate.

    ``look_ahead_distance`` [m] is ``L_d`` of Eq. 12, measured along the track from the
    point nearest the rear axle; ``slope`` [rad] is the slope the controller is told.
    """
    psi = estimate[4]
    b1 = jnp.stack([jnp.cos(psi), jnp.sin(psi)])
    rear = estimate[:2] - cg_to_rear * b1
    near_rear = nearest(track, rear)
    target = point_at(track, near_rear.arc + look_ahead_distance)[0]
    to_target = target - rear
    from_track = target - near_rear.point
    reference_bearing = wrap_angle(
        jnp.arctan2(from_track[1], from_track[0])
        - jnp.arctan2(near_rear.tangent[1], near_rear.tangent[0])
    )
    alpha = wrap_angle(jnp.arctan2(to_target[1], to_target[0]) - psi)
    near = nearest(track, estimate[:2])
    tangent_angle = jnp.arctan2(near.tangent[1], near.tangent[0])
    return Observation(
        state=estimate,
        alpha=alpha,
        speed_error=desired_speed - estimate[2:4] @ b1,
        slope=jnp.asarray(slope, float),
        distance=near.signed_distance,
        heading_error=wrap_angle(tangent_angle - psi),
        look_ahead_point=target,
        rear_axle=rear,
        look_ahead=jnp.asarray(look_ahead_distance, float),
        reference_bearing=reference_bearing,
    )
