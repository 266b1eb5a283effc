"""The learner in the closed loop: identification, NaN robustness, determinism, online =
batch, interpretability (issue 3, Tests)."""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn import Scenario
from terralearn._packing import Layout, PackedTree
from terralearn.experiment import simulate
from terralearn.experiment.learner_run import online_step_times
from terralearn.experiment.run import default_steps
from terralearn.learn import FrictionModel, Learner, LearnerConfig, OnlineLearner

# the icy drive: `terralearn run --laps 1`'s step budget (four times the lap's 48 s), so that
# the command's learner run on this terrain (tests/test_cli.py) is this module's program
STEPS = default_steps(Scenario.paper(), 1)

# The online tests of the icy drive compile two programs between them (the rover's
# ``compiled_step`` and ``filter_jit(step)``, each with a NumPy float32 time): on one worker
# each is compiled once and then loaded from the compilation cache (tens of seconds each);
# split over two workers, both could compile the same program side by side.
ONLINE = pytest.mark.xdist_group("icy_online")


@pytest.fixture(scope="module")
def icy_run(shared_program):
    # A low-friction terrain the learner has never seen (not the paper's values): the
    # wheels slip often, so mu_w is identifiable from a short drive. Its values and the
    # learner's float settings are float32 arrays (traced, as `terralearn run` passes
    # them), so that runs on other values of them reuse this run's compilation (the batch
    # test's single runs, the gain filter's run, the command line's learner run).
    scenario = Scenario.paper().replace(slope=math.radians(20.0), mu_s=3.0, mu_w=0.6)
    scenario = scenario.traced_terrain()
    learner = Learner.for_scenario(scenario, LearnerConfig().traced())
    with shared_program("icy"):
        result = simulate(scenario, learner, jax.random.key(7), jnp.asarray(100.0), STEPS)
    return scenario, learner, result


def test_identifies_longitudinal_friction_on_synthetic_drive(icy_run):
    scenario, learner, result = icy_run
    est = result.trace.controller.estimates
    value, low, high = (np.asarray(x[-1]) for x in (est.value, est.low, est.high))
    assert bool(est.identifiable[-1, 1])
    assert value[1] == pytest.approx(0.6, rel=0.05)
    assert low[1] <= 0.6 <= high[1] or abs(value[1] - 0.6) < 0.01
    # every reported interval lies in the bounds and contains its point estimate
    assert np.all(low <= value + 1e-6) and np.all(value <= high + 1e-6)
    assert np.all(low >= 0.0) and np.all(high <= 20.0)


def test_learner_takes_over_and_records_who_acted(icy_run):
    _, learner, result = icy_run
    acted = np.asarray(result.trace.acted)
    time = np.asarray(result.trace.time)
    assert set(np.unique(acted)) == {0, 1}
    # the baseline drives until min_learning_time; then the learned policy takes over
    assert np.all(acted[time < learner.config.min_learning_time] == 0)
    assert acted[-1] == 1


def test_forgetting_is_gated_by_excitation():
    from terralearn.learn.learner import forgetting_gate

    keep = 0.99
    information = jnp.stack([jnp.eye(2) * 4.0, jnp.eye(2) * 1.0, jnp.zeros((2, 2))])
    J = jnp.array([[0.0, 0.0], [0.0, 1.0], [1e-3, 0.0]])
    gate = np.asarray(forgetting_gate(information, J, keep))
    # no new information: forgotten ten times more slowly than under excitation
    assert gate[0] == pytest.approx(1.0 - 0.1 * (1.0 - keep))
    assert gate[1] == pytest.approx(keep)  # ample new information: plain forgetting
    assert gate[2] == pytest.approx(keep)  # the first information ever
    # under persistent excitation the accumulated information reaches the steady state of
    # plain exponential forgetting, J^T J / (1 - keep)
    A = jnp.zeros((1, 2, 2))
    Jp = jnp.array([[0.3, 0.1]])
    accumulate = jax.jit(
        lambda A: forgetting_gate(A, Jp, keep)[:, None, None] * A + jnp.einsum("cd,ce->cde", Jp, Jp)
    )
    for _ in range(1000):
        A = accumulate(A)
    np.testing.assert_allclose(A[0], np.outer(Jp[0], Jp[0]) / (1 - keep), rtol=1e-3)


def test_correlated_residuals_inflate_the_variance():
    from terralearn.learn.learner import correlation_inflation

    rng = np.random.default_rng(0)
    for rho in (0.0, 0.5, 0.8):
        # an AR(1) sequence with lag-1 autocorrelation rho
        e = np.zeros(200_000)
        w = rng.normal(size=e.size)
        for k in range(1, e.size):
            e[k] = rho * e[k - 1] + w[k]
        lag, ss = float(np.sum(e[1:] * e[:-1])), float(np.sum(e**2))
        factor = float(correlation_inflation(jnp.asarray(lag), jnp.asarray(ss)))
        # the variance of a mean of AR(1) samples is (1 + rho) / (1 - rho) times the iid one
        assert factor == pytest.approx((1 + rho) / (1 - rho), rel=0.05)
        blocks = e.reshape(-1, 1000).mean(axis=1)
        assert np.var(blocks) * 1000 / np.var(e) == pytest.approx(factor, rel=0.25)


def test_same_seed_same_numbers(icy_run):
    scenario, learner, result = icy_run
    again = simulate(scenario, learner, jax.random.key(7), jnp.asarray(100.0), STEPS)
    np.testing.assert_array_equal(
        np.asarray(again.trace.controller.estimates.value),
        np.asarray(result.trace.controller.estimates.value),
    )
    np.testing.assert_array_equal(np.asarray(again.trace.action), np.asarray(result.trace.action))


@ONLINE
def test_online_mode_gives_the_batch_numbers(icy_run, shared_program):
    # The same learner stepped from Python once per control period on the same
    # measurements: identical up to float rounding (two XLA compilations) for 50 steps.
    scenario, learner, result = icy_run
    z = result.trace.measurement[:50]
    with shared_program("icy-step"):  # the command line's learner run times this step
        _, actions = online_step_times(learner, scenario, jax.random.key(7), z)
    np.testing.assert_allclose(actions, np.asarray(result.trace.action[:50]), atol=1e-4)


