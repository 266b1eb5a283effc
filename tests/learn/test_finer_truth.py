"""The learner against a truth integrated more finely than its own model (issue 3,
Calibration): a rover's motion is not its model's discretization, and what the learner reports
must hold there too (``docs/learner.md`` section 4, "A truth finer than the model")."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn import Scenario
from terralearn.dynamics import MoreauStepper
from terralearn.experiment import default_steps, simulate
from terralearn.learn import Learner, LearnerConfig


@pytest.mark.slow
def test_mu_w_and_its_interval_hold_against_a_truth_four_times_finer():
    # the slick terrain of benchmarks/learner_eval.py (15 deg, mu_s = 2, mu_w = 0.4), one lap
    # of three seeds with the truth at 400 substeps and 8 sweeps and the learner's model at its
    # default 100 x 2 (100 x 4 before stop 52): mu_w ends within 0.15% of the truth on these
    # seeds (at 84-85 s; 0.12-0.14% low), inside intervals of +-0.8-1.2% (+-0.6-1.1% with 4
    # sweeps); with the Euler pose update of stop 41 in the model it ended
    # 2.5-2.9% low with intervals of +-0.8-1.1% that missed the truth on all three, each
    # reported identifiable (docs/learner.md section 4)
    truth_mu_w = 0.4
    scenario = Scenario.paper().replace(
        slope=math.radians(15.0),
        mu_s=2.0,
        mu_w=truth_mu_w,
        stepper=MoreauStepper(substeps=400, sweeps=8),
    )
    learner = Learner.for_scenario(scenario, LearnerConfig(), model_stepper=MoreauStepper())
    # the model keeps its own numerics: 100 substeps, the default's 2 sweeps
    assert learner.context.stepper == MoreauStepper(sweeps=2)
    steps = default_steps(scenario, 1)
    laps = jnp.asarray(1.0)
    run = jax.jit(jax.vmap(lambda k: simulate(scenario, learner, k, laps, steps)))
    result = run(jax.random.split(jax.random.key(0), 3))
    est = result.trace.controller.estimates
    last = np.asarray(result.trace.active).sum(axis=1) - 1
    seeds = np.arange(3)
    value = np.asarray(est.value)[seeds, last, 1]
    low, high = np.asarray(est.low)[seeds, last, 1], np.asarray(est.high)[seeds, last, 1]
    identifiable = np.asarray(est.identifiable)[seeds, last, 1]
    assert identifiable.all()
    np.testing.assert_allclose(value, truth_mu_w, rtol=0.01)
    assert ((low <= truth_mu_w) & (truth_mu_w <= high)).all(), (low, value, high)
