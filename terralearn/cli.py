"""Command line: ``terralearn run``, ``sweep``, ``reproduce``, ``report``, ``show``, ``identify``.

Bad input gets one line on stderr naming the argument, exit status 2, no traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

CONTROLLERS = ("baseline", "ga", "nn")
#: the learner's dynamics model structures (``--model``; terralearn/learn/models.py)
MODELS = ("appendix", "viscous-coulomb")
#: each viscous coefficient and its Coulomb one (terralearn.dynamics.terrain.TIED; spelled
#: out here so that the argument checks need not import the package)
_TIED = (("c_s", "mu_s"), ("c_w", "mu_w"))


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage otherwise)
        self.exit(2, f"{self.prog}: error: {message}\n")


class UsageError(Exception):
    """A bad argument value; the message names the argument."""


def _finite(text):
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def _integer(text):
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None


def _finite_list(text):
    """A comma-separated list of numbers."""
    return [_finite(part) for part in text.split(",")]


def _setting_values(text):
    """``KEY=V1,V2,...``: a learner setting and its values."""
    key, sep, values = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"must be KEY=V1,V2,..., got {text!r}")
    return key.strip(), _finite_list(values)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="terralearn", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="run one controller on the paper scenario and print metrics")
    run.add_argument("--controller", default="baseline", help=f"one of {', '.join(CONTROLLERS)}")
    run.add_argument("--seed", type=_integer, default=0, help="PRNG seed (noise draws)")
    run.add_argument("--laps", type=_integer, default=10, help="laps to drive (>= 1)")
    run.add_argument("--slope", type=_finite, help="slope [deg], in [0, 60)")
    run.add_argument("--mu-s", type=_finite, help="lateral friction mu_s (>= 0)")
    run.add_argument("--mu-w", type=_finite, help="longitudinal friction mu_w (>= 0)")
    run.add_argument(
        "--c-s",
        type=_finite,
        help="lateral viscous coefficient c_s [N s/m] (>= 0; default: tied to mu_s, Eq. 21)",
    )
    run.add_argument(
        "--c-w",
        type=_finite,
        help="longitudinal viscous coefficient c_w [N s/m] (>= 0; default: tied to mu_w)",
    )
    run.add_argument(
        "--dropout",
        type=_finite,
        help="probability that a control period's pose reading is lost, in [0, 1) (default 0:"
        " every reading arrives, Table 1)",
    )
    run.add_argument(
        "--period-jitter",
        type=_finite,
        help="standard deviation of each control period's duration [ms], in [0, 50] (default 0:"
        " every period lasts 200 ms); the rover's clock tells each period's duration",
    )
    run.add_argument(
        "--known-state",
        action="store_true",
        help="tell the controller the true state instead of the estimator's (a diagnostic:"
        " perfect sensing; docs/model.md section 7)",
    )
    run.add_argument(
        "--model",
        default="appendix",
        help="--controller ga: the dynamics model it learns: appendix (mu_s, mu_w; Eq. 21, the"
        " paper's) or viscous-coulomb (mu_s, mu_w, c_s, c_w: the two parts apart)",
    )
    run.add_argument("--json", action="store_true", help="print one JSON object")
    run.add_argument(
        "--known-friction",
        action="store_true",
        help="--controller ga: give the learner the true mu_s, mu_w (its friction model pinned"
        " to them, +-0.1%%): the control side alone",
    )
    run.add_argument(
        "--config",
        metavar="FILE.toml",
        help="a reproduce configuration: its [scenario], [baseline], [learner] and [network]"
        " tables (--slope, --mu-s, ... replace its terrain; [run] does not apply)",
    )
    run.add_argument(
        "--learner",
        default="default",
        help="--controller ga: the learner's configuration, default or paper (Table 2)",
    )
    run.add_argument(
        "--warm-start",
        metavar="FILE",
        help="--controller ga: start from what an earlier drive learned, saved in FILE by"
        " --save-state or a rover's OnlineLearner.save (its best model, gains and"
        " populations; this drive's intervals rest on this drive's data alone)",
    )
    run.add_argument(
        "--warm-evidence",
        action="store_true",
        help="--warm-start: carry the saved evidence too (narrow intervals from the start;"
        " wrong ones where the ground differs)",
    )
    run.add_argument(
        "--save-state",
        metavar="FILE",
        help="--controller ga: write the final learner state to FILE (for --warm-start, or a"
        " rover's OnlineLearner.warm_started)",
    )
    run.add_argument(
        "--trace",
        metavar="FILE.parquet",
        help="write the run's per-step trace here (one row per control period: states,"
        " actions, who acted and, for ga, the learned coefficients, intervals and gains)",
    )
    run.add_argument(
        "--force", action="store_true", help="replace an existing --save-state or --trace"
    )
    sw = sub.add_parser(
        "sweep",
        help="many seeds on a grid of terrains as one compiled batch over every core",
    )
    sw.add_argument("--controller", default="ga", help="baseline or ga (ga: beside the baseline)")
    sw.add_argument("--seeds", type=_integer, default=10, help="seeds per terrain (default 10)")
    sw.add_argument("--first-seed", type=_integer, default=0, help="the first seed (default 0)")
    sw.add_argument("--laps", type=_integer, default=10, help="laps per run (>= 1)")
    sw.add_argument("--slope", type=_finite_list, help="slopes [deg], a,b,... (default 30)")
    sw.add_argument("--mu-s", type=_finite_list, help="mu_s values, a,b,... (default 5)")
    sw.add_argument("--mu-w", type=_finite_list, help="mu_w values, a,b,... (default 1)")
    sw.add_argument(
        "--dropout",
        type=_finite_list,
        help="rates of lost pose readings, a,b,... in [0, 1) (default: the --config's, 0)",
    )
    sw.add_argument(
        "--period-jitter",
        type=_finite_list,
        help="control loop period spreads [ms], a,b,... in [0, 50] (default: the --config's, 0)",
    )
    sw.add_argument(
        "--c-s", type=_finite_list, help="viscous c_s values [N s/m], a,b,... (default: tied)"
    )
    sw.add_argument(
        "--c-w", type=_finite_list, help="viscous c_w values [N s/m], a,b,... (default: tied)"
    )
    sw.add_argument(
        "--model",
        default="appendix",
        help="--controller ga: the learner's dynamics model, appendix or viscous-coulomb",
    )
    sw.add_argument(
        "--learner",
        default="default",
        help="the learner's configuration: default, or paper (LearnerConfig.paper(): Table 2)",
    )
    sw.add_argument(
        "--config",
        metavar="FILE.toml",
        help="a reproduce configuration: its [scenario], [baseline] and [learner] tables (the"
        " grid replaces the terrain; [run] and [network] do not apply)",
    )
    sw.add_argument(
        "--vary",
        type=_setting_values,
        action="append",
        metavar="KEY=V1,V2,...",
        help="--controller ga: run the learner with each of these values of a scalar setting"
        " (repeatable: every combination), all in one compiled program",
    )
    sw.add_argument(
        "--warm-start",
        metavar="FILE",
        help="--controller ga: every learner run starts from what an earlier drive learned"
        " (a state saved by terralearn run --save-state or OnlineLearner.save)",
    )
    sw.add_argument(
        "--warm-evidence", action="store_true", help="--warm-start: carry the saved evidence too"
    )
    sw.add_argument(
        "--chunk",
        type=_integer,
        default=32,
        help="runs driven side by side on each device, a slot whose run ends taking the next (32)",
    )
    sw.add_argument("--cores", type=_integer, help="CPU cores to use (default: all usable)")
    sw.add_argument("--out", metavar="FILE.parquet", help="write one row per run here")
    sw.add_argument("--force", action="store_true", help="replace an existing --out")
    sw.add_argument("--json", action="store_true", help="print one JSON object")
    rep = sub.add_parser("reproduce", help="the paper's experiment: tables and figures")
    rep.add_argument("--seeds", type=_integer, help="seeds (default 5, or the config's)")
    rep.add_argument("--laps", type=_integer, help="laps per run (default 10)")
    rep.add_argument("--out", default="runs/reproduce", help="run directory to write")
    rep.add_argument("--config", metavar="FILE.toml", help="experiment configuration")
    rep.add_argument("--force", action="store_true", help="replace an existing --out")
    report = sub.add_parser("report", help="remake tables and figures from a run directory")
    report.add_argument("dir", help="a directory written by terralearn reproduce")
    show = sub.add_parser(
        "show", help="print what a saved learner state had learned (the model and gains)"
    )
    show.add_argument(
        "file", help="a learner state (terralearn run --save-state, OnlineLearner.save)"
    )
    show.add_argument("--json", action="store_true", help="print its header as one JSON object")
    ident = sub.add_parser(
        "identify",
        help="learn the terrain model from a logged drive (measured poses, applied actions)",
    )
    ident.add_argument(
        "log",
        help="Parquet, one row per control period: x_meas, y_meas, psi_meas, steer, wheel_rate"
        " (time optional [s]: then a dropped row is a period without a measurement)",
    )
    ident.add_argument("--slope", type=_finite, help="the slope the rover drove on [deg], [0, 60)")
    ident.add_argument(
        "--config", metavar="FILE.toml", help="[scenario] (vehicle, dt) and [learner] tables"
    )
    ident.add_argument("--model", default="appendix", help=f"one of {', '.join(MODELS)}")
    ident.add_argument("--learner", default="default", help="default or paper (Table 2)")
    ident.add_argument("--seed", type=_integer, default=0, help="PRNG seed of the learner")
    ident.add_argument(
        "--save-state", metavar="FILE", help="the learner's state after the log (--warm-start)"
    )
    ident.add_argument(
        "--trace",
        metavar="FILE.parquet",
        help="the estimates, 95%% intervals and identifiability after every control period",
    )
    ident.add_argument(
        "--force", action="store_true", help="replace an existing --save-state or --trace"
    )
    ident.add_argument("--json", action="store_true", help="print one JSON object")
    nn = run.add_argument_group("neural-network comparator (--controller nn)")
    nn.add_argument("--network", metavar="FILE", help="load trained networks instead of training")
    nn.add_argument("--save-network", metavar="FILE", help="save the trained networks to FILE")
    nn.add_argument("--train-seed", type=_integer, default=0, help="PRNG seed of the training")
    return parser


#: The terrain's, the sensor's and the loop's options: the values each may take, as
#: (flag, test, rule). ``run`` takes one value of each, ``sweep`` a list.
_RANGES = (
    ("--slope", lambda v: 0.0 <= v < 60.0, "must be in [0, 60) degrees"),
    ("--mu-s", lambda v: v >= 0.0, "must be >= 0"),
    ("--mu-w", lambda v: v >= 0.0, "must be >= 0"),
    ("--c-s", lambda v: v >= 0.0, "must be >= 0"),
    ("--c-w", lambda v: v >= 0.0, "must be >= 0"),
    ("--dropout", lambda v: 0.0 <= v < 1.0, "must be in [0, 1)"),
    ("--period-jitter", lambda v: 0.0 <= v <= 50.0, "must be in [0, 50] ms"),
)


def _validate_ranges(args) -> None:
    for flag, ok, rule in _RANGES:
        given = getattr(args, flag[2:].replace("-", "_"))
        values = given if isinstance(given, list) else () if given is None else (given,)
        bad = [v for v in values if not ok(v)]
        if bad:
            raise UsageError(f"argument {flag}: {rule}, got {bad[0]}")


def _validate_seed(seed: int) -> None:
    # as `terralearn sweep --first-seed` and the reproduction's seeds 0, 1, ...
    if seed < 0:
        raise UsageError(f"argument --seed: must be >= 0, got {seed}")


def _check_laps(laps: int, scenario, name: str = "argument --laps") -> None:
    """Refuse more laps than a run's int32 step count holds on ``scenario``'s track."""
    from .experiment.run import max_laps

    most = max_laps(scenario)
    if laps > most:
        raise UsageError(
            f"{name}: at most {most} laps of this track (a run's step count is int32), got {laps}"
        )


def _validate_run(args) -> None:
    if args.controller not in CONTROLLERS:
        raise UsageError(
            f"argument --controller: unknown controller {args.controller!r} "
            f"(choose from {', '.join(CONTROLLERS)})"
        )
    if args.laps < 1:
        raise UsageError(f"argument --laps: must be >= 1, got {args.laps}")
    _validate_seed(args.seed)
    _validate_ranges(args)
    _validate_model(args)
    if args.known_friction and args.controller != "ga":
        raise UsageError("argument --known-friction: only with --controller ga")
    if args.known_friction and 0.0 in (args.mu_s, args.mu_w, args.c_s, args.c_w):
        raise UsageError("argument --known-friction: needs every coefficient > 0 (a pinned range)")
    _validate_learner_name(args)
    if args.controller != "ga":
        learner_flags = (
            ("--learner", args.learner != "default"),
            ("--save-state", args.save_state is not None),
        )
        for flag, given in learner_flags:
            if given:
                raise UsageError(f"argument {flag}: only with --controller ga")
    _validate_warm_start(args)
    _validate_outputs(args)
    if args.controller != "nn":
        for flag, value in (("--network", args.network), ("--save-network", args.save_network)):
            if value is not None:
                raise UsageError(f"argument {flag}: only with --controller nn")
    if args.network is not None and args.save_network is not None:
        raise UsageError("argument --save-network: not with --network (nothing is trained)")
    if args.network is not None and not os.path.isfile(args.network):
        raise UsageError(f"argument --network: no such file {args.network!r}")
    if args.save_network is not None:
        _check_writable("--save-network", args.save_network)


def _validate_outputs(args) -> None:
    """``--save-state`` and ``--trace`` (``.parquet``): new files in writable folders, or
    replaced with ``--force``."""
    if args.trace is not None and not args.trace.endswith(".parquet"):
        raise UsageError(f"argument --trace: must end in .parquet, got {args.trace!r}")
    for flag, path in (("--save-state", args.save_state), ("--trace", args.trace)):
        if path is not None:
            _check_new_file(flag, path, args.force)


def _validate_learner_name(args) -> None:
    if args.learner not in ("default", "paper"):
        raise UsageError(
            f"argument --learner: unknown configuration {args.learner!r} (choose from default,"
            " paper)"
        )


def _validate_warm_start(args) -> None:
    if args.warm_start is not None and args.controller != "ga":
        raise UsageError("argument --warm-start: only with --controller ga")
    if args.warm_evidence and args.warm_start is None:
        raise UsageError("argument --warm-evidence: only with --warm-start")
    if args.warm_evidence and getattr(args, "known_friction", False):
        raise UsageError(
            "argument --warm-evidence: not with --known-friction (the run is given the"
            " coefficients that evidence is of)"
        )
    if args.warm_start is not None and not os.path.isfile(args.warm_start):
        raise UsageError(f"argument --warm-start: no such file {args.warm_start!r}")


def _knowledge(args, scenario, learner_config, model):
    """``--warm-start``'s learner state, read and checked against this learner's layout
    before anything runs (``None`` without one)."""
    if args.warm_start is None:
        return None
    from .experiment.learner_run import load_knowledge

    try:
        return load_knowledge(args.warm_start, scenario, learner_config, model)
    except (ValueError, OSError) as error:
        raise UsageError(f"argument --warm-start: {error}") from None


def _check_writable(flag: str, path: str) -> None:
    """Before any work: the file's folder takes a new file (``_io.unwritable``)."""
    from ._io import unwritable

    folder = os.path.dirname(os.path.abspath(path))
    reason = unwritable(folder)
    if reason is not None:
        raise UsageError(f"argument {flag}: cannot write to {folder!r} ({reason})")


