import jax
import jax.extend.core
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


def test_known_state_drive_is_the_truths_alone():
    # told the true state, the controller's drive no longer depends on the noise draws:
    # two keys give the same truth and actions, and the trace's estimate is the truth
    scenario = Scenario.paper().replace(known_state=True)
    controller = baseline_controller()
    runs = [
        simulate(scenario, controller, jax.random.key(k), jnp.asarray(1.0), 150) for k in (1, 2)
    ]
    for a in ("truth", "action"):
        np.testing.assert_array_equal(
            np.asarray(getattr(runs[0].trace, a)), np.asarray(getattr(runs[1].trace, a))
        )
    trace = runs[0].trace
    np.testing.assert_array_equal(np.asarray(trace.estimate), np.asarray(trace.truth))
    assert not np.array_equal(
        np.asarray(runs[0].trace.measurement), np.asarray(runs[1].trace.measurement)
    )
    # with the estimator the same keys drive apart
    noisy = [
        simulate(Scenario.paper(), controller, jax.random.key(k), jnp.asarray(1.0), 150)
        for k in (1, 2)
    ]
    assert not np.array_equal(np.asarray(noisy[0].trace.action), np.asarray(noisy[1].trace.action))


def test_the_baselines_wheel_rate_alternates_on_the_estimate_and_settles_on_the_truth():
    # Eq. 11 with r_w K_p = 0.7: on the true speed the discrete loop V' = r_w K_p (V_d - V)
    # settles at V_d r_w K_p / (1 + r_w K_p); fed the estimator's speed it alternates from
    # period to period instead. That alternation makes the wheels slip, and it is what the
    # learner identifies mu_w from before it acts (docs/learner.md section 4)
    controller = baseline_controller()
    vehicle = Scenario.paper().vehicle
    r_kp = vehicle.wheel_radius * controller.params.speed_gain
    settled = 0.2 * r_kp / (1.0 + r_kp) / vehicle.wheel_radius  # [rad/s]
    for known in (False, True):
        scenario = Scenario.paper().replace(known_state=known)
        run = simulate(scenario, controller, jax.random.key(1), jnp.asarray(1.0), 150)
        rate = np.asarray(run.trace.action)[50:, 1]  # 10-30 s: the climb away from the start
        change = np.diff(rate)
        if known:
            np.testing.assert_allclose(rate, settled, rtol=0.02)
        else:
            assert np.all(np.abs(change) > 1.0)
            assert np.all(np.sign(change[1:]) == -np.sign(change[:-1]))


def test_rollout_shape_jit_vmap():
    scenario = Scenario.paper()
    actions = jnp.tile(jnp.array([0.1, 1.0]), (7, 1))
    states0 = jnp.zeros((4, 6)).at[:, 4].set(jnp.linspace(0, 3, 4))
    out = jax.jit(jax.vmap(rollout, (None, 0, None)))(scenario, states0, actions)
    assert out.shape == (4, 8, 6)
    np.testing.assert_allclose(
        np.asarray(out[2]), np.asarray(rollout(scenario, states0[2], actions)), atol=1e-6
    )


def test_jittered_periods_are_what_the_truth_integrates_and_the_clock_adds(one_lap):
    # Scenario.period_jitter: each period lasts dt + e, e ~ N(0, s^2) clipped at dt / 2; the
    # trace's time is the clock (the sum of the periods) and its period what each step was told
    scenario, fixed = one_lap
    m = int(np.sum(np.asarray(fixed.trace.active)))  # recorded steps (the rest stay zero)
    assert np.all(np.asarray(fixed.trace.period[:m]) == np.float32(0.2))
    np.testing.assert_array_equal(
        np.asarray(fixed.trace.time[:m]), np.arange(m, dtype=np.float32) * np.float32(0.2)
    )
    jittered = scenario.replace(period_jitter=0.01)
    result = simulate(jittered, baseline_controller(), jax.random.key(3), jnp.asarray(1.0), STEPS)
    trace = result.trace
    n = int(np.sum(np.asarray(trace.active)))
    period, time = np.asarray(trace.period[:n], float), np.asarray(trace.time[:n], float)
    assert period[0] == pytest.approx(0.2)  # nothing ended before the first measurement
    assert np.std(period[1:] - 0.2) == pytest.approx(0.01, rel=0.1)
    assert abs(np.mean(period[1:] - 0.2)) < 0.002
    assert np.all((period >= 0.1) & (period <= 0.3))
    np.testing.assert_allclose(np.diff(time), period[1:], atol=1e-4)
    # the truth moved over each period's own duration: one step of the stepper from state k
    # with action k over period k + 1 gives state k + 1 (over dt it would not)
    step = jax.jit(
        jax.vmap(lambda s, a, d: scenario.stepper.step(scenario.physics, s, a, 0.0, d)[0])
    )
    k = slice(0, 100)
    truth, action = trace.truth[:101], trace.action[k]
    told = step(truth[k], action, trace.period[1:101])
    np.testing.assert_allclose(np.asarray(told), np.asarray(truth[1:]), atol=1e-5)
    nominal = step(truth[k], action, jnp.full((100,), 0.2))
    assert np.abs(np.asarray(nominal - truth[1:])[:, :2]).max() > 1e-4
    # the baseline still laps the track
    assert bool(result.metrics.completed)


