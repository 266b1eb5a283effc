"""Tracking metrics of Eq. 13 over ``[T_c, T_f]``.

``J_r = int |r^{T/b}| dt`` and ``J_v = int |V_d - V . b1| dt`` (the paper's Eq. 13 writes
the speed error without an absolute value; integrated signed, over- and under-speed
would cancel, so terralearn integrates its absolute value), ``J_tot = J_r + J_v``. Both
use the true state, sampled once per control period (rectangle rule). ``T_f`` is the
time the lap target is reached (or the end of the run).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..tracks import Track, laps_completed
from .loop import Trace


class Metrics(eqx.Module):
    """Eq. 13 metrics of one run.

    Attributes
    ----------
    J_r : integrated absolute distance to the track over ``[T_c, T_f]`` [m s].
    J_v : integrated absolute speed error over ``[T_c, T_f]`` [m].
    J_tot : ``J_r + J_v``.
    laps : laps completed by ``T_f``.
    sim_time_s : ``T_f`` [s].
    completed : whether the lap target was reached within the run.
    """

    J_r: Float[Array, ""]
    J_v: Float[Array, ""]
    J_tot: Float[Array, ""]
    laps: Float[Array, ""]
    sim_time_s: Float[Array, ""]
    completed: Array


def compute_metrics(trace: Trace, dt, track: Track, t_c=0.0) -> Metrics:
    """Metrics from a :class:`~terralearn.experiment.loop.Trace` (jit/vmap-able)."""
    window = trace.active & (trace.time >= t_c)
    j_r = jnp.sum(jnp.where(window, jnp.abs(trace.distance), 0.0)) * dt
    j_v = jnp.sum(jnp.where(window, jnp.abs(trace.speed_error), 0.0)) * dt
    steps_active = jnp.sum(trace.active)
    t_f = steps_active * dt
    completed = steps_active < trace.active.shape[0]
    # distance travelled when the run ended: at the step that reached the target, else last
    final = trace.travelled[jnp.minimum(steps_active, trace.active.shape[0] - 1)]
    return Metrics(
        J_r=j_r,
        J_v=j_v,
        J_tot=j_r + j_v,
        laps=laps_completed(track, final),
        sim_time_s=t_f,
        completed=completed,
    )