@ONLINE
def test_a_drive_with_lost_readings_learns_from_the_rest_and_online_is_batch(
    icy_run, shared_program
):
    # a fifth of the readings lost (SensorNoise.dropout; traced, so the icy drive's own
    # program): the learner takes those periods as no evidence and still learns mu_w,
    # and the online step on the same measurements (NaN where lost) acts as the batch did
    scenario, learner, _ = icy_run
    noise = dataclasses.replace(scenario.noise, dropout=jnp.float32(0.2))
    lossy = scenario.replace(noise=noise)
    result = simulate(lossy, learner, jax.random.key(7), jnp.asarray(100.0), STEPS)
    active = np.asarray(result.trace.active)
    z = np.asarray(result.trace.measurement)
    lost = ~np.all(np.isfinite(z), axis=1)
    assert np.all(np.isnan(z[lost])) and not lost[0]
    assert 0.15 < lost[active].mean() < 0.25
    est = result.trace.controller.estimates
    value, low, high = (float(x[-1, 1]) for x in (est.value, est.low, est.high))
    assert bool(est.identifiable[-1, 1]) and low <= 0.6 <= high
    assert value == pytest.approx(0.6, rel=0.05)
    with shared_program("icy-step"):
        _, actions = online_step_times(learner, lossy, jax.random.key(7), z[:50])
    np.testing.assert_allclose(actions, np.asarray(result.trace.action[:50]), atol=1e-4)


@ONLINE
def test_compiled_step_gives_the_filter_jit_actions(icy_run, shared_program):
    scenario, learner, result = icy_run
    online = OnlineLearner(learner=learner, scenario=scenario)
    with shared_program("icy-step"):
        steps = (eqx.filter_jit(online.step), online.compiled_step())
    z = result.trace.measurement[:30]
    states = [online.init(jax.random.key(7), z[0]) for _ in steps]
    for k in range(30):
        actions = []
        for i, step in enumerate(steps):
            states[i], action, _ = step(states[i], z[k], np.float32(k * 0.2))
            actions.append(np.asarray(action))
        np.testing.assert_allclose(actions[0], actions[1], atol=1e-4)


@ONLINE
def test_online_state_keeps_its_types_so_the_step_compiles_once(icy_run, shared_program):
    # init's state and the state a step returns have the same layout (structure, dtypes,
    # shapes): a mismatch would make the rover's second call compile the whole step again
    # (seconds); the compiled step takes and returns the state packed, one buffer
    scenario, learner, result = icy_run
    online = OnlineLearner(learner=learner, scenario=scenario)
    z = result.trace.measurement[:3]
    state = online.init(jax.random.key(7), z[0])
    with shared_program("icy-step"):
        step = online.compiled_step()
        after, _, _ = step(state, z[1], np.float32(0.2))
        step(after, z[2], np.float32(0.4))
    assert isinstance(after, PackedTree) and after.layout == Layout.of(state)
    assert step.compiled._cache_size() == 1


@ONLINE
def test_the_packed_step_gives_the_unpacked_programs_numbers(icy_run, shared_program):
    # the compiled step passes its state and info as one buffer each (the packing itself is
    # exact, tests/test_packing.py); against the same step compiled with the trees passed as
    # they are, XLA's program differs and may round differently (a few 1e-7 relative in
    # the evidence's score products, measured), so: the same actions, every state and info
    # entry within float rounding, every integer and flag equal, over 40 periods
    scenario, learner, result = icy_run
    online = OnlineLearner(learner=learner, scenario=scenario)
    dynamic, static = eqx.partition(online, eqx.is_array)
    untold = np.full(2, np.nan, np.float32)
    plain = jax.jit(lambda s, z, t: eqx.combine(dynamic, static).step(s, z, t, untold, None))
    with shared_program("icy-step"):
        packed_step = online.compiled_step()
    z = result.trace.measurement[:40]
    packed = tree = online.init(jax.random.key(7), z[0])

    def close(a, b):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            if jnp.issubdtype(y.dtype, jax.dtypes.prng_key):
                x, y = jax.random.key_data(x), jax.random.key_data(y)
            x, y = np.asarray(x), np.asarray(y)
            assert x.dtype == y.dtype and x.shape == y.shape
            if np.issubdtype(y.dtype, np.floating):
                np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-9)
            else:
                np.testing.assert_array_equal(x, y)

    for k in range(40):
        packed, action_p, info_p = packed_step(packed, z[k], np.float32(k * 0.2))
        tree, action_t, info_t = plain(tree, z[k], np.float32(k * 0.2))
        np.testing.assert_allclose(np.asarray(action_p), np.asarray(action_t), rtol=0, atol=1e-6)
        close(packed.unpack(), tree)
        close(info_p.unpack(), info_t)
    assert int(info_p.acted) == int(info_t.acted)  # fields read through the packed info


def test_the_rovers_calls_refuse_a_pose_or_time_they_cannot_use(icy_run):
    # a pose of two or four numbers would otherwise run, read with JAX's clamped indexing,
    # and a time of None would run as NaN: each is one ValueError naming the argument
    scenario, learner, _ = icy_run
    online = OnlineLearner(learner=learner, scenario=scenario)
    for bad in (np.zeros(2), np.zeros((3, 1)), [0.0, 0.0]):
        with pytest.raises(ValueError, match=r"^measurement: must be a pose .* got shape"):
            online.init(jax.random.key(0), bad)
    state = online.init(jax.random.key(0), np.zeros(3, np.float32))
    step = online.compiled_step()
    for bad in (np.zeros(4), [1.0, 2.0]):
        with pytest.raises(ValueError, match=r"^measurement: must be a pose"):
            step(state, bad, 0.2)
    with pytest.raises(ValueError, match=r"^applied: must be an action"):
        step(state, np.zeros(3), 0.2, applied=np.zeros(3))
    for bad in (None, "soon", float("nan"), np.inf, [0.2, 0.4]):
        with pytest.raises(ValueError, match=r"^time: must be a finite number of seconds"):
            step(state, np.zeros(3), bad)


