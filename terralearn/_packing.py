"""A pytree of arrays held as one buffer of 32-bit words, bit for bit.

A compiled call pays for every array it takes and returns: JAX checks and wraps each one,
and XLA allocates a buffer for each. The online learner's state is 55 arrays and a step's
``info`` 22 more, and a ``jax.jit`` call that only passes those through took 0.33 ms on one
core against 0.03 ms for the same data as two buffers (``docs/learner.md`` section 12,
twenty-fifth round): a third of the default configuration's step. :class:`PackedTree` holds a
tree as one ``uint32`` vector and its :class:`Layout` (static: the tree's structure, each
leaf's shape and dtype), so that the rover's step passes one array in and out.

Exact: 32-bit leaves are reinterpreted (``lax.bitcast_convert_type``, NaN payloads
included), booleans stored as 0 or 1, PRNG keys as their key data (rewrapped with their
implementation); a leaf of another width is refused (the learner's state has none; under
JAX's default 32-bit mode a NumPy 64-bit leaf is taken as the 32-bit array ``jax.jit`` would
make of it). A packed tree is a pytree of one leaf, the words,
with the layout as static data, so it goes into and out of ``jax.jit`` as one array; its
:meth:`PackedTree.unpack` gives the tree back (on the host, NumPy arrays for the numeric
leaves and a JAX key array for a key; traced, JAX arrays), and attribute and item access
read through to the tree, so ``info.estimates`` and ``est, learner_state = state`` work as
on the tree itself.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def _is_key(x) -> bool:
    return jnp.issubdtype(x.dtype, jax.dtypes.prng_key)


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where each leaf of a tree lies in the packed words: the tree's structure and, per
    leaf, its shape, its dtype (``None`` for a PRNG key), its key implementation and the
    words it takes."""

    treedef: Any
    leaves: tuple[tuple[tuple[int, ...], Any, Any, int], ...]

    @classmethod
    def of(cls, tree) -> Layout:
        """The layout of ``tree`` (arrays, tracers or shape-dtype structs). ``TypeError``
        naming the dtype for a leaf that is neither boolean, 32-bit, nor a key."""
        leaves, treedef = jax.tree.flatten(tree)
        entries = []
        for x in leaves:
            shape = tuple(np.shape(x))
            size = int(np.prod(shape, dtype=np.int64))
            if _is_key(x):  # its key data: some words per key
                data = jax.eval_shape(jax.random.key_data, x).shape
                entries.append((shape, None, jax.random.key_impl(x), int(np.prod(data))))
                continue
            dtype = np.dtype(jax.dtypes.canonicalize_dtype(x.dtype))
            if dtype != np.bool_ and dtype.itemsize != 4:
                raise TypeError(f"cannot pack a leaf of dtype {dtype}: bool or 32 bits only")
            entries.append((shape, dtype, None, size))
        return cls(treedef, tuple(entries))

    def __deepcopy__(self, memo):  # immutable; a copied tree structure may not unflatten
        return self

    def pack(self, tree) -> jax.Array:
        """``tree``'s leaves as one ``uint32`` vector (traceable)."""
        parts = []
        for x, (_, dtype, _, _) in zip(jax.tree.leaves(tree), self.leaves, strict=True):
            if dtype is None:
                words = jax.random.key_data(x)
            elif dtype == np.bool_:
                words = jnp.asarray(x).astype(jnp.uint32)
            else:
                words = jax.lax.bitcast_convert_type(jnp.asarray(x, dtype), jnp.uint32)
            parts.append(jnp.ravel(words))
        if not parts:
            return jnp.zeros((0,), jnp.uint32)
        return jnp.concatenate(parts)

    @functools.cached_property
    def _plan(self) -> tuple:
        """Per leaf: its words' start and end, its kind, dtype, shape and key implementation
        (worked out once: a rover reading a packed info every period unpacks it each time)."""
        plan, offset = [], 0
        for shape, dtype, impl, n in self.leaves:
            kind = "key" if dtype is None else "bool" if dtype == np.bool_ else "word"
            plan.append((offset, offset + n, kind, dtype, shape, impl))
            offset += n
        return tuple(plan)

    def unpack(self, words):
        """The tree from ``words``: NumPy arrays (and JAX key arrays) for a NumPy ``words``,
        JAX arrays for a JAX array or a tracer."""
        host = isinstance(words, np.ndarray)
        views = {}  # on the host: the words as each dtype once, each leaf a slice of one
        leaves = []
        for start, stop, kind, dtype, shape, impl in self._plan:
            if host and kind == "word":
                if dtype not in views:
                    views[dtype] = words.view(dtype)
                leaves.append(views[dtype][start:stop].reshape(shape))
                continue
            chunk = words[start:stop]
            if kind == "key":
                size = int(np.prod(shape, dtype=np.int64))
                per_key = (stop - start) // size if size else 0
                data = jnp.asarray(chunk).reshape(shape + (per_key,))
                leaves.append(jax.random.wrap_key_data(data, impl=impl))
            elif kind == "bool":
                leaves.append((chunk != 0).reshape(shape))
            else:
                leaves.append(jax.lax.bitcast_convert_type(chunk, dtype).reshape(shape))
        return jax.tree.unflatten(self.treedef, leaves)


@jax.tree_util.register_pytree_node_class
class PackedTree:
    """A pytree held as one ``uint32`` vector (module docstring). ``unpack()`` gives the tree;
    attributes, items, iteration and ``len`` read through to it (unpacked once, on first
    use)."""

    __slots__ = ("words", "layout", "_tree")

    def __init__(self, words, layout: Layout):
        self.words = words
        self.layout = layout
        self._tree = None

    @classmethod
    def of(cls, tree) -> PackedTree:
        """``tree`` packed (a packed tree is returned as it is)."""
        if isinstance(tree, PackedTree):
            return tree
        layout = Layout.of(tree)
        return cls(layout.pack(tree), layout)

    def tree_flatten(self):
        return (self.words,), self.layout

    def __copy__(self):
        return PackedTree(self.words, self.layout)

    def __deepcopy__(self, memo):  # the words are an immutable array, the layout immutable
        return PackedTree(self.words, self.layout)

    def __reduce__(self):  # pickled as the tree itself, packed again when loaded
        return PackedTree.of, (self.unpack(),)

    @classmethod
    def tree_unflatten(cls, layout, children):
        return cls(children[0], layout)

    def unpack(self):
        """The tree (on the host: NumPy arrays, JAX arrays for keys; cached)."""
        if self._tree is None:
            words = self.words
            if isinstance(words, jax.Array) and not isinstance(words, jax.core.Tracer):
                words = np.asarray(words)
            self._tree = self.layout.unpack(words)
        return self._tree

    def __getattr__(self, name):
        if name.startswith("_") or name in PackedTree.__slots__:
            raise AttributeError(name)
        return getattr(self.unpack(), name)

    def __getitem__(self, index):
        return self.unpack()[index]

    def __iter__(self):
        return iter(self.unpack())

    def __len__(self):
        return len(self.unpack())

    def __repr__(self):
        return f"PackedTree({len(self.layout.leaves)} leaves in {np.shape(self.words)[0]} words)"


def unpacked(tree):
    """``tree`` itself, or the tree a :class:`PackedTree` holds."""
    return tree.unpack() if isinstance(tree, PackedTree) else tree
