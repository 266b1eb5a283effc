"""Terrain: slope and friction coefficients as functions of position and time.

The paper's scenario (Section IV, Table 1) is a uniform plane of slope ``delta = 30 deg``
with ``mu_s = 5`` and ``mu_w = 1``. terralearn keeps the vehicle code independent of how
the terrain varies: the time-stepper only ever calls ``terrain.sample(position, time)``
and receives a :class:`TerrainSample`. :class:`Terrain` implements a uniform base plane
with optional rectangular patches (a patch of ice, a steeper stretch) that may be active
only in a time window. A user can substitute any other ``equinox.Module`` with the same
``sample`` method (e.g. a smooth friction map) without touching the dynamics; it may also
define ``is_uniform`` (a static ``bool``, true when ``sample`` depends on neither position nor
time), and the stepper then samples it once per control period instead of at every substep
(without it, every substep).

Positions are surface coordinates of the plane frame ``N'`` (x across the slope, y up the
slope) [m]. Where the local slope differs from the base slope, gravity is split with the
local slope, i.e. the surface is treated as locally planar with the same downhill
direction (``-y``); curvature of the surface is ignored (see ``docs/model.md``).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._types import Point, Scalar

#: each viscous coefficient and the Coulomb one it is tied to where unset (Eq. 21)
TIED = {"c_s": "mu_s", "c_w": "mu_w"}


class TerrainSample(eqx.Module):
    """Local terrain properties at one point and time.

    Attributes
    ----------
    slope : inclination ``delta`` of the surface [rad]; downhill is ``-y``.
    mu_s : lateral friction coefficient ``mu_s`` of Eq. 28/30 (Coulomb part [-],
        viscous part [N s/m]).
    mu_w : longitudinal (wheel-direction) friction coefficient ``mu_w`` of Eq. 24/26.
    c_s, c_w : viscous coefficients [N s/m] of the lateral and longitudinal contacts where
        they differ from the Coulomb ones (``F = -(c w + mu F_N sign w)``); ``None``: equal
        to ``mu_s``, ``mu_w``, the Appendix's Eq. 21 (``docs/model.md`` section 2).
    """

    slope: Scalar
    mu_s: Scalar
    mu_w: Scalar
    c_s: Scalar | None = None
    c_w: Scalar | None = None

    def viscous(self):
        """``(c_s, c_w)``: the viscous coefficients in force, ``mu_s``, ``mu_w`` where tied."""
        return (
            self.mu_s if self.c_s is None else self.c_s,
            self.mu_w if self.c_w is None else self.c_w,
        )


class Patches(eqx.Module):
    """Axis-aligned rectangular terrain patches that override the base terrain.

    Every array has a leading dimension ``P`` (the number of patches, possibly 0). A NaN
    in ``slope``, ``mu_s`` or ``mu_w`` means "inherit the base value"; a NaN in the viscous
    ``c_s`` or ``c_w`` (or the column left out, ``None``) inherits the base's, and where the
    base has none either the viscous coefficient is the Coulomb one in force there. A patch
    is active for ``t_start <= time < t_end`` [s]. Where patches overlap, the last one wins.
    """

    center: Float[Array, "P 2"]  # [m], plane frame
    half_size: Float[Array, "P 2"]  # [m]
    t_start: Float[Array, " P"]  # [s]
    t_end: Float[Array, " P"]  # [s]
    slope: Float[Array, " P"]  # [rad] or NaN
    mu_s: Float[Array, " P"]
    mu_w: Float[Array, " P"]
    c_s: Float[Array, " P"] | None = None
    c_w: Float[Array, " P"] | None = None

    @classmethod
    def none(cls) -> Patches:
        """No patches (a uniform terrain)."""
        empty2 = jnp.zeros((0, 2))
        empty = jnp.zeros((0,))
        return cls(empty2, empty2, empty, empty, empty, empty, empty)

    @classmethod
    def rectangles(cls, rows: list[dict]) -> Patches:
        """Build patches from dicts with keys ``center, half_size`` and optional
        ``t_start, t_end, slope, mu_s, mu_w, c_s, c_w`` (missing friction/slope: inherit)."""
        if not rows:
            return cls.none()
        nan = float("nan")

        def column(key, default):
            return jnp.asarray([float(r.get(key, default)) for r in rows])

        return cls(
            center=jnp.asarray([r["center"] for r in rows], dtype=float),
            half_size=jnp.asarray([r["half_size"] for r in rows], dtype=float),
            t_start=column("t_start", -math.inf),
            t_end=column("t_end", math.inf),
            slope=column("slope", nan),
            mu_s=column("mu_s", nan),
            mu_w=column("mu_w", nan),
            c_s=column("c_s", nan),
            c_w=column("c_w", nan),
        )


class Terrain(eqx.Module):
    """A uniform inclined plane with optional patches.

    Attributes
    ----------
    slope : base slope ``delta`` [rad] (paper: 30 deg).
    mu_s : base lateral friction coefficient (paper: 5).
    mu_w : base longitudinal friction coefficient (paper: 1).
    patches : :class:`Patches` overriding the base values locally.
    c_s, c_w : base viscous coefficients [N s/m] where they differ from the Coulomb
        ``mu_s``, ``mu_w`` (``None``, the paper's: equal to them, Eq. 21's single ``mu``;
        ``docs/model.md`` section 2).
    """

    slope: float | Scalar = math.radians(30.0)
    mu_s: float | Scalar = 5.0
    mu_w: float | Scalar = 1.0
    patches: Patches = eqx.field(default_factory=Patches.none)
    c_s: float | Scalar | None = None
    c_w: float | Scalar | None = None

    #: the coefficients a model may learn, by name (``value``)
    COEFFICIENTS = ("mu_s", "mu_w", "c_s", "c_w")

    @property
    def slope_deg(self) -> float:
        """The base slope in degrees, to the digits its own precision holds (7 for a
        float32 slope, 15 for a Python float): the radians' rounding is not a slope
        (``degrees(radians(30.0))`` is ``29.999999999999996``)."""
        digits = 7 if getattr(self.slope, "dtype", None) == jnp.float32 else 15
        return float(f"{math.degrees(float(self.slope)):.{digits}g}")

    def value(self, name: str):
        """The base value of coefficient ``name`` (one of :attr:`COEFFICIENTS`), a viscous
        one tied to its Coulomb one where not set."""
        if name not in self.COEFFICIENTS:
            raise ValueError(f"coefficient: {name!r} is not one of {', '.join(self.COEFFICIENTS)}")
        value = getattr(self, name)
        return getattr(self, TIED[name]) if value is None else value

    @property
    def is_uniform(self) -> bool:
        """``True`` without patches: the same sample at every position and time (static,
        from the patches' shape). The stepper then samples once per control period."""
        return self.patches.center.shape[0] == 0

    def sample(self, position: Point, time: Scalar) -> TerrainSample:
        """Terrain properties at ``position`` [m] (plane frame) and ``time`` [s]."""
        slope = jnp.asarray(self.slope, dtype=float)
        mu_s = jnp.asarray(self.mu_s, dtype=float)
        mu_w = jnp.asarray(self.mu_w, dtype=float)
        p = self.patches
        if p.center.shape[0] == 0:  # uniform: the viscous coefficients as given (or tied)
            c_s, c_w = (None if c is None else jnp.asarray(c, float) for c in (self.c_s, self.c_w))
            return TerrainSample(slope=slope, mu_s=mu_s, mu_w=mu_w, c_s=c_s, c_w=c_w)
        # NaN: tied to the Coulomb coefficient in force at the point
        c_s, c_w = (jnp.asarray(jnp.nan if c is None else c, float) for c in (self.c_s, self.c_w))
        for i in range(p.center.shape[0]):  # static, usually 0-3 patches
            inside = jnp.all(jnp.abs(position - p.center[i]) <= p.half_size[i])
            active = inside & (time >= p.t_start[i]) & (time < p.t_end[i])
            slope = jnp.where(active & jnp.isfinite(p.slope[i]), p.slope[i], slope)
            mu_s = jnp.where(active & jnp.isfinite(p.mu_s[i]), p.mu_s[i], mu_s)
            mu_w = jnp.where(active & jnp.isfinite(p.mu_w[i]), p.mu_w[i], mu_w)
            if p.c_s is not None:
                c_s = jnp.where(active & jnp.isfinite(p.c_s[i]), p.c_s[i], c_s)
            if p.c_w is not None:
                c_w = jnp.where(active & jnp.isfinite(p.c_w[i]), p.c_w[i], c_w)
        c_s = jnp.where(jnp.isnan(c_s), mu_s, c_s)
        c_w = jnp.where(jnp.isnan(c_w), mu_w, c_w)
        return TerrainSample(slope=slope, mu_s=mu_s, mu_w=mu_w, c_s=c_s, c_w=c_w)