@ONLINE
def test_a_restored_state_resumes_the_run_bit_for_bit(icy_run, shared_program, tmp_path):
    # a rover restarted mid-drive: the state saved after 25 periods, read back by another
    # OnlineLearner of the same configuration, and driven on; its actions and estimates are
    # those of the run that never stopped
    scenario, learner, result = icy_run
    online = OnlineLearner(learner=learner, scenario=scenario)
    with shared_program("icy-step"):
        step = online.compiled_step()
    z = result.trace.measurement[:50]

    def drive(state, periods):
        actions = []
        for k in periods:
            state, action, info = step(state, z[k], np.float32(k * 0.2))
            actions.append(np.asarray(action))
        return state, actions, info

    start = online.init(jax.random.key(7), z[0])
    _, through, info_through = drive(start, range(50))
    halfway, first, _ = drive(start, range(25))
    online.save(tmp_path / "rover.npz", halfway, 24 * 0.2)
    restored, time = OnlineLearner(learner=learner, scenario=scenario).restore(
        tmp_path / "rover.npz"
    )
    assert time == pytest.approx(24 * 0.2)
    _, rest, info_rest = drive(restored, range(25, 50))
    np.testing.assert_array_equal(np.array(first + rest), np.array(through))
    for name in ("value", "low", "high"):
        np.testing.assert_array_equal(
            getattr(info_rest.estimates, name), getattr(info_through.estimates, name)
        )


def test_a_warm_start_carries_what_was_learned_and_starts_the_drive_afresh(icy_run):
    # the next day on the same ground: the learner starts from the icy drive's final state
    from terralearn.control import observe
    from terralearn.learn.learner import EVIDENCE, KNOWLEDGE

    scenario, learner, result = icy_run
    day_one = result.controller_state
    obs = observe(
        scenario.track,
        scenario.start,
        scenario.desired_speed,
        scenario.look_ahead,
        scenario.terrain.slope,
        scenario.vehicle.cg_to_rear,
    )
    cold = learner.init(jax.random.key(8), obs)
    warm = learner.warm_started(day_one)
    warm_state = warm.init(jax.random.key(8), obs)
    sure = learner.warm_started(day_one, evidence=True)
    sure_state = sure.init(jax.random.key(8), obs)

    def same(a, b):
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))

    for name in KNOWLEDGE:
        if name != "dynamics":
            same(getattr(warm_state, name), getattr(day_one, name))
            same(getattr(sure_state, name), getattr(day_one, name))
    # the dynamics population: the day's best among the fresh members of a cold start
    for state in (warm_state, sure_state):
        same(state.dynamics.best, day_one.dynamics.best)
        same(state.dynamics.members[0], day_one.dynamics.best)
        same(state.dynamics.members[1:], cold.dynamics.members[1:])
    for name in EVIDENCE:  # by default every interval rests on the new drive's data only
        same(getattr(warm_state, name), getattr(cold, name))
        same(getattr(sure_state, name), getattr(day_one, name))
    known = learner.estimates(day_one)
    assert bool(known.identifiable[1]) and abs(float(known.value[1]) / 0.6 - 1.0) < 0.05
    # a cold start knows nothing; a warm one reports the day's mu_w (the GA's best), not
    # identifiable until the new drive's data locate it; with the evidence, the day's
    # interval and flag from the first period on
    assert not np.any(np.asarray(learner.estimates(cold).identifiable))
    warm_est = warm.estimates(warm_state)
    assert not np.any(np.asarray(warm_est.identifiable))
    assert abs(float(warm_est.value[1]) / 0.6 - 1.0) < 0.05
    for name in ("value", "low", "high", "identifiable"):
        np.testing.assert_array_equal(
            getattr(sure.estimates(sure_state), name), getattr(known, name)
        )
    # the drive itself starts afresh: no history, no switch, the new run's key
    for name in ("valid", "poses", "chain_velocities", "chain_error", "learned_active", "steps"):
        same(getattr(warm_state, name), getattr(cold, name))
    assert np.isnan(float(warm_state.first_switch_time))
    same(jax.random.key_data(warm_state.key), jax.random.key_data(cold.key))
    # a model of other bounds (here the known friction of another ground, pinned) takes the
    # day's best held to its own bounds: no member starts outside them
    pinned = FrictionModel.pinned(2.0, 0.3)
    narrow = Learner.for_scenario(scenario, learner.config, model=pinned).warm_started(day_one)
    narrow_state = narrow.init(jax.random.key(8), obs)
    members = np.asarray(narrow_state.dynamics.members)
    assert np.all(members >= np.asarray(pinned.lower))
    assert np.all(members <= np.asarray(pinned.upper))
    assert float(narrow_state.dynamics.best[1]) == pytest.approx(0.3 * (1 + 1e-3))  # mu_w 0.6 held
    # knowledge of another layout is refused, naming the field
    other = Learner.for_scenario(scenario, LearnerConfig(control_size=16)).warm_started(day_one)
    with pytest.raises(ValueError, match="knowledge: its control"):
        other.init(jax.random.key(8), obs)


@ONLINE
def test_nan_measurement_does_not_corrupt_populations(icy_run):
    scenario, learner, result = icy_run
    online = OnlineLearner(learner=learner, scenario=scenario)
    step = eqx.filter_jit(online.step)
    z = np.asarray(result.trace.measurement[:60]).copy()
    z[30:38] = np.nan  # a dropout of 1.6 s, and a heading reading lost
    z[38, 2] = np.inf
    state = online.init(jax.random.key(7), jnp.asarray(z[0]))
    counts, flags = [], []
    for k in range(60):
        state, action, info = step(state, jnp.asarray(z[k]), np.float32(k * 0.2))
        assert np.all(np.isfinite(np.asarray(action)))
        counts.append(float(state[1].residual_count))
        flags.append(bool(state[1].valid[-1]))
    # the unmeasured periods 30-38 are no evidence: the transitions into and out of them
    # (29 -> 30 to 38 -> 39) add no residual, though the estimator's predictions through
    # the dropout are finite, nor does 39 -> 40, whose chain would start from the
    # estimator's velocities at 39; 40 -> 41 adds one again
    grew = np.diff(counts) > 0.5
    assert not np.any(grew[29:40]) and grew[40], counts
    assert flags == [k < 30 or k > 38 for k in range(60)]
    learner_state = state[1]
    for pop in (learner_state.dynamics, learner_state.control):
        assert np.all(np.isfinite(np.asarray(pop.members)))
        assert np.isfinite(float(pop.best_fitness)) or float(pop.best_fitness) == np.inf
    assert np.all(np.isfinite(np.asarray(info.estimates.value)))


