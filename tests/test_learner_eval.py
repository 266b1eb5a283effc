"""``FrictionModel.pinned`` (``benchmarks/learner_eval.py --known-friction``): the friction
model pinned to the truth keeps every coefficient the dynamics population holds or tries at
the truth."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.learner_eval import TERRAINS
from terralearn import Scenario
from terralearn.control import observe
from terralearn.learn import FrictionModel, Learner


def test_known_friction_pins_members_and_challengers_to_the_truth():
    terrain = TERRAINS["glaze"]
    truth = np.array([terrain["mu_s"], terrain["mu_w"]])
    scenario = Scenario.paper().replace(
        slope=math.radians(terrain["slope"]), mu_s=terrain["mu_s"], mu_w=terrain["mu_w"]
    )
    learner = Learner.for_scenario(scenario, model=FrictionModel.pinned(*truth))
    start = jnp.asarray(scenario.start)
    obs = observe(scenario.track, start, 0.2, 0.5, scenario.terrain.slope, 0.16)
    state = learner.init(jax.random.key(3), obs)
    members = np.asarray(state.dynamics.members)
    # children of a ranked generation: crossover and mutation, drawn by the population
    population = learner.dynamics_population
    ranked = state.dynamics.__class__(
        members=state.dynamics.members,
        fitness=jnp.arange(population.size, dtype=jnp.float32),
        best=state.dynamics.members[0],
        best_fitness=jnp.zeros(()),
        log_step=state.dynamics.log_step,
    )
    injected = state.dynamics.members[: population.injected]
    children = np.asarray(population.ask(jax.random.key(4), ranked, injected).members)
    challengers = np.asarray(learner.challengers_around(state.dynamics.members[0]))
    for held in (members, children, challengers):
        assert held.shape[1] == 2
        np.testing.assert_array_less(np.abs(held / truth - 1.0), 1.0e-3 + 1e-6)
    # the default bounds are wide: the same population without the pin strays far
    wide = Learner.for_scenario(scenario).init(jax.random.key(3), obs).dynamics.members
    assert np.max(np.abs(np.asarray(wide) / truth - 1.0)) > 0.5


def test_pinned_refuses_a_bad_width_or_a_zero_coefficient():
    with pytest.raises(ValueError, match="width"):
        FrictionModel.pinned(0.4, 0.6, width=0.0)
    with pytest.raises(ValueError, match="mu_s, mu_w"):
        FrictionModel.pinned(0.0, 0.6)
