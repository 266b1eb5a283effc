"""Learner accuracy over seeds and terrains (issue 3, "What it must achieve").

Run: ``python -m benchmarks.learner_eval [--seeds N] [--laps L] [--terrains paper,icy,...]``.

For every terrain, N seeds run as one vmapped batch of closed loops (baseline and
learner from the same starts and noise draws). Reported per terrain: mu_w within 5% of
the truth from 60 s on (fraction of seeds), 95% interval coverage of both coefficients
at 60 s, at the end and over every step from 60 s on, mu_s within 5% or honestly
flagged, the evidence resets (prior-data conflicts), identifiability flags, first
switch time, and J_tot of the learner over the baseline's on the same seeds (both over
[0, T_f]).

``--truth-substeps`` / ``--truth-sweeps`` integrate the truth more finely than the learner's
model (which keeps the simulator's default 100 substeps and 4 Gauss-Seidel sweeps per period):
a model that is not the truth's own discretization, as on a real rover, whose motion is
continuous (``docs/learner.md`` section 4).

``--model-pose-update euler`` gives the learner's model the Euler pose update of stop 41 and
before (the truth keeps the default trapezoid).

``--known-friction`` pins the friction model's bounds to the true coefficients (+-0.1%):
the same learner with identification made perfect, so that what falls short is the control
side's (policy form, control population, fallback rule), not the identification's.

``--known-state`` tells the learner and the baseline the true state instead of the
estimator's (``Scenario.known_state``): what is left with sensing made perfect.
``--desired-speed`` sets ``V_d`` (the paper's 0.2 m/s by default) for both controllers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys

import jax
import jax.numpy as jnp
import numpy as np

from terralearn import Scenario
from terralearn.dynamics import MoreauStepper
from terralearn.dynamics.stepper import POSE_UPDATES
from terralearn.experiment import default_steps, simulate
from terralearn.experiment.convergence import control_convergence_time
from terralearn.experiment.run import baseline_controller
from terralearn.learn import (
    FrictionModel,
    GainPolicy,
    Learner,
    LearnerConfig,
    SlopeFramePolicy,
    TrackFramePolicy,
    gain_weights_for,
)

TERRAINS = {
    "paper": dict(slope=30.0, mu_s=5.0, mu_w=1.0),
    "icy": dict(slope=20.0, mu_s=3.0, mu_w=0.6),
    "steep": dict(slope=40.0, mu_s=6.0, mu_w=1.5),
    "slick": dict(slope=15.0, mu_s=2.0, mu_w=0.4),
    # lateral friction low enough that the rover slides sideways:
    # on 'sliding' only once the learned policy drives (never in the first 60 s), on 'skid'
    # and 'glaze' in about 3 of every 4 control periods from the start
    "sliding": dict(slope=20.0, mu_s=0.8, mu_w=1.0),
    "skid": dict(slope=30.0, mu_s=0.6, mu_w=1.0),
    "glaze": dict(slope=30.0, mu_s=0.4, mu_w=0.6),
}

# the policy forms of terralearn/learn/policies.py, by the name the scripts take
POLICIES = {"paper": GainPolicy, "slope-frame": SlopeFramePolicy, "track-frame": TrackFramePolicy}


def usage_error(prog: str, message: str):
    """A benchmark script's argument error: one line on stderr, exit status 2."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def check_arguments(prog: str, terrains: list[str], **positive: int):
    """One-line errors for an unknown terrain name or a count below 1 (``--flag-name``
    from the keyword ``flag_name``)."""
    for name in terrains:
        if name not in TERRAINS:
            usage_error(prog, f"argument --terrains: unknown terrain {name!r}")
    for flag, value in positive.items():
        if value < 1:
            usage_error(prog, f"argument --{flag.replace('_', '-')}: must be >= 1, got {value}")


def _median_max(times) -> str:
    """Median (max) of per-seed times [s], a missing time (NaN: the seed never switched or
    never converged) counted as later than any: "never" where it decides."""
    t = np.nan_to_num(np.asarray(times, float), nan=np.inf)
    median, worst = (("never" if np.isinf(v) else f"{v:.1f}") for v in (np.median(t), t.max()))
    never = int(np.isinf(t).sum())
    return f"{median} ({worst})" + (f", {never} never" if never else "")


def scenario_for(terrain: dict) -> Scenario:
    """The paper scenario on one of :data:`TERRAINS` (slope in degrees)."""
    return Scenario.paper().replace(
        slope=math.radians(terrain["slope"]), mu_s=terrain["mu_s"], mu_w=terrain["mu_w"]
    )


