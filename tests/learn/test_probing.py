"""Probing (an option, ``LearnerConfig.probe_after``): the baseline's wheel-rate steps when
a learned coefficient's evidence has gone stale, and the located evidence started again on
other ground (``docs/learner.md`` section 16)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn import Scenario
from terralearn.dynamics.terrain import Patches
from terralearn.experiment import simulate
from terralearn.learn import Learner, LearnerConfig

CHANGE_AT, PROBE_AFTER, STEPS = 80.0, 10.0, 800  # s, s, periods (160 s)

# one worker computes the module's drive (split over two, both would)
pytestmark = pytest.mark.xdist_group("probing")


@pytest.fixture(scope="module")
def changed_ground():
    # the paper's ground, then mu_s = 3, mu_w = 0.6 under the whole plane from 80 s, 20 s
    # after the learned policy took over (benchmarks/terrain_change.py's scenario): without
    # probing the learner keeps mu_w = 1 to the end, reported identifiable with an interval
    # that misses 0.6 on every step (benchmarks/RESULTS-terrain-change.md)
    patch = Patches.rectangles(
        [
            {
                "center": (0.0, 0.0),
                "half_size": (1e3, 1e3),
                "t_start": CHANGE_AT,
                "mu_s": 3.0,
                "mu_w": 0.6,
            }
        ]
    )
    scenario = eqx.tree_at(lambda s: s.terrain.patches, Scenario.paper(), patch)
    learner = Learner.for_scenario(scenario, LearnerConfig(probe_after=PROBE_AFTER))
    result = eqx.filter_jit(lambda k: simulate(scenario, learner, k, jnp.asarray(1e3), STEPS))(
        jax.random.key(5)
    )
    return scenario, result.trace


def test_a_probe_hands_the_wheels_to_the_baseline_at_most_once_per_probe_after(changed_ground):
    scenario, trace = changed_ground
    dt = float(scenario.dt)
    probing = np.asarray(trace.controller.probing)
    acted = np.asarray(trace.acted)
    starts = np.flatnonzero(probing[1:] & ~probing[:-1]) + 1
    assert starts.size >= 2  # probes before the change and after it
    assert (acted[probing] == 0).all()  # the baseline drives through every probe
    assert np.all(np.diff(starts) * dt >= PROBE_AFTER - 1e-6)
    # each probe is probe_time long (2 s) and starts while the learned policy acts
    assert (acted[starts - 1] == 1).all()
    assert probing[starts[0] : starts[0] + 10].all() and not probing[starts[0] + 10]


def test_the_learner_finds_the_new_ground_and_reports_it_honestly(changed_ground):
    scenario, trace = changed_ground
    t = np.arange(STEPS) * float(scenario.dt)
    est = trace.controller.estimates
    value, low, high = (np.asarray(x)[:, 1] for x in (est.value, est.low, est.high))
    identifiable = np.asarray(est.identifiable)[:, 1]
    changed = np.asarray(trace.controller.ground_changed)
    before = t < CHANGE_AT
    # on the first ground: found, and no change of ground seen
    assert not changed[before].any()
    k = int(CHANGE_AT / float(scenario.dt)) - 1
    assert identifiable[k] and value[k] == pytest.approx(1.0, rel=0.05)
    # the change seen within a minute: a probe, then change_steps located steps in a row
    # outside the gate, which one probe does not always give (this seed: the fourth probe
    # after the change, 46 s; benchmarks/terrain_change.py --probe-after 20: 27-81 s)
    seen = t[changed]
    assert seen.size and CHANGE_AT < seen[0] < CHANGE_AT + 60.0
    # from then on every interval holds the new value; by the end it is found again
    after = t > seen[0]
    assert ((low[after] <= 0.6) & (0.6 <= high[after])).all()
    assert identifiable[-1] and value[-1] == pytest.approx(0.6, rel=0.05)