@pytest.mark.slow
@ONLINE
def test_the_learner_learns_from_the_actions_the_rover_applied(icy_run):
    # a rover driven by another controller than the learner's own fallback (a safety
    # layer, a teleoperator): the icy terrain's baseline drive replayed through a learner
    # whose baseline has other gains, so that what it would have done differs from what
    # the rover did by up to about 1 rad/s. Told the applied actions (Eqs. 3-4 propagate
    # with them) it learns mu_w; told nothing, it propagates its own and does not. Told
    # or not, the rover's compiled step is one program (no compilation at a first override)
    from terralearn.control import BaselineParams
    from terralearn.experiment.run import baseline_controller

    scenario, learner, _ = icy_run
    log = simulate(scenario, baseline_controller(), jax.random.key(3), jnp.asarray(100.0), 201)
    z, applied = np.asarray(log.trace.measurement), np.asarray(log.trace.action)
    config = dataclasses.replace(learner.config, min_learning_time=jnp.float32(jnp.inf))
    other = BaselineParams(speed_gain=jnp.float32(3.0), wheelbase=jnp.float32(0.6))
    learner = dataclasses.replace(learner, config=config, baseline=other)
    online = OnlineLearner(learner=learner, scenario=scenario)
    step = online.compiled_step()

    def replay(told, steps=201, feed_back=False):
        state = online.init(jax.random.key(7), jnp.asarray(z[0]))
        own, action = [], None
        for k in range(steps):
            held = None
            if k and told:
                held = action if feed_back else applied[k - 1]
            state, action, info = step(state, z[k], k * 0.2, held)
            own.append(np.asarray(action))
        return np.array(own), info.estimates

    own, told = replay(True)
    assert np.max(np.abs(own - applied)) > 0.5  # the learner's own actions are not the rover's
    _, untold = replay(False)
    mu_w = 0.6
    assert bool(told.identifiable[1]) and abs(float(told.value[1]) / mu_w - 1.0) < 0.05
    assert float(told.low[1]) <= mu_w <= float(told.high[1])
    assert not (bool(untold.identifiable[1]) and abs(float(untold.value[1]) / mu_w - 1) < 0.05)
    # fed back its own actions as the applied ones, it is the learner told nothing
    short_fed, fed = replay(True, 40, feed_back=True)
    short_untold, plain = replay(False, 40)
    np.testing.assert_allclose(short_fed, short_untold, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(fed.value), np.asarray(plain.value), rtol=1e-5)
    assert step.compiled._cache_size() == 1


def test_model_equations_print_physics(icy_run):
    _, learner, result = icy_run
    text = learner.model_equations(result.controller_state)
    assert "F_lateral" in text and "F_longitudinal" in text
    assert "mu_w =" in text and "95% CI" in text
    assert "omega_w [rad/s]" in text and "alpha [rad]" in text


class _MuWOnly(eqx.Module):
    """A user's own model structure: lateral friction known (5), only mu_w learned."""

    lower: jnp.ndarray = eqx.field(default_factory=lambda: jnp.array([0.0]))
    upper: jnp.ndarray = eqx.field(default_factory=lambda: jnp.array([20.0]))
    names: tuple = eqx.field(static=True, default=("mu_w",))
    units: tuple = eqx.field(static=True, default=("[N s/m | -]",))

    def predict(self, theta, state, action, context):
        from terralearn.learn import FrictionModel

        return FrictionModel().predict(jnp.array([5.0, theta[0]]), state, action, context)

    def equations(self, theta, low, high, identifiable):
        return f"mu_w = {float(theta[0]):.4g} [{float(low[0]):.4g}, {float(high[0]):.4g}]"


def test_a_user_model_structure_plugs_in_without_touching_the_ga(icy_run):
    scenario = Scenario.paper()
    learner = Learner.for_scenario(scenario, model=_MuWOnly())
    result = simulate(scenario, learner, jax.random.key(1), jnp.asarray(100.0), 150)
    est = result.trace.controller.estimates
    assert est.value.shape == (150, 1)
    assert float(est.value[-1, 0]) == pytest.approx(1.0, rel=0.05)
    assert "mu_w =" in learner.model_equations(result.controller_state)


@pytest.mark.slow
def test_several_generations_per_control_step(icy_run):
    # against the module's one-generation run: same terrain and key, its first 60 s
    scenario, _, r1 = icy_run
    three = Learner.for_scenario(scenario, LearnerConfig(generations_per_step=3))
    steps = 300
    r3 = simulate(scenario, three, jax.random.key(7), jnp.asarray(100.0), steps)
    v1 = np.asarray(r1.trace.controller.estimates.value[:steps])
    v3 = np.asarray(r3.trace.controller.estimates.value)
    assert np.all(np.isfinite(v3))
    assert not np.array_equal(v1, v3)  # the extra generations change the search
    # and it still learns mu_w (0.6 on this terrain) by 60 s
    assert float(v3[-1, 1]) == pytest.approx(0.6, rel=0.05)


@pytest.mark.parametrize("smoothing", [0.0, 2.0])
def test_acting_gains_follow_the_best_through_a_first_order_filter(
    smoothing, icy_run, shared_program
):
    scenario = icy_run[0]
    if smoothing == 0.0:  # the default: the module's run
        trace = icy_run[2].trace
    else:  # the module's program (the setting is traced) on another key
        config = dataclasses.replace(LearnerConfig(), gain_smoothing_time=smoothing).traced()
        learner = Learner.for_scenario(scenario, config)
        with shared_program("icy"):
            trace = simulate(scenario, learner, jax.random.key(3), jnp.asarray(100.0), STEPS).trace
    best = np.asarray(trace.controller.gains)
    acting = np.asarray(trace.controller.acting_gains)
    np.testing.assert_array_equal(acting[0], best[0])
    beta = 1.0 if smoothing == 0 else float(scenario.dt) / smoothing
    np.testing.assert_allclose(
        acting[1:], acting[:-1] + beta * (best[1:] - acting[:-1]), rtol=1e-5, atol=1e-5
    )
    if smoothing:
        assert np.abs(np.diff(acting, axis=0)).max() < np.abs(np.diff(best, axis=0)).max()


