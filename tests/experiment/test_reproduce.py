"""``terralearn reproduce`` and ``terralearn report``: a tiny run (2 seeds, 1 lap)."""

import contextlib
import io
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from terralearn.experiment import config as experiment_config

TINY = """
[run]
seeds = 2
laps = 1

[network]
episodes = 64
train_steps = 600
width = 32
"""


# one worker runs the whole module, so that its tiny reproduction (the module fixture, about
# two minutes) runs once, not once per worker (`make test` passes `--dist loadgroup`)
pytestmark = pytest.mark.xdist_group("reproduce")


def _cli(*args, **kwargs):
    return subprocess.run(
        [sys.executable, "-m", "terralearn.cli", *args],
        capture_output=True,
        text=True,
        timeout=900,
        **kwargs,
    )


def _main(*args):
    """``terralearn ARGS`` run by its entry point in this process: ``(exit status, stdout,
    stderr)``. A second reproduction here reuses the first one's compiled programs (a
    subprocess traces, lowers and loads them all again from the persistent cache: about 45
    s of the tiny run's 70 on a 2-core host); the tests of a kill run the command itself."""
    from terralearn import cli

    out, err = io.StringIO(), io.StringIO()
    handler = signal.getsignal(signal.SIGTERM)  # main() handles a kill as Ctrl-C
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = cli.main([str(a) for a in args])
    finally:
        signal.signal(signal.SIGTERM, handler)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("reproduce")
    config = folder / "tiny.toml"
    config.write_text(TINY)
    out = folder / "run"
    code, stdout, stderr = _main("reproduce", "--config", config, "--out", out)
    assert code == 0, stderr
    assert "Table 3" in stdout
    return out


def _results(folder):
    runs = json.loads((folder / "results" / "runs.json").read_text())
    keep = ("controller", "seed", "laps", "completed", "sim_time_s", "J_r", "J_v", "J_tot")
    return [{k: r[k] for k in keep} for r in runs]


def test_run_directory_contents(run_dir):
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["complete"] and manifest["seeds"] == [0, 1]
    assert manifest["config"]["network"]["episodes"] == 64
    for key in ("versions", "machine", "start_time", "end_time", "command"):
        assert key in manifest
    assert manifest["versions"]["jax"]
    runs = json.loads((run_dir / "results" / "runs.json").read_text())
    assert sorted((r["controller"], r["seed"]) for r in runs) == [
        (c, s) for c in ("baseline", "ga", "nn") for s in (0, 1)
    ]
    for controller in ("baseline", "ga", "nn"):
        table = pq.read_table(run_dir / "traces" / f"{controller}.parquet")
        assert {"seed", "time", "x", "y", "distance", "speed_error", "step_compute_ms"} <= set(
            table.column_names
        )
        assert set(table.column("seed").to_pylist()) == {0, 1}
    ga = pq.read_table(run_dir / "traces" / "ga.parquet")
    columns = {"mu_w_hat", "mu_w_low", "mu_w_high", "K_00", "K_12", "stalled", "probing"}
    assert columns | {"ground_changed"} <= set(ga.column_names)
    # probing is off by default: no probe, no change of ground
    assert not any(ga.column("probing").to_pylist())
    assert not any(ga.column("ground_changed").to_pylist())
    tables = json.loads((run_dir / "tables.json").read_text())
    for name in ("table3", "table4", "table5", "table6"):
        assert name in tables
    row = tables["table3"]["rows"]["J_tot"]
    assert row["baseline"]["paper"] == 2041 and row["baseline"]["measured"]["n"] == 2
    report = (run_dir / "report.md").read_text()
    assert "Table 6" in report and "mu_w" in report
    for figure in ("fig4_trajectories", "fig5_distance_error", "fig6_speed_error"):
        assert (run_dir / "figures" / f"{figure}.png").stat().st_size > 1000
    assert (run_dir / "figures" / "fig7_compute_per_step.png").exists()
    assert (run_dir / "figures" / "fig8_coefficients.png").exists()
    assert not list(run_dir.parent.glob("run.partial-*"))


def test_report_remakes_identical_tables(run_dir):
    before = (run_dir / "tables.json").read_bytes(), (run_dir / "report.md").read_bytes()
    (run_dir / "tables.json").unlink()
    code, _, stderr = _main("report", run_dir)
    assert code == 0, stderr
    assert ((run_dir / "tables.json").read_bytes(), (run_dir / "report.md").read_bytes()) == before


def test_refuses_to_overwrite_and_force_gives_the_same_numbers(run_dir, tmp_path):
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    before = _results(run_dir)
    code, _, stderr = _main("reproduce", "--config", config, "--out", run_dir)
    assert code == 2 and "--out" in stderr and "--force" in stderr
    assert len(stderr.strip().splitlines()) == 1
    assert _results(run_dir) == before
    code, _, stderr = _main("reproduce", "--config", config, "--out", run_dir, "--force")
    assert code == 0, stderr
    assert _results(run_dir) == before  # same seeds and configuration: same numbers


