"""Batch throughput (issue 6, item 2): closed-loop learner experiments per wall second.

Two kinds of rows, compile time apart:

* **Per period**: ``B`` rovers (seeds) run the compiled closed loop with the learner (the
  default configuration, and the paper's, Table 2) for ``steps`` control periods:
  rover-periods per second, the cost of the loop itself.
* **Complete experiments** (:data:`COMPLETE`): ``B`` rovers each drive ten laps, every run
  to its own end, through :func:`~terralearn.experiment.batch.sweep`; experiments per
  second is ``B`` over the wall time. A ten-lap experiment on the paper scenario is
  ``10 L / (V_d dt)`` = 2,423 periods at the desired speed, but the learner's runs take
  longer (the paper configuration's about 3,300 periods: its policy drives slower than
  ``V_d``), and a device runs until its last run is done (until stop 51, in chunks each
  lasting until its slowest run was done), so a rate of periods divided by 2,423 (what this
  benchmark reported until 2026-12-24) overstates it.

Measured on the cores this process may use. ``python -m benchmarks`` starts this part with
``--xla_force_host_platform_device_count`` set to that number of cores, so that the CPU shows as
that many devices; the rows named ``... sharded`` then split the batch over them (XLA runs
the loop of one device's shard on one thread, so this is how the batch uses both cores), and
the rows named ``... sweep`` run :func:`~terralearn.experiment.batch.sweep`: split the same
way, each device's share queued through ``CHUNK`` slots of vmapped rovers (a slot whose run
ends takes the next run).

Where this JAX has a GPU (:func:`platforms`: a CUDA or ROCm build of jaxlib on a machine
with the card), every row runs again on the GPU, each device's share in as many slots as it
has runs (:func:`chunk_for`); each row names its platform.
"""

from __future__ import annotations

import heapq
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from terralearn import Scenario
from terralearn.experiment.batch import compile_sweep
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


#: per-period rows (one vmapped batch on one device, ``steps`` periods), and the learner
#: configurations the other rows may name: each row is one compilation of the loop (5-13 s
#: from a warm compilation cache, 20-35 s cold; stop 49). The paper configuration's rows at
#: 1 and 64 rovers are gone (stop 49): its complete rows below span the sizes, and with them
#: a first `make bench` (cold cache, a slow hour) took 10 min 38 s
CONFIGS = {
    "default": (LearnerConfig, (1,)),
    "paper": (LearnerConfig.paper, ()),
}
#: configurations also run with the batch sharded over the host devices, at these sizes
#: (none by default: the sweep's chunks below beat it, ``docs/learner.md`` section 12, and
#: each row is one more compilation of the loop, 35-45 s)
SHARDED: dict[str, tuple[int, ...]] = {}
#: configurations also run through ``terralearn.experiment.batch.sweep`` (split over the
#: host devices, each device's share through ``CHUNK`` slots) for ``steps`` periods, at
#: these sizes: none by default since the complete rows below run the same program to the
#: end (each row here is one more compilation, 25-30 s)
SWEPT: dict[str, tuple[int, ...]] = {}
#: configurations run as complete ten-lap experiments through ``sweep``, at these sizes:
#: the paper configuration at 1, 64 and 512 rovers (512: 256 per device through 32 slots), the
#: default configuration, whose period costs some six times as much, at 64. Each size is one
#: compilation (a sweep's program depends on its runs per device). 1,024 rovers run at 512's
#: rate (8.03 against 8.59 experiments/s in one run; 8.43-9.35 in others) and took 109-134 s
#: of the part's time: with that row a first `make bench` (a fresh clone, its compilation
#: cache cold) took 602 s of parts in a slow hour of stop 49, over issue 6's 10 minutes. Add
#: it here to measure it (``python -m benchmarks.throughput OUT.json``)
COMPLETE = {"paper": (1, 64, 512), "default": (64,)}
#: rovers per chunk: 32 ran the paper configuration's 1,024-rover sweep 1.06x as fast as 64
#: (medians of six alternated timings in one process; 128: 0.99x, 256: 0.97x of 64; in a
#: second such run 16: 0.95x and 8: 0.75x of 32), the default configuration's 1.03x; and
#: 256 complete ten-lap runs of the paper configuration 1.17x as fast as 64 (16: 0.88x,
#: medians of three alternated runs; docs/learner.md section 12, twenty-fourth round), so
#: `terralearn sweep`'s default is 32 as well
CHUNK = 32


