"""Tables 3-6 and Figures 4-8 of the paper, from a run directory's saved results.

Each statistic is the mean over seeds with a 95% confidence interval (Student t,
``mean +- t_{0.975, n-1} s / sqrt(n)``); the paper's own numbers stand beside it.
Nothing here runs a simulation: ``terralearn report DIR`` remakes everything from
``results/runs.json``, ``traces/*.parquet`` and ``manifest.json``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from scipy import stats

from .._io import atomic_write

CONTROLLERS = ("baseline", "ga", "nn")
NAMES = {"baseline": "Baseline", "ga": "Learner (GA)", "nn": "Neural network"}

#: The paper's Tables 3-6 (Section V), for the side-by-side column.
PAPER = {
    "table3": {
        "J_r": {"baseline": 648, "ga": 34, "nn": 78},
        "J_v": {"baseline": 1393, "ga": 44, "nn": 23},
        "J_tot": {"baseline": 2041, "ga": 78, "nn": 101},
        "J_tot_full": {"baseline": None, "ga": None, "nn": None},
    },
    "table4": {"compute_total_s": {"baseline": 348.7, "ga": 1244.1, "nn": 869}},
    "table5": {
        "step_ms_mean": {"baseline": 35, "ga": 330, "nn": 341},
        "step_ms_std": {"baseline": 15.4, "ga": 123, "nn": 26},
    },
    "table6": {
        "T_c_control": {"baseline": None, "ga": 217, "nn": 200},
        "T_c_dynamics": {"baseline": None, "ga": "40-130", "nn": None},
    },
}
TABLES = {
    "table3": (
        "Total tracking error over the laps (Eq. 13)",
        ("J_r", "J_v", "J_tot", "J_tot_full"),
    ),
    "table4": ("Total computation time over the laps [s]", ("compute_total_s",)),
    "table5": ("Computation per control step [ms]", ("step_ms_mean", "step_ms_std")),
    "table6": ("Convergence time [s]", ("T_c_control", "T_c_dynamics")),
}
UNITS = {
    "J_r": "m s",
    "J_v": "m",
    "J_tot": "",
    "J_tot_full": "",
    "compute_total_s": "s",
    "step_ms_mean": "ms",
    "step_ms_std": "ms",
    "T_c_control": "s",
    "T_c_dynamics": "s",
}


#: What a seed without a value means, per key (docs/learner.md section 8).
MISSING = {
    "T_c_control": "never converged",
    "T_c_dynamics": "never converged or nothing identifiable",
}


def interval(values) -> dict | None:
    """Mean and 95% confidence interval over the seeds that have a value (None where none
    has). ``n`` counts those seeds, ``of`` all seeds: a convergence time is missing (None or
    NaN) for a seed that never converged, and the table says so rather than average over
    the others as if they were all."""
    values = list(values)
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    if x.size == 0:
        return None
    mean = float(x.mean())
    counts = {"n": int(x.size), "of": len(values)}
    if x.size == 1:
        return {"mean": mean, "low": None, "high": None, **counts}
    half = float(stats.t.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return {"mean": mean, "low": mean - half, "high": mean + half, **counts}


def tables_from_runs(runs: list[dict]) -> dict:
    """Tables 3-6 from the per-run summaries (``results/runs.json``)."""
    out = {}
    for table, (title, keys) in TABLES.items():
        rows = {}
        for key in keys:
            row = {}
            for controller in CONTROLLERS:
                # J_tot_full: over [0, T_f]; the same as J_tot where T_c = 0
                values = [
                    r.get(key, r.get(key.removesuffix("_full")))
                    for r in runs
                    if r["controller"] == controller
                ]
                measured = interval(values) if values else None
                row[controller] = {"measured": measured, "paper": PAPER[table][key][controller]}
            rows[key] = row
        out[table] = {"title": title, "rows": rows}
    completed = {
        c: [bool(r["completed"]) for r in runs if r["controller"] == c] for c in CONTROLLERS
    }
    out["runs_completed"] = {c: f"{sum(v)}/{len(v)}" for c, v in completed.items()}
    return out


def _cell(stat, missing_means="without a value") -> str:
    if stat is None:
        return "n/a"
    mean = stat["mean"]
    text = f"{mean:.4g}"
    if stat["low"] is not None:
        text += f" [{stat['low']:.4g}, {stat['high']:.4g}]"
    missing = stat.get("of", stat["n"]) - stat["n"]
    if missing:  # e.g. seeds whose policy never converged
        text += f" ({stat['n']} of {stat['of']} seeds; {missing} {missing_means})"
    return text


def markdown_tables(tables: dict) -> list[str]:
    lines = []
    for number, table in enumerate(TABLES, start=3):
        block = tables[table]
        lines += [
            f"### Table {number}: {block['title']}",
            "",
            "| | "
            + " | ".join(f"{NAMES[c]} (measured)" for c in CONTROLLERS)
            + " | "
            + " | ".join(f"{NAMES[c]} (paper)" for c in CONTROLLERS)
            + " |",
            "|---" * (1 + 2 * len(CONTROLLERS)) + "|",
        ]
        for key, row in block["rows"].items():
            unit = f" [{UNITS[key]}]" if UNITS[key] else ""
            # a convergence time is missing where that seed never converged (for the
            # dynamics also where no coefficient is identifiable at the end)
            means = MISSING.get(key, "without a value")
            measured = " | ".join(_cell(row[c]["measured"], means) for c in CONTROLLERS)
            paper = " | ".join(
                "n/a" if row[c]["paper"] is None else str(row[c]["paper"]) for c in CONTROLLERS
            )
            lines.append(f"| {key}{unit} | {measured} | {paper} |")
        lines.append("")
    return lines


def _report_text(manifest: dict, runs: list[dict], tables: dict, figures: list[str]) -> str:
    config = manifest["config"]
    sc = config["scenario"]
    lines = [
        "# terralearn reproduce: the paper's experiment",
        "",
        f"Command: `{' '.join(manifest['command'])}`  ",
        f"Seeds: {len(manifest['seeds'])} ({manifest['seeds'][0]}..{manifest['seeds'][-1]}), "
        f"{config['run']['laps']} laps; slope {sc['slope_deg']:.1f} deg, mu_s {sc['mu_s']:g}, "
        f"mu_w {sc['mu_w']:g}  ",
        f"Machine: {manifest['machine']['cpu']}, {manifest['machine']['cores_usable']} cores, "
        f"jax {manifest['versions'].get('jax')} on {manifest['machine']['jax_backend']}  ",
        f"Started {manifest['start_time']}, wall time {manifest.get('wall_s', float('nan')):.0f} s",
        "",
        "Each cell: mean over seeds [95% confidence interval]. Runs that reached the lap "
        "target: "
        + ", ".join(f"{NAMES[c]} {v}" for c, v in tables["runs_completed"].items())
        + ". The learner's J is over [T_c, T_f] (the paper: after convergence; a seed whose "
        "policy never converges counts from 0, one that converges late counts little); "
        "J_tot_full is over [0, T_f] for all. The baseline's and the network's J are over "
        "[0, T_f] (the network was trained beforehand, in the "
        "simulator). Compute per step is measured in online mode (one call per control "
        "period, estimator included, after compilation), in this command's process, which "
        f"saw {manifest['machine']['cores_usable']} cores: a control process pinned to one "
        "core ran the learner's step faster on this project's hosts (`python -m "
        "benchmarks.affinity`, docs/learner.md section 12); the paper's is MATLAB on a Dell "
        "Xeon desktop. The network's convergence time is the simulated time of its "
        "exploration; its training wall time is in `results/runs.json` (`train_wall_s`).",
        "",
        *markdown_tables(tables),
        f"## The learned model (GA, seed {manifest['seeds'][0]}, end of the run)",
        "",
        "```",
        next((r["equations"] for r in runs if r["controller"] == "ga"), "(no learner run)"),
        "```",
        "",
        "## Figures",
        "",
    ]
    lines += [f"![{name}](figures/{name})" for name in figures]
    return "\n".join(lines) + "\n"


def make_report(run_dir: str | Path) -> dict:
    """(Re)make ``tables.json``, ``report.md`` and ``figures/`` in ``run_dir`` from its
    saved results; returns the tables. Each file is written atomically."""
    from .figures import make_figures

    run_dir = Path(run_dir)
    manifest = json.loads((run_dir / "manifest.json").read_text())
    runs = json.loads((run_dir / "results" / "runs.json").read_text())
    tables = tables_from_runs(runs)
    (run_dir / "figures").mkdir(exist_ok=True)
    figures = make_figures(run_dir, manifest)
    atomic_write(run_dir / "tables.json", (json.dumps(tables, indent=2) + "\n").encode())
    atomic_write(run_dir / "report.md", _report_text(manifest, runs, tables, figures).encode())
    return tables
