"""What the accumulated evidence may claim (issue 3, Identifiability and Calibration): the
robust covariance against a Monte Carlo reference, evidence that the data contradict, and a
model propped up by its own velocities."""

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn import Scenario
from terralearn.experiment import simulate
from terralearn.learn import Learner, LearnerConfig
from terralearn.learn.fitness import spd_inverse
from terralearn.learn.learner import accumulate_scores, robust_variance


def test_accumulated_scores_are_the_explicit_kernel_sum():
    rng = np.random.default_rng(0)
    K, C, D, phi = 30, 2, 2, 0.7
    scores = rng.normal(size=(K, C, D))
    gates = rng.uniform(0.9, 1.0, size=(K, C))
    products, trail = jnp.zeros((C, D, C, D)), jnp.zeros((C, D))
    for k in range(K):
        products, trail = accumulate_scores(
            products, trail, jnp.asarray(scores[k]), jnp.asarray(gates[k]), phi
        )
    # weight left on step j for component c: the product of the later steps' gates
    w = np.array([[np.prod(gates[j + 1 :, c]) for c in range(C)] for j in range(K)])
    lags = np.abs(np.arange(K)[:, None] - np.arange(K)[None, :])
    a = w[:, :, None] * scores  # (K, C, D)
    expected = np.einsum("jl,jcd,lfe->cdfe", phi**lags, a, a)
    np.testing.assert_allclose(np.asarray(products), expected, rtol=1e-4, atol=1e-6)


def test_robust_variance_matches_monte_carlo_under_heteroskedastic_noise():
    # A straight line fitted by least squares, with noise that grows with the regressor (as
    # the residuals grow on the slipping steps that carry the friction information): the
    # model-based variance is too small, the sandwich agrees with the spread of the
    # estimates over many repetitions.
    rng = np.random.default_rng(1)
    n, reps = 300, 2000
    u = rng.normal(size=n)
    X = np.stack([np.ones(n), u], axis=1)  # (n, 2)
    noise_std = 0.1 + u**2
    Y = X @ np.array([1.0, 2.0]) + noise_std * rng.normal(size=(reps, n))
    XtX = X.T @ X
    theta_hat = np.linalg.solve(XtX, X.T @ Y.T).T  # (reps, 2)
    residual = Y - theta_hat @ X.T
    v = np.sum(residual**2, axis=1) / (n - 2)

    # the learner's conventions: r(theta) = y - x theta, J = -x, one pose component
    J = jnp.asarray(-X)[:, None, :]  # (n, C=1, D)

    def robust(residual_k, variance):
        # whitened as the learner accumulates them: J e / v (J / sqrt(v) times e / sqrt(v))
        scores = J * jnp.asarray(residual_k)[:, None, None] / variance

        def body(carry, score):
            return accumulate_scores(*carry, score, jnp.ones(1), 0.0), None

        (products, _), _ = jax.lax.scan(body, (jnp.zeros((1, 2, 1, 2)), jnp.zeros((1, 2))), scores)
        cov = spd_inverse(jnp.asarray(XtX) / variance)
        return robust_variance(cov, products), jnp.diagonal(cov)

    robust_var, model_var = jax.vmap(robust)(
        jnp.asarray(residual, jnp.float32), jnp.asarray(v, jnp.float32)
    )
    reference = theta_hat.var(axis=0)
    np.testing.assert_allclose(np.asarray(robust_var).mean(axis=0), reference, rtol=0.15)
    # the model-based variance of the slope misses the heteroskedasticity by far
    assert float(np.asarray(model_var).mean(axis=0)[1]) < 0.5 * reference[1]


