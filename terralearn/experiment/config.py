"""Experiment configuration: every scenario, controller and learner parameter, from TOML.

A configuration file has the tables ``[run]``, ``[scenario]`` (with sub-tables
``[scenario.vehicle]``, ``[scenario.noise]``, ``[scenario.estimator]``,
``[scenario.stepper]``), ``[baseline]``, ``[learner]`` and ``[network]``; every key is
a field of the corresponding object (``Vehicle``, ``SensorNoise``, ``KalmanFilter``,
``MoreauStepper``, ``BaselineParams``, ``LearnerConfig``, ``NetworkConfig``), plus the
scenario shortcuts ``slope_deg``, ``mu_s``, ``mu_w`` and the viscous ``c_s``, ``c_w``
(left out: tied to ``mu_s``, ``mu_w``, Eq. 21). Unknown keys, wrong types and
out-of-range values raise :class:`ConfigError` naming the key (``learner.window``).
Example: ``docs/reproduce.md``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np

from ..control import BaselineParams
from ..dynamics.stepper import POSE_UPDATES
from ..learn import LearnerConfig
from ..learn.neural import NetworkConfig
from ..scenario import Scenario


class ConfigError(ValueError):
    """A bad configuration value; the message starts with the key."""


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """What ``terralearn reproduce`` runs.

    Attributes
    ----------
    seeds : number of seeds (noise draws; seeds ``0 .. seeds - 1``).
    laps : laps per run (the paper: 10).
    train_seed : PRNG seed of the network's training (trained once per experiment).
    """

    seeds: int = 5
    laps: int = 10
    train_seed: int = 0


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    run: RunConfig = dataclasses.field(default_factory=RunConfig)
    scenario: Scenario = dataclasses.field(default_factory=Scenario.paper)
    baseline: BaselineParams = dataclasses.field(default_factory=BaselineParams)
    learner: LearnerConfig = dataclasses.field(default_factory=LearnerConfig)
    network: NetworkConfig = dataclasses.field(default_factory=NetworkConfig)

    def to_dict(self) -> dict:
        """Every parameter as plain JSON-able values (for the manifest)."""
        return {
            "run": _plain(self.run),
            "scenario": {
                "slope_deg": self.scenario.terrain.slope_deg,
                "mu_s": float(self.scenario.terrain.mu_s),
                "mu_w": float(self.scenario.terrain.mu_w),
                **{
                    name: float(getattr(self.scenario.terrain, name))
                    for name in ("c_s", "c_w")
                    if getattr(self.scenario.terrain, name) is not None
                },
                **{
                    name: _plain(getattr(self.scenario, name))
                    for name in _SCENARIO_SCALARS + tuple(_SCENARIO_TABLES)
                },
            },
            "baseline": _plain(self.baseline),
            "learner": _plain(self.learner),
            "network": _plain(self.network),
        }


_SCENARIO_SCALARS = ("gravity", "dt", "desired_speed", "look_ahead", "period_jitter", "known_state")
_SCENARIO_TABLES = ("vehicle", "noise", "estimator", "stepper")
#: keys that must be strictly positive (everything else numeric: >= 0)
_POSITIVE = {
    "scenario.dt",
    "scenario.desired_speed",
    "scenario.look_ahead",
    "scenario.gravity",
    "scenario.vehicle.mass",
    "scenario.vehicle.inertia",
    "scenario.vehicle.cg_to_rear",
    "scenario.vehicle.cg_to_front",
    "scenario.vehicle.wheel_radius",
    "scenario.vehicle.max_steer",
    "scenario.vehicle.max_wheel_rate",
    "baseline.wheelbase",
    "learner.identifiable_rel_width",
    "learner.evidence_forgetting",
    "learner.smoothing_time",
    "learner.probe_time",
}
#: keys that must be below 1 (a probability that cannot be certain)
_BELOW_ONE = {"scenario.noise.dropout"}
_AT_MOST_ONE = {
    "learner.crossover_rate",
    "learner.evidence_forgetting",
    "learner.evidence_unexcited_rate",
    "learner.score_correlation",
    "learner.conflict_ratio",
    "learner.line_ratio",
    "learner.stall_speed",
}
#: keys that must be strictly above 1 (a factor)
_ABOVE_ONE = {"learner.range_factor"}
_CHOICES = {
    "scenario.stepper.pose_update": POSE_UPDATES,
    "learner.fitness": ("window", "paper"),
    "learner.fallback_rule": ("threshold", "compare"),
    "learner.evidence_center": ("auto", "best", "located"),
}
#: keys that take "auto" or an integer >= 0
_AUTO_OR_COUNT = {"learner.model_sweeps"}
_SIGNED = {
    "run.train_seed",
    "network.burn_in",
    "network.refine",
    "learner.challengers",
    "learner.line_challengers",
    "learner.model_substeps",
}


def _plain(value):
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, bool | int | str):
        return value
    array = np.asarray(value)
    return array.tolist() if array.ndim else float(array)


def _check_number(key: str, value, like):
    if isinstance(like, bool) or isinstance(value, bool):
        if not (isinstance(like, bool) and isinstance(value, bool)):
            expected = "true or false" if isinstance(like, bool) else "a number"
            raise ConfigError(f"{key}: must be {expected}, got {value!r}")
        return value
    if isinstance(like, int):
        if not isinstance(value, int):
            raise ConfigError(f"{key}: must be an integer, got {value!r}")
        low = 0 if key in _SIGNED else 1
        if value < low:
            raise ConfigError(f"{key}: must be >= {low}, got {value}")
        return value
    if not isinstance(value, int | float):
        raise ConfigError(f"{key}: must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{key}: must be finite, got {value}")
    if key in _POSITIVE and value <= 0:
        raise ConfigError(f"{key}: must be > 0, got {value}")
    if value < 0:
        raise ConfigError(f"{key}: must be >= 0, got {value}")
    if key in _AT_MOST_ONE and value > 1:
        raise ConfigError(f"{key}: must be <= 1, got {value}")
    if key in _BELOW_ONE and value >= 1:
        raise ConfigError(f"{key}: must be < 1, got {value}")
    if key in _ABOVE_ONE and value <= 1:
        raise ConfigError(f"{key}: must be > 1, got {value}")
    return value


def _convert(key: str, value, like):
    """``value`` from TOML, checked against the current value ``like``."""
    if key in _AUTO_OR_COUNT:
        if value == "auto":
            return value
        if type(value) is not int or value < 0:
            raise ConfigError(f'{key}: must be "auto" or an integer >= 0, got {value!r}')
        return value
    if key in _CHOICES:
        if value not in _CHOICES[key]:
            raise ConfigError(f"{key}: must be one of {', '.join(_CHOICES[key])}, got {value!r}")
        return value
    if isinstance(like, str):
        if not isinstance(value, str):
            raise ConfigError(f"{key}: must be a string, got {value!r}")
        return value
    if isinstance(like, bool | int | float):
        return _check_number(key, value, like)
    shape = np.shape(like)
    if shape == ():
        return _check_number(key, value, 0.0)
    if not isinstance(value, list) or np.shape(value) != shape:
        raise ConfigError(f"{key}: must be a list of shape {list(shape)}, got {value!r}")
    items = [_check_number(key, v, 0.0) for v in np.ravel(np.asarray(value, dtype=object))]
    return np.asarray(items, float).reshape(shape)


def _replace(prefix: str, obj, table: dict):
    """``obj`` with the fields in ``table`` replaced (checked; unknown keys rejected)."""
    if not isinstance(table, dict):
        raise ConfigError(f"{prefix}: must be a table")
    names = {f.name for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in table.items():
        full = f"{prefix}.{key}"
        if key not in names:
            raise ConfigError(f"{full}: unknown key (known: {', '.join(sorted(names))})")
        changes[key] = _convert(full, value, getattr(obj, key))
    try:
        return dataclasses.replace(obj, **changes)
    except (ValueError, TypeError) as error:
        raise ConfigError(f"{prefix}.{error}") from None


def _scenario(table: dict) -> Scenario:
    import jax.numpy as jnp

    if not isinstance(table, dict):
        raise ConfigError("scenario: must be a table")
    scenario = Scenario.paper()
    changes = {}
    shortcuts = {"slope_deg": None, "mu_s": None, "mu_w": None, "c_s": None, "c_w": None}
    known = set(shortcuts) | set(_SCENARIO_SCALARS) | set(_SCENARIO_TABLES)
    for key, value in table.items():
        full = f"scenario.{key}"
        if key not in known:
            raise ConfigError(f"{full}: unknown key (known: {', '.join(sorted(known))})")
        if key == "slope_deg":
            value = _check_number(full, value, 0.0)
            if value >= 60:
                raise ConfigError(f"{full}: must be in [0, 60) degrees, got {value}")
            changes["slope"] = jnp.asarray(math.radians(value))
        elif key in ("mu_s", "mu_w", "c_s", "c_w"):
            changes[key] = jnp.asarray(_check_number(full, value, 0.0))
        elif key in _SCENARIO_SCALARS:
            changes[key] = _check_number(full, value, getattr(scenario, key))
        else:
            changes[key] = _replace(full, getattr(scenario, key), value)
    dt = float(changes.get("dt", scenario.dt))
    jitter = float(changes.get("period_jitter", 0.0))
    if jitter > dt / 4:
        # the periods are clipped at dt / 2 from dt: a wider spread is not what it says
        raise ConfigError(f"scenario.period_jitter: must be <= dt / 4 = {dt / 4:g} s, got {jitter}")
    return scenario.replace(**changes)


def parse(data: dict) -> ExperimentConfig:
    """An :class:`ExperimentConfig` from a parsed TOML document."""
    sections = {f.name for f in dataclasses.fields(ExperimentConfig)}
    for key in data:
        if key not in sections:
            raise ConfigError(f"{key}: unknown table (known: {', '.join(sorted(sections))})")
    config = ExperimentConfig()
    changes = {}
    for name in ("run", "baseline", "learner", "network"):
        if name in data:
            changes[name] = _replace(name, getattr(config, name), data[name])
    if "scenario" in data:
        changes["scenario"] = _scenario(data["scenario"])
    config = dataclasses.replace(config, **changes)
    _check_learner(config.learner)
    return config


def _check_learner(learner: LearnerConfig) -> None:
    """The checks that tie two learner settings together."""
    for size in ("dynamics_size", "control_size"):
        if learner.elite > getattr(learner, size):
            raise ConfigError(f"learner.elite: must be <= learner.{size}, got {learner.elite}")
    if learner.interval_floor >= learner.identifiable_rel_width:
        raise ConfigError(
            "learner.interval_floor: must be < learner.identifiable_rel_width "
            f"({learner.identifiable_rel_width}), got {learner.interval_floor}"
        )
    if not learner.innovation_gate > 0:
        raise ConfigError(
            f"learner.innovation_gate: must be > 0 (inf: off), got {learner.innovation_gate}"
        )


def varied_settings(learner: LearnerConfig) -> tuple[str, ...]:
    """The learner settings one compiled sweep can vary: the scalar ones that are not
    static (thresholds, rates, times, factors). The static ones (sizes, horizons, modes)
    shape the compiled program."""
    return tuple(
        f.name
        for f in dataclasses.fields(learner)
        if not f.metadata.get("static")
        and not isinstance(getattr(learner, f.name), bool | int | str)
        and np.ndim(getattr(learner, f.name)) == 0
    )


def learner_grid(learner: LearnerConfig, grid: dict[str, list]) -> list[dict[str, float]]:
    """Every combination of the values in ``grid`` (setting -> values), as the overrides of
    ``learner`` that each run of a sweep takes, in order (the last setting varies fastest).
    Each combination is checked as a ``[learner]`` table would be; a setting that is not
    among :func:`varied_settings` or a bad value raises :class:`ConfigError` naming it."""
    import itertools

    known = varied_settings(learner)
    for key, values in grid.items():
        if key not in known:
            static = any(f.name == key for f in dataclasses.fields(learner))
            why = "a static or non-scalar setting (it shapes the program)" if static else "unknown"
            raise ConfigError(f"learner.{key}: {why}; a sweep varies {', '.join(known)}")
        if not values:
            raise ConfigError(f"learner.{key}: no values")
        for value in values:
            _check_learner(_replace("learner", learner, {key: value}))
    names = list(grid)
    combos = [dict(zip(names, c, strict=True)) for c in itertools.product(*grid.values())]
    for combo in combos:
        _check_learner(_replace("learner", learner, combo))
    return [{k: float(v) for k, v in combo.items()} for combo in combos]


def load(path: str | Path) -> ExperimentConfig:
    """Read and check a TOML configuration file."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as error:
        raise ConfigError(f"--config: cannot read {str(path)!r} ({error.strerror})") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"--config: {path}: invalid TOML ({error})") from None
    return parse(data)
