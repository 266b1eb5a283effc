"""Checkpoints of the online learner: save a rover's learning state and resume it later.

A rover's computer restarts (a reboot, a new battery, the next day of a field campaign);
what the learner has found out about the terrain so far (its populations, the accumulated
evidence, the estimator, the histories) should not be lost with it. :func:`save` writes the
whole online state of :class:`~terralearn.learn.OnlineLearner` to one file; :func:`load`
reads it back for the same learner, and the steps after it give the numbers an
uninterrupted run would have given (tested bit for bit).

The file is a NumPy ``.npz`` archive (read with ``allow_pickle=False``): one ``header``
entry, JSON as bytes (format, version, the time of the last step, the model structure with
its coefficients as learned so far, the gains, the state's layout, the caller's
``metadata``), and one entry per array of the state. The header alone tells a person what
the rover had learned (:func:`read_header`).
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .._io import atomic_write, checked_header
from .._packing import unpacked

FORMAT = "terralearn-learner-state"
#: 2: the learner's state holds each step's period (``LearnerState.periods``); a version 1
#: file (saved before it) is read with every period ``dt``, which it was.
#: 3: the state of probing (``probe_clock``, ``probe_hold``, ``gated_run``, ``identified``:
#: an option, off by default); an older file is read with them at zero, as a learner
#: without it holds them
VERSION = 3
_PROBING = ("[1].probe_clock", "[1].probe_hold", "[1].gated_run", "[1].identified")
#: what a file of each older version lacks: leaves (by path), filled as in _FILL
_ADDED = {1: ("[1].periods", *_PROBING), 2: _PROBING}
#: the value a missing leaf is filled with: "dt" the nominal period, else a number
_FILL = {"[1].periods": "dt"}


def _is_key(x) -> bool:
    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def layout(tree) -> list[list]:
    """``[path, shape, dtype]`` of every array of ``tree`` (arrays or shape structs), in
    flattening order."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [[jax.tree_util.keystr(p), list(x.shape), str(x.dtype)] for p, x in leaves]


def _number(v):
    """A float for the JSON header; ``None`` where not finite (the gains before the first
    generation)."""
    v = float(v)
    return v if np.isfinite(v) else None


def _summary(online, state) -> dict:
    model = online.learner.model
    est = online.learner.estimates(state[1])
    coefficients = {
        name: {
            "unit": unit,
            "value": _number(est.value[i]),
            "ci95": [_number(est.low[i]), _number(est.high[i])],
            "identifiable": bool(est.identifiable[i]),
        }
        for i, (name, unit) in enumerate(zip(model.names, model.units, strict=True))
    }
    policy = online.learner.policy
    return {
        "model": type(model).__name__,
        "coefficients": coefficients,
        "gains": {  # the acting gain matrix K, its rows (actions) and columns (features)
            "rows": list(policy.rows),
            "columns": list(policy.columns),
            "K": [
                [_number(v) for v in row] for row in np.asarray(policy.gains(state[1].acting_gains))
            ],
        },
    }


def save(path: str | Path, online, state, time, metadata: dict | None = None) -> None:
    """Write ``state`` (what :meth:`OnlineLearner.init` and ``step`` return, the compiled
    step's packed state included) after the step at ``time`` [s] to ``path``, atomically: a
    reader finds the old file or the new one, never half of one."""
    state = unpacked(state)
    leaves = jax.tree.leaves(state)
    key_impls = [str(jax.random.key_impl(x)) for x in leaves if _is_key(x)]
    header = {
        "format": FORMAT,
        "version": VERSION,
        "time": float(time),
        **_summary(online, state),
        "names": list(online.learner.model.names),
        "key_impls": key_impls,
        "layout": layout(state),
        "metadata": metadata or {},
    }
    arrays = {
        f"leaf_{i}": np.asarray(jax.random.key_data(x) if _is_key(x) else x)
        for i, x in enumerate(leaves)
    }
    try:
        text = json.dumps(header, allow_nan=False)
    except (TypeError, ValueError) as error:
        raise ValueError(f"metadata: not JSON-serialisable ({error})") from None
    buffer = io.BytesIO()
    np.savez(buffer, header=np.frombuffer(text.encode(), np.uint8), **arrays)
    atomic_write(path, buffer.getvalue())


