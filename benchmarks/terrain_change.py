"""The learner on a terrain that changes under it: the paper's ground, then another.

Run: ``python -m benchmarks.terrain_change [--change-at 150] [--seeds 4] [--steps 3000]
[--after mu_s=3,mu_w=0.6] [--probe-after S] [--probe-time S]``.

The truth drives on the paper's terrain (``mu_s = 5``, ``mu_w = 1``) until ``--change-at``
[s] and on ``--after``'s values from then on (``Patches``: one patch over the whole plane,
active from that time), the learner of the default configuration in the closed loop, one
vmapped batch of ``--seeds`` seeds. Per seed: ``mu_w`` reported just before the change and
10, 60 and 300 s after it, the time from the change until it stays within 5% of the new value
(``never`` if not by the end), the share of steps after the change whose 95% interval holds
the new value, the share reported identifiable with an interval that misses it, the share of
steps whose evidence located ``mu_w`` (the range test, ``docs/learner.md`` section 4) while
the baseline drove, while the learned policy drove before the change, and after it, and the
share of steps the learned policy acted after the change; with ``--probe-after`` (probing,
``LearnerConfig.probe_after``; 0, the default, off) also the changes of ground the learner
saw before the change and the first it saw after, and the share of steps a probe held the
baseline in control. Beside that, for the first seed,
the one-step pose prediction error from the true state of the truth's own model before and
after the change, with the old and with the new coefficients (what the motion says about
them at all): the median over the steps the learned policy drove and over the steps the
baseline drove.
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
from terralearn.dynamics.terrain import Patches
from terralearn.experiment import simulate
from terralearn.learn import Learner, LearnerConfig


def changed_scenario(change_at: float, after: dict) -> Scenario:
    patch = Patches.rectangles(
        [{"center": (0.0, 0.0), "half_size": (1e3, 1e3), "t_start": change_at, **after}]
    )
    base = Scenario.paper()
    return eqx.tree_at(lambda s: s.terrain.patches, base, patch)


def _one_step_errors(learner, scenario, trace, theta):
    """Each step's one-step pose error [m], predicted from the true state with ``theta``."""
    truth, actions = np.asarray(trace.truth), np.asarray(trace.action)
    predict = jax.jit(jax.vmap(learner.model.predict, (None, 0, 0, None)))
    out = np.asarray(
        predict(
            jnp.asarray(theta), jnp.asarray(truth[:-1]), jnp.asarray(actions[:-1]), learner.context
        )
    )
    return np.linalg.norm(out[:, :2] - truth[1:, :2], axis=1)


def _share(flags) -> float:
    """The share of true entries; NaN where there are none (no such steps)."""
    return float(np.mean(flags)) if np.size(flags) else math.nan


def _median(x) -> float:
    return float(np.median(x)) if np.size(x) else math.nan


def run(change_at=150.0, seeds=4, steps=3000, after=None, probe_after=0.0, probe_time=2.0):
    after = {"mu_s": 3.0, "mu_w": 0.6} if after is None else after
    scenario = changed_scenario(change_at, after)
    config = LearnerConfig(probe_after=probe_after, probe_time=probe_time)
    learner = Learner.for_scenario(scenario, config)
    batch = eqx.filter_jit(
        jax.vmap(lambda k: simulate(scenario, learner, k, jnp.asarray(1e3), steps))
    )
    start = time.perf_counter()
    result = batch(jax.random.split(jax.random.key(0), seeds))
    jax.block_until_ready(result.trace.acted)
    wall = time.perf_counter() - start
    dt = float(scenario.dt)
    t = np.arange(steps) * dt
    post = t >= change_at
    new = after.get("mu_w", 1.0)
    est = result.trace.controller.estimates
    value, low, high = (np.asarray(x)[:, :, 1] for x in (est.value, est.low, est.high))
    identifiable = np.asarray(est.identifiable)[:, :, 1]
    located = np.asarray(result.trace.controller.located)[:, :, 1]
    acted = np.asarray(result.trace.acted) == 1
    resets = np.asarray(result.trace.controller.evidence_reset)
    velocity_resets = np.asarray(result.trace.controller.velocity_reset)
    ground_changed = np.asarray(result.trace.controller.ground_changed)
    probing = np.asarray(result.trace.controller.probing)
    rows = []
    for i in range(seeds):
        inside = (low[i] <= new) & (new <= high[i])
        off = np.flatnonzero(post & (np.abs(value[i] / new - 1.0) >= 0.05))
        settle = (
            None
            if off.size and off[-1] == steps - 1
            else (0.0 if not off.size else float(t[off[-1]] + dt - change_at))
        )

        def at(seconds, series=value[i]):
            k = int(round((change_at + seconds) / dt))
            return float(series[k]) if k < steps else math.nan

        rows.append(
            {
                "before": float(value[i, int(round(change_at / dt)) - 1]),
                "after_10s": at(10.0),
                "after_60s": at(60.0),
                "after_300s": at(300.0),
                "end": float(value[i, -1]),
                "end_ci": [float(low[i, -1]), float(high[i, -1])],
                "settle_s": settle,
                "coverage_after": float(np.mean(inside[post])),
                "false_confidence_after": float(np.mean((identifiable[i] & ~inside)[post])),
                "located_baseline": _share(located[i, ~post & ~acted[i]]),
                "located_learned_before": _share(located[i, ~post & acted[i]]),
                "located_after": _share(located[i, post]),
                "learned_acts_after": float(np.mean(acted[i, post])),
                "resets_after": int(resets[i, post].sum()),
                "velocity_resets_after": int(velocity_resets[i, post].sum()),
                "changes_before": int(ground_changed[i, ~post].sum()),
                "first_change_after_s": (
                    float(t[post & ground_changed[i]][0] - change_at)
                    if (post & ground_changed[i]).any()
                    else None
                ),
                "probing_share": float(np.mean(probing[i])),
            }
        )
    first = jax.tree.map(lambda x: x[0], result.trace)
    old = (5.0, 1.0)
    changed = (after.get("mu_s", 5.0), new)
    errors = {}
    for name, theta in (("old", old), ("new", changed)):
        e = _one_step_errors(learner, scenario, first, theta)
        drove = acted[0, 1:]
        before, later = ~post[1:], post[1:]
        errors[name] = {
            "learned_before": _median(e[drove & before]),
            "learned_after": _median(e[drove & later]),
            "baseline_before": _median(e[~drove & before]),
        }
    return {
        "change_at": change_at,
        "after": after,
        "seeds": seeds,
        "steps": steps,
        "wall_s": wall,
        "runs": rows,
        "errors": errors,
        "probe_after": probe_after,
        "probe_time": probe_time,
    }


