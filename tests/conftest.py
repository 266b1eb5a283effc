import contextlib
import fcntl
import os
import subprocess
import sys

# XLA's CPU compiler with its older loop-fusion emitters: the suite's time is mostly the
# compilation of learner programs (about 980 of its 1,680 worker-seconds on this project's
# 2-core machine, 2026-12-21), and these emitters compile a learner's closed loop in about
# 30% less time with the same run time (13.2 against 18.3 s, 0.62 against 0.60 s for 300
# steps, three interleaved pairs, docs/learner.md section 12). Tests only: the package
# leaves the compiler's defaults alone. Set here, before jax starts its backend, so that the
# xdist workers and the command-line tests' subprocesses inherit it; skipped where this
# jaxlib does not know the flag (XLA aborts on an unknown one) or XLA_FLAGS names it.
_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _with_flag(flags: str) -> str | None:
    if "xla_cpu_use_fusion_emitters" in flags:
        return None
    flags = f"{flags} {_FLAG}".strip()
    probe = subprocess.run(
        [sys.executable, "-c", "import jax; jax.devices()"],
        env={**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"},
        capture_output=True,
    )
    return flags if probe.returncode == 0 else None


_flags = _with_flag(os.environ.get("XLA_FLAGS", ""))
if _flags is not None:
    os.environ["XLA_FLAGS"] = _flags

import jax  # noqa: E402
import pytest  # noqa: E402

# Persistent compilation cache: repeated test runs skip most XLA compilation.
jax.config.update(
    "jax_compilation_cache_dir",
    os.environ.get(
        "JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".cache", "jax")
    ),
)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

# Make the independent references in tests/reference importable.
sys.path.insert(0, os.path.dirname(__file__))


@contextlib.contextmanager
def _held(path):
    with open(path, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


@pytest.fixture(scope="session")
def shared_program(tmp_path_factory):
    """``with shared_program(name):`` around the first call of a program that tests on
    either xdist worker share (the same compiled closed loop on traced values): whoever
    gets there first compiles it and writes the persistent cache, the other waits and loads
    it, instead of both compiling it side by side (half a minute of two cores each, for a
    learner's loop)."""
    root = tmp_path_factory.getbasetemp().parent  # one folder for every worker
    return lambda name: _held(root / f"program-{name}.lock")
