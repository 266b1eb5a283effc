"""Estimator accuracy on the paper scenario: RMSE of each state component of the Kalman
filter's estimate against the truth over 10-lap baseline runs.

Run: ``python -m benchmarks.estimator_rmse [--seeds N]``.
"""

from __future__ import annotations

import argparse

import numpy as np

from terralearn import Scenario
from terralearn.experiment import run_baseline

NAMES = ("x [m]", "y [m]", "vx [m/s]", "vy [m/s]", "psi [rad]", "omega [rad/s]")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    args = parser.parse_args(argv)
    errors = []
    for seed in range(args.seeds):
        result, _ = run_baseline(Scenario.paper(), seed, 10)
        active = np.asarray(result.trace.active)
        err = np.asarray(result.trace.estimate - result.trace.truth)[active]
        err[:, 4] = (err[:, 4] + np.pi) % (2 * np.pi) - np.pi
        errors.append(err)
    err = np.concatenate(errors)
    rmse = np.sqrt((err**2).mean(0))
    print(f"| component | RMSE ({args.seeds} seeds x 10 laps, baseline controller) |")
    print("|---|---|")
    for name, value in zip(NAMES, rmse, strict=True):
        print(f"| {name} | {value:.3g} |")


if __name__ == "__main__":
    main()
