"""Pose measurements and the state estimator (paper Section IV, Table 1).

The rover measures only its pose ``z = [x, y, psi]`` and the time, once per control
period (0.2 s), with white Gaussian noise (Table 1: 1.3e-4 m, 0.83e-4 rad, 1 sigma). The
estimator recovers the full state ``[x, y, vx, vy, psi, omega]`` from those alone: a
linear Kalman filter on a kinematic constant-velocity / constant-yaw-rate model, with
white-noise acceleration as process noise. The filter is written as an optax-style
``init`` / ``update`` pair over an immutable state pytree.

A missing or non-finite measurement component is skipped: the filter only predicts
through it, so the estimate never becomes NaN. The heading innovation is wrapped to
``(-pi, pi]``, so a measured heading in ``(-pi, pi]`` tracks an unwrapped estimate.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._types import Key, Measurement, Scalar, State


def wrap_angle(angle):
    """Wrap an angle to ``(-pi, pi]`` [rad]."""
    return jnp.pi - jnp.mod(jnp.pi - angle, 2.0 * jnp.pi)


class SensorNoise(eqx.Module):
    """Measurement noise (Table 1).

    Attributes
    ----------
    position_std : 1-sigma noise on x and y [m] (1.3e-4).
    heading_std : 1-sigma noise on psi [rad] (0.83e-4).
    dropout : probability that a control period's reading is lost, all three components
        (NaN), independently from period to period; ``[0, 1)``. Not in the paper (0: every
        reading arrives, Table 1's setting); see :func:`drop`.
    """

    position_std: float | Scalar = 1.3e-4
    heading_std: float | Scalar = 0.83e-4
    dropout: float | Scalar = 0.0


def measure(key: Key, noise: SensorNoise, state: State) -> Measurement:
    """A noisy pose measurement ``[x, y, psi]`` of ``state``, heading wrapped."""
    std = jnp.stack(
        [jnp.asarray(noise.position_std, float)] * 2 + [jnp.asarray(noise.heading_std, float)]
    )
    pose = state[jnp.array([0, 1, 4])] + std * jax.random.normal(key, (3,), dtype=state.dtype)
    return pose.at[2].set(wrap_angle(pose[2]))


def drop(key: Key, noise: SensorNoise, measurement: Measurement) -> Measurement:
    """``measurement``, or NaN in every component with probability ``noise.dropout`` (a
    lost reading; the filter then predicts through the period). ``key`` must not be the
    one :func:`measure` drew the noise with."""
    lost = jax.random.uniform(key, dtype=measurement.dtype) < noise.dropout
    return jnp.where(lost, jnp.nan, measurement)


class KalmanFilter(eqx.Module):
    """Constant-velocity Kalman filter for ``[x, y, vx, vy, psi, omega]``.

    Attributes
    ----------
    noise : the measurement noise the filter assumes (defaults: Table 1).
    acceleration_psd : power spectral density of the white-noise linear acceleration
        [m^2/s^3]; large values let the velocity estimate follow the wheel-rate jumps of
        the controllers. Chosen to minimise the velocity RMSE on the paper scenario (see
        ``docs/model.md``).
    yaw_acceleration_psd : the same for the yaw acceleration [rad^2/s^3].
    initial_velocity_std : prior 1-sigma of the velocities at start [m/s, rad/s].
    """

    noise: SensorNoise = eqx.field(default_factory=SensorNoise)
    acceleration_psd: float | Scalar = 0.05
    yaw_acceleration_psd: float | Scalar = 0.5
    initial_velocity_std: float | Scalar = 1.0


class EstimatorState(eqx.Module):
    """Kalman filter state: mean ``(6,)`` and covariance ``(6, 6)``, state ordering."""

    mean: State
    covariance: Float[Array, "6 6"]


_POSE = (0, 1, 4)
_RATE = (2, 3, 5)


def _blocks(filt: KalmanFilter):
    q = jnp.stack(
        [jnp.asarray(filt.acceleration_psd, float)] * 2
        + [jnp.asarray(filt.yaw_acceleration_psd, float)]
    )
    r = jnp.stack(
        [jnp.asarray(filt.noise.position_std, float)] * 2
        + [jnp.asarray(filt.noise.heading_std, float)]
    )
    return q, r**2


def init(filt: KalmanFilter, measurement: Measurement) -> EstimatorState:
    """Start from a first pose measurement, at rest with wide velocity uncertainty.

    A non-finite first measurement component starts at 0 with a 1e3 prior variance."""
    _, r2 = _blocks(filt)
    valid = jnp.isfinite(measurement)
    pose = jnp.where(valid, measurement, 0.0)
    mean = jnp.zeros(6, dtype=pose.dtype).at[jnp.array(_POSE)].set(pose)
    var = jnp.zeros(6, dtype=pose.dtype)
    var = var.at[jnp.array(_POSE)].set(jnp.where(valid, r2, 1e3))
    var = var.at[jnp.array(_RATE)].set(jnp.asarray(filt.initial_velocity_std, float) ** 2)
    return EstimatorState(mean=mean, covariance=jnp.diag(var))


def predict(filt: KalmanFilter, state: EstimatorState, dt: Scalar) -> EstimatorState:
    """Propagate the constant-velocity model over ``dt`` [s]."""
    q, _ = _blocks(filt)
    F = jnp.eye(6, dtype=state.mean.dtype)
    Q = jnp.zeros((6, 6), dtype=state.mean.dtype)
    for i, (p, v) in enumerate(zip(_POSE, _RATE, strict=True)):
        F = F.at[p, v].set(dt)
        Q = Q.at[p, p].set(q[i] * dt**3 / 3)
        Q = Q.at[p, v].set(q[i] * dt**2 / 2)
        Q = Q.at[v, p].set(q[i] * dt**2 / 2)
        Q = Q.at[v, v].set(q[i] * dt)
    return EstimatorState(mean=F @ state.mean, covariance=F @ state.covariance @ F.T + Q)


def correct(filt: KalmanFilter, state: EstimatorState, measurement: Measurement) -> EstimatorState:
    """Sequential scalar updates with each finite measurement component."""
    _, r2 = _blocks(filt)
    mean, cov = state.mean, state.covariance
    for i, p in enumerate(_POSE):
        z = measurement[i]
        valid = jnp.isfinite(z)
        innovation = jnp.where(valid, z, 0.0) - mean[p]
        if p == 4:
            innovation = wrap_angle(innovation)
        gain = cov[:, p] / (cov[p, p] + r2[i])
        new_mean = mean + gain * innovation
        new_cov = cov - jnp.outer(gain, cov[p, :])
        new_cov = 0.5 * (new_cov + new_cov.T)
        mean = jnp.where(valid, new_mean, mean)
        cov = jnp.where(valid, new_cov, cov)
    return EstimatorState(mean=mean, covariance=cov)


def update(
    filt: KalmanFilter, state: EstimatorState, measurement: Measurement, dt: Scalar
) -> EstimatorState:
    """One control period: predict over ``dt`` [s], then correct with ``measurement``."""
    return correct(filt, predict(filt, state, dt), measurement)
