"""``benchmarks/oracle.py``: the planner's cost is the simulator's, its steps lower it within
the actuator limits (its true-state run, ``Scenario.known_state``:
``tests/experiment/test_loop.py``; argument errors: ``tests/test_benchmark_cli.py``)."""

import dataclasses

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.best_gains import TERRAINS, on_track_start, scenario_for
from benchmarks.oracle import DISTANCE_SCALE, SPEED_SCALE, OracleMPC
from terralearn.scenario import rollout
from terralearn.tracks import nearest


@pytest.fixture(scope="module")
def oracle():
    scenario = on_track_start(scenario_for(TERRAINS["skid"]))
    model = scenario.replace(stepper=dataclasses.replace(scenario.stepper, substeps=10))
    return OracleMPC(model, horizon=3, iterations=8, learning_rate=0.05)


def test_the_plans_cost_is_the_simulators_rollout(oracle):
    model = oracle.model
    plan = jnp.array([[0.6, 1.5], [-0.1, 2.5], [0.2, 40.0]])  # steering and rate beyond limits
    states = np.asarray(rollout(model, model.start, plan))  # clips to the limits, as the truth
    d, v = [], []
    for s in states[1:]:
        near = nearest(model.track, jnp.asarray(s[:2]))
        d.append(float(near.signed_distance))
        v.append(float(np.asarray(near.tangent) @ s[2:4]))
    rate = np.diff(np.asarray(plan), axis=0)
    want = (
        np.sum((np.array(d) / DISTANCE_SCALE) ** 2)
        + np.sum(((np.array(v) - float(model.desired_speed)) / SPEED_SCALE) ** 2)
        + 0.01 * np.sum(rate**2)
    )
    got = float(eqx.filter_jit(oracle.cost)(plan, model.start, 0.0))
    assert got == pytest.approx(want, rel=1e-4)


def test_planning_lowers_the_cost_and_keeps_to_the_actuator_limits(oracle):
    model = oracle.model
    # a state off the track, heading away from it: the warm start (straight on) is poor
    state = model.start.at[0].add(0.05).at[4].add(0.3)
    plan0 = oracle.init(None, None)
    plan = eqx.filter_jit(oracle.optimise)(plan0, state, 0.0)
    before, after = (float(eqx.filter_jit(oracle.cost)(p, state, 0.0)) for p in (plan0, plan))
    assert after < 0.5 * before
    limits = np.array([float(model.vehicle.max_steer), float(model.vehicle.max_wheel_rate)])
    assert np.all(np.abs(np.asarray(plan)) <= limits + 1e-6)
