"""``vmap`` over rows whose enclosing ``vmap`` s merge into the row axis.

The learner maps its model over rows (members, probes, challengers, candidates). Under the
batch's own ``vmap`` over rovers, a plain ``jax.vmap`` over ``R`` rows gives XLA arrays of
shape ``(B, R)``; on the CPU the elementwise kernels of the stepper vectorise along the
minor axis only, so when ``R`` is not a multiple of the vector width (8 or 16 floats) each
row pays for the scalar tail: at ``R = 18`` a substep costs 2.6x more per row than the same
rows as one flat axis of ``B R`` (measured, ``docs/learner.md`` section 12). :func:`row_vmap`
is ``jax.vmap(fn, in_axes)`` whose batching rule (``jax.custom_batching.custom_vmap``)
flattens each enclosing ``vmap`` into the row axis instead, so the stepper always sees one
flat axis of rows. The numbers are those of ``jax.vmap``: the same elementwise arithmetic on
the same values, in another order of loops. The flat axis is padded to a multiple of
:data:`ROW_MULTIPLE` rows (copies of the first row, dropped from the output) for the same
reason: a row count off the vector width pays for a scalar tail even without an enclosing map
(:func:`padded_rows`).

Not differentiable in reverse mode (``custom_vmap`` is not); nothing in the learner's step
differentiates through the model.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_batching import custom_vmap

#: the flat row axis is padded to a multiple of this many rows (when it has more)
ROW_MULTIPLE = 16


def padded_rows(rows: int) -> int:
    """The row count the model runs at: ``rows`` rounded up to a multiple of
    :data:`ROW_MULTIPLE` when above it. XLA's CPU kernels run the vector loop over whole
    multiples of the vector width and the rest in a scalar tail that costs as much as many
    vector rows: one 100-substep model call took 0.254 ms at 41 rows and 0.201 ms at the
    same 41 padded to 48 (0.356 against 0.304 ms at 104 padded to 112; one core,
    ``docs/learner.md`` section 12). Below the multiple the whole row axis is one short
    loop, and padding it costs more than it saves."""
    if rows <= ROW_MULTIPLE:
        return rows
    return -(-rows // ROW_MULTIPLE) * ROW_MULTIPLE


def _is_array(x) -> bool:
    return isinstance(x, (jax.Array, np.ndarray, np.generic))


def row_vmap(fn: Callable, in_axes: tuple) -> Callable:
    """``jax.vmap(fn, in_axes)`` for ``in_axes`` a tuple of ``0`` (mapped over the leading
    row axis) or ``None`` (shared by every row), one entry per positional argument; the
    output is mapped over its leading axis. Enclosing ``vmap`` s (any number) are merged
    into the row axis: shared arguments that they batch are repeated per row."""

    def mapped(*args):
        if len(args) != len(in_axes):
            raise TypeError(f"row_vmap: {len(args)} arguments for {len(in_axes)} in_axes")
        leaves, treedef = jax.tree.flatten(args)
        per_arg = [len(jax.tree.leaves(a)) for a in args]
        row_mapped = [m == 0 for m, n in zip(in_axes, per_arg, strict=True) for _ in range(n)]
        arrays = [i for i, leaf in enumerate(leaves) if _is_array(leaf)]
        values = [jnp.asarray(leaves[i]) for i in arrays]
        mask = tuple(row_mapped[i] for i in arrays)
        rows = {v.shape[0] for v, m in zip(values, mask, strict=True) if m}
        if len(rows) != 1:
            raise ValueError(f"row_vmap: mapped arguments disagree on the row count {rows}")

        def on_arrays(*array_values):
            flat = list(leaves)
            for i, v in zip(arrays, array_values, strict=True):
                flat[i] = v
            return fn(*jax.tree.unflatten(treedef, flat))

        # values that fn closes over (an enclosing map may batch them, whatever their
        # type) become explicit shared arguments, so that the batching rule sees them
        example = [v[0] if m else v for v, m in zip(values, mask, strict=True)]
        closed, out_shape = jax.make_jaxpr(on_arrays, return_shape=True)(*example)
        consts = [jnp.asarray(x) for x in closed.consts]
        n = len(values)

        def converted(*all_values):
            out = jax.core.eval_jaxpr(closed.jaxpr, all_values[n:], *all_values[:n])
            return jax.tree.unflatten(jax.tree.structure(out_shape), out)

        return _flat_call(converted, mask + (False,) * len(consts))(values + consts)

    return mapped


def _flat_call(fn, mask):
    """``fn`` over a list of arrays, custom-vmapped: rows mapped where ``mask``, the
    others shared."""

    @custom_vmap
    def call(values):
        def one(row_values, shared_values):
            merged = iter(row_values)
            shared = iter(shared_values)
            values = [next(merged) if m else next(shared) for m in mask]
            return fn(*values)

        row_values = [v for v, m in zip(values, mask, strict=True) if m]
        shared_values = [v for v, m in zip(values, mask, strict=True) if not m]
        rows = row_values[0].shape[0]
        padded = padded_rows(rows)
        if padded != rows:  # copies of the first row fill the vector tail
            row_values = [
                jnp.concatenate([v, jnp.broadcast_to(v[:1], (padded - rows,) + v.shape[1:])])
                for v in row_values
            ]
        out = jax.vmap(one, (0, None))(row_values, shared_values)
        return out if padded == rows else jax.tree.map(lambda o: o[:rows], out)

    @call.def_vmap
    def rule(axis_size, in_batched, values):
        (batched,) = in_batched
        triples = list(zip(values, batched, mask, strict=True))
        rows = next(v.shape[1 if b else 0] for v, b, m in triples if m)
        flat, flat_mask = [], []
        for v, b, m in triples:
            if m:  # (B, R, ...), or (R, ...) shared by the enclosing map
                if not b:
                    v = jnp.broadcast_to(v, (axis_size,) + v.shape)
                flat.append(v.reshape((axis_size * rows,) + v.shape[2:]))
            elif b:  # one value per enclosing index: repeat it for each of its rows
                flat.append(jnp.repeat(v, rows, axis=0))
            else:
                flat.append(v)
            flat_mask.append(m or b)
        out = _flat_call(fn, tuple(flat_mask))(flat)
        out = jax.tree.map(lambda o: o.reshape((axis_size, rows) + o.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    return call