def evaluate(
    name,
    terrain,
    seeds,
    laps,
    config,
    policy=None,
    key=0,
    known_friction=False,
    truth_stepper: MoreauStepper | None = None,
    model_stepper: MoreauStepper | None = None,
    known_state=False,
    desired_speed=None,
):
    scenario = scenario_for(terrain).replace(known_state=known_state)
    if desired_speed is not None:
        scenario = scenario.replace(desired_speed=desired_speed)
    if truth_stepper is not None:
        scenario = scenario.replace(stepper=truth_stepper)
    truth = np.array([terrain["mu_s"], terrain["mu_w"]])
    model = FrictionModel.pinned(terrain["mu_s"], terrain["mu_w"]) if known_friction else None
    # the learner's model keeps its own numerics (the default's) whatever the truth's
    learner = Learner.for_scenario(
        scenario, config, model=model, policy=policy, model_stepper=model_stepper or MoreauStepper()
    )
    steps = default_steps(scenario, laps)
    keys = jax.random.split(jax.random.key(key), seeds)
    laps_arr = jnp.asarray(float(laps))
    run = jax.jit(jax.vmap(lambda k: simulate(scenario, learner, k, laps_arr, steps)))
    base = jax.jit(
        jax.vmap(lambda k: simulate(scenario, baseline_controller(), k, laps_arr, steps))
    )
    res, ref = run(keys), base(keys)
    est = res.trace.controller.estimates
    value, low, high = (np.asarray(x) for x in (est.value, est.low, est.high))
    ident = np.asarray(est.identifiable)
    active = np.asarray(res.trace.active)
    k60 = int(round(60.0 / float(scenario.dt)))
    rows = {}
    within, both, lateral = [], [], []
    cover60, cover_end, id_end, switch, j_tc, t_cs = [], [], [], [], [], []
    cover_time, mu_s_ok, spells, far, far_base = [], [], [], [], []
    resets = np.asarray(res.trace.controller.evidence_reset).sum(axis=1)
    escapes = np.asarray(res.trace.controller.velocity_reset).sum(axis=1)
    # probing (an option; both zero with it off): on these uniform terrains every change of
    # ground the learner reports is a false alarm
    probing = np.asarray(res.trace.controller.probing)
    changes = np.asarray(res.trace.controller.ground_changed).sum(axis=1)
    dt = float(scenario.dt)
    for s in range(seeds):
        n = int(active[s].sum())
        rel = np.abs(value[s, k60:n, 1] - truth[1]) / truth[1]
        within.append(bool(np.all(rel <= 0.05)))
        rel_both = np.abs(value[s, k60:n] - truth) / truth
        both.append(bool(np.all(rel_both <= 0.05)))
        lateral.append(np.asarray(res.trace.slipping[s, :k60])[:, [1, 3]].any(axis=1).mean())
        cover60.append((low[s, k60] <= truth) & (truth <= high[s, k60]))
        cover_end.append((low[s, n - 1] <= truth) & (truth <= high[s, n - 1]))
        id_end.append(ident[s, n - 1])
        covered = (low[s, k60:n] <= truth) & (truth <= high[s, k60:n])
        cover_time.append(covered.mean(axis=0))
        rel_s = abs(value[s, n - 1, 0] - truth[0]) / truth[0]
        mu_s_ok.append(bool(rel_s <= 0.05 if ident[s, n - 1, 0] else cover_end[-1][0]))
        acted = np.asarray(res.trace.acted[s, :n])
        times = np.asarray(res.trace.time[s, :n])
        dist = np.asarray(res.trace.distance[s, :n])
        t_c = control_convergence_time(times, acted, dist)
        out = np.abs(dist[k60:]) > 0.05  # spells: runs of steps beyond the band
        spells.append(int(np.sum(out[1:] & ~out[:-1]) + (out[0] if out.size else 0)))
        far.append(float(np.abs(dist[k60:]).max()))
        n_base = int(np.asarray(ref.trace.active[s]).sum())
        far_base.append(float(np.abs(np.asarray(ref.trace.distance[s, k60:n_base])).max()))
        t_cs.append(t_c)
        window = times >= (t_c if np.isfinite(t_c) else 0.0)
        speed = np.asarray(res.trace.speed_error[s, :n])
        j_tc.append((np.abs(dist[window]).sum() + np.abs(speed[window]).sum()) * dt)
        switch.append(
            float(np.flatnonzero(acted == 1)[0]) * float(scenario.dt) if acted.any() else np.nan
        )
    cover60, cover_end, id_end = np.array(cover60), np.array(cover_end), np.array(id_end)
    ratio = np.asarray(res.metrics.J_tot) / np.asarray(ref.metrics.J_tot)
    rows["mu_w within 5% from 60 s on"] = f"{np.mean(within):.0%}"
    rows["mu_s and mu_w within 5% from 60 s on"] = f"{np.mean(both):.0%}"
    rows["periods with a lateral slide in the first 60 s, median"] = f"{np.median(lateral):.0%}"
    rows["95% CI coverage mu_s, mu_w at 60 s"] = (
        f"{cover60[:, 0].mean():.0%}, {cover60[:, 1].mean():.0%}"
    )
    rows["95% CI coverage mu_s, mu_w at end"] = (
        f"{cover_end[:, 0].mean():.0%}, {cover_end[:, 1].mean():.0%}"
    )
    cover_time = np.array(cover_time)
    rows["95% CI coverage mu_s, mu_w over [60 s, T_f] (share of steps)"] = (
        f"{cover_time[:, 0].mean():.0%}, {cover_time[:, 1].mean():.0%}"
    )
    rows["mu_s within 5%, or not identifiable and covered, at end"] = f"{np.mean(mu_s_ok):.0%}"
    rows["evidence resets per run, median (max)"] = f"{np.median(resets):.0f} ({resets.max()})"
    rows["of which velocity-trap escapes, median (max)"] = (
        f"{np.median(escapes):.0f} ({escapes.max()})"
    )
    if config.probe_after > 0:
        share = [probing[s, : int(active[s].sum())].mean() for s in range(seeds)]
        rows["periods probing, median (max)"] = f"{np.median(share):.0%} ({np.max(share):.0%})"
        rows["changes of ground reported (all false here), median (max)"] = (
            f"{np.median(changes):.0f} ({changes.max()})"
        )
    rows["identifiable at end mu_s, mu_w"] = f"{id_end[:, 0].mean():.0%}, {id_end[:, 1].mean():.0%}"
    rows["first switch [s] median (max)"] = _median_max(switch)
    rows["laps completed (min)"] = f"{int(np.min(np.asarray(res.metrics.laps)))}"
    rows["J_tot learner / baseline, median (max)"] = f"{np.median(ratio):.2f} ({np.max(ratio):.2f})"
    ratio_tc = np.array(j_tc) / np.asarray(ref.metrics.J_tot)
    rows["T_c control [s] median (max)"] = _median_max(t_cs)
    rows["learned policy in control by 150 s (T_c <= 150 s)"] = (
        f"{np.mean(np.nan_to_num(t_cs, nan=np.inf) <= 150.0):.0%}"
    )
    rows["spells over 0.05 m from 60 s on, median (max)"] = (
        f"{np.median(spells):.0f} ({np.max(spells)})"
    )
    rows["max distance from 60 s on [m], learner median (max), baseline median"] = (
        f"{np.median(far):.3f} ({np.max(far):.3f}), {np.median(far_base):.3f}"
    )
    rows["J_tot learner [T_c, T_f] / baseline, median (max)"] = (
        f"{np.median(ratio_tc):.2f} ({np.max(ratio_tc):.2f})"
    )
    rows["J_tot learner, baseline (means)"] = (
        f"{np.mean(np.asarray(res.metrics.J_tot)):.1f}, "
        f"{np.mean(np.asarray(ref.metrics.J_tot)):.1f}"
    )
    return rows


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--laps", type=int, default=3)
    parser.add_argument("--terrains", default=",".join(TERRAINS))
    parser.add_argument("--paper-mode", action="store_true", help="LearnerConfig.paper()")
    parser.add_argument("--set", default="{}", help="JSON of LearnerConfig overrides")
    parser.add_argument(
        "--key", type=int, default=0, help="root PRNG key of the seeds (another set of seeds)"
    )
    parser.add_argument("--policy", default="paper", choices=list(POLICIES), help="policy form")
    parser.add_argument(
        "--known-friction",
        action="store_true",
        help="pin the friction model's bounds to the true coefficients (+-0.1%%): the control"
        " side alone, as if identification were perfect",
    )
    parser.add_argument(
        "--known-state",
        action="store_true",
        help="tell the learner and the baseline the true state (Scenario.known_state): no"
        " estimator's error",
    )
    parser.add_argument(
        "--desired-speed", type=float, default=None, help="V_d [m/s] (default: the paper's 0.2)"
    )
    default = MoreauStepper()
    parser.add_argument(
        "--truth-substeps",
        type=int,
        default=default.substeps,
        help="substeps per control period of the truth's stepper (the learner's model keeps"
        f" {default.substeps})",
    )
    parser.add_argument(
        "--truth-sweeps",
        type=int,
        default=default.sweeps,
        help="Gauss-Seidel sweeps per substep of the truth's stepper (the learner's model"
        f" keeps {default.sweeps})",
    )
    parser.add_argument(
        "--model-pose-update",
        default=default.pose_update,
        help="the learner's model's pose update, " + " or ".join(POSE_UPDATES) + " (docs/model.md"
        " section 3; the truth's: the default)",
    )
    args = parser.parse_args(argv)
    names = args.terrains.split(",")
    check_arguments(
        "learner_eval",
        names,
        seeds=args.seeds,
        laps=args.laps,
        truth_substeps=args.truth_substeps,
        truth_sweeps=args.truth_sweeps,
    )
    if args.desired_speed is not None and not (
        math.isfinite(args.desired_speed) and args.desired_speed > 0
    ):
        usage_error(
            "learner_eval", f"argument --desired-speed: must be > 0 m/s, got {args.desired_speed}"
        )
    if args.model_pose_update not in POSE_UPDATES:
        usage_error(
            "learner_eval",
            f"argument --model-pose-update: {args.model_pose_update!r} is not "
            + " or ".join(POSE_UPDATES),
        )
    truth_stepper = MoreauStepper(substeps=args.truth_substeps, sweeps=args.truth_sweeps)
    model_stepper = MoreauStepper(pose_update=args.model_pose_update)
    config = LearnerConfig.paper() if args.paper_mode else LearnerConfig()
    try:
        told = json.loads(args.set)
    except json.JSONDecodeError as err:
        usage_error("learner_eval", f"argument --set: not JSON ({err.msg})")
    if not isinstance(told, dict):
        usage_error("learner_eval", "argument --set: a JSON object of LearnerConfig fields")
    fields = {f.name for f in dataclasses.fields(LearnerConfig)}
    for k in told:
        if k not in fields:
            usage_error("learner_eval", f"argument --set: {k!r} is not a LearnerConfig field")
    overrides = {k: jnp.asarray(v, float) if isinstance(v, list) else v for k, v in told.items()}
    policy = None
    if args.policy != "paper":
        policy = POLICIES[args.policy]()
        # Table 2's two penalised gains, on the same entries of the wider K
        penalised = {("phi", "dV"): 1e-7, ("omega_w", "delta"): 1e-7}
        overrides.setdefault("gain_weights", gain_weights_for(policy, penalised))
    config = dataclasses.replace(config, **overrides)
    try:  # the settings' own checks, before anything compiles
        Learner.for_scenario(Scenario.paper(), config, policy=policy)
    except (TypeError, ValueError) as err:
        usage_error("learner_eval", f"argument --set: {err}")
    table = {
        name: evaluate(
            name,
            TERRAINS[name],
            args.seeds,
            args.laps,
            config,
            policy,
            args.key,
            args.known_friction,
            truth_stepper,
            model_stepper,
            args.known_state,
            args.desired_speed,
        )
        for name in names
    }
    keys = list(next(iter(table.values())))
    mode = "paper mode" if args.paper_mode else "default"
    if args.known_friction:
        mode += ", known friction"
    if args.known_state:
        mode += ", known state"
    if args.desired_speed is not None:
        mode += f", V_d {args.desired_speed:g} m/s"
    if told:
        mode += f", set {json.dumps(told)}"
    if truth_stepper != default or model_stepper != default:
        mode += (
            f", truth {truth_stepper.substeps} substeps x {truth_stepper.sweeps} sweeps,"
            f" model {model_stepper.substeps} x {model_stepper.sweeps}"
            f" ({model_stepper.pose_update} pose update)"
        )
    seeds = f"{args.seeds} seeds" + (f" (key {args.key})" if args.key else "")
    print(f"{seeds}, {args.laps} laps, {mode}, policy {args.policy}")
    print("| | " + " | ".join(f"{n} {TERRAINS[n]}" for n in names) + " |")
    print("|---" * (len(names) + 1) + "|")
    for k in keys:
        print(f"| {k} | " + " | ".join(table[n][k] for n in names) + " |")


if __name__ == "__main__":
    main()