def _check_new_file(flag: str, path: str, force: bool) -> None:
    """An output file: its folder writable, and not there already unless ``--force``."""
    _check_writable(flag, path)
    if os.path.exists(path) and not force:
        raise UsageError(f"argument {flag}: {path!r} exists (--force replaces it)")


def _validate_model(args) -> None:
    if args.model not in MODELS:
        raise UsageError(
            f"argument --model: unknown model {args.model!r} (choose from {', '.join(MODELS)})"
        )
    if args.model != "appendix" and args.controller != "ga":
        raise UsageError("argument --model: only with --controller ga (the learner's model)")


def _enable_compilation_cache() -> None:
    import jax

    path = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "terralearn", "jax"
    )
    jax.config.update("jax_compilation_cache_dir", path)


def _scenario(args, base=None):
    """``base`` (the configuration's scenario; default the paper's) with the terrain of
    ``--slope``, ``--mu-s``, ``--mu-w``, ``--c-s`` and ``--c-w``, and the sensor's
    ``--dropout``, the control loop's ``--period-jitter`` and ``--known-state``
    (``terralearn run``)."""
    if base is None:
        from .scenario import Scenario

        base = Scenario.paper()
    changes = {}
    if args.slope is not None:
        changes["slope"] = math.radians(args.slope)
    if args.mu_s is not None:
        changes["mu_s"] = args.mu_s
    if args.mu_w is not None:
        changes["mu_w"] = args.mu_w
    for name in ("c_s", "c_w"):
        if getattr(args, name, None) is not None:
            changes[name] = getattr(args, name)
    if getattr(args, "dropout", None) is not None:
        import dataclasses

        changes["noise"] = dataclasses.replace(base.noise, dropout=args.dropout)
    if getattr(args, "period_jitter", None) is not None:
        changes["period_jitter"] = args.period_jitter / 1e3
    if getattr(args, "known_state", False):
        changes["known_state"] = True
    return base.replace(**changes)