@pytest.mark.slow
def test_paper_mode_evidence_identifies_mu_w_through_the_pipelined_probes():
    # The paper mode ranks members by Eq. 4 and builds the evidence from probes whose two-leg
    # chain is split across consecutive steps (docs/learner.md section 12). On a slippery
    # terrain (wheels slip often) that evidence must pin mu_w down, with an honest interval.
    scenario = Scenario.paper().replace(slope=math.radians(30.0), mu_s=1.0, mu_w=0.3)
    learner = Learner.for_scenario(scenario, LearnerConfig.paper())
    result = simulate(scenario, learner, jax.random.key(0), jnp.asarray(100.0), 600)
    est = result.trace.controller.estimates
    assert bool(est.identifiable[-1, 1])
    mu_w, half = float(est.evidence[-1, 1]), 1.96 * float(est.std[-1, 1])
    assert mu_w == pytest.approx(0.3, rel=0.02)
    assert abs(mu_w - 0.3) <= max(half, 1e-3)
    # the carried probes are centred on the GA's best of the previous generation
    best = np.asarray(result.trace.controller.model_best)
    np.testing.assert_array_equal(np.asarray(result.controller_state.probe_center), best[-2])


def test_a_user_policy_form_plugs_in_and_its_features_are_the_slope_in_the_body_frame():
    from terralearn.control import observe
    from terralearn.learn import GainPolicy, SlopeFramePolicy, gain_weights_for

    scenario = Scenario.paper()
    policy = SlopeFramePolicy()
    # gravity's in-plane pull (0, -g sin delta) projected on b1 and b2 of a heading psi
    state = jnp.array([0.3, -0.2, 0.1, 0.0, 2.0, 0.0])
    obs = observe(scenario.track, state, 0.5, 0.3, scenario.terrain.slope, 0.1)
    x = np.asarray(policy.features(obs))
    g_plane = np.array([0.0, -math.sin(float(scenario.terrain.slope))])
    b1, b2 = np.array([math.cos(2.0), math.sin(2.0)]), np.array([-math.sin(2.0), math.cos(2.0)])
    assert x[3] == pytest.approx(-(g_plane @ b1), abs=1e-6)  # uphill grade along b1
    assert x[4] == pytest.approx(-(g_plane @ b2), abs=1e-6)  # grade across, towards -b2
    np.testing.assert_allclose(x[:3], np.asarray(GainPolicy().features(obs)))

    # Table 2's w_K is the paper policy's default; the wider K needs its own
    table2 = {("phi", "dV"): 1e-7, ("omega_w", "delta"): 1e-7}
    np.testing.assert_array_equal(
        np.asarray(gain_weights_for(GainPolicy(), table2)), np.asarray(LearnerConfig().gain_weights)
    )
    with pytest.raises(ValueError, match="gain_weights"):
        Learner.for_scenario(scenario, policy=policy)
    with pytest.raises(ValueError, match="gain_weights"):
        gain_weights_for(policy, {("phi", "slope"): 1.0})


@pytest.mark.slow
def test_a_user_policy_form_drives_the_closed_loop_with_its_wider_gain_matrix():
    from terralearn.learn import SlopeFramePolicy, gain_weights_for

    scenario = Scenario.paper()
    policy = SlopeFramePolicy()
    table2 = {("phi", "dV"): 1e-7, ("omega_w", "delta"): 1e-7}
    config = dataclasses.replace(LearnerConfig(), gain_weights=gain_weights_for(policy, table2))
    learner = Learner.for_scenario(scenario, config, policy=policy)
    result = simulate(scenario, learner, jax.random.key(4), jnp.asarray(100.0), 60)
    gains = np.asarray(result.trace.controller.gains)
    assert gains.shape == (60, 10) and np.all(np.isfinite(gains))
    assert np.all(np.abs(gains) <= 20.0 + 1e-5)
    assert "sin(delta) cos(psi) [-]" in learner.model_equations(result.controller_state)


def test_the_track_frame_features_are_the_grade_along_and_across_the_track_whatever_the_heading():
    from terralearn.control import observe
    from terralearn.learn import TrackFramePolicy
    from terralearn.tracks import nearest, point_at

    scenario = Scenario.paper()
    policy = TrackFramePolicy()
    grade = math.sin(float(scenario.terrain.slope))
    p = np.asarray(point_at(scenario.track, 2.0)[0])
    tangent = np.asarray(nearest(scenario.track, jnp.asarray(p)).tangent)
    theta = math.atan2(tangent[1], tangent[0])
    rows = []
    for psi in (theta, theta + 0.7, theta - 1.2):  # crabbing either way, same place
        state = jnp.array([p[0], p[1], 0.1, 0.0, psi, 0.0])
        obs = observe(scenario.track, state, 0.5, 0.3, scenario.terrain.slope, 0.1)
        rows.append(np.asarray(policy.features(obs)))
    # gravity's in-plane pull (0, -g sin delta): back along the tangent by grade sin(theta),
    # and off the track to the right of travel by grade cos(theta)
    for x in rows:
        assert x[3] == pytest.approx(grade * math.sin(theta), abs=1e-5)
        assert x[4] == pytest.approx(grade * math.cos(theta), abs=1e-5)
    assert abs(rows[1][0] - rows[0][0]) > 0.3  # alpha follows the heading, the grade does not


def test_the_baseline_row_of_the_control_rollouts_drives_the_model_with_eq_11():
    from terralearn.control import baseline_policy, observe
    from terralearn.learn import fitness as fit
    from terralearn.tracks import nearest, point_at

    scenario = Scenario.paper()
    learner = Learner.for_scenario(scenario)
    c, ctx, track = learner.config, learner.control_context, learner.track
    theta = jnp.array([5.0, 1.0])
    p = point_at(track, 1.0)[0]
    start = jnp.array([p[0] + 0.05, p[1] - 0.04, 0.3, 0.1, 0.5, 0.2])
    args = (learner.model, ctx, learner.policy, theta, jnp.zeros(6), start, track)
    args += (learner.desired_speed, learner.look_ahead, c.control_horizon)
    # (each call compiled whole: run op by op, its many small programs take longer)
    control_fitness = eqx.filter_jit(fit.control_fitness)
    got = control_fitness(*args, c.tracking_weights, c.gain_weights, learner.baseline, True)

    # the same rollout by hand, one Python step at a time
    @jax.jit
    def by_hand(state):
        obs = observe(
            track,
            state,
            learner.desired_speed,
            learner.look_ahead,
            ctx.slope,
            ctx.vehicle.cg_to_rear,
        )
        action = ctx.vehicle.clip_action(baseline_policy(learner.baseline, obs))
        return learner.model.predict(theta, state, action, ctx)

    state, dt = start, float(ctx.dt)
    for _ in range(c.control_horizon):
        state = by_hand(state)
    arc = (
        float(nearest(track, start[:2]).arc) + float(learner.desired_speed) * c.control_horizon * dt
    )
    reference = np.asarray(point_at(track, arc)[0])
    psi = float(state[4])
    speed = float(state[2]) * math.cos(psi) + float(state[3]) * math.sin(psi)
    errors = np.array([reference[0] - float(state[0]), reference[1] - float(state[1]), 0.0])
    errors[2] = float(learner.desired_speed) - speed
    expected = float(np.sum(np.asarray(c.tracking_weights) * errors**2))
    assert float(got) == pytest.approx(expected, rel=1e-4)
    # and it is not the zero-gain policy's rollout
    zero = control_fitness(*args, c.tracking_weights, c.gain_weights)
    assert float(zero) != pytest.approx(expected, rel=1e-2)
    # the start's observation and waypoint, computed once for all candidates, give the same
    origins = fit.rollout_origins(
        track, start, learner.desired_speed, learner.look_ahead, c.control_horizon, ctx
    )
    np.testing.assert_allclose(np.asarray(origins[1][0]), reference, atol=1e-6)
    given = control_fitness(
        *args, c.tracking_weights, c.gain_weights, learner.baseline, True, origins
    )
    assert float(given) == float(got)
    with pytest.raises(ValueError, match="control_horizon"):
        Learner.for_scenario(scenario, dataclasses.replace(c, control_horizon=0))