def test_online_agreement_is_not_claimed_where_the_batch_run_knew_the_state():
    from types import SimpleNamespace

    from terralearn.experiment.learner_run import learner_online_summary

    n = 5
    actions = np.zeros((n + 1, 2))
    trace = SimpleNamespace(
        active=np.ones(n, bool), measurement=np.zeros((n + 1, 3)), action=actions
    )
    timer = lambda key, measurements: (np.full(n + 1, 1e-3), actions.copy())  # noqa: E731
    for known, agreeing in ((False, n + 1), (True, None)):
        scenario = Scenario.paper().replace(known_state=known)
        out = learner_online_summary(None, scenario, SimpleNamespace(trace=trace), 0, timer)
        assert out["online_batch_steps_agreeing"] == agreeing


def test_the_step_budget_refuses_more_laps_than_an_int32_count_holds():
    from terralearn.experiment.run import MAX_STEPS, default_steps, max_laps

    scenario = Scenario.paper()
    most = max_laps(scenario)
    # four times the laps' time at V_d, in control periods: ten laps of the 4 m x 2 m
    # ellipse at 0.2 m/s and 0.2 s
    lap = float(scenario.track.length) / float(scenario.desired_speed)
    assert default_steps(scenario, 10) == int(np.ceil(4 * 10 * lap / float(scenario.dt)))
    assert default_steps(scenario, most) <= MAX_STEPS
    with pytest.raises(ValueError, match=f"at most {most} laps"):
        default_steps(scenario, most + 1)


def test_a_batch_stops_each_run_at_its_own_lap_target_across_blocks():
    # runs of one vmapped batch reach their lap targets in different blocks of the loop
    # (terralearn.experiment.loop.BLOCK periods each), one of them not at all within a
    # budget that is no multiple of the block: each run's trace is its single run's, it
    # stops one step after its target (that step recorded, inactive), the rest stays zero,
    # and its final estimator state is the one after that step
    from terralearn.experiment.loop import BLOCK, closed_loop

    scenario = Scenario.paper()
    controller = baseline_controller()
    steps = 3 * BLOCK + 7
    laps = jnp.array([0.025, 0.07, 0.3])  # about 21, 60 and (beyond the budget) 258 periods
    keys = jax.random.split(jax.random.key(4), 3)

    def run(key, lap):
        trace, _, estimator = closed_loop(scenario, controller, key, lap, steps)
        return trace, estimator

    batch, estimators = jax.jit(jax.vmap(run))(keys, laps)
    stops = []
    for i in range(3):
        single, estimator = jax.jit(run)(keys[i], laps[i])
        for name in ("truth", "action", "estimate", "distance", "active"):
            np.testing.assert_allclose(
                np.asarray(getattr(batch, name)[i], float),
                np.asarray(getattr(single, name), float),
                atol=1e-3,  # vmapped and single kernels round apart; the loop amplifies it
            )
        active = np.asarray(single.active)
        n = int(active.sum())
        assert np.all(active[:n])  # active up to the target, then never again
        if n < steps:
            stops.append(n)
            assert float(single.time[n]) == pytest.approx(n * 0.2)  # the stop step recorded
            assert not np.any(np.asarray(single.truth[n + 1 :]))  # and nothing after it
            # the final estimate is the stop step's
            np.testing.assert_allclose(
                np.asarray(estimator.mean), np.asarray(single.estimate[n]), atol=1e-6
            )
        np.testing.assert_allclose(
            np.asarray(estimators.mean[i]), np.asarray(estimator.mean), atol=1e-3
        )
    assert len(stops) == 2 and stops[0] < BLOCK < stops[1] < steps  # in different blocks


def test_the_batched_loop_carries_no_trace_length_buffer():
    # under vmap a while loop whose condition differs between rovers selects its whole carry
    # at every iteration; the trace (``steps`` long) must not be in any while loop's carry,
    # only a block of it (docs/learner.md section 12: with that pass over every rover's whole
    # trace per period, 256 ten-lap learner runs took 1.47x the time)
    from terralearn.experiment.loop import BLOCK, closed_loop

    scenario = Scenario.paper()
    steps = 20 * BLOCK + 1

    def run(key):
        return closed_loop(scenario, baseline_controller(), key, jnp.asarray(1.0), steps)[0]

    jaxpr = jax.make_jaxpr(jax.vmap(run))(jax.random.split(jax.random.key(0), 4))
    loops = []

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "while":
                consts = eqn.params["cond_nconsts"] + eqn.params["body_nconsts"]
                loops.append([v.aval.shape for v in eqn.invars[consts:]])  # the carry
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                walk(sub)

    walk(jaxpr.jaxpr)
    assert loops  # the loop is there, and so is a block buffer in one of them
    assert any(any(BLOCK in shape[:2] for shape in shapes) for shapes in loops)
    for shapes in loops:
        assert not any(steps in shape or 21 * BLOCK in shape for shape in shapes)
