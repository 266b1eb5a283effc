"""The best fixed gain matrix in hindsight: what a policy form can do on a terrain.

Run: ``python -m benchmarks.best_gains [--terrains skid,glaze] [--objective J|band]
[--policy paper|slope-frame|track-frame]``.

The learner's control population searches ``a = K x`` (Eq. 16's ``x = [alpha, dV, delta]``
for the paper's form) with 1 s rollouts of a learned model. This script asks what the policy
form itself allows: CMA-ES (pycma) searches its gains, within the policy's bounds, on
closed loops of the true simulator (noise and estimator as in every run; the policy drives
from an on-track start at the desired speed, from t = 0, for the nominal time of the training
laps), starting from the least-squares ``K`` of the baseline's own actions (Eqs. 8-10, as
the learner seeds its population), and scores each ``K`` by

* ``J``: ``J_tot``'s integrand over ``[10 s, T]`` (mean over the training seeds);
* ``band``: the largest distance to the track over ``[10 s, T]`` (worst training seed),
  plus 0.01 x the ``J`` score to break ties;

both plus 100 per metre that the run drives short of 90% of the training laps' length: on a
slippery terrain a ``K`` that stands still on the track scores better on either alone than any
that drives (seen in a first version of this script).

A run whose state is not finite scores 1,000. The best ``K`` found is then evaluated from the
same on-track start (the learned policy too takes over on the track), the fixed ``K`` acting
from t = 0, on other seeds and more laps, against the baseline from that start on the same
seeds. A search finds
a good ``K``, not provably the best: the figures bound from below what the policy form can
do, and a target the search misses may still be within reach of a time-varying ``K`` (the
learner's). ``docs/learner.md`` section 7 has the measured results.
"""

from __future__ import annotations

import argparse
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from terralearn import Scenario
from terralearn.control import observe
from terralearn.experiment import default_steps, simulate
from terralearn.experiment.loop import PolicyController
from terralearn.experiment.run import baseline_controller
from terralearn.learn import GainPolicy
from terralearn.learn.fitness import inverse_model

from .learner_eval import POLICIES, TERRAINS, check_arguments, scenario_for, usage_error

BAND = 0.05  # [m], the band of the control convergence time (docs/learner.md section 8)
PROGRESS_PENALTY = 100.0  # score per metre driven short of 90% of the training laps


class Gains(eqx.Module):
    theta: jax.Array


def gain_controller(policy: GainPolicy, theta) -> PolicyController:
    """The fixed ``K = reshape(theta)`` as a closed-loop controller (``acted`` = 1)."""
    return PolicyController(
        lambda params, obs: policy.action(params.theta, obs), Gains(theta), controller_id=1
    )


def spells_beyond(distance, band=BAND) -> int:
    """How many separate spells ``|distance|`` (a run's steps in order) spends beyond
    ``band``."""
    beyond = np.abs(np.asarray(distance)) > band
    return int(np.sum(beyond[1:] & ~beyond[:-1]) + (beyond[0] if beyond.size else 0))


def on_track_start(scenario: Scenario) -> Scenario:
    """The start moved onto the track's rightmost point, moving up the slope at ``V_d``."""
    point = np.asarray(scenario.track.points)[0]
    start = jnp.array([point[0], point[1], 0.0, scenario.desired_speed, math.pi / 2, 0.0])
    return scenario.replace(start=start)


def baseline_fit(scenario: Scenario, policy: GainPolicy, key: int, seconds=60.0):
    """The search's start: the least-squares ``K`` of the baseline's actions on the policy's
    features over its first ``seconds`` of driving (Eqs. 8-10's inverse model, as the
    learner seeds its control population)."""
    steps = int(round(seconds / float(scenario.dt)))
    run = simulate(scenario, baseline_controller(), jax.random.key(key), jnp.asarray(1e6), steps)
    observations = jax.vmap(
        lambda est: observe(
            scenario.track,
            est,
            scenario.desired_speed,
            scenario.look_ahead,
            scenario.terrain.slope,
            scenario.vehicle.cg_to_rear,
        )
    )(run.trace.estimate)
    features = jax.vmap(policy.features)(observations)
    K = inverse_model(features, run.trace.action, jnp.ones((steps,), bool))
    return np.clip(np.asarray(policy.from_matrix(K)), policy.lower, policy.upper)


