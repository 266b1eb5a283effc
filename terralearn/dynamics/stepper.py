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
from .friction import projected_gauss_seidel
from .terrain import Terrain
from .vehicle import Vehicle, normal_loads


def _symmetric_inverse_3x3(a, b, c, d, e, f):
    """Inverse of the symmetric matrix [[a, b, c], [b, d, e], [c, e, f]] (adjugate)."""
    A = d * f - e * e
    B = c * e - b * f
    C = b * e - c * d
    D = a * f - c * c
    E = b * c - a * e
    F = a * d - b * b
    inv_det = 1.0 / (a * A + b * B + c * C)
    return [
        [A * inv_det, B * inv_det, C * inv_det],
        [B * inv_det, D * inv_det, E * inv_det],
        [C * inv_det, E * inv_det, F * inv_det],
    ]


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

    def substep(self, physics: Physics, state, action, time, h, sigma, steer=None, heading=None):
        """One substep of length ``h`` [s] (see the module docstring).

        Written on scalars (Python lists of 0-d arrays): the 3 x 3 and 4 x 4 algebra is
        expanded so that, vmapped over many rovers, XLA fuses it into vector kernels
        (54 per substep on the CPU; ``benchmarks/bench_stepper.py`` counts them).
        ``state`` is ``(x, y, vx, vy, psi, omega)`` and ``sigma`` the 4 Coulomb forces of
        the previous substep (warm start); ``steer`` optionally ``(cos phi, sin phi)``,
        precomputed once per control period, and ``heading`` optionally
        ``(cos psi, sin psi)``, carried from the previous substep. Returns
        ``(state, sigma, slip, slipping, force, heading)``; slip, slipping and force are
        lists over the contacts, heading the new ``(cos psi, sin psi)``.
        """
        vehicle = physics.vehicle
        x, y, vx, vy, psi, omega = state
        omega_w = action[1]
        steer = (jnp.cos(action[0]), jnp.sin(action[0])) if steer is None else steer
        terrain = physics.terrain.sample(jnp.stack([x, y]), time)
        c, s = (jnp.cos(psi), jnp.sin(psi)) if heading is None else heading
        loads = normal_loads(vehicle, terrain, physics.gravity, psi, sin_psi=s)
        mu = [terrain.mu_w, terrain.mu_s, terrain.mu_w, terrain.mu_s]
        normal = [loads[0], loads[0], loads[1], loads[1]]
        bound = [mu[i] * normal[i] for i in range(4)]
        a, b = vehicle.cg_to_rear, vehicle.cg_to_front
        cos_phi, sin_phi = steer
        cw, sw = c * cos_phi - s * sin_phi, s * cos_phi + c * sin_phi  # angle of w1: psi + phi
        rows = [  # contact Jacobian J (rear b1, rear b2, front w1, front w2)
            (c, s, 0.0),
            (-s, c, -a),
            (cw, sw, b * sin_phi),
            (-sw, cw, b * cos_phi),
        ]
        rim = vehicle.wheel_radius * omega_w
        v_rim = [rim, 0.0, rim, 0.0]
        m, inertia = vehicle.mass, vehicle.inertia
        # H = M + h J^T diag(mu) J (symmetric), rhs = M u + h f_g + h J^T diag(mu) v_rim
        H = [[0.0] * 3 for _ in range(3)]
        rhs = [m * vx, m * vy - h * m * physics.gravity * jnp.sin(terrain.slope), inertia * omega]
        for i, r in enumerate(rows):
            for p in range(3):
                rhs[p] = rhs[p] + h * mu[i] * v_rim[i] * r[p]
                for q in range(p, 3):
                    H[p][q] = H[p][q] + h * mu[i] * r[p] * r[q]
        H[0][0] = H[0][0] + m
        H[1][1] = H[1][1] + m
        H[2][2] = H[2][2] + inertia
        H_inv = _symmetric_inverse_3x3(H[0][0], H[0][1], H[0][2], H[1][1], H[1][2], H[2][2])
        u_v = [sum(H_inv[p][q] * rhs[q] for q in range(3)) for p in range(3)]
        G = [[h * sum(H_inv[p][q] * r[q] for q in range(3)) for p in range(3)] for r in rows]
        # Delassus matrix W = J G^T, symmetric: the upper triangle, mirrored
        upper = {
            (i, j): sum(rows[i][p] * G[j][p] for p in range(3))
            for i in range(4)
            for j in range(i, 4)
        }
        W = [[upper[min(i, j), max(i, j)] for j in range(4)] for i in range(4)]
        w_v = [sum(rows[i][p] * u_v[p] for p in range(3)) - v_rim[i] for i in range(4)]
        sigma = projected_gauss_seidel(W, w_v, bound, sigma, self.sweeps)
        u = [u_v[p] + sum(sigma[i] * G[i][p] for i in range(4)) for p in range(3)]
        slip = [sum(rows[i][p] * u[p] for p in range(3)) - v_rim[i] for i in range(4)]
        slipping = [jnp.abs(sigma[i]) >= bound[i] for i in range(4)]
        force = [-mu[i] * slip[i] + sigma[i] for i in range(4)]
        new_state = (x + h * u[0], y + h * u[1], u[0], u[1], psi + h * u[2], u[2])
        # rotate (cos psi, sin psi) by h omega: 4th-order Taylor, no trig in the inner loop
        t = h * u[2]
        t2 = t * t
        cos_t, sin_t = 1.0 - t2 / 2.0 + t2 * t2 / 24.0, t * (1.0 - t2 / 6.0)
        heading = (c * cos_t - s * sin_t, s * cos_t + c * sin_t)
        return new_state, sigma, slip, slipping, force, heading

    def step(
        self, physics: Physics, state: State, action: Action, time: Scalar, dt: Scalar
    ) -> tuple[State, ContactInfo]:
        """Advance ``state`` by one control period ``dt`` [s] with ``action`` held."""
        h = dt / self.substeps
        steer = (jnp.cos(action[0]), jnp.sin(action[0]))

        def body(carry, index):
            s, sigma, count, heading, _, _ = carry
            s, sigma, slip, slipping, force, heading = self.substep(
                physics, s, action, time + index * h, h, sigma, steer, heading
            )
            count = [count[i] + slipping[i] for i in range(4)]
            return (s, sigma, count, heading, slip, force), None

        zero = jnp.zeros((), dtype=state.dtype)
        start = tuple(state[i] for i in range(6))
        heading = (jnp.cos(state[4]), jnp.sin(state[4]))
        carry = (start, [zero] * 4, [zero] * 4, heading, [zero] * 4, [zero] * 4)
        (final, _, count, _, slip, force), _ = jax.lax.scan(
            body, carry, jnp.arange(self.substeps, dtype=state.dtype)
        )
        count = jnp.stack(count)
        info = ContactInfo(
            slip_velocity=jnp.stack(slip),
            force=jnp.stack(force),
            slipping=count > 0,
            slip_fraction=count / self.substeps,
        )
        return jnp.stack(final), info
