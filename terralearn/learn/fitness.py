"""Fitness functions (Eqs. 3-7) and the least-squares inverse model (Eqs. 8-10).

All are pure and vmapped over population members by the learner. Fitness is minimised.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .._batching import row_vmap
from ..control import baseline_policy, observe
from ..sensing import wrap_angle
from ..tracks import Track, nearest, point_at


def pose_error(predicted, target) -> Float[Array, "3"]:
    """``target - predicted`` in pose components ``[x, y, psi]``, heading wrapped."""
    e = target[jnp.array([0, 1, 4])] - predicted[jnp.array([0, 1, 4])]
    return e.at[2].set(wrap_angle(e[2]))


def state_error(predicted, target) -> Float[Array, "6"]:
    """``target - predicted`` in all six components, heading wrapped."""
    e = target - predicted
    return e.at[4].set(wrap_angle(e[4]))


def paper_dynamics_fitness(model, context, theta, start, actions, target, weights, periods=None):
    """Eqs. 3-4: propagate from the estimate ``m`` steps back with the applied actions
    ``(m, 2)`` and compare with the current estimate, ``Q = w_s . |s_k - s_hat_k|^2``.
    ``periods`` ``(m,)``: each step's own duration [s] (default: ``context.dt``)."""

    def body(state, inputs):
        action, period = inputs
        if period is None:
            return model.predict(theta, state, action, context), None
        timed = eqx.tree_at(lambda c: c.dt, context, period)
        return model.predict(theta, state, action, timed), None

    predicted, _ = jax.lax.scan(body, start, (actions, periods))
    return state_fitness(predicted, target, weights)


def state_fitness(predicted, target, weights):
    """Eq. 4's score of a propagated state: ``w_s . |s_k - s_hat_k|^2`` (+inf if not
    finite)."""
    q = jnp.sum(weights * state_error(predicted, target) ** 2)
    return jnp.where(jnp.isfinite(q), q, jnp.inf)


def window_dynamics_fitness(predicted, targets, valid, weights):
    """The evidence-accumulating extension: mean over the last ``W`` transitions of the
    one-step pose prediction error, ``mean_j w_s . |pose_j - f(theta, s_{j-1}, a_{j-1})|^2``.

    ``predicted`` ``(W, 6)`` are the member's one-step predictions, each from a start whose
    velocities are the learner's model-based ones (``docs/learner.md``); ``valid`` masks
    transitions not yet observed."""
    err = jax.vmap(pose_error)(predicted, targets)
    q = jnp.sum(jnp.where(valid[:, None], weights * err**2, 0.0)) / jnp.maximum(jnp.sum(valid), 1)
    return jnp.where(jnp.isfinite(q), q, jnp.inf)


def reference_ahead(track: Track, position, distance):
    """The reference waypoint ``r_{k+n}``: the track point ``distance`` [m] beyond the
    point nearest ``position``."""
    return point_at(track, nearest(track, position).arc + distance)[0]


def rollout_origins(track: Track, start, desired_speed, look_ahead, horizon: int, context):
    """What the control rollouts take from their start states alone, ``(S, ...)`` for
    ``start`` ``(6,)`` or ``(S, 6)``: the observation at each start (the first step's, the
    same for every candidate) and the reference waypoint ``r_{k+n}``, the track point
    ``V_d n dt`` beyond the point nearest the start.

    Computed once per start and passed to :func:`control_fitness` as ``origins``, they are
    not recomputed for every candidate: under a batch of rovers the learner's map over
    candidates repeats whatever it closes over for each candidate row, so a nearest-point
    search on the start there ran once per candidate."""
    starts = jnp.atleast_2d(start)
    cg_to_rear = context.vehicle.cg_to_rear
    distance = desired_speed * horizon * context.dt

    def one(s):
        obs = observe(track, s, desired_speed, look_ahead, context.slope, cg_to_rear)
        return obs, reference_ahead(track, s[:2], distance)

    return jax.vmap(one)(starts)


