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


def _older(path, out, version):
    """``path``'s state as a file of an older ``version`` wrote it: without the probing
    state (versions 1 and 2) and the periods (version 1)."""
    import io
    import json

    with np.load(path, allow_pickle=False) as archive:
        header = json.loads(archive["header"].tobytes())
        arrays = [archive[f"leaf_{i}"] for i in range(len(header["layout"]))]
    lacks = {"[1].probe_clock", "[1].probe_hold", "[1].gated_run", "[1].identified"}
    if version == 1:
        lacks.add("[1].periods")
    keep = [i for i, entry in enumerate(header["layout"]) if entry[0] not in lacks]
    assert len(keep) == len(arrays) - len(lacks)
    header["layout"] = [header["layout"][i] for i in keep]
    header["version"] = version
    buffer = io.BytesIO()
    leaves = {f"leaf_{j}": arrays[i] for j, i in enumerate(keep)}
    np.savez(buffer, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **leaves)
    out.write_bytes(buffer.getvalue())
    return out


@pytest.mark.parametrize("version", [1, 2])
def test_an_older_file_reads_with_what_it_lacks_as_it_was_then(saved, tmp_path, version):
    # version 1 lacks LearnerState.periods (every period was dt then), versions 1 and 2 the
    # probing state (zero: nothing probed, a learner without probing holds it so); read
    # back, every other array is the saved one
    scenario, online, state, path = saved
    restored, time = online.restore(_older(path, tmp_path / "old.npz", version))
    assert time == pytest.approx(12.4)
    _same(restored, state)  # the saved state held dt and zeros as well (a fresh one)
    np.testing.assert_array_equal(np.asarray(restored[1].periods), np.float32(scenario.dt))
    assert not np.asarray(restored[1].identified).any()


def test_a_file_of_an_unknown_version_is_refused_naming_it(saved, tmp_path):
    import json

    scenario, online, state, path = saved
    old = _older(path, tmp_path / "v2.npz", 2)
    with np.load(old, allow_pickle=False) as archive:
        header = json.loads(archive["header"].tobytes())
        arrays = {name: archive[name] for name in archive.files if name != "header"}
    header["version"] = 99
    bad = tmp_path / "v99.npz"
    np.savez(bad, header=np.frombuffer(json.dumps(header).encode(), np.uint8), **arrays)
    with pytest.raises(ValueError, match="unsupported terralearn learner state version 99"):
        online.restore(bad)
