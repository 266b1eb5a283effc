"""Genetic-algorithm operators (paper Section III.B), small pure functions.

Each operator acts on one individual (a chromosome vector) or on a fitness vector and is
vmapped by :mod:`terralearn.learn.population`, in the manner of evosax's ``simple_ga``.
Fitness is minimised; NaN counts as ``+inf`` and never ranks first.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

from .._types import Key


def sanitize_fitness(fitness: Float[Array, " P"]) -> Float[Array, " P"]:
    """Failure is data: NaN (a diverged rollout) becomes ``+inf``."""
    return jnp.where(jnp.isnan(fitness), jnp.inf, fitness)


def rank(fitness: Float[Array, " P"]) -> Int[Array, " P"]:
    """Indices that sort the population from fittest (lowest) to least fit; stable, so
    ties keep their order."""
    return jnp.argsort(sanitize_fitness(fitness), stable=True)


def gaussian_rank_weights(size: int, width: float) -> Float[Array, " P"]:
    """Selection probabilities over ranks ``r = 0..size-1``: a (half) Gaussian,
    ``p(r) ~ exp(-(r / width)^2 / 2)``; ``width = 1`` is the paper's "standard Gaussian"
    over ranks (fittest most often)."""
    r = jnp.arange(size, dtype=float)
    w = jnp.exp(-0.5 * (r / width) ** 2)
    return w / jnp.sum(w)


def select_parents(
    key: Key, order: Int[Array, " P"], count: int, width: float
) -> Int[Array, "C 2"]:
    """Draw ``count`` parent pairs (population indices) by Gaussian rank selection."""
    probs = gaussian_rank_weights(order.shape[0], width)
    ranks = jax.random.choice(key, order.shape[0], shape=(count, 2), p=probs)
    return order[ranks]


def crossover(key: Key, parent_a: Array, parent_b: Array, rate: float) -> Array:
    """With probability ``rate``, a blend crossover: each gene a uniform random point
    between the parents' genes; otherwise a copy of ``parent_a``."""
    key_do, key_mix = jax.random.split(key)
    mix = jax.random.uniform(key_mix, parent_a.shape, dtype=parent_a.dtype)
    child = parent_a + mix * (parent_b - parent_a)
    return jnp.where(jax.random.uniform(key_do) < rate, child, parent_a)


def mutate(key: Key, child: Array, scale: Array, lower: Array, upper: Array) -> Array:
    """Gaussian mutation with per-gene standard deviation ``scale``, clipped to bounds."""
    noise = jax.random.normal(key, child.shape, dtype=child.dtype)
    return jnp.clip(child + scale * noise, lower, upper)


def uniform_member(key: Key, lower: Array, upper: Array) -> Array:
    """A uniformly random member of the whole box ``[lower, upper]``."""
    return lower + (upper - lower) * jax.random.uniform(key, lower.shape, dtype=lower.dtype)
