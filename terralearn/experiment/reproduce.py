"""``terralearn reproduce``: the paper's experiment (Sections IV-V) end to end.

The baseline, the GA learner and the neural network drive the same scenario for the same
seeds (same starting configuration and noise draws: the seed's key drives the noise of
every controller alike). Each controller's seeds run as one vmapped batch; then every run
is replayed in online mode (one Python call per control period, estimator included) to
measure the compute per control step, as the paper's Tables 4-5 and Figure 7 do.

Results go to a run directory (``docs/reproduce.md``): ``manifest.json``,
``results/runs.json`` (per-run summaries), ``traces/<controller>.parquet``; the report
(``tables.json``, ``report.md``, ``figures/``) is made from these saved files only, by
:func:`terralearn.reports.make_report`. The directory is written under a temporary
name beside the target and renamed into place at the end, so an interrupted run leaves
no half-written report.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .._io import atomic_write, unwritable
from ..learn import Learner
from .batch import sweep
from .config import ExperimentConfig
from .learner_run import learner_online_summary, learner_summary, online_step_timer
from .network_run import network_summary, train_network
from .run import baseline_controller, summary
from .traces import trace_table

CONTROLLERS = ("baseline", "ga", "nn")
_PACKAGES = (
    "terralearn",
    "jax",
    "jaxlib",
    "numpy",
    "scipy",
    "equinox",
    "optax",
    "pyarrow",
    "matplotlib",
    "tqdm",
)


class Interrupted(Exception):
    """The run was interrupted; ``partial`` holds what was written so far."""

    def __init__(self, partial: Path):
        super().__init__(str(partial))
        self.partial = partial


class OutputError(ValueError):
    """The output directory cannot be used (exists without ``--force``, unwritable)."""


def check_output(out: str | Path, force: bool) -> Path:
    """Refuse an existing ``out`` without ``force`` and an unwritable parent."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"argument --out: {str(out)!r} exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not force:
        raise OutputError(f"argument --out: {str(out)!r} exists (use --force to replace it)")
    parent = out.absolute().parent
    while not parent.exists():
        parent = parent.parent
    reason = unwritable(parent)
    if reason is not None:
        raise OutputError(f"argument --out: cannot write to {str(parent)!r} ({reason})")
    return out


def versions() -> dict:
    found = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = None
    return found


def machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(
                (ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), cpu
            )
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "cpu": cpu,
        "cores_usable": cores,
        "system": f"{platform.system()} {platform.release()} {platform.machine()}",
        "jax_backend": jax.devices()[0].platform,
    }


def _batch(scenario, controller, seeds, laps):
    """All seeds as one compiled batch (:func:`~terralearn.experiment.batch.sweep` of one
    terrain, traces kept); the results and the wall time per run [s]."""
    results, wall = sweep([scenario], [controller], seeds, laps, summary=None)
    runs = [jax.tree.map(lambda x, i=i: x[0, i], results) for i in range(len(seeds))]
    return runs, wall / len(seeds)


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, float | np.floating):
        value = float(value)
        return value if np.isfinite(value) else None
    if isinstance(value, np.integer | np.bool_):
        return value.item()
    return value


def write_json(path: Path, data) -> None:
    """Write JSON atomically (temporary file, then rename)."""
    text = json.dumps(_jsonable(data), indent=2, allow_nan=False) + "\n"
    atomic_write(path, text.encode())


