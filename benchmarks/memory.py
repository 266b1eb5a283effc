"""Memory of a long online run (issue 6, item 4): the resident set size of this process
sampled while the online learner (default configuration) is stepped once per control
period over one hour of simulated driving (18,000 periods of replayed measurements).
Fixed-size histories mean it should not grow with run length."""

from __future__ import annotations

import jax
import numpy as np

from terralearn import Scenario
from terralearn.learn import Learner, OnlineLearner

from .latency import measurements


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def run(seconds=3600.0, samples=12) -> list[tuple[float, float]]:
    scenario = Scenario.paper()
    steps = int(round(seconds / float(scenario.dt)))
    zs = measurements(scenario, steps)
    online = OnlineLearner(learner=Learner.for_scenario(scenario), scenario=scenario)
    step = online.compiled_step()  # what a rover calls (as in the latency benchmark)
    state = online.init(jax.random.key(0), zs[0])
    every = steps // samples
    trace = []
    for k in range(steps):
        state, action, _ = step(state, zs[k], np.float32(k * float(scenario.dt)))
        if k % every == every - 1 or k == 1:
            jax.block_until_ready(action)
            trace.append((k * float(scenario.dt), rss_mib()))
    return trace


def growth(trace) -> float:
    """RSS change [MiB] from the first sample after warm-up to the last."""
    values = np.asarray([m for _, m in trace])
    return float(values[-1] - values[1]) if values.size > 2 else float("nan")


if __name__ == "__main__":
    import json
    import sys

    with open(sys.argv[1], "w") as f:
        json.dump(run(), f)
