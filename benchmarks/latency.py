"""Online step latency (issue 6, item 1): terralearn's learner step against a NumPy
implementation of the same step, and its growth with population size and horizon.

Every figure is one Python call per control period on replayed measurements of a
baseline drive on the paper scenario, after compilation (compile time reported apart),
on the cores this process may use (``python -m benchmarks`` pins it to one).
"""

from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from terralearn import Scenario
from terralearn.experiment.learner_run import online_step_timer
from terralearn.experiment.run import baseline_controller, simulate
from terralearn.learn import Learner, LearnerConfig, ViscousCoulombModel

from .numpy_learner import NumpyLearner


def measurements(scenario: Scenario, steps: int) -> np.ndarray:
    import jax.numpy as jnp

    result = simulate(scenario, baseline_controller(), jax.random.key(0), jnp.asarray(100.0), steps)
    return np.asarray(result.trace.measurement)


def jax_row(scenario, config, zs, model=None) -> dict:
    """One configuration's row, timed in one round (:func:`rounds_rows`)."""
    return rounds_rows(scenario, {"row": (config, model)}, zs, rounds=1)["row"]


def numpy_row(scenario, config, zs) -> dict:
    learner = NumpyLearner(scenario, config)
    times = []
    for k, z in enumerate(zs):
        start = time.perf_counter()
        learner.step(z, k * float(scenario.dt))
        times.append(time.perf_counter() - start)
    return _stats(np.asarray(times), 0.0)


def _stats(times, compile_s) -> dict:
    ms = np.asarray(times) * 1e3
    return {
        "compile_s": compile_s,
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "steps": int(ms.size),
    }


#: the main rows (paper, default, four coefficients) time their steps in this many rounds,
#: the configurations taking turns, pooled into one median: a slow spell of this shared host
#: (at stop 48 two rows came out 1.5x and 1.7x their standalone runs) then falls on every row
#: alike. Each configuration is compiled once for all its rounds.
ROUNDS = 3


def rounds_rows(scenario, configs: dict, zs, rounds: int = ROUNDS) -> dict:
    """``{name: stats}`` for ``configs`` (``name: (config, model)``), their steps timed in
    ``rounds`` rounds taking turns and pooled; each row adds its rounds' medians."""
    timers = {
        name: online_step_timer(Learner.for_scenario(scenario, config, model=model), scenario)
        for name, (config, model) in configs.items()
    }
    times = {name: [] for name in configs}
    compile_s = {}
    for r in range(rounds):
        for name, timer in timers.items():
            start = time.perf_counter()
            t, _ = timer(jax.random.key(0), zs)
            if r == 0:  # the first round compiles (its two warm-up calls)
                compile_s[name] = time.perf_counter() - start - t.sum()
            times[name].append(t)
    out = {}
    for name in configs:
        out[name] = _stats(np.concatenate(times[name]), compile_s[name])
        out[name]["round_medians_ms"] = [float(np.median(t) * 1e3) for t in times[name]]
    return out


def run(steps=300, numpy_steps=100, sizes=(8, 64, 512), horizons=(1, 2, 20)) -> dict:
    scenario = Scenario.paper()
    zs = measurements(scenario, steps)
    paper = LearnerConfig.paper()
    out = rounds_rows(
        scenario,
        {
            "paper": (paper, None),
            "default": (LearnerConfig(), None),
            # four coefficients (docs/learner.md section 14): what a richer structure costs
            "default_viscous_coulomb": (LearnerConfig(), ViscousCoulombModel()),
        },
        zs,
    )
    out.update(numpy_paper=numpy_row(scenario, paper, zs[:numpy_steps]), sizes={}, horizons={})
    for size in sizes:
        config = dataclasses.replace(paper, dynamics_size=size, control_size=size)
        out["sizes"][size] = out["paper"] if size == 8 else jax_row(scenario, config, zs)
    for horizon in horizons:
        config = dataclasses.replace(paper, control_horizon=horizon)
        out["horizons"][horizon] = out["paper"] if horizon == 2 else jax_row(scenario, config, zs)
    return out


if __name__ == "__main__":
    import json
    import sys

    with open(sys.argv[1], "w") as f:
        json.dump(run(), f)
