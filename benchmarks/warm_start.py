"""The next day on known ground: a learner warm-started from an earlier drive's state
(``Learner.warm_started``, ``docs/learner.md`` section 15) against a cold one.

Run: ``python -m benchmarks.warm_start [--seeds N] [--laps L] [--out FILE]``.

Day one: the default learner drives ``L`` laps of a terrain (seed 1000). Day two, on each of
``N`` seeds, ``L`` laps of the same terrain from the start of the track:

* ``cold``: a fresh learner, as every run before;
* ``warm``: the same learner carrying day one's knowledge (both populations, the residual
  statistics, the acting gains; not the evidence), the settings unchanged (so
  ``min_learning_time`` still keeps the baseline in control for the first 60 s);
* ``warm, min_learning_time 0``: the same knowledge, allowed to act as soon as its smoothed
  errors pass the switching thresholds;
* ``+ evidence``: day one's accumulated evidence carried as well;
* ``warm from icy``: knowledge from a day on another terrain (20 deg, mu_s 3, mu_w 0.6), to
  see what wrong knowledge costs, without and with its evidence.

Reported per variant over the seeds (median, and the worst): the dynamics convergence time
(mu_w within 5% of the truth from then on, ``T_c_dynamics``), the first switch to the learned
policy, the control convergence time, J_tot over [0, T_f] against the baseline's on the same
seed, the final mu_w error and whether its 95% interval holds the truth at the end.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from terralearn import Scenario
from terralearn.experiment.learner_run import learner_summary
from terralearn.experiment.run import run_baseline, timed_simulate
from terralearn.learn import Learner, LearnerConfig

from .bench_sim import _machine

DAY_ONE_SEED = 1000


def _learner(scenario, config, knowledge=None, evidence=False):
    learner = Learner.for_scenario(scenario.traced_terrain(), config.traced())
    return learner if knowledge is None else learner.warm_started(knowledge, evidence)


def _day(scenario, learner, seed, laps):
    result, wall = timed_simulate(scenario.traced_terrain(), learner, seed, laps)
    return learner_summary(learner, scenario, result, seed, laps, wall), result


def run(seeds: int, laps: int) -> tuple[list[dict], dict]:
    paper = Scenario.paper()
    icy = paper.replace(slope=math.radians(20.0), mu_s=3.0, mu_w=0.6)
    config = LearnerConfig()
    days_one = {}
    for name, scenario in (("paper", paper), ("icy", icy)):
        summary, result = _day(scenario, _learner(scenario, config), DAY_ONE_SEED, laps)
        days_one[name] = (summary, result.controller_state)
    immediate = LearnerConfig(min_learning_time=0.0)
    same, other = days_one["paper"][1], days_one["icy"][1]
    variants = {
        "cold": _learner(paper, config),
        "warm": _learner(paper, config, same),
        "warm, min_learning_time 0": _learner(paper, immediate, same),
        "warm + evidence, min_learning_time 0": _learner(paper, immediate, same, True),
        "warm from icy, min_learning_time 0": _learner(paper, immediate, other),
        "warm from icy + evidence, min_learning_time 0": _learner(paper, immediate, other, True),
    }
    rows = []
    for seed in range(seeds):
        baseline = run_baseline(paper, seed, laps)[0].metrics
        for name, learner in variants.items():
            summary, _ = _day(paper, learner, seed, laps)
            rows.append(
                {
                    "variant": name,
                    "seed": seed,
                    "ratio": summary["J_tot_full"] / float(baseline.J_tot),
                    **{k: summary[k] for k in _KEYS},
                }
            )
    return rows, {name: s for name, (s, _) in days_one.items()}


_KEYS = (
    "T_c_dynamics",
    "switch_time_s",
    "T_c_control",
    "J_tot_full",
    "mu_w_hat",
    "mu_w_ci",
    "mu_w_identifiable",
    "mu_s_identifiable",
)


def _median_max(values, digits=1) -> str:
    values = np.asarray(values, float)
    finite = values[np.isfinite(values)]
    never = int(np.sum(~np.isfinite(values)))
    if finite.size == 0:
        return f"never ({never})"
    text = f"{np.median(finite):.{digits}f} ({finite.max():.{digits}f})"
    return text + (f"; never on {never}" if never else "")


def markdown(rows, days_one, seeds, laps, wall) -> str:
    names = list(dict.fromkeys(r["variant"] for r in rows))
    head = "| | " + " | ".join(names) + " |"
    lines = [
        "# Warm start: the next day on known ground (`docs/learner.md` section 15)",
        "",
        f"Command: `python -m benchmarks.warm_start --seeds {seeds} --laps {laps}`"
        f" ({wall:.0f} s).  ",
        f"Machine: {_machine()}.",
        "",
        "Day one (seed 1000, the default learner, "
        f"{laps} laps): on the paper terrain `mu_w` "
        f"{days_one['paper']['mu_w_hat']:.4f} (identifiable: "
        f"{days_one['paper']['mu_w_identifiable']}); on icy `mu_w` "
        f"{days_one['icy']['mu_w_hat']:.4f} (true 0.6). Day two: the paper terrain (30 deg, "
        f"mu_s 5, mu_w 1), seeds 0-{seeds - 1}, {laps} laps, from the track's start. Median "
        "(worst) over the seeds.",
        "",
        head,
        "|---" * (len(names) + 1) + "|",
    ]

    def row(label, cell):
        cells = [cell([r for r in rows if r["variant"] == n]) for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")

    row(
        "mu_w within 5% of the truth from [s] (T_c_dynamics; never: not identifiable at the end)",
        lambda rs: _median_max([r["T_c_dynamics"] for r in rs]),
    )
    row(
        "first switch to the learned policy [s]",
        lambda rs: _median_max([r["switch_time_s"] for r in rs]),
    )
    row("control convergence [s]", lambda rs: _median_max([r["T_c_control"] for r in rs]))
    row(
        "J_tot over [0, T_f], learner / baseline",
        lambda rs: f"{np.median([r['ratio'] for r in rs]):.3f} ({max(r['ratio'] for r in rs):.3f})",
    )
    row(
        "final mu_w error [%]",
        lambda rs: _median_max([abs(r["mu_w_hat"] - 1.0) * 100 for r in rs], digits=2),
    )
    row(
        "final 95% interval holds mu_w",
        lambda rs: f"{sum(r['mu_w_ci'][0] <= 1.0 <= r['mu_w_ci'][1] for r in rs)} of {len(rs)}",
    )
    row(
        "mu_w identifiable at the end",
        lambda rs: f"{sum(bool(r['mu_w_identifiable']) for r in rs)} of {len(rs)}",
    )
    lines.append("")
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.warm_start")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--laps", type=int, default=10)
    parser.add_argument("--out", default=None, help="write the table to this Markdown file")
    args = parser.parse_args(argv)
    if args.seeds < 1 or args.laps < 1:
        parser.error("argument --seeds/--laps: must be >= 1")
    start = time.perf_counter()
    rows, days_one = run(args.seeds, args.laps)
    text = markdown(rows, days_one, args.seeds, args.laps, time.perf_counter() - start)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