CONFIG_ERRORS = [
    ("[learner]\nwindw = 3\n", "learner.windw"),
    ("[learner]\ncrossover_rate = 1.5\n", "learner.crossover_rate"),
    ("[learner]\nconflict_ratio = 2.0\n", "learner.conflict_ratio"),
    ("[learner]\nchallengers = -1\n", "learner.challengers"),
    ("[learner]\nline_challengers = -2\n", "learner.line_challengers"),
    ("[learner]\nline_ratio = 1.5\n", "learner.line_ratio"),
    ("[learner]\nstall_speed = 1.5\n", "learner.stall_speed"),
    ("[learner]\ninterval_floor = 0.05\n", "learner.interval_floor"),
    ("[learner]\ninnovation_gate = 0.0\n", "learner.innovation_gate"),
    ("[learner]\nrange_factor = 1.0\n", "learner.range_factor"),
    ("[learner]\nrange_test = 1\n", "learner.range_test"),
    ("[learner]\nprobe_after = -1.0\n", "learner.probe_after"),
    ("[learner]\nprobe_time = 0.0\n", "learner.probe_time"),
    ("[learner]\nchange_steps = 0\n", "learner.change_steps"),
    ("[scenario]\nslope_deg = 75.0\n", "scenario.slope_deg"),
    ("[scenario]\nc_w = -3.0\n", "scenario.c_w"),
    ("[scenario]\nknown_state = 1\n", "scenario.known_state"),
    ("[scenario]\ndt = true\n", "scenario.dt"),
    ('[learner]\nevidence_center = "mean"\n', "learner.evidence_center"),
    ("[scenario.vehicle]\nmass = -1.0\n", "scenario.vehicle.mass"),
    ('[scenario.stepper]\npose_update = "rk4"\n', "scenario.stepper.pose_update"),
    ("[scenario.stepper]\nsubsteps = 0\n", "scenario.stepper.substeps"),
    ("[learner]\nmodel_substeps = -1\n", "learner.model_substeps"),
    ("[learner]\nmodel_sweeps = -1\n", "learner.model_sweeps"),
    ('[learner]\nmodel_sweeps = "fast"\n', "learner.model_sweeps"),
    ("[learner]\nmodel_sweeps = 2.5\n", "learner.model_sweeps"),
    ("[network]\nepisodes = 0\n", "network.episodes"),
    ("[tables]\nx = 1\n", "tables"),
    # more laps than a run's int32 step count holds (2,216,596 of the paper's track)
    ("[run]\nlaps = 3000000\n", "run.laps"),
    ("[run\n", "invalid TOML"),
]


@pytest.mark.parametrize("text, key", CONFIG_ERRORS)
def test_config_errors_name_the_key(tmp_path, capsys, text, key):
    # the command's entry point in this process (its package is loaded already); the test
    # below runs two of them as the command itself
    from terralearn import cli

    config = tmp_path / "bad.toml"
    config.write_text(text)
    out = tmp_path / "out"
    handler = signal.getsignal(signal.SIGTERM)  # main() handles a kill as Ctrl-C
    try:
        code = cli.main(["reproduce", "--config", str(config), "--out", str(out)])
    finally:
        signal.signal(signal.SIGTERM, handler)
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and key in lines[0]
    assert not out.exists()


@pytest.mark.parametrize("text, key", [CONFIG_ERRORS[0], CONFIG_ERRORS[-1]])
def test_config_errors_exit_2_from_the_command(tmp_path, text, key):
    config = tmp_path / "bad.toml"
    config.write_text(text)
    out = tmp_path / "out"
    proc = _cli("reproduce", "--config", str(config), "--out", str(out))
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in proc.stderr
    assert not out.exists()


def test_config_parse_applies_every_table():
    config = experiment_config.parse(
        {
            "run": {"seeds": 3},
            "scenario": {
                "slope_deg": 20.0,
                "mu_w": 0.6,
                "c_w": 2.5,
                "known_state": True,
                "vehicle": {"mass": 2.0},
                "stepper": {"pose_update": "euler", "substeps": 400},
            },
            "baseline": {"speed_gain": 5.0},
            "learner": {
                "model_substeps": 100,
                "model_sweeps": 8,
                "window": 6,
                "challengers": 0,
                "range_test": False,
                "state_weights": [1, 1, 0, 0, 1, 0],
            },
            "network": {"episodes": 32},
        }
    )
    assert config.run.seeds == 3 and config.baseline.speed_gain == 5.0
    assert config.scenario.stepper.pose_update == "euler"
    assert config.scenario.known_state is True and config.to_dict()["scenario"]["known_state"]
    assert config.scenario.stepper.substeps == 400 and config.learner.model_substeps == 100
    assert config.learner.model_sweeps == 8 and config.to_dict()["learner"]["model_sweeps"] == 8
    assert config.to_dict()["scenario"]["stepper"]["pose_update"] == "euler"
    assert abs(float(config.scenario.terrain.slope) - 0.349066) < 1e-5
    assert float(config.scenario.vehicle.mass) == 2.0 and config.learner.window == 6
    # the viscous part apart from the Coulomb mu_w; mu_s's left tied (docs/model.md)
    terrain = config.scenario.terrain
    assert float(terrain.value("c_w")) == 2.5 and float(terrain.value("mu_w")) == np.float32(0.6)
    assert terrain.c_s is None and float(terrain.value("c_s")) == float(terrain.mu_s)
    assert config.to_dict()["scenario"]["c_w"] == 2.5 and "c_s" not in config.to_dict()["scenario"]
    assert config.learner.challengers == 0  # 0 disables the challengers
    assert config.learner.range_test is False
    assert config.network.episodes == 32
    assert config.to_dict()["learner"]["state_weights"] == [1.0, 1.0, 0.0, 0.0, 1.0, 0.0]


