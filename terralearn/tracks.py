"""Closed reference tracks and pure geometric queries on them.

A :class:`Track` is a closed polyline in the plane frame (x across the slope, y up the
slope) [m]. All queries are pure functions of the track and a point; nothing is cached
between calls (the track's cumulative arc length is part of the pytree).

The default track (:meth:`Track.ellipse`) is an ellipse centred at the origin with a 4 m
axis across the slope and a 2 m axis up the slope, driven counter-clockwise: the rover
drives uphill on the right, across at the top, downhill on the left and across at the
bottom (the paper's Figure 3 is not in the text; see ``docs/model.md``).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._types import Point, Scalar


class Track(eqx.Module):
    """A closed polyline.

    Attributes
    ----------
    points : vertices ``(N, 2)`` [m], plane frame, in driving order; the last vertex
        connects back to the first.
    arc : cumulative arc length at each vertex, ``(N + 1,)`` [m], ``arc[0] = 0`` and
        ``arc[N]`` the lap length.
    """

    points: Float[Array, "N 2"]
    arc: Float[Array, " N1"]

    @classmethod
    def from_points(cls, points) -> Track:
        """A closed track through ``points`` (N >= 3 distinct vertices, in driving order)."""
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 3:
            raise ValueError("track: need at least 3 waypoints with 2 coordinates each")
        if not np.all(np.isfinite(pts)):
            raise ValueError("track: waypoints must be finite")
        if np.allclose(pts[0], pts[-1]):
            pts = pts[:-1]  # closing duplicate
        seg = np.linalg.norm(np.roll(pts, -1, axis=0) - pts, axis=1)
        if np.any(seg <= 0):
            raise ValueError("track: consecutive waypoints must differ")
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        return cls(points=jnp.asarray(pts), arc=jnp.asarray(arc))

    @classmethod
    def ellipse(
        cls, semi_x: float = 2.0, semi_y: float = 1.0, center=(0.0, 0.0), n: int = 256
    ) -> Track:
        """Counter-clockwise ellipse with semi-axes ``semi_x`` (across the slope) and
        ``semi_y`` (up the slope) [m], starting at its rightmost point."""
        t = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
        pts = np.stack([center[0] + semi_x * np.cos(t), center[1] + semi_y * np.sin(t)], 1)
        return cls.from_points(pts)

    @classmethod
    def from_csv(cls, path: str | Path) -> Track:
        """Waypoints from a CSV file with two numeric columns ``x, y`` [m] (an optional
        header row is skipped)."""
        rows = []
        with open(path, newline="") as f:
            for i, row in enumerate(csv.reader(f)):
                if not row or row[0].lstrip().startswith("#"):
                    continue
                try:
                    rows.append([float(row[0]), float(row[1])])
                except (ValueError, IndexError):
                    if i == 0 and not rows:
                        continue  # header
                    raise ValueError(f"track: {path}: row {i + 1} is not two numbers") from None
        return cls.from_points(rows)

    @property
    def length(self) -> Scalar:
        """Lap length [m]."""
        return self.arc[-1]


class TrackPoint(eqx.Module):
    """The nearest point of a track to a query point.

    Attributes
    ----------
    point : nearest point on the track [m].
    arc : its arc-length coordinate in ``[0, length)`` [m].
    tangent : unit tangent in the driving direction.
    signed_distance : distance from the track to the query point [m], positive on the
        left of the driving direction (``r^{T/b}`` of Eq. 13 is its absolute value).
    """

    point: Point
    arc: Scalar
    tangent: Point
    signed_distance: Scalar


def _segments(track: Track):
    start = track.points
    end = jnp.roll(track.points, -1, axis=0)
    return start, end - start, track.arc[1:] - track.arc[:-1]


def nearest(track: Track, position: Point) -> TrackPoint:
    """Nearest point of the track to ``position`` [m] (exact over all segments)."""
    start, delta, seg_len = _segments(track)
    # two-component dot products written out: as jnp.sum over the coordinate axis, XLA on
    # the CPU hands each to a library reduction kernel, several times slower at this size
    rel = position - start
    t = jnp.clip((rel[:, 0] * delta[:, 0] + rel[:, 1] * delta[:, 1]) / seg_len**2, 0.0, 1.0)
    proj = start + t[:, None] * delta
    off = position - proj
    dist2 = off[:, 0] ** 2 + off[:, 1] ** 2
    # the first index of the minimum, as two plain reductions: XLA on the CPU runs argmin
    # as one variadic (value, index) reduction that does not vectorise, about twice slower
    n = dist2.shape[0]
    i = jnp.minimum(jnp.min(jnp.where(dist2 == jnp.min(dist2), jnp.arange(n), n)), n - 1)
    tangent = delta[i] / seg_len[i]
    offset = position - proj[i]
    side = tangent[0] * offset[1] - tangent[1] * offset[0]
    # on the track itself the square root's derivative is infinite (and the gradient of
    # the distance NaN): there the distance is ``side``, also 0, whose derivative is the
    # left normal (the same values everywhere; the derivative only on the track changes)
    on_track = dist2[i] == 0
    distance = jnp.sqrt(jnp.where(on_track, 1.0, dist2[i]))
    signed = jnp.where(side >= 0, distance, -distance)
    arc = jnp.mod(track.arc[i] + t[i] * seg_len[i], track.length)
    return TrackPoint(
        point=proj[i],
        arc=arc,
        tangent=tangent,
        signed_distance=jnp.where(on_track, side, signed),
    )


def point_at(track: Track, arc: Scalar) -> tuple[Point, Point]:
    """Point and unit tangent at arc length ``arc`` [m] (wrapped onto one lap)."""
    start, delta, seg_len = _segments(track)
    s = jnp.mod(arc, track.length)
    # compare_all: one vectorised comparison over the vertices; the default binary search
    # lowers to a rolled loop of small kernels on the CPU (same index, exact integers)
    i = jnp.searchsorted(track.arc, s, side="right", method="compare_all") - 1
    i = jnp.clip(i, 0, start.shape[0] - 1)
    t = (s - track.arc[i]) / seg_len[i]
    return start[i] + t * delta[i], delta[i] / seg_len[i]


def look_ahead(track: Track, position: Point, distance: Scalar) -> Point:
    """The track point ``distance`` [m] further along the track than the nearest point
    to ``position``."""
    return point_at(track, nearest(track, position).arc + distance)[0]


def progress_increment(track: Track, previous_arc: Scalar, arc: Scalar) -> Scalar:
    """Signed arc length travelled from ``previous_arc`` to ``arc`` [m], robust to the
    wrap-around at the start line (assumes less than half a lap between the two)."""
    half = 0.5 * track.length
    return jnp.mod(arc - previous_arc + half, track.length) - half


def laps_completed(track: Track, distance_travelled: Scalar) -> Scalar:
    """Whole laps in an accumulated along-track distance [m]."""
    return jnp.floor(distance_travelled / track.length)
