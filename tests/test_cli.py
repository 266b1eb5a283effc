import json
import subprocess
import sys

import pytest


def _run(*args):
    return subprocess.run(
        [sys.executable, "-m", "terralearn.cli", *args], capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize(
    "args, name",
    [
        (["--controller", "magic"], "--controller"),
        (["--laps", "0"], "--laps"),
        (["--laps", "two"], "--laps"),
        (["--slope", "60"], "--slope"),
        (["--slope", "-1"], "--slope"),
        (["--mu-s", "-0.5"], "--mu-s"),
        (["--mu-w", "abc"], "--mu-w"),
        (["--mu-w", "nan"], "--mu-w"),
        (["--controller", "nn", "--network", "/nonexistent/net.eqx"], "--network"),
        (["--controller", "baseline", "--network", "x.eqx"], "--network"),
        (["--controller", "nn", "--save-network", "/nonexistent/dir/net.eqx"], "--save-network"),
        (["--controller", "nn", "--network", "pyproject.toml"], "--network"),
        (["--controller", "baseline", "--known-friction"], "--known-friction"),
        (["--controller", "ga", "--known-friction", "--mu-w", "0"], "--known-friction"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, name):
    proc = _run("run", *args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and name in lines[0]
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_run_json_keys():
    proc = _run("run", "--controller", "baseline", "--laps", "1", "--seed", "2", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in ("controller", "seed", "laps", "sim_time_s", "J_r", "J_v", "J_tot", "wall_s"):
        assert key in out
    assert out["controller"] == "baseline" and out["seed"] == 2 and out["laps"] == 1
    assert out["J_tot"] == pytest.approx(out["J_r"] + out["J_v"], rel=1e-6)


def test_run_ga_json_keys():
    proc = _run("run", "--controller", "ga", "--laps", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in (
        "mu_s_hat",
        "mu_w_hat",
        "mu_s_ci",
        "mu_w_ci",
        "mu_s_identifiable",
        "mu_w_identifiable",
        "T_c_dynamics",
        "T_c_control",
        "switch_time_s",
        "step_ms_p50",
        "step_ms_p99",
        "K",
    ):
        assert key in out
    assert len(out["mu_w_ci"]) == 2 and out["mu_w_ci"][0] <= out["mu_w_hat"] <= out["mu_w_ci"][1]
    assert len(out["K"]) == 2 and len(out["K"][0]) == 3
    assert out["step_ms_p50"] > 0 and out["laps"] == 1


def test_nn_trains_saves_and_reloads_the_same_network(tmp_path):
    path = tmp_path / "net.eqx"
    common = ("run", "--controller", "nn", "--laps", "1", "--seed", "1", "--json")
    trained = _run(*common, "--save-network", str(path))
    assert trained.returncode == 0, trained.stderr
    loaded = _run(*common, "--network", str(path))
    assert loaded.returncode == 0, loaded.stderr
    a, b = json.loads(trained.stdout), json.loads(loaded.stdout)
    for key in ("controller", "laps", "J_r", "J_v", "J_tot", "train_wall_s", "step_ms_p50"):
        assert key in a
    assert a["train_wall_s"] > 0 and b["train_wall_s"] == 0
    assert a["completed"] and (a["J_r"], a["J_v"]) == (b["J_r"], b["J_v"])
