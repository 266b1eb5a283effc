"""Policy forms for the control population (Eqs. 2, 6, 14-16).

A policy form is data: an ``equinox.Module`` with ``features(observation) -> x``,
``action(theta, observation) -> a``, bounds, and row/column names for printing. The
default :class:`GainPolicy` is the paper's ``a = K [alpha, dV, delta]`` with the six
gains of ``theta_K`` reshaped row-major into ``K`` (2 x 3, Eq. 15).
:class:`SlopeFramePolicy` and :class:`TrackFramePolicy` are terralearn's extensions: the
slope's grade seen in the body frame or along the track as two more features, so that the
gains can compensate a downhill pull that changes with heading or with the place on the track.

A policy with ``G`` gains needs ``LearnerConfig.gain_weights`` of ``G`` entries (``w_K``);
:func:`gain_weights_for` builds them from the names of the penalised entries.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ..control import Observation

#: the paper's features (Eq. 16), the first columns of every form here
_PAPER_FEATURES = ("alpha [rad]", "dV [m/s]", "delta [rad]")


def gain_table(rows, columns, K) -> str:
    """The gain matrix ``K`` with its named rows (actions) and columns (features), as text
    (``None`` entries, gains not yet learned, print as ``nan``)."""
    width = max(len(c) for c in columns) + 2
    head = " " * 18 + "".join(f"{c:>{width}}" for c in columns)
    lines = ["Learned gain policy a = K x (Eq. 16):", head]
    for name, row in zip(rows, K, strict=True):
        values = (float("nan") if v is None else float(v) for v in row)
        lines.append(f"  {name:<16}" + "".join(f"{v:>{width}.4g}" for v in values))
    return "\n".join(lines)


class GainPolicy(eqx.Module):
    """``a = K x`` with ``x = [alpha, dV, delta]`` and ``K = reshape(theta_K, (2, 3))``.

    Attributes
    ----------
    lower, upper : gain bounds ``(6,)`` (default +-20 in the units of each entry).
    """

    lower: Float[Array, "6"] = eqx.field(default_factory=lambda: jnp.full((6,), -20.0))
    upper: Float[Array, "6"] = eqx.field(default_factory=lambda: jnp.full((6,), 20.0))
    rows: tuple[str, ...] = eqx.field(static=True, default=("phi [rad]", "omega_w [rad/s]"))
    columns: tuple[str, ...] = eqx.field(static=True, default=_PAPER_FEATURES)

    @property
    def shape(self) -> tuple[int, int]:
        return (len(self.rows), len(self.columns))

    def features(self, observation: Observation) -> Float[Array, "3"]:
        return jnp.stack([observation.alpha, observation.speed_error, observation.slope])

    def gains(self, theta) -> Float[Array, "2 3"]:
        return jnp.reshape(theta, self.shape)

    def action(self, theta, observation: Observation) -> Float[Array, "2"]:
        return self.gains(theta) @ self.features(observation)

    def from_matrix(self, K) -> Float[Array, "6"]:
        return jnp.reshape(K, (-1,))

    def equations(self, theta) -> str:
        K = [[float(v) for v in row] for row in self.gains(theta)]
        return gain_table(self.rows, self.columns, K)


class SlopeFramePolicy(GainPolicy):
    """``a = K x`` with ``x = [alpha, dV, delta, sin(delta) sin(psi), sin(delta) cos(psi)]``
    and ``K = reshape(theta_K, (2, 5))`` (terralearn's extension, ``docs/learner.md``
    section 5).

    The last two features are the slope's grade along the body axes: gravity pulls the
    rover back along ``b1`` by ``m g sin(delta) sin(psi)`` and sideways, along ``-b2``, by
    ``m g sin(delta) cos(psi)`` (plane frame: ``y`` up the slope, ``psi`` from ``x``;
    ``docs/model.md``). The paper's features hold only the constant ``delta``, so its ``K``
    can add a constant wheel rate or steering angle but no feed-forward that follows the
    heading; this one can (for example ``phi = K_15 sin(delta) cos(psi)`` steering into a
    sideways slide). ``delta`` stays, as the bias of both rows.
    """

    lower: Float[Array, "10"] = eqx.field(default_factory=lambda: jnp.full((10,), -20.0))
    upper: Float[Array, "10"] = eqx.field(default_factory=lambda: jnp.full((10,), 20.0))
    columns: tuple[str, ...] = eqx.field(
        static=True,
        default=(*_PAPER_FEATURES, "sin(delta) sin(psi) [-]", "sin(delta) cos(psi) [-]"),
    )

    def frame_angle(self, observation: Observation):
        """The angle whose axes the grade is seen along: the heading ``psi``."""
        return observation.state[4]

    def features(self, observation: Observation) -> Float[Array, "5"]:
        angle = self.frame_angle(observation)
        grade = jnp.sin(observation.slope)
        return jnp.stack(
            [
                observation.alpha,
                observation.speed_error,
                observation.slope,
                grade * jnp.sin(angle),
                grade * jnp.cos(angle),
            ]
        )


class TrackFramePolicy(SlopeFramePolicy):
    """``a = K x`` with ``x = [alpha, dV, delta, sin(delta) sin(theta), sin(delta) cos(theta)]``,
    ``theta`` the track's tangent angle at the point nearest the centre of mass, and ``K``
    2 x 5 (terralearn's extension, ``docs/learner.md`` section 5).

    The last two features are the slope's grade along the track and across it: gravity pulls
    the rover back along the track by ``m g sin(delta) sin(theta)`` and off it, to the right
    of the direction of travel, by ``m g sin(delta) cos(theta)``. Where the wheels cannot hold
    that sideways pull the rover must crab, its nose up the slope by an angle that depends on
    the direction of travel, not on the heading it already holds (which
    :class:`SlopeFramePolicy`'s features follow, crab included): these features give the
    gains a feed-forward of the track's direction only.
    """

    columns: tuple[str, ...] = eqx.field(
        static=True,
        default=(*_PAPER_FEATURES, "sin(delta) sin(theta) [-]", "sin(delta) cos(theta) [-]"),
    )

    def frame_angle(self, observation: Observation):
        """The track's tangent angle ``theta`` (heading plus the heading error)."""
        return observation.state[4] + observation.heading_error


def gain_weights_for(policy: GainPolicy, weights: dict[tuple[str, str], float]):
    """``w_K`` for ``policy``: ``weights`` maps ``(row, column)`` names (their text before the
    unit) to a penalty; every other gain gets none. ``gain_weights_for(GainPolicy(),
    {("phi", "dV"): 1e-7, ("omega_w", "delta"): 1e-7})`` is Table 2's ``w_K``."""
    rows = [r.split(" [")[0] for r in policy.rows]
    columns = [c.split(" [")[0] for c in policy.columns]
    w = np.zeros((len(rows), len(columns)))
    for (row, column), value in weights.items():
        if row not in rows or column not in columns:
            raise ValueError(f"gain_weights: no gain ({row!r}, {column!r}) in this policy")
        w[rows.index(row), columns.index(column)] = value
    return jnp.asarray(w.reshape(-1), jnp.float32)
