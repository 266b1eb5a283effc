"""One run of an experiment: closed loop plus metrics, jitted; and the baseline run."""

from __future__ import annotations

import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp

from ..control import BaselineParams, baseline_policy
from ..scenario import Scenario
from .loop import PolicyController, Trace, closed_loop
from .metrics import Metrics, compute_metrics


class RunResult(eqx.Module):
    """A run's trace, its Eq. 13 metrics, and the controller's and the estimator's final
    states (after the last recorded step, at ``max(trace.time)``: with the controller's, the
    state :meth:`~terralearn.learn.OnlineLearner.save` writes, see
    :func:`~terralearn.experiment.learner_run.save_final_state`)."""

    trace: Trace
    metrics: Metrics
    controller_state: object = None
    estimator_state: object = None


# a run's step count and index are int32 in the compiled loop
MAX_STEPS = 2**31 - 1


def _budget(scenario: Scenario, laps: int, time_factor: float) -> int:
    nominal = laps * float(scenario.track.length) / float(scenario.desired_speed)
    return int(math.ceil(time_factor * nominal / float(scenario.dt)))


def default_steps(scenario: Scenario, laps: int, time_factor: float = 4.0) -> int:
    """Step budget for ``laps`` laps: ``time_factor`` times the time the laps take at the
    desired speed (the run stops counting once the laps are done). ``ValueError`` where it
    exceeds :data:`MAX_STEPS` (:func:`max_laps`)."""
    steps = _budget(scenario, laps, time_factor)
    if steps > MAX_STEPS:
        raise ValueError(
            f"laps: {laps} laps need {steps} control periods, more than a run's int32 step "
            f"count holds (at most {max_laps(scenario, time_factor)} laps of this track)"
        )
    return steps


def max_laps(scenario: Scenario, time_factor: float = 4.0) -> int:
    """The most laps whose :func:`default_steps` budget fits :data:`MAX_STEPS`."""
    per_lap = time_factor * float(scenario.track.length) / float(scenario.desired_speed)
    laps = int(MAX_STEPS * float(scenario.dt) / per_lap) + 2  # then down past the rounding
    while laps > 1 and _budget(scenario, laps, time_factor) > MAX_STEPS:
        laps -= 1
    return laps


@eqx.filter_jit
def simulate(scenario: Scenario, controller, key, laps, steps: int, t_c=0.0) -> RunResult:
    """Closed loop and Eq. 13 metrics; ``steps`` is static, everything else traced."""
    return run_result(scenario, *closed_loop(scenario, controller, key, laps, steps), t_c)


def run_result(scenario: Scenario, trace: Trace, final, estimator, t_c=0.0) -> RunResult:
    """A run's :class:`RunResult` from its trace and final controller and estimator
    states (:func:`simulate`'s, and each run's of a sweep's queue)."""
    metrics = compute_metrics(trace, scenario.dt, scenario.track, t_c)
    return RunResult(
        trace=trace, metrics=metrics, controller_state=final, estimator_state=estimator
    )


def summary(controller: str, seed: int, laps: int, metrics: Metrics, wall_s: float) -> dict:
    """The JSON keys every ``terralearn run`` reports."""
    return {
        "controller": controller,
        "seed": seed,
        "laps": int(metrics.laps),
        "laps_target": laps,
        "completed": bool(metrics.completed),
        "sim_time_s": float(metrics.sim_time_s),
        "J_r": float(metrics.J_r),
        "J_v": float(metrics.J_v),
        "J_tot": float(metrics.J_tot),
        "wall_s": wall_s,
    }


def timed_simulate(scenario: Scenario, controller, seed: int, laps: int):
    """:func:`simulate` for ``laps`` laps; returns the result and the wall time after
    compilation [s] (compiled ahead of time, so the run is not repeated)."""
    steps = default_steps(scenario, laps)
    key = jax.random.key(seed)
    laps_arr = jnp.asarray(float(laps))
    compiled = simulate.lower(scenario, controller, key, laps_arr, steps).compile()
    start = time.perf_counter()
    result = jax.block_until_ready(compiled(scenario, controller, key, laps_arr, steps))
    return result, time.perf_counter() - start


def baseline_controller(params: BaselineParams | None = None) -> PolicyController:
    return PolicyController(baseline_policy, params or BaselineParams(), controller_id=0)


def run_baseline(
    scenario: Scenario, seed: int, laps: int, params: BaselineParams | None = None
) -> tuple[RunResult, float]:
    """A baseline run; returns the result and the wall time after compilation [s]. The
    terrain's values are traced (:meth:`Scenario.traced_terrain`): a run on another terrain
    reuses the compiled loop."""
    return timed_simulate(scenario.traced_terrain(), baseline_controller(params), seed, laps)
