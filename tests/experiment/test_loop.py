import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn import Scenario, rollout
from terralearn.experiment import simulate
from terralearn.experiment.run import baseline_controller

STEPS = 800


@pytest.fixture(scope="module")
def one_lap():
    scenario = Scenario.paper()
    result = simulate(scenario, baseline_controller(), jax.random.key(3), jnp.asarray(1.0), STEPS)
    return scenario, result


def test_baseline_completes_a_lap_close_to_the_track(one_lap):
    scenario, result = one_lap
    m = result.metrics
    assert bool(m.completed) and float(m.laps) == 1.0
    trace = result.trace
    active = np.asarray(trace.active)
    assert np.abs(np.asarray(trace.distance))[active][50:].max() < 0.1
    # metrics agree with a direct recomputation from the trace (Eq. 13, rectangle rule)
    j_r = np.abs(np.asarray(trace.distance))[active].sum() * 0.2
    j_v = np.abs(np.asarray(trace.speed_error))[active].sum() * 0.2
    assert float(m.J_r) == pytest.approx(j_r, rel=1e-5)
    assert float(m.J_v) == pytest.approx(j_v, rel=1e-5)
    assert float(m.sim_time_s) == pytest.approx(active.sum() * 0.2)


def test_trace_is_consistent_with_truth_rollout(one_lap):
    # the recorded truth is the noise-free rollout of the recorded actions
    scenario, result = one_lap
    trace = result.trace
    n = 60
    states = rollout(scenario, trace.truth[0], trace.action[:n])
    np.testing.assert_allclose(np.asarray(states[:n]), np.asarray(trace.truth[:n]), atol=1e-5)
    # measurement noise is at Table 1 level
    err = np.asarray(trace.measurement[:n, :2] - trace.truth[:n, :2])
    assert 0.5e-4 < err.std() < 2.5e-4


def test_vmap_over_seeds_and_terrain_equals_single_runs():
    scenario = Scenario.paper()
    controller = baseline_controller()
    keys = jax.random.split(jax.random.key(0), 3)
    mu_w = jnp.array([1.0, 0.6, 1.4])

    def run(key, mu):
        sc = scenario.replace(mu_w=mu)
        return simulate(sc, controller, key, jnp.asarray(1.0), 120).metrics.J_tot

    batch = np.asarray(jax.vmap(run)(keys, mu_w))
    singles = np.array([float(run(k, m)) for k, m in zip(keys, mu_w, strict=True)])
    np.testing.assert_allclose(batch, singles, rtol=1e-5)
    assert len(set(np.round(batch, 4))) == 3  # the terrains really differ


def test_same_seed_same_numbers():
    scenario = Scenario.paper()
    a = simulate(scenario, baseline_controller(), jax.random.key(5), jnp.asarray(1.0), 100)
    b = simulate(scenario, baseline_controller(), jax.random.key(5), jnp.asarray(1.0), 100)
    np.testing.assert_array_equal(np.asarray(a.trace.truth), np.asarray(b.trace.truth))


def test_rollout_shape_jit_vmap():
    scenario = Scenario.paper()
    actions = jnp.tile(jnp.array([0.1, 1.0]), (7, 1))
    states0 = jnp.zeros((4, 6)).at[:, 4].set(jnp.linspace(0, 3, 4))
    out = jax.jit(jax.vmap(rollout, (None, 0, None)))(scenario, states0, actions)
    assert out.shape == (4, 8, 6)
    np.testing.assert_allclose(
        np.asarray(out[2]), np.asarray(rollout(scenario, states0[2], actions)), atol=1e-6
    )
