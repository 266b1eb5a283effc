"""What a terrain allows: model-predictive control with the true model (an oracle).

Run: ``python -m benchmarks.oracle [--terrains paper,skid,glaze] [--horizon 25]
[--iterations 60] [--substeps 50] [--laps 1] [--seeds 1]``.

The learner's control side searches a gain matrix with 1 s rollouts of a learned model, and
``benchmarks/best_gains.py`` asks what the best fixed gain matrix does on a terrain. This
script asks what the terrain itself allows a controller that knows everything the learner
has to learn: the true friction and the simulator's own stepper, planning over a longer
preview. Each control period it minimises, over the next ``horizon`` periods' actions
(steering angle and wheel rate, within the actuator limits), the cost

    sum_k (d_k / 1 cm)^2 + ((V_k - V_d) / 2 cm/s)^2 + 0.01 |a_{k+1} - a_k|^2

of the predicted distance ``d_k`` to the track and speed ``V_k`` along it, by
``iterations`` steps of projected Adam (``optax``) on the gradient through the stepper,
warm-started from the previous period's plan shifted by one period; it applies the plan's
first action. It acts on the estimator's state in the ordinary closed loop
(``terralearn.experiment.simulate``: Table 1's noise, the estimator, the same start and
noise draws as the baseline it is compared with), from the on-track start of
``best_gains.py``; and once more on the true state, without sensing
(``Scenario.known_state``): what it does when its state too is known. Its model is the
truth's with ``substeps`` substeps per period (the truth's own: 100; fewer act like a lower
``mu_w``, ``docs/learner.md`` section 3).

A controller that finds a way to hold the track shows that the terrain allows it; one that
does not shows nothing about the terrain (the planner is local and its horizon finite). It
is not a rover's controller: one period's plan takes seconds of compute here, against the
0.2 s period. ``docs/learner.md`` section 7 has the measured results.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from terralearn import Scenario
from terralearn.experiment import default_steps, simulate
from terralearn.experiment.loop import PolicyInfo
from terralearn.experiment.run import baseline_controller
from terralearn.tracks import nearest

from .best_gains import BAND, on_track_start, spells_beyond
from .learner_eval import TERRAINS, check_arguments, scenario_for

DISTANCE_SCALE = 0.01  # [m]
SPEED_SCALE = 0.02  # [m/s]
RATE_WEIGHT = 0.01  # on the change of the action from period to period


class OracleMPC(eqx.Module):
    """Receding-horizon control on ``model`` (a :class:`Scenario` whose physics the plans
    roll out): a closed-loop controller (``init`` / ``step``) whose state is its plan."""

    model: Scenario
    horizon: int = eqx.field(static=True, default=25)
    iterations: int = eqx.field(static=True, default=60)
    learning_rate: float = 0.02

    def init(self, key, observation):
        del key, observation
        rate = self.model.desired_speed / self.model.vehicle.wheel_radius
        return jnp.tile(jnp.stack([jnp.zeros(()), jnp.asarray(rate, float)]), (self.horizon, 1))

    def cost(self, plan, state, time):
        """The plan's cost from ``state`` at ``time`` (module docstring)."""
        model = self.model
        physics, dt = model.physics, model.dt

        def body(s, inputs):
            k, action = inputs
            s, _ = model.stepper.step(
                physics, s, model.vehicle.clip_action(action), time + k * dt, dt
            )
            near = nearest(model.track, s[:2])
            return s, (near.signed_distance, s[2:4] @ near.tangent)

        steps = jnp.arange(self.horizon, dtype=plan.dtype)
        _, (d, v) = jax.lax.scan(body, state, (steps, plan))
        rate = jnp.diff(plan, axis=0)
        return (
            jnp.sum((d / DISTANCE_SCALE) ** 2)
            + jnp.sum(((v - model.desired_speed) / SPEED_SCALE) ** 2)
            + RATE_WEIGHT * jnp.sum(rate**2)
        )

    def optimise(self, plan, state, time):
        """``iterations`` projected Adam steps on :meth:`cost` from ``plan``."""
        optimiser = optax.adam(self.learning_rate)
        limits = jnp.stack(
            [
                jnp.asarray(self.model.vehicle.max_steer, float),
                jnp.asarray(self.model.vehicle.max_wheel_rate, float),
            ]
        )

        def iteration(_, carry):
            plan, opt_state = carry
            grad = jax.grad(self.cost)(plan, state, time)
            grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
            updates, opt_state = optimiser.update(grad, opt_state, plan)
            plan = jnp.clip(optax.apply_updates(plan, updates), -limits, limits)
            return plan, opt_state

        plan, _ = jax.lax.fori_loop(0, self.iterations, iteration, (plan, optimiser.init(plan)))
        return plan

    def step(self, plan, observation, time):
        plan = self.optimise(plan, observation.state, time)
        shifted = jnp.concatenate([plan[1:], plan[-1:]], axis=0)
        return shifted, plan[0], PolicyInfo(jnp.int32(1))