class _Planted(Learner):
    """A learner whose accumulated evidence (all and located) starts confidently at
    ``theta +- std`` where ``plant_evidence`` is set, and whose whole dynamics population
    starts at ``theta`` where ``plant_members`` is set (with neither, it is the plain
    learner). All four are arrays (traced), so that plantings of other values, or none, on
    the same settings are one compiled loop."""

    theta: jax.Array  # (D,)
    std: jax.Array  # (D,)
    plant_evidence: jax.Array  # () bool
    plant_members: jax.Array  # () bool

    def init(self, key, observation):
        state = super().init(key, observation)
        # whitened, as the learner accumulates it (residuals of ~1 mm in x: the residual
        # statistics below say so)
        precision = jnp.diag(1.0 / self.std**2)
        information = jnp.zeros((3, 2, 2)).at[0].set(precision)
        evidence = (
            information,
            jnp.einsum("cde,e->cd", information, self.theta),
            information,
            jnp.einsum("cde,e->cd", information, self.theta),
            jnp.array([8e-6, 8e-6, 8e-7]),
            jnp.asarray(10.0),
        )

        def fields(s):
            return (
                s.information,
                s.gradient,
                s.located_information,
                s.located_gradient,
                s.residual_ss,
                s.residual_count,
            )

        planted = tuple(
            jnp.where(self.plant_evidence, new, old)
            for new, old in zip(evidence, fields(state), strict=True)
        )
        members = state.dynamics.members
        members = jnp.where(
            self.plant_members, jnp.broadcast_to(self.theta, members.shape), members
        )
        return eqx.tree_at(lambda s: (*fields(s), s.dynamics.members), state, (*planted, members))


# mu_w = 6 +- 0.05 against a true 0.6: what linearisations far from the truth made on a
# drive of benchmarks.learner_eval before the conflict test
FAR = ((5.0, 6.0), (1.0, 0.05))
# the trap of a seed of ``make run``: little lateral friction, too much wheel friction (the
# model slides sideways where the rover does not, and the wheels grip for it)
SLIDE = ((0.65, 2.0), (0.05, 0.05))
# a population at mu_s = 8, above the sticking threshold (no evidence planted)
STUCK = ((8.0, 1.0), None)
PLANTED_STEPS = 250
STICKING_STEPS = 600


def _run_planted(shared_program, planted, scenario, key, steps=PLANTED_STEPS, **config):
    """The trace of ``steps`` periods of the learner with ``planted`` (``(theta, std)``:
    members and evidence; ``(theta, None)``: members only; ``None``: nothing). Terrain
    and float settings traced: the runs on the same sizes and length share one program."""
    scenario = scenario.traced_terrain()
    config = dataclasses.replace(LearnerConfig(), **config)
    base = Learner.for_scenario(scenario, config.traced())
    theta, std = planted or (None, None)
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    learner = _Planted(
        **fields,
        theta=jnp.asarray(theta if theta is not None else (1.0, 1.0), jnp.float32),
        std=jnp.asarray(std if std is not None else (1.0, 1.0), jnp.float32),
        plant_evidence=jnp.asarray(std is not None),
        plant_members=jnp.asarray(theta is not None),
    )
    name = f"planted-{config.challengers}-{config.line_challengers}-{steps}"
    with shared_program(name):
        key = jax.random.key(key) if isinstance(key, int) else key
        result = simulate(scenario, learner, key, jnp.asarray(100.0), steps)
    return result.trace


def _final_mu_w_and_count(trace, flag):
    """The final ``mu_w`` and on how many steps the info ``flag`` was set."""
    mu_w = float(trace.controller.estimates.value[-1, 1])
    return mu_w, int(np.asarray(getattr(trace.controller, flag)).sum())


@pytest.mark.parametrize("conflict_ratio", [0.25, 0.0])
def test_evidence_the_data_contradict_is_discarded(conflict_ratio, shared_program):
    scenario = Scenario.paper().replace(slope=math.radians(20.0), mu_s=3.0, mu_w=0.6)
    trace = _run_planted(shared_program, FAR, scenario, 5, conflict_ratio=conflict_ratio)
    mu_w, resets = _final_mu_w_and_count(trace, "evidence_reset")
    if conflict_ratio:
        assert resets >= 1
        assert mu_w == pytest.approx(0.6, rel=0.05)
    else:  # without the test the planted evidence pins the population far from the truth
        assert resets == 0
        assert abs(mu_w - 0.6) > 1.0