def _learner_config(args, config):
    """The learner's settings: the configuration's ``[learner]`` table, or Table 2's with
    ``--learner paper`` (which a ``[learner]`` table contradicts)."""
    if args.learner != "paper":
        return config.learner
    import tomllib

    from .learn import LearnerConfig

    if args.config:
        with open(args.config, "rb") as f:
            if "learner" in tomllib.load(f):
                raise UsageError("argument --learner: paper, but --config has a [learner] table")
    return LearnerConfig.paper()


def _run(args) -> dict:
    config = _load_config(args.config)
    scenario = _scenario(args, config.scenario)
    _check_laps(args.laps, scenario)
    terrain_keys = _terrain_keys(scenario)  # the values as given, not their float32 roundings
    _enable_compilation_cache()
    from .experiment import run_baseline
    from .experiment.run import summary

    if args.controller == "ga":
        out = _run_learner(args, scenario, _learner_config(args, config))
    elif args.controller == "nn":
        out = _run_network(args, scenario, config.network)
    else:
        result, wall = run_baseline(scenario, args.seed, args.laps, config.baseline)
        out = {**summary("baseline", args.seed, args.laps, result.metrics, wall), "result": result}
    out["trace_file"] = args.trace
    import numpy as np

    trace = out["result"].trace
    measured = np.all(np.isfinite(np.asarray(trace.measurement)), axis=1)
    out["dropout"] = float(scenario.noise.dropout)
    out["lost_readings"] = int(np.sum(np.asarray(trace.active) & ~measured))
    out["period_jitter_ms"] = float(scenario.period_jitter) * 1e3
    out["known_state"] = scenario.known_state
    if args.trace is not None:
        from .experiment.traces import trace_table, write_parquet

        table = trace_table(
            args.controller, args.seed, out["result"], out.get("step_times_s"), out.get("learner")
        )
        write_parquet(args.trace, table)
    for key in ("learner", "result", "step_times_s"):
        out.pop(key, None)
    return {**out, **terrain_keys}


