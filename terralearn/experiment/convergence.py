"""Convergence times, defined automatically (the paper leaves them to "user intuition").

* Dynamics: the earliest time after which every coefficient that is identifiable at the
  end of the run stays within ``tolerance`` (5%) of its reference value (the true value
  in simulation, else the final estimate). NaN when no coefficient is identifiable.
* Control: the earliest time after which the learned policy acts at every step and the
  true distance to the track stays within ``band`` (default 0.05 m, about 4 times the
  baseline's mean distance on the paper scenario). NaN when that never happens.
"""

from __future__ import annotations

import numpy as np


def _settle_time(times: np.ndarray, bad: np.ndarray) -> float:
    """Time of the first step after the last ``bad`` step (NaN if the last step is bad)."""
    if bad.size == 0 or bad[-1]:
        return float("nan")
    idx = np.flatnonzero(bad)
    return float(times[0] if idx.size == 0 else times[idx[-1] + 1])


def dynamics_convergence_time(times, values, identifiable_final, reference=None, tolerance=0.05):
    """``values`` ``(T, D)`` estimates over time; ``reference`` ``(D,)`` (default: final)."""
    values = np.asarray(values, float)
    reference = values[-1] if reference is None else np.asarray(reference, float)
    chosen = np.flatnonzero(np.asarray(identifiable_final, bool))
    if chosen.size == 0:
        return float("nan")
    scale = np.maximum(np.abs(reference[chosen]), 1e-12)
    rel = np.abs(values[:, chosen] - reference[chosen]) / scale
    return _settle_time(np.asarray(times, float), np.any(~(rel <= tolerance), axis=1))


def control_convergence_time(times, acted, distance, band=0.05):
    """Settle time of "learned policy acts and ``|distance| <= band``"."""
    acted = np.asarray(acted)
    bad = (acted != 1) | ~(np.abs(np.asarray(distance, float)) <= band)
    return _settle_time(np.asarray(times, float), bad)


def settle_time_masked(times, bad, active):
    """:func:`_settle_time` of the ``active`` steps, on fixed-length arrays (jit/vmap-able:
    a trace's steps past the run's end are inactive): the time of the first active step
    after the last bad active step; NaN if the last active step is bad or none is active.
    The active steps are a prefix, as in a :class:`~terralearn.experiment.loop.Trace`."""
    import jax.numpy as jnp

    n = jnp.sum(active)
    index = jnp.arange(times.shape[0])
    last_bad = jnp.max(jnp.where(bad & active, index, -1))
    settled = jnp.where(
        last_bad < 0, times[0], times[jnp.minimum(last_bad + 1, times.shape[0] - 1)]
    )
    return jnp.where((n == 0) | (last_bad == n - 1), jnp.nan, settled)
