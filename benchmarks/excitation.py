"""Where the learner's evidence comes from before it acts: the baseline's wheel-rate alternation.

Run: ``python -m benchmarks.excitation [--terrains paper,skid,glaze] [--seeds 4]
[--noise-scales 1,0.01] [--excitation A] [--out FILE]``.

For each terrain of ``benchmarks/learner_eval.py`` the default learner drives one vmapped
batch of ``--seeds`` seeds for the first 60 s (300 periods), in which the baseline acts
(``min_learning_time``), once for each pose-noise scale (the estimator's state, Table 1's
noise times the scale) and once with the true state (``Scenario.known_state``). Reported:
the share of periods from 20 to 60 s whose commanded wheel rate differs from the previous
period's by more than 0.5 rad/s, the commanded wheel rate's range there, the share of periods
in the first 60 s with a lateral slide (either wheel), the share of steps from 20 to 60 s
whose evidence located each coefficient (the range test, ``docs/learner.md`` section 4),
and the share of seeds with each coefficient reported identifiable at 60 s. With
``--excitation A`` two more rows per terrain: Table 1's noise and the true state, each with
``LearnerConfig(excitation=A)`` (a period-two square wave of amplitude ``A`` on the
baseline's wheel rate).

Eq. 11 with ``r_w K_p = 0.7`` settles on the true speed (the map ``V' = r_w K_p (V_d - V)``
contracts) and alternates from period to period on the estimator's; the alternation makes the
wheels slip, and it is what the range test locates ``mu_w`` (and, where the rover slides
sideways, ``mu_s``) from (``docs/learner.md`` section 4).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.learner_eval import TERRAINS, check_arguments, scenario_for, usage_error
from terralearn._io import atomic_write
from terralearn.experiment import simulate
from terralearn.learn import Learner, LearnerConfig

PROG = "python -m benchmarks.excitation"
STEPS = 300  # 60 s: the baseline drives throughout (min_learning_time)
FROM = 100  # 20 s: after the start's transient


def measure(name: str, seeds: int, noise_scale: float | None, excitation: float = 0.0) -> dict:
    """One terrain, one setting (``noise_scale`` None: the true state; ``excitation``:
    ``LearnerConfig.excitation``)."""
    known = noise_scale is None
    scenario = scenario_for(TERRAINS[name]).replace(known_state=known)
    scale = 1.0 if known else noise_scale
    noise = scenario.noise
    scenario = scenario.replace(
        noise=dataclasses.replace(
            noise,
            position_std=jnp.float32(noise.position_std * scale),
            heading_std=jnp.float32(noise.heading_std * scale),
        )
    )
    learner = Learner.for_scenario(scenario, LearnerConfig(excitation=excitation))
    keys = jax.random.split(jax.random.key(0), seeds)
    run = jax.jit(jax.vmap(lambda k: simulate(scenario, learner, k, jnp.asarray(1.0), STEPS)))
    res = run(keys)
    rate = np.asarray(res.trace.action)[:, FROM:STEPS, 1]
    lateral = np.asarray(res.trace.slipping)[:, :STEPS][:, :, [1, 3]].any(axis=2)
    located = np.asarray(res.trace.controller.located)[:, FROM:STEPS]
    identifiable = np.asarray(res.trace.controller.estimates.identifiable)[:, STEPS - 1]
    return {
        "alternating": float((np.abs(np.diff(rate, axis=1)) > 0.5).mean()),
        "rate": (float(rate.min()), float(rate.max())),
        "lateral": float(lateral.mean()),
        "located": located.mean(axis=(0, 1)),
        "identifiable": identifiable.mean(axis=0),
    }


def report(rows: list[tuple[str, str, dict]], seeds: int) -> str:
    lines = [
        f"{seeds} seeds per row, the first 60 s (the baseline drives), default learner",
        "",
        "| terrain | state given to the controllers | wheel-rate change > 0.5 rad/s, 20-60 s"
        " | wheel rate 20-60 s [rad/s] | lateral slide, 0-60 s | located 20-60 s mu_s, mu_w"
        " | identifiable at 60 s mu_s, mu_w |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, label, m in rows:
        lines.append(
            f"| {name} | {label} | {m['alternating']:.0%} | {m['rate'][0]:.2f} to"
            f" {m['rate'][1]:.2f} | {m['lateral']:.0%} | {m['located'][0]:.0%},"
            f" {m['located'][1]:.0%} | {m['identifiable'][0]:.0%}, {m['identifiable'][1]:.0%} |"
        )
    return "\n".join(lines)


def _scales(text: str) -> list[float]:
    """``--noise-scales``: positive finite numbers separated by commas (else a one-line
    error, exit 2)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if not values or not all(np.isfinite(v) and v > 0 for v in values):
        usage_error(
            PROG, f"argument --noise-scales: expected numbers > 0 separated by commas, got {text!r}"
        )
    return values


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog=PROG)
    parser.add_argument("--terrains", default="paper,skid,glaze")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--noise-scales", default="1,0.01")
    parser.add_argument(
        "--excitation",
        type=float,
        default=0.0,
        help="also both states with LearnerConfig(excitation=A) [rad/s] (0: not)",
    )
    parser.add_argument("--out", help="also write the table to this file")
    args = parser.parse_args(argv)
    terrains = args.terrains.split(",")
    check_arguments(PROG, terrains, seeds=args.seeds)
    scales = _scales(args.noise_scales)
    if not (np.isfinite(args.excitation) and args.excitation >= 0.0):
        usage_error(PROG, f"argument --excitation: must be finite and >= 0, got {args.excitation}")
    if args.out is not None and not (args.out.strip() and Path(args.out).parent.is_dir()):
        usage_error(PROG, f"argument --out: no directory to write {args.out!r} into")
    start = time.perf_counter()
    rows = []
    settings = [(f"estimator, {s:g} x Table 1's noise", s, 0.0) for s in scales]
    settings.append(("true state (`known_state`)", None, 0.0))
    if args.excitation > 0:
        a = args.excitation
        settings.append((f"estimator, Table 1's noise, excitation {a:g} rad/s", 1.0, a))
        settings.append((f"true state, excitation {a:g} rad/s", None, a))
    for name in terrains:
        for label, scale, excitation in settings:
            rows.append((name, label, measure(name, args.seeds, scale, excitation)))
    text = report(rows, args.seeds) + f"\n\nwall {time.perf_counter() - start:.0f} s\n"
    print(text, end="")
    if args.out:
        atomic_write(args.out, text.encode())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
