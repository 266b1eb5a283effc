"""Many closed-loop runs as one compiled batch: terrains x seeds.

:func:`sweep` runs :func:`~terralearn.experiment.run.simulate` for every pair of a terrain
(a scenario and the controller built for it) and a seed, as one compiled program:

* **Terrains are a vmap.** The scenarios (and the controllers) are pytrees of one
  structure; the leaves in which they differ (slope, friction, a learner's told slope) are
  stacked and each run gathers its terrain's, the others stay shared and concrete (the
  time step, the track, the sizes), so nothing that must be static is traced.
* **Runs are split over the devices** (:func:`jax.shard_map`, one shard per device; on the
  CPU every core can show as a device, see :func:`use_cpu_cores`).
* **Within a device, a queue through ``chunk`` slots** (the default ``schedule="queue"``):
  ``chunk`` runs drive side by side (a vmap of their control periods), and a slot whose
  run has reached its laps (or its step budget) takes the device's next run at once, so a
  slot never waits for a slower run (the paper configuration's ten-lap runs: 3,300 periods
  on average, the longest of 512 4,174). On the CPU a vmap of a few hundred runs was
  measured faster per run than one of thousands, likely the stepper's kernels outgrowing
  the cache (``docs/learner.md`` section 12; 1.0-1.3x against one vmap of 1,024 runs).
  ``schedule="chunks"`` runs the device's runs in consecutive chunks of ``chunk`` instead
  (``jax.lax.map`` with ``batch_size``), each chunk lasting as long as its slowest run, as
  until stop 51.

A run's result is reduced on the device by ``summary`` as its run ends (by default the
metrics and the final controller state, not the per-step trace), so a campaign of thousands
of runs holds a trace per slot, not thousands of traces.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .loop import loop_parts
from .run import RunResult, default_steps, run_result, simulate

#: how :func:`compile_sweep` runs a device's share of the runs
SCHEDULES = ("queue", "chunks")


def use_cpu_cores(cores: int | None = None) -> int:
    """Show ``cores`` CPU cores (default: all this process may use) as that many JAX
    devices, so that :func:`sweep` splits its runs over them. Call it before anything runs
    on JAX (JAX raises ``RuntimeError`` once its CPU backend has started); returns the
    number of devices set."""
    n = cores or len(os.sched_getaffinity(0))
    jax.config.update("jax_num_cpu_devices", n)
    return n


def split_shared(trees: Sequence) -> tuple[object, object]:
    """``(shared, stacked)`` for a sequence of pytrees of one structure: ``shared`` is the
    first tree with every leaf in which the trees differ replaced by ``None``; ``stacked``
    holds those leaves, stacked along a new leading axis (and ``None`` elsewhere).
    A number that differs is stacked as an array (it becomes traced); any other leaf
    that is not an array must be equal in every tree."""
    if not trees:
        raise ValueError("sweep: no terrains")
    leaves0, treedef = jax.tree.flatten(trees[0])
    columns = [[leaf] for leaf in leaves0]
    for i, tree in enumerate(trees[1:], start=1):
        leaves, other = jax.tree.flatten(tree)
        if other != treedef:
            raise ValueError(f"sweep: terrain {i} has another structure than terrain 0")
        for column, leaf in zip(columns, leaves, strict=True):
            column.append(leaf)
    shared, stacked = [], []
    for column in columns:
        first = column[0]
        if not eqx.is_array(first):
            if all(leaf == first for leaf in column[1:]):
                shared.append(first)
                stacked.append(None)
                continue
            if not all(isinstance(leaf, int | float | np.number) for leaf in column):
                raise ValueError(f"sweep: a non-numeric setting differs between terrains: {column}")
        arrays = [np.asarray(_data(leaf)) for leaf in column]
        if all(a.shape == arrays[0].shape and np.array_equal(a, arrays[0]) for a in arrays):
            shared.append(first)
            stacked.append(None)
        else:
            shared.append(None)
            stacked.append(jnp.stack([jnp.asarray(leaf) for leaf in column]))
    return jax.tree.unflatten(treedef, shared), jax.tree.unflatten(treedef, stacked)


def _data(leaf):
    """An array's values as NumPy can compare them (a typed PRNG key: its key data)."""
    if hasattr(leaf, "dtype") and jnp.issubdtype(leaf.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(leaf)
    return leaf


def _pick(shared, stacked, index):
    """The tree of terrain ``index`` from :func:`split_shared`'s halves."""
    treedef = jax.tree.structure(shared, is_leaf=lambda x: x is None)
    picked = [
        s if b is None else b[index]
        for s, b in zip(
            jax.tree.leaves(shared, is_leaf=lambda x: x is None),
            jax.tree.leaves(stacked, is_leaf=lambda x: x is None),
            strict=True,
        )
    ]
    return jax.tree.unflatten(treedef, picked)


def final_result(scenario, controller, result: RunResult) -> RunResult:
    """The default ``summary``: the run's metrics and final controller state, no trace."""
    del scenario, controller
    return RunResult(trace=None, metrics=result.metrics, controller_state=result.controller_state)


def _empty(struct, lead: tuple[int, ...]):
    """Zeros of ``struct``'s shape and dtype with ``lead`` axes in front (a PRNG key's:
    keys of zero data, of JAX's default implementation, which every key here derives from:
    the runs' keys are wrapped with it)."""
    if jnp.issubdtype(struct.dtype, jax.dtypes.prng_key):
        data = jax.eval_shape(jax.random.key_data, struct)
        keys = jax.random.wrap_key_data(jnp.zeros(lead + data.shape, data.dtype))
        if keys.dtype != struct.dtype:
            raise ValueError(f"sweep: a PRNG key of another implementation ({struct.dtype})")
        return keys
    return jnp.zeros(lead + struct.shape, struct.dtype)


def _queue(terrains, keys, pick, laps, steps: int, summary, slots: int):
    """Every run of ``terrains`` x ``keys`` (one each, in order) through ``slots`` runs side
    by side: each slot drives one run's periods (``jax.vmap`` over the slots), and a slot
    whose run has ended (its lap target reached, or ``steps`` periods) takes the next run of
    the queue at once, so no slot waits for the slowest run of a chunk. A run's result is
    ``summary(scenario, controller, result)`` (``None``: the whole :class:`RunResult`),
    reduced from its slot's trace when it ends; ``pick(terrain)`` gives a run's scenario
    and controller. Returns the results with a leading axis of the runs."""
    runs = terrains.shape[0]
    slots = min(slots, runs)

    def parts(terrain):
        scenario, controller = pick(terrain)
        return scenario, controller, loop_parts(scenario, controller, laps, steps)

    def start(terrain, key_data):
        carry, noise = parts(terrain)[2].start(jax.random.wrap_key_data(key_data))
        return carry, jax.random.key_data(noise)

    def period(terrain, carry, index, noise):
        index = jnp.minimum(index, steps - 1)  # a slot left idle at the end runs on
        key = jax.random.wrap_key_data(noise[index])
        return parts(terrain)[2].period(carry, index.astype(float), key)

    def finish(terrain, trace, carry):
        scenario, controller, _ = parts(terrain)
        result = run_result(scenario, trace, carry.controller, carry.estimator)
        return result if summary is None else summary(scenario, controller, result)

    # the first slots' runs start together; a slot's later runs start in it alone
    carry, noise = jax.vmap(start)(terrains[:slots], keys[:slots])
    one_carry = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), carry)
    record = jax.eval_shape(period, terrains[0], one_carry, jnp.int32(0), noise[0])[1]
    trace = jax.tree.map(lambda x: _empty(x, (slots, steps)), record)
    one_trace = jax.tree.map(lambda x: jax.ShapeDtypeStruct((steps,) + x.shape, x.dtype), record)
    results = jax.eval_shape(finish, terrains[0], one_trace, one_carry)
    results = jax.tree.map(lambda x: _empty(x, (runs,)), results)
    run = jnp.arange(slots, dtype=jnp.int32)  # each slot's run (-1: none left for it)
    index = jnp.zeros(slots, jnp.int32)  # the period each slot's run is at
    live = jnp.ones(slots, bool)  # still driving (its trace still recording)
    slot = jnp.arange(slots)

    # Ended runs are refilled in a while loop, one slot per iteration, not under a cond, and
    # the loop only reads the traces: XLA copies the buffers that a conditional's branches
    # pass through, or that a loop both reads and writes (every slot's trace, per refill:
    # 80 MiB for 32 slots of ten-lap learner runs). So a slot's trace is not cleared for
    # its next run; a run's result masks what lies beyond its own periods.
    def refill(inner):
        """The first ended slot: reduce and store its run's result, start the next run."""
        ended, (run, index, live, carry, noise, trace, results, upcoming) = inner
        s = jnp.argmax(ended)
        done = run[s]
        own = jnp.arange(steps) < index[s]  # the periods of this run (after: an earlier run's)

        def periods(b):
            kept = own.reshape((steps,) + (1,) * (b.ndim - 2))
            return jnp.where(kept, b[s], jnp.zeros((), b.dtype))

        result = finish(
            terrains[done], jax.tree.map(periods, trace), jax.tree.map(lambda b: b[s], carry)
        )
        results = jax.tree.map(lambda b, x: b.at[done].set(x), results, result)
        more = upcoming < runs  # else the slot stays idle: what it then drives is not kept
        new_carry, new_noise = start(terrains[upcoming % runs], keys[upcoming % runs])
        carry = jax.tree.map(lambda b, x: b.at[s].set(x), carry, new_carry)
        state = (
            run.at[s].set(jnp.where(more, upcoming, -1)),
            index.at[s].set(0),
            live.at[s].set(more),
            carry,
            noise.at[s].set(new_noise),
            trace,
            results,
            upcoming + more,
        )
        return ended.at[s].set(False), state

    def busy(state):
        return jnp.any(state[0] >= 0)

    def advance(state):
        run, index, live, carry, noise, trace, results, upcoming = state
        terrain = terrains[jnp.maximum(run, 0)]
        carry, record = jax.vmap(period)(terrain, carry, index, noise)
        at = jnp.where(live, index, steps)  # an ended run's slot records nothing more
        trace = jax.tree.map(lambda b, x: b.at[slot, at].set(x, mode="drop"), trace, record)
        index = index + 1
        live = live & record.active & (index < steps)
        ended = (run >= 0) & ~live
        state = (run, index, live, carry, noise, trace, results, upcoming)
        return jax.lax.while_loop(lambda inner: jnp.any(inner[0]), refill, (ended, state))[1]

    state = (run, index, live, carry, noise, trace, results, jnp.int32(slots))
    return jax.lax.while_loop(busy, advance, state)[6]


