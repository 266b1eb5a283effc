"""The benchmark scripts' argument errors: one line naming the argument, exit status 2."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize(
    "module, args, name",
    [
        ("best_gains", ["--terrains", "moon"], "--terrains"),
        ("best_gains", ["--objective", "x"], "--objective"),
        ("best_gains", ["--policy", "pid"], "--policy"),
        ("best_gains", ["--popsize", "0"], "--popsize"),
        ("learner_eval", ["--terrains", "paper,moon"], "--terrains"),
        ("learner_eval", ["--truth-substeps", "0"], "--truth-substeps"),
        ("learner_eval", ["--seeds", "-1"], "--seeds"),
        ("learner_eval", ["--model-pose-update", "rk4"], "--model-pose-update"),
        ("learner_eval", ["--desired-speed", "0"], "--desired-speed"),
        ("learner_eval", ["--desired-speed", "nan"], "--desired-speed"),
        ("oracle", ["--terrains", "moon"], "--terrains"),
        ("oracle", ["--horizon", "0"], "--horizon"),
        ("oracle", ["--substeps", "0"], "--substeps"),
    ],
)
def test_bad_arguments_are_one_line_exit_2(module, args, name):
    proc = subprocess.run(
        [sys.executable, "-m", f"benchmarks.{module}", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and name in lines[0] and "Traceback" not in proc.stderr