def test_compare_rule_switches_only_as_documented(icy_run):
    # docs/learner.md section 6, checked step by step on the trace
    _, learner, result = icy_run
    c, info = learner.config, result.trace.controller
    acted = np.asarray(result.trace.acted)
    time = np.asarray(result.trace.time)
    pred, smooth = np.asarray(info.prediction_error), np.asarray(info.tracking_error)
    own, base = np.asarray(info.learned_tracking), np.asarray(info.baseline_tracking)
    assert np.all(np.isfinite(base[time > 1.0]))
    on = np.flatnonzero((acted[1:] == 1) & (acted[:-1] == 0)) + 1
    assert len(on) >= 1
    for k in on:
        assert time[k] >= c.min_learning_time and pred[k] < c.switch_prediction_error
        first = k == on[0]
        assert smooth[k] < c.switch_tracking_error or (not first and own[k] < base[k])
    off = np.flatnonzero((acted[1:] == 0) & (acted[:-1] == 1)) + 1
    for k in off:
        assert pred[k] > c.fallback_prediction_error or base[k] <= own[k]


def test_neighbour_challengers_are_the_joint_pattern_around_the_best():
    scenario = Scenario.paper()
    learner = Learner.for_scenario(scenario)  # the default has them
    config = dataclasses.replace(LearnerConfig(), neighbour_challengers=False)
    plain = Learner.for_scenario(scenario, config)
    best = jnp.array([0.5, 8.0])
    rows = np.asarray(learner.challengers_around(best))
    assert rows.shape == (learner.chain_count, 2) and learner.chain_count == plain.chain_count + 16
    np.testing.assert_array_equal(rows[: plain.chain_count], plain.challengers_around(best))
    extra = rows[plain.chain_count :]
    # both scales, every joint step but the centre: ratios 2^(+-1/2) and 2^(+-1/8), or 1
    ratios = np.log2(extra / np.asarray(best))
    for scale, part in ((0.5, ratios[:8]), (0.125, ratios[8:])):
        steps = np.round(part / scale)
        np.testing.assert_allclose(part, steps * scale, atol=1e-5)
        assert {tuple(s) for s in steps} == {
            (i, j) for i in (-1.0, 0.0, 1.0) for j in (-1.0, 0.0, 1.0) if (i, j) != (0.0, 0.0)
        }
    # clipped to the bounds near the upper one
    top = np.asarray(learner.challengers_around(jnp.array([19.0, 19.0])))
    assert top.max() <= 20.0


def test_a_batch_of_rovers_gives_each_single_run_its_numbers(icy_run, shared_program):
    # vmap over seeds and terrains (the throughput benchmark's batch, where the model
    # calls merge the rovers into their row axis) against one rover at a time (the icy
    # drive's program: its terrain values are traced). The batched and the single
    # compilations round some operations differently in the last bit; stick and slip and
    # the GA's ranking amplify that over tens of steps, so the comparison covers 20 steps,
    # in which a mix-up of the rovers would show at once (their estimates differ by more
    # than 30% within them).
    scenario, learner, _ = icy_run
    compared = 20

    def run(key, mu_w, steps):
        out = simulate(scenario.replace(mu_w=mu_w), learner, key, jnp.asarray(100.0), steps)
        return out.trace.action[:compared], out.trace.controller.estimates.value[:compared]

    keys = jax.random.split(jax.random.key(3), 2)
    mu_w = jnp.array([1.0, 0.6])
    # the batch for the compared steps only (its own program either way)
    batch = jax.jit(jax.vmap(lambda key, mu_w: run(key, mu_w, compared)))
    batch_actions, batch_values = batch(keys, mu_w)
    for i in range(2):
        with shared_program("icy"):
            actions, values = run(keys[i], mu_w[i], STEPS)
        np.testing.assert_allclose(np.asarray(batch_actions[i]), np.asarray(actions), atol=1e-4)
        np.testing.assert_allclose(np.asarray(batch_values[i]), np.asarray(values), rtol=1e-4)
    apart = np.abs(np.asarray(batch_values[0]) / np.asarray(batch_values[1]) - 1.0)
    assert apart.max() > 0.3


def test_the_on_device_summary_of_a_run_is_the_host_one(icy_run):
    # the reduction a sweep applies to each learner run before it leaves the device
    from terralearn.experiment.learner_run import learner_result, learner_summary

    scenario, learner, result = icy_run
    host = learner_summary(learner, scenario, result, 7, 100, 0.0)
    device = jax.jit(learner_result)(scenario, learner, result)
    for key in ("T_c_dynamics", "T_c_control", "switch_time_s", "learned_fraction"):
        want, got = host[key], float(device[key])
        assert (np.isnan(want) and np.isnan(got)) or got == pytest.approx(want, abs=1e-6), key
    assert np.isfinite(host["T_c_dynamics"])  # the icy drive identifies mu_w
    assert float(device["metrics"].J_tot) == pytest.approx(host["J_tot"], rel=1e-5)
    assert float(device["metrics_full"].J_tot) == pytest.approx(host["J_tot_full"], rel=1e-5)
    for i, name in enumerate(learner.model.names):
        assert float(device["value"][i]) == pytest.approx(host[f"{name}_hat"], rel=1e-6)
        assert [float(device["low"][i]), float(device["high"][i])] == pytest.approx(
            host[f"{name}_ci"], rel=1e-6
        )
        assert bool(device["identifiable"][i]) == host[f"{name}_identifiable"]
    np.testing.assert_allclose(device["K"], host["K"], rtol=1e-6)


