"""The closed loop (DESIGN.md): truth -> noisy pose -> estimator -> controller ->
actuator limits -> truth, one control period ``dt`` at a time.

A controller is any object with the two pure methods

    init(key, observation) -> controller_state
    step(controller_state, observation, time) -> (controller_state, action, info)

where ``info`` is a pytree with an integer field ``acted`` (who produced the action, 0:
baseline, 1: learned policy); the whole ``info`` is recorded in the trace. A controller
whose class sets ``takes_measured = True`` (the learner) gets ``measured=`` too: whether
this period's pose reading arrived (``SensorNoise.dropout`` loses some); one that sets
``takes_period = True`` gets ``period=`` where the periods vary (``Scenario.period_jitter``):
the duration of the period that ended with this measurement, by the rover's clock.
:class:`PolicyController` wraps a stateless ``policy(params, observation)``.
With ``Scenario.known_state`` the controller observes the true state instead of the
estimator's (a diagnostic: perfect sensing; the estimator is not run).
The whole loop is compiled, and jits and vmaps over seeds and scenarios. It stops one
step after the lap target is reached (a ``jax.lax.scan`` over blocks of :data:`BLOCK`
periods, each a ``jax.lax.while_loop`` that stops there, the blocks' records making the
trace of length ``steps``); that step and all later entries have ``active = False`` and
are excluded from the metrics (later entries stay zero).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .. import sensing
from .._types import Key
from ..control import Observation, observe, takes
from ..scenario import Scenario
from ..tracks import nearest, progress_increment

#: control periods per block of the closed loop: each block's records are written into the
#: trace at once; under vmap each period of a block passes over the block's buffers. 8, 32
#: and 128 ran 256 complete ten-lap learner runs at the same rate within noise
#: (docs/learner.md section 12, twenty-fourth round)
BLOCK = 32


class PolicyInfo(eqx.Module):
    acted: Array


class PolicyController(eqx.Module):
    """A stateless ``policy(params, observation) -> action`` as a controller."""

    policy: Callable = eqx.field(static=True)
    params: eqx.Module
    controller_id: int = eqx.field(static=True, default=0)

    def init(self, key: Key, observation: Observation):
        del key, observation
        return ()

    def step(self, state, observation: Observation, time):
        del time
        return (
            state,
            self.policy(self.params, observation),
            PolicyInfo(jnp.int32(self.controller_id)),
        )


class Trace(eqx.Module):
    """Per-step record of a closed-loop run; the leading axis is the control step ``k``
    at time ``t_k`` (``k dt`` where every period lasts ``dt``). Contacts are ordered (rear
    b1, rear b2, front w1, front w2).

    Attributes
    ----------
    time : ``t_k`` [s].
    period : the duration of the period that ended at ``t_k`` [s]: ``dt``, or the rover's
        clock's where the periods vary (``Scenario.period_jitter``); ``dt`` at ``k = 0``.
    truth : true state at ``t_k``.
    measurement : pose measurement at ``t_k`` (``[x, y, psi]``).
    estimate : state estimate after the measurement at ``t_k``.
    reference : track point nearest the true position [m].
    action : applied action over ``[t_k, t_{k+1})`` after actuator limits.
    distance : signed true distance to the track [m] (``r^{T/b}`` of Eq. 13).
    speed_error : true ``V_d - V . b1`` [m/s].
    acted : who produced the action (0 baseline, 1 learned policy).
    slip_velocity : contact slip velocity at the end of the period [m/s].
    slipping : whether each contact slipped during the period.
    slip_fraction : fraction of the period each contact slipped.
    travelled : along-track distance travelled at ``t_k`` [m].
    controller : the controller's per-step ``info`` (e.g. learned coefficients, gains).
    active : ``True`` until the lap target is reached (steps counted in the metrics).
    """

    time: Float[Array, " T"]
    period: Float[Array, " T"]
    truth: Float[Array, "T 6"]
    measurement: Float[Array, "T 3"]
    estimate: Float[Array, "T 6"]
    reference: Float[Array, "T 2"]
    action: Float[Array, "T 2"]
    distance: Float[Array, " T"]
    speed_error: Float[Array, " T"]
    acted: Int[Array, " T"]
    slip_velocity: Float[Array, "T 4"]
    slipping: Bool[Array, "T 4"]
    slip_fraction: Float[Array, "T 4"]
    travelled: Float[Array, " T"]
    active: Bool[Array, " T"]
    controller: object = None


class _Carry(eqx.Module):
    truth: Array
    estimator: sensing.EstimatorState
    controller: object
    arc: Array
    travelled: Array
    clock: Array  # the time of the next measurement [s] (jittered periods)
    period: Array  # the duration of the period that ends with it [s]


class LoopParts(NamedTuple):
    """One run's closed loop as two pure functions (:func:`loop_parts`): ``start(key) ->
    (carry, noise_keys)``, the state before the first period and the run's ``steps`` noise
    keys, and ``period(carry, index, noise_key) -> (carry, record)``, control period
    ``index`` (a float) and its :class:`Trace` record. :func:`closed_loop` runs them in
    blocks; :func:`~terralearn.experiment.batch.sweep`'s queue runs many runs' periods side
    by side, each run in a slot of its own."""

    start: Callable
    period: Callable


def loop_parts(
    scenario: Scenario, controller, laps: int | Array, steps: int, observe_slope=None
) -> LoopParts:
    """:func:`closed_loop`'s run (its arguments, ``key`` going to ``start``) as a
    :class:`LoopParts`."""
    physics = scenario.physics
    track = scenario.track
    dt = jnp.asarray(scenario.dt, float)
    slope = scenario.terrain.slope if observe_slope is None else observe_slope

    def make_observation(estimate):
        return observe(
            track,
            estimate,
            scenario.desired_speed,
            scenario.look_ahead,
            slope,
            scenario.vehicle.cg_to_rear,
        )

    def start(key: Key):
        key_controller, key_noise = jax.random.split(key)
        noise_keys = jax.random.split(key_noise, steps)
        truth0 = jnp.asarray(scenario.start, float)
        z0 = sensing.measure(noise_keys[0], scenario.noise, truth0)
        est0 = sensing.init(scenario.estimator, z0)
        carry0 = _Carry(
            truth=truth0,
            estimator=est0,
            controller=controller.init(
                key_controller, make_observation(truth0 if scenario.known_state else est0.mean)
            ),
            arc=nearest(track, truth0[:2]).arc,
            travelled=jnp.zeros((), float),
            clock=jnp.zeros((), float),
            period=dt,
        )
        return carry0, noise_keys

    jittered = scenario.jittered

    def period(carry: _Carry, index, noise_key):
        # with jittered periods the measurement is taken at the clock's time, and the
        # period that ended with it lasted ``carry.period``; the next one is drawn here
        time = carry.clock if jittered else index * dt
        elapsed = carry.period if jittered else dt
        truth = carry.truth
        z = sensing.measure(noise_key, scenario.noise, truth)
        # a reading may be lost (not the first: the filter starts from it)
        dropped = sensing.drop(jax.random.fold_in(noise_key, 1), scenario.noise, z)
        z = jnp.where(index > 0, dropped, z)
        if scenario.known_state:
            est = carry.estimator
            estimate = truth
        else:
            est = jax.lax.cond(
                index == 0,
                lambda: carry.estimator,
                lambda: sensing.update(scenario.estimator, carry.estimator, z, elapsed),
            )
            estimate = est.mean
        obs = make_observation(estimate)
        # a learner takes no evidence from a period whose reading was lost
        told = {"measured": jnp.all(jnp.isfinite(z))} if takes(controller, "measured") else {}
        if jittered and takes(controller, "period"):
            told["period"] = elapsed
        controller_state, action, info = controller.step(carry.controller, obs, time, **told)
        action = scenario.vehicle.clip_action(action)
        duration = dt
        if jittered:
            e = scenario.period_jitter * jax.random.normal(jax.random.fold_in(noise_key, 2))
            duration = dt + jnp.clip(e, -0.5 * dt, 0.5 * dt)
        new_truth, contact = scenario.stepper.step(physics, truth, action, time, duration)

        near = nearest(track, truth[:2])
        psi = truth[4]
        b1 = jnp.stack([jnp.cos(psi), jnp.sin(psi)])
        travelled = carry.travelled + progress_increment(track, carry.arc, near.arc)
        active = travelled < laps * track.length
        record = Trace(
            time=time,
            period=jnp.asarray(elapsed, float),
            truth=truth,
            measurement=z,
            estimate=estimate,
            reference=near.point,
            action=action,
            distance=near.signed_distance,
            speed_error=scenario.desired_speed - truth[2:4] @ b1,
            acted=info.acted,
            slip_velocity=contact.slip_velocity,
            slipping=contact.slipping,
            slip_fraction=contact.slip_fraction,
            travelled=travelled,
            active=active,
            controller=info,
        )
        new_carry = _Carry(
            truth=new_truth,
            estimator=est,
            controller=controller_state,
            arc=near.arc,
            travelled=travelled,
            clock=time + duration,
            period=jnp.asarray(duration, float),
        )
        return new_carry, record

    return LoopParts(start, period)


def closed_loop(
    scenario: Scenario,
    controller,
    key: Key,
    laps: int | Array,
    steps: int,
    observe_slope=None,
) -> tuple[Trace, object, sensing.EstimatorState]:
    """Run the closed loop for ``steps`` control periods (static) from ``scenario.start``.

    ``laps`` may be traced. ``observe_slope`` [rad] is the slope controllers are told
    (default: the true base slope). Returns the :class:`Trace`, the final controller
    state and the final estimator state (after the last recorded step, at
    ``max(trace.time)``; its initial state where ``scenario.known_state``). Jit and vmap
    over ``key`` and over the scenario's leaves.
    """
    parts = loop_parts(scenario, controller, laps, steps, observe_slope)
    carry0, noise_keys = parts.start(key)

    # Record the first step at which the lap target is reached, then stop. Under vmap a
    # ``while_loop`` runs until every rover is done, and JAX's batching of one whose
    # condition differs between rovers selects between the new and the old value of its
    # whole carry at each iteration: with the trace's buffers in that carry, each period
    # cost a pass over every rover's whole trace (256 ten-lap learner runs took 1.47x the
    # time they take in blocks, docs/learner.md section 12, twenty-fourth round). So the
    # periods run in blocks of ``BLOCK``: a scan over the blocks, whose outputs are the
    # trace, and in each block a while loop that carries that block's buffers only. Once
    # every rover is done, the remaining blocks run no period.
    # ``body`` is jitted so that the shape evaluation's trace is reused by the loop below.
    body = jax.jit(parts.period)
    template = jax.eval_shape(body, carry0, jnp.zeros(()), noise_keys[0])[1]
    blocks = -(-steps // BLOCK)
    block_buffers = jax.tree.map(lambda x: jnp.zeros((BLOCK,) + x.shape, x.dtype), template)

    def cond(loop):
        j, index, _, _, done = loop
        return (j < BLOCK) & (index < steps) & ~done

    def loop_body(loop):
        j, index, carry, buffers, _ = loop
        carry, record = body(carry, index.astype(float), noise_keys[index])
        buffers = jax.tree.map(lambda b, r: b.at[j].set(r), buffers, record)
        return j + 1, index + 1, carry, buffers, ~record.active

    def block(outer, start):
        carry, done = outer
        loop0 = (jnp.zeros((), jnp.int32), start, carry, block_buffers, done)
        _, _, carry, buffers, done = jax.lax.while_loop(cond, loop_body, loop0)
        return (carry, done), buffers

    starts = BLOCK * jnp.arange(blocks, dtype=jnp.int32)
    (final, _), trace = jax.lax.scan(block, (carry0, jnp.zeros((), bool)), starts)
    trace = jax.tree.map(lambda b: b.reshape((blocks * BLOCK,) + b.shape[2:])[:steps], trace)
    return trace, final.controller, final.estimator
