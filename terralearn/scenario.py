"""The scenario: everything that defines one experiment's world (paper Section IV).

A :class:`Scenario` is a pytree: its physical constants (slope, friction, mass, noise,
desired speed, ...) are leaves, so a sweep over terrains or vehicles is a ``jax.vmap``;
sizes that change array shapes (track resolution, substeps) are static. Under
``equinox.filter_jit`` a leaf given as a Python float is static too (a constant of the
compiled program, so each new value compiles again); given as an array it is traced, and
one compilation serves every value (``terralearn run`` passes the terrain's values so, and
:func:`~terralearn.experiment.batch.sweep` every value that differs between its terrains).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._types import State
from .dynamics import MoreauStepper, Physics, Terrain, Vehicle
from .sensing import KalmanFilter, SensorNoise
from .tracks import Track


class Scenario(eqx.Module):
    """One experiment's world.

    Attributes
    ----------
    vehicle : :class:`~terralearn.dynamics.Vehicle` (Table 1 defaults).
    terrain : :class:`~terralearn.dynamics.Terrain` (30 deg, ``mu_s = 5``, ``mu_w = 1``).
    gravity : [m/s^2].
    dt : control and measurement period [s] (Table 1: 0.2 s).
    noise : measurement noise (Table 1).
    estimator : the state estimator's settings.
    track : the closed reference track (default: 4 m x 2 m ellipse).
    desired_speed : ``V_d`` [m/s] (Section IV.A: 0.2 m/s).
    look_ahead : look-ahead distance ``L_d`` along the track [m] (Eq. 12).
    start : initial true state; default 0.3 m outside the track's rightmost point, at
        rest, heading up the slope along the track (Section IV.A: "consistently displaced
        from the reference trajectory").
    stepper : the truth time-stepper (static settings).
    period_jitter : standard deviation [s] of each control period's duration about ``dt``:
        a rover's control loop does not keep its period exactly. Period ``k`` lasts
        ``dt + e_k``, ``e_k ~ N(0, period_jitter^2)`` independently, clipped to
        ``+-dt / 2``; the measurement that ends it is taken then, and the rover's clock
        tells the estimator and the controller its duration (``docs/model.md`` section 7).
        Not in the paper (0, the default: every period lasts ``dt``).
    known_state : whether the controllers are told the true state instead of the
        estimator's (static; default ``False``). A diagnostic, not a rover: what a
        controller does when sensing is perfect. The measurements are still drawn and
        recorded; the estimator is not run and the trace's ``estimate`` is the truth.
    """

    vehicle: Vehicle = eqx.field(default_factory=Vehicle)
    terrain: Terrain = eqx.field(default_factory=Terrain)
    gravity: float | Float[Array, ""] = 9.81
    dt: float | Float[Array, ""] = 0.2
    noise: SensorNoise = eqx.field(default_factory=SensorNoise)
    estimator: KalmanFilter = eqx.field(default_factory=KalmanFilter)
    track: Track = eqx.field(default_factory=Track.ellipse)
    desired_speed: float | Float[Array, ""] = 0.2
    look_ahead: float | Float[Array, ""] = 0.5
    start: State = eqx.field(
        default_factory=lambda: jnp.array([2.3, 0.0, 0.0, 0.0, math.pi / 2, 0.0])
    )
    stepper: MoreauStepper = eqx.field(default_factory=MoreauStepper)
    period_jitter: float | Float[Array, ""] = 0.0
    known_state: bool = eqx.field(static=True, default=False)

    @property
    def jittered(self) -> bool:
        """Whether the control periods vary (static: ``period_jitter`` traced, or a
        nonzero number). The closed loop then tracks its clock and tells each period's
        duration; with 0 as a number it runs the fixed-period loop."""
        jitter = self.period_jitter
        return not (isinstance(jitter, (int, float)) and jitter == 0)

    @classmethod
    def paper(cls) -> Scenario:
        """The paper's scenario (Table 1, Section IV); unknowns as in ``docs/model.md``."""
        return cls()

    @property
    def physics(self) -> Physics:
        return Physics(vehicle=self.vehicle, terrain=self.terrain, gravity=self.gravity)

    def traced_terrain(self) -> Scenario:
        """A copy with the base terrain's values (``slope``, ``mu_s``, ``mu_w``, and ``c_s``,
        ``c_w`` where set), the sensor's ``dropout`` and a nonzero ``period_jitter`` as
        float32 arrays. Under
        :func:`equinox.filter_jit` a Python float is a constant of the compiled program,
        so every new terrain compiles the closed loop again (a learner's: about half a
        minute on two cores); as arrays they are traced, and a run on another terrain is
        the same program (loaded from the persistent compilation cache)."""
        terrain = self.terrain
        viscous = {  # set ones only: None (tied to mu) stays None, not traced
            n: jnp.float32(getattr(terrain, n))
            for n in ("c_s", "c_w")
            if getattr(terrain, n) is not None
        }
        traced = self.replace(
            slope=jnp.float32(terrain.slope),
            mu_s=jnp.float32(terrain.mu_s),
            mu_w=jnp.float32(terrain.mu_w),
            **viscous,
        )
        # the sensor's dropout rate too: a run with lost readings is the same program
        traced = traced.replace(
            noise=dataclasses.replace(self.noise, dropout=jnp.float32(self.noise.dropout))
        )
        # and a nonzero period jitter (0 stays the fixed-period loop's number: ``jittered``)
        if self.jittered:
            traced = traced.replace(period_jitter=jnp.float32(self.period_jitter))
        return traced

    def replace(self, **changes) -> Scenario:
        """A copy with top-level fields or the shortcuts ``slope`` [rad], ``mu_s``,
        ``mu_w``, ``c_s``, ``c_w`` (base terrain; a viscous ``c`` of ``None``: tied to its
        ``mu``) replaced."""
        shortcuts = {
            n: changes.pop(n) for n in ("slope", "mu_s", "mu_w", "c_s", "c_w") if n in changes
        }
        terrain = dataclasses.replace(self.terrain, **shortcuts) if shortcuts else self.terrain
        # a static field is no pytree leaf for ``tree_at``: replaced as a dataclass field
        static = {
            f.name: changes.pop(f.name)
            for f in dataclasses.fields(self)
            if f.metadata.get("static") and f.name in changes
        }
        out = eqx.tree_at(lambda s: s.terrain, self, terrain)
        for name, value in changes.items():
            out = eqx.tree_at(lambda s, n=name: getattr(s, n), out, value)
        return dataclasses.replace(out, **static) if static else out


def rollout(
    scenario: Scenario, state0: State, actions: Float[Array, "T 2"]
) -> Float[Array, "T1 6"]:
    """Noise-free truth trajectory, shape ``(T + 1, 6)``; ``actions[k]`` is held over
    ``[k dt, (k + 1) dt)`` after the vehicle's actuator limits. Works under ``jax.jit``
    and ``jax.vmap``."""
    physics = scenario.physics

    def body(state, inputs):
        index, action = inputs
        action = scenario.vehicle.clip_action(action)
        new, _ = scenario.stepper.step(physics, state, action, index * scenario.dt, scenario.dt)
        return new, new

    state0 = jnp.asarray(state0, dtype=float)
    steps = jnp.arange(actions.shape[0], dtype=state0.dtype)
    _, states = jax.lax.scan(body, state0, (steps, jnp.asarray(actions, state0.dtype)))
    return jnp.concatenate([state0[None], states], axis=0)
