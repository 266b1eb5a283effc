import contextlib
import io
import json
import os
import subprocess
import sys

import numpy as np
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
        (["--laps", "100000000000"], "--laps"),  # more periods than an int32 step count
        (["--seed", "-1"], "--seed"),
        # /proc takes no new file even from root: refused before the run, not after it
        (["--trace", "/proc/run.parquet"], "--trace"),
        (["--laps", "two"], "--laps"),
        (["--slope", "60"], "--slope"),
        (["--slope", "-1"], "--slope"),
        (["--mu-s", "-0.5"], "--mu-s"),
        (["--mu-w", "abc"], "--mu-w"),
        (["--mu-w", "nan"], "--mu-w"),
        (["--dropout", "1"], "--dropout"),
        (["--dropout", "-0.1"], "--dropout"),
        (["--period-jitter", "-1"], "--period-jitter"),
        (["--period-jitter", "nan"], "--period-jitter"),
        (["--period-jitter", "60"], "--period-jitter"),
        (["--controller", "nn", "--network", "/nonexistent/net.eqx"], "--network"),
        (["--controller", "baseline", "--network", "x.eqx"], "--network"),
        (["--controller", "nn", "--save-network", "/nonexistent/dir/net.eqx"], "--save-network"),
        (["--controller", "nn", "--network", "pyproject.toml"], "--network"),
        (["--controller", "baseline", "--known-friction"], "--known-friction"),
        (["--controller", "ga", "--known-friction", "--mu-w", "0"], "--known-friction"),
        (["--c-s", "-1"], "--c-s"),
        (["--c-w", "mud"], "--c-w"),
        (["--controller", "ga", "--model", "polynomial"], "--model"),
        (["--controller", "baseline", "--model", "viscous-coulomb"], "--model"),
        # the paper's structure cannot be pinned to a terrain whose two parts differ
        (["--controller", "ga", "--known-friction", "--c-w", "3"], "--c-w"),
        # learner settings, warm starts and saved states
        (["--controller", "nn", "--learner", "paper"], "--learner"),
        (["--controller", "ga", "--learner", "table3"], "--learner"),
        (["--controller", "baseline", "--warm-start", "pyproject.toml"], "--warm-start"),
        (["--controller", "ga", "--warm-start", "/nonexistent/day1.npz"], "--warm-start"),
        (["--controller", "ga", "--warm-start", "pyproject.toml"], "--warm-start"),
        (["--controller", "ga", "--warm-evidence"], "--warm-evidence"),
        (
            ["--controller", "ga", "--known-friction", "--warm-start", "pyproject.toml"]
            + ["--warm-evidence"],
            "--warm-evidence",
        ),
        (["--controller", "baseline", "--save-state", "day1.npz"], "--save-state"),
        (["--controller", "ga", "--save-state", "/nonexistent/dir/day1.npz"], "--save-state"),
        (["--controller", "ga", "--save-state", "pyproject.toml"], "--save-state"),
    ],
)
def test_bad_input_is_one_line_exit_2(args, name):
    proc = _run("run", *args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and name in lines[0]
    # argparse's refusals and terralearn's own read alike
    assert lines[0].startswith("terralearn run: error: argument ")
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_bad_input_is_refused_before_jax_is_imported():
    # the package's names load on first use, so the command line checks its arguments
    # without paying JAX's import (seconds), and every public name still resolves
    code = (
        "import sys, terralearn, terralearn.cli; assert 'jax' not in sys.modules; "
        "[getattr(terralearn, name) for name in terralearn.__all__]; "
        "assert 'jax' in sys.modules and set(terralearn.__all__) <= set(dir(terralearn))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


def test_runs_on_two_terrains_are_one_program():
    # `terralearn run` passes the terrain's values (and the learner's float settings)
    # traced: a run on a new terrain is the program compiled for another, loaded from the
    # persistent cache instead of compiled again
    import argparse

    import jax
    import jax.numpy as jnp

    from terralearn import cli
    from terralearn.experiment.run import baseline_controller, simulate
    from terralearn.learn import Learner, LearnerConfig

    def hlo(scenario, controller=None):
        key, laps = jax.random.key(0), jnp.asarray(1.0)
        controller = controller or baseline_controller()
        return simulate.lower(scenario, controller, key, laps, 20).as_text()

    paper, icy = (
        cli._scenario(argparse.Namespace(slope=slope, mu_s=mu_s, mu_w=mu_w))
        for slope, mu_s, mu_w in ((None, None, None), (20.0, 3.0, 0.6))
    )
    assert hlo(paper.traced_terrain()) == hlo(icy.traced_terrain())
    assert hlo(paper) != hlo(icy)  # as Python floats, constants of two programs
    assert float(icy.traced_terrain().terrain.mu_w) == np.float32(0.6)
    # the learner's float settings likewise (sizes and modes shape the program)
    one, other = (
        Learner.for_scenario(paper.traced_terrain(), LearnerConfig(conflict_ratio=r).traced())
        for r in (0.25, 0.0)
    )
    assert hlo(paper.traced_terrain(), one) == hlo(icy.traced_terrain(), other)


def test_run_json_keys(tmp_path):
    import pyarrow.parquet as pq

    trace = tmp_path / "baseline.parquet"
    args = ("--controller", "baseline", "--laps", "1", "--seed", "2", "--trace", str(trace))
    proc = _run("run", *args, "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in ("controller", "seed", "laps", "sim_time_s", "J_r", "J_v", "J_tot", "wall_s"):
        assert key in out
    assert out["controller"] == "baseline" and out["seed"] == 2 and out["laps"] == 1
    assert out["J_tot"] == pytest.approx(out["J_r"] + out["J_v"], rel=1e-6)
    # the trace: one row per counted period, and Eq. 13 summed from it is the run's J
    table = pq.read_table(trace).to_pydict()
    dt = 0.2
    assert len(table["time"]) * dt == pytest.approx(out["sim_time_s"])
    assert np.diff(table["time"]) == pytest.approx(dt, rel=1e-4)  # float32 times
    assert np.sum(np.abs(table["distance"])) * dt == pytest.approx(out["J_r"], rel=1e-4)
    assert np.sum(np.abs(table["speed_error"])) * dt == pytest.approx(out["J_v"], rel=1e-4)
    assert set(table["acted"]) == {0} and np.all(np.isnan(table["step_compute_ms"]))
    assert out["trace_file"] == str(trace)
    again = _run("run", *args)  # an existing trace is kept unless --force
    assert again.returncode == 2 and "--trace" in again.stderr
    assert pq.read_table(trace).num_rows == len(table["time"])


def test_run_with_the_state_known_says_so_and_its_trace_estimate_is_the_truth(tmp_path):
    import pyarrow.parquet as pq

    trace = tmp_path / "known.parquet"
    args = ("--controller", "baseline", "--laps", "1", "--known-state", "--trace", str(trace))
    proc = _run("run", *args, "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["known_state"] is True and out["completed"]
    table = pq.read_table(trace).to_pydict()
    for name in ("x", "y", "vx", "vy", "psi", "omega"):
        assert table[f"{name}_est"] == table[name]
    text = _run("run", *args[:-2])
    assert text.returncode == 0 and "state known" in text.stdout


ICY = ("--controller", "ga", "--laps", "1", "--slope", "20", "--mu-s", "3", "--mu-w", "0.6")
# the tests of the icy drive's command-line run on one worker: its module fixture (a learner
# run through the command) and the in-process replays of its log are computed once
ICY_CLI = pytest.mark.xdist_group("icy_cli")


@pytest.fixture(scope="module")
def icy_day_one(shared_program, tmp_path_factory):
    """``terralearn run --controller ga`` on the icy drive's terrain, its final state saved:
    with the values traced, the command's closed loop and its online step are the programs
    of tests/learn/test_learner.py's icy drive. ``(out, state file)``."""
    folder = tmp_path_factory.mktemp("day1")
    path, trace = folder / "day1.npz", folder / "day1.parquet"
    with shared_program("icy"), shared_program("icy-step"):
        proc = _run("run", *ICY, "--save-state", str(path), "--trace", str(trace), "--json")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout), path, trace


@ICY_CLI
def test_run_ga_json_keys(icy_day_one):
    out, _, _ = icy_day_one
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


@ICY_CLI
def test_run_ga_trace_holds_what_the_run_reports(icy_day_one):
    import pyarrow.parquet as pq

    out, _, path = icy_day_one
    table = pq.read_table(path).to_pydict()
    acted = np.asarray(table["acted"])
    assert table["time"][int(np.argmax(acted == 1))] == pytest.approx(out["switch_time_s"])
    assert np.mean(acted == 1) == pytest.approx(out["learned_fraction"])
    for name in ("mu_s", "mu_w"):  # the last row's estimates are the run's
        assert table[f"{name}_hat"][-1] == pytest.approx(out[f"{name}_hat"], rel=1e-6)
        assert [table[f"{name}_low"][-1], table[f"{name}_high"][-1]] == pytest.approx(
            out[f"{name}_ci"], rel=1e-6
        )
        assert table[f"{name}_identifiable"][-1] == out[f"{name}_identifiable"]
    K = [table[f"K_{r}{c}"][-1] for r in range(2) for c in range(3)]
    assert K == pytest.approx(np.ravel(out["K"]), rel=1e-6)
    # the online step times of the replay, one per period
    assert np.median(table["step_compute_ms"]) == pytest.approx(out["step_ms_p50"], rel=0.05)


@ICY_CLI
def test_show_prints_what_a_saved_state_had_learned(icy_day_one):
    from terralearn.learn import checkpoint

    _, path, _ = icy_day_one
    header = checkpoint.read_header(path)
    proc = _run("show", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    shown = json.loads(proc.stdout)
    assert shown == {k: v for k, v in header.items() if k not in ("layout", "key_impls")}
    proc = _run("show", str(path))
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    mu_w = header["coefficients"]["mu_w"]
    assert f"F_longitudinal = -{mu_w['value']:.4g} (dV + F_N sign dV)" in text
    assert f"mu_w = {mu_w['value']:.4g}, 95% CI [{mu_w['ci95'][0]:.4g}," in text
    assert f"t = {header['time']:.1f} s" in text and "omega_w [rad/s]" in text
    # a model structure terralearn does not ship: its coefficients as a table, with units
    other = {**header, "model": "RutModel"}
    text = checkpoint.describe(other)
    assert "F_longitudinal" not in text and f"mu_w = {mu_w['value']} [N s/m | -]" in text
    for bad, message in ((str(path) + ".missing", "no such file"), ("pyproject.toml", "not a")):
        proc = _run("show", bad)
        assert proc.returncode == 2 and message in proc.stderr
        assert proc.stderr.startswith("terralearn show: error: argument file: ")


@ICY_CLI
def test_run_ga_saves_its_state_and_a_rover_starts_from_it(icy_day_one, shared_program):
    from terralearn.learn import checkpoint

    out, day_one, day_one_trace = icy_day_one
    header = checkpoint.read_header(day_one)
    assert out["state_file"] == str(day_one) and header["time"] == out["state_time_s"]
    assert out["state_time_s"] == pytest.approx(out["sim_time_s"])  # the run's last step
    # the file says what the run reported (the state is the one after the step that
    # completed the lap, one period after the last counted step the report reads)
    for name in ("mu_s", "mu_w"):
        saved = header["coefficients"][name]
        assert saved["value"] == pytest.approx(out[f"{name}_hat"], rel=1e-3)
        assert saved["ci95"] == pytest.approx(out[f"{name}_ci"], rel=1e-3)
        assert saved["identifiable"] == out[f"{name}_identifiable"]
    assert header["metadata"]["seed"] == 0 and header["metadata"]["mu_w"] == 0.6
    # the next day, as a rover: its OnlineLearner starts from the command's file (its step
    # is the icy drive's program: the knowledge enters through init alone), on day one's
    # measurements. mu_w is the icy ground's from the first period on, where day one's
    # cold start began from a uniform draw over [0, 20]; the intervals rest on the new
    # drive's data alone, so it is not yet reported identifiable
    import jax
    import pyarrow.parquet as pq

    from terralearn.learn import Learner, LearnerConfig, OnlineLearner
    from terralearn.scenario import Scenario

    icy = Scenario.paper().replace(slope=np.radians(20.0), mu_s=3.0, mu_w=0.6).traced_terrain()
    learner = Learner.for_scenario(icy, LearnerConfig().traced())
    online = OnlineLearner(learner=learner, scenario=icy)
    # the file's gain matrix is its state's, the gains acting after that final step: the
    # report's K is the last counted step's, one GA generation earlier (it may have moved)
    saved_state, _ = online.restore(day_one)
    gains = np.ravel(learner.policy.gains(saved_state[1].acting_gains))
    assert np.ravel(header["gains"]["K"]) == pytest.approx(gains, rel=1e-6)
    assert len(out["K"]) == 2 and len(out["K"][0]) == 3
    rover = online.warm_started(day_one)
    trace = pq.read_table(day_one_trace).to_pydict()
    z = np.stack([trace[name] for name in ("x_meas", "y_meas", "psi_meas")], axis=1)
    state = jax.jit(lambda key, z0: rover.init(key, z0))(jax.random.key(1), z[0])
    with shared_program("icy-step"):
        step = rover.compiled_step()
        mu_w, identifiable = [], []
        for k in range(50):  # 10 s
            state, _, info = step(state, z[k], np.float32(k * 0.2))
            mu_w.append(float(info.estimates.value[1]))
            identifiable.append(bool(info.estimates.identifiable[1]))
    assert np.all(np.abs(np.asarray(mu_w) / 0.6 - 1.0) < 0.05), mu_w
    assert abs(trace["mu_w_hat"][0] / 0.6 - 1.0) > 0.05  # day one, cold
    assert not identifiable[0]


def _assert_same_state(a, b):
    import jax

    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@ICY_CLI
def test_run_ga_warm_start_reaches_the_learner_that_runs(icy_day_one, monkeypatch):
    # `--warm-start` and `--warm-evidence` as far as the closed loop: the learner handed to
    # it starts from the file's state (a whole warm run compiles a loop of its own, about a
    # minute, so it is measured in the README rather than run here)
    import argparse
    import signal

    from terralearn import cli
    from terralearn.experiment import learner_run
    from terralearn.learn import Learner, LearnerConfig, OnlineLearner, checkpoint

    _, day_one, _ = icy_day_one

    class Handed(Exception):
        pass

    def capture(scenario, learner, seed, laps):
        raise Handed(learner)

    monkeypatch.setattr(learner_run, "timed_simulate", capture)
    icy = cli._scenario(argparse.Namespace(slope=20.0, mu_s=3.0, mu_w=0.6)).traced_terrain()
    online = OnlineLearner(learner=Learner.for_scenario(icy, LearnerConfig()), scenario=icy)
    saved = checkpoint.load(day_one, online)[0][1]
    handler = signal.getsignal(signal.SIGTERM)  # main() handles a kill as Ctrl-C
    for evidence in ((), ("--warm-evidence",)):
        try:
            with pytest.raises(Handed) as handed:
                cli.main(["run", *ICY, "--warm-start", str(day_one), *evidence])
        finally:
            signal.signal(signal.SIGTERM, handler)
        learner = handed.value.args[0]
        assert learner.prior_evidence == bool(evidence)
        _assert_same_state(learner.prior, saved)
    # and every learner run of a sweep (the batch's own compilation is the same story)
    from terralearn.experiment import batch

    def capture_sweep(scenarios, controllers, seeds, laps, **options):
        if isinstance(controllers[0], Learner):
            raise Handed(controllers)
        return None, 0.0  # the baseline's batch, not used before the learner's

    monkeypatch.setattr(batch, "sweep", capture_sweep)
    monkeypatch.setattr(batch, "use_cpu_cores", lambda cores: 1)  # JAX has started here
    grid = ["--slope", "20", "--mu-s", "3", "--mu-w", "0.6,1", "--seeds", "2", "--laps", "1"]
    with pytest.raises(Handed) as handed:
        cli.main(["sweep", *grid, "--warm-start", str(day_one), "--warm-evidence"])
    signal.signal(signal.SIGTERM, handler)
    learners = handed.value.args[0]
    assert len(learners) == 2 and all(learner.prior_evidence for learner in learners)
    for learner in learners:
        _assert_same_state(learner.prior, saved)
    # a file of another layout is refused before anything runs
    for command in ("run", "sweep"):
        proc = _run(command, *ICY, "--learner", "paper", "--warm-start", str(day_one))
        assert proc.returncode == 2 and "another learner layout" in proc.stderr
        assert proc.stderr.startswith(f"terralearn {command}: error: argument --warm-start: ")


def test_nn_trains_saves_and_reloads_the_same_network(tmp_path):
    # a small network (the tiny reproduction's, tests/experiment/test_reproduce.py: its
    # training programs are in the compilation cache once either test has run)
    path, config = tmp_path / "net.eqx", tmp_path / "net.toml"
    config.write_text("[network]\nepisodes = 64\ntrain_steps = 600\nwidth = 32\n")
    common = ("run", "--controller", "nn", "--laps", "1", "--seed", "1", "--json")
    common += ("--config", str(config))
    trained = _run(*common, "--save-network", str(path))
    assert trained.returncode == 0, trained.stderr
    loaded = _run(*common, "--network", str(path))
    assert loaded.returncode == 0, loaded.stderr
    a, b = json.loads(trained.stdout), json.loads(loaded.stdout)
    for key in ("controller", "laps", "J_r", "J_v", "J_tot", "train_wall_s", "step_ms_p50"):
        assert key in a
    assert a["train_wall_s"] > 0 and b["train_wall_s"] == 0
    assert a["completed"] and (a["J_r"], a["J_v"]) == (b["J_r"], b["J_v"])


@pytest.mark.parametrize(
    "args, name",
    [
        (["--controller", "nn"], "--controller"),
        (["--learner", "fast"], "--learner"),
        (["--seeds", "0"], "--seeds"),
        (["--laps", "0"], "--laps"),
        (["--chunk", "0"], "--chunk"),
        (["--cores", "0"], "--cores"),
        (["--cores", "4096"], "--cores"),
        (["--first-seed", "-1"], "--first-seed"),
        (["--slope", "10,75"], "--slope"),
        (["--slope", "10,x"], "--slope"),
        (["--mu-s", "1,-2"], "--mu-s"),
        (["--mu-w", "inf"], "--mu-w"),
        (["--out", "results.csv"], "--out"),
        (["--out", "/nonexistent/dir/r.parquet"], "--out"),
        (["--out", "/proc/r.parquet"], "--out"),
        (["--laps", "3000000"], "--laps"),
        (["--out", "pyproject.toml.parquet", "--seeds", "x"], "--seeds"),
        (["--vary", "conflict_ratio"], "--vary"),
        (["--vary", "conflict_ratio=0.1,x"], "--vary"),
        (["--vary", "conflict_ratio=0.1", "--controller", "baseline"], "--vary"),
        (["--vary", "line_ratio=0.8", "--vary", "line_ratio=0.9"], "--vary"),
        (["--vary", "window=4,6"], "--vary"),
        (["--vary", "conflict_ratio=0.2,1.5"], "--vary"),
        (["--c-w", "1,-3"], "--c-w"),
        (["--c-s", "mud"], "--c-s"),
        (["--period-jitter", "0,60"], "--period-jitter"),
        (["--model", "polynomial"], "--model"),
        (["--controller", "baseline", "--model", "viscous-coulomb"], "--model"),
        (["--controller", "baseline", "--warm-start", "pyproject.toml"], "--warm-start"),
        (["--warm-start", "/nonexistent/day1.npz"], "--warm-start"),
        (["--warm-start", "pyproject.toml"], "--warm-start"),
        (["--warm-evidence"], "--warm-evidence"),
    ],
)
def test_bad_sweep_input_is_one_line_exit_2(args, name):
    proc = _run("sweep", *args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and name in lines[0]
    # argparse's refusals and terralearn's own read alike
    assert lines[0].startswith("terralearn sweep: error: argument ")
    assert "Traceback" not in proc.stderr and proc.stdout == ""


def test_sweep_writes_one_row_per_run_and_each_is_that_single_run(tmp_path):
    import pyarrow.parquet as pq

    out = tmp_path / "sweep.parquet"
    args = ["--controller", "baseline", "--seeds", "2", "--first-seed", "3", "--laps", "1"]
    args += ["--slope", "30,20", "--mu-w", "1,0.6", "--dropout", "0,0.3", "--period-jitter", "0,10"]
    cores = min(2, len(os.sched_getaffinity(0)))  # --cores may not exceed them
    args += ["--cores", str(cores), "--out", str(out)]
    proc = _run("sweep", *args)
    assert proc.returncode == 0, proc.stderr
    assert f"{cores} device(s)" in proc.stdout and f"wrote {out}" in proc.stdout
    rows = pq.read_table(out).to_pylist()
    assert len(rows) == 32  # 2 slopes x 1 mu_s x 2 mu_w x 2 dropout rates x 2 jitters, x 2 seeds
    assert {(r["slope_deg"], r["mu_w"], r["dropout"], r["seed"]) for r in rows} == {
        (s, m, p, k) for s in (30.0, 20.0) for m in (1.0, 0.6) for p in (0.0, 0.3) for k in (3, 4)
    }
    assert {r["period_jitter_ms"] for r in rows} == {0.0, 10.0}
    rows, jittery = [[r for r in rows if r["period_jitter_ms"] == j] for j in (0.0, 10.0)]

    def run_alone(*flags):
        flags = ("--seed", "4", "--laps", "1", "--slope", "20", "--mu-w", "0.6", *flags)
        single = _run("run", "--controller", "baseline", *flags, "--json")
        assert single.returncode == 0, single.stderr
        return json.loads(single.stdout)

    # each row is the single run of its terrain, rate and seed (the batch gathers its own)
    plain, lossy = run_alone(), run_alone("--dropout", "0.3")
    for rate, want in ((0.0, plain), (0.3, lossy)):
        key = (20.0, 0.6, rate, 4)
        row = next(r for r in rows if (r["slope_deg"], r["mu_w"], r["dropout"], r["seed"]) == key)
        assert row["J_tot"] == pytest.approx(want["J_tot"], rel=1e-4)
        assert row["sim_time_s"] == pytest.approx(want["sim_time_s"], abs=1e-3)
        assert want["dropout"] == rate and (want["lost_readings"] > 100) == (rate > 0)
    assert lossy["J_tot"] != pytest.approx(plain["J_tot"], rel=1e-4)
    # and a jittered row is the single run on that loop
    shaky = run_alone("--period-jitter", "10")
    key = (20.0, 0.6, 0.0, 4)
    row = next(r for r in jittery if (r["slope_deg"], r["mu_w"], r["dropout"], r["seed"]) == key)
    assert row["J_tot"] == pytest.approx(shaky["J_tot"], rel=1e-4)
    assert shaky["J_tot"] != pytest.approx(plain["J_tot"], rel=1e-4)
    # an existing file is not replaced without --force, and is left as it was
    before = out.read_bytes()
    again = _run("sweep", *args)
    assert again.returncode == 2 and "--force" in again.stderr
    assert out.read_bytes() == before
    # the terrain of a configuration file where the grid does not set it
    config = tmp_path / "c.toml"
    config.write_text("[scenario]\nslope_deg = 20.0\nmu_w = 0.6\n")
    flags = ["--controller", "baseline", "--seeds", "1", "--first-seed", "4", "--laps", "1"]
    from_file = _run("sweep", *flags, "--config", str(config), "--json")
    assert from_file.returncode == 0, from_file.stderr
    (run,) = json.loads(from_file.stdout)["runs"]
    assert (run["slope_deg"], run["mu_s"], run["mu_w"]) == (20.0, 5.0, 0.6)
    assert run["J_tot"] == pytest.approx(plain["J_tot"], rel=1e-4)
    config.write_text("[learner]\ninterval_floor = 0.05\n")
    refused = _run("sweep", *flags, "--config", str(config))
    assert refused.returncode == 2 and "learner.interval_floor" in refused.stderr
    assert len(refused.stderr.strip().splitlines()) == 1


def test_sweep_of_the_learner_reports_it_beside_the_baseline():
    args = ["--controller", "ga", "--seeds", "2", "--laps", "1", "--mu-w", "1,0.6", "--json"]
    # two values of the interval floor in one compiled sweep: it widens the reported
    # intervals and changes nothing the learner does (docs/learner.md section 4)
    proc = _run("sweep", *args, "--vary", "interval_floor=0.005,0.04")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["settings"] == [{"interval_floor": 0.005}, {"interval_floor": 0.04}]
    assert set(out["wall_s"]) == {"baseline", "ga"} and len(out["runs"]) == 8
    runs = {(r["mu_w"], r["seed"], r["interval_floor"]): r for r in out["runs"]}
    assert {r["setting"] for r in out["runs"]} == {0, 1} and len(runs) == 8
    for mu_w in (1.0, 0.6):
        for seed in (0, 1):
            tight, floored = runs[mu_w, seed, 0.005], runs[mu_w, seed, 0.04]
            for key in ("J_tot_full", "J_tot_baseline", "mu_s_hat", "mu_w_hat", "T_c_control"):
                assert floored[key] == pytest.approx(tight[key], rel=1e-6, nan_ok=True), key
            assert floored["K"] == pytest.approx(tight["K"], rel=1e-6)
            assert floored["mu_w_identifiable"] == tight["mu_w_identifiable"]
            # each run has its own floor: the half-width is the larger of the two
            half = (tight["mu_w_high"] - tight["mu_w_low"]) / 2
            wide = (floored["mu_w_high"] - floored["mu_w_low"]) / 2
            assert wide == pytest.approx(max(half, 0.04 * abs(tight["mu_w_hat"])), rel=1e-4)
            assert half < 0.04 * tight["mu_w_hat"] < wide * (1 + 1e-4)
    for run in out["runs"]:
        # the ratio is the learner's J over [0, T_f] against the baseline's on that drive
        assert run["J_ratio"] == pytest.approx(run["J_tot_full"] / run["J_tot_baseline"])
        assert run["mu_w_low"] <= run["mu_w_hat"] <= run["mu_w_high"]
        # the wheels slip on the paper slope: mu_w is learned within 5% in one lap
        assert run["mu_w_identifiable"] and run["mu_w_hat"] == pytest.approx(run["mu_w"], rel=0.05)
        assert len(run["K"]) == 6 and run["laps"] == 1


@pytest.mark.slow
def test_sweep_of_the_separated_friction_model():
    # the learner with the viscous and the Coulomb parts apart (docs/learner.md section
    # 14), on a terrain where they are tied (c_w = mu_w = 1, given explicitly: the same
    # physics bit for bit) and one where they are not (c_w = 3), one lap of 16 seeds (one
    # batch: about as long as four)
    from terralearn import cli
    from terralearn.experiment.batch import terrain_grid, terrain_value

    args = ["--controller", "ga", "--model", "viscous-coulomb", "--c-w", "1,3"]
    proc = _run("sweep", *args, "--seeds", "16", "--laps", "1", "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["model"] == "viscous-coulomb"
    assert out["coefficients"] == ["mu_s", "mu_w", "c_s", "c_w"]
    assert sorted((r["c_w"], r["seed"]) for r in out["runs"]) == [
        (c, k) for c in (1.0, 3.0) for k in range(16)
    ]
    held, claims, far = [], 0, []
    for run in out["runs"]:
        for name in out["coefficients"]:
            truth = terrain_value(run, name)
            inside = run[f"{name}_low"] <= truth <= run[f"{name}_high"]
            held.append(inside)
            assert run[f"{name}_low"] <= run[f"{name}_hat"] <= run[f"{name}_high"]
            if run[f"{name}_identifiable"]:
                claims += 1
                half = (run[f"{name}_high"] - run[f"{name}_low"]) / 2
                if abs(run[f"{name}_hat"] - truth) > 2 * half:
                    far.append((name, run["c_w"], run["seed"]))
        if run["c_w"] == 1.0:  # the wheels slip often: mu_w within 5% in one lap, or not
            # claimed (16 seeds of one lap: within 5% on 11 and 13 of 16 before and after the
            # closed loop's blocks, each identifiable one within it; docs/learner.md section 14)
            within = run["mu_w_hat"] == pytest.approx(1.0, rel=0.05)
            assert within or not run["mu_w_identifiable"], run["seed"]
    # Little false confidence: the paper's tied structure on the c_w = 3 terrain reports
    # mu_w identifiable on every seed at 1.08 +- 0.5%, 16 half-widths off. After one lap the
    # separated model's claims are not all calibrated (docs/learner.md section 14, a known
    # gap: c_w traded far below its truth along the valley, mu_w high): 1 to 3 of 22-23
    # identifiable claims over these 32 runs lie beyond two half-widths, 2.6-7.7 off, with
    # the float rounding of stops 49-51. Fewer than a fifth are allowed here.
    assert claims >= 10
    assert len(far) < 0.2 * claims, far
    tied = [r for r in out["runs"] if r["c_w"] == 1.0]
    assert any(r["mu_w_identifiable"] for r in tied)  # and it is learned on some seed
    assert sum(held) >= 0.9 * len(held)  # calibrated 95% intervals (issue 3: >= 90%)
    # the table names every coefficient and shows the viscous column the grid sets
    terrains = terrain_grid([30.0], [5.0], [1.0], c_w=[1.0, 3.0])
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        cli._print_sweep(out, terrains, out["runs"], None)
    table = printed.getvalue()
    assert "| slope | mu_s | mu_w | c_w |" in table
    assert "mu_s, mu_w, c_s, c_w: truth in the final 95% interval" in table
    assert table.count("| 30 | 5 | 1 | 3 |") == 1


@pytest.mark.parametrize(
    "text, args, key",
    [
        ("[learner]\nwindw = 3\n", ("--controller", "ga"), "learner.windw"),
        ("[scenario]\nslope_deg = 75.0\n", (), "scenario.slope_deg"),
        ("[scenario.noise]\ndropout = 1.0\n", (), "scenario.noise.dropout: must be < 1"),
        ("[scenario]\nperiod_jitter = 0.06\n", (), "scenario.period_jitter: must be <= dt / 4"),
        ("[learner]\nwindow = 30\n", ("--controller", "ga", "--learner", "paper"), "--learner"),
    ],
)
def test_run_config_errors_name_the_key_and_write_nothing(tmp_path, capsys, text, args, key):
    # the command's entry point in this process: the package's types are loaded already
    import signal

    from terralearn import cli

    config = tmp_path / "bad.toml"
    config.write_text(text)
    state, trace = tmp_path / "state.npz", tmp_path / "trace.parquet"
    saving = ("--save-state", str(state)) if "ga" in args else ()
    handler = signal.getsignal(signal.SIGTERM)  # main() handles a kill as Ctrl-C
    try:
        code = cli.main(["run", *args, "--config", str(config), "--trace", str(trace), *saving])
    finally:
        signal.signal(signal.SIGTERM, handler)
    captured = capsys.readouterr()
    assert code == 2 and captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and lines[0].startswith("terralearn run: error: ")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def _log(path, rows=20, dt=0.2, drop=(), **columns):
    """A small drive log in ``terralearn identify``'s columns (``drop``: leave these out)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = {"time": np.arange(rows) * dt}
    data.update({c: np.zeros(rows) for c in ("x_meas", "y_meas", "psi_meas", "steer")})
    data["wheel_rate"] = np.ones(rows)
    data.update(columns)
    pq.write_table(pa.table({k: v for k, v in data.items() if k not in drop}), path)
    return str(path)


def _times(row, shift, rows=20, dt=0.2):
    """A log's time column on the control period grid but for ``row``, moved by ``shift``."""
    times = np.arange(rows) * dt
    times[row] += shift
    return times


@pytest.mark.parametrize(
    "make, args, name",
    [
        (lambda d: str(d / "none.parquet"), (), "argument log: no such file"),
        (lambda d: "pyproject.toml", (), "not a Parquet file"),
        (lambda d: _log(d / "a.parquet", drop=("steer",)), (), "no column steer"),
        (lambda d: _log(d / "b.parquet", dt=0.1), (), "time column steps by 0.1 s"),
        (lambda d: _log(d / "c.parquet", rows=1), (), "1 rows"),
        (lambda d: _log(d / "d.parquet", steer=np.full(20, np.inf)), (), "must be finite"),
        (lambda d: _log(d / "e.parquet"), ("--slope", "75"), "--slope"),
        (lambda d: _log(d / "f.parquet"), ("--model", "poly"), "--model"),
        (lambda d: _log(d / "g.parquet"), ("--learner", "fast"), "--learner"),
        (lambda d: _log(d / "h.parquet"), ("--save-state", "pyproject.toml"), "--save-state"),
        (lambda d: _log(d / "i.parquet"), ("--trace", "estimates.csv"), "--trace"),
        (lambda d: _log(d / "k.parquet"), ("--seed", "-1"), "--seed"),
        (lambda d: _log(d / "j.parquet", time=_times(5, 0.1)), (), "row 5: time 1.1 s is 0.50"),
        (lambda d: _log(d / "m.parquet", time=_times(3, np.nan)), (), "row 3: time is not"),
    ],
)
def test_identify_bad_input_is_one_line_exit_2(tmp_path, make, args, name):
    proc = _run("identify", make(tmp_path), *args)
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and name in lines[0], proc.stderr
    assert lines[0].startswith("terralearn identify: error: ")


def _identify_here(capsys, log, *args):
    """``terralearn identify LOG --slope 20 --json ARGS`` in this process (the compiled
    replay is shared with the other tests here); its JSON."""
    import signal

    from terralearn import cli

    handler = signal.getsignal(signal.SIGTERM)
    try:
        code = cli.main(["identify", str(log), "--slope", "20", "--json", *map(str, args)])
    finally:
        signal.signal(signal.SIGTERM, handler)
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return json.loads(captured.out)


@ICY_CLI
def test_identify_learns_the_terrain_from_a_drives_log(icy_day_one, tmp_path, capsys):
    # the icy drive's own trace (measured poses and applied actions, the learned policy
    # driving from the switch on) as a rover's log, replayed through the learner: mu_w
    # from the log alone, and a state file a rover warm-starts from
    import pyarrow.parquet as pq

    from terralearn.learn import checkpoint

    _, _, trace = icy_day_one
    state, estimates = tmp_path / "day0.npz", tmp_path / "estimates.parquet"
    out = _identify_here(capsys, trace, "--save-state", state, "--trace", estimates)
    assert out["periods"] == pq.read_metadata(trace).num_rows and out["slope_deg"] == 20.0
    assert out["missing_periods"] == out["dropped_rows"] == 0
    low, high = out["mu_w_ci"]
    assert out["mu_w_identifiable"] and low <= 0.6 <= high
    assert out["mu_w_hat"] == pytest.approx(0.6, rel=0.05)
    assert out["mu_s_ci"][0] <= 3.0 <= out["mu_s_ci"][1]
    header = checkpoint.read_header(state)
    assert header["metadata"]["command"] == "terralearn identify"
    assert header["coefficients"]["mu_w"]["identifiable"]
    assert header["coefficients"]["mu_w"]["value"] == pytest.approx(out["mu_w_hat"])
    # the estimates after every row: the last row's are the reported ones, and mu_w is
    # identifiable on every row from the reported time on, not on the row before it
    rows = pq.read_table(estimates).to_pydict()
    assert len(rows["step"]) == out["periods"]
    assert rows["mu_w_hat"][-1] == pytest.approx(out["mu_w_hat"], rel=1e-4)
    first = round(out["mu_w_identifiable_since_s"] / 0.2)
    assert all(rows["mu_w_identifiable"][first:]) and 0 < first < out["periods"]
    assert not rows["mu_w_identifiable"][first - 1]


@ICY_CLI
def test_identify_places_a_log_with_dropped_rows_on_the_control_period_grid(
    icy_day_one, tmp_path, capsys
):
    # the icy drive's log with 5 s of rows lost in a turn and a few single rows: by its
    # time column each row keeps its period, the lost ones are periods without a
    # measurement (no evidence), and mu_w is learned as from the whole log
    import pyarrow.parquet as pq

    _, _, trace = icy_day_one
    table = pq.read_table(trace)
    periods = table.num_rows
    lost = np.r_[150:175, 260, 261, 400]
    kept = np.setdiff1d(np.arange(periods), lost)
    log, estimates = tmp_path / "gappy.parquet", tmp_path / "estimates.parquet"
    pq.write_table(table.take(kept), log)
    out = _identify_here(capsys, log, "--trace", estimates)
    assert out["rows"] == kept.size and out["periods"] == periods
    assert out["dropped_rows"] == out["missing_periods"] == lost.size
    measured = np.asarray(pq.read_table(estimates).column("measured"))
    assert np.array_equal(np.flatnonzero(~measured), lost)
    low, high = out["mu_w_ci"]
    assert out["mu_w_identifiable"] and low <= 0.6 <= high
    assert out["mu_w_hat"] == pytest.approx(0.6, rel=0.05)


@pytest.mark.slow
@ICY_CLI
def test_identify_takes_each_period_from_the_logs_clock(tmp_path, capsys):
    # a baseline lap on the icy terrain whose control loop kept its 0.2 s only to 10 ms
    # (1 sigma): by its time column the replay integrates each period over its own duration
    # and learns mu_w as from a loop on the grid; without the column (every period 0.2 s)
    # the same log's mu_w is further off (the 601-row log shares its untimed replay with
    # the icy drive's identification above)
    import pyarrow.parquet as pq

    log = tmp_path / "jittery.parquet"
    terrain = ("--slope", "20", "--mu-s", "3", "--mu-w", "0.6", "--laps", "1")
    proc = _run("run", *terrain, "--period-jitter", "10", "--trace", str(log), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["period_jitter_ms"] == 10.0
    told = _identify_here(capsys, log)
    assert told["period_jitter_ms"] == pytest.approx(10.0, rel=0.2)
    low, high = told["mu_w_ci"]
    assert told["mu_w_identifiable"] and low <= 0.6 <= high
    assert told["mu_w_hat"] == pytest.approx(0.6, rel=0.01)
    untimed = tmp_path / "untimed.parquet"
    pq.write_table(pq.read_table(log).drop(["time"]), untimed)
    nominal = _identify_here(capsys, untimed)
    assert nominal["period_jitter_ms"] == 0.0
    # (measured: 0.6002 [0.5972, 0.6032] by the clock, 0.5844 [0.5761, 0.5927] without it)
    assert abs(nominal["mu_w_hat"] - 0.6) > 2 * abs(told["mu_w_hat"] - 0.6)
    low, high = nominal["mu_w_ci"]
    assert not low <= 0.6 <= high  # the unmodelled periods bias it past its own interval
