"""Batch throughput (issue 6, item 2): closed-loop learner experiments per wall second.

``B`` rovers (seeds) run the compiled closed loop with the learner (default
configuration) as one vmapped batch for ``steps`` control periods; compile time apart.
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
from terralearn.learn import Learner


def ten_lap_steps(scenario: Scenario) -> int:
    return round(
        10 * float(scenario.track.length) / float(scenario.desired_speed) / float(scenario.dt)
    )


def run(batches=(1, 8, 64, 256), steps=50) -> list[dict]:
    scenario = Scenario.paper()
    learner = Learner.for_scenario(scenario)
    per_experiment = ten_lap_steps(scenario)
    rows = []
    for batch in batches:
        keys = jax.random.split(jax.random.key(0), batch)

        @eqx.filter_jit
        def go(keys):
            return jax.vmap(lambda k: simulate(scenario, learner, k, jnp.asarray(100.0), steps))(
                keys
            )

        start = time.perf_counter()
        compiled = go.lower(keys).compile()
        compile_s = time.perf_counter() - start
        walls = []
        for _ in range(2):
            start = time.perf_counter()
            jax.block_until_ready(compiled(keys))
            walls.append(time.perf_counter() - start)
        wall = min(walls)
        rows.append(
            {
                "batch": batch,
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
