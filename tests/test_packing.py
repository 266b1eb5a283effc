"""``PackedTree``: a pytree as one buffer of 32-bit words, bit for bit."""

import copy
import pickle

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from terralearn._packing import Layout, PackedTree, unpacked


def _tree():
    # the awkward values: NaNs with payloads, signed zero, infinities, integer extremes,
    # booleans, empty arrays, keys of two implementations
    payload_nan = np.array([0x7FC00001, 0xFFC12345], np.uint32).view(np.float32)
    return {
        "floats": jnp.asarray(np.concatenate([payload_nan, [-0.0, np.inf, -np.inf, 1e-45, 3.25]])),
        "ints": jnp.array([np.iinfo(np.int32).min, -1, 0, np.iinfo(np.int32).max], jnp.int32),
        "words": jnp.array([0, 2**32 - 1], jnp.uint32),
        "flags": (jnp.array([[True, False], [False, True]]), jnp.zeros((), bool)),
        "empty": jnp.zeros((0, 3), jnp.float32),
        "keys": jax.random.split(jax.random.key(3), 3),
        "rbg": jax.random.key(4, impl="rbg"),
    }


def _bits(tree):
    """Each leaf as the bytes it holds (keys as their key data), with its dtype and shape."""

    def one(x):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            return (
                "key",
                str(jax.random.key_impl(x)),
                np.asarray(jax.random.key_data(x)).tobytes(),
            )
        x = np.asarray(x)
        return (str(x.dtype), x.shape, x.tobytes())

    return [one(x) for x in jax.tree.leaves(tree)], jax.tree.structure(tree)


def test_a_tree_packs_and_unpacks_bit_for_bit_on_the_host_and_traced():
    tree = _tree()
    packed = PackedTree.of(tree)
    assert packed.words.dtype == jnp.uint32 and jax.tree.leaves(packed) == [packed.words]
    assert _bits(packed.unpack()) == _bits(tree)  # on the host: NumPy arrays and key arrays
    traced = jax.jit(lambda p: p.unpack())(packed)  # inside a compiled call
    assert _bits(traced) == _bits(tree)
    # repacked inside a compiled call: the same words and the same (static) layout
    again = jax.jit(lambda p: PackedTree.of(jax.tree.map(lambda x: x, p.unpack())))(packed)
    assert isinstance(again, PackedTree) and again.layout == packed.layout
    np.testing.assert_array_equal(np.asarray(again.words), np.asarray(packed.words))
    # an unpacked key is a key: it draws what the original draws
    assert np.array_equal(
        jax.random.uniform(packed.unpack()["keys"][1], (4,)),
        jax.random.uniform(tree["keys"][1], (4,)),
    )


def test_a_packed_tree_reads_through_to_its_fields():
    packed = PackedTree.of((jnp.arange(3.0), {"b": jnp.ones(2, bool)}))
    first, second = packed  # iteration, as ``est, learner_state = state``
    assert len(packed) == 2 and second["b"].tolist() == [True, True]
    np.testing.assert_array_equal(packed[0], np.arange(3.0))
    assert unpacked(packed) is packed.unpack() and unpacked(first) is first
    info = PackedTree.of(jax.random.PRNGKey(0))  # a plain uint32 array leaf
    assert info.unpack().dtype == np.uint32
    with pytest.raises(AttributeError):
        _ = packed.no_such_field


def test_a_leaf_of_another_width_is_refused_by_name():
    with pytest.raises(TypeError, match="dtype float16"):
        Layout.of({"half": jnp.zeros(2, jnp.float16)})
    with pytest.raises(TypeError, match="dtype int8"):
        PackedTree.of([jnp.zeros(2, jnp.int8)])


class _State(eqx.Module):
    mean: jax.Array
    key: jax.Array
    flags: jax.Array


def test_a_packed_tree_copies_and_pickles_as_the_tree_it_holds():
    # a rover branching its state (copy.deepcopy) or writing it with pickle gets a state of
    # the same layout, so a compiled step takes it without compiling again, and the same bits
    state = PackedTree.of(
        (_State(jnp.arange(3.0), jax.random.key(1), jnp.array([True, False])), jnp.int32(4))
    )
    state.unpack()  # a cached tree is no obstacle either
    for other in (copy.copy(state), copy.deepcopy(state), pickle.loads(pickle.dumps(state))):
        assert isinstance(other, PackedTree) and other.layout == state.layout
        np.testing.assert_array_equal(np.asarray(other.words), np.asarray(state.words))
        assert _bits(other.unpack()) == _bits(state.unpack())
