"""Neural-network comparator over seeds (issue 4, "Command line and results").

Run: ``python -m benchmarks.nn_eval [--seeds N] [--train-seeds M] [--laps L] [--out FILE]``.

For each of M training seeds the comparator is trained once (both stages, in the
simulator) and then drives the paper scenario for N run seeds (noise draws), as one
vmapped batch; the baseline runs the same seeds. Reported: laps completed, J_r, J_v,
J_tot (over [0, T_f]: the network acts from t = 0) and the ratio to the baseline's J_tot
on the same seeds, the simulated exploration time, the training wall time.
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

from terralearn import Scenario
from terralearn.experiment import default_steps, simulate
from terralearn.experiment.network_run import train_network
from terralearn.experiment.run import baseline_controller

from .bench_sim import _machine, emit


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--train-seeds", type=int, default=3)
    parser.add_argument("--laps", type=int, default=10)
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    scenario = Scenario.paper()
    steps = default_steps(scenario, args.laps)
    keys = jax.random.split(jax.random.key(0), args.seeds)
    laps = jnp.asarray(float(args.laps))

    def batch(controller):
        return jax.jit(jax.vmap(lambda k: simulate(scenario, controller, k, laps, steps)))(keys)

    base = batch(baseline_controller()).metrics
    lines = [
        "# Neural-network comparator, paper scenario",
        "",
        f"Command: `python -m benchmarks.nn_eval {' '.join(sys.argv[1:])}`".rstrip(),
        f"Machine: {_machine()}",
        "",
        f"Baseline over the same {args.seeds} seeds: J_r {np.mean(base.J_r):.2f}, "
        f"J_v {np.mean(base.J_v):.2f}, J_tot {np.mean(base.J_tot):.2f} (mean).",
        "",
        "| train seed | laps (min) | J_r mean | J_v mean | J_tot mean | J_tot max "
        "| J_tot / baseline (max over seeds) | exploration [sim s] | training [wall s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for train_seed in range(args.train_seeds):
        comparator, diagnostics = train_network(scenario, train_seed)
        m = batch(comparator.controller()).metrics
        ratio = np.asarray(m.J_tot) / np.asarray(base.J_tot)
        lines.append(
            f"| {train_seed} | {np.min(m.laps):.0f} | {np.mean(m.J_r):.2f} | "
            f"{np.mean(m.J_v):.2f} | {np.mean(m.J_tot):.2f} | {np.max(m.J_tot):.2f} | "
            f"{np.max(ratio):.3f} | {comparator.exploration_time_s:.0f} | "
            f"{diagnostics['train_wall_s']:.1f} |"
        )
    emit(lines, args.out)


if __name__ == "__main__":
    main()