def band_rows(trace, desired_speed, since: float) -> dict:
    """Distance figures of one run's trace (unbatched) from ``since`` [s] on."""
    n = int(np.asarray(trace.active).sum())
    t = np.asarray(trace.time)[:n]
    d = np.abs(np.asarray(trace.distance)[:n])[t >= since]
    beyond = d > BAND
    spells = spells_beyond(d)
    speed = desired_speed - np.asarray(trace.speed_error)[:n][t >= since]
    return {
        "max": float(d.max()) if d.size else 0.0,
        "mean": float(d.mean()) if d.size else 0.0,
        "beyond": float(beyond.mean()) if d.size else 0.0,
        "spells": spells,
        "speed": float(speed.mean()) if speed.size else 0.0,
    }


def evaluate(terrain, seeds, laps, horizon, iterations, substeps, key=0, since=10.0):
    """The oracle and the baseline from the on-track start on ``seeds`` seeds, in the
    closed loop; and the oracle on the true state (one run: it draws no noise)."""
    scenario = on_track_start(scenario_for(terrain))
    model = scenario.replace(stepper=dataclasses.replace(scenario.stepper, substeps=substeps))
    oracle = OracleMPC(model, horizon=horizon, iterations=iterations)
    steps = default_steps(scenario, laps)
    target = jnp.asarray(float(laps))
    keys = jax.random.split(jax.random.key(key), seeds)
    # the lap at about V_d, with room for a slower one
    truth_steps = default_steps(scenario, laps, time_factor=1.5)
    known = scenario.replace(known_state=True)
    truth = jax.jit(lambda: simulate(known, oracle, jax.random.key(key), target, truth_steps))()
    truth_row = band_rows(truth.trace, float(scenario.desired_speed), since)
    start = time.perf_counter()
    run = jax.jit(jax.vmap(lambda k: simulate(scenario, oracle, k, target, steps)))
    run = run.lower(keys).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    runs = jax.block_until_ready(run(keys))
    wall = time.perf_counter() - start
    base = jax.jit(jax.vmap(lambda k: simulate(scenario, baseline_controller(), k, target, steps)))(
        keys
    )
    out = []
    for s in range(seeds):
        pick = lambda tree, s=s: jax.tree.map(lambda x: x[s], tree)  # noqa: E731
        rows = {
            "oracle": band_rows(pick(runs.trace), float(scenario.desired_speed), since),
            "baseline": band_rows(pick(base.trace), float(scenario.desired_speed), since),
            "J ratio": float(runs.metrics.J_tot[s] / base.metrics.J_tot[s]),
            "laps": int(runs.metrics.laps[s]),
        }
        out.append(rows)
    return out, truth_row, compile_s, wall


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--terrains", default="paper,skid,glaze")
    parser.add_argument("--horizon", type=int, default=25, help="periods planned ahead")
    parser.add_argument("--iterations", type=int, default=60, help="Adam steps per period")
    parser.add_argument("--substeps", type=int, default=50, help="the plans' substeps")
    parser.add_argument("--laps", type=int, default=1)
    parser.add_argument("--seeds", type=int, default=1)
    parser.add_argument("--key", type=int, default=0, help="the seeds' root key")
    args = parser.parse_args(argv)
    names = args.terrains.split(",")
    check_arguments(
        "oracle",
        names,
        **{f: getattr(args, f) for f in ("horizon", "iterations", "substeps", "laps", "seeds")},
    )
    print(
        f"Oracle MPC: horizon {args.horizon} periods, {args.iterations} Adam steps per period,"
        f" {args.substeps} substeps per period in its model; {args.seeds} seed(s) x"
        f" {args.laps} lap(s) from the on-track start; distances from 10 s on"
    )
    print(
        "| terrain | seed | laps | max distance [m], oracle / baseline | share of steps beyond"
        " 0.05 m | spells beyond 0.05 m | mean distance [m] | mean speed [m/s] |"
        " J_tot oracle / baseline | compile, run [s] |"
    )
    print("|---" * 10 + "|")
    for name in names:
        rows, truth, compile_s, wall = evaluate(
            TERRAINS[name],
            args.seeds,
            args.laps,
            args.horizon,
            args.iterations,
            args.substeps,
            key=args.key,
        )
        for seed, r in enumerate(rows):
            o, b = r["oracle"], r["baseline"]
            print(
                f"| {name} | {seed} | {r['laps']} | {o['max']:.3f} / {b['max']:.3f} |"
                f" {o['beyond']:.0%} / {b['beyond']:.0%} | {o['spells']} / {b['spells']} |"
                f" {o['mean']:.4f} / {b['mean']:.4f} | {o['speed']:.3f} / {b['speed']:.3f} |"
                f" {r['J ratio']:.3f} | {compile_s:.0f}, {wall:.0f} |",
                flush=True,
            )
        t = truth
        print(
            f"| {name} | true state, no noise | | {t['max']:.3f} | {t['beyond']:.0%} |"
            f" {t['spells']} | {t['mean']:.4f} | {t['speed']:.3f} | | |",
            flush=True,
        )


if __name__ == "__main__":
    main()