def _run_learner(args, scenario, learner_config) -> dict:
    """``--controller ga``: the run, from ``--warm-start``'s knowledge if given (read and
    checked before anything runs), its final state to ``--save-state``."""
    from .experiment.learner_run import run_learner, save_final_state

    model = _model(args, scenario)
    knowledge = _knowledge(args, scenario, learner_config, model)
    out = run_learner(
        scenario,
        args.seed,
        args.laps,
        config=learner_config,
        model=model,
        knowledge=knowledge,
        evidence=args.warm_evidence,
    )
    out.update(
        known_friction=bool(args.known_friction),
        model=args.model,
        learner_config=args.learner,
        config=args.config,
        warm_start=args.warm_start,
        warm_evidence=bool(args.warm_evidence),
        state_file=args.save_state,
    )
    if args.save_state is not None:
        metadata = {
            "command": "terralearn run",
            **{k: out[k] for k in ("seed", "laps", "model", "learner_config", "warm_start")},
            **_terrain_keys(scenario),
        }
        out["state_time_s"] = save_final_state(
            args.save_state, out["learner"], scenario.traced_terrain(), out["result"], metadata
        )
    return out


def _model(args, scenario):
    """The learner's model structure of ``--model``, pinned to the truth with
    ``--known-friction``."""
    from .learn import FrictionModel, ViscousCoulombModel

    model = FrictionModel if args.model == "appendix" else ViscousCoulombModel
    if not getattr(args, "known_friction", False):
        return model()
    terrain = scenario.terrain
    for c, mu in _TIED:
        if args.model == "appendix" and float(terrain.value(c)) != float(terrain.value(mu)):
            raise UsageError(
                f"argument --{c.replace('_', '-')}: the appendix model ties {c} to {mu}; with"
                " --known-friction use --model viscous-coulomb"
            )
    return model.pinned(*(float(terrain.value(name)) for name in model().names))


def _run_network(args, scenario, config=None) -> dict:
    from .experiment.network_run import run_network, train_network
    from .learn import neural

    if args.network is not None:
        try:
            comparator = neural.load(args.network)
        except (ValueError, OSError) as error:
            raise UsageError(f"argument --network: {error}") from None
        training = {"train_wall_s": 0.0, "train_seed": None}
    else:
        comparator, training = train_network(scenario, args.train_seed, config)
        if args.save_network is not None:
            neural.save(args.save_network, comparator, {"train_seed": args.train_seed})
    out = run_network(scenario, args.seed, args.laps, comparator, training)
    out["network_file"] = args.network or args.save_network
    return out


