"""The sweep's two schedules side by side: a queue through slots against chunks (issue 6).

Run: ``python -m benchmarks.schedule [--rovers 512] [--terrains paper] [--turns 3]
[--config paper] [--out FILE.md]``. ``rovers`` complete ten-lap learner runs (seeds 0, 1, ...,
spread over ``terrains``, each a :data:`benchmarks.learner_eval.TERRAINS` entry) through
:func:`~terralearn.experiment.batch.compile_sweep` on every core this process may use (one
JAX device per core), once with ``schedule="queue"`` (the default: a slot whose run ends
takes the device's next run) and once with ``schedule="chunks"`` (consecutive chunks, each
lasting as long as its slowest run), :data:`benchmarks.throughput.CHUNK` runs side by side
in both. Both programs are compiled first, then run in turns, the order alternating; the
ratio of each turn's rates is its own, since this machine's speed drifts from minute to
minute. ``driven`` is the share of the slot-periods that the runs drove, from the runs'
lengths (:func:`benchmarks.throughput.chunk_efficiency`). The two schedules give each run
the same computation to float rounding; the learner's runs then part ways (the GA amplifies
rounding), so the two run lengths differ run by run, alike in distribution.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path


def main(argv=None):
    from .learner_eval import TERRAINS, check_arguments

    parser = argparse.ArgumentParser(prog="python -m benchmarks.schedule")
    parser.add_argument("--rovers", type=int, default=512)
    parser.add_argument("--terrains", default="paper")
    parser.add_argument("--turns", type=int, default=3)
    parser.add_argument("--config", choices=("paper", "default"), default="paper")
    parser.add_argument("--out", type=Path, help="write the table here too (Markdown)")
    args = parser.parse_args(argv)
    names = args.terrains.split(",")
    check_arguments(parser.prog, names, rovers=args.rovers, turns=args.turns)

    from terralearn.experiment.batch import use_cpu_cores

    cores = use_cpu_cores()

    import numpy as np

    from terralearn.experiment.batch import compile_sweep
    from terralearn.experiment.learner_run import learner_result
    from terralearn.learn import Learner, LearnerConfig

    from .bench_sim import _machine
    from .learner_eval import scenario_for
    from .throughput import CHUNK, chunk_efficiency

    config = LearnerConfig.paper() if args.config == "paper" else LearnerConfig()
    scenarios = [scenario_for(TERRAINS[n]) for n in names]
    learners = [Learner.for_scenario(s, config) for s in scenarios]
    # every terrain drives the same seeds 0, 1, ...: the rovers split evenly over the terrains
    seeds = range(-(-args.rovers // len(names)))
    programs, compile_s = {}, {}
    for schedule in ("queue", "chunks"):
        start = time.perf_counter()
        programs[schedule] = compile_sweep(
            scenarios, learners, seeds, 10, summary=learner_result, chunk=CHUNK, schedule=schedule
        )
        compile_s[schedule] = time.perf_counter() - start
    rates = {"queue": [], "chunks": []}
    driven = {"queue": [], "chunks": []}
    periods = {}
    for turn in range(args.turns):
        order = ("queue", "chunks") if turn % 2 == 0 else ("chunks", "queue")
        for schedule in order:
            start = time.perf_counter()
            out = programs[schedule]()
            wall = time.perf_counter() - start
            # the runs' lengths in run order (compile_sweep's: terrain-major)
            lengths = np.asarray(out["metrics_full"].sim_time_s).ravel() / float(scenarios[0].dt)
            runs = lengths.size
            rates[schedule].append(runs / wall)
            driven[schedule].append(chunk_efficiency(lengths, cores, CHUNK, schedule))
            periods[schedule] = lengths
            print(f"turn {turn}: {schedule} {wall:.1f} s, {runs / wall:.2f} runs/s", flush=True)
    ratios = [q / c for q, c in zip(rates["queue"], rates["chunks"], strict=True)]
    lines = [
        f"`python -m benchmarks.schedule --rovers {args.rovers} --terrains {args.terrains} "
        f"--turns {args.turns} --config {args.config}` on {_machine()}, {cores} cores as "
        f"{cores} JAX devices: {len(names) * len(seeds)} complete "
        f"ten-lap runs of the {args.config} configuration through {CHUNK} slots per device.",
        "",
        "| schedule | compile [s] | ten-lap runs / s, per turn | driven, per turn "
        "| periods per run, mean (longest), last turn |",
        "|---|---|---|---|---|",
    ]
    for schedule in ("queue", "chunks"):
        p = periods[schedule]
        lines.append(
            f"| {schedule} | {compile_s[schedule]:.1f} | "
            + " / ".join(f"{r:.2f}" for r in rates[schedule])
            + " | "
            + " / ".join(f"{d:.3f}" for d in driven[schedule])
            + f" | {p.mean():.0f} ({p.max():.0f}) |"
        )
    lines += [
        "",
        "Queue / chunks, each turn's rates: "
        + " / ".join(f"{r:.3f}" for r in ratios)
        + f"; median {statistics.median(ratios):.3f}.",
    ]
    text = "\n".join(lines)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