def chunk_efficiency(periods, devices: int, chunk: int, schedule: str = "queue") -> float:
    """The share of the slot-periods a sweep ran that its runs drove: ``periods`` (each
    run's, in run order) split as :func:`~terralearn.experiment.batch.compile_sweep` splits
    the runs (each device a contiguous share, the last run repeated up to a multiple of the
    devices). ``schedule="queue"``: each share through ``chunk`` slots (at most the share),
    each run taken in order by the slot that frees first (the lowest slot on a tie), the
    device running until its last run ends. ``"chunks"``: each share in consecutive chunks
    of ``chunk``, the rest as one smaller chunk, a chunk running as long as its longest run."""
    periods = np.asarray(periods, float)
    total = periods.size
    per_device = -(-total // devices)
    padded = periods[np.minimum(np.arange(per_device * devices), total - 1)]
    ran = 0.0
    for share in padded.reshape(devices, per_device):
        if schedule == "queue":
            slots = [(0.0, s) for s in range(min(chunk, per_device))]
            heapq.heapify(slots)
            for length in share:
                free, s = heapq.heappop(slots)
                heapq.heappush(slots, (free + length, s))
            ran += max(free for free, _ in slots) * len(slots)
            continue
        for start in range(0, per_device, chunk):
            block = share[start : start + chunk]
            ran += block.max() * block.size
    return float(periods.sum() / ran)


def _sharded_keys(keys, devices):
    """``keys`` split over ``devices`` along the batch axis."""
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    mesh = Mesh(np.asarray(devices), ("rovers",))
    data = jax.device_put(
        jax.random.key_data(keys), NamedSharding(mesh, PartitionSpec("rovers", None))
    )
    return jax.random.wrap_key_data(data)


def platforms() -> list[str]:
    """The platforms to time: the CPU, and a GPU where this JAX has one (a CUDA or ROCm
    build of jaxlib on a machine with the card)."""
    found = ["cpu"]
    try:
        jax.devices("gpu")
    except RuntimeError:  # no such backend, or it failed to start
        return found
    return found + ["gpu"]


def chunk_for(platform: str, batch: int, devices: int) -> int:
    """Rovers vmapped together: :data:`CHUNK` on the CPU (at most a device's share); on a
    GPU each device's whole share, which is what fills the card."""
    share = -(-batch // devices)
    return min(CHUNK, share) if platform == "cpu" else share


def _compiled(mode, name, scenario, learner, batch, steps, devices):
    """The compiled batch of ``batch`` rovers for ``steps`` periods on ``devices`` (one
    platform's) as a blocking call of no arguments, and its row label: ``mode`` ``"vmap"``
    (one vmapped batch on the first device), ``"sharded"`` (that batch split over the
    devices), ``"sweep"`` (:func:`compile_sweep`) or ``"complete"`` (ten laps through it,
    every run to its end)."""
    platform = devices[0].platform
    n = len(devices)
    chunk = chunk_for(platform, batch, n)
    slots = f"{chunk} slot" + ("s" if chunk > 1 else "")
    chunks = f"over {n} {platform} device(s), a queue through {slots} each"
    if mode == "sweep":
        go = compile_sweep(
            [scenario], [learner], range(batch), 100, steps=steps, chunk=chunk, devices=devices
        )
        return go, f"{name}, sweep {chunks}"
    if mode == "complete":  # ten laps each, to each run's end; the call gives each run's T_f
        go = compile_sweep([scenario], [learner], range(batch), 10, chunk=chunk, devices=devices)
        label = f"{name}, complete ten laps, sweep {chunks}"
        return (lambda: go().metrics.sim_time_s.ravel()), label
    keys = jax.random.split(jax.random.key(0), batch)
    if mode == "sharded":
        keys = _sharded_keys(keys, devices)
        label = f"{name}, sharded over {n} {platform} devices"
    else:
        keys = jax.device_put(keys, devices[0])
        label = name if platform == "cpu" else f"{name}, one {platform} device"
    compiled = _batch(scenario, learner, steps).lower(keys).compile()
    return (lambda: jax.block_until_ready(compiled(keys))), label


def run(
    configs=CONFIGS, steps=10, swept=None, complete=None, after: Path | None = None
) -> list[dict]:
    """Every row compiled first, then timed one after another; with ``after``, the timing
    starts once that file exists (``python -m benchmarks`` runs its memory part on one core
    meanwhile, and creates the file when it has finished, so that the rows are timed alone
    on the machine)."""
    scenario = Scenario.paper()
    per_experiment = ten_lap_steps(scenario)
    swept = {n: b for n, b in SWEPT.items() if n in configs} if swept is None else swept
    complete = {n: b for n, b in COMPLETE.items() if n in configs} if complete is None else complete
    runs = [(name, make, batches, "vmap") for name, (make, batches) in configs.items()]
    runs += [
        (name, configs[name][0], batches, "sharded")
        for name, batches in SHARDED.items()
        if name in configs
    ]
    runs += [(name, configs[name][0], batches, "sweep") for name, batches in swept.items()]
    runs += [(name, configs[name][0], batches, "complete") for name, batches in complete.items()]
    compiled = []
    for platform in platforms():  # every row on the CPU, then on a GPU where there is one
        devices = jax.devices(platform)
        for name, make_config, batches, mode in runs:
            if mode == "sharded" and len(devices) == 1:
                continue
            learner = Learner.for_scenario(scenario, make_config())
            for batch in batches:
                start = time.perf_counter()
                go, label = _compiled(mode, name, scenario, learner, batch, steps, devices)
                compiled.append((go, label, batch, time.perf_counter() - start, mode, devices))
    while after is not None and not after.exists():
        time.sleep(0.5)
    rows = []
    for go, label, batch, compile_s, mode, devices in compiled:
        # the devices the row ran on (a plain vmap: the first)
        where = {"platform": devices[0].platform, "devices": 1 if mode == "vmap" else len(devices)}
        if mode == "complete":  # one run: every rover drives its ten laps
            start = time.perf_counter()
            sim_time = go()
            wall = time.perf_counter() - start
            periods = sim_time / float(scenario.dt)
            rows.append(
                {
                    "config": label,
                    "batch": batch,
                    "steps": None,
                    "complete": True,
                    "compile_s": compile_s,
                    "wall_s": wall,
                    "periods_mean": float(periods.mean()),
                    "periods_max": float(periods.max()),
                    "chunk_efficiency": chunk_efficiency(
                        periods, len(devices), chunk_for(where["platform"], batch, len(devices))
                    ),
                    "rover_steps_per_s": float(periods.sum()) / wall,
                    "experiments_per_s": batch / wall,
                    **where,
                }
            )
            continue
        walls = []
        while len(walls) < 2 and sum(walls) < 5.0:  # best of 2, or one run of >= 5 s
            start = time.perf_counter()
            go()
            walls.append(time.perf_counter() - start)
        wall = min(walls)
        rows.append(
            {
                "config": label,
                "batch": batch,
                "steps": steps,
                "compile_s": compile_s,
                "wall_s": wall,
                "complete": False,
                "rover_steps_per_s": batch * steps / wall,
                # at the desired speed's 2,423 periods: an upper bound, not an experiment rate
                "nominal_experiments_per_s": batch / (wall / steps * per_experiment),
                **where,
            }
        )
    return rows


if __name__ == "__main__":
    import argparse
    import json

    parser = argparse.ArgumentParser(prog="python -m benchmarks.throughput")
    parser.add_argument("--after", type=Path, help="time the rows once this file exists")
    parser.add_argument("out")
    args = parser.parse_args()
    with open(args.out, "w") as f:
        json.dump(run(after=args.after), f)
