"""The default stepper against an independent NumPy/SciPy reference (issue 2, item 6)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from reference.dynamics_ref import rollout as reference_rollout

from terralearn import MoreauStepper, Scenario, rollout

DT = 0.2
STEPS = 50  # 10 s


def _manoeuvre():
    """Varied manoeuvre on the 30 deg slope: weaving steer, wheel-rate surges that make
    the wheels slip, and a braking period."""
    t = np.arange(STEPS) * DT
    steer = 0.4 * np.sin(0.5 * t)
    wheel = 2.0 + 1.5 * np.sin(1.3 * t) + 3.0 * (np.arange(STEPS) % 7 == 0)
    wheel[30:34] = 0.0
    return np.stack([steer, wheel], 1)


def _params(scenario):
    v, t = scenario.vehicle, scenario.terrain
    return dict(
        mass=v.mass,
        inertia=v.inertia,
        cg_to_rear=v.cg_to_rear,
        cg_to_front=v.cg_to_front,
        wheel_radius=v.wheel_radius,
        cg_height=v.cg_height,
        gravity=scenario.gravity,
        slope=t.slope,
        mu_s=t.mu_s,
        mu_w=t.mu_w,
    )


@pytest.fixture(scope="module")
def reference():
    scenario = Scenario.paper()
    state0 = np.array([0.0, 0.0, 0.0, 0.0, 0.3, 0.0])
    return (
        scenario,
        state0,
        reference_rollout(_params(scenario), state0, _manoeuvre(), DT, eps=1e-5),
    )


def test_default_step_matches_stiff_reference_within_1mm(reference):
    scenario, state0, expected = reference
    states = np.asarray(jax.jit(rollout)(scenario, jnp.asarray(state0), jnp.asarray(_manoeuvre())))
    error = np.linalg.norm(states[:, :2] - expected[:, :2], axis=1)
    assert error.max() < 1e-3
    assert np.abs(states[:, 4] - expected[:, 4]).max() < 1e-3
    # the manoeuvre is not trivial: it travels and turns
    assert np.linalg.norm(expected[-1, :2] - state0[:2]) > 1.0
    assert abs(expected[-1, 4] - state0[4]) > 0.3 or np.abs(expected[:, 5]).max() > 0.3


def test_stepper_converges_at_first_order(reference):
    # Moreau time-stepping is first order through stick/slip transitions: halving the
    # substep roughly halves the error (observed order within [0.7, 1.5]).
    scenario, state0, expected = reference
    errors = []
    for substeps in (25, 50, 100):
        sc = scenario.replace(stepper=MoreauStepper(substeps=substeps))
        states = np.asarray(rollout(sc, jnp.asarray(state0), jnp.asarray(_manoeuvre())))
        errors.append(np.linalg.norm(states[:, :2] - expected[:, :2], axis=1).max())
    orders = [math.log2(errors[i] / errors[i + 1]) for i in range(2)]
    assert all(0.7 < p < 1.5 for p in orders), (errors, orders)


def test_one_period_predictions_of_the_continuous_motion_hold_no_mu_w_bias(reference):
    # One period predicted from each of the reference's states with its action, by the
    # default stepper and by the Euler pose update: the least-squares mu_w of those
    # predictions (mu_s known) is what a learner's model fitted to continuous motion finds.
    # The Euler update places the pose h/2 times each period's velocity change further, in
    # proportion to the period's net force, and mu_w takes it up (-1.6% here); the trapezoid
    # does not (docs/model.md section 3), with the truth's 4 Gauss-Seidel sweeps or the
    # learner's default 2 for this model (LearnerConfig.model_sweeps = "auto").
    from scipy.optimize import minimize_scalar

    from terralearn.dynamics import Physics, Terrain
    from terralearn.learn import Learner

    scenario, _, expected = reference
    starts = jnp.asarray(expected[:-1], jnp.float32)
    actions = jnp.asarray(_manoeuvre(), jnp.float32)
    steppers = {
        "trapezoid": MoreauStepper(),
        "learner": Learner.for_scenario(scenario).context.stepper,
        "euler": MoreauStepper(pose_update="euler"),
    }
    found = {}
    for name, stepper in steppers.items():

        @jax.jit
        def positions(mu_w, stepper=stepper):
            terrain = Terrain(slope=scenario.terrain.slope, mu_s=scenario.terrain.mu_s, mu_w=mu_w)
            physics = Physics(vehicle=scenario.vehicle, terrain=terrain, gravity=scenario.gravity)
            step = lambda s, a: stepper.step(physics, s, a, 0.0, DT)[0]  # noqa: E731
            return jax.vmap(step)(starts, actions)[:, :2]

        def loss(mu_w):
            return float(np.sum((np.asarray(positions(mu_w)) - expected[1:, :2]) ** 2))

        best = minimize_scalar(loss, bounds=(0.8, 1.2), method="bounded", options={"xatol": 1e-5})
        found[name] = best.x / float(scenario.terrain.mu_w) - 1.0
    assert steppers["learner"].sweeps == 2
    assert abs(found["trapezoid"]) < 0.005 and abs(found["learner"]) < 0.005, found
    assert found["euler"] < -0.01, found