# without the challengers (and the conflict tests) a program of its own: slow
@pytest.mark.parametrize("challengers", [16, pytest.param(0, marks=pytest.mark.slow)])
def test_a_model_propped_up_by_its_own_velocities_is_replaced(challengers, shared_program):
    # The stored velocities are the GA's best's own predictions; with mu_s = 0.65, mu_w = 2
    # they make the wrong model fit the window. Challengers carrying their own velocities get
    # out (the fixed ones and those on the lines through the best). Without them and without
    # the conflict tests (conflict_ratio 0 turns off both the window's and the challengers'),
    # the trap holds. (Since the evidence keeps the weights of its own time, the window
    # conflict test alone also gets out of this planted trap, by discarding the evidence:
    # docs/learner.md section 4.)
    scenario = Scenario.paper()
    off = {} if challengers else {"conflict_ratio": 0.0}
    trace = _run_planted(
        shared_program,
        SLIDE,
        scenario,
        1,
        challengers=challengers,
        line_challengers=15 if challengers else 0,
        **off,
    )
    mu_w, escapes = _final_mu_w_and_count(trace, "velocity_reset")
    if challengers:
        assert escapes >= 1
        assert mu_w == pytest.approx(1.0, rel=0.05)
    else:
        assert escapes == 0
        assert mu_w > 1.5


# without the line challengers the sticking test's program (600 periods): slow
@pytest.mark.parametrize("line_challengers", [15, pytest.param(0, marks=pytest.mark.slow)])
def test_a_model_that_sticks_where_the_rover_slides_is_led_down_the_line(
    line_challengers, shared_program
):
    # 30 deg with mu_s = 0.6, about tan 30 deg: the lateral contacts sit at their Coulomb
    # bound on most periods. Every mu_s above the sticking threshold predicts the same (a
    # hinge, flat), so a population at mu_s = 8 sees no gradient towards 0.6 and stays.
    # The challengers on the mu_s line through the GA's best include 0.625, whose chain
    # predicts the poses better; injected, the GA refines it to the truth. (Without them
    # the run is as long as the next test's, whose settings it shares: one program; it is
    # compared at the challengers' run length. Later the unled GA wanders: on the AMD EPYC
    # host of 2026-12-20 it stayed near 8 to period 300 and then, its best's mu_w between 3
    # and 13, ended at mu_s 1.13, where earlier hosts' float rounding kept it above 2.)
    scenario = Scenario.paper().replace(slope=math.radians(30.0), mu_s=0.6, mu_w=1.0)
    steps = PLANTED_STEPS if line_challengers else STICKING_STEPS
    trace = _run_planted(
        shared_program, STUCK, scenario, 0, steps, line_challengers=line_challengers
    )
    est = trace.controller.estimates
    value = np.asarray(est.value[-1])
    assert np.asarray(trace.slipping)[:, [1, 3]].any(axis=1).mean() > 0.5  # it does slide
    assert value[1] == pytest.approx(1.0, rel=0.05)
    if line_challengers:
        assert value[0] == pytest.approx(0.6, rel=0.05)
        assert bool(est.identifiable[-1, 0])
        assert float(est.low[-1, 0]) <= 0.6 <= float(est.high[-1, 0])
    else:  # at the same number of periods, still stuck far above the truth
        assert float(est.value[PLANTED_STEPS - 1, 0]) > 2.0


def test_t_quantile_is_students():
    from scipy.stats import t

    from terralearn.learn.learner import t_quantile

    for dof in (1.0, 2.0, 4.5, 30.0, 64.0):
        assert float(t_quantile(jnp.asarray(dof))) == pytest.approx(
            t.ppf(0.975, math.floor(dof)), rel=1e-5
        )
    assert float(t_quantile(jnp.asarray(500.0))) == pytest.approx(1.96)
    assert float(t_quantile(jnp.asarray(0.5))) == np.inf


