"""Checkpoints of the online learner (``terralearn.learn.checkpoint``): what a file holds,
and the files it refuses. That a restored state resumes bit for bit is tested beside the
other online tests (``tests/learn/test_learner.py``), on their compiled step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn import Scenario
from terralearn.learn import (
    Learner,
    LearnerConfig,
    OnlineLearner,
    ViscousCoulombModel,
    checkpoint,
)


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    scenario = Scenario.paper()
    online = OnlineLearner(
        learner=Learner.for_scenario(scenario, LearnerConfig()), scenario=scenario
    )
    state = online.init(jax.random.key(3), jnp.asarray([0.1, -0.2, 0.3]))
    path = tmp_path_factory.mktemp("checkpoint") / "rover.npz"
    online.save(path, state, 12.4, {"rover": "R1", "site": "dune 3"})
    return scenario, online, state, path


def _same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        if checkpoint._is_key(x):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # NaN == NaN here


def test_a_saved_state_reads_back_unchanged_with_its_time_and_header(saved):
    scenario, online, state, path = saved
    restored, time = online.restore(path)
    _same(restored, state)
    assert time == pytest.approx(12.4)
    header = checkpoint.read_header(path)
    assert header["metadata"] == {"rover": "R1", "site": "dune 3"}
    assert header["model"] == "FrictionModel" and header["names"] == ["mu_s", "mu_w"]
    est = online.learner.estimates(state[1])
    mu_w = header["coefficients"]["mu_w"]
    assert mu_w["value"] == pytest.approx(float(est.value[1]))
    assert mu_w["ci95"] == pytest.approx([float(est.low[1]), float(est.high[1])])
    assert mu_w["identifiable"] is False  # nothing learned yet
    # no gains act before the first generation: null, not NaN, in the JSON header
    assert header["gains"]["K"] == [[None] * 3] * 2
    assert header["gains"]["rows"] == list(online.learner.policy.rows)


def test_a_state_of_another_learner_is_refused_naming_the_difference(saved):
    scenario, online, state, path = saved
    other_size = OnlineLearner(
        learner=Learner.for_scenario(scenario, LearnerConfig(control_size=16)), scenario=scenario
    )
    with pytest.raises(ValueError, match=r"another learner layout: .*control.*members"):
        other_size.restore(path)
    other_model = OnlineLearner(
        learner=Learner.for_scenario(scenario, LearnerConfig(), model=ViscousCoulombModel()),
        scenario=scenario,
    )
    with pytest.raises(ValueError, match="coefficients mu_s, mu_w, this learner's has mu_s"):
        other_model.restore(path)


def test_files_that_are_not_whole_states_are_refused(saved, tmp_path):
    scenario, online, state, path = saved
    with pytest.raises(ValueError, match="not a terralearn learner state"):
        online.restore("pyproject.toml")
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(ValueError, match=str(truncated)):
        online.restore(truncated)
    with pytest.raises(ValueError, match="metadata"):
        online.save(tmp_path / "bad.npz", state, 0.0, {"when": object()})
    # an interrupted or refused save leaves nothing behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["truncated.npz"]


def test_a_version_1_file_reads_with_every_period_the_nominal_one(saved, tmp_path):
    # version 1 (before LearnerState.periods): the same archive without that array; read
    # back, every other array is the saved one and the periods are dt, which they were then
    import io
    import json

    scenario, online, state, path = saved
    with np.load(path, allow_pickle=False) as archive:
        header = json.loads(archive["header"].tobytes())
        arrays = {name: archive[name] for name in archive.files if name != "header"}
    index = [entry[0] for entry in header["layout"]].index("[1].periods")
    old = [arrays[f"leaf_{i}"] for i in range(len(header["layout"])) if i != index]
    header["version"] = 1
    header["layout"] = [e for i, e in enumerate(header["layout"]) if i != index]
    buffer = io.BytesIO()
    leaves = {f"leaf_{i}": a for i, a in enumerate(old)}
    np.savez(buffer, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **leaves)
    v1 = tmp_path / "v1.npz"
    v1.write_bytes(buffer.getvalue())
    restored, time = online.restore(v1)
    assert time == pytest.approx(12.4)
    _same(restored, state)  # the saved periods were dt as well (a fresh state)
    np.testing.assert_array_equal(np.asarray(restored[1].periods), np.float32(scenario.dt))
    # a version this code does not know is refused, naming it
    header["version"] = 99
    buffer = io.BytesIO()
    np.savez(buffer, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **leaves)
    (tmp_path / "v99.npz").write_bytes(buffer.getvalue())
    with pytest.raises(ValueError, match="unsupported terralearn learner state version 99"):
        online.restore(tmp_path / "v99.npz")
