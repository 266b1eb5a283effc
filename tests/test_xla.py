"""The XLA setting of ``terralearn/_xla.py``: each of the stepper's loops compiled as one
kernel, set at import, and left to the user where they set it themselves or JAX has
started already."""

import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp

from terralearn import Scenario, _xla
from terralearn.dynamics import MoreauStepper

KEY = "xla_cpu_small_while_loop_byte_threshold"


def test_the_threshold_goes_into_the_flags_once_and_beside_other_options():
    big = _xla.SMALL_LOOP_BYTES
    assert _xla.with_threshold("") == f"--xla_backend_extra_options={KEY}={big}"
    assert _xla.with_threshold("--xla_a=1") == f"--xla_a=1 --xla_backend_extra_options={KEY}={big}"
    # into an existing map of backend options, not a second copy of the option (XLA would
    # keep one of the two)
    merged = _xla.with_threshold("--xla_backend_extra_options=foo=1 --xla_b")
    assert merged == f"--xla_backend_extra_options=foo=1,{KEY}={big} --xla_b"
    # a threshold the user set stays theirs
    own = f"--xla_backend_extra_options={KEY}=2048"
    assert _xla.with_threshold(own) == own
    assert _xla.with_threshold(_xla.with_threshold("")) == _xla.with_threshold("")


def test_the_emitters_go_in_unless_the_flags_choose_them():
    assert _xla.with_emitters("") == _xla.EMITTERS == "--xla_cpu_use_fusion_emitters=false"
    assert _xla.with_emitters("--a") == f"--a {_xla.EMITTERS}"
    for own in ("--xla_cpu_use_fusion_emitters=true", "--xla_cpu_use_fusion_emitters=false"):
        assert _xla.with_emitters(own) == own


def test_the_threshold_is_read_back_from_the_flags():
    assert _xla.threshold("") == _xla.XLA_DEFAULT == 1024
    assert _xla.threshold(f"--x --xla_backend_extra_options=foo=1,{KEY}=77") == 77
    assert _xla.threshold(_xla.with_threshold("--x")) == _xla.SMALL_LOOP_BYTES


def _stepper_text():
    """One control period's compiled program; the action is an argument, as in the closed
    loop, so that nothing of the period's setup folds to a constant."""
    scenario = Scenario.paper()
    stepper = MoreauStepper()
    state = jnp.asarray([0.0, 0.0, 0.1, 0.0, 0.3, 0.0])
    action = jnp.asarray([0.1, 0.8])

    def period(state, action):
        return stepper.step(scenario.physics, state, action, jnp.float32(0.0), scenario.dt)

    return jax.jit(period).lower(state, action).compile().as_text()


def test_the_stepper_loop_is_one_kernel_in_this_process():
    """``import terralearn`` ran before this process's JAX backend started (pytest imports
    the test modules first), so the setting is in effect, and the substep loop compiles as
    one kernel: what the speed of ``docs/learner.md`` section 12 (twenty-third round) rests
    on. A library call or scatter written into the substep would keep XLA from it."""
    assert _xla.threshold() == _xla.SMALL_LOOP_BYTES
    assert "xla_cpu_use_fusion_emitters" in os.environ["XLA_FLAGS"]
    assert 'xla_cpu_small_call="true"' in _stepper_text()


def test_the_periods_setup_runs_inside_the_loops_kernel():
    """The friction matrices (a 3 x 3 inverse and the Delassus rows: divisions) and the
    steering's and heading's cos and sin are formed in the first substep, so the program's
    top level, outside the loop's one kernel, holds neither a division nor a trigonometric
    function: before stop 50 they ran there as some 45 kernels per call (``docs/learner.md``
    section 12, twenty-seventh round)."""
    text = _stepper_text()
    computations = dict(re.findall(r"\n(?:ENTRY )?%?([\w.\-]+) [^\n]*\{\n(.*?)\n\}", text, re.S))
    entry = re.search(r"\nENTRY %?([\w.\-]+)", text).group(1)
    # the top level's kernels: its fusions' computations (the loop is a call, not a fusion)
    fused = re.findall(r"= [^\n]* fusion\([^\n]*calls=%?([\w.\-]+)", computations[entry])
    assert fused and 'xla_cpu_small_call="true"' in text
    top = computations[entry] + "".join(computations[name] for name in fused)
    for op in (" sine(", " cosine(", " divide("):
        assert op not in top, op


def _run(code, flags):
    env = {**os.environ, "XLA_FLAGS": flags}
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.strip().splitlines()


def test_a_users_threshold_and_a_started_backend_are_left_alone():
    # XLA's own threshold, set by the user: kept (the emitters, not set, added), and the
    # substep loop stays XLA's loop
    own = f"--xla_backend_extra_options={KEY}=1024"
    out = _run(
        f"import os, sys; sys.path.insert(0, {os.path.dirname(__file__)!r}); import test_xla as t;"
        " print(os.environ['XLA_FLAGS']);"
        " print('xla_cpu_small_call' in t._stepper_text())",
        own,
    )
    assert out[-2:] == [f"{own} {_xla.EMITTERS}", "False"]
    # a process whose JAX backend started before terralearn came: its flags are XLA's
    # already, and terralearn does not pretend otherwise
    out = _run(
        "import os, jax; jax.devices(); import terralearn;"
        " print(repr(os.environ['XLA_FLAGS'])); print(terralearn._xla.threshold())",
        "--xla_cpu_use_fusion_emitters=false",
    )
    assert out[-2:] == ["'--xla_cpu_use_fusion_emitters=false'", "1024"]