def _terrain_keys(scenario) -> dict:
    """The terrain as JSON keys: slope, the Coulomb and the viscous coefficients in force
    (``c_s``, ``c_w`` equal to ``mu_s``, ``mu_w`` where tied, Eq. 21)."""
    terrain = scenario.terrain
    return {
        "slope_deg": terrain.slope_deg,
        **{name: float(terrain.value(name)) for name in terrain.COEFFICIENTS},
    }


def _terrain_text(out: dict) -> str:
    """``slope=.. deg mu_s=.. mu_w=..``, with the viscous coefficients where not tied and
    the sensor's dropout where set."""
    text = f"slope={out['slope_deg']:.1f} deg mu_s={out['mu_s']:g} mu_w={out['mu_w']:g}"
    for c, mu in _TIED:
        if out[c] != out[mu]:
            text += f" {c}={out[c]:g}"
    if out.get("dropout"):
        text += f" dropout={out['dropout']:g} ({out['lost_readings']} readings lost)"
    if out.get("period_jitter_ms"):
        text += f" period jitter={out['period_jitter_ms']:g} ms"
    if out.get("known_state"):
        text += " state known (no estimator)"
    return text


def _print_table(out: dict) -> None:
    if out["controller"] == "ga":
        _print_learner(out)
        return
    extra = []
    if out["controller"] == "nn":
        extra = [
            ("exploration (simulated) [s]", f"{out['exploration_sim_s']:.0f}"),
            ("training wall time [s]", f"{out['train_wall_s']:.1f}"),
            ("online step [ms] p50 / p99", f"{out['step_ms_p50']:.3f} / {out['step_ms_p99']:.3f}"),
        ]
    print(f"terralearn run: controller={out['controller']} seed={out['seed']} {_terrain_text(out)}")
    rows = [
        ("laps completed", f"{out['laps']} / {out['laps_target']}"),
        ("simulated time T_f [s]", f"{out['sim_time_s']:.1f}"),
        ("J_r  = int |r^T/b| dt [m s]", f"{out['J_r']:.2f}"),
        ("J_v  = int |V_d - V.b1| dt [m]", f"{out['J_v']:.2f}"),
        ("J_tot", f"{out['J_tot']:.2f}"),
        ("wall time after compilation [s]", f"{out['wall_s']:.3f}"),
        *extra,
    ]
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")
    _print_trace_file(out)


def _print_learner(out: dict) -> None:
    print(
        f"terralearn run: controller=ga seed={out['seed']} {_terrain_text(out)}"
        f" model={out['model']}"
        + (" (friction given to the learner: --known-friction)" if out["known_friction"] else "")
        + (f" learner={out['learner_config']}" if out["learner_config"] != "default" else "")
    )
    if out["warm_start"] is not None:
        carried = "model, gains and evidence" if out["warm_evidence"] else "model and gains"
        print(f"  warm start: the {carried} saved in {out['warm_start']}")
    rows = [
        ("laps completed", f"{out['laps']} / {out['laps_target']}"),
        ("simulated time T_f [s]", f"{out['sim_time_s']:.1f}"),
        ("first switch to the learned policy [s]", f"{out['switch_time_s']:.1f}"),
        ("T_c control / dynamics [s]", f"{out['T_c_control']:.1f} / {out['T_c_dynamics']:.1f}"),
        (
            "J_r, J_v, J_tot over [T_c, T_f]",
            f"{out['J_r']:.2f}, {out['J_v']:.2f}, {out['J_tot']:.2f}",
        ),
        (
            "J_r, J_v, J_tot over [0, T_f]",
            f"{out['J_r_full']:.2f}, {out['J_v_full']:.2f}, {out['J_tot_full']:.2f}",
        ),
        ("online step [ms] p50 / p99", f"{out['step_ms_p50']:.2f} / {out['step_ms_p99']:.2f}"),
        ("wall time after compilation [s]", f"{out['wall_s']:.3f}"),
    ]
    width = max(len(r[0]) for r in rows)
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")
    print(out["equations"])
    if out["state_file"] is not None:
        print(f"wrote the learner state at t = {out['state_time_s']:.1f} s to {out['state_file']}")
    _print_trace_file(out)


def _print_trace_file(out: dict) -> None:
    if out["trace_file"] is not None:
        print(f"wrote the per-step trace to {out['trace_file']}")


