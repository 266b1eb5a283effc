"""The viscous and the Coulomb part of the friction apart (``docs/model.md`` section 2):
Eq. 21 exactly where they are tied, a known answer where they are not, and the model
structure that learns them."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn import Scenario, Terrain, rollout
from terralearn.dynamics import Patches
from terralearn.learn import FrictionModel, ModelContext, ViscousCoulombModel

SLOPE = Scenario.paper()
T = np.arange(50) * 0.2
# steering and wheel-rate jumps: both longitudinal contacts slip often
ACTIONS = jnp.asarray(np.stack([0.4 * np.sin(0.5 * T), 2.0 + 6.0 * (T % 1.4 < 0.2)], 1))
START = jnp.array([0.0, 0.0, 0.0, 0.0, 0.3, 0.0])


def _drive(scenario):
    return np.asarray(jax.jit(rollout)(scenario, START, ACTIONS))


def test_tied_viscous_coefficients_are_eq_21_bit_for_bit():
    tied = _drive(SLOPE)
    assert np.array_equal(_drive(SLOPE.replace(c_s=5.0, c_w=1.0)), tied)
    # a patch that leaves the viscous part unset ties it to the patch's own mu
    patch = dict(center=(0.0, 0.0), half_size=(50.0, 50.0), mu_w=1.0)
    patched = SLOPE.replace(terrain=Terrain(patches=Patches.rectangles([patch])))
    np.testing.assert_allclose(_drive(patched), tied, atol=2e-5)
    # and the viscous part matters: three times the drag moves the rover elsewhere
    assert np.abs(_drive(SLOPE.replace(c_w=3.0))[:, :2] - tied[:, :2]).max() > 0.02


@pytest.mark.parametrize("c_w, mu_w", [(0.5, 0.1), (0.1, 0.5), (0.3, 0.3)])
def test_locked_wheels_decelerate_as_viscous_plus_coulomb_drag(c_w, mu_w):
    # Flat ground, wheels locked (omega_w = 0), no steering, sliding forward at v0: both
    # longitudinal contacts slip at w = v, the lateral ones stick, so
    # m dv/dt = -2 c_w v - mu_w m g until the rover stops, and then it stays.
    flat = Scenario.paper().replace(slope=0.0, mu_w=mu_w, c_w=c_w)
    m, g, v0 = float(flat.vehicle.mass), float(flat.gravity), 2.0
    states = np.asarray(
        jax.jit(rollout)(flat, jnp.array([0.0, 0.0, v0, 0.0, 0.0, 0.0]), jnp.zeros((12, 2)))
    )
    rate, decel = 2.0 * c_w / m, mu_w * g
    t = np.arange(13) * 0.2
    stop = math.log(1.0 + rate * v0 / decel) / rate
    te = np.minimum(t, stop)
    speed = np.where(t < stop, (v0 + decel / rate) * np.exp(-rate * t) - decel / rate, 0.0)
    travel = (v0 + decel / rate) * (1.0 - np.exp(-rate * te)) / rate - decel * te / rate
    np.testing.assert_allclose(states[:, 2], speed, atol=5e-3)  # first order in h = 2 ms
    np.testing.assert_allclose(states[:, 0], travel, atol=5e-3)
    assert np.abs(states[:, [1, 3, 4, 5]]).max() < 1e-6  # straight, no yaw


def test_the_four_coefficient_model_is_the_papers_where_tied_and_the_truth_where_not():
    ctx = ModelContext(
        vehicle=SLOPE.vehicle,
        gravity=SLOPE.gravity,
        slope=SLOPE.terrain.slope,
        dt=SLOPE.dt,
        stepper=SLOPE.stepper,
    )
    truth = _drive(SLOPE.replace(c_s=4.0, c_w=3.0))
    separated, paper = ViscousCoulombModel(), FrictionModel()
    predict = jax.jit(jax.vmap(separated.predict, (None, 0, 0, None)))
    one_step = predict(jnp.array([5.0, 1.0, 4.0, 3.0]), truth[:-1], ACTIONS, ctx)
    np.testing.assert_allclose(one_step, truth[1:], atol=1e-4)
    tied = jax.jit(jax.vmap(paper.predict, (None, 0, 0, None)))(
        jnp.array([5.0, 1.0]), truth[:-1], ACTIONS, ctx
    )
    np.testing.assert_array_equal(
        predict(jnp.array([5.0, 1.0, 5.0, 1.0]), truth[:-1], ACTIONS, ctx), tied
    )
    # the tied structure cannot predict the separated truth: its best mu_w on a grid
    # leaves errors far above the separated model's
    grid = jnp.stack([jnp.full(36, 5.0), jnp.linspace(0.5, 4.0, 36)], axis=1)
    on_grid = jax.jit(jax.vmap(jax.vmap(paper.predict, (None, 0, 0, None)), (0, None, None, None)))(
        grid, truth[:-1], ACTIONS, ctx
    )
    errors = np.abs(np.asarray(on_grid)[:, :, :2] - truth[None, 1:, :2]).max(axis=(1, 2))
    separated_error = float(jnp.abs(one_step[:, :2] - truth[1:, :2]).max())
    assert errors.min() > 20 * separated_error


def test_coefficients_by_name_and_bad_names():
    terrain = Terrain(mu_s=5.0, mu_w=1.0, c_w=3.0)
    assert [float(terrain.value(n)) for n in Terrain.COEFFICIENTS] == [5.0, 1.0, 5.0, 3.0]
    with pytest.raises(ValueError, match="coefficient: 'mu_x'"):
        terrain.value("mu_x")
    with pytest.raises(ValueError, match="all must be > 0"):
        ViscousCoulombModel.pinned(5.0, 1.0, 0.0, 3.0)


@pytest.mark.parametrize("degrees", [30.0, 20.0, 45.5, 0.1, 0.0])
def test_slope_in_degrees_is_the_slope_set_not_its_radians_rounding(degrees):
    # math.degrees(math.radians(30.0)) is 29.999999999999996, and a float32 slope (a
    # config file's) 20 deg comes back as 19.999998 in float32 arithmetic: both print as
    # the slope that was set
    for slope in (math.radians(degrees), jnp.float32(math.radians(degrees))):
        assert Terrain(slope=slope).slope_deg == degrees
    # a Python float keeps 15 digits, a float32 the 7 it holds
    assert Terrain(slope=math.radians(12.345678)).slope_deg == 12.345678
    assert Terrain(slope=jnp.float32(math.radians(12.345678))).slope_deg == 12.34568