def read_header(path: str | Path) -> dict:
    """The JSON header of a saved learner state; ``ValueError`` naming the file if it is not
    one."""
    if Path(path).is_file() and not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a terralearn learner state (not a whole .npz archive)")
    try:
        with np.load(path, allow_pickle=False) as archive:
            header = json.loads(archive["header"].tobytes())
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: not a terralearn learner state ({error})") from None
    versions = (VERSION, *_ADDED)
    return checked_header(path, header, FORMAT, versions, "terralearn learner state")


def describe(header: dict) -> str:
    """A saved state's learned physics as text, from its header alone
    (:func:`read_header`): the model's equations with intervals and identifiability (for
    the model structures terralearn ships; a table of the coefficients with their units for
    any other), the gain matrix, the time and the saver's metadata."""
    from . import models
    from .policies import gain_table

    coefficients = header["coefficients"]
    entries = [coefficients[name] for name in header["names"]]
    model = getattr(models, header["model"], None)
    known = model is not None and tuple(model().names) == tuple(header["names"])
    learned = all(e["value"] is not None and None not in e["ci95"] for e in entries)
    lines = [f"learner state after the step at t = {header['time']:.1f} s ({header['model']})"]
    if known and learned:
        lines.append(
            model().equations(
                [e["value"] for e in entries],
                [e["ci95"][0] for e in entries],
                [e["ci95"][1] for e in entries],
                [e["identifiable"] for e in entries],
            )
        )
    else:
        width = max(len(name) for name in header["names"])
        for name, e in zip(header["names"], entries, strict=True):
            flag = "" if e["identifiable"] else "  [not identifiable from this drive]"
            low, high = e["ci95"]
            lines.append(
                f"  {name:<{width}} = {e['value']} {e['unit']}, 95% CI [{low}, {high}]{flag}"
            )
    gains = header["gains"]
    lines.append(gain_table(gains["rows"], gains["columns"], gains["K"]))
    if header["metadata"]:
        lines.append("saved with: " + json.dumps(header["metadata"]))
    return "\n".join(lines)


def load(path: str | Path, online):
    """``(state, time, header)`` from a file written by :func:`save`, for ``online``: the
    state to pass to its next ``step``, at ``time`` plus one control period.

    ``ValueError`` naming the file and the first difference where the file was saved by a
    learner of another model structure or another layout (population sizes, window,
    horizons, challengers), or is truncated."""
    header = read_header(path)
    names = list(online.learner.model.names)
    if header["names"] != names:
        raise ValueError(
            f"{path}: saved for a model with coefficients {', '.join(header['names'])}, this"
            f" learner's has {', '.join(names)}"
        )
    measurement = jnp.zeros(3)  # only the state's layout is wanted: nothing runs
    like = jax.eval_shape(online.init, jax.random.key(0), measurement)
    added = _ADDED.get(header["version"], ())
    entries = layout(like)
    expected = [entry for entry in entries if entry[0] not in added]
    if len(header["layout"]) != len(expected):
        raise ValueError(
            f"{path}: saved for another learner layout: {len(header['layout'])} arrays in the"
            f" file, {len(expected)} here"
        )
    for saved, here in zip(header["layout"], expected, strict=True):
        if saved != here:
            raise ValueError(
                f"{path}: saved for another learner layout: {here[0]} is {here[2]}{here[1]}"
                f" here, {saved[2]}{saved[1]} in the file"
            )
    structs, treedef = jax.tree.flatten(like)
    paths = [entry[0] for entry in entries]
    impls = iter(header["key_impls"])
    leaves = []
    saved = iter(range(len(header["layout"])))
    try:
        with np.load(path, allow_pickle=False) as archive:
            for struct, leaf_path in zip(structs, paths, strict=True):
                if leaf_path in added:  # not in an older file: what it was then
                    fill = _FILL.get(leaf_path, 0.0)
                    fill = online.scenario.dt if fill == "dt" else fill
                    leaves.append(jnp.full(struct.shape, fill, struct.dtype))
                    continue
                data = archive[f"leaf_{next(saved)}"]
                if _is_key(struct):
                    leaves.append(jax.random.wrap_key_data(jnp.asarray(data), impl=next(impls)))
                else:
                    leaves.append(jnp.asarray(data, dtype=struct.dtype))
    except (OSError, ValueError, KeyError, StopIteration, zipfile.BadZipFile) as error:
        raise ValueError(f"{path}: corrupt learner state ({type(error).__name__})") from None
    for leaf, struct in zip(leaves, structs, strict=True):
        if leaf.shape != struct.shape or leaf.dtype != struct.dtype:
            raise ValueError(f"{path}: corrupt learner state (an array's shape or type)")
    return jax.tree.unflatten(treedef, leaves), header["time"], header
