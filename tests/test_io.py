import os
import stat

from terralearn._io import atomic_write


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
