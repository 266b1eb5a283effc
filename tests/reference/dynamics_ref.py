"""Independent NumPy/SciPy reference of the Appendix dynamics (Eqs. 21-35).

Written from the paper's vector equations, not from terralearn's code: contact-point
velocities from ``v_cm + omega x r``, the four friction forces of Eqs. 24-31, forces and
moments summed (Eqs. 32-35). ``sign`` is regularised as ``w / sqrt(w^2 + eps^2)`` with a
tiny ``eps`` and the resulting stiff ODE is integrated with SciPy's Radau at tight
tolerance, one control period at a time (the action is held within a period).
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp


def _cross_z(omega, r):
    """``(omega k) x r`` for an in-plane vector r."""
    return omega * np.array([-r[1], r[0]])


def vector_field(t, s, action, p, eps):
    x, y, vx, vy, psi, omega = s
    phi, omega_w = action
    m, inertia, a, b = p["mass"], p["inertia"], p["cg_to_rear"], p["cg_to_front"]
    rw, hcg, g, delta = p["wheel_radius"], p["cg_height"], p["gravity"], p["slope"]
    mu_s, mu_w = p["mu_s"], p["mu_w"]
    b1 = np.array([np.cos(psi), np.sin(psi)])
    b2 = np.array([-np.sin(psi), np.cos(psi)])
    w1 = np.array([np.cos(psi + phi), np.sin(psi + phi)])
    w2 = np.array([-np.sin(psi + phi), np.cos(psi + phi)])
    v = np.array([vx, vy])
    r_p, r_c = -a * b1, b * b1
    v_p = v + _cross_z(omega, r_p)
    v_c = v + _cross_z(omega, r_c)
    # quasi-static normal loads with pitch load transfer at the cg height
    weight_n = m * g * np.cos(delta)
    along_b1 = np.array([0.0, -m * g * np.sin(delta)]) @ b1
    n_c = min(max((a * weight_n + hcg * along_b1) / (a + b), 0.0), weight_n)
    n_p = weight_n - n_c

    def sgn(w):
        return w / np.sqrt(w * w + eps * eps)

    dv_pb1 = rw * omega_w - v_p @ b1
    dv_cw1 = rw * omega_w - v_c @ w1
    dv_pb2 = v_p @ b2
    dv_cw2 = v_c @ w2
    F_pb1 = mu_w * (dv_pb1 + n_p * sgn(dv_pb1)) * b1  # Eq. 24
    F_cw1 = mu_w * (dv_cw1 + n_c * sgn(dv_cw1)) * w1  # Eq. 26
    F_pb2 = -mu_s * (dv_pb2 + n_p * sgn(dv_pb2)) * b2  # Eq. 28
    F_cw2 = -mu_s * (dv_cw2 + n_c * sgn(dv_cw2)) * w2  # Eq. 30
    gravity = np.array([0.0, -m * g * np.sin(delta)])
    F = F_pb1 + F_cw1 + F_pb2 + F_cw2 + gravity

    def moment(r, f):
        return r[0] * f[1] - r[1] * f[0]

    M = moment(r_p, F_pb1 + F_pb2) + moment(r_c, F_cw1 + F_cw2)
    return np.array([vx, vy, F[0] / m, F[1] / m, omega, M / inertia])


def jacobian(t, s, action, p, eps):
    """Central-difference Jacobian of the vector field (steps well below eps)."""
    jac = np.empty((6, 6))
    for j in range(6):
        step = 1e-9 * max(1.0, abs(s[j]))
        e = np.zeros(6)
        e[j] = step
        jac[:, j] = (
            vector_field(t, s + e, action, p, eps) - vector_field(t, s - e, action, p, eps)
        ) / (2 * step)
    return jac


def rollout(params: dict, state0, actions, dt: float, eps: float = 1e-6, rtol=1e-9, atol=1e-11):
    """Reference trajectory, shape (T+1, 6), each action held for ``dt`` seconds."""
    states = [np.asarray(state0, float)]
    for k, action in enumerate(np.asarray(actions, float)):
        sol = solve_ivp(
            vector_field,
            (k * dt, (k + 1) * dt),
            states[-1],
            method="Radau",
            args=(action, params, eps),
            jac=jacobian,
            rtol=rtol,
            atol=atol,
        )
        if not sol.success:
            raise RuntimeError(sol.message)
        states.append(sol.y[:, -1])
    return np.stack(states)
