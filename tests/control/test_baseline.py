import jax.numpy as jnp
import numpy as np
import pytest
from reference.pure_pursuit_ref import baseline_action

from terralearn import BaselineParams, Scenario, baseline_policy, observe


@pytest.mark.parametrize(
    "state",
    [
        [2.3, 0.0, 0.0, 0.0, 1.57, 0.0],
        [0.5, 1.1, -0.15, 0.02, 3.3, 0.1],
        [-1.9, -0.3, 0.0, -0.18, -1.6, 0.0],
        [1.0, -0.8, 0.1, 0.05, -0.2, 0.0],
        [0.0, 0.0, 0.2, 0.0, 0.0, 0.0],  # inside the track
    ],
)
def test_baseline_matches_numpy_pure_pursuit(state):
    scenario = Scenario.paper()
    params = BaselineParams(speed_gain=7.0, wheelbase=0.32)
    state = jnp.asarray(state)
    obs = observe(scenario.track, state, scenario.desired_speed, scenario.look_ahead, 0.5, 0.16)
    action = np.asarray(baseline_policy(params, obs))
    expected = baseline_action(
        np.asarray(scenario.track.points), np.asarray(state), 0.2, 0.5, 0.32, 0.16, 7.0
    )
    np.testing.assert_allclose(action, expected, atol=2e-4)


def test_pure_pursuit_steers_towards_the_track():
    scenario = Scenario.paper()
    # outside the ellipse on its right, heading up: the track is to the left -> steer left
    obs = observe(scenario.track, jnp.array([2.3, 0, 0, 0, 1.57, 0]), 0.2, 0.5, 0.5, 0.16)
    assert float(baseline_policy(BaselineParams(), obs)[0]) > 0
    obs = observe(scenario.track, jnp.array([1.7, 0, 0, 0, 1.57, 0]), 0.2, 0.5, 0.5, 0.16)
    assert float(baseline_policy(BaselineParams(), obs)[0]) < 0.3  # less (or right) when inside
