import jax
import jax.numpy as jnp
import numpy as np

from terralearn import KalmanFilter, Scenario, SensorNoise, rollout, sensing


def _drive():
    steps = 150
    t = jnp.arange(steps) * 0.2
    actions = jnp.stack([0.3 * jnp.sin(0.3 * t), 2.0 + 0.5 * jnp.sin(0.7 * t)], 1)
    return rollout(Scenario.paper(), jnp.array([0.0, 0.0, 0.0, 0.0, 0.5, 0.0]), actions)


def _filter(measurements):
    filt = KalmanFilter()

    def body(state, z):
        state = sensing.update(filt, state, z, 0.2)
        return state, state.mean

    state0 = sensing.init(filt, measurements[0])
    _, means = jax.lax.scan(body, state0, measurements[1:])
    return jnp.concatenate([state0.mean[None], means])


def test_measurement_noise_has_table_1_statistics():
    noise = SensorNoise()
    keys = jax.random.split(jax.random.key(1), 20000)
    state = jnp.array([1.0, 2.0, 0.0, 0.0, 0.5, 0.0])
    z = jax.vmap(sensing.measure, (0, None, None))(keys, noise, state)
    err = np.asarray(z) - np.array([1.0, 2.0, 0.5])
    np.testing.assert_allclose(err.std(0), [1.3e-4, 1.3e-4, 0.83e-4], rtol=0.03)
    np.testing.assert_allclose(err.mean(0), 0.0, atol=5e-6)
    # explicit keys: same key, same draw
    again = sensing.measure(keys[0], noise, state)
    np.testing.assert_array_equal(np.asarray(again), np.asarray(z[0]))


def test_kalman_filter_recovers_velocities_from_poses():
    truth = _drive()
    keys = jax.random.split(jax.random.key(0), truth.shape[0])
    z = jax.vmap(sensing.measure, (0, None, 0))(keys, SensorNoise(), truth)
    est = np.asarray(_filter(z))
    err = (est - np.asarray(truth))[20:]  # after the start transient
    rmse = np.sqrt((err**2).mean(0))
    assert rmse[0] < 2e-4 and rmse[1] < 2e-4 and rmse[4] < 2e-4  # poses: at noise level
    speed = np.linalg.norm(np.asarray(truth)[20:, 2:4], axis=1).mean()
    assert rmse[2] < 0.1 * speed and rmse[3] < 0.1 * speed  # velocities from poses alone
    assert rmse[5] < 0.05  # yaw rate [rad/s]


def test_missing_or_nan_measurement_is_skipped():
    truth = _drive()
    keys = jax.random.split(jax.random.key(0), truth.shape[0])
    z = jax.vmap(sensing.measure, (0, None, 0))(keys, SensorNoise(), truth)
    z_gaps = z.at[60:63].set(jnp.nan).at[80, 2].set(jnp.inf)
    est = np.asarray(_filter(z_gaps))
    assert np.all(np.isfinite(est))
    # predicting through a 3-step gap keeps the pose close (constant-velocity model)
    assert np.abs(est[61:64, :2] - np.asarray(truth)[61:64, :2]).max() < 0.02
    # and once measurements return, the estimate recovers
    clean = np.asarray(_filter(z))
    np.testing.assert_allclose(est[90:, :2], clean[90:, :2], atol=1e-3)


def test_heading_wraps_across_pi():
    filt = KalmanFilter()
    state = sensing.init(filt, jnp.array([0.0, 0.0, 3.1]))
    for k in range(1, 20):  # yawing at +0.5 rad/s through +pi
        angle = sensing.wrap_angle(3.1 + 0.5 * 0.2 * k)
        state = sensing.update(filt, state, jnp.array([0.0, 0.0, angle]), 0.2)
    assert abs(float(state.mean[5]) - 0.5) < 1e-2
    assert abs(float(sensing.wrap_angle(state.mean[4] - (3.1 + 0.5 * 0.2 * 19)))) < 1e-3


def test_dropout_loses_whole_readings_at_its_rate():
    keys = jax.random.split(jax.random.key(2), 20000)
    z = jnp.tile(jnp.array([1.0, 2.0, 0.5]), (keys.shape[0], 1))
    for rate in (0.0, 0.1, 0.5):
        out = np.asarray(jax.vmap(sensing.drop, (0, None, 0))(keys, SensorNoise(dropout=rate), z))
        lost = np.isnan(out).any(1)
        assert np.all(np.isnan(out[lost])) and np.array_equal(out[~lost], np.asarray(z)[~lost])
        # binomial: within 4 standard deviations of the rate
        assert abs(lost.mean() - rate) <= 4 * np.sqrt(rate * (1 - rate) / keys.shape[0])
