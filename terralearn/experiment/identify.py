"""Identification from a logged drive: the rover's pose measurements and the actions it
applied, replayed through the online learner (``terralearn identify``).

A rover that was driven by something else than terralearn (an operator, its own
controller) logs what it measured and what it applied. :func:`identify_log` runs the
learner's online step over that log in order, one control period per row, as it would
have run on board: the measurement of each period, and the action held over the period
before it as ``applied`` (:meth:`~terralearn.learn.Learner.step`), with the learned policy
never acting (``min_learning_time`` infinite; its actions are not applied to anything).
The learner's state after the last row holds the learned model, its intervals and
identifiability, and the control population's gains; saved with
:meth:`~terralearn.learn.OnlineLearner.save`, it is the file a rover warm-starts from.

The replay is one compiled loop (``jax.lax.fori_loop``) of the same step a rover calls,
over the log padded to a power of two with a traced row count, so logs of similar length
share one compilation. The gains of the saved control population were scored against the
scenario's track, which the log's driver may not have followed.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._io import LOG_COLUMNS, read_log
from ..learn import Learner, LearnerConfig, OnlineLearner
from ..scenario import Scenario

__all__ = ["LOG_COLUMNS", "identify_log", "read_log"]


@eqx.filter_jit
def _replay(online, key, measurements, held, times, count, periods=None):
    """The online step over the first ``count`` rows (a traced count: one compilation per
    padded length, not per log); the state after them and the estimates after each row
    (the rows past ``count`` repeat the last). ``periods``: each row's period [s]."""

    def body(state, k):
        def go(state):
            period = None if periods is None else periods[k]
            state, _, info = online.step(state, measurements[k], times[k], held[k], period)
            return state, info.estimates

        def stay(state):
            return state, online.learner.estimates(state[1])

        return jax.lax.cond(k < count, go, stay, state)

    start = online.init(key, measurements[0])
    return jax.lax.scan(body, start, jnp.arange(measurements.shape[0]))


def _padded(rows: int) -> int:
    """The rows a log of ``rows`` is padded to: a power of two, at least 256."""
    return max(256, 1 << (rows - 1).bit_length())


def identify_log(
    scenario: Scenario,
    measurements,
    applied,
    config: LearnerConfig | None = None,
    model=None,
    key=None,
    periods=None,
):
    """Replay ``measurements`` ``(T, 3)`` (``[x, y, psi]`` per control period of
    ``scenario.dt``; NaN where a reading is missing) and ``applied`` ``(T, 2)`` (``[phi,
    omega_w]`` held from row ``k`` to row ``k + 1``) through the online learner of
    ``config`` and ``model`` on ``scenario`` (its vehicle, slope and control period: what
    the rover knows; its friction values are not used). Returns ``(online, state,
    estimates)``: the :class:`~terralearn.learn.OnlineLearner`, its state after the last
    row (what :meth:`~terralearn.learn.OnlineLearner.save` writes) and the learner's
    :class:`~terralearn.learn.learner.Estimates` after each row, ``(T, D)`` per field
    (the last row's are the state's). ``periods`` ``(T,)``: the duration [s] of the period
    that ends at each row, by the rover's clock, where its loop did not keep ``dt``
    (:meth:`~terralearn.learn.OnlineLearner.step`; ``None``: every period ``dt``)."""
    measurements = np.asarray(measurements, np.float32)
    applied = np.asarray(applied, np.float32)
    if measurements.ndim != 2 or measurements.shape[1] != 3:
        raise ValueError(f"measurements: shape {measurements.shape}; must be (T, 3)")
    rows = measurements.shape[0]
    if applied.shape != (rows, 2):
        raise ValueError(f"applied: shape {applied.shape}; must be ({rows}, 2)")
    if rows < 2:
        raise ValueError(f"measurements: {rows} rows; need at least 2")
    config = dataclasses.replace(config or LearnerConfig(), min_learning_time=float("inf"))
    learner = Learner.for_scenario(scenario.traced_terrain(), config.traced(), model=model)
    online = OnlineLearner(learner=learner, scenario=scenario.traced_terrain())
    key = jax.random.key(0) if key is None else key
    # row k's step is told what was held since row k - 1; the first row has nothing before.
    # Padded (never stepped) to a length shared by logs of similar length
    size = _padded(rows)
    padded_z = np.full((size, 3), np.nan, np.float32)
    padded_z[:rows] = measurements
    held = np.full((size, 2), np.nan, np.float32)
    held[1:rows] = applied[:-1]
    times = np.arange(size, dtype=np.float32) * np.float32(scenario.dt)
    padded_periods = None
    if periods is not None:
        periods = np.asarray(periods, np.float32)
        if periods.shape != (rows,):
            raise ValueError(f"periods: shape {periods.shape}; must be ({rows},)")
        padded_periods = np.full(size, np.float32(scenario.dt), np.float32)
        padded_periods[:rows] = periods
    state, estimates = _replay(online, key, padded_z, held, times, jnp.int32(rows), padded_periods)
    return online, state, jax.tree.map(lambda x: x[:rows], estimates)
