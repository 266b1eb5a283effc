"""One control period of the stick/slip stepper, batched: time and kernels per substep.

Run: ``taskset -c 0 python -m benchmarks.bench_stepper [--out FILE]``. Each row is the
learner's model call (``FrictionModel.predict``, 100 substeps, the paper scenario's
vehicle) vmapped over ``R`` random states, actions and coefficients; the median of
repeated calls after compilation, the rate in substep-rows per second, and the number of
XLA kernels (fusions) in one substep of the compiled loop body. On the CPU a small batch
is bound by the kernel launches of each substep, a large one by memory traffic between
kernels, so the kernel count is the figure to watch when changing the stepper.
"""

from __future__ import annotations

import argparse
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from terralearn import Scenario
from terralearn.learn import Learner, LearnerConfig

from .bench_sim import _machine


def kernels_per_substep(compiled_text: str) -> int:
    """Fusions in the body of the first while loop of a compiled HLO module."""
    body = re.search(r"while\(.*?body=%?([\w.\-]+)", compiled_text).group(1)
    start = compiled_text.index("\n%" + body + " ")
    return compiled_text[start : compiled_text.index("\n}\n", start)].count(" fusion(")


def run(rows=(8, 64, 512, 4096, 32768)) -> list[dict]:
    scenario = Scenario.paper()
    learner = Learner.for_scenario(scenario, LearnerConfig.paper())
    substeps = learner.context.stepper.substeps
    context = learner.context
    predict = jax.jit(
        lambda t, s, a: jax.vmap(learner.model.predict, (0, 0, 0, None))(t, s, a, context)
    )
    out = []
    for n in rows:
        k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
        theta = jnp.array([5.0, 1.0]) * jax.random.uniform(k1, (n, 2), minval=0.5, maxval=1.5)
        states = jnp.array([2.0, 0.0, 0.0, 0.5, 1.57, 0.1]) + 0.1 * jax.random.normal(k2, (n, 6))
        actions = jnp.array([0.1, 5.0]) + 0.1 * jax.random.normal(k3, (n, 2))
        args = (theta, states, actions)
        start = time.perf_counter()
        compiled = predict.lower(*args).compile()
        compile_s = time.perf_counter() - start
        jax.block_until_ready(compiled(*args))
        repeats = max(5, min(300, int(2e6 / (n * substeps))))
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            jax.block_until_ready(compiled(*args))
            times.append(time.perf_counter() - start)
        median = float(np.median(times))
        out.append(
            {
                "rows": n,
                "compile_s": compile_s,
                "median_ms": median * 1e3,
                "substep_rows_per_s": n * substeps / median,
                "kernels_per_substep": kernels_per_substep(compiled.as_text()),
            }
        )
    return out


def markdown(results: list[dict]) -> str:
    lines = [
        "| rows | compile [s] | one period, median [ms] | substep-rows / s | kernels / substep |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        lines.append(
            f"| {r['rows']} | {r['compile_s']:.2f} | {r['median_ms']:.3f} | "
            f"{r['substep_rows_per_s'] / 1e6:.1f} M | {r['kernels_per_substep']} |"
        )
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", help="also write the Markdown report here")
    args = parser.parse_args(argv)
    text = (
        "# Stepper: one batched control period\n\n"
        "Command: `taskset -c 0 python -m benchmarks.bench_stepper`.\n\n"
        f"Machine: {_machine()}\n\n" + markdown(run()) + "\n"
    )
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
