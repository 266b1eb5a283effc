"""Policy forms for the control population (Eqs. 2, 6, 14-16).

A policy form is data: an ``equinox.Module`` with ``features(observation) -> x``,
``action(theta, observation) -> a``, bounds, and row/column names for printing. The
default :class:`GainPolicy` is the paper's ``a = K [alpha, dV, delta]`` with the six
gains of ``theta_K`` reshaped row-major into ``K`` (2 x 3, Eq. 15).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..control import Observation


class GainPolicy(eqx.Module):
    """``a = K x`` with ``x = [alpha, dV, delta]`` and ``K = reshape(theta_K, (2, 3))``.

    Attributes
    ----------
    lower, upper : gain bounds ``(6,)`` (default +-20 in the units of each entry).
    """

    lower: Float[Array, "6"] = eqx.field(default_factory=lambda: jnp.full((6,), -20.0))
    upper: Float[Array, "6"] = eqx.field(default_factory=lambda: jnp.full((6,), 20.0))
    rows: tuple[str, ...] = eqx.field(static=True, default=("phi [rad]", "omega_w [rad/s]"))
    columns: tuple[str, ...] = eqx.field(
        static=True, default=("alpha [rad]", "dV [m/s]", "delta [rad]")
    )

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
        width = max(len(c) for c in self.columns) + 2
        head = " " * 18 + "".join(f"{c:>{width}}" for c in self.columns)
        lines = ["Learned gain policy a = K x (Eq. 16):", head]
        for name, row in zip(self.rows, K, strict=True):
            lines.append(f"  {name:<16}" + "".join(f"{v:>{width}.4g}" for v in row))
        return "\n".join(lines)
