"""All of issue 6's benchmarks in one command: ``python -m benchmarks`` (or ``make bench``).

Each part runs in its own process: online latency pinned to one core (the rover's case),
alone; memory on one core while batch throughput compiles its rows on every core (it times
them once memory has finished); then identification on every core.
Writes ``benchmarks/RESULTS.md`` and two plots beside it; prints the report.
Option: ``--out FILE``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).parent
PAPER_STEP_MS, PAPER_STEP_STD, PAPER_TOTAL_S = 330.0, 123.0, 1244.1


class _Part:
    """Part ``module`` (with ``args``) started in its own process, pinned to ``core``
    (``None``: every core); :meth:`result` waits for it and returns its results and its
    wall time [s]."""

    def __init__(self, module: str, core: int | None, env: dict, *args: str):
        print(f"benchmarks: {module} ...", file=sys.stderr, flush=True)
        fd, self.path = tempfile.mkstemp(suffix=".json")
        os.close(fd)
        preexec = None
        if core is not None:

            def preexec():
                os.sched_setaffinity(0, {core})

        self.start = time.perf_counter()
        self.process = subprocess.Popen(
            [sys.executable, "-m", f"benchmarks.{module}", *args, self.path],
            cwd=HERE.parent,
            preexec_fn=preexec,
            env=env,
        )
        self.module = module

    def result(self) -> tuple[object, float]:
        if self.process.wait() != 0:
            raise subprocess.CalledProcessError(self.process.returncode, self.module)
        wall = time.perf_counter() - self.start
        with open(self.path) as f:
            data = json.load(f)
        os.unlink(self.path)
        return data, wall


def _round_medians(lat) -> list[str]:
    """The line (and a blank one) of the main latency rows' round medians, where they have
    them (results written before stop 48 do not)."""
    rows = (
        ("paper", "paper"),
        ("default", "default"),
        ("four coefficients", "default_viscous_coulomb"),
    )
    parts = [
        f"{name} " + " / ".join(f"{m:.2f}" for m in lat[key]["round_medians_ms"])
        for name, key in rows
        if "round_medians_ms" in lat.get(key, {})
    ]
    return [f"Medians of the rounds [ms]: {'; '.join(parts)}.", ""] if parts else []


def _platform(row) -> str:
    """The platform a throughput row ran on (rows written before stop 49 name none: the
    CPU's)."""
    return row.get("platform", "cpu")


def _throughput_verdict(thr) -> list[str]:
    """The best complete-experiment rate on the CPU (issue 6's target is for its cores) and,
    where the run had one, on the GPU; or why there is none."""
    cpu = [r for r in thr if _platform(r) == "cpu"]
    gpu = [r for r in thr if _platform(r) != "cpu"]
    done = [r for r in cpu if r.get("complete")]
    if done:
        best = max(done, key=lambda r: r["experiments_per_s"])
        verdict = (
            f"Best: {best['experiments_per_s']:.2f} complete ten-lap experiments/s "
            f"({best['config']}, {best['batch']} rovers; target: 20, "
            f"{'met' if best['experiments_per_s'] >= 20 else 'not met'})."
        )
    else:
        verdict = "No complete ten-lap rows in this run, so no experiment rate (target: 20)."
    gpu_done = [r for r in gpu if r.get("complete")]
    if gpu_done:
        best = max(gpu_done, key=lambda r: r["experiments_per_s"])
        verdict += (
            f" On the GPU: {best['experiments_per_s']:.2f} complete ten-lap experiments/s "
            f"({best['config']}, {best['batch']} rovers)."
        )
    elif not gpu:
        verdict += " JAX saw no GPU here (`jax.devices('gpu')`), so no GPU rows."
    return [f"{verdict} What bounds the CPU's rate: `docs/learner.md` section 12."]


def _plots(latency, throughput, out_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = []
    sizes = sorted(int(k) for k in latency["sizes"])
    figure, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(sizes, [latency["sizes"][str(s)]["median_ms"] for s in sizes], "o-", label="median")
    ax.plot(sizes, [latency["sizes"][str(s)]["p99_ms"] for s in sizes], "s--", label="p99")
    ax.axhline(PAPER_STEP_MS, color="k", ls=":", label="paper (MATLAB), population 8")
    ax.set(
        xscale="log",
        yscale="log",
        xlabel="population size (each of the two)",
        ylabel="online step [ms]",
        title="Learner step vs population size (one core)",
    )
    ax.legend(fontsize=8)
    figure.savefig(out_dir / "latency_vs_population.png", dpi=110, bbox_inches="tight")
    names.append("latency_vs_population.png")
    figure, ax = plt.subplots(figsize=(6, 3.5))

    # per learner configuration, a solid line through its per-period rows (a row's label is
    # the configuration, then how the batch ran) and a dashed one through its complete
    # ten-lap experiments (stars: their periods actually driven per second); squares: the
    # per-period rows through ``sweep``
    def group(r):
        return r["config"].split(",")[0], _platform(r)

    for config, platform in dict.fromkeys(map(group, throughput)):
        rows = sorted(
            (r for r in throughput if group(r) == (config, platform)), key=lambda r: r["batch"]
        )
        per_period = [r for r in rows if not r.get("complete")]
        (line,) = ax.plot(
            [r["batch"] for r in per_period],
            [r["rover_steps_per_s"] for r in per_period],
            "-",
            label=f"learner, {config} configuration"
            + ("" if platform == "cpu" else f", {platform}"),
        )
        complete = [r for r in rows if r.get("complete")]
        ax.plot(
            [r["batch"] for r in complete],
            [r["rover_steps_per_s"] for r in complete],
            "--",
            color=line.get_color(),
        )
        for r in rows:
            marker = "*" if r.get("complete") else "s" if "sweep" in r["config"] else "o"
            ax.plot(r["batch"], r["rover_steps_per_s"], marker, color=line.get_color(), ms=8)
    if any("sweep" in r["config"] and not r.get("complete") for r in throughput):
        ax.plot([], [], "ks", label="through sweep, 10 periods (both cores, chunks)")
    if any(r.get("complete") for r in throughput):
        ax.plot([], [], "k*--", label="complete ten-lap experiments (sweep)")
    # the experiment's length from the largest batch of complete paper-configuration runs
    paper_complete = [
        r
        for r in throughput
        if r.get("complete") and "paper" in r["config"] and _platform(r) == "cpu"
    ]
    target = max(paper_complete, key=lambda r: r["batch"], default=None)
    if target is not None:
        ax.axhline(
            20.0 * target["periods_mean"],
            color="k",
            ls=":",
            label="20 paper-configuration experiments / s",
        )
    ax.legend(fontsize=7, loc="lower right")
    ax.set(
        xscale="log",
        yscale="log",
        xlabel="batch size (rovers)",
        ylabel="rover control periods / s",
        title="Batch throughput (all cores"
        + (", and the GPU)" if any(group(r)[1] != "cpu" for r in throughput) else ")"),
    )
    figure.savefig(out_dir / "throughput_vs_batch.png", dpi=110, bbox_inches="tight")
    names.append("throughput_vs_batch.png")
    plt.close("all")
    return names


def _report(results, walls, plots, machine) -> list[str]:
    from .identification import DRIVES, LEARNER_ROW, worst_ratio
    from .identification import summary as identification_summary
    from .identification import table as identification_table

    lat, thr, mem, ide = (results[k] for k in ("latency", "throughput", "memory", "identification"))
    paper, numpy_row = lat["paper"], lat["numpy_paper"]
    lines = [
        "# Benchmarks against established peers (issue 6)",
        "",
        "Command: `python -m benchmarks` (all parts; `make bench` runs the same).  ",
        f"Date: {datetime.date.today().isoformat()}. Machine: {machine}.  ",
        "Wall time of each part: "
        + ", ".join(f"{k} {v:.0f} s" for k, v in walls.items() if k != "total")
        + f" (memory beside the throughput part's compilation; the whole command "
        f"{walls['total']:.0f} s).",
        "",
        "## 1. Online step latency (one core, after compilation)",
        "",
        "`python -m benchmarks.latency OUT.json` pinned to one core. One Python call per control "
        "period on replayed measurements of a baseline drive (paper scenario). The terralearn rows "
        "of this table time their steps in rounds, the configurations taking turns, pooled (the "
        "rounds' own medians below the table).",
        "",
        "| implementation | configuration | steps | compile [s] | median [ms] | p99 [ms] | max [ms] |",
        "|---|---|---|---|---|---|---|",
    ]

    def row(name, config, r):
        return (
            f"| {name} | {config} | {r['steps']} | {r['compile_s']:.1f} | {r['median_ms']:.2f} "
            f"| {r['p99_ms']:.2f} | {r['max_ms']:.2f} |"
        )

    lines += [
        row("terralearn (JAX)", "paper (Table 2)", paper),
        row("NumPy, same step (`benchmarks/numpy_learner.py`)", "paper (Table 2)", numpy_row),
        row("terralearn (JAX)", "default (window fitness)", lat["default"]),
        row(
            "terralearn (JAX)",
            "default, `ViscousCoulombModel` (four coefficients)",
            lat["default_viscous_coulomb"],
        ),
        "",
        *_round_medians(lat),
        f"terralearn's step is {numpy_row['median_ms'] / paper['median_ms']:.0f}x faster than the "
        f"NumPy implementation of the same step (medians) and "
        f"{PAPER_STEP_MS / paper['median_ms']:.0f}x faster than the paper's "
        f"{PAPER_STEP_MS:.0f} +- {PAPER_STEP_STD:.0f} ms (MATLAB, Table 5). Target: median <= 1 ms "
        f"({'met' if paper['median_ms'] <= 1.0 else 'not met'}: {paper['median_ms']:.2f} ms).",
        "",
        "Growth with population size (both populations; paper configuration otherwise) and with the "
        "control horizon n:",
        "",
        "| population | median [ms] | p99 [ms] |",
        "|---|---|---|",
    ]
    for size, r in sorted(lat["sizes"].items(), key=lambda kv: int(kv[0])):
        lines.append(f"| {size} | {r['median_ms']:.2f} | {r['p99_ms']:.2f} |")
    lines += ["", "| horizon n | median [ms] | p99 [ms] |", "|---|---|---|"]
    for horizon, r in sorted(lat["horizons"].items(), key=lambda kv: int(kv[0])):
        lines.append(f"| {horizon} | {r['median_ms']:.2f} | {r['p99_ms']:.2f} |")
    lines += [
        "",
        "## 2. Batch throughput (all cores)",
        "",
        "`python -m benchmarks.throughput OUT.json`: the learner in the compiled closed loop, "
        "vmapped over rovers, compile time apart. Per-period rows: "
        f"{next(r['steps'] for r in thr if not r.get('complete'))} control periods timed "
        "(best of 2, or one run where it takes 5 s or more). Complete rows: every rover drives "
        "its ten laps to its own end (one run); their rate of periods counts the periods the "
        "runs drove, and each device runs until its last run is done (the share of a row's "
        "slot-periods that its runs drove: `driven`; a single run is also run on the idle "
        "device, as `sweep` pads the runs to a multiple of the devices, and counted once). "
        "A ten-lap "
        "experiment is 2,423 periods at the desired speed, but the learner's take longer "
        "(the mean and the longest below), so a per-period rate over 2,423 is an upper bound "
        "on the experiment rate, not the rate. The `sweep` rows are "
        "`terralearn.experiment.batch.sweep` (what `terralearn sweep` runs): the batch split "
        "over the devices and each device's share queued through slots of vmapped rovers, a "
        "slot whose run ends taking the next run. Where JAX has a GPU (a CUDA or ROCm build of jaxlib), every row runs "
        "again on it, each device's share in as many slots as it has runs (rows naming the GPU; their best is "
        "given apart, since the target is the CPU's cores').",
        "",
        "| learner configuration | rovers | compile [s] | wall [s] | rover-periods / s "
        "| periods per experiment, mean (longest) | 10-lap experiments / s |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in thr:
        if r.get("complete"):
            periods = f"{r['periods_mean']:.0f} ({r['periods_max']:.0f})"
            if "chunk_efficiency" in r:
                periods += f"; driven {r['chunk_efficiency']:.3f}"
            rate = f"**{r['experiments_per_s']:.2f}**"
        else:
            periods = ""
            rate = f"at most {r['nominal_experiments_per_s']:.2f} (2,423 periods each)"
        lines.append(
            f"| {r['config']} | {r['batch']} | {r['compile_s']:.1f} | {r['wall_s']:.3f} | "
            f"{r['rover_steps_per_s']:.0f} | {periods} | {rate} |"
        )
    lines += ["", *_throughput_verdict(thr)]
    lines += [
        "",
        "## 3. Identification against established libraries",
        "",
        "`python -m benchmarks.identification OUT.json`: "
        f"{DRIVES} logged baseline drives (seeds) per noise level, one objective for all "
        "(the learner's one-step pose prediction error with model-carried velocities, "
        "`benchmarks/identification.py`); budgets of 400 evaluations (50 x 8) for the "
        "population methods, run on every drive. Errors relative to the truth (mu_s = 5, "
        "mu_w = 1): the root mean square over the drives and, in brackets, the largest; the CRB "
        "row is the root mean square of the drives' bounds on the relative standard deviation, "
        "the bound on an unbiased estimator's standard deviation. Q is the objective at each "
        "estimate, the mean over the drives (at the truth in the CRB row): methods with the "
        "same Q found the same minimisers, and their errors differ only where the objective "
        "is flat. One drive alone cannot rank methods that find the minimum: each lands off "
        "the truth by that drive's noise, about one bound either way. Wall times are for all "
        "drives (the GA and evosax run them side by side under `jax.vmap`, pycma's instances "
        "in lockstep with one batched evaluation, `least_squares` one after another).",
        "",
        *identification_table(ide),
        "",
        "terralearn against the peers, `mu_w` RMS error: " + identification_summary(ide),
        "",
        "Target: the GA's `mu_w` error within 2x of the best peer's at every data length and "
        "noise level. "
        + "; ".join(
            f"{label}: {'met' if worst_ratio(ide, name) <= 2 else 'not met'} (at worst "
            f"{worst_ratio(ide, name):.2f}x)"
            for label, name in (
                ("The learner's dynamics population", "terralearn Population (GA)"),
                ("with the success rule", "terralearn Population (GA), success rule"),
                ("the learner itself, online", LEARNER_ROW),
            )
        )
        + ". Without the success rule (`Population.step_adaptation`, `docs/learner.md` "
        "section 7) the elite contract faster than the population descends, and it stalls "
        "on some drives; the rule widens the mutation while the children keep beating the "
        "elite. The learner keeps it off: its challengers (section 4 there) carry its "
        "dynamics search, and the rule made its identification worse. The learner's own row "
        "is the whole learner run online on each drive (one pass, in order, the baseline "
        "driving as logged: what a rover reports after that much driving); it does not "
        "minimise this objective, and its wall time is its per-period calls up to there.",
        "",
        "## 4. Memory over a one-hour online run (one core)",
        "",
        "`python -m benchmarks.memory OUT.json`: resident set size while the online learner "
        "(default configuration) steps through 18,000 control periods (3,600 s simulated).",
        "",
        "| simulated time [s] | RSS [MiB] |",
        "|---|---|",
    ]
    lines += [f"| {t:.0f} | {m:.1f} |" for t, m in mem]
    values = [m for _, m in mem]
    lines += [
        "",
        f"Growth from the first sample after warm-up to the end: {values[-1] - values[1]:+.1f} MiB.",
        "",
        "## Plots",
        "",
        *[f"![{p}]({p})" for p in plots],
    ]
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m benchmarks")
    parser.add_argument("--out", default=str(HERE / "RESULTS.md"))
    args = parser.parse_args(argv)
    from .bench_sim import _machine

    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(HERE.parent / ".cache" / "jax"))
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [None]
    results, walls = {}, {}
    begin = time.perf_counter()
    # throughput: one host device per core, so that the batch can be sharded, and a GPU
    # where JAX has one; the other parts measure the CPU (a rover's one core, and the
    # peers' CPU libraries) even where JAX would otherwise put their arrays on a GPU
    flags = env.get("XLA_FLAGS", "")
    flag = f"--xla_force_host_platform_device_count={len(cores)}"
    sharded = dict(env, XLA_FLAGS=f"{flags} {flag}".strip())
    env["JAX_PLATFORMS"] = "cpu"
    # the one-core latency part (the rover's case) alone, then the parts that use every
    # core. (Beside a second step loop pinned to the other core, the paper's step took
    # 1.6-1.7 ms against 0.92-0.96 ms alone, stop 28, AMD EPYC host: the two cores of this
    # project's hosts do not time independently.) The memory part times nothing: it runs
    # on one core while the throughput part compiles its rows, and the throughput part
    # times them once it has finished (the marker file).
    results["latency"], walls["latency"] = _Part("latency", cores[0], env).result()
    marker = Path(tempfile.mkdtemp()) / "memory-done"
    memory = _Part("memory", cores[0], env)
    throughput = _Part("throughput", None, sharded, "--after", str(marker))
    try:
        results["memory"], walls["memory"] = memory.result()
    except BaseException:
        throughput.process.kill()  # it would wait for the marker for ever
        raise
    marker.touch()
    results["throughput"], walls["throughput"] = throughput.result()
    marker.unlink()
    marker.parent.rmdir()
    results["identification"], walls["identification"] = _Part("identification", None, env).result()
    walls["total"] = time.perf_counter() - begin
    out = Path(args.out)
    plots = _plots(results["latency"], results["throughput"], out.parent)
    text = "\n".join(_report(results, walls, plots, _machine())) + "\n"
    out.write_text(text)
    (out.parent / "RESULTS.json").write_text(json.dumps(results, indent=1))
    print(text)


if __name__ == "__main__":
    main()
