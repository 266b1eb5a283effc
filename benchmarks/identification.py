"""Identification of ``mu_s, mu_w`` against established libraries (issue 6, item 3).

One logged noisy drive (the baseline on the paper scenario: estimator states and applied
actions) and one objective for every method, the learner's: the whitened one-step pose
prediction error of the Appendix model, each prediction starting from the estimated pose
with the velocities the model itself predicted one step earlier (pose resets, velocities
carried; the estimator's velocities are too poor to start from, ``docs/model.md``
section 7 - from them every method lands 40% off in ``mu_w``),

    v_j(theta) = f(theta, [pose_{j-1}, v_{j-1}(theta)], a_{j-1})_v,
    Q(theta) = mean_j sum_c ((pose_{j+1,c} - f(theta, [pose_j, v_j(theta)], a_j)_c) / sigma_c)^2,

``sigma`` the pose noise (Table 1, or 10x). Methods, each from the same start
information (the bounds ``[0, 20]^2``; ``least_squares`` and CMA start at their centre):

* terralearn's dynamics population (:class:`terralearn.learn.Population`, Table 2
  settings, one uniform random member injected per generation), 50 generations of 8;
* ``scipy.optimize.least_squares`` (trust-region reflective, Jacobian by JAX);
* pycma's CMA-ES (``cma``), population 8, 400 evaluations at most;
* evosax's CMA-ES, population 8, 50 generations.

Beside them the Cramer-Rao bound of the same data: ``sqrt(diag((J^T Sigma^-1 J)^-1))``
at the true coefficients, with ``Sigma`` the per-component residual variance at the truth
(so it includes the estimator's error, which this objective propagates). Reported for 5
to 120 s of driving and two noise levels; wall times after the objective's compilation
(each method's own loop compilation included).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from terralearn import Scenario
from terralearn.experiment.run import baseline_controller, simulate
from terralearn.learn import Learner, LearnerConfig, Population

DURATIONS = (5.0, 30.0, 120.0)
TRUTH = np.array([5.0, 1.0])
LOWER, UPPER = np.zeros(2), np.full(2, 20.0)
BUDGET_GENERATIONS, POPULATION = 50, 8


def logged_drive(noise_factor: float, seconds: float, seed: int = 0):
    """Baseline drive on the paper scenario with the pose noise scaled by
    ``noise_factor``: estimator states ``(T, 6)``, applied actions ``(T, 2)``, scenario."""
    base = Scenario.paper()
    noise = base.noise
    noise = type(noise)(
        position_std=noise.position_std * noise_factor, heading_std=noise.heading_std * noise_factor
    )
    estimator = type(base.estimator)(
        noise=noise,
        acceleration_psd=base.estimator.acceleration_psd,
        yaw_acceleration_psd=base.estimator.yaw_acceleration_psd,
        initial_velocity_std=base.estimator.initial_velocity_std,
    )
    scenario = base.replace(noise=noise, estimator=estimator)
    steps = int(round(seconds / float(scenario.dt))) + 2
    result = simulate(
        scenario, baseline_controller(), jax.random.key(seed), jnp.asarray(100.0), steps
    )
    return np.asarray(result.trace.estimate), np.asarray(result.trace.action), scenario


def make_objective(scenario, estimates, actions, transitions: int):
    """Residual vector ``r(theta)`` ``(3 T,)`` and ``Q(theta)``, jitted, vmap-able."""
    learner = Learner.for_scenario(scenario, LearnerConfig.paper())
    model, context = learner.model, learner.context
    starts = jnp.asarray(estimates[1 : transitions + 1])  # skip the estimator's first step
    targets = jnp.asarray(estimates[2 : transitions + 2])
    acts = jnp.asarray(actions[1 : transitions + 1])
    sigma = jnp.array(
        [float(scenario.noise.position_std)] * 2 + [float(scenario.noise.heading_std)]
    )

    def residuals(theta):
        def body(velocity, inputs):
            start, action = inputs
            predicted = model.predict(
                theta, start.at[jnp.array([2, 3, 5])].set(velocity), action, context
            )
            return predicted[jnp.array([2, 3, 5])], predicted

        _, predicted = jax.lax.scan(body, starts[0, jnp.array([2, 3, 5])], (starts, acts))
        error = targets[:, jnp.array([0, 1, 4])] - predicted[:, jnp.array([0, 1, 4])]
        error = error.at[:, 2].set((error[:, 2] + jnp.pi) % (2 * jnp.pi) - jnp.pi)
        return error / sigma

    def q(theta):
        value = jnp.mean(jnp.sum(residuals(theta) ** 2, axis=1))
        return jnp.where(jnp.isfinite(value), value, jnp.inf)

    return jax.jit(residuals), jax.jit(q), jax.jit(jax.vmap(q))


def cramer_rao(residuals, truth):
    r = np.asarray(residuals(jnp.asarray(truth, jnp.float32)))  # (T, 3), whitened
    J = np.asarray(jax.jacfwd(residuals)(jnp.asarray(truth, jnp.float32)))  # (T, 3, 2)
    variance = np.maximum(r.var(axis=0), 1e-12)  # per component, at the truth
    fisher = np.einsum("tcd,c,tce->de", J, 1.0 / variance, J)
    return np.sqrt(np.diag(np.linalg.inv(fisher)))


def _terralearn_ga(q_batch, key):
    population = Population(lower=jnp.asarray(LOWER), upper=jnp.asarray(UPPER))
    state = population.init(key)

    @jax.jit
    def generation(state, key):
        key_ask, key_new = jax.random.split(key)
        state = population.tell(state, q_batch(state.members))
        new = LOWER + (UPPER - LOWER) * jax.random.uniform(key_new, (1, 2))
        return population.ask(key_ask, state, new), state.best

    keys = jax.random.split(key, BUDGET_GENERATIONS)
    for k in keys:
        state, best = generation(state, k)
    return np.asarray(population.tell(state, q_batch(state.members)).best)


def _least_squares(residuals):
    from scipy.optimize import least_squares

    flat = jax.jit(lambda t: residuals(t).reshape(-1))
    jac = jax.jit(jax.jacfwd(lambda t: residuals(t).reshape(-1)))
    fit = least_squares(
        lambda t: np.asarray(flat(jnp.asarray(t, jnp.float32)), float),
        x0=(LOWER + UPPER) / 2,
        jac=lambda t: np.asarray(jac(jnp.asarray(t, jnp.float32)), float),
        bounds=(LOWER, UPPER),
        method="trf",
        x_scale="jac",
    )
    return fit.x


def _pycma(q_batch, seed):
    import cma

    es = cma.CMAEvolutionStrategy(
        list((LOWER + UPPER) / 2),
        5.0,
        {
            "bounds": [list(LOWER), list(UPPER)],
            "popsize": POPULATION,
            "maxfevals": BUDGET_GENERATIONS * POPULATION,
            "seed": seed + 1,
            "verbose": -9,
        },
    )
    while not es.stop():
        candidates = es.ask()
        values = np.asarray(q_batch(jnp.asarray(np.array(candidates), jnp.float32)), float)
        es.tell(candidates, list(values))
    return np.asarray(es.result.xbest)


def _evosax(q_batch, key):
    from evosax.algorithms import CMA_ES

    es = CMA_ES(population_size=POPULATION, solution=jnp.zeros(2))
    params = es.default_params.replace(std_init=jnp.asarray(5.0))
    key, key_init = jax.random.split(key)
    state = es.init(key_init, jnp.asarray((LOWER + UPPER) / 2, jnp.float32), params)

    @jax.jit
    def generation(state, key):
        key_ask, key_tell = jax.random.split(key)
        population, state = es.ask(key_ask, state, params)
        population = jnp.clip(population, LOWER, UPPER)
        state, _ = es.tell(key_tell, population, q_batch(population), state, params)
        return state

    for k in jax.random.split(key, BUDGET_GENERATIONS):
        state = generation(state, k)
    return np.asarray(state.best_solution)


def run(noise_factors=(1.0, 10.0), durations=DURATIONS, seed: int = 0):
    """Rows of ``(noise, seconds, method, mu_s error, mu_w error, wall_s)`` (relative
    errors); method ``"CRB"`` holds the bound's relative standard deviations."""
    rows = []
    for factor in noise_factors:
        estimates, actions, scenario = logged_drive(factor, max(durations), seed)
        for seconds in durations:
            transitions = int(round(seconds / float(scenario.dt)))
            residuals, q, q_batch = make_objective(scenario, estimates, actions, transitions)
            crb = cramer_rao(residuals, TRUTH) / TRUTH
            rows.append((factor, seconds, "CRB (rel. std)", crb[0], crb[1], float("nan")))
            key = jax.random.key(seed)
            # compile the objective first; each method's time then includes only its own
            # (small) loop compilation, which is part of using it
            jax.block_until_ready((residuals(jnp.asarray(TRUTH)), q_batch(jnp.ones((8, 2)))))
            methods = (
                ("terralearn Population (GA)", _terralearn_ga, (q_batch, key)),
                ("scipy least_squares", _least_squares, (residuals,)),
                ("pycma CMA-ES", _pycma, (q_batch, seed)),
                ("evosax CMA-ES", _evosax, (q_batch, key)),
            )
            for name, method, args in methods:
                start = time.perf_counter()
                theta = method(*args)
                wall = time.perf_counter() - start
                error = np.abs(np.asarray(theta, float) - TRUTH) / TRUTH
                rows.append((factor, seconds, name, error[0], error[1], wall))
    return rows


def table(rows) -> list[str]:
    lines = [
        "| pose noise | data [s] | method | mu_s rel. error | mu_w rel. error | wall [s] |",
        "|---|---|---|---|---|---|",
    ]
    for factor, seconds, name, e_s, e_w, wall in rows:
        noise = "Table 1" if factor == 1 else f"{factor:g}x Table 1"
        wall_text = "" if not np.isfinite(wall) else f"{wall:.3f}"
        lines.append(f"| {noise} | {seconds:g} | {name} | {e_s:.2e} | {e_w:.2e} | {wall_text} |")
    return lines


if __name__ == "__main__":
    import json
    import sys

    with open(sys.argv[1], "w") as f:
        json.dump(run(), f)
