import contextlib
import fcntl
import os
import sys

import jax
import pytest

# XLA's CPU compiler with its classic emitters, not the fusion emitters (the default): the
# suite's cold compiles take about a third less time (the default learner's online step: 29 s
# -> 20 s in one process, one core) and the programs run about 10% slower, so `make run`, the
# benchmarks and a rover keep the default. Set before JAX starts its CPU backend (it reads the
# flags then), and inherited by the command-line tests' subprocesses; the persistent cache
# keys its programs by the flags, so they never mix with the default's.
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_cpu_use_fusion_emitters" not in _flags:
    os.environ["XLA_FLAGS"] = f"{_flags} --xla_cpu_use_fusion_emitters=false".strip()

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