def run_experiment(config: ExperimentConfig, work: Path, progress=None) -> list[dict]:
    """Run every controller for every seed; write traces and summaries under ``work``.

    ``progress(description)`` is called once per finished unit of work (the bar)."""
    tick = progress or (lambda description: None)
    scenario = config.scenario
    seeds = list(range(config.run.seeds))
    laps = config.run.laps
    (work / "traces").mkdir(parents=True, exist_ok=True)
    (work / "results").mkdir(exist_ok=True)
    runs: list[dict] = []

    def finish(name, controller, results, wall, summarise, learner=None):
        tables = []
        timer = online_step_timer(controller, scenario)  # one compiled step for every seed
        for seed, result in zip(seeds, results, strict=True):
            n = int(np.sum(np.asarray(result.trace.active)))
            out = summarise(seed, result, wall, timer)
            if "step_times_s" not in out:
                times, _ = timer(jax.random.key(seed), result.trace.measurement[: n + 1])
                out["step_times_s"] = times
            times = np.asarray(out.pop("step_times_s"))
            out["step_ms_mean"] = float(np.mean(times) * 1e3)
            out["step_ms_std"] = float(np.std(times) * 1e3)
            out["step_ms_p50"] = float(np.median(times) * 1e3)
            out["step_ms_p99"] = float(np.percentile(times, 99) * 1e3)
            out["compute_total_s"] = float(np.sum(times[:n]))
            tables.append(trace_table(name, seed, result, times, learner))
            runs.append(out)
            tick(f"{name} seed {seed}")
        pq.write_table(pa.concat_tables(tables), work / "traces" / f"{name}.parquet")

    # baseline
    controller = baseline_controller(config.baseline)
    results, wall = _batch(scenario, controller, seeds, laps)
    finish(
        "baseline",
        controller,
        results,
        wall,
        lambda seed, result, wall, timer: summary("baseline", seed, laps, result.metrics, wall),
    )
    # GA learner
    learner = Learner.for_scenario(scenario, config.learner)
    results, wall = _batch(scenario, learner, seeds, laps)

    def summarise_learner(seed, result, wall, timer):
        out = learner_summary(learner, scenario, result, seed, laps, wall)
        out.update(learner_online_summary(learner, scenario, result, seed, timer))
        return out

    finish("ga", learner, results, wall, summarise_learner, learner)
    # neural network: trained once, in the simulator, then driven on every seed
    comparator, training = train_network(scenario, config.run.train_seed, config.network)
    tick("nn training")
    controller = comparator.controller()
    results, wall = _batch(scenario, controller, seeds, laps)

    def summarise_network(seed, result, wall, timer):
        return network_summary(comparator, training, seed, laps, result, wall)

    finish("nn", controller, results, wall, summarise_network)
    return runs


def reproduce(
    config: ExperimentConfig, out: str | Path, force: bool = False, progress=None, argv=None
) -> Path:
    """Run the experiment into ``out`` (see the module docstring); returns ``out``.

    Work happens in ``<out>.partial-*`` beside ``out``; on success it is renamed to
    ``out`` (an existing ``out`` is replaced only with ``force``). On an exception or
    Ctrl-C the partial directory is left and the exception propagates."""
    from ..reports import make_report

    out = check_output(out, force)
    out.absolute().parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(dir=out.absolute().parent, prefix=f"{out.name}.partial-"))
    started = datetime.datetime.now(datetime.UTC)
    manifest = {
        "command": argv if argv is not None else sys.argv,
        "config": config.to_dict(),
        "seeds": list(range(config.run.seeds)),
        "controllers": list(CONTROLLERS),
        "versions": versions(),
        "machine": machine(),
        "start_time": started.isoformat(),
    }
    write_json(work / "manifest.json", {**manifest, "complete": False})
    clock = time.perf_counter()
    try:
        runs = run_experiment(config, work, progress)
        write_json(work / "results" / "runs.json", runs)
        manifest["end_time"] = datetime.datetime.now(datetime.UTC).isoformat()
        manifest["wall_s"] = time.perf_counter() - clock
        manifest["complete"] = True
        write_json(work / "manifest.json", manifest)
        make_report(work)
    except KeyboardInterrupt:
        raise Interrupted(work) from None
    if out.exists():
        trash = out.absolute().parent / f".{out.name}.replaced-{os.getpid()}"
        os.replace(out, trash)
        os.replace(work, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(work, out)
    return out