def control_fitness(
    model,
    context,
    policy,
    theta_model,
    theta_policy,
    start,
    track: Track,
    desired_speed,
    look_ahead,
    horizon: int,
    weights,
    gain_weights,
    baseline=None,
    use_baseline=False,
    origins=None,
):
    """Eqs. 5-7: roll the learned model ``horizon`` (``n``) steps from ``start`` under the
    candidate policy (closed loop: the observation is recomputed at every predicted
    state) and compare with the reference waypoint and speed at ``k + n``:
    ``C = w_r . |r_{k+n} - s'_{k+n}|^2 + w_K . theta_K^2``, with ``r = [x_r, y_r, V_d]``
    against ``[x', y', V' . b1]``. ``start`` may be ``(S, 6)``: the tracking term is then
    the mean over those start states (the extension of ``docs/learner.md``).

    With ``baseline`` (:class:`~terralearn.control.BaselineParams`) and ``use_baseline``
    true (it may be traced, so one vmapped call scores the candidates and the baseline
    side by side), the baseline's Eq. 11 acts in the rollout instead of the policy.
    ``origins`` is :func:`rollout_origins` of the same starts (computed here if not
    given)."""
    if horizon < 1:
        raise ValueError(f"control_horizon: {horizon} steps; the rollouts need at least 1")
    cg_to_rear = context.vehicle.cg_to_rear
    if origins is None:
        origins = rollout_origins(track, start, desired_speed, look_ahead, horizon, context)

    def act(obs):
        action = policy.action(theta_policy, obs)
        if baseline is not None:
            action = jnp.where(use_baseline, baseline_policy(baseline, obs), action)
        return context.vehicle.clip_action(action)

    def body(state, _):
        obs = observe(track, state, desired_speed, look_ahead, context.slope, cg_to_rear)
        return model.predict(theta_model, state, act(obs), context), None

    def tracking(start, first_observation, reference):
        after_first = model.predict(theta_model, start, act(first_observation), context)
        final, _ = jax.lax.scan(body, after_first, None, length=horizon - 1)
        b1 = jnp.stack([jnp.cos(final[4]), jnp.sin(final[4])])
        errors = jnp.stack(
            [reference[0] - final[0], reference[1] - final[1], desired_speed - final[2:4] @ b1]
        )
        return jnp.sum(weights * errors**2)

    starts = jnp.atleast_2d(start)
    # row_vmap: under the learner's map over candidates (and a batch's over rovers) the
    # starts merge into one flat row axis, not a trailing axis of one start
    tracked = row_vmap(tracking, (0, 0, 0))(starts, *origins)
    c = jnp.mean(tracked) + jnp.sum(gain_weights * theta_policy**2)
    return jnp.where(jnp.isfinite(c), c, jnp.inf)


def inverse_model(
    features: Float[Array, "H F"],
    actions: Float[Array, "H A"],
    valid: Bool[Array, " H"],
    ridge=1e-6,
) -> Float[Array, "A F"]:
    """Eqs. 8-10: the least-squares linear map ``K`` with ``a ~ K x`` over the valid rows
    of the last ``h`` steps (a tiny ridge keeps it defined when the features are
    collinear, e.g. a constant slope column)."""
    X = jnp.where(valid[:, None], features, 0.0)
    Y = jnp.where(valid[:, None], actions, 0.0)
    gram = X.T @ X + ridge * jnp.eye(X.shape[1], dtype=X.dtype)
    return (spd_inverse(gram) @ (X.T @ Y)).T


def spd_inverse(A):
    """Inverse of a small symmetric positive-definite matrix by unrolled Gauss-Jordan
    elimination (no pivoting is needed for SPD). For the 2 x 2 to 6 x 6 systems of the
    learner this avoids a LAPACK call per control step."""
    n = A.shape[0]
    M = jnp.concatenate([A, jnp.eye(n, dtype=A.dtype)], axis=1)
    for i in range(n):
        M = M.at[i].set(M[i] / M[i, i])
        M = M - jnp.outer(M[:, i].at[i].set(0.0), M[i])
    return M[:, n:]