@pytest.mark.slow
def test_a_sticking_coefficient_is_not_claimed(shared_program):
    # Slick terrain (15 deg, mu_s = 2, mu_w = 0.4), seed 7 of benchmarks.learner_eval: the
    # rover's lateral contacts slip on few control periods in 120 s, so the drive bounds
    # mu_s from below and little more. The model slides sideways wherever its mu_s is below
    # what the drive needs, and the one-sided curvature there can make a narrow interval at
    # that threshold (0.51-1.24 against the true 2 on this drive, before the evidence kept
    # the weights of its own time; [0, 6.9] without the range test since); the range test
    # keeps those steps out of what is reported, and mu_w, which the baseline's wheel-rate
    # jumps locate, stays found. (Without the line challengers, which lead the GA down to
    # mu_s near 2 on this drive and change the drive with it: this test is about the
    # hinge's curvature alone.) The loop is closed, so how often the rover slides depends on
    # the learner: 51 of the 600 periods with the innovation gate of stop 25 (28 with it off,
    # none in the first 60 s either way), 22 at the chains' scoring guard of 2026-12-17, at
    # most 10 before, 68 with the terrain and the settings traced (float rounding, stop 29;
    # the first at 64 s); the premise is that slides stay rare: none in the first 60 s, and
    # on under 15% of the periods.
    scenario = Scenario.paper().replace(slope=math.radians(15.0), mu_s=2.0, mu_w=0.4)
    key = jax.random.split(jax.random.key(0), 10)[7]
    trace = _run_planted(shared_program, None, scenario, key, STICKING_STEPS, line_challengers=0)
    est = trace.controller.estimates
    low, high = np.asarray(est.low[-1]), np.asarray(est.high[-1])
    slid = np.asarray(trace.slipping)[:, [1, 3]].any(axis=1)
    assert not slid[:300].any() and slid.sum() < 0.15 * STICKING_STEPS
    assert low[0] <= 2.0 <= high[0]
    assert not bool(est.identifiable[-1, 0])
    assert float(est.value[-1, 1]) == pytest.approx(0.4, rel=0.05)
    assert bool(est.identifiable[-1, 1])


# the tests of the glaze drive's online learner on one worker (its fixture compiles the
# step with the stall fallback on; split over two, both workers would)
GLAZE = pytest.mark.xdist_group("glaze_online")


@pytest.fixture(scope="module")
def glaze_online():
    """The online learner on the 30 deg, mu_s = 0.4, mu_w = 0.6 terrain after 61 control
    periods of a baseline drive's measurements (12 s: the challengers' test is armed)."""
    from terralearn.experiment.run import baseline_controller
    from terralearn.learn import OnlineLearner

    scenario = Scenario.paper().replace(slope=math.radians(30.0), mu_s=0.4, mu_w=0.6)
    drive = simulate(scenario, baseline_controller(), jax.random.key(1), jnp.asarray(1.0), 90)
    measurements = np.asarray(drive.trace.measurement)
    # the stall fallback (an option) on: its own test below; the chains' test is unaffected
    config = dataclasses.replace(LearnerConfig(), stall_time=5.0)
    online = OnlineLearner(learner=Learner.for_scenario(scenario, config), scenario=scenario)
    step = online.compiled_step()
    state = online.init(jax.random.key(0), measurements[0])
    for k in range(61):
        state, _, _ = step(state, measurements[k], np.float32(0.2 * k))
    return online, step, state, measurements


@GLAZE
def test_the_chains_are_scored_only_on_settled_residual_statistics(glaze_online):
    # Just after an evidence reset the residual statistics rest on one transition, and the
    # chains' errors whitened by that variance are 10^4-10^5 times the usual for every chain
    # alike: one such step swamped the 5 s smoothing of all of them for half a minute on a
    # glaze seed (docs/learner.md section 4). Such a step carries the chains' velocities on
    # but leaves their smoothed errors as they were; with settled statistics it scores them.
    _, step, (est, settled), measurements = glaze_online
    assert float(settled.residual_count) >= 5.0 and bool(np.isfinite(settled.chain_error).all())
    fresh = eqx.tree_at(
        lambda s: (s.residual_ss, s.residual_count),
        settled,
        (settled.residual_ss / settled.residual_count, jnp.ones_like(settled.residual_count)),
    )
    time = np.float32(0.2 * 61)
    (_, scored), _, _ = step((est, settled), measurements[61], time)
    (_, kept), _, _ = step((est, fresh), measurements[61], time)
    assert not np.allclose(np.asarray(scored.chain_error), np.asarray(settled.chain_error))
    np.testing.assert_array_equal(np.asarray(kept.chain_error), np.asarray(settled.chain_error))
    np.testing.assert_array_equal(
        np.asarray(kept.chain_velocities), np.asarray(scored.chain_velocities)
    )
    assert not np.allclose(np.asarray(kept.chain_velocities), np.asarray(settled.chain_velocities))


