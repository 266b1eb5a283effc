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

The replay is one ``jax.lax.scan`` of the same step a rover calls (the same numbers as
calling it once per row from Python), so a long log costs one compilation and seconds.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp

from .._io import LOG_COLUMNS, read_log
from ..learn import Learner, LearnerConfig, OnlineLearner
from ..scenario import Scenario

__all__ = ["LOG_COLUMNS", "identify_log", "read_log"]


def identify_log(
    scenario: Scenario,
    measurements,
    applied,
    config: LearnerConfig | None = None,
    model=None,
    key=None,
):
    """Replay ``measurements`` ``(T, 3)`` (``[x, y, psi]`` per control period of
    ``scenario.dt``; NaN where a reading is missing) and ``applied`` ``(T, 2)`` (``[phi,
    omega_w]`` held from row ``k`` to row ``k + 1``) through the online learner of
    ``config`` and ``model`` on ``scenario`` (its vehicle, slope and control period: what
    the rover knows; its friction values are not used). Returns ``(online, state, info)``:
    the :class:`~terralearn.learn.OnlineLearner`, its state after the last row and the
    last step's :class:`~terralearn.learn.learner.LearnerInfo`."""
    measurements = jnp.asarray(measurements, jnp.float32)
    applied = jnp.asarray(applied, jnp.float32)
    if measurements.ndim != 2 or measurements.shape[1] != 3:
        raise ValueError(f"measurements: shape {measurements.shape}; must be (T, 3)")
    if applied.shape != (measurements.shape[0], 2):
        raise ValueError(f"applied: shape {applied.shape}; must be ({measurements.shape[0]}, 2)")
    if measurements.shape[0] < 2:
        raise ValueError(f"measurements: {measurements.shape[0]} rows; need at least 2")
    config = dataclasses.replace(config or LearnerConfig(), min_learning_time=float("inf"))
    learner = Learner.for_scenario(scenario.traced_terrain(), config.traced(), model=model)
    online = OnlineLearner(learner=learner, scenario=scenario.traced_terrain())
    key = jax.random.key(0) if key is None else key
    dt = jnp.float32(scenario.dt)
    # row k's step is told what was held since row k - 1; the first row has nothing before
    held = jnp.concatenate([jnp.full((1, 2), jnp.nan, jnp.float32), applied[:-1]])
    times = jnp.arange(measurements.shape[0], dtype=jnp.float32) * dt

    @eqx.filter_jit
    def replay(online, key, measurements, held, times):
        def body(state, row):
            z, a, t = row
            state, _, info = online.step(state, z, t, a)
            return state, info

        start = online.init(key, measurements[0])
        state, infos = jax.lax.scan(body, start, (measurements, held, times))
        return state, jax.tree.map(lambda x: x[-1], infos)

    state, info = replay(online, key, measurements, held, times)
    return online, state, info
