"""The neural-network comparator (paper Section IV.C): data, fits, distillation, files."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn.experiment.run import baseline_controller, default_steps, simulate
from terralearn.learn import neural
from terralearn.scenario import Scenario

SMALL = neural.NetworkConfig(episodes=96, episode_steps=20, train_steps=1500, width=32)

# one worker trains the module's network (split over two, both would)
pytestmark = pytest.mark.xdist_group("neural")


@pytest.fixture(scope="module")
def scenario():
    return Scenario.paper()


@pytest.fixture(scope="module")
def data(scenario):
    return neural.explore(jax.random.key(0), scenario, SMALL)


@pytest.fixture(scope="module")
def trained(scenario, data):
    return neural.fit(jax.random.key(1), scenario, data, SMALL)


def test_stage1_data_shapes_and_finite(scenario):
    config = neural.NetworkConfig(episodes=32, episode_steps=12, burn_in=3)
    data = neural.explore(jax.random.key(1), scenario, config)
    n = 32 * (12 - 3 - 1)
    assert data.s.shape == (n, len(neural.FEATURES))
    assert data.a.shape == (n, 2) and data.c.shape == (n,) and data.s_next.shape == data.s.shape
    for x in (data.s, data.a, data.c, data.s_next):
        assert np.all(np.isfinite(np.asarray(x)))
    # costs are Eq. 19 of the next features; actions stay in the exploration box
    np.testing.assert_allclose(data.c, neural.cost(config, data.s_next), rtol=1e-6)
    max_steer = float(scenario.vehicle.max_steer)
    assert np.all(np.abs(np.asarray(data.a[:, 0])) <= max_steer + 1e-6)
    assert np.all((data.a[:, 1] >= 0) & (data.a[:, 1] <= config.max_explore_wheel_rate + 1e-6))
    # the episodes start spread around the track: both sides are visited
    assert float(jnp.min(data.s[:, 1])) < -0.2 and float(jnp.max(data.s[:, 1])) > 0.2


def test_cost_network_beats_constant_predictor_on_held_out(trained):
    _, diagnostics = trained
    # a constant predictor's mean squared error is the variance of the held-out costs
    assert diagnostics["cost_mse_held_out"] < 0.1 * diagnostics["cost_var_held_out"]


def test_distilled_policy_reproduces_stage2_actions(scenario, data, trained):
    comparator, _ = trained
    low, high = neural._action_box(scenario, SMALL)
    targets = neural.greedy_actions(comparator.cost_network, data.s, low, high, SMALL)
    predicted = jax.vmap(comparator.policy_network)(data.s)
    error = np.abs(np.asarray(predicted - targets)) / np.asarray(high - low)
    constant = np.abs(np.asarray(targets - jnp.median(targets, axis=0))) / np.asarray(high - low)
    assert np.median(error, axis=0).max() < 0.05
    assert error.mean() < 0.5 * constant.mean()  # far better than the best constant action


def test_greedy_action_minimises_the_cost_network(scenario, trained):
    comparator, _ = trained
    low, high = neural._action_box(scenario, SMALL)
    s = jnp.array([[0.1, -0.2, 0.15, 0.1, 1.0, 0.0], [-0.2, 0.1, -0.1, -0.05, 0.0, -1.0]])
    best = neural.greedy_actions(comparator.cost_network, s, low, high, SMALL)
    dense = neural.candidate_grid(low, high, neural.NetworkConfig(steer_candidates=61))
    for i in range(2):
        values = jax.vmap(lambda a, i=i: comparator.cost_network(s[i], a))(dense)
        assert float(comparator.cost_network(s[i], best[i])) <= float(values.min()) + 1e-4


def test_save_load_round_trip_is_exact(tmp_path, trained):
    comparator, _ = trained
    path = tmp_path / "net.eqx"
    neural.save(path, comparator, {"note": "test"})
    loaded = neural.load(path)
    assert loaded.config == comparator.config
    assert loaded.exploration_time_s == comparator.exploration_time_s
    for a, b in zip(jax.tree.leaves(comparator), jax.tree.leaves(loaded), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert neural.read_header(path)["metadata"] == {"note": "test"}


def test_load_rejects_foreign_and_truncated_files(tmp_path, trained):
    comparator, _ = trained
    foreign = tmp_path / "foreign.eqx"
    foreign.write_bytes(b"not a network\n")
    with pytest.raises(ValueError, match="not a terralearn network"):
        neural.load(foreign)
    good = tmp_path / "net.eqx"
    neural.save(good, comparator)
    truncated = tmp_path / "truncated.eqx"
    truncated.write_bytes(good.read_bytes()[:-100])
    with pytest.raises(ValueError, match="corrupt"):
        neural.load(truncated)


def test_network_tracks_better_than_baseline(scenario, trained):
    comparator, _ = trained
    steps = default_steps(scenario, 1)
    key, laps = jax.random.key(5), jnp.asarray(1.0)
    network = simulate(scenario, comparator.controller(), key, laps, steps)
    baseline = simulate(scenario, baseline_controller(), key, laps, steps)
    assert bool(network.metrics.completed)
    assert float(network.metrics.J_tot) < 0.5 * float(baseline.metrics.J_tot)
    assert np.all(np.asarray(network.trace.acted)[np.asarray(network.trace.active)] == 2)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="episodes"):
        neural.NetworkConfig(episodes=0)
    with pytest.raises(ValueError, match="burn_in"):
        neural.NetworkConfig(episode_steps=5, burn_in=5)