def test_the_evidence_keeps_the_weights_of_its_own_time(icy_run):
    # Once the learned policy drives smoothly the residuals shrink, and with them the
    # residual variance estimate (on a sliding seed the heading's fell 400-fold within two
    # minutes without a located step). The evidence gathered before must keep the weights
    # of the residuals it came with: a later change of the residual statistics moves
    # neither the reported estimate nor its interval.
    _, learner, result = icy_run
    state = result.controller_state
    before = learner.estimates(state)
    assert bool(np.asarray(before.identifiable)[1])  # mu_w (the icy drive's wheels slip)
    quieter = eqx.tree_at(
        lambda s: s.residual_ss, state, state.residual_ss * jnp.array([1.0, 0.5, 1e-3])
    )
    after = learner.estimates(quieter)
    for field in ("value", "low", "high", "evidence"):
        np.testing.assert_array_equal(
            np.asarray(getattr(after, field)), np.asarray(getattr(before, field))
        )


def test_traced_settings_give_the_numbers_of_constant_ones(icy_run):
    # the fixture's settings are float32 arrays (LearnerConfig.traced); as Python floats,
    # constants of the program, the learner reports the same from the same state
    _, learner, result = icy_run
    state = result.controller_state
    assert isinstance(learner.config.conflict_ratio, jax.Array)
    constant = eqx.tree_at(lambda l: l.config, learner, LearnerConfig())
    assert isinstance(constant.config.conflict_ratio, float)
    traced, plain = learner.estimates(state), constant.estimates(state)
    for field in ("value", "low", "high", "identifiable"):
        np.testing.assert_allclose(
            np.asarray(getattr(traced, field)), np.asarray(getattr(plain, field)), rtol=1e-6
        )


def test_a_reported_interval_is_never_narrower_than_the_floor(icy_run):
    scenario, learner, result = icy_run
    state = result.controller_state

    def with_floor(floor):
        config = dataclasses.replace(learner.config, interval_floor=floor)
        return eqx.tree_at(lambda l: l.config, learner, config).estimates(state)

    # 2%, four times the default: above what the statistics alone claim at the end of this
    # drive (+-0.55% on mu_w), as the default is on shorter drives (what made it needed)
    floor = 0.02
    est, bare = with_floor(floor), with_floor(0.0)
    ident = np.asarray(est.identifiable)
    assert ident[1] and floor > 0  # mu_w on the icy drive
    value, low, high = (np.asarray(x) for x in (est.value, est.low, est.high))
    assert np.all(high[ident] - value[ident] >= floor * value[ident] * (1 - 1e-4))
    assert np.all(value[ident] - low[ident] >= floor * value[ident] * (1 - 1e-4))
    # the floor widens the interval only: the value and what is identifiable do not move
    np.testing.assert_array_equal(np.asarray(bare.identifiable), ident)
    np.testing.assert_allclose(bare.value, est.value)
    assert np.all(np.asarray(bare.low) >= low - 1e-7) and np.all(
        np.asarray(bare.high) <= high + 1e-7
    )
    # the statistics alone claim less than the floor: it widens mu_w's interval
    assert float(bare.high[1] - bare.low[1]) < float(high[1] - low[1])
    with pytest.raises(ValueError, match="interval_floor"):
        Learner.for_scenario(scenario, LearnerConfig(interval_floor=0.05))


def test_the_innovation_gate_bounds_what_one_step_can_move(icy_run):
    # Huber's weight on the normalised innovation z = e / sqrt(S) of a located step, with
    # e its residual predicted at the located estimate and S = 1 + J P J^T
    scenario, learner, result = icy_run
    state = result.controller_state
    # Huber's weight alone: without the move bound (the next test)
    learner = eqx.tree_at(
        lambda l: l.config, learner, dataclasses.replace(learner.config, innovation_move_bound=0.0)
    )
    k = learner.config.innovation_gate
    A, b = learner._system(state.located_information, state.located_gradient)
    P = np.linalg.inv(np.asarray(A, np.float64))
    theta = P @ np.asarray(b, np.float64)
    center = theta * np.array([1.05, 0.9])  # a linearisation point off the estimate
    J = np.array([[0.0, 40.0], [3.0, -25.0], [0.0, 0.0]])
    S = 1.0 + np.einsum("cd,de,ce->c", J, P, J)
    agree = -J @ (theta - center)  # the residual the located estimate predicts
    for z in (0.0, 0.5 * k, 2.0 * k, 10.0 * k, 1e3 * k):
        r = agree + z * np.sqrt(S) * np.array([1.0, -1.0, 1.0])
        root = np.asarray(
            learner._innovation_weight(
                state, jnp.asarray(J, jnp.float32), jnp.asarray(r, jnp.float32), center
            )
        )
        want = 1.0 if z <= k else k / z
        assert root**2 == pytest.approx(np.full(3, want), rel=2e-3), z
        # bounded influence: the weighted innovation w |e| never exceeds k sqrt(S)
        assert np.all(root**2 * z * np.sqrt(S) <= k * np.sqrt(S) * (1 + 2e-3))
    off = eqx.tree_at(
        lambda l: l.config, learner, dataclasses.replace(learner.config, innovation_gate=np.inf)
    )
    r = agree + 1e3 * np.sqrt(S)
    np.testing.assert_array_equal(
        off._innovation_weight(state, jnp.asarray(J, jnp.float32), jnp.asarray(r), center), 1.0
    )
    with pytest.raises(ValueError, match="innovation_gate"):
        Learner.for_scenario(scenario, LearnerConfig(innovation_gate=0.0))


