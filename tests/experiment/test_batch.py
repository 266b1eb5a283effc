"""``sweep``: terrains x seeds as one compiled batch, split over devices and in chunks."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn import Scenario
from terralearn.experiment.batch import split_shared, sweep
from terralearn.experiment.convergence import _settle_time, settle_time_masked
from terralearn.experiment.run import baseline_controller, simulate
from terralearn.learn import Learner, LearnerConfig

STEPS = 150
PAPER = Scenario.paper()
ICY = PAPER.replace(slope=math.radians(20.0), mu_s=3.0, mu_w=0.6)


@pytest.fixture(scope="module")
def baseline_sweep():
    controller = baseline_controller()
    results, wall = sweep(
        [PAPER, ICY], [controller, controller], [3, 7, 11], 1, steps=STEPS, summary=None, chunk=2
    )
    return controller, results, wall


def test_a_sweep_run_is_the_single_run_of_its_terrain_and_seed(baseline_sweep):
    controller, results, wall = baseline_sweep
    assert wall > 0.0
    assert results.trace.truth.shape == (2, 3, STEPS, 6)
    for t, scenario in enumerate([PAPER, ICY]):
        for j, seed in enumerate([3, 7, 11]):
            single = simulate(scenario, controller, jax.random.key(seed), jnp.asarray(1.0), STEPS)
            # the same draws and terrain: the same drive to float rounding (batched kernels)
            np.testing.assert_allclose(
                results.trace.truth[t, j], single.trace.truth, atol=1e-3, rtol=0
            )
            np.testing.assert_allclose(results.metrics.J_tot[t, j], single.metrics.J_tot, rtol=1e-4)
    # the terrains differ: on 20 deg with mu_w = 0.6 the same seed drives otherwise
    assert np.abs(results.trace.truth[0, 0] - results.trace.truth[1, 0]).max() > 1e-2


def test_chunks_and_the_remainder_do_not_change_the_runs(baseline_sweep):
    controller, results, _ = baseline_sweep  # a queue through 2 slots
    whole, _ = sweep(
        [PAPER, ICY],
        [controller, controller],
        [3, 7, 11],
        1,
        steps=STEPS,
        summary=None,
        chunk=4,
        schedule="chunks",
    )  # one chunk of 4 and a remainder of 2
    np.testing.assert_allclose(whole.trace.truth, results.trace.truth, atol=1e-3, rtol=0)
    # the default summary keeps the metrics and drops the trace
    reduced, _ = sweep([PAPER, ICY], [controller, controller], [3, 7, 11], 1, steps=STEPS)
    assert reduced.trace is None
    np.testing.assert_allclose(reduced.metrics.J_tot, results.metrics.J_tot, rtol=1e-4)


def test_the_queue_refills_a_slot_whose_run_ended_with_the_next_run():
    # runs of two lengths: at 0.3 m/s the lap takes 401 periods, at 0.2 m/s 601; through 3
    # slots, 10 runs end in another order than they start, each slot driving several
    controller = baseline_controller()
    fast = ICY.replace(desired_speed=0.3)
    seeds = [3, 7, 11, 12, 13]
    options = dict(steps=650, summary=None, chunk=3)
    queued, _ = sweep([PAPER, fast], [controller] * 2, seeds, 1, schedule="queue", **options)
    chunked, _ = sweep([PAPER, fast], [controller] * 2, seeds, 1, schedule="chunks", **options)
    lengths = queued.metrics.sim_time_s / PAPER.dt
    np.testing.assert_allclose(lengths, [[601] * 5, [401] * 5], atol=0.01)
    np.testing.assert_array_equal(queued.trace.active, chunked.trace.active)
    np.testing.assert_allclose(queued.trace.truth, chunked.trace.truth, atol=1e-3, rtol=0)
    np.testing.assert_allclose(queued.metrics.J_tot, chunked.metrics.J_tot, rtol=1e-4)
    # a slot records its run's last period (the lap reached) and nothing after it: the
    # trace beyond is zero, as a single run's, though the slot drove another run meanwhile
    for t in range(2):
        for j in range(5):
            n = int(queued.trace.active[t, j].sum())
            assert not queued.trace.active[t, j, n] and queued.trace.truth[t, j, n, 2] != 0.0
            assert not np.any(queued.trace.truth[t, j, n + 1 :])
    # the final states are each run's own (after its last recorded period)
    np.testing.assert_allclose(
        queued.estimator_state.mean, chunked.estimator_state.mean, atol=1e-3, rtol=0
    )


def test_only_the_leaves_that_differ_between_terrains_are_stacked():
    learners = [Learner.for_scenario(s, LearnerConfig.paper()) for s in (PAPER, ICY)]
    shared, stacked = split_shared([PAPER, ICY])
    # the terrain's slope and friction differ: stacked, one row per terrain
    assert shared.terrain.slope is None and shared.terrain.mu_w is None
    np.testing.assert_allclose(stacked.terrain.mu_w, [1.0, 0.6])
    # the rest is shared and stays concrete (the time step must be: the learner reads it)
    assert stacked.dt is None and shared.dt == PAPER.dt
    assert stacked.track.points is None and shared.track.points is PAPER.track.points
    # a learner is told the slope: that leaf differs, its population sizes are static
    shared_l, stacked_l = split_shared(learners)
    differing = [x for x in jax.tree.leaves(stacked_l) if x is not None]
    assert differing and all(x.shape[0] == 2 for x in differing)
    assert any(np.allclose(x, [math.radians(30.0), math.radians(20.0)]) for x in differing)
    assert shared_l.config.dynamics_size == 8


def test_every_setting_a_sweep_varies_is_one_traced_leaf_of_one_program():
    import dataclasses

    from terralearn.experiment.batch import _pick
    from terralearn.experiment.config import learner_grid, varied_settings

    config = LearnerConfig()
    names = varied_settings(config)
    # another value of every one of them at once, each checked as a [learner] table would be
    (other,) = learner_grid(config, {n: [0.5 * float(getattr(config, n)) + 0.01] for n in names})
    learners = [
        Learner.for_scenario(PAPER, c) for c in (config, dataclasses.replace(config, **other))
    ]
    shared, stacked = split_shared(learners)
    for name in names:
        assert getattr(shared.config, name) is None, name
        assert getattr(stacked.config, name).shape == (2,), name
    # and the closed loop traces with all of them traced (a Python branch on one would fail)
    key = jax.random.key(0)
    out = jax.eval_shape(
        jax.vmap(lambda i: simulate(PAPER, _pick(shared, stacked, i), key, jnp.asarray(1.0), 5)),
        jnp.arange(2),
    )
    assert out.metrics.J_tot.shape == (2,)


def test_terrains_that_do_not_fit_together_are_refused():
    with pytest.raises(ValueError, match="another structure"):
        split_shared([PAPER, baseline_controller()])
    controller = baseline_controller()
    with pytest.raises(ValueError, match="controllers for 2 terrains"):
        sweep([PAPER, ICY], [controller], [0], 1, steps=5)
    with pytest.raises(ValueError, match="chunk"):
        sweep([PAPER], [controller], [0], 1, steps=5, chunk=0)
    with pytest.raises(ValueError, match="schedule 'fifo'"):
        sweep([PAPER], [controller], [0], 1, steps=5, schedule="fifo")
    from terralearn.experiment.batch import campaign

    terrain = {"slope_deg": 30.0, "mu_s": 5.0, "mu_w": 1.0}
    with pytest.raises(ValueError, match="settings vary the learner"):
        campaign([terrain], "baseline", [0], 1, settings=[{"conflict_ratio": 0.1}])


def test_the_masked_settle_time_is_the_host_one():
    rng = np.random.default_rng(0)
    times = np.arange(40) * 0.2
    for _ in range(200):
        n = int(rng.integers(0, 41))
        bad = rng.random(40) < rng.choice([0.0, 0.1, 0.5])
        active = np.arange(40) < n
        got = float(settle_time_masked(jnp.asarray(times), jnp.asarray(bad), jnp.asarray(active)))
        want = _settle_time(times[:n], bad[:n]) if n else float("nan")
        assert (np.isnan(got) and np.isnan(want)) or got == pytest.approx(want)
