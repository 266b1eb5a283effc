"""The stick/slip time-stepper: one control period of the Appendix dynamics.

The vector field (loads, Jacobian, gravity: :mod:`.vehicle`) is kept apart from this
integrator, in the way of diffrax. Each substep of length ``h = dt / substeps`` is a
velocity-level implicit (Moreau) step for the friction:

1. sample the terrain at the current position and time; compute normal loads;
2. solve the implicit friction problem for ``u+`` (:mod:`.friction`);
3. advance the pose with the mean of the old and new velocity, ``q+ = q + h (u + u+) / 2``
   (``pose_update="trapezoid"``, the default), or with the new one, ``q+ = q + h u+``
   (``"euler"``: semi-implicit Euler, terralearn's stepper up to stop 41). The velocity is
   first order either way (the stick/slip transitions); the pose over one control period
   is much closer to the continuous motion with the trapezoid, and a learner's model
   fitted to the continuous motion is biased by the Euler pose update (``docs/model.md``
   section 3).

The friction problem is solved in body coordinates (velocities along ``b1, b2`` and the
yaw rate). There the contact Jacobian depends on the steering angle alone, so with the
action held over the control period (zero-order hold, Appendix simplification 2:
commands act instantaneously) the matrices of the friction problem change only where the
friction coefficients do: on a uniform terrain they are formed once per period, not once
per substep. The step is the same as in plane coordinates: ``M = diag(m, m, I)`` is
invariant under the rotation (``docs/model.md`` section 3).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from .._types import Action, ContactFlags, Contacts, Scalar, State
from .friction import scaled_gauss_seidel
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


def _dot(row, u):
    """``row . u`` for a row of Python floats and arrays; exact 0 and 1 entries are
    skipped, so the constant entries of the body-frame Jacobian cost nothing."""
    total = None
    for r, x in zip(row, u, strict=True):
        if isinstance(r, float) and r == 0.0:
            continue
        term = x if isinstance(r, float) and r == 1.0 else r * x
        total = term if total is None else total + term
    return 0.0 if total is None else total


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


class _Friction(NamedTuple):
    """The friction problem's matrices for one set of viscous coefficients ``c`` (Eq. 21's
    ``mu`` where tied), in body coordinates: ``H^-1`` with ``H = M + h J^T diag(c) J``,
    ``G_i = h H^-1 J_i^T``, the Delassus matrix ``W = J G^T`` with its rows divided by
    their diagonal entries (``coupling``, for :func:`.friction.scaled_gauss_seidel`), those
    reciprocals, and the rim-speed term ``h J^T diag(c) v_rim`` of the right-hand side."""

    H_inv: list
    G: list
    coupling: list
    inv_diag: list
    rim_term: list


def _friction(vehicle: Vehicle, rows, v_rim, mu, h) -> _Friction:
    m, inertia = vehicle.mass, vehicle.inertia
    H = [[0.0] * 3 for _ in range(3)]
    rim_term = [0.0] * 3
    for i, r in enumerate(rows):
        for p in range(3):
            rim_term[p] = rim_term[p] + h * mu[i] * v_rim[i] * r[p]
            for q in range(p, 3):
                H[p][q] = H[p][q] + h * mu[i] * r[p] * r[q]
    H[0][0] = H[0][0] + m
    H[1][1] = H[1][1] + m
    H[2][2] = H[2][2] + inertia
    H_inv = _symmetric_inverse_3x3(H[0][0], H[0][1], H[0][2], H[1][1], H[1][2], H[2][2])
    G = [[h * sum(H_inv[p][q] * r[q] for q in range(3)) for p in range(3)] for r in rows]
    upper = {(i, j): _dot(rows[i], G[j]) for i in range(4) for j in range(i, 4)}
    inv_diag = [1.0 / upper[i, i] for i in range(4)]
    coupling = [[upper[min(i, j), max(i, j)] * inv_diag[i] for j in range(4)] for i in range(4)]
    return _Friction(H_inv, G, coupling, inv_diag, rim_term)


def _distinct(tree):
    """``tree``'s distinct leaves (a list, each array once however often the tree holds it)
    and the function that rebuilds the tree from such a list."""
    leaves, treedef = jax.tree.flatten(tree)
    slot, arrays, pattern = {}, [], []
    for leaf in leaves:
        if id(leaf) not in slot:
            slot[id(leaf)] = len(arrays)
            arrays.append(leaf)
        pattern.append(slot[id(leaf)])
    return arrays, lambda given: jax.tree.unflatten(treedef, [given[i] for i in pattern])


POSE_UPDATES = ("trapezoid", "euler")


class MoreauStepper(eqx.Module):
    """Velocity-level implicit (Moreau) stepper for the set-valued friction of Eq. 21.

    Attributes
    ----------
    substeps : substeps per control period (static). Default 100, i.e. 2 ms at
        ``dt = 0.2 s``.
    sweeps : projected Gauss-Seidel sweeps per substep (static), warm-started from the
        previous substep.
    pose_update : ``"trapezoid"`` (default) or ``"euler"`` (static): how a substep
        advances the pose from the velocities (module docstring).
    """

    substeps: int = eqx.field(static=True, default=100)
    sweeps: int = eqx.field(static=True, default=4)
    pose_update: str = eqx.field(static=True, default="trapezoid")

    def __check_init__(self):
        if self.pose_update not in POSE_UPDATES:
            raise ValueError(
                f"pose_update: {self.pose_update!r} is not one of " + ", ".join(POSE_UPDATES)
            )
        for name in ("substeps", "sweeps"):
            if not getattr(self, name) >= 1:
                raise ValueError(f"{name}: {getattr(self, name)}; must be at least 1")

    def step(
        self, physics: Physics, state: State, action: Action, time: Scalar, dt: Scalar
    ) -> tuple[State, ContactInfo]:
        """Advance ``state`` by one control period ``dt`` [s] with ``action`` held.

        Each substep is written on scalars (Python lists of 0-d arrays): the 3 x 3 and
        4 x 4 algebra is expanded so that, vmapped over many rovers, XLA fuses it into
        vector kernels (``benchmarks/bench_stepper.py`` counts them per substep). The
        heading's ``(cos psi, sin psi)`` is carried from substep to substep by a rotation
        through ``h omega`` (4th-order Taylor), so no trigonometric function runs after the
        first substep. On a terrain whose ``is_uniform`` is true (a :class:`Terrain` without
        patches) the terrain is sampled and the friction matrices formed once per period, in
        the first substep; otherwise at every substep.
        """
        vehicle = physics.vehicle
        h = dt / self.substeps
        a, b = vehicle.cg_to_rear, vehicle.cg_to_front
        rim = vehicle.wheel_radius * action[1]
        v_rim = [rim, 0.0, rim, 0.0]
        m, inertia = vehicle.mass, vehicle.inertia

        def jacobian(steer):
            cos_phi, sin_phi = steer
            return [  # contact Jacobian in body coordinates (rear b1, rear b2, front w1, front w2)
                (1.0, 0.0, 0.0),
                (0.0, 1.0, -a),
                (cos_phi, sin_phi, b * sin_phi),
                (-sin_phi, cos_phi, b * cos_phi),
            ]

        def coefficients(terrain):
            # Coulomb coefficients bound the set-valued part, viscous ones form H (the same
            # where tied, the Appendix's Eq. 21)
            mu = [terrain.mu_w, terrain.mu_s, terrain.mu_w, terrain.mu_s]
            if hasattr(terrain, "viscous"):  # a TerrainSample
                c_s, c_w = terrain.viscous()
            else:  # a user's sample with the Coulomb coefficients only
                c_s, c_w = terrain.mu_s, terrain.mu_w
            return mu, [c_w, c_s, c_w, c_s]

        trapezoid = self.pose_update == "trapezoid"
        uniform = bool(getattr(physics.terrain, "is_uniform", False))
        if uniform:  # a uniform terrain's sample is its own parameters: nothing to compute
            terrain0 = physics.terrain.sample(state[:2], time)
            mu0, c0 = coefficients(terrain0)

        def period_constants():
            # what stays fixed over the period and takes computing: the steering's (cos, sin)
            # and, on uniform ground, the friction matrices. Formed in the first substep (a
            # cond on the substep index), not before the loop, so that they are part of the
            # loop's one compiled kernel (terralearn/_xla.py): before the loop, their few
            # hundred scalar operations ran as some 45 kernels per call (docs/learner.md
            # section 12, twenty-seventh round). The loop carries each distinct array once.
            steer = (jnp.cos(action[0]), jnp.sin(action[0]))
            return steer, (_friction(vehicle, jacobian(steer), v_rim, c0, h) if uniform else None)

        layout = {}  # how the constants' tree is rebuilt from its distinct arrays

        def distinct_constants():  # the same layout at each trace
            arrays, layout["rebuild"] = _distinct(period_constants())
            return arrays

        def substep(s6, sigma, heading, index, steer, fr):
            x, y, vx, vy, psi, omega = s6
            c, s = heading
            rows = jacobian(steer)
            if uniform:
                terrain, mu, visc = terrain0, mu0, c0
            else:
                terrain = physics.terrain.sample(jnp.stack([x, y]), time + index * h)
                mu, visc = coefficients(terrain)
                fr = _friction(vehicle, rows, v_rim, visc, h)
            loads = normal_loads(vehicle, terrain, physics.gravity, psi, sin_psi=s)
            normal = [loads[0], loads[0], loads[1], loads[1]]
            bound = [mu[i] * normal[i] for i in range(4)]
            downhill = h * m * physics.gravity * jnp.sin(terrain.slope)  # impulse along -y
            rhs = [  # M u + h f_g + h J^T diag(mu) v_rim, body coordinates
                m * (c * vx + s * vy) - downhill * s + fr.rim_term[0],
                m * (c * vy - s * vx) - downhill * c + fr.rim_term[1],
                inertia * omega + fr.rim_term[2],
            ]
            u_v = [sum(fr.H_inv[p][q] * rhs[q] for q in range(3)) for p in range(3)]
            q = [(_dot(rows[i], u_v) - v_rim[i]) * fr.inv_diag[i] for i in range(4)]
            sigma = scaled_gauss_seidel(fr.coupling, q, bound, sigma, self.sweeps)
            u = [u_v[p] + sum(sigma[i] * fr.G[i][p] for i in range(4)) for p in range(3)]
            slip = [_dot(rows[i], u) - v_rim[i] for i in range(4)]
            slipping = [jnp.abs(sigma[i]) >= bound[i] for i in range(4)]
            force = [-visc[i] * slip[i] + sigma[i] for i in range(4)]
            vx_new, vy_new = c * u[0] - s * u[1], s * u[0] + c * u[1]
            if trapezoid:
                dx, dy, t = (
                    (h / 2) * (vx + vx_new),
                    (h / 2) * (vy + vy_new),
                    (h / 2) * (omega + u[2]),
                )
            else:
                dx, dy, t = h * vx_new, h * vy_new, h * u[2]
            new_state = (x + dx, y + dy, vx_new, vy_new, psi + t, u[2])
            # rotate (cos psi, sin psi) by the heading's increment t: 4th-order Taylor, no
            # trig in the loop
            t2 = t * t
            cos_t, sin_t = 1.0 - t2 / 2.0 + t2 * t2 / 24.0, t * (1.0 - t2 / 6.0)
            heading = (c * cos_t - s * sin_t, s * cos_t + c * sin_t)
            return new_state, sigma, slip, slipping, force, heading

        def body(carry, index):
            s6, sigma, count, heading, _, _, constants = carry
            constants, heading = jax.lax.cond(
                index == 0,
                lambda _: (distinct_constants(), (jnp.cos(state[4]), jnp.sin(state[4]))),
                lambda c: c,
                (constants, heading),
            )
            steer, fr = layout["rebuild"](constants)
            s6, sigma, slip, slipping, force, heading = substep(
                s6, sigma, heading, index, steer, fr
            )
            count = [count[i] + slipping[i] for i in range(4)]
            return (s6, sigma, count, heading, slip, force, constants), None

        zero = jnp.zeros((), dtype=state.dtype)
        start = tuple(state[i] for i in range(6))
        constants = [jnp.zeros(a.shape, a.dtype) for a in jax.eval_shape(distinct_constants)]
        carry = (start, [zero] * 4, [zero] * 4, (zero, zero), [zero] * 4, [zero] * 4, constants)
        (final, _, count, _, slip, force, _), _ = jax.lax.scan(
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
