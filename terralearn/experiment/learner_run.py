"""A learner run: batch closed loop for the results, then the same learner replayed in
online mode (one Python call per control period) to measure its compute per step."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

from ..learn import Learner, LearnerConfig, OnlineLearner
from ..scenario import Scenario
from .convergence import control_convergence_time, dynamics_convergence_time, settle_time_masked
from .metrics import compute_metrics
from .run import summary, timed_simulate


def online_step_timer(controller, scenario: Scenario):
    """``timer(key, measurements[, periods, clock]) -> (times, actions)``:
    :func:`online_step_times` for one
    controller, with its step compiled once for all the runs it times (a new
    ``compiled_step()`` per run would trace, lower and load the whole step again: seconds
    per seed in ``terralearn reproduce``)."""
    online = OnlineLearner(learner=controller, scenario=scenario)
    step = online.compiled_step()  # what a rover calls: the controller compiled as constants
    init = jax.jit(lambda key, measurement: online.init(key, measurement))
    dt = float(scenario.dt)

    def timer(key, measurements, periods=None, clock=None):
        """``(times, actions)`` over ``measurements``; ``periods`` and ``clock`` [s]: each
        step's period and time, where the run's periods varied (default: ``dt``, ``k dt``)."""
        state = init(key, measurements[0])
        told = None if periods is None else np.float32(dt)  # the signature the steps take
        # compile (init's state has the types a step returns, so one signature; the second
        # warm-up call checks that nothing is left to compile before anything is timed)
        # (the time goes in as a NumPy float32, as a rover's clock reading would: cheaper
        # to pass than a new jax array each period)
        warm, _, _ = step(state, measurements[0], np.float32(0.0), None, told)
        jax.block_until_ready(step(warm, measurements[0], np.float32(0.2), None, told))
        times, actions = [], []
        for k, z in enumerate(measurements):
            now = np.float32(k * dt if clock is None else clock[k])
            period = None if periods is None else np.float32(periods[k])
            start = time.perf_counter()
            state, action, _ = step(state, z, now, None, period)
            action = jax.block_until_ready(action)
            times.append(time.perf_counter() - start)
            actions.append(np.asarray(action))
        return np.asarray(times), np.asarray(actions)

    return timer


def online_step_times(controller, scenario: Scenario, key, measurements) -> np.ndarray:
    """Wall time [s] of each online ``step`` (after compilation) over ``measurements``,
    and the actions, for comparison with the batch run. ``controller`` is any closed-loop
    controller (the learner, the baseline, the network); the step includes the
    estimator and the observation, as on a rover."""
    return online_step_timer(controller, scenario)(key, measurements)


def run_learner(
    scenario: Scenario,
    seed: int,
    laps: int,
    config: LearnerConfig | None = None,
    time_online=True,
    model=None,
    knowledge=None,
    evidence: bool = False,
) -> dict:
    """Run the GA learner on ``scenario``; returns the summary (see ``terralearn run``),
    plus ``"result"`` (the batch :class:`RunResult`) and ``"learner"``. ``model`` is the
    dynamics model structure (default :class:`~terralearn.learn.FrictionModel`).
    ``knowledge``: a learner state of an earlier drive to start from
    (:meth:`Learner.warm_started`, with ``evidence``; :func:`load_knowledge` reads one
    from a file).

    The terrain's values and the learner's float settings are traced
    (:meth:`Scenario.traced_terrain`, :meth:`LearnerConfig.traced`): a run on another
    terrain, or with another threshold or rate, reuses the compiled loop."""
    config = (config or LearnerConfig()).traced()
    traced = scenario.traced_terrain()
    learner = Learner.for_scenario(traced, config, model=model)
    if knowledge is not None:
        learner = learner.warm_started(knowledge, evidence)
    result, wall = timed_simulate(traced, learner, seed, laps)
    # the convergence times against the true values as given, not their float32 roundings
    out = learner_summary(learner, scenario, result, seed, laps, wall)
    if time_online:
        out.update(learner_online_summary(learner, traced, result, seed))
    out["result"] = result
    out["learner"] = learner
    return out


def save_final_state(path, learner: Learner, scenario: Scenario, result, metadata=None) -> float:
    """Write the end of a batch run (the estimator's and the learner's final states) to
    ``path`` as :meth:`OnlineLearner.save` does: the file a rover's
    :meth:`OnlineLearner.warm_started` or :meth:`OnlineLearner.restore` reads, and
    :func:`load_knowledge`. Returns the time of the state [s] (the last recorded step's)."""
    time = float(np.max(np.asarray(result.trace.time)))
    state = (result.estimator_state, result.controller_state)
    OnlineLearner(learner=learner, scenario=scenario).save(path, state, time, metadata)
    return time


def load_knowledge(path, scenario: Scenario, config: LearnerConfig | None = None, model=None):
    """The learner state saved in ``path`` (by :func:`save_final_state` or a rover's
    :meth:`OnlineLearner.save`), for :func:`run_learner`'s ``knowledge``; ``ValueError``
    naming the file where it is not a state of the learner that ``config`` and ``model``
    make (:func:`terralearn.learn.checkpoint.load`)."""
    learner = Learner.for_scenario(scenario, config or LearnerConfig(), model=model)
    state, _ = OnlineLearner(learner=learner, scenario=scenario).restore(path)
    return state[1]


def true_coefficients(terrain, names):
    """The terrain's true values of a model's coefficients, by the model's parameter names
    (``Terrain.value``: ``mu_s``, ``mu_w``, ``c_s``, ``c_w``), or ``None`` where a name is
    not one of the terrain's (a user's model structure: then convergence is measured
    against the final estimates)."""
    known = getattr(terrain, "COEFFICIENTS", ())
    if not all(name in known for name in names):
        return None
    return [terrain.value(name) for name in names]


def learner_summary(
    learner: Learner, scenario: Scenario, result, seed: int, laps: int, wall: float
) -> dict:
    """The ``terralearn run --controller ga`` keys of one (unbatched) learner result."""
    trace = result.trace
    n = int(np.sum(np.asarray(trace.active)))
    info = trace.controller
    times = np.asarray(trace.time[:n])
    est = info.estimates
    values = np.asarray(est.value[:n])
    identifiable = np.asarray(est.identifiable[n - 1])
    truth = true_coefficients(scenario.terrain, learner.model.names)
    if truth is not None:
        truth = np.array([float(v) for v in truth])
    t_dyn = dynamics_convergence_time(times, values, identifiable, truth)
    t_ctrl = control_convergence_time(
        times, np.asarray(trace.acted[:n]), np.asarray(trace.distance[:n])
    )
    acted = np.asarray(trace.acted[:n])
    switch = np.flatnonzero(acted == 1)
    t_c = t_ctrl if np.isfinite(t_ctrl) else 0.0
    metrics = compute_metrics(trace, scenario.dt, scenario.track, t_c)
    full = compute_metrics(trace, scenario.dt, scenario.track, 0.0)
    out = summary("ga", seed, laps, metrics, wall)
    out.update(
        T_c=t_c, J_r_full=float(full.J_r), J_v_full=float(full.J_v), J_tot_full=float(full.J_tot)
    )
    low, high = np.asarray(est.low[n - 1]), np.asarray(est.high[n - 1])
    for i, name in enumerate(learner.model.names):
        out[f"{name}_hat"] = float(values[-1, i])
        out[f"{name}_ci"] = [float(low[i]), float(high[i])]
        out[f"{name}_identifiable"] = bool(identifiable[i])
    out["T_c_dynamics"] = t_dyn
    out["T_c_control"] = t_ctrl
    out["switch_time_s"] = float(times[switch[0]]) if switch.size else float("nan")
    out["switches"] = int(np.sum(np.diff(acted) != 0))
    out["learned_fraction"] = float(np.mean(acted == 1))
    gains = np.asarray(info.acting_gains[n - 1])
    out["K"] = np.asarray(learner.policy.gains(gains)).tolist()
    out["equations"] = learner.model_equations(result.controller_state)
    return out


def learner_online_summary(
    learner: Learner, scenario: Scenario, result, seed: int, timer=None
) -> dict:
    """Online step times and online/batch agreement of a learner run (``timer``: an
    :func:`online_step_timer` of this learner and scenario, reused over runs)."""
    trace = result.trace
    n = int(np.sum(np.asarray(trace.active)))
    timer = timer or online_step_timer(learner, scenario)
    told = {}
    if scenario.jittered:  # the rover's clock, as the batch run was told it
        told = {"periods": np.asarray(trace.period), "clock": np.asarray(trace.time)}
    step_times, actions = timer(jax.random.key(seed), trace.measurement[: n + 1], **told)
    # agreement to float rounding; a GA tie-break can amplify it later (docs/learner.md)
    diff = np.abs(actions - np.asarray(trace.action[: n + 1])).max(axis=1)
    return {
        "step_ms_p50": float(np.median(step_times) * 1e3),
        "step_ms_p99": float(np.percentile(step_times, 99) * 1e3),
        # an online learner estimates its state from the readings: told the true state
        # (``Scenario.known_state``), the batch run is not what a rover would compute
        "online_batch_steps_agreeing": None
        if scenario.known_state
        else (int(np.argmax(diff > 1e-4)) if np.any(diff > 1e-4) else n + 1),
        "step_times_s": step_times,
    }


def learner_result(scenario: Scenario, learner: Learner, result, band=0.05, tolerance=0.05):
    """A learner run reduced on the device (jit/vmap-able; the ``summary`` of
    :func:`~terralearn.experiment.batch.sweep`): the convergence times and metrics of
    :func:`learner_summary`, the final estimates and the acting gains, as arrays. The
    dynamics convergence is against the true coefficients where the model's parameter
    names are the terrain's (:func:`true_coefficients`), else against the final
    estimates."""
    trace = result.trace
    active = trace.active
    last = jnp.maximum(jnp.sum(active) - 1, 0)
    est = trace.controller.estimates
    identifiable = est.identifiable[last]
    truth = true_coefficients(scenario.terrain, learner.model.names)
    if truth is not None:
        reference = jnp.stack([jnp.asarray(v, float) for v in truth])
    else:
        reference = est.value[last]
    rel = jnp.abs(est.value - reference) / jnp.maximum(jnp.abs(reference), 1e-12)
    off = jnp.any(identifiable & ~(rel <= tolerance), axis=1)
    t_dyn = jnp.where(jnp.any(identifiable), settle_time_masked(trace.time, off, active), jnp.nan)
    bad = (trace.acted != 1) | ~(jnp.abs(trace.distance) <= band)
    t_ctrl = settle_time_masked(trace.time, bad, active)
    acted = active & (trace.acted == 1)
    first = jnp.argmax(acted)
    return {
        "metrics": compute_metrics(
            trace, scenario.dt, scenario.track, jnp.where(jnp.isfinite(t_ctrl), t_ctrl, 0.0)
        ),
        "metrics_full": result.metrics,
        "T_c_dynamics": t_dyn,
        "T_c_control": t_ctrl,
        "switch_time_s": jnp.where(jnp.any(acted), trace.time[first], jnp.nan),
        "learned_fraction": jnp.sum(acted) / jnp.maximum(jnp.sum(active), 1),
        "value": est.value[last],
        "low": est.low[last],
        "high": est.high[last],
        "identifiable": identifiable,
        "K": learner.policy.gains(trace.controller.acting_gains[last]),
    }