def report(out: dict) -> str:
    after = ", ".join(f"{k} = {v:g}" for k, v in out["after"].items())
    learner = "default learner"
    if out["probe_after"] > 0:
        learner += (
            f" with probing (probe_after = {out['probe_after']:g} s,"
            f" probe_time = {out['probe_time']:g} s)"
        )
    lines = [
        f"Paper terrain, then {after} from {out['change_at']:g} s; {learner};"
        f" {out['seeds']} seeds, {out['steps']} periods ({out['wall_s']:.0f} s with compilation).",
        "",
        "| seed | mu_w before | +10 s | +60 s | +300 s | end [95% CI] | within 5% of the new"
        " value from | CI holds it (after) | identifiable and missing it (after) | mu_w located:"
        " baseline / learned before / after | learned acts (after) | evidence / velocity resets"
        " (after) | ground changes seen: before / first after | probing (all steps) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(out["runs"]):
        settle = "never" if r["settle_s"] is None else f"+{r['settle_s']:.1f} s"
        seen = r["first_change_after_s"]
        first_change = "none" if seen is None else f"+{seen:.1f} s"
        lines.append(
            f"| {i} | {r['before']:.4f} | {r['after_10s']:.4f} | {r['after_60s']:.4f} |"
            f" {r['after_300s']:.4f} | {r['end']:.4f} [{r['end_ci'][0]:.4f}, {r['end_ci'][1]:.4f}]"
            f" | {settle} | {r['coverage_after']:.0%} | {r['false_confidence_after']:.0%} |"
            f" {r['located_baseline']:.0%} / {r['located_learned_before']:.0%} /"
            f" {r['located_after']:.0%} | {r['learned_acts_after']:.0%} |"
            f" {r['resets_after']} / {r['velocity_resets_after']} |"
            f" {r['changes_before']} / {first_change} | {r['probing_share']:.0%} |"
        )
    e = out["errors"]
    lines += [
        "",
        "One-step pose error from the true state (seed 0, median over the steps) [m]:",
        "",
        "| coefficients | baseline driving, before | learned policy driving, before |"
        " learned policy driving, after |",
        "|---|---|---|---|",
    ]
    for name in ("old", "new"):
        row = e[name]
        lines.append(
            f"| {name} | {row['baseline_before']:.2e} | {row['learned_before']:.2e} |"
            f" {row['learned_after']:.2e} |"
        )
    return "\n".join(lines) + "\n"


def _after(text: str) -> dict:
    out = {}
    for item in text.split(","):
        name, _, value = item.partition("=")
        if name.strip() not in ("mu_s", "mu_w") or not value:
            raise argparse.ArgumentTypeError(f"expected mu_s=V,mu_w=V, got {text!r}")
        out[name.strip()] = float(value)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.terrain_change")
    parser.add_argument("--change-at", type=float, default=150.0)
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--after", type=_after, default={"mu_s": 3.0, "mu_w": 0.6})
    parser.add_argument("--probe-after", type=float, default=0.0, help="0: probing off")
    parser.add_argument("--probe-time", type=float, default=2.0)
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error("argument --seeds: must be at least 1")
    if not 0.0 < args.change_at < args.steps * 0.2:
        parser.error("argument --change-at: must fall within the run")
    if not args.probe_after >= 0.0:
        parser.error("argument --probe-after: must be >= 0 (0: probing off)")
    if not args.probe_time > 0.0:
        parser.error("argument --probe-time: must be > 0")
    out = run(args.change_at, args.seeds, args.steps, args.after, args.probe_after, args.probe_time)
    print(report(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
