"""The stick/slip time-stepper: one control period of the Appendix dynamics.

The vector field (loads, Jacobian, gravity: :mod:`.vehicle`) is kept apart from this
integrator, in the way of diffrax. Each substep of length ``h = dt / substeps`` is a
semi-implicit (symplectic) Euler step with velocity-level implicit friction:

1. sample the terrain at the current position and time; compute normal loads;
2. solve the implicit friction problem for ``u+`` (:mod:`.friction`);
3. advance the pose with the new velocity, ``q+ = q + h u+``.

The action is held constant over the control period (zero-order hold, Appendix
simplification 2: commands act instantaneously).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .._types import Action, ContactFlags, Contacts, Scalar, State
from .friction import solve_box_qp
from .terrain import Terrain
from .vehicle import (
    Vehicle,
    contact_jacobian,
    friction_capacity,
    gravity_force,
    normal_loads,
    surface_velocity,
)


def _inverse_3x3(A):
    """Closed-form inverse of a 3x3 matrix (adjugate / determinant); cheaper than a
    general LU inside the unrolled substep."""
    cof = jnp.stack(
        [
            jnp.cross(A[1], A[2]),
            jnp.cross(A[2], A[0]),
            jnp.cross(A[0], A[1]),
        ]
    )
    det = A[0] @ cof[0]
    return cof.T / det


class Physics(eqx.Module):
    """Everything the truth dynamics depend on: vehicle, terrain and gravity [m/s^2]."""

    vehicle: Vehicle = eqx.field(default_factory=Vehicle)
    terrain: Terrain = eqx.field(default_factory=Terrain)
    gravity: float | Scalar = 9.81


class ContactInfo(eqx.Module):
    """Per-contact diagnostics of one control period, contacts ordered
    (rear b1, rear b2, front w1, front w2).

    Attributes
    ----------
    slip_velocity : slip velocity ``w = J u - v_rim`` at the end of the period [m/s].
    force : friction force at the end of the period (Eq. 21 value) [N].
    slipping : ``True`` where the contact slipped during any substep of the period.
    slip_fraction : fraction of the period's substeps in which the contact slipped.
    """

    slip_velocity: Contacts
    force: Contacts
    slipping: ContactFlags
    slip_fraction: Contacts


class MoreauStepper(eqx.Module):
    """Velocity-level implicit (Moreau) stepper for the set-valued friction of Eq. 21.

    Attributes
    ----------
    substeps : substeps per control period (static). Default 100, i.e. 2 ms at
        ``dt = 0.2 s``.
    sweeps : projected Gauss-Seidel sweeps per substep (static), warm-started from the
        previous substep.
    """

    substeps: int = eqx.field(static=True, default=100)
    sweeps: int = eqx.field(static=True, default=4)

    def substep(self, physics: Physics, state: State, action: Action, time: Scalar, h, sigma):
        """One substep of length ``h`` [s]; returns ``(state, sigma, slip, slipping)``."""
        vehicle = physics.vehicle
        phi, omega_w = action[0], action[1]
        psi = state[4]
        terrain = physics.terrain.sample(state[:2], time)
        loads = normal_loads(vehicle, terrain, physics.gravity, psi)
        mu, bound = friction_capacity(terrain, loads)
        mass = vehicle.mass_diagonal()
        J = contact_jacobian(vehicle, psi, phi)
        rim = surface_velocity(vehicle, omega_w)
        u = state[jnp.array([2, 3, 5])]
        # Implicit viscous part: H u_v = M u_f + h J^T diag(mu) v_rim.
        momentum = mass * u + h * gravity_force(vehicle, terrain, physics.gravity)
        H = jnp.diag(mass) + h * (J.T * mu) @ J
        H_inv = _inverse_3x3(H)
        u_v = H_inv @ (momentum + h * J.T @ (mu * rim))
        G = h * H_inv @ J.T
        W = J @ G
        W = 0.5 * (W + W.T)
        sigma = solve_box_qp(W, J @ u_v - rim, bound, sigma, self.sweeps)
        u_new = u_v + G @ sigma
        slip = J @ u_new - rim
        slipping = jnp.abs(sigma) >= bound
        pose = state[jnp.array([0, 1, 4])] + h * u_new
        new_state = jnp.stack([pose[0], pose[1], u_new[0], u_new[1], pose[2], u_new[2]])
        force = -mu * slip + sigma
        return new_state, sigma, slip, slipping, force

    def step(
        self, physics: Physics, state: State, action: Action, time: Scalar, dt: Scalar
    ) -> tuple[State, ContactInfo]:
        """Advance ``state`` by one control period ``dt`` [s] with ``action`` held."""
        h = dt / self.substeps

        def body(carry, index):
            s, sigma, count = carry
            s, sigma, slip, slipping, force = self.substep(
                physics, s, action, time + index * h, h, sigma
            )
            return (s, sigma, count + slipping), (slip, slipping, force)

        zeros = jnp.zeros(4, dtype=state.dtype)
        (state, _, count), (slip, slipping, force) = jax.lax.scan(
            body, (state, zeros, zeros), jnp.arange(self.substeps, dtype=state.dtype)
        )
        info = ContactInfo(
            slip_velocity=slip[-1],
            force=force[-1],
            slipping=jnp.any(slipping, axis=0),
            slip_fraction=count / self.substeps,
        )
        return state, info
