"""Batch throughput (issue 6, item 2): closed-loop learner experiments per wall second.

``B`` rovers (seeds) run the compiled closed loop with the learner (the default
configuration, and the paper's, Table 2) as one vmapped batch for ``steps`` control
periods; compile time apart.
A ten-lap experiment on the paper scenario is ``10 L / (V_d dt)`` = 2,423 control periods
at the desired speed (the learner's runs take about that long), so

    experiments per second = B / (wall per step x 2,423).

Measured on the cores this process may use.
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp

from terralearn import Scenario
from terralearn.experiment.run import simulate
from terralearn.learn import Learner, LearnerConfig


def ten_lap_steps(scenario: Scenario) -> int:
    return round(
        10 * float(scenario.track.length) / float(scenario.desired_speed) / float(scenario.dt)
    )


def _batch(scenario, learner, steps):
    @eqx.filter_jit
    def go(keys):
        return jax.vmap(lambda k: simulate(scenario, learner, k, jnp.asarray(100.0), steps))(keys)

    return go


CONFIGS = {
    "default": (LearnerConfig, (1, 64, 1024)),
    "paper": (LearnerConfig.paper, (1, 64, 1024)),
}


def run(configs=CONFIGS, steps=10) -> list[dict]:
    scenario = Scenario.paper()
    per_experiment = ten_lap_steps(scenario)
    rows = []
    for name, (make_config, batches) in configs.items():
        learner = Learner.for_scenario(scenario, make_config())
        for batch in batches:
            keys = jax.random.split(jax.random.key(0), batch)

            start = time.perf_counter()
            compiled = _batch(scenario, learner, steps).lower(keys).compile()
            compile_s = time.perf_counter() - start
            walls = []
            while len(walls) < 2 and sum(walls) < 5.0:  # best of 2, or one run of >= 5 s
                start = time.perf_counter()
                jax.block_until_ready(compiled(keys))
                walls.append(time.perf_counter() - start)
            wall = min(walls)
            rows.append(
                {
                    "config": name,
                    "batch": batch,
                    "steps": steps,
                    "compile_s": compile_s,
                    "wall_s": wall,
                    "rover_steps_per_s": batch * steps / wall,
                    "experiments_per_s": batch / (wall / steps * per_experiment),
                }
            )
    return rows


if __name__ == "__main__":
    import json
    import sys

    with open(sys.argv[1], "w") as f:
        json.dump(run(), f)
