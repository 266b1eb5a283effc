"""Figures 4-8 of the paper from saved traces (matplotlib, PNG)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from .._io import atomic_write

CONTROLLERS = ("baseline", "ga", "nn")
LABELS = {"baseline": "baseline", "ga": "learner (GA)", "nn": "neural network"}
COLOURS = {"baseline": "tab:gray", "ga": "tab:blue", "nn": "tab:orange"}


def _save(figure, path: Path) -> None:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    atomic_write(path, buffer.getvalue())


def _load(run_dir: Path, seed: int) -> dict:
    traces = {}
    for c in CONTROLLERS:
        path = run_dir / "traces" / f"{c}.parquet"
        if path.exists():
            table = pq.read_table(path, filters=[("seed", "=", seed)])
            traces[c] = {name: table.column(name).to_numpy() for name in table.column_names}
    return traces


def make_figures(run_dir: Path, manifest: dict) -> list[str]:
    """Write Figures 4-8 for the first seed into ``run_dir/figures``; returns the names."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seed = manifest["seeds"][0]
    traces = _load(run_dir, seed)
    folder = run_dir / "figures"
    names = []

    def finish(figure, name):
        _save(figure, folder / name)
        plt.close(figure)
        names.append(name)

    # Figure 4: trajectories over the track
    figure, ax = plt.subplots(figsize=(7, 4))
    any_trace = next(iter(traces.values()))
    order = np.argsort(np.arctan2(any_trace["y_ref"], any_trace["x_ref"]))
    ax.plot(any_trace["x_ref"][order], any_trace["y_ref"][order], "k--", lw=1, label="track")
    for c, t in traces.items():
        ax.plot(t["x"], t["y"], color=COLOURS[c], lw=0.8, label=LABELS[c])
    ax.set(
        xlabel="x [m] (plane frame)", ylabel="y [m]", title=f"Figure 4: trajectories, seed {seed}"
    )
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    finish(figure, "fig4_trajectories.png")

    # Figures 5-7: time histories
    for name, column, ylabel, title in (
        (
            "fig5_distance_error.png",
            "distance",
            "distance to the track [m]",
            "Figure 5: distance error",
        ),
        ("fig6_speed_error.png", "speed_error", "V_d - V.b1 [m/s]", "Figure 6: speed error"),
        (
            "fig7_compute_per_step.png",
            "step_compute_ms",
            "compute per step [ms]",
            "Figure 7: compute per control step (online)",
        ),
    ):
        figure, ax = plt.subplots(figsize=(8, 3.5))
        for c, t in traces.items():
            ax.plot(t["time"], t[column], color=COLOURS[c], lw=0.6, label=LABELS[c])
        ax.set(xlabel="time [s]", ylabel=ylabel, title=f"{title}, seed {seed}")
        if column == "step_compute_ms":
            ax.set_yscale("log")
        ax.legend(fontsize=8)
        finish(figure, name)

    # Figure 8: learned coefficients with 95% intervals against the truth
    if "ga" in traces:
        t = traces["ga"]
        truth = manifest["config"]["scenario"]
        coefficients = [c[: -len("_hat")] for c in t if c.endswith("_hat")]
        figure, axes = plt.subplots(
            len(coefficients), 1, figsize=(8, 2.6 * len(coefficients)), sharex=True
        )
        for ax, name in zip(np.atleast_1d(axes), coefficients, strict=True):
            ax.fill_between(
                t["time"], t[f"{name}_low"], t[f"{name}_high"], alpha=0.3, label="95% interval"
            )
            ax.plot(t["time"], t[f"{name}_hat"], lw=0.8, label="best estimate")
            if name in truth:
                ax.axhline(truth[name], color="k", ls="--", lw=1, label="true value")
                ax.set_ylim(0, 3 * truth[name] if truth[name] > 0 else None)
            ax.set(ylabel=name)
            ax.legend(fontsize=8, loc="upper right")
        np.atleast_1d(axes)[-1].set_xlabel("time [s]")
        np.atleast_1d(axes)[0].set_title(f"Figure 8: learned coefficients, seed {seed}")
        finish(figure, "fig8_coefficients.png")
    return names
