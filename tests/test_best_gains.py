"""``benchmarks/best_gains.py``: its on-track start (argument errors:
``tests/test_benchmark_cli.py``)."""

import numpy as np
import pytest

from benchmarks.best_gains import TERRAINS, on_track_start, scenario_for, spells_beyond
from terralearn.tracks import nearest


def test_on_track_start_is_on_the_track_at_the_desired_speed_along_it():
    scenario = on_track_start(scenario_for(TERRAINS["skid"]))
    start = np.asarray(scenario.start)
    near = nearest(scenario.track, scenario.start[:2])
    assert abs(float(near.signed_distance)) < 1e-6
    velocity = start[2:4]
    assert np.linalg.norm(velocity) == pytest.approx(float(scenario.desired_speed))
    # moving along the track's driving direction, heading along the velocity
    assert float(np.asarray(near.tangent) @ velocity) == pytest.approx(0.2, abs=1e-3)
    assert np.allclose([np.cos(start[4]), np.sin(start[4])], velocity / 0.2, atol=1e-6)


def test_spells_beyond_the_band_count_each_excursion_once():
    d = [0.0, 0.06, -0.07, 0.01, 0.02, -0.09, 0.0, 0.051]
    assert spells_beyond(d) == 3  # steps 1-2 (either side), 5, 7
    assert spells_beyond([0.1, 0.1, 0.0]) == 1 and spells_beyond([]) == 0
