"""``row_vmap``: ``jax.vmap`` whose enclosing vmaps merge into the row axis."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn import Scenario
from terralearn._batching import ROW_MULTIPLE, padded_rows, row_vmap
from terralearn.learn import Learner, LearnerConfig


def _rows(shape):
    k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
    theta = jnp.array([5.0, 1.0]) * jax.random.uniform(k1, shape + (2,), minval=0.5, maxval=1.5)
    states = jnp.array([2.0, 0.0, 0.0, 0.5, 1.57, 0.1]) + 0.1 * jax.random.normal(k2, shape + (6,))
    actions = jnp.array([0.1, 5.0]) + 0.1 * jax.random.normal(k3, shape + (2,))
    return theta, states, actions


def test_the_model_call_under_enclosing_vmaps_gives_the_vmap_numbers():
    # the learner's model call (the stick/slip stepper, 100 substeps) on (2, 3, 18) rows:
    # the same arithmetic on the same values, so bit for bit the plain vmap's numbers
    learner = Learner.for_scenario(Scenario.paper(), LearnerConfig.paper())
    ctx = learner.context
    plain = jax.vmap(learner.model.predict, (0, 0, 0, None))
    merged = row_vmap(learner.model.predict, (0, 0, 0, None))
    args = _rows((2, 3, 18))
    a = jax.jit(jax.vmap(jax.vmap(lambda *r: plain(*r, ctx))))(*args)
    b = jax.jit(jax.vmap(jax.vmap(lambda *r: merged(*r, ctx))))(*args)
    assert a.shape == b.shape == (2, 3, 18, 6)
    assert np.all(np.isfinite(np.asarray(a)))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # and without an enclosing vmap it is the plain vmap (the same compiled arithmetic; the
    # 108-row batch above may round its last bit differently, and the eager call does)
    one = [x[0, 0] for x in args]
    np.testing.assert_array_equal(
        np.asarray(jax.jit(lambda *r: merged(*r, ctx))(*one)),
        np.asarray(jax.jit(lambda *r: plain(*r, ctx))(*one)),
    )
    np.testing.assert_allclose(np.asarray(merged(*one, ctx)), np.asarray(a[0, 0]), atol=1e-6)


def test_closures_and_shared_arguments_batched_by_the_enclosing_vmap():
    def outer(x, k, ys, scale):
        # x (float) and k (int) are closed over; scale is a shared argument
        return row_vmap(lambda y, s: jnp.sin(x) * y * s + k, (0, None))(ys, scale)

    def reference(x, k, ys, scale):
        return jax.vmap(lambda y, s: jnp.sin(x) * y * s + k, (0, None))(ys, scale)

    xs = jnp.linspace(0.1, 1.0, 3)
    ks = jnp.arange(3)
    ys = jnp.arange(15.0).reshape(3, 5)
    scales = jnp.array([1.0, 2.0, 3.0])
    for axes in [(0, 0, 0, 0), (0, 0, 0, None), (None, 0, None, 0)]:
        args = [a if ax == 0 else a[0] for a, ax in zip((xs, ks, ys, scales), axes, strict=True)]
        got = jax.jit(jax.vmap(outer, axes))(*args)
        want = jax.vmap(reference, axes)(*args)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6)


def test_pytree_outputs_and_mismatched_rows():
    f = row_vmap(lambda a, b: {"sum": a + b, "prod": a * b}, (0, 0))
    out = jax.vmap(f)(jnp.ones((2, 4)), jnp.full((2, 4), 3.0))
    assert out["sum"].shape == (2, 4)
    np.testing.assert_array_equal(np.asarray(out["prod"]), 3.0)
    with pytest.raises(ValueError, match="row count"):
        f(jnp.ones(4), jnp.ones(5))


def test_rows_are_padded_to_whole_vector_widths_above_one():
    # the row count the model runs at: up to the next multiple of ROW_MULTIPLE, once above it
    assert ROW_MULTIPLE == 16
    assert [padded_rows(r) for r in (1, 12, 16, 17, 41, 48, 104, 112)] == [
        1, 12, 16, 32, 48, 48, 112, 112,
    ]  # fmt: skip


def test_a_padded_call_computes_the_padded_rows_and_returns_only_the_real_ones():
    # 41 rows (the default learner's first leg): the model runs on 48, the copies of the
    # first row are dropped, and each real row is what the plain vmap gives for it
    learner = Learner.for_scenario(Scenario.paper(), LearnerConfig())
    ctx = learner.context
    theta, states, actions = _rows((41,))
    merged = jax.jit(lambda *r: row_vmap(learner.model.predict, (0, 0, 0, None))(*r, ctx))
    plain = jax.jit(lambda *r: jax.vmap(learner.model.predict, (0, 0, 0, None))(*r, ctx))
    text = merged.lower(theta, states, actions).as_text()
    assert "48x6" in text or "6x48" in text  # the stepper's row axis is padded
    a, b = np.asarray(merged(theta, states, actions)), np.asarray(plain(theta, states, actions))
    assert a.shape == (41, 6) and np.all(np.isfinite(a))
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    # a row is its own: padding with other rows does not change it
    np.testing.assert_allclose(a[:17], np.asarray(merged(theta[:17], states[:17], actions[:17])),
                               rtol=1e-6, atol=1e-7)  # fmt: skip
