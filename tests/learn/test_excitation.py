"""``LearnerConfig.excitation``: a period-two square wave on the baseline's wheel rate, for a
rover whose state estimate is good enough that Eq. 11 settles and the wheels roll."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn import Scenario
from terralearn.control import baseline_policy, observe
from terralearn.experiment import simulate
from terralearn.learn import Learner, LearnerConfig

pytestmark = pytest.mark.xdist_group("excitation")


def test_excitation_lets_the_true_state_drive_identify_mu_w_before_the_switch():
    # told the true state, the baseline's Eq. 11 settles and the wheels roll: the friction
    # shows in no one-step prediction (benchmarks/excitation.py: mu_w located on 4% of the
    # steps, identifiable at 60 s on no seed). The square wave makes them slip again.
    amplitude = 0.5  # reproduces the alternation the estimator causes (-0.8 to 2.5 rad/s)
    steps = 300  # 60 s: the baseline acts throughout (min_learning_time)
    sc = Scenario.paper().replace(known_state=True)
    learner = Learner.for_scenario(sc, LearnerConfig(excitation=amplitude))
    trace = simulate(sc, learner, jax.random.key(1), jnp.asarray(1.0), steps).trace
    assert not np.any(np.asarray(trace.acted)[:steps] == 1)
    # the command is Eq. 11's on the state the controller was told, plus +-A by period
    obs = jax.vmap(
        lambda s: observe(
            sc.track, s, sc.desired_speed, sc.look_ahead, sc.terrain.slope, sc.vehicle.cg_to_rear
        )
    )(trace.estimate[:steps])
    eq11 = np.asarray(jax.vmap(baseline_policy, (None, 0))(learner.baseline, obs))[:, 1]
    sign = 1.0 - 2.0 * (np.arange(steps) % 2)
    np.testing.assert_allclose(
        np.asarray(trace.action)[:steps, 1], eq11 + amplitude * sign, rtol=1e-5, atol=1e-5
    )
    # and the data now tell mu_w (true value 1.0) by 60 s
    est = trace.controller.estimates
    value, low, high = (float(x[steps - 1, 1]) for x in (est.value, est.low, est.high))
    assert bool(est.identifiable[steps - 1, 1])
    assert low <= 1.0 <= high and value == pytest.approx(1.0, rel=0.05)
    assert np.asarray(trace.controller.located)[100:steps, 1].mean() > 0.5


def test_excitation_must_be_finite_and_not_negative():
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="excitation"):
            Learner.for_scenario(Scenario.paper(), LearnerConfig(excitation=bad))