def test_the_move_bound_bounds_the_located_estimates_move(icy_run):
    # the option: one step moves the located estimate by at most b of its standard
    # deviations (in the metric of the located precision A before the step)
    scenario, learner, result = icy_run
    state = result.controller_state
    A, b = learner._system(state.located_information, state.located_gradient)
    A = np.asarray(A, np.float64)
    P = np.linalg.inv(A)
    theta = P @ np.asarray(b, np.float64)
    center = theta * np.array([1.05, 0.9])
    J = np.array([[0.0, 40.0], [3.0, -25.0], [0.0, 0.0]])
    S = 1.0 + np.einsum("cd,de,ce->c", J, P, J)
    agree = -J @ (theta - center)

    def move(learner, r):
        root = np.asarray(
            learner._innovation_weight(
                state, jnp.asarray(J, jnp.float32), jnp.asarray(r, jnp.float32), center
            ),
            np.float64,
        )
        w = root**2
        e = r + J @ (theta - center)
        step = -np.linalg.solve(A + (J.T * w) @ J, J.T @ (w * e))
        # and the move the same weighted step would make against the old evidence alone
        alone = P @ (J.T @ (w * e))
        return np.sqrt(step @ A @ step), w, np.sqrt(alone @ A @ alone)

    def bounded(b):
        config = dataclasses.replace(learner.config, innovation_move_bound=b)
        return eqx.tree_at(lambda l: l.config, learner, config)

    for z in (0.5, 2.0, 10.0, 1e3):
        r = agree + z * learner.config.innovation_gate * np.sqrt(S) * np.array([1.0, -1.0, 1.0])
        free, huber, alone = move(bounded(0.0), r)  # Huber's weights alone
        for b in (0.5, 2.0):
            moved, w, _ = move(bounded(b), r)
            assert moved <= b * (1 + 1e-3), (z, b, moved)
            # Huber's weights, scaled by min(1, b / m0), m0 the move of the Huber-weighted
            # step against the old evidence alone (never less than its move: the bound holds)
            assert free <= alone * (1 + 1e-6)
            np.testing.assert_allclose(w, huber * min(1.0, b / alone), rtol=2e-3)
    assert free > 2.0  # the steps far out move the estimate by more than either bound
    with pytest.raises(ValueError, match="innovation_move_bound"):
        Learner.for_scenario(scenario, LearnerConfig(innovation_move_bound=-1.0))


def _drive_online(online, key, steps, jitter, told, seed=0):
    """A rover calling ``online``'s compiled step once per control period, its loop's
    periods ``dt + e`` (``e ~ N(0, jitter^2)``, clipped at ``dt / 2``; the truth stepped
    over each), telling the step each period's duration if ``told``. The last estimates."""
    from terralearn import sensing

    scenario = online.scenario
    dt = float(scenario.dt)
    advance = jax.jit(lambda s, a, d: scenario.stepper.step(scenario.physics, s, a, 0.0, d)[0])
    measure = jax.jit(lambda k, s: sensing.measure(k, scenario.noise, s))
    keys = jax.random.split(key, steps + 1)
    rng = np.random.default_rng(seed)
    truth = jnp.asarray(scenario.start, jnp.float32)
    state = online.init(keys[-1], measure(keys[0], truth))
    step = online.compiled_step()
    clock, period = 0.0, dt
    for k in range(steps):
        z = measure(keys[k], truth)
        told_period = np.float32(period) if told else None
        state, action, info = step(state, z, np.float32(clock), None, told_period)
        period = dt + float(np.clip(jitter * rng.normal(), -dt / 2, dt / 2))
        truth = advance(truth, action, np.float32(period))
        clock += period
    return info.estimates


@pytest.mark.slow
@ONLINE
def test_a_rover_that_tells_its_jittered_periods_learns_as_on_fixed_ones(icy_run):
    # a control loop that keeps its 0.2 s only to 10 ms (1 sigma): the rover's clock tells
    # the online step each period's duration, and the learner's model integrates over it.
    # mu_w ends within 1% of the truth, inside its interval (told the nominal period instead,
    # the same drives ended 1-2% off, docs/learner.md section 10)
    scenario, learner, _ = icy_run
    online = OnlineLearner(learner=learner, scenario=scenario)
    est = _drive_online(online, jax.random.key(7), STEPS, 0.01, told=True)
    value, low, high = (float(x[1]) for x in (est.value, est.low, est.high))
    assert bool(est.identifiable[1]) and low <= 0.6 <= high
    assert value == pytest.approx(0.6, rel=0.01)


def test_the_model_numerics_are_the_truths_but_auto_sweeps_unless_given_and_rollouts_share_them():
    from terralearn.dynamics import MoreauStepper
    from terralearn.learn import ViscousCoulombModel

    euler = Scenario.paper().replace(stepper=MoreauStepper(sweeps=6, pose_update="euler"))
    learner = Learner.for_scenario(euler, LearnerConfig(control_substeps=10))
    # the truth's substeps and pose update; "auto" sweeps: 2 for the tied friction model
    assert learner.context.stepper == MoreauStepper(100, 2, "euler")
    assert learner.control_context.stepper == MoreauStepper(10, 2, "euler")
    # ... the truth's for a model whose coefficients share contacts, never more than the truth's
    separated = Learner.for_scenario(euler, model=ViscousCoulombModel()).context.stepper
    assert separated == euler.stepper
    one = Scenario.paper().replace(stepper=MoreauStepper(sweeps=1))
    assert Learner.for_scenario(one).context.stepper == MoreauStepper(sweeps=1)
    for bad in (-1, "fast", 2.0, True):
        with pytest.raises(ValueError, match="model_sweeps"):
            Learner.for_scenario(euler, LearnerConfig(model_sweeps=bad))
    own = Learner.for_scenario(euler, LearnerConfig(model_sweeps=0)).context.stepper
    assert own == euler.stepper  # 0: the truth's
    truths = LearnerConfig(model_sweeps=0)
    given = Learner.for_scenario(euler, truths, model_stepper=MoreauStepper())
    assert given.context.stepper.pose_update == "trapezoid"
    assert given.control_context.stepper == MoreauStepper(LearnerConfig().control_substeps)
    # from the configuration (what a TOML file can set): a truth finer than the model
    finer = Scenario.paper().replace(stepper=MoreauStepper(substeps=800, sweeps=16))
    config = LearnerConfig(model_substeps=100, model_sweeps=4)
    assert Learner.for_scenario(finer, config).context.stepper == MoreauStepper()
    half = Learner.for_scenario(finer, LearnerConfig(model_substeps=400)).context.stepper
    assert half == MoreauStepper(substeps=400, sweeps=2)
    with pytest.raises(ValueError, match="model_substeps"):
        Learner.for_scenario(finer, LearnerConfig(model_substeps=-1))