def _finite_or_none(value):
    """NaN / inf (e.g. 'never switched') as JSON null: strict JSON has no NaN."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    return value


def _load_config(path):
    """The experiment configuration of ``--config`` (the defaults without one); a bad file
    or key is a :class:`UsageError` naming it."""
    from .experiment import config as experiment_config

    try:
        return experiment_config.load(path) if path else experiment_config.ExperimentConfig()
    except experiment_config.ConfigError as error:
        raise UsageError(f"config: {error}" if path else str(error)) from None


def _validate_sweep(args) -> None:
    if args.controller not in ("baseline", "ga"):
        raise UsageError(
            f"argument --controller: unknown controller {args.controller!r} "
            "(choose from baseline, ga)"
        )
    for flag, value in (("--seeds", args.seeds), ("--laps", args.laps), ("--chunk", args.chunk)):
        if value < 1:
            raise UsageError(f"argument {flag}: must be >= 1, got {value}")
    if args.first_seed < 0:
        raise UsageError(f"argument --first-seed: must be >= 0, got {args.first_seed}")
    _validate_learner_name(args)
    if args.cores is not None:
        usable = len(os.sched_getaffinity(0))
        if args.cores < 1:
            raise UsageError(f"argument --cores: must be >= 1, got {args.cores}")
        if args.cores > usable:
            raise UsageError(
                f"argument --cores: {args.cores} exceeds the {usable} core(s) this process may use"
            )
    _validate_warm_start(args)
    if args.vary:
        if args.controller != "ga":
            raise UsageError("argument --vary: varies the learner; needs --controller ga")
        keys = [key for key, _ in args.vary]
        twice = sorted({key for key in keys if keys.count(key) > 1})
        if twice:
            raise UsageError(f"argument --vary: {twice[0]} given twice")
    _validate_ranges(args)
    _validate_model(args)
    if args.out is not None:
        if not args.out.endswith(".parquet"):
            raise UsageError(f"argument --out: must end in .parquet, got {args.out!r}")
        _check_new_file("--out", args.out, args.force)


def _sweep(args) -> int:
    _validate_sweep(args)
    import jax

    from .experiment.batch import campaign, terrain_grid, use_cpu_cores

    cores = use_cpu_cores(args.cores)  # before anything starts JAX's CPU backend
    config = _load_config(args.config)
    _check_laps(args.laps, config.scenario)
    learner = _learner_config(args, config)
    settings = None
    if args.vary:
        from .experiment import config as experiment_config

        try:
            settings = experiment_config.learner_grid(learner, dict(args.vary))
        except experiment_config.ConfigError as error:
            raise UsageError(f"argument --vary: {error}") from None
    model = _model(args, config.scenario)
    knowledge = _knowledge(args, config.scenario, learner, model)
    _enable_compilation_cache()
    terrain = config.scenario.terrain  # float32 leaves: rounded back to what a user wrote
    terrains = terrain_grid(
        args.slope or [round(terrain.slope_deg, 4)],
        args.mu_s or [round(float(terrain.mu_s), 6)],
        args.mu_w or [round(float(terrain.mu_w), 6)],
        *(
            getattr(args, name) or (None if c is None else [round(float(c), 6)])
            for name, c in (("c_s", terrain.c_s), ("c_w", terrain.c_w))
        ),
        dropout=args.dropout,
        period_jitter_ms=args.period_jitter,
    )
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    rows, walls = campaign(
        terrains,
        args.controller,
        seeds,
        args.laps,
        config=learner,
        scenario=config.scenario,
        baseline=config.baseline,
        settings=settings,
        model=model if args.controller == "ga" else None,
        knowledge=knowledge,
        evidence=args.warm_evidence,
        chunk=args.chunk,
    )
    if args.out is not None:
        import pyarrow as pa

        from .experiment.traces import write_parquet

        write_parquet(args.out, pa.Table.from_pylist(rows))
    info = {
        "controller": args.controller,
        "config": args.config,
        "learner": args.learner,
        "model": args.model,
        "coefficients": list(model.names),
        "warm_start": args.warm_start,
        "warm_evidence": bool(args.warm_evidence),
        "terrains": len(terrains),
        "settings": settings or [{}],
        "seeds": seeds,
        "laps": args.laps,
        "devices": len(jax.devices()),
        "cores": cores,
        "chunk": args.chunk,
        "wall_s": walls,
        "runs_per_s": {k: len(rows) / w for k, w in walls.items()},
    }
    if args.json:
        runs = [{k: _finite_or_none(v) for k, v in r.items()} for r in rows]
        print(json.dumps({**info, "runs": runs}, allow_nan=False))
        return 0
    _print_sweep(info, terrains, rows, args.out)
    return 0


def _print_sweep(info, terrains, rows, out) -> None:
    import numpy as np

    walls = ", ".join(
        f"{k} {w:.1f} s ({info['runs_per_s'][k]:.2f} runs/s)" for k, w in info["wall_s"].items()
    )
    print(
        f"terralearn sweep: controller={info['controller']}"
        + (f" learner={info['learner']}" if info["controller"] == "ga" else "")
        + f" {info['terrains']} terrain(s) x "
        + (f"{len(info['settings'])} setting(s) x " if len(info["settings"]) > 1 else "")
        + f"{len(info['seeds'])} seed(s) x {info['laps']} lap(s), {info['devices']} device(s), "
        f"{info['chunk']} slots per device; after compilation: {walls}"
    )
    if info["warm_start"] is not None:
        carried = "model, gains and evidence" if info["warm_evidence"] else "model and gains"
        print(f"every learner run warm-started from the {carried} saved in {info['warm_start']}")
    from .experiment.batch import terrain_value

    ga = info["controller"] == "ga"
    varied = list(info["settings"][0])
    # the terrain's columns: slope, mu_s, mu_w, the viscous ones, the sensor's dropout and
    # the loop's period jitter where the grid sets them
    optional = ("c_s", "c_w", "dropout", "period_jitter_ms")
    shown = ["mu_s", "mu_w", *(c for c in optional if c in terrains[0])]
    names = info["coefficients"]
    listed = ", ".join(names)
    header = ["slope", *shown, *varied, "laps (min)", "J_tot baseline, median"]
    if ga:
        header += [
            "J ratio, median (max)",
            "T_c control [s], median",
            "in control by 150 s",
            f"{listed}: within 5% of the truth at the end",
            f"{listed}: truth in the final 95% interval",
            f"{listed}: identifiable at the end",
        ]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    groups = [(t, k) for t in range(len(terrains)) for k in range(len(info["settings"]))]
    for t, k in groups:
        terrain, setting = terrains[t], info["settings"][k]
        mine = [r for r in rows if r["terrain"] == t and r.get("setting", 0) == k]
        laps = min(r["laps"] for r in mine)
        base = np.median([r.get("J_tot_baseline", r["J_tot"]) for r in mine])
        cells = [f"{terrain['slope_deg']:g}", *(f"{terrain[n]:g}" for n in shown)]
        cells += [f"{setting[key]:g}" for key in varied]
        cells += [f"{laps}", f"{base:.2f}"]
        if ga:
            ratio = np.array([r["J_ratio"] for r in mine])
            t_c = np.nan_to_num(np.array([r["T_c_control"] for r in mine]), nan=np.inf)
            median_tc = np.median(t_c)
            truth = {n: terrain_value(terrain, n) for n in names}
            cover = [
                np.mean([r[f"{n}_low"] <= truth[n] <= r[f"{n}_high"] for r in mine]) for n in names
            ]
            ident = [np.mean([r[f"{n}_identifiable"] for r in mine]) for n in names]
            near = [
                np.mean([abs(r[f"{n}_hat"] - truth[n]) <= 0.05 * truth[n] for r in mine])
                for n in names
            ]
            cells += [
                f"{np.median(ratio):.2f} ({np.max(ratio):.2f})",
                "never" if np.isinf(median_tc) else f"{median_tc:.1f}",
                f"{np.mean(t_c <= 150.0):.0%}",
                *(", ".join(f"{v:.0%}" for v in column) for column in (near, cover, ident)),
            ]
        print("| " + " | ".join(cells) + " |")
    if out is not None:
        print(f"wrote {out} ({len(rows)} runs, one row each)")


def _reproduce(args, argv) -> int:
    import dataclasses

    for flag, value in (("--seeds", args.seeds), ("--laps", args.laps)):
        if value is not None and value < 1:
            raise UsageError(f"argument {flag}: must be >= 1, got {value}")
    config = _load_config(args.config)
    run = config.run
    if args.seeds is not None:
        run = dataclasses.replace(run, seeds=args.seeds)
    if args.laps is not None:
        run = dataclasses.replace(run, laps=args.laps)
    config = dataclasses.replace(config, run=run)
    _check_laps(run.laps, config.scenario, "argument --laps" if args.laps else "config: run.laps")
    _enable_compilation_cache()
    from tqdm import tqdm

    from .experiment.reproduce import Interrupted, OutputError, check_output, reproduce
    from .reports.report import markdown_tables

    try:
        check_output(args.out, args.force)
    except OutputError as error:
        raise UsageError(str(error)) from None
    total = 3 * run.seeds + 1
    with tqdm(total=total, desc="terralearn reproduce", unit="run", file=sys.stderr) as bar:

        def tick(description):
            if _TERMINATED:  # a kill whose KeyboardInterrupt Python swallowed (see main)
                raise KeyboardInterrupt
            bar.set_postfix_str(description)
            bar.update()

        try:
            out = reproduce(config, args.out, args.force, tick, ["terralearn", *argv])
        except Interrupted as stop:
            bar.close()
            print(
                f"terralearn: interrupted; partial results (no report) in {stop.partial}",
                file=sys.stderr,
            )
            return 130
    import json as _json

    tables = _json.loads((out / "tables.json").read_text())
    print("\n".join(markdown_tables(tables)))
    print(f"wrote {out}/ (report.md, tables.json, figures/, traces/, manifest.json)")
    return 0


def _report(args) -> int:
    from pathlib import Path

    folder = Path(args.dir)
    for name in ("manifest.json", "results/runs.json"):
        if not (folder / name).is_file():
            raise UsageError(f"argument dir: {str(folder / name)!r} not found")
    from .reports import make_report
    from .reports.report import markdown_tables

    try:
        tables = make_report(folder)
    except (ValueError, KeyError, OSError) as error:
        raise UsageError(f"argument dir: cannot read the saved results ({error})") from None
    print("\n".join(markdown_tables(tables)))
    print(f"remade {folder}/report.md, tables.json and figures/")
    return 0


def _show(args) -> int:
    if not os.path.isfile(args.file):
        raise UsageError(f"argument file: no such file {args.file!r}")
    from .learn import checkpoint

    try:
        header = checkpoint.read_header(args.file)
        text = None if args.json else checkpoint.describe(header)
    except (ValueError, KeyError, TypeError) as error:
        raise UsageError(f"argument file: {error}") from None
    if args.json:
        shown = {k: v for k, v in header.items() if k not in ("layout", "key_impls")}
        print(json.dumps(shown, allow_nan=False))
    else:
        print(f"{args.file}: {text}")
    return 0


def _identify(args) -> int:
    """``terralearn identify LOG``: the learner replayed over a logged drive
    (:func:`terralearn.experiment.identify.identify_log`)."""
    if not os.path.isfile(args.log):
        raise UsageError(f"argument log: no such file {args.log!r}")
    _validate_seed(args.seed)
    if args.slope is not None and not 0.0 <= args.slope < 60.0:
        raise UsageError(f"argument --slope: must be in [0, 60) degrees, got {args.slope}")
    if args.model not in MODELS:
        raise UsageError(
            f"argument --model: unknown model {args.model!r} (choose from {', '.join(MODELS)})"
        )
    _validate_learner_name(args)
    _validate_outputs(args)
    import numpy as np

    from ._io import log_on_grid, read_log

    try:  # read and checked before JAX loads
        measurements, applied, times = read_log(args.log)
    except (ValueError, OSError) as error:
        raise UsageError(f"argument log: {error}") from None
    rows = measurements.shape[0]
    if rows < 2:
        raise UsageError(f"argument log: {rows} rows; needs at least 2 control periods")
    if not np.all(np.isfinite(applied) | np.isnan(applied)):
        raise UsageError("argument log: steer and wheel_rate must be finite (NaN: not known)")
    config = _load_config(args.config)
    scenario = config.scenario
    if args.slope is not None:
        scenario = scenario.replace(slope=math.radians(args.slope))
    learner_config = _learner_config(args, config)
    dt = float(scenario.dt)
    filled = np.zeros(rows, bool)
    durations = None
    if times is not None:
        try:  # dropped rows become periods without a measurement; the rover's clock gives
            # each period's own duration, where its loop did not keep dt
            measurements, applied, filled, durations = log_on_grid(measurements, applied, times, dt)
        except ValueError as error:
            raise UsageError(f"argument log: {error}") from None
    periods = measurements.shape[0]
    measured = np.all(np.isfinite(measurements), axis=1)
    _enable_compilation_cache()
    import time as clock

    import jax

    from .experiment.identify import identify_log
    from .learn import FrictionModel, ViscousCoulombModel

    model = FrictionModel() if args.model == "appendix" else ViscousCoulombModel()
    start = clock.perf_counter()
    online, state, history = identify_log(
        scenario,
        measurements,
        applied,
        learner_config,
        model,
        jax.random.key(args.seed),
        durations,
    )
    history = jax.tree.map(np.asarray, history)
    estimates = jax.tree.map(np.asarray, online.learner.estimates(state[1]))
    wall = clock.perf_counter() - start
    out = {
        "log": args.log,
        "rows": rows,
        "periods": periods,
        "missing_periods": int(np.sum(~measured)),
        "dropped_rows": int(np.sum(filled)),
        # the spread of the periods by the log's clock (0: every period dt), over the periods
        # whose row and the row before are in the log (the others are dt placeholders)
        "period_jitter_ms": (
            0.0
            if durations is None
            else float(np.std(durations[1:][~filled[1:] & ~filled[:-1]] - dt)) * 1e3
        ),
        "duration_s": periods * dt,
        "slope_deg": scenario.terrain.slope_deg,
        "model": args.model,
        "learner_config": args.learner,
        "seed": args.seed,
    }
    for i, name in enumerate(model.names):
        out[f"{name}_hat"] = float(estimates.value[i])
        out[f"{name}_ci"] = [float(estimates.low[i]), float(estimates.high[i])]
        out[f"{name}_identifiable"] = bool(estimates.identifiable[i])
        # from when on the log located it for good (None: not identifiable at its end)
        lost = np.flatnonzero(~history.identifiable[:, i])
        since = (lost[-1] + 1 if lost.size else 0) if estimates.identifiable[i] else None
        since = None if since is None else round(since * dt, 9)
        out[f"{name}_identifiable_since_s"] = since
    out["wall_s"] = wall
    out["state_file"] = args.save_state
    out["trace_file"] = args.trace
    if args.trace is not None:
        import pyarrow as pa

        from .experiment.traces import write_parquet

        columns = {
            "step": np.arange(periods, dtype=np.int32),
            "time": np.arange(periods) * dt,
            "measured": measured,
        }
        for i, name in enumerate(model.names):
            columns[f"{name}_hat"] = history.value[:, i]
            columns[f"{name}_low"] = history.low[:, i]
            columns[f"{name}_high"] = history.high[:, i]
            columns[f"{name}_identifiable"] = history.identifiable[:, i]
        write_parquet(args.trace, pa.table(columns))
    if args.save_state is not None:
        metadata = {"command": "terralearn identify", "log": os.path.basename(args.log)}
        metadata.update({k: out[k] for k in ("periods", "slope_deg", "model", "seed")})
        online.save(args.save_state, state, (periods - 1) * dt, metadata)
    if args.json:
        print(json.dumps({k: _finite_or_none(v) for k, v in out.items()}, allow_nan=False))
        return 0
    missing = out["missing_periods"]
    print(
        f"{args.log}: {periods} control periods ({periods * dt:g} s) on a"
        f" {out['slope_deg']:g} deg slope"
        + (f", {missing} of them without a measurement" if missing else "")
        + f", {wall:.1f} s"
    )
    print(model.equations(estimates.value, estimates.low, estimates.high, estimates.identifiable))
    for name in model.names:
        since = out[f"{name}_identifiable_since_s"]
        if since is not None:
            print(f"  {name} identifiable from {since:g} s of the log on")
    if args.save_state is not None:
        print(f"learner state written to {args.save_state} (terralearn show, --warm-start)")
    if args.trace is not None:
        print(f"estimates after every control period written to {args.trace}")
    return 0


#: the signals received (SIGTERM), for the progress callbacks to act on when the
#: KeyboardInterrupt raised for one was swallowed
_TERMINATED: list[int] = []


def _on_terminate(signum, frame):
    """SIGTERM as Ctrl-C. The ``KeyboardInterrupt`` is raised wherever Python runs when the
    signal arrives; inside a garbage-collection callback (JAX registers one) Python prints
    it as ignored and goes on, so the signal is also recorded for ``reproduce``'s progress
    callback to raise again after the current run."""
    _TERMINATED.append(signum)
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    import signal

    parser = build_parser()
    raw = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(raw)
    # a kill (SIGTERM) is handled as Ctrl-C: the partial results are kept and named
    signal.signal(signal.SIGTERM, _on_terminate)
    try:
        if args.command == "reproduce":
            return _reproduce(args, raw)
        if args.command == "report":
            return _report(args)
        if args.command == "show":
            return _show(args)
        if args.command == "identify":
            return _identify(args)
        if args.command == "sweep":
            return _sweep(args)
        if args.command == "run":
            _validate_run(args)
            out = _run(args)
            if args.json:
                out = {k: _finite_or_none(v) for k, v in out.items() if k != "equations"}
                print(json.dumps(out, allow_nan=False))
            else:
                _print_table(out)
    except UsageError as error:  # argparse's own prefix, so every refusal reads alike
        print(f"terralearn {args.command}: error: {error}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader went away (`| head`): stop quietly, as cat does
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    return 0


if __name__ == "__main__":
    sys.exit(main())
