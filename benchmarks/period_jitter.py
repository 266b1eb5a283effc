"""The learner on a control loop that does not keep its period (``Scenario.period_jitter``).

Run: ``python -m benchmarks.period_jitter [--jitters 0,2,5,10,20] [--seeds 4] [--steps 1000]``.

Each period lasts ``dt + e``, ``e ~ N(0, s^2)`` clipped at ``dt / 2``, for ``s`` in
``--jitters`` [ms]; the truth moves over each period's own duration. Two learners of the
default configuration on the same drives (the same keys): one told each period's duration
(the closed loop passes ``period=``, as a rover's clock would), one told nothing (every
period ``dt``, a learner whose class says it takes no period). Per terrain, jitter and
learner, over the seeds: ``mu_w``'s relative error at the end (median, largest), the share of
seeds with ``mu_w`` within 5% from 60 s on, the share whose final 95% intervals hold the
true ``mu_s`` and ``mu_w``, the share with ``mu_w`` identifiable at the end, and the median
half-width of ``mu_w``'s interval. One vmapped batch of seeds per cell.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from terralearn import Scenario
from terralearn.experiment import simulate
from terralearn.learn import Learner, LearnerConfig

TERRAINS = {
    "paper": {},
    "icy": {"slope": math.radians(20.0), "mu_s": 3.0, "mu_w": 0.6},
    "skid": {"mu_s": 0.6, "mu_w": 1.0},
}


class UntoldLearner(Learner):
    """The learner told no period: every transition is integrated over ``dt``."""

    takes_period = False


def cell(terrain: dict, jitter_s: float, told: bool, seeds: int, steps: int) -> dict:
    values = {k: jnp.float32(v) for k, v in terrain.items()}
    scenario = Scenario.paper().replace(**values)
    # traced, so that every jitter (0 included) is the jittered loop of one program
    scenario = scenario.replace(period_jitter=jnp.float32(jitter_s))
    learner = Learner.for_scenario(scenario, LearnerConfig().traced())
    if not told:
        learner = UntoldLearner(
            **{f.name: getattr(learner, f.name) for f in dataclasses.fields(learner)}
        )
    run = eqx.filter_jit(
        jax.vmap(lambda k: simulate(scenario, learner, k, jnp.asarray(100.0), steps))
    )
    start = time.perf_counter()
    result = run(jax.random.split(jax.random.key(0), seeds))
    est = result.trace.controller.estimates
    value, low, high, ident = (
        np.asarray(x)[:, -1] for x in (est.value, est.low, est.high, est.identifiable)
    )
    truth = np.array([float(scenario.terrain.mu_s), float(scenario.terrain.mu_w)])
    error = (value - truth) / truth
    covered = (low <= truth) & (truth <= high)
    t = np.asarray(result.trace.time)
    mu_w = np.asarray(est.value)[:, :, 1]
    within = [
        bool(np.all(np.abs(mu_w[i, t[i] >= 60.0] - truth[1]) <= 0.05 * truth[1]))
        for i in range(seeds)
    ]
    return {
        "mu_w error median [%]": 100 * float(np.median(error[:, 1])),
        "mu_w |error| max [%]": 100 * float(np.abs(error[:, 1]).max()),
        "mu_w within 5% from 60 s on": float(np.mean(within)),
        "final 95% CI holds mu_s": float(covered[:, 0].mean()),
        "final 95% CI holds mu_w": float(covered[:, 1].mean()),
        "mu_w identifiable at end": float(ident[:, 1].mean()),
        "mu_w CI half-width median [%]": 100 * float(np.median((high - low)[:, 1] / 2 / truth[1])),
        "wall [s]": time.perf_counter() - start,
    }


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jitters", default="0,2,5,10,20", help="period jitters [ms]")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--terrains", default=",".join(TERRAINS))
    args = parser.parse_args(argv)
    jitters = [float(j) for j in args.jitters.split(",")]
    columns = None
    for name in args.terrains.split(","):
        for jitter in jitters:
            for told in (True, False):
                if jitter == 0 and not told:
                    continue  # the same numbers: every period is dt
                row = cell(TERRAINS[name], jitter / 1e3, told, args.seeds, args.steps)
                if columns is None:
                    columns = list(row)
                    print(
                        "| terrain | jitter [ms] | told the periods | " + " | ".join(columns) + " |"
                    )
                    print("|---" * (len(columns) + 3) + "|")
                cells = " | ".join(f"{row[c]:.3g}" for c in columns)
                print(f"| {name} | {jitter:g} | {'yes' if told else 'no'} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