def test_learner_grid_is_every_combination_checked_as_a_learner_table():
    learner = experiment_config.LearnerConfig()
    grid = experiment_config.learner_grid(
        learner, {"conflict_ratio": [0.1, 0.25], "line_ratio": [0.8, 0.85, 0.9]}
    )
    assert grid == [
        {"conflict_ratio": c, "line_ratio": r} for c in (0.1, 0.25) for r in (0.8, 0.85, 0.9)
    ]
    varied = experiment_config.varied_settings(learner)
    assert "interval_floor" in varied and "window" not in varied and "state_weights" not in varied
    for grid, message in (
        ({"window": [4.0, 6.0]}, "learner.window: a static or non-scalar setting"),
        ({"state_weights": [1.0]}, "learner.state_weights: a static or non-scalar setting"),
        ({"speed": [1.0]}, "learner.speed: unknown"),
        ({"conflict_ratio": [0.5, 2.0]}, "learner.conflict_ratio: must be <= 1, got 2.0"),
        # a combination that breaks a check between two settings
        (
            {"interval_floor": [0.01, 0.06]},
            "learner.interval_floor: must be < learner.identifiable_rel_width",
        ),
    ):
        with pytest.raises(experiment_config.ConfigError) as error:
            experiment_config.learner_grid(learner, grid)
        assert str(error.value).startswith(message), error.value


def test_unwritable_output_is_refused(tmp_path):
    not_a_folder = tmp_path / "file.txt"
    not_a_folder.write_text("x")
    proc = _cli("reproduce", "--out", str(not_a_folder / "run"))
    assert proc.returncode == 2 and "--out" in proc.stderr and "cannot write" in proc.stderr
    # a folder that takes no new directory even from root (refused before any work, not by
    # a traceback once the runs are done)
    if os.path.isdir("/proc"):
        code, stdout, stderr = _main("reproduce", "--out", "/proc/run")
        assert code == 2 and stdout == "" and len(stderr.strip().splitlines()) == 1
        assert stderr.startswith("terralearn reproduce: error: argument --out: cannot write")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if os.access(locked, os.W_OK):
            pytest.skip("running as a user who can write anywhere (root)")
        proc = _cli("reproduce", "--out", str(locked / "run"))
        assert proc.returncode == 2 and "--out" in proc.stderr
    finally:
        locked.chmod(0o700)


def test_interrupt_leaves_no_report_and_names_the_partial_results(tmp_path):
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "terralearn.cli", "reproduce", "--config", str(config)]
        + ["--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while not list(tmp_path.glob("run.partial-*/manifest.json")) and time.time() < deadline:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 130, stderr
    assert "partial results" in stderr
    partial = list(tmp_path.glob("run.partial-*"))
    assert len(partial) == 1 and str(partial[0]) in stderr
    assert not out.exists() and not (partial[0] / "report.md").exists()


def test_a_kill_whose_interrupt_python_swallowed_stops_at_the_next_run(
    tmp_path, capsys, monkeypatch
):
    # SIGTERM raises KeyboardInterrupt wherever Python is; inside a garbage-collection
    # callback Python prints it as ignored and goes on (seen once in a fresh clone's suite:
    # the run completed). The signal is also recorded, and the progress callback stops the
    # run after the run in hand, keeping the partial results
    from terralearn import cli

    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / "run"
    monkeypatch.setattr(cli, "_TERMINATED", [signal.SIGTERM])  # as if one was swallowed
    handler = signal.getsignal(signal.SIGTERM)
    try:
        code = cli.main(["reproduce", "--config", str(config), "--out", str(out)])
    finally:
        signal.signal(signal.SIGTERM, handler)
    assert code == 130
    err = capsys.readouterr().err
    partial = list(tmp_path.glob("run.partial-*"))
    assert len(partial) == 1 and str(partial[0]) in err
    assert not out.exists() and not (partial[0] / "results" / "runs.json").exists()