@GLAZE
def test_a_learned_policy_that_parks_the_rover_hands_over_to_the_baseline(glaze_online):
    # On this terrain a policy judged over a 1 s horizon can prefer standing still to any
    # move, which slides: two seeds of benchmarks.learner_eval stood 0.2 m off the track for
    # 400-500 s. Once the smoothed forward speed falls below a quarter of the desired one
    # while the learned policy acts, the baseline drives for stall_time (here 5 s), and the
    # smoothing restarts from the desired speed; a rover that moves keeps its policy.
    online, step, (est, state), measurements = glaze_online
    config = online.learner.config
    v_d = float(online.learner.desired_speed)
    acting = eqx.tree_at(
        lambda s: (s.learned_active, s.first_switch_time),
        state,
        (jnp.ones((), bool), jnp.asarray(10.0, state.first_switch_time.dtype)),
    )
    parked = eqx.tree_at(lambda s: s.forward_speed, acting, jnp.zeros(()) + 0.1 * v_d)
    moving = eqx.tree_at(lambda s: s.forward_speed, acting, jnp.zeros(()) + v_d)
    time = np.float32(0.2 * 61)
    (_, after), _, info = step((est, parked), measurements[61], time)
    assert bool(info.stalled) and int(info.acted) == 0
    assert float(after.stall_hold) == pytest.approx(config.stall_time)
    assert float(after.forward_speed) == pytest.approx(v_d)
    (_, kept), _, info = step((est, moving), measurements[61], time)
    assert not bool(info.stalled) and float(kept.stall_hold) == 0.0
    held, k = (est, after), 62
    hold_steps = round(config.stall_time / float(online.scenario.dt))
    for _ in range(hold_steps - 1):  # the baseline keeps control through the hold
        held, _, info = step(held, measurements[k], np.float32(0.2 * k))
        assert bool(info.stalled) and int(info.acted) == 0
        k += 1
    held, _, info = step(held, measurements[k], np.float32(0.2 * k))
    assert not bool(info.stalled)


def test_the_effective_located_count_is_the_kernel_weighted_double_sum():
    # the recursion against the explicit sums over a random located pattern with forgetting
    from types import SimpleNamespace

    from terralearn.learn.learner import accumulate_count, effective_count

    rng = np.random.default_rng(3)
    phi, steps = 0.7, 300
    x = (rng.random((steps, 2)) < [0.1, 0.6]).astype(np.float32)
    kept = rng.uniform(0.97, 1.0, steps).astype(np.float32)
    count = kernel = trail = jnp.zeros(2)
    for k in range(steps):
        count, kernel, trail = accumulate_count(count, kernel, trail, x[k], kept[k], phi)
    # weight of step j at the end: the product of the later steps' kept factors
    w = np.array([np.prod(kept[j + 1 :], dtype=np.float64) for j in range(steps)])
    lag = np.abs(np.arange(steps)[:, None] - np.arange(steps)[None, :])
    for d in range(2):
        wx = w * x[:, d]
        assert float(count[d]) == pytest.approx(wx.sum(), rel=1e-4)
        assert float(kernel[d]) == pytest.approx(wx @ (phi**lag) @ wx, rel=1e-4)
    # a burst of n consecutive located steps counts n (1 - phi) / (1 + phi) and the edges;
    # steps far apart count one each
    n = 15
    burst = SimpleNamespace(located_count=jnp.zeros(1), located_kernel=jnp.zeros(1))
    c = k_ = t = jnp.zeros(1)
    for _ in range(n):
        c, k_, t = accumulate_count(c, k_, t, jnp.ones(1), 1.0, phi)
    burst.located_count, burst.located_kernel = c, k_
    exact = n**2 / (n + 2 * sum((n - h) * phi**h for h in range(1, n)))
    assert float(effective_count(burst)[0]) == pytest.approx(exact, rel=1e-5)
    assert float(effective_count(burst)[0]) < 0.3 * n
    c = k_ = t = jnp.zeros(1)
    for step in range(40 * n):
        c, k_, t = accumulate_count(c, k_, t, jnp.full(1, float(step % 40 == 0)), 1.0, phi)
    apart = SimpleNamespace(located_count=c, located_kernel=k_)
    assert float(effective_count(apart)[0]) == pytest.approx(n, rel=1e-5)
