"""A run's per-step trace as a table (Parquet: ``terralearn reproduce``'s ``traces/`` and
``terralearn run --trace``)."""

from __future__ import annotations

import io

import jax
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .._io import atomic_write


def trace_table(controller: str, seed: int, result, step_times=None, learner=None) -> pa.Table:
    """One row per control step counted in the metrics (``active``) of a single run's
    :class:`~terralearn.experiment.run.RunResult`: time, true / estimated / measured state,
    reference, action, distance and speed error, who acted, the distance travelled, the
    online compute per step [ms] (``step_times`` [s]; NaN where not timed) and, for the
    learner, each coefficient's estimate, 95% interval and identifiability, the acting gain
    matrix ``K_rc`` and the compare and stall rules' inputs (``docs/reproduce.md``)."""
    trace = result.trace
    n = int(np.sum(np.asarray(trace.active)))
    column = {
        "controller": [controller] * n,
        "seed": np.full(n, seed, np.int32),
        "step": np.arange(n, dtype=np.int32),
        "time": np.asarray(trace.time[:n]),
    }
    for i, name in enumerate(("x", "y", "vx", "vy", "psi", "omega")):
        column[name] = np.asarray(trace.truth[:n, i])
        column[f"{name}_est"] = np.asarray(trace.estimate[:n, i])
    for i, name in enumerate(("x_meas", "y_meas", "psi_meas")):
        column[name] = np.asarray(trace.measurement[:n, i])
    column["x_ref"] = np.asarray(trace.reference[:n, 0])
    column["y_ref"] = np.asarray(trace.reference[:n, 1])
    column["steer"] = np.asarray(trace.action[:n, 0])
    column["wheel_rate"] = np.asarray(trace.action[:n, 1])
    column["distance"] = np.asarray(trace.distance[:n])
    column["speed_error"] = np.asarray(trace.speed_error[:n])
    column["acted"] = np.asarray(trace.acted[:n], np.int32)
    column["travelled"] = np.asarray(trace.travelled[:n])
    if step_times is None:
        step_times = np.full(n, np.nan)
    column["step_compute_ms"] = np.asarray(step_times[:n]) * 1e3
    if learner is not None:
        est = trace.controller.estimates
        for i, name in enumerate(learner.model.names):
            column[f"{name}_hat"] = np.asarray(est.value[:n, i])
            column[f"{name}_low"] = np.asarray(est.low[:n, i])
            column[f"{name}_high"] = np.asarray(est.high[:n, i])
            column[f"{name}_identifiable"] = np.asarray(est.identifiable[:n, i])
        gains = np.asarray(jax.vmap(learner.policy.gains)(trace.controller.acting_gains[:n]))
        for r in range(gains.shape[1]):
            for c in range(gains.shape[2]):
                column[f"K_{r}{c}"] = gains[:, r, c]
        # who the compare rule of docs/learner.md section 6 favoured, and why
        column["tracking_learned_pred"] = np.asarray(trace.controller.learned_tracking[:n])
        column["tracking_baseline_pred"] = np.asarray(trace.controller.baseline_tracking[:n])
        # the stall fallback of the same section holds the baseline in control
        column["stalled"] = np.asarray(trace.controller.stalled[:n])
        # probing (an option, docs/learner.md section 16): a probe holds the baseline in
        # control; the located evidence started again on other ground
        column["probing"] = np.asarray(trace.controller.probing[:n])
        column["ground_changed"] = np.asarray(trace.controller.ground_changed[:n])
    return pa.table(column)


def write_parquet(path, table: pa.Table) -> None:
    """``table`` to ``path`` as Parquet, atomically (the old file or the new one, never half)."""
    buffer = io.BytesIO()
    pq.write_table(table, buffer)
    atomic_write(path, buffer.getvalue())
