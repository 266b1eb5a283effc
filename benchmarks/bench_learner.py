"""Online learner latency: compute per control step of ``OnlineLearner.step`` called from
Python once per period, as on a rover (issue 3, "Per-step compute").

Run: ``taskset -c 0 python -m benchmarks.bench_learner [--steps N] [--out FILE]``.

The measurements replayed are those of a baseline run on the paper scenario, so the
learner sees realistic data. Compile time is reported apart; the statistics are over
the steps after compilation.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from terralearn import Scenario
from terralearn.experiment import run_baseline
from terralearn.experiment.learner_run import online_step_times
from terralearn.learn import Learner, LearnerConfig

from .bench_sim import _machine, emit


def _row(name, config, scenario, measurements):
    learner = Learner.for_scenario(scenario, config)
    start = time.perf_counter()
    times, _ = online_step_times(learner, scenario, jax.random.key(0), measurements)
    total = time.perf_counter() - start
    compile_s = total - times.sum()
    ms = times * 1e3
    return (
        f"| {name} | {compile_s:.1f} | {np.median(ms):.2f} | {np.percentile(ms, 99):.2f} "
        f"| {ms.max():.2f} |"
    )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--sizes", default="8,32,128,512")
    parser.add_argument("--horizons", default="1,2,5,10,20")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    scenario = Scenario.paper()
    result, _ = run_baseline(scenario, 0, 2)
    z = jnp.asarray(result.trace.measurement[: args.steps])
    lines = [
        f"Machine: {_machine()}",
        "",
        f"Online learner step, {args.steps} control steps replayed (paper scenario).",
        "",
        "| configuration | compile + first call [s] | median [ms] | p99 [ms] | max [ms] |",
        "|---|---|---|---|---|",
    ]
    lines.append(_row("default (window fitness)", LearnerConfig(), scenario, z))
    lines.append(_row("paper mode (Table 2)", LearnerConfig.paper(), scenario, z))
    for size in [int(s) for s in args.sizes.split(",")]:
        cfg = LearnerConfig(dynamics_size=size, control_size=size)
        lines.append(_row(f"population {size} + {size}", cfg, scenario, z))
    for horizon in [int(h) for h in args.horizons.split(",")]:
        cfg = LearnerConfig(control_horizon=horizon)
        lines.append(_row(f"control horizon n = {horizon}", cfg, scenario, z))
    lines.append("")
    lines.append("Paper (Table 5, MATLAB on a Xeon desktop): 330 +- 123 ms per step.")
    emit(lines, args.out)


if __name__ == "__main__":
    main()