def search(terrain, objective, generations, popsize, seeds, laps, key, policy, sigma=4.0):
    """CMA-ES over the policy's gains from :func:`baseline_fit`; returns the best ``theta``
    and its score. Every training run lasts the nominal time of ``laps`` laps (no lap target:
    a gain vector that cuts across the track cannot end its run early)."""
    import cma

    scenario = on_track_start(scenario_for(terrain))
    steps = default_steps(scenario, laps, time_factor=1.0)
    no_target = jnp.asarray(1e6)
    nominal = laps * scenario.track.length

    def score(theta, run_key):
        r = simulate(scenario, gain_controller(policy, theta), run_key, no_target, steps)
        window = r.trace.time >= 10.0
        d = jnp.abs(r.trace.distance)
        j = jnp.sum(jnp.where(window, d + jnp.abs(r.trace.speed_error), 0.0)) * scenario.dt
        far = jnp.max(jnp.where(window, d, 0.0))
        # the laps must be driven: standing still on the track keeps the distance at zero
        # and costs only V_d per second of J, less than sliding off it
        shortfall = jnp.maximum(0.9 * nominal - r.trace.travelled[-1], 0.0)
        bad = ~jnp.isfinite(j) | ~jnp.isfinite(far) | ~jnp.isfinite(shortfall)
        return tuple(jnp.where(bad, 1e3, x) for x in (j, far, shortfall))

    keys = jax.random.split(jax.random.key(key), seeds)
    batch = jax.jit(jax.vmap(lambda th: jax.vmap(lambda k: score(th, k))(keys)))
    bounds = [np.asarray(policy.lower).tolist(), np.asarray(policy.upper).tolist()]
    x0 = baseline_fit(scenario_for(terrain), policy, key)
    options = {"bounds": bounds, "popsize": popsize, "seed": key + 1, "verbose": -9}
    es = cma.CMAEvolutionStrategy(x0, sigma, options)
    for _ in range(generations):
        candidates = es.ask()
        j, far, short = (np.asarray(x) for x in batch(jnp.asarray(np.array(candidates))))
        penalty = PROGRESS_PENALTY * short
        if objective == "J":
            values = (j + penalty).mean(axis=1)
        else:
            values = (far + penalty).max(axis=1) + 0.01 * (j + penalty).mean(axis=1)
        es.tell(candidates, values.tolist())
    theta = np.asarray(es.result.xbest, np.float32)
    j, far, short = (np.asarray(x)[0] for x in batch(jnp.asarray(theta[None])))
    return theta, {"J": float(j.mean()), "far": float(far.max()), "short": float(short.max())}, x0


