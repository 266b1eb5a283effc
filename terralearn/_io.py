"""File input and output without JAX: atomic writes (a temporary file beside the target,
then a rename) and the drive logs that ``terralearn identify`` reads (checked before the
command pays JAX's import)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np


def atomic_write(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old file or the new one, never
    a half-written one (an interrupted write leaves no temporary file behind). The file
    gets the permissions a plain ``open`` would give it (``mkstemp``'s are owner-only), or
    keeps those of the file it replaces."""
    path = Path(path)
    try:
        mode = path.stat().st_mode & 0o777
    except FileNotFoundError:
        mask = os.umask(0o022)  # read it (the only way), then put it back
        os.umask(mask)
        mode = 0o666 & ~mask
    handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(handle, "wb") as f:
            f.write(data)
            os.fchmod(f.fileno(), mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def unwritable(folder: str | Path) -> str | None:
    """Why ``folder`` takes no new file, or ``None`` where it does: tried with a temporary
    file, created and removed, as a write will begin (the permission bits alone say yes to
    root everywhere, ``/proc`` included)."""
    folder = Path(folder)
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        return "not a writable folder"
    try:
        handle, probe = tempfile.mkstemp(dir=folder, prefix=".terralearn-probe-")
        os.close(handle)
        os.unlink(probe)
    except OSError as error:
        return error.strerror or type(error).__name__
    return None


def checked_header(path, header, file_format: str, version, what: str) -> dict:
    """``header`` (a saved file's decoded JSON header) if it names ``file_format`` at
    ``version`` (an int, or a tuple of the versions read); otherwise ``ValueError`` naming
    the file as not a ``what``."""
    if not isinstance(header, dict) or header.get("format") != file_format:
        raise ValueError(f"{path}: not a {what}")
    versions = version if isinstance(version, tuple) else (version,)
    if header.get("version") not in versions:
        raise ValueError(f"{path}: unsupported {what} version {header.get('version')}")
    return header


#: the columns a log must have: measured pose and applied action per control period (the
#: names of ``terralearn run --trace`` and ``reproduce``'s ``traces/``)
LOG_COLUMNS = ("x_meas", "y_meas", "psi_meas", "steer", "wheel_rate")


def read_log(path):
    """``(measurements (T, 3), applied (T, 2), times (T,) or None)`` from a Parquet log with
    :data:`LOG_COLUMNS` (and optionally ``time`` [s]). ``ValueError`` naming what is
    missing or not numeric."""
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as error:  # pyarrow raises several types for a file that is not Parquet
        raise ValueError(f"not a Parquet file ({type(error).__name__})") from None
    missing = [c for c in LOG_COLUMNS if c not in table.column_names]
    if missing:
        raise ValueError(f"no column {', '.join(missing)} (needs {', '.join(LOG_COLUMNS)})")
    columns = {}
    for name in (*LOG_COLUMNS, "time"):
        if name not in table.column_names:
            continue
        try:
            columns[name] = np.asarray(table.column(name).to_numpy(zero_copy_only=False), float)
        except (TypeError, ValueError):
            raise ValueError(f"column {name}: not numeric") from None
    measurements = np.stack([columns[c] for c in LOG_COLUMNS[:3]], axis=1)
    applied = np.stack([columns[c] for c in LOG_COLUMNS[3:]], axis=1)
    return measurements, applied, columns.get("time")


#: the most control periods one gap of a log may span (a longer one is more likely a
#: wrong time than a pause; split such a log where the rover stopped)
MAX_GAP_PERIODS = 1000


def _grid_index(times, dt, tolerance):
    """Each row's control period, counted from row 0: row ``i`` lies
    ``round((t_i - t_{i-1}) / dt)`` periods after row ``i - 1``, within ``tolerance``
    periods of a whole number (so a clock that drifts from period to period, as a real
    loop's does, stays on its own grid); ``times`` finite. ``ValueError`` as
    :func:`log_on_grid`."""
    gaps = np.diff(times) / dt
    steps = np.rint(gaps).astype(np.int64)
    off = np.flatnonzero(np.abs(gaps - steps) > tolerance)
    if off.size:
        i = off[0] + 1
        raise ValueError(
            f"row {i}: time {times[i]:g} s is {abs(gaps[i - 1] - steps[i - 1]):.2f} periods off"
            f" the {dt:g} s control period grid of row {i - 1} (at most {tolerance:g})"
        )
    back = np.flatnonzero(steps < 1)
    if back.size:
        i = back[0] + 1
        raise ValueError(
            f"row {i}: time {times[i]:g} s is not a control period after row {i - 1}'s"
            f" {times[i - 1]:g} s"
        )
    long = np.flatnonzero(steps > MAX_GAP_PERIODS)
    if long.size:
        i = long[0] + 1
        raise ValueError(
            f"row {i}: time {times[i]:g} s is {steps[i - 1]} control periods after row"
            f" {i - 1} (at most {MAX_GAP_PERIODS}; split the log there)"
        )
    return np.concatenate([[0], np.cumsum(steps)])


def log_on_grid(measurements, applied, times, dt, tolerance=0.25, exact=1e-6):
    """The log's rows placed on the control period grid: each row
    ``round((t_i - t_{i-1}) / dt)`` periods after the row before it, within ``tolerance``
    periods of a whole number. A period that no row falls on (a dropped row) gets a missing
    measurement (NaN) and the action of the row before it, which the actuators held until
    the next command.

    Returns ``(measurements (N, 3), applied (N, 2), filled (N,) bool, durations)`` with
    ``N`` the periods from the first row to the last; ``durations`` (N,) is each period's
    length [s] by the log's clock (``t_k - t_{k-1}`` where grid period ``k`` and the one
    before it are both rows of the log, ``dt`` where either is missing: that transition is
    no evidence anyway), or ``None`` where every one is within ``exact`` (relative) of
    ``dt``: a log on the exact grid. ``ValueError`` naming the first row that is not
    finite, off the grid, not a period after the row before it, or after a gap of more
    than :data:`MAX_GAP_PERIODS`, or the time column's step where its median is not
    ``dt`` (within ``tolerance``: most likely a log of another control period)."""
    times = np.asarray(times, float)
    bad = np.flatnonzero(~np.isfinite(times))
    if bad.size:
        raise ValueError(f"row {bad[0]}: time is not finite")
    step = float(np.median(np.diff(times)))
    if not abs(step - dt) <= tolerance * dt:
        raise ValueError(
            f"its time column steps by {step:g} s, the control period is {dt:g} s"
            " (the scenario's dt)"
        )
    index = _grid_index(times, dt, tolerance)
    n = int(index[-1]) + 1
    grid_z = np.full((n, 3), np.nan)
    grid_z[index] = measurements
    # each period's action: that of the last row at or before it (held)
    last_row = np.searchsorted(index, np.arange(n), side="right") - 1
    filled = np.ones(n, bool)
    filled[index] = False
    durations = np.full(n, float(dt))
    consecutive = np.flatnonzero(np.diff(index) == 1) + 1
    durations[index[consecutive]] = times[consecutive] - times[consecutive - 1]
    if np.all(np.abs(durations - dt) <= exact * dt):
        durations = None
    return grid_z, np.asarray(applied, float)[last_row], filled, durations
