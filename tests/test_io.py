import os
import stat

import numpy as np
import pytest

from terralearn._io import MAX_GAP_PERIODS, atomic_write, log_on_grid


def test_an_atomic_write_gives_the_permissions_a_plain_open_would(tmp_path):
    # mkstemp's temporary file is owner-only; the written file must not stay so
    path = tmp_path / "state.npz"
    old = os.umask(0o027)
    try:
        atomic_write(path, b"first")
        with open(tmp_path / "plain", "wb"):
            pass
    finally:
        os.umask(old)
    mode = stat.S_IMODE(path.stat().st_mode)
    assert mode == stat.S_IMODE((tmp_path / "plain").stat().st_mode) == 0o640
    # a replaced file keeps its own permissions, and no temporary file is left behind
    os.chmod(path, 0o600)
    atomic_write(path, b"second")
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and path.read_bytes() == b"second"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain", "state.npz"]


def test_a_log_is_placed_on_the_control_period_grid_with_its_lost_rows_filled():
    # rows at periods 0, 1, 4, 5 (jittered by up to a fifth of a period): periods 2 and 3
    # were dropped, so they have no measurement and the action of period 1, held
    times = np.array([10.0, 10.21, 10.79, 11.0])
    z = np.arange(12.0).reshape(4, 3)
    applied = np.array([[0.1, 1.0], [0.2, 2.0], [0.3, 3.0], [0.4, 4.0]])
    grid_z, grid_a, filled, durations = log_on_grid(z, applied, times, 0.2)
    assert filled.tolist() == [False, False, True, True, False, False]
    # by the log's clock: periods 1 and 5 follow a row, the others a dropped row (or none)
    np.testing.assert_allclose(durations, [0.2, 0.21, 0.2, 0.2, 0.2, 0.21])
    on_grid = log_on_grid(z, applied, 10.0 + 0.2 * np.array([0, 1, 4, 5]), 0.2)
    assert on_grid[3] is None  # every period dt: the untimed replay
    np.testing.assert_array_equal(grid_z[~filled], z)
    assert np.all(np.isnan(grid_z[filled]))
    np.testing.assert_array_equal(grid_a, applied[[0, 1, 1, 1, 2, 3]])
    for bad, message in (
        ([0.0, 0.2, 0.5, 0.6], "row 2: time 0.5 s is 0.50 periods off"),
        ([0.0, 0.2, 0.2, 0.4], "row 2: time 0.2 s is not a control period after row 1"),
        ([0.0, 0.2, 0.4, 0.4 + 0.2 * (MAX_GAP_PERIODS + 1)], "row 3: time 200.6 s is 1001"),
        ([0.0, np.nan, 0.4, 0.6], "row 1: time is not finite"),
        ([0.0, 0.1, 0.2, 0.3], "time column steps by 0.1 s, the control period is 0.2 s"),
    ):
        with pytest.raises(ValueError, match=message):
            log_on_grid(z, applied, np.array(bad), 0.2)
