"""Dynamics model structures ``f(theta_d, s, a)`` for the dynamics population (Eqs. 1, 3).

A model structure is data: an ``equinox.Module`` with

* ``names``, ``units``, ``lower``, ``upper`` - one entry per coefficient of ``theta_d``;
* ``predict(theta, state, action, context) -> next_state`` over one control period;
* ``equations(theta, low, high, identifiable) -> str`` - the model printed as physics;
* optionally ``contact_groups`` - tuples of coefficient indices that act on the same
  contacts (strongly coupled in the data): the learner locates each group as one and
  linearises its evidence at the located estimate (``docs/learner.md`` section 14).

The GA, the fitness and the identifiability analysis only use this interface, so a user
can learn another structure (more friction terms, a polynomial correction as the paper's
Section VI suggests) without touching them. :class:`FrictionModel` is the paper's:
``theta_d = [mu_s, mu_w]`` in the Appendix model (Eq. 21 at every contact).
:class:`ViscousCoulombModel` is terralearn's: the viscous and the Coulomb part of each
contact's friction apart, ``theta_d = [mu_s, mu_w, c_s, c_w]`` (``docs/model.md`` section 2).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._types import Action, State
from ..dynamics import MoreauStepper, Physics, Terrain, Vehicle


class ModelContext(eqx.Module):
    """What the model knows besides its coefficients: the vehicle's geometry and mass,
    gravity, the slope it is told (Eq. 16's estimated ``delta``), the control period and
    its own numerics."""

    vehicle: Vehicle
    gravity: Float[Array, ""] | float
    slope: Float[Array, ""] | float
    dt: Float[Array, ""] | float
    stepper: MoreauStepper


def _predict_on(terrain: Terrain, state: State, action: Action, context: ModelContext) -> State:
    """One control period of the Appendix dynamics on the model's uniform ``terrain``.

    A uniform terrain makes the prediction translation invariant: it is computed from the
    origin and shifted back, which keeps float32 rounding of the position far below the
    measurement noise."""
    physics = Physics(vehicle=context.vehicle, terrain=terrain, gravity=context.gravity)
    origin = state.at[:2].set(0.0)
    moved = context.stepper.step(physics, origin, action, 0.0, context.dt)[0]
    return moved.at[:2].add(state[:2])


def _interval(value, low, high, identifiable):
    flag = "" if identifiable else "  [not identifiable from this drive]"
    return f"{value:.4g}, 95% CI [{low:.4g}, {high:.4g}]{flag}"


class FrictionModel(eqx.Module):
    """The paper's model structure: Appendix dynamics with unknown ``mu_s`` and ``mu_w``.

    Attributes
    ----------
    lower, upper : coefficient bounds; wide by default (``[0, 20]``), not encoding the
        true values.
    """

    lower: Float[Array, "2"] = eqx.field(default_factory=lambda: jnp.array([0.0, 0.0]))
    upper: Float[Array, "2"] = eqx.field(default_factory=lambda: jnp.array([20.0, 20.0]))
    names: tuple[str, ...] = eqx.field(static=True, default=("mu_s", "mu_w"))
    units: tuple[str, ...] = eqx.field(static=True, default=("[N s/m | -]", "[N s/m | -]"))

    @classmethod
    def pinned(cls, mu_s, mu_w, width: float = 1e-3) -> FrictionModel:
        """The model with its bounds pinned to ``[mu_s, mu_w] (1 -+ width)``: a dynamics
        population that holds these coefficients, to isolate the control side (the
        ``--known-friction`` diagnostic of ``benchmarks/learner_eval.py``)."""
        if not 0.0 < width < 1.0:
            raise ValueError(f"width: {width}; must be in (0, 1)")
        if not (float(mu_s) > 0.0 and float(mu_w) > 0.0):
            raise ValueError(f"mu_s, mu_w: {float(mu_s)}, {float(mu_w)}; both must be > 0")
        centre = jnp.array([mu_s, mu_w], jnp.float32)
        return cls(lower=centre * (1.0 - width), upper=centre * (1.0 + width))

    def predict(self, theta, state: State, action: Action, context: ModelContext) -> State:
        """One control period of the Appendix model with ``mu_s, mu_w = theta``."""
        terrain = Terrain(slope=context.slope, mu_s=theta[0], mu_w=theta[1])
        return _predict_on(terrain, state, action, context)

    def equations(self, theta, low, high, identifiable) -> str:
        mu_s, mu_w = (float(t) for t in theta)

        def mark(i):
            return "" if bool(identifiable[i]) else "   (coefficient not identifiable)"

        lines = [
            "Learned wheel-terrain friction (Appendix Eq. 21 at each contact; dV: slip velocity"
            " [m/s], F_N: wheel normal load [N]):",
            f"  F_longitudinal = -{mu_w:.4g} (dV + F_N sign dV)   along b1, w1{mark(1)}",
            f"  F_lateral      = -{mu_s:.4g} (dV + F_N sign dV)   along b2, w2{mark(0)}",
        ]
        for i, name in enumerate(self.names):
            lines.append(
                f"  {name} = "
                + _interval(float(theta[i]), float(low[i]), float(high[i]), bool(identifiable[i]))
            )
        lines.append(
            "  units: each mu is a viscous coefficient [N s/m] and a Coulomb coefficient [-]"
        )
        return "\n".join(lines)


class ViscousCoulombModel(eqx.Module):
    """The viscous and the Coulomb part of the friction apart (terralearn's extension,
    ``docs/model.md`` section 2): at each contact ``F = -(c w + mu F_N sign w)``, with
    ``theta_d = [mu_s, mu_w, c_s, c_w]``, Coulomb coefficients [-] first, then viscous ones
    [N s/m]. With ``c_s = mu_s`` and ``c_w = mu_w`` it is :class:`FrictionModel`; apart, it
    removes that structure's bias on a terrain whose two parts differ (the model bias of
    the paper's Section VI; ``docs/learner.md`` section 14).

    Four coefficients cost the learner more than two: the range test's probes grow as
    ``4 D + 1`` and the neighbour challengers as ``2 (3^D - 1)`` (160 rows at ``D = 4``;
    ``LearnerConfig.neighbour_challengers``).

    Attributes
    ----------
    lower, upper : coefficient bounds; wide by default (``[0, 20]`` each).
    """

    lower: Float[Array, "4"] = eqx.field(default_factory=lambda: jnp.zeros(4))
    upper: Float[Array, "4"] = eqx.field(default_factory=lambda: jnp.full((4,), 20.0))
    names: tuple[str, ...] = eqx.field(static=True, default=("mu_s", "mu_w", "c_s", "c_w"))
    units: tuple[str, ...] = eqx.field(static=True, default=("[-]", "[-]", "[N s/m]", "[N s/m]"))
    #: coefficients that act on the same contacts (lateral, longitudinal): the learner's
    #: range test locates each group as one (``docs/learner.md`` section 14)
    contact_groups: tuple[tuple[int, ...], ...] = eqx.field(static=True, default=((0, 2), (1, 3)))

    @classmethod
    def pinned(cls, mu_s, mu_w, c_s, c_w, width: float = 1e-3) -> ViscousCoulombModel:
        """The model with its bounds pinned to the given coefficients ``(1 -+ width)``
        (``FrictionModel.pinned``'s counterpart)."""
        if not 0.0 < width < 1.0:
            raise ValueError(f"width: {width}; must be in (0, 1)")
        values = [float(v) for v in (mu_s, mu_w, c_s, c_w)]
        if not all(v > 0.0 for v in values):
            raise ValueError(f"mu_s, mu_w, c_s, c_w: {values}; all must be > 0")
        centre = jnp.array(values, jnp.float32)
        return cls(lower=centre * (1.0 - width), upper=centre * (1.0 + width))

    def predict(self, theta, state: State, action: Action, context: ModelContext) -> State:
        """One control period with ``mu_s, mu_w, c_s, c_w = theta``."""
        terrain = Terrain(
            slope=context.slope, mu_s=theta[0], mu_w=theta[1], c_s=theta[2], c_w=theta[3]
        )
        return _predict_on(terrain, state, action, context)

    def equations(self, theta, low, high, identifiable) -> str:
        mu_s, mu_w, c_s, c_w = (float(t) for t in theta)

        def mark(*indices):
            lost = [self.names[i] for i in indices if not bool(identifiable[i])]
            return f"   ({', '.join(lost)} not identifiable)" if lost else ""

        lines = [
            "Learned wheel-terrain friction (viscous and Coulomb parts apart; dV: slip"
            " velocity [m/s], F_N: wheel normal load [N]):",
            f"  F_longitudinal = -({c_w:.4g} dV + {mu_w:.4g} F_N sign dV)   along b1, w1"
            + mark(3, 1),
            f"  F_lateral      = -({c_s:.4g} dV + {mu_s:.4g} F_N sign dV)   along b2, w2"
            + mark(2, 0),
        ]
        for i, name in enumerate(self.names):
            lines.append(
                f"  {name} {self.units[i]} = "
                + _interval(float(theta[i]), float(low[i]), float(high[i]), bool(identifiable[i]))
            )
        return "\n".join(lines)
