"""The NumPy learner step of ``benchmarks/numpy_learner.py`` does the same work as
terralearn's: its model prediction and its observation agree with terralearn's."""

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.numpy_learner import Model, NumpyLearner, Track
from terralearn import Scenario
from terralearn.control import observe
from terralearn.learn import Learner, LearnerConfig


def test_numpy_model_prediction_matches_terralearn():
    scenario = Scenario.paper()
    learner = Learner.for_scenario(scenario, LearnerConfig.paper())
    rng = np.random.default_rng(0)
    n = 8
    theta = rng.uniform(0.5, 6.0, (n, 2))
    state = np.zeros((n, 6))
    state[:, 0] = rng.uniform(-2, 2, n)
    state[:, 2:4] = rng.normal(0, 0.2, (n, 2))
    state[:, 4] = rng.uniform(-3, 3, n)
    state[:, 5] = rng.normal(0, 0.3, n)
    action = np.stack([rng.uniform(-0.5, 0.5, n), rng.uniform(0, 5, n)], axis=1)
    numerics = learner.context.stepper  # the learner's model: the truth's substeps, 2 sweeps
    ours = Model(scenario, numerics.substeps, numerics.sweeps).predict(theta, state, action)
    predict = jax.vmap(learner.model.predict, (0, 0, 0, None))
    theirs = predict(jnp.asarray(theta), jnp.asarray(state), jnp.asarray(action), learner.context)
    np.testing.assert_allclose(ours, np.asarray(theirs), atol=2e-5)  # float64 vs float32


def test_numpy_observation_matches_terralearn():
    scenario = Scenario.paper()
    numpy_learner = NumpyLearner(scenario)
    states = np.array([[2.1, 0.3, 0.1, 0.15, 1.4, 0.0], [-1.0, -0.9, -0.2, 0.0, 3.0, 0.1]])
    alpha, speed_error, distance = numpy_learner._observe(states)
    for i, s in enumerate(states):
        obs = observe(
            scenario.track,
            jnp.asarray(s),
            scenario.desired_speed,
            scenario.look_ahead,
            scenario.terrain.slope,
            scenario.vehicle.cg_to_rear,
        )
        np.testing.assert_allclose(
            [alpha[i], speed_error[i], distance[i]],
            [float(obs.alpha), float(obs.speed_error), float(obs.distance)],
            atol=1e-5,
        )
    assert Track(scenario).length > 9.0


def test_numpy_learner_steps_give_finite_actions_and_members():
    scenario = Scenario.paper()
    numpy_learner = NumpyLearner(scenario, seed=1)
    from terralearn.experiment.run import baseline_controller, simulate

    trace = simulate(scenario, baseline_controller(), jax.random.key(0), jnp.asarray(1.0), 60).trace
    for k, z in enumerate(np.asarray(trace.measurement)):
        action = numpy_learner.step(z, 0.2 * k)
        assert action.shape == (2,) and np.all(np.isfinite(action))
    assert np.all(np.isfinite(numpy_learner.dyn))
