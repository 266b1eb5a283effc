import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn import Track
from terralearn.tracks import laps_completed, look_ahead, nearest, point_at, progress_increment


def test_ellipse_length_matches_ramanujan():
    track = Track.ellipse(2.0, 1.0, n=2048)
    a, b = 2.0, 1.0
    h = ((a - b) / (a + b)) ** 2
    ramanujan = math.pi * (a + b) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))
    assert float(track.length) == pytest.approx(ramanujan, rel=1e-5)


def test_nearest_point_agrees_with_dense_sampling_and_sign_convention():
    track = Track.ellipse()
    rng = np.random.default_rng(0)
    dense = np.asarray(
        jax.vmap(lambda s: point_at(track, s)[0])(jnp.linspace(0, track.length, 20000))
    )
    for p in rng.uniform([-3, -2], [3, 2], size=(20, 2)):
        near = nearest(track, jnp.asarray(p))
        brute = np.min(np.linalg.norm(dense - p, axis=1))
        assert abs(float(near.signed_distance)) == pytest.approx(brute, abs=1e-3)
        # counter-clockwise track: points inside the ellipse are on the left (+)
        inside = (p[0] / 2) ** 2 + p[1] ** 2 < 1
        assert (float(near.signed_distance) > 0) == inside
    # on the rightmost point the tangent points up the slope
    near = nearest(track, jnp.array([2.3, 0.0]))
    np.testing.assert_allclose(np.asarray(near.tangent), [0, 1], atol=3e-2)  # one segment
    assert float(near.signed_distance) == pytest.approx(-0.3, abs=1e-4)


def test_signed_distance_has_finite_gradients_on_the_track():
    # on a vertex the distance is exactly 0, where the square root's derivative is
    # infinite; the gradient there is the left normal and that of the squared distance 0
    track = Track.ellipse()
    signed = lambda q: nearest(track, q).signed_distance  # noqa: E731
    points = np.asarray(track.points)
    vertex = track.points[3]
    assert float(signed(vertex)) == 0.0
    # the left normal of one of the two segments that meet there (the nearest's first)
    gradient = np.asarray(jax.grad(signed)(vertex))
    normals = []
    for a, b in ((points[2], points[3]), (points[3], points[4])):
        tangent = (b - a) / np.linalg.norm(b - a)
        normals.append(np.array([-tangent[1], tangent[0]]))
    assert min(np.abs(gradient - n).max() for n in normals) < 1e-6, (gradient, normals)
    np.testing.assert_array_equal(np.asarray(jax.grad(lambda q: signed(q) ** 2)(vertex)), 0.0)
    # off the track the gradient is the unit normal, as central differences give it
    q = vertex + 0.5 * (track.points[4] - vertex) + jnp.array([0.0, 0.02])
    numeric = [
        (float(signed(q + e)) - float(signed(q - e))) / 2e-3
        for e in (jnp.array([1e-3, 0.0]), jnp.array([0.0, 1e-3]))
    ]
    np.testing.assert_allclose(np.asarray(jax.grad(signed)(q)), numeric, atol=2e-3)
    assert float(np.linalg.norm(np.asarray(jax.grad(signed)(q)))) == pytest.approx(1.0, abs=1e-5)


def test_look_ahead_and_progress_wrap_around():
    track = Track.ellipse()
    length = float(track.length)
    ahead = look_ahead(track, jnp.array([2.0, -0.01]), 0.5)
    assert float(ahead[1]) > 0.3  # moved counter-clockwise past the start line
    assert float(progress_increment(track, length - 0.1, 0.2)) == pytest.approx(0.3, abs=1e-5)
    assert float(progress_increment(track, 0.2, length - 0.1)) == pytest.approx(-0.3, abs=1e-5)
    assert float(laps_completed(track, 2.5 * length)) == 2.0


def test_csv_round_trip_and_errors(tmp_path):
    pts = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    path = tmp_path / "square.csv"
    path.write_text("x,y\n" + "\n".join(f"{x},{y}" for x, y in pts))
    track = Track.from_csv(path)
    assert float(track.length) == pytest.approx(4.0)
    bad = tmp_path / "bad.csv"
    bad.write_text("0,0\n1,zero\n1,1\n")
    with pytest.raises(ValueError, match="row 2"):
        Track.from_csv(bad)
    with pytest.raises(ValueError, match="at least 3"):
        Track.from_points([[0, 0], [1, 1]])