def evaluate(terrain, theta, seeds, laps, key, policy):
    """The fixed ``K`` and the baseline from the on-track start on ``seeds`` seeds (the
    learned policy too takes over on the track, after 60 s of the baseline)."""
    scenario = on_track_start(scenario_for(terrain))
    steps = default_steps(scenario, laps)
    laps_arr = jnp.asarray(float(laps))
    keys = jax.random.split(jax.random.key(key), seeds)
    ctrl = gain_controller(policy, jnp.asarray(theta))
    res = jax.jit(jax.vmap(lambda k: simulate(scenario, ctrl, k, laps_arr, steps)))(keys)
    ref = jax.jit(
        jax.vmap(lambda k: simulate(scenario, baseline_controller(), k, laps_arr, steps))
    )(keys)
    ratio = np.asarray(res.metrics.J_tot) / np.asarray(ref.metrics.J_tot)
    k60 = int(round(60.0 / float(scenario.dt)))
    spells, far, out = [], [], []
    for s in range(seeds):
        n = int(np.asarray(res.trace.active[s]).sum())
        d = np.abs(np.asarray(res.trace.distance[s, k60:n]))
        spells.append(spells_beyond(d))
        far.append(float(d.max()) if d.size else 0.0)
        out.append(float((d > BAND).mean()) if d.size else 0.0)
    return {
        "laps completed (min)": f"{int(np.asarray(res.metrics.laps).min())}",
        "J_tot fixed K / baseline, median (max)": f"{np.median(ratio):.2f} ({ratio.max():.2f})",
        "spells over 0.05 m from 60 s on, median (max)": (
            f"{np.median(spells):.0f} ({max(spells)})"
        ),
        "max distance from 60 s on [m], median (max)": f"{np.median(far):.3f} ({max(far):.3f})",
        "share of steps beyond 0.05 m from 60 s on": f"{np.mean(out):.0%}",
        "seeds never beyond 0.05 m from 60 s on": f"{np.mean(np.array(spells) == 0):.0%}",
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--terrains", default="skid,glaze")
    parser.add_argument("--objective", default="J,band", help="J, band or both (J,band)")
    parser.add_argument("--policy", default="paper", help="policy form: " + ", ".join(POLICIES))
    parser.add_argument("--generations", type=int, default=80)
    parser.add_argument("--popsize", type=int, default=32)
    parser.add_argument("--train-seeds", type=int, default=3)
    parser.add_argument("--train-laps", type=int, default=2)
    parser.add_argument("--seeds", type=int, default=10, help="evaluation seeds")
    parser.add_argument("--laps", type=int, default=10, help="evaluation laps")
    parser.add_argument("--key", type=int, default=0, help="evaluation seeds' root key")
    args = parser.parse_args(argv)
    names = args.terrains.split(",")
    objectives = args.objective.split(",")
    check_arguments(
        "best_gains",
        names,
        **{
            f: getattr(args, f)
            for f in ("generations", "popsize", "train_seeds", "train_laps", "seeds", "laps")
        },
    )
    if args.policy not in POLICIES:
        usage_error(
            "best_gains", f"argument --policy: {args.policy!r} is not one of " + ", ".join(POLICIES)
        )
    policy = POLICIES[args.policy]()
    for objective in objectives:
        if objective not in ("J", "band"):
            usage_error("best_gains", f"argument --objective: {objective!r} is not J or band")
    columns, table = [], {}
    for name in names:
        for objective in objectives:
            start = time.perf_counter()
            theta, value, x0 = search(
                TERRAINS[name],
                objective,
                args.generations,
                args.popsize,
                args.train_seeds,
                args.train_laps,
                key=5,
                policy=policy,
            )
            rows = {
                "start: least-squares K of the baseline": "["
                + ", ".join(f"{v:.2f}" for v in x0)
                + "]",
                "K found (row-major)": "[" + ", ".join(f"{v:.2f}" for v in theta) + "]",
            }
            rows["training runs: J (mean), max distance [m] (worst), shortfall [m] (worst)"] = (
                f"{value['J']:.2f}, {value['far']:.3f}, {value['short']:.2f}"
            )
            rows.update(evaluate(TERRAINS[name], theta, args.seeds, args.laps, args.key, policy))
            rows["wall time [s]"] = f"{time.perf_counter() - start:.0f}"
            column = f"{name} {TERRAINS[name]}, objective {objective}"
            columns.append(column)
            table[column] = rows
    print(
        f"Policy {args.policy}; CMA-ES, {args.generations} generations of {args.popsize},"
        f" {args.train_seeds} training"
        f" seeds x {args.train_laps} laps; evaluated on {args.seeds} seeds x {args.laps} laps"
    )
    print("| | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for key in table[columns[0]]:
        print(f"| {key} | " + " | ".join(table[c][key] for c in columns) + " |")


if __name__ == "__main__":
    main()
