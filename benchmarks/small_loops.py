"""What XLA's small-loop threshold (``terralearn/_xla.py``) gives: the online learner step
and the batch throughput with XLA's default threshold against terralearn's.

Run: ``python -m benchmarks.small_loops [--turns 20] [--turn 50] [--out FILE]``.

XLA reads the threshold once per process, so the two settings run in two child
processes, started with ``XLA_FLAGS`` naming each threshold (``import terralearn`` keeps a
threshold the user set). Both compile their programs first; then they take turns on the
machine, the parent handing each in turn one turn of work and waiting for it: ``--turn``
online steps on one core (both children pinned to the same core, the latency benchmark's
replayed drive, the state carried from turn to turn), and for the batch one call of the
throughput benchmark's ``sweep`` row (1,024 rovers of the paper configuration, 10 periods,
split over one host device per core). A turn of one and the next of the other see the
same machine, whose speed moves by 2x within minutes here: the ratio reported is the
median of the per-turn ratios, with their range.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from terralearn._io import unwritable

HERE = Path(__file__).parent
#: the two settings compared [bytes per loop iteration]
THRESHOLDS = {"XLA's default": 1024, "terralearn's": 1 << 30}
ONLINE = ("paper", "default")
BATCH = 1024


def _online_child(config: str) -> None:
    import jax

    from terralearn import Scenario, _xla
    from terralearn.learn import Learner, LearnerConfig, OnlineLearner

    from .latency import measurements

    scenario = Scenario.paper()
    zs = measurements(scenario, 300)
    settings = LearnerConfig.paper() if config == "paper" else LearnerConfig()
    online = OnlineLearner(learner=Learner.for_scenario(scenario, settings), scenario=scenario)
    step = online.compiled_step()
    start = jax.jit(lambda key, z: online.init(key, z))(jax.random.key(0), zs[0])
    warm = step(step(start, zs[0], np.float32(0.0))[0], zs[0], np.float32(0.2))
    jax.block_until_ready(warm)
    print(json.dumps({"threshold": _xla.threshold()}), flush=True)
    state, k = start, 0
    for line in sys.stdin:
        times = []
        for _ in range(int(line)):
            if k == len(zs):  # the drive again from its start
                state, k = start, 0
            begin = time.perf_counter()
            state, action, _ = step(state, zs[k], np.float32(k * float(scenario.dt)))
            jax.block_until_ready(action)
            times.append(time.perf_counter() - begin)
            k += 1
        print(json.dumps(times), flush=True)


def _batch_child() -> None:
    from terralearn import Scenario, _xla
    from terralearn.experiment.batch import compile_sweep
    from terralearn.learn import Learner, LearnerConfig

    from .throughput import CHUNK, ten_lap_steps

    scenario = Scenario.paper()
    learner = Learner.for_scenario(scenario, LearnerConfig.paper())
    go = compile_sweep([scenario], [learner], range(BATCH), 100, steps=10, chunk=CHUNK)
    go()
    print(json.dumps({"threshold": _xla.threshold(), "per": ten_lap_steps(scenario)}), flush=True)
    for _ in sys.stdin:
        begin = time.perf_counter()
        go()
        print(json.dumps([time.perf_counter() - begin]), flush=True)


def _children(args: list[str], core: int | None, devices: int | None) -> dict:
    children = {}
    for name, threshold in THRESHOLDS.items():
        flags = f"--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold={threshold}"
        if devices:
            flags += f" --xla_force_host_platform_device_count={devices}"
        env = {**os.environ, "XLA_FLAGS": flags}
        prefix = [] if core is None else ["taskset", "-c", str(core)]
        children[name] = subprocess.Popen(
            [*prefix, sys.executable, "-m", "benchmarks.small_loops", *args],
            cwd=HERE.parent,
            env=env,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            text=True,
        )
    ready = {}
    for name, child in children.items():
        line = child.stdout.readline()
        if not line:
            raise RuntimeError(f"small_loops: the child with {name} threshold failed to start")
        ready[name] = json.loads(line)
        if ready[name]["threshold"] != THRESHOLDS[name]:
            raise RuntimeError(f"small_loops: the child with {name} threshold runs another one")
    return {"children": children, "ready": ready}


def _turns(children: dict, turns: int, request: str) -> dict:
    times = {name: [] for name in children}
    ratios = []
    for _ in range(turns):
        medians = {}
        for name, child in children.items():
            child.stdin.write(request + "\n")
            child.stdin.flush()
            turn = json.loads(child.stdout.readline())
            times[name] += turn
            medians[name] = float(np.median(turn))
        ratios.append(medians["terralearn's"] / medians["XLA's default"])
    for child in children.values():
        child.stdin.close()
        child.wait()
    return {"times": times, "ratios": ratios}


def run(turns: int = 20, turn: int = 50) -> dict:
    core = sorted(os.sched_getaffinity(0))[-1]
    out = {"turns": turns, "turn": turn, "core": core, "online": {}, "batch": {}}
    for config in ONLINE:
        started = _children(["--child", config], core, None)
        done = _turns(started["children"], turns, str(turn))
        out["online"][config] = {
            "ms": {n: [t * 1e3 for t in ts] for n, ts in done["times"].items()},
            "ratios": done["ratios"],
        }
        print(f"small_loops: {config} done", file=sys.stderr, flush=True)
    devices = len(os.sched_getaffinity(0))
    started = _children(["--child", "batch"], None, devices)
    per = next(iter(started["ready"].values()))["per"]
    done = _turns(started["children"], max(3, turns // 4), "1")
    out["batch"] = {
        "devices": devices,
        "experiments_per_s": {
            n: [BATCH / (t / 10 * per) for t in ts] for n, ts in done["times"].items()
        },
        # a rate's ratio is the inverse of the times' ratio
        "ratios": [1.0 / r for r in done["ratios"]],
    }
    return out


def _range(values) -> str:
    return f"{np.median(values):.3f} ({min(values):.3f}-{max(values):.3f})"


def report(out: dict, machine: str) -> str:
    lines = [
        "# XLA's small-loop threshold: its default against terralearn's",
        "",
        f"Command: `python -m benchmarks.small_loops --turns {out['turns']} --turn"
        f" {out['turn']}`. Machine: {machine}.",
        "",
        "Each setting in its own child process (`XLA_FLAGS`; 1,024 bytes, XLA's default, and"
        " 1 GiB, terralearn's, `terralearn/_xla.py`), the two taking turns: per turn"
        f" {out['turn']} online steps on core {out['core']} (both children pinned to it), or"
        f" one 10-period call of {BATCH} rovers for the batch. Ratios: the median of the"
        " per-turn ratios (terralearn's over XLA's default) and their range.",
        "",
        "## Online step (one core)",
        "",
        "| configuration | threshold | steps | median [ms] | p99 [ms] | max [ms] |",
        "|---|---|---|---|---|---|",
    ]
    for config, row in out["online"].items():
        for name, ms in row["ms"].items():
            lines.append(
                f"| {config} | {name} | {len(ms)} | {np.median(ms):.3f} |"
                f" {np.percentile(ms, 99):.3f} | {max(ms):.3f} |"
            )
    lines += [
        "",
        "| configuration | time per step, terralearn's / XLA's default: median (range) of turns |",
        "|---|---|",
    ]
    for config, row in out["online"].items():
        lines.append(f"| {config} | {_range(row['ratios'])} |")
    batch = out["batch"]
    lines += [
        "",
        f"## Batch throughput ({batch['devices']} host devices, the paper configuration, {BATCH}"
        " rovers through `sweep`)",
        "",
        "Rates are 10 periods' rover-periods per second over the 2,423 periods of ten laps at"
        " the desired speed: an upper bound on complete experiments per second (a learner's"
        " ten laps take longer, `benchmarks/RESULTS.md`), and the ratio is what this compares.",
        "",
        "| threshold | calls | ten-lap experiments / s at 2,423 periods each, median (range) |",
        "|---|---|---|",
    ]
    for name, rates in batch["experiments_per_s"].items():
        lines.append(f"| {name} | {len(rates)} | {_range(rates)} |")
    lines += ["", f"Rate, terralearn's / XLA's default: {_range(batch['ratios'])}."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.small_loops")
    parser.add_argument("--turns", type=int, default=20)
    parser.add_argument("--turn", type=int, default=50)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--child", choices=(*ONLINE, "batch"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    problem = None
    if args.turns < 1:
        problem = "argument --turns: must be at least 1"
    elif args.turn < 1:
        problem = "argument --turn: must be at least 1"
    elif args.out is not None and unwritable(args.out.parent):
        problem = f"argument --out: {unwritable(args.out.parent)}"
    if problem:
        from .learner_eval import usage_error

        usage_error("small_loops", problem)
    if args.child == "batch":
        _batch_child()
        return 0
    if args.child:
        _online_child(args.child)
        return 0
    out = run(args.turns, args.turn)
    from .bench_sim import publish  # imports JAX here, in the parent only after its children

    return publish(lambda machine: report(out, machine), args.out)


if __name__ == "__main__":
    sys.exit(main())
