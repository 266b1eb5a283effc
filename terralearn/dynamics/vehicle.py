"""The two-wheel (bicycle) rover of the paper's Appendix on an inclined plane.

Parameters and loads; the contact Jacobian, the friction law and the time-stepper are in
:mod:`terralearn.dynamics.stepper` and :mod:`terralearn.dynamics.friction`. Derivation:
``docs/model.md`` section 2.

Conventions
-----------
State ``s = [x, y, vx, vy, psi, omega]``: position of the centre of mass in the plane
frame ``N'`` (x across the slope, y up the slope) [m], its inertial velocity in the same
frame [m/s], heading ``psi`` of the body axis ``b1`` from ``+x`` counter-clockwise [rad]
and yaw rate ``omega`` [rad/s]. Action ``a = [phi, omega_w]``: steering angle of the front
wheel [rad] and the common rate of both wheels [rad/s] (Appendix, Eqs. 24-27).

Contacts are ordered (rear ``b1``, rear ``b2``, front ``w1``, front ``w2``), i.e. the
forces of Eqs. 24, 28, 26, 30.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._types import Scalar
from .terrain import TerrainSample


class Vehicle(eqx.Module):
    """Vehicle parameters (Table 1 where the paper gives them; see ``docs/model.md``).

    Attributes
    ----------
    mass : [kg] (Table 1: 1 kg).
    inertia : yaw inertia about the centre of mass [kg m^2] (not in the paper: a uniform
        0.32 m x 0.20 m plate, ``m (L^2 + W^2) / 12`` = 0.012).
    cg_to_rear : ``a``, centre of mass to rear axle [m] (Table 1: 0.16 m).
    cg_to_front : ``b``, centre of mass to front axle [m] (not in the paper: 0.16 m).
    wheel_radius : ``r_w`` [m] (Table 1: 0.10 m).
    cg_height : height of the centre of mass above the surface [m] (not in the paper:
        0.05 m); sets the static pitch load transfer on the slope.
    max_steer : steering limit ``|phi| <= max_steer`` [rad] (not in the paper: 30 deg).
    max_wheel_rate : wheel-rate limit ``|omega_w| <= max_wheel_rate`` [rad/s] (not in the
        paper: 30 rad/s, i.e. 3 m/s at the rim).
    """

    mass: float | Scalar = 1.0
    inertia: float | Scalar = 0.012
    cg_to_rear: float | Scalar = 0.16
    cg_to_front: float | Scalar = 0.16
    wheel_radius: float | Scalar = 0.10
    cg_height: float | Scalar = 0.05
    max_steer: float | Scalar = 0.5235987755982988
    max_wheel_rate: float | Scalar = 30.0

    @property
    def wheelbase(self) -> Scalar:
        """``L = a + b`` [m]."""
        return self.cg_to_rear + self.cg_to_front

    def clip_action(self, action: Float[Array, "2"]) -> Float[Array, "2"]:
        """Apply the actuator limits; a non-finite command becomes 0 (steer straight,
        wheels braked), the safe state of the actuators."""
        action = jnp.where(jnp.isfinite(action), action, 0.0)
        limits = jnp.stack(
            [jnp.asarray(self.max_steer, float), jnp.asarray(self.max_wheel_rate, float)]
        )
        return jnp.clip(action, -limits, limits)


def normal_loads(
    vehicle: Vehicle, terrain: TerrainSample, gravity: Scalar, psi: Scalar, sin_psi=None
) -> Float[Array, "2"]:
    """Normal forces ``|F_pb3|, |F_cb3|`` on the rear and front wheel [N].

    Quasi-static pitch balance: the weight component normal to the plane,
    ``m g cos(delta)``, split by the lever arms, plus the load transfer of the in-plane
    weight component along ``b1`` acting at the centre-of-mass height ``h``:
    ``N_c = (a m g cos(delta) + h F_g1) / L`` with ``F_g1 = -m g sin(delta) sin(psi)``.
    Facing uphill moves load to the rear wheel. Loads are clipped at 0 (no wheel lift-off
    model; both wheels stay in contact, Appendix simplification 6).
    ``sin_psi`` optionally gives ``sin(psi)`` precomputed (the stepper carries it).
    """
    m, a, h = vehicle.mass, vehicle.cg_to_rear, vehicle.cg_height
    weight_normal = m * gravity * jnp.cos(terrain.slope)
    sin_psi = jnp.sin(psi) if sin_psi is None else sin_psi
    weight_along_b1 = -m * gravity * jnp.sin(terrain.slope) * sin_psi
    front = jnp.clip(
        (a * weight_normal + h * weight_along_b1) / vehicle.wheelbase, 0.0, weight_normal
    )
    return jnp.stack([weight_normal - front, front])


def kinetic_energy(vehicle: Vehicle, state: Float[Array, "6"]) -> Scalar:
    """Translational plus yaw kinetic energy [J]."""
    return (
        0.5 * vehicle.mass * (state[2] ** 2 + state[3] ** 2) + 0.5 * vehicle.inertia * state[5] ** 2
    )


__all__ = [
    "Vehicle",
    "kinetic_energy",
    "normal_loads",
]