def compile_sweep(
    scenarios: Sequence,
    controllers: Sequence,
    seeds: Sequence[int],
    laps: int,
    *,
    steps: int | None = None,
    summary: Callable | None = final_result,
    chunk: int = 32,
    devices: Sequence | None = None,
    schedule: str = "queue",
):
    """Compile the runs of every terrain (``scenarios[t]`` driven by ``controllers[t]``)
    with every seed; returns a function of no arguments that runs them all (blocking).

    Its value is ``summary(scenario, controller, result)`` of each run (a pytree of arrays;
    ``summary=None`` keeps the whole :class:`RunResult`, trace included) with two leading
    axes ``(terrain, seed)``. A run's key is ``jax.random.key(seed)``, as
    :func:`~terralearn.experiment.run.timed_simulate` uses, so a run here and a single run
    of the same seed start from the same draws. ``steps`` (default: :func:`default_steps`
    of the first scenario) is the trace length of every run; ``chunk`` runs are vmapped
    together on a device, and the runs are split over ``devices`` (default: every device
    JAX shows). ``schedule``: ``"queue"`` (default), the ``chunk`` runs side by side are
    slots, and a slot whose run ends takes the device's next run at once; ``"chunks"``,
    the device's runs in consecutive chunks of ``chunk``, each lasting as long as its
    slowest run. The two give each run the same result to float rounding (XLA compiles the
    period in other programs).
    """
    scenarios, controllers, seeds = list(scenarios), list(controllers), list(seeds)
    if len(controllers) != len(scenarios):
        raise ValueError(
            f"sweep: {len(controllers)} controllers for {len(scenarios)} terrains (one each)"
        )
    if not seeds:
        raise ValueError("sweep: no seeds")
    if chunk < 1:
        raise ValueError(f"sweep: chunk must be at least 1 (got {chunk})")
    if schedule not in SCHEDULES:
        raise ValueError(f"sweep: schedule {schedule!r} is not one of " + ", ".join(SCHEDULES))
    devices = list(jax.devices() if devices is None else devices)
    steps = default_steps(scenarios[0], laps) if steps is None else int(steps)
    scenario_shared, scenario_stacked = split_shared(scenarios)
    controller_shared, controller_stacked = split_shared(controllers)
    laps_arr = jnp.asarray(float(laps))

    def pick(terrain):
        return (
            _pick(scenario_shared, scenario_stacked, terrain),
            _pick(controller_shared, controller_stacked, terrain),
        )

    def one(terrain, key_data):
        scenario, controller = pick(terrain)
        key = jax.random.wrap_key_data(key_data)
        result = simulate(scenario, controller, key, laps_arr, steps)
        return result if summary is None else summary(scenario, controller, result)

    def local(terrains, keys):
        if schedule == "queue":
            return _queue(terrains, keys, pick, laps_arr, steps, summary, chunk)
        return jax.lax.map(lambda x: one(*x), (terrains, keys), batch_size=chunk)

    T, S = len(scenarios), len(seeds)
    total = T * S
    per_device = -(-total // len(devices))
    padded = per_device * len(devices)  # runs repeat the last one up to a multiple
    index = np.minimum(np.arange(padded), total - 1)
    terrains = jnp.asarray(index // S, jnp.int32)
    keys = jnp.stack([jax.random.key_data(jax.random.key(seeds[i % S])) for i in index])
    if len(devices) > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        mesh = Mesh(np.asarray(devices), ("runs",))
        spec = PartitionSpec("runs")
        terrains, keys = (jax.device_put(x, NamedSharding(mesh, spec)) for x in (terrains, keys))
        # check_vma off: the stepper's scan carries start as constants that the per-device
        # body makes device-varying, which the check would refuse
        run = jax.jit(
            jax.shard_map(local, mesh=mesh, in_specs=(spec, spec), out_specs=spec, check_vma=False)
        )
    else:  # on the one device named (not JAX's default one, where that is another)
        terrains, keys = (jax.device_put(x, devices[0]) for x in (terrains, keys))
        run = jax.jit(local)
    compiled = run.lower(terrains, keys).compile()

    def go():
        # as NumPy (PRNG keys stay JAX arrays): each slice of a JAX array here, and each a
        # caller takes of one run, would compile a small program per leaf shape
        out = jax.device_get(jax.block_until_ready(compiled(terrains, keys)))
        return jax.tree.map(lambda x: x[:total].reshape((T, S) + x.shape[1:]), out)

    return go


def sweep(
    scenarios: Sequence,
    controllers: Sequence,
    seeds: Sequence[int],
    laps: int,
    **options,
):
    """Run every terrain (``scenarios[t]`` driven by ``controllers[t]``) with every seed:
    :func:`compile_sweep`, then one run. Returns ``(results, wall_s)``, the wall time of
    the run after compilation [s]."""
    go = compile_sweep(scenarios, controllers, seeds, laps, **options)
    start = time.perf_counter()
    results = go()
    return results, time.perf_counter() - start


def terrain_grid(
    slopes_deg, mu_s, mu_w, c_s=None, c_w=None, dropout=None, period_jitter_ms=None
) -> list[dict]:
    """Every combination of the slopes [deg] and friction coefficients, as dicts. The
    viscous ``c_s``, ``c_w`` [N s/m] (``docs/model.md`` section 2) join the grid where
    given; left out (``None``) they are tied to ``mu_s``, ``mu_w`` on every terrain (the
    terrains of one sweep share one structure: all set or all tied). ``dropout``: the
    sensor's rates of lost readings (``SensorNoise.dropout``), and ``period_jitter_ms``, the
    control loop's period spreads [ms] (``Scenario.period_jitter``), grid axes too where
    given (left out: the scenario's)."""
    grid = [
        {"slope_deg": float(s), "mu_s": float(a), "mu_w": float(b)}
        for s in slopes_deg
        for a in mu_s
        for b in mu_w
    ]
    axes = {"c_s": c_s, "c_w": c_w, "dropout": dropout, "period_jitter_ms": period_jitter_ms}
    for name, values in axes.items():
        if values is not None:
            grid = [{**t, name: float(v)} for t in grid for v in values]
    return grid


def terrain_value(terrain: dict, name: str) -> float:
    """Coefficient ``name`` of a grid terrain, a viscous one tied to its Coulomb one where
    the grid leaves it out (``Terrain.value``'s rule)."""
    from ..dynamics.terrain import TIED

    if name in terrain:
        return terrain[name]
    return terrain[TIED[name]]  # KeyError for a name that is neither


def campaign(
    terrains: Sequence[dict],
    controller: str,
    seeds: Sequence[int],
    laps: int,
    config=None,
    scenario=None,
    baseline=None,
    settings: Sequence[dict] | None = None,
    model=None,
    knowledge=None,
    evidence: bool = False,
    **options,
):
    """``terralearn sweep``: the paper scenario on each terrain (``slope_deg``, ``mu_s``,
    ``mu_w``, and the viscous ``c_s``, ``c_w`` where given), driven by ``controller``
    (``"baseline"``, or ``"ga"``: the learner, beside the baseline on the same terrains and
    seeds), for every seed; ``config`` is the learner's (a
    :class:`~terralearn.learn.LearnerConfig`; default ``LearnerConfig()``), ``scenario`` the
    scenario whose terrain the grid replaces (default the paper's) and
    ``baseline`` the baseline's parameters (default ``BaselineParams()``).
    ``settings`` (``"ga"`` only) is a list of overrides of ``config``'s scalar settings
    (``{"conflict_ratio": 0.1}``; :func:`~terralearn.experiment.config.learner_grid` builds
    the combinations of a grid): the learner runs every terrain with each of them, as one
    compiled program (a setting that differs between runs is traced, one value per run),
    and each learner run's row names its setting (``setting``, its index, and the
    overridden values). ``model`` is the learner's dynamics model structure (default
    :class:`~terralearn.learn.FrictionModel`). ``knowledge``: a learner state of an earlier
    drive that every learner run starts from (:meth:`~terralearn.learn.Learner.warm_started`
    with ``evidence``; :func:`~terralearn.experiment.learner_run.load_knowledge` reads one).
    Returns ``(rows, walls)``: one dict per run (terrain, seed, the metrics and, for the
    learner, its convergence times, final estimates and gains) and the wall time of each
    batch after compilation [s]. ``options`` go to :func:`sweep`."""
    import dataclasses
    import math

    from ..learn import Learner, LearnerConfig
    from ..scenario import Scenario
    from .learner_run import learner_result
    from .run import baseline_controller

    base_scenario = Scenario.paper() if scenario is None else scenario
    scenarios = [
        base_scenario.replace(
            slope=math.radians(t["slope_deg"]),
            mu_s=t["mu_s"],
            mu_w=t["mu_w"],
            **{name: t[name] for name in ("c_s", "c_w") if name in t},
            **(
                {"noise": dataclasses.replace(base_scenario.noise, dropout=t["dropout"])}
                if "dropout" in t
                else {}
            ),
            **({"period_jitter": t["period_jitter_ms"] / 1e3} if "period_jitter_ms" in t else {}),
        )
        for t in terrains
    ]
    seeds = [int(s) for s in seeds]
    if settings is not None and controller != "ga":
        raise ValueError("campaign: settings vary the learner; the controller is not 'ga'")
    settings = [dict(s) for s in settings or [{}]]
    baselines = [baseline_controller(baseline)] * len(scenarios)
    base, base_wall = sweep(scenarios, baselines, seeds, laps, **options)
    walls = {"baseline": base_wall}
    learned = None
    if controller == "ga":
        config = config or LearnerConfig()
        # run r drives terrain r // len(settings) with setting r % len(settings)
        pairs = [(t, v) for t in range(len(scenarios)) for v in range(len(settings))]
        learners = [
            Learner.for_scenario(
                scenarios[t],
                dataclasses.replace(config, **settings[v]),
                model=model,
                baseline=baseline,
            )
            for t, v in pairs
        ]
        if knowledge is not None:
            learners = [learner.warm_started(knowledge, evidence) for learner in learners]
        names = learners[0].model.names
        learned, walls["ga"] = sweep(
            [scenarios[t] for t, _ in pairs],
            learners,
            seeds,
            laps,
            summary=learner_result,
            **options,
        )
    else:
        pairs = [(t, 0) for t in range(len(scenarios))]
    rows = []
    for r, (t, v) in enumerate(pairs):
        for j, seed in enumerate(seeds):
            row = {"terrain": t, **terrains[t]}
            if learned is not None:
                row.update({"setting": v, **settings[v]})
            row.update({"seed": seed, **_metrics(base.metrics, t, j)})
            rows.append(row)
            if learned is None:
                continue
            baseline_j = row["J_tot"]
            row.update({f"{k}_baseline": v for k, v in _metrics(base.metrics, t, j).items()})
            # the learner's J over [T_c, T_f] as the paper's, and over [0, T_f] (_full)
            row.update(_metrics(learned["metrics"], r, j))
            full = _metrics(learned["metrics_full"], r, j)
            row.update({f"{k}_full": full[k] for k in ("J_r", "J_v", "J_tot")})
            row["J_ratio"] = full["J_tot"] / baseline_j if baseline_j > 0 else float("nan")
            for key in ("T_c_dynamics", "T_c_control", "switch_time_s", "learned_fraction"):
                row[key] = float(learned[key][r, j])
            for i, name in enumerate(names):
                for key, field in (("hat", "value"), ("low", "low"), ("high", "high")):
                    row[f"{name}_{key}"] = float(learned[field][r, j, i])
                row[f"{name}_identifiable"] = bool(learned["identifiable"][r, j, i])
            row["K"] = np.asarray(learned["K"][r, j]).ravel().tolist()
    return rows, walls


def _metrics(metrics, t, j) -> dict:
    return {
        "laps": int(metrics.laps[t, j]),
        "completed": bool(metrics.completed[t, j]),
        "sim_time_s": float(metrics.sim_time_s[t, j]),
        "J_r": float(metrics.J_r[t, j]),
        "J_v": float(metrics.J_v[t, j]),
        "J_tot": float(metrics.J_tot[t, j]),
    }
