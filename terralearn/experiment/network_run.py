"""A neural-network comparator run (paper Section IV.C): train (or load) the networks,
drive the closed loop with ``g_hat``, and time the online step."""

from __future__ import annotations

import time

import jax
import numpy as np

from ..learn import neural
from ..scenario import Scenario
from .learner_run import online_step_times
from .run import summary, timed_simulate


def train_network(
    scenario: Scenario, seed: int = 0, config: neural.NetworkConfig | None = None
) -> tuple[neural.NetworkComparator, dict]:
    """Both training stages on ``scenario``; the diagnostics gain ``train_wall_s`` (wall
    time of exploration and training, compilation included: it is paid once per run)."""
    start = time.perf_counter()
    comparator, diagnostics = neural.train(jax.random.key(seed), scenario, config)
    jax.block_until_ready(comparator)
    diagnostics["train_wall_s"] = time.perf_counter() - start
    diagnostics["train_seed"] = seed
    return comparator, diagnostics


def network_summary(
    comparator: neural.NetworkComparator, training: dict | None, seed: int, laps: int, result, wall
) -> dict:
    """The ``terralearn run --controller nn`` keys of one (unbatched) network result."""
    training = training or {}
    out = summary("nn", seed, laps, result.metrics, wall)
    out["T_c"] = 0.0
    out["T_c_control"] = comparator.exploration_time_s
    out["T_c_dynamics"] = float("nan")  # the network learns no dynamics model
    out["exploration_sim_s"] = comparator.exploration_time_s
    out["training_samples"] = comparator.samples
    out["train_wall_s"] = training.get("train_wall_s", 0.0)
    out["train_seed"] = training.get("train_seed")
    return out


def run_network(
    scenario: Scenario,
    seed: int,
    laps: int,
    comparator: neural.NetworkComparator,
    training: dict | None = None,
    time_online: bool = True,
) -> dict:
    """Drive ``laps`` laps with the distilled policy; returns the ``terralearn run`` keys
    plus ``"result"``. The network acts from ``t = 0`` (it was trained beforehand in the
    simulator), so the Eq. 13 metrics cover ``[0, T_f]``; its convergence time is the
    simulated time of stage 1 (as the paper's Table 6)."""
    controller = comparator.controller()
    result, wall = timed_simulate(scenario, controller, seed, laps)
    out = network_summary(comparator, training, seed, laps, result, wall)
    if time_online:
        n = int(np.sum(np.asarray(result.trace.active)))
        key = jax.random.key(seed)
        step_times, _ = online_step_times(
            controller, scenario, key, result.trace.measurement[: n + 1]
        )
        out["step_ms_p50"] = float(np.median(step_times) * 1e3)
        out["step_ms_p99"] = float(np.percentile(step_times, 99) * 1e3)
        out["step_times_s"] = step_times
    out["result"] = result
    return out
