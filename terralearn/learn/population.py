"""One GA population with an evosax-style ``init / ask / tell`` (Section III.B).

Both populations of the learner, dynamics and control, are this same object with
different bounds and different injected members: the caller passes the ``C_n`` new
members to :meth:`Population.ask` (uniform random for dynamics, the least-squares
inverse model for control), so there is one signature for both roles.

A generation: rank the evaluated population; the top ``C_f`` survive unchanged; the
``size - C_f - C_n`` children come from Gaussian-rank-selected parent pairs by blend
crossover (rate ``C_r``) and are all mutated; ``C_n`` injected members complete it.

The mutation's standard deviation follows the elite's spread per gene, times
``mutation_scale``, times an optional step factor adapted by Rechenberg's one-fifth success
rule (``step_adaptation``; ``docs/learner.md`` section 7): where a generation's children
keep beating the elite, the population is walking down a slope faster than its shrinking
spread lets it, and the factor grows.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .._types import Key
from . import operators


class PopulationState(eqx.Module):
    """Members ``(size, dim)``, their last fitness ``(size,)``, the best so far in the
    current generation, and the log of the mutation's step factor (0 without
    ``Population.step_adaptation``)."""

    members: Float[Array, "P D"]
    fitness: Float[Array, " P"]
    best: Float[Array, " D"]
    best_fitness: Float[Array, ""]
    log_step: Float[Array, ""]


class Population(eqx.Module):
    """GA settings (Table 2 defaults).

    Attributes
    ----------
    lower, upper : chromosome bounds ``(dim,)``.
    size : population size (static; Table 2: 8).
    elite : ``C_f``, members that survive unchanged (static; Table 2: 3).
    injected : ``C_n``, new members per generation (static; Table 2: 1).
    crossover_rate : ``C_r`` (Table 2: 0.67).
    selection_width : width of the Gaussian over ranks (1: the paper's standard Gaussian).
    mutation_scale : mutation standard deviation as a fraction of the spread of the
        elite, per gene (adapts as the population converges).
    mutation_floor : the smallest mutation standard deviation, as a fraction of the
        bound range (keeps the search alive when the elite coincide).
    step_adaptation : damping ``d`` of the one-fifth success rule on the mutation's step
        factor; 0 (the default) turns it off. After each evaluation of a generation that
        :meth:`ask` made, with ``p`` the share of its children fitter than the best
        survivor, ``log factor += (p - 1/5) / (4/5 d)``, clipped to
        ``[0, log max_step_factor]``: the factor never goes below 1, so a converged
        population mutates as it would without the rule.
    max_step_factor : the largest step factor.
    """

    lower: Float[Array, " D"]
    upper: Float[Array, " D"]
    size: int = eqx.field(static=True, default=8)
    elite: int = eqx.field(static=True, default=3)
    injected: int = eqx.field(static=True, default=1)
    crossover_rate: float = 0.67
    selection_width: float = 1.0
    mutation_scale: float = 1.0
    mutation_floor: float = 1e-4
    step_adaptation: float = 0.0
    max_step_factor: float = 20.0

    def __check_init__(self):
        if self.elite < 1 or self.elite + self.injected >= self.size:
            raise ValueError("population: need 1 <= elite and elite + injected < size")

    @property
    def children(self) -> int:
        return self.size - self.elite - self.injected

    def init(self, key: Key) -> PopulationState:
        """Uniformly random members; fitness unknown (+inf)."""
        keys = jax.random.split(key, self.size)
        members = jax.vmap(operators.uniform_member, (0, None, None))(keys, self.lower, self.upper)
        return PopulationState(
            members=members,
            fitness=jnp.full((self.size,), jnp.inf),
            best=members[0],
            best_fitness=jnp.asarray(jnp.inf),
            log_step=jnp.zeros((), members.dtype),
        )

    def tell(self, state: PopulationState, fitness: Float[Array, " P"]) -> PopulationState:
        """Record the fitness of the current members (NaN -> +inf) and the best, and adapt
        the step factor on the children's success (``step_adaptation``)."""
        fitness = operators.sanitize_fitness(fitness)
        i = jnp.argmin(fitness)
        # members from ask are [survivors, children, injected]; ask leaves the survivors'
        # old (finite) fitness, init leaves +inf: only a generation of children counts.
        # Branch-free, so the damping may be traced (a sweep over it is a vmap).
        success = jnp.mean(
            fitness[self.elite : self.elite + self.children] < jnp.min(fitness[: self.elite])
        )
        target = 0.2
        damping = jnp.asarray(self.step_adaptation)
        on = damping > 0
        updated = state.log_step + (success - target) / (
            (1.0 - target) * jnp.where(on, damping, 1.0)
        )
        updated = jnp.clip(updated, 0.0, jnp.log(self.max_step_factor))
        log_step = jnp.where(on & jnp.isfinite(state.fitness[0]), updated, state.log_step)
        return PopulationState(
            members=state.members,
            fitness=fitness,
            best=state.members[i],
            best_fitness=fitness[i],
            log_step=log_step.astype(state.members.dtype),
        )

    def ask(
        self, key: Key, state: PopulationState, injected: Float[Array, "N D"]
    ) -> PopulationState:
        """The next generation from the evaluated ``state``; ``injected`` are the ``C_n``
        new members. The returned fitness is that of the parents' ranking (survivors keep
        theirs, others +inf) until the next :meth:`tell`."""
        order = operators.rank(state.fitness)
        elite = state.members[order[: self.elite]]
        key_select, key_cross, key_mutate = jax.random.split(key, 3)
        pairs = operators.select_parents(key_select, order, self.children, self.selection_width)
        cross_keys = jax.random.split(key_cross, self.children)
        children = jax.vmap(operators.crossover, (0, 0, 0, None))(
            cross_keys, state.members[pairs[:, 0]], state.members[pairs[:, 1]], self.crossover_rate
        )
        spread = jnp.std(elite, axis=0)
        scale = jnp.maximum(
            self.mutation_scale * jnp.exp(state.log_step) * spread,
            self.mutation_floor * (self.upper - self.lower),
        )
        mutate_keys = jax.random.split(key_mutate, self.children)
        children = jax.vmap(operators.mutate, (0, 0, None, None, None))(
            mutate_keys, children, scale, self.lower, self.upper
        )
        injected = jnp.clip(injected, self.lower, self.upper)
        members = jnp.concatenate([elite, children, injected], axis=0)
        fitness = jnp.concatenate(
            [state.fitness[order[: self.elite]], jnp.full((self.size - self.elite,), jnp.inf)]
        )
        return PopulationState(
            members=members,
            fitness=fitness,
            best=state.best,
            best_fitness=state.best_fitness,
            log_step=state.log_step,
        )
