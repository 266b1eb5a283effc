"""GA operators and one population on hand-built data (issue 3, Tests)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from terralearn.learn import Population, inverse_model
from terralearn.learn import operators as ops
from terralearn.learn.population import PopulationState


def test_selection_favours_rank():
    order = jnp.array([5, 2, 7, 0, 1, 3, 4, 6])  # population indices, fittest first
    pairs = ops.select_parents(jax.random.key(0), order, 20000, width=1.0)
    counts = np.bincount(np.asarray(pairs).ravel(), minlength=8)
    by_rank = counts[np.asarray(order)]
    assert np.all(np.diff(by_rank[:4]) < 0)  # strictly fewer picks down the ranking
    expected = np.asarray(ops.gaussian_rank_weights(8, 1.0)) * 40000
    np.testing.assert_allclose(by_rank[:3], expected[:3], rtol=0.05)


def test_nan_fitness_never_ranks_first():
    fitness = jnp.array([jnp.nan, 3.0, jnp.inf, 1.0])
    assert int(ops.rank(fitness)[0]) == 3
    pop = Population(lower=jnp.zeros(2), upper=jnp.ones(2), size=4, elite=1)
    state = pop.init(jax.random.key(0))
    told = pop.tell(state, jnp.array([jnp.nan, jnp.nan, jnp.nan, 2.0]))
    np.testing.assert_array_equal(np.asarray(told.best), np.asarray(state.members[3]))
    assert float(told.best_fitness) == 2.0


def test_elitism_keeps_the_top_members_unchanged():
    pop = Population(lower=jnp.zeros(3), upper=jnp.full(3, 10.0), size=8, elite=3, injected=1)
    state = pop.init(jax.random.key(1))
    fitness = jnp.array([5.0, 0.1, 7.0, 0.3, 9.0, 0.2, 8.0, 6.0])
    state = pop.tell(state, fitness)
    injected = jnp.array([[1.0, 2.0, 3.0]])
    nxt = pop.ask(jax.random.key(2), state, injected)
    top = np.asarray(state.members)[[1, 5, 3]]
    np.testing.assert_array_equal(np.asarray(nxt.members[:3]), top)
    np.testing.assert_array_equal(np.asarray(nxt.members[-1]), [1.0, 2.0, 3.0])
    assert nxt.members.shape == (8, 3)


def test_crossover_and_mutation_respect_bounds():
    lower, upper = jnp.array([0.0, -1.0]), jnp.array([1.0, 5.0])
    keys = jax.random.split(jax.random.key(3), 2000)
    a = jax.vmap(ops.uniform_member, (0, None, None))(keys, lower, upper)
    b = jax.vmap(ops.uniform_member, (0, None, None))(keys[::-1], lower, upper)
    child = jax.vmap(ops.crossover, (0, 0, 0, None))(keys, a, b, 1.0)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    assert np.all((np.asarray(child) >= lo - 1e-6) & (np.asarray(child) <= hi + 1e-6))
    mutated = jax.vmap(ops.mutate, (0, 0, None, None, None))(
        keys, child, jnp.array([3.0, 3.0]), lower, upper
    )
    m = np.asarray(mutated)
    assert np.all((m >= np.asarray(lower)) & (m <= np.asarray(upper)))
    assert np.std(m - np.asarray(child)) > 0.1  # it really mutated
    # crossover rate 0 copies the first parent
    same = jax.vmap(ops.crossover, (0, 0, 0, None))(keys, a, b, 0.0)
    np.testing.assert_array_equal(np.asarray(same), np.asarray(a))


def test_inverse_model_recovers_a_known_linear_policy():
    rng = np.random.default_rng(0)
    K = np.array([[1.2, -0.3, 0.5], [0.1, 7.0, 3.8]])
    X = np.column_stack([rng.normal(0, 0.3, 20), rng.normal(0, 0.1, 20), np.full(20, 0.52)])
    A = X @ K.T
    valid = np.ones(20, bool)
    valid[:3] = False  # rows not yet observed are ignored
    A[:3] = 99.0
    K_hat = np.asarray(inverse_model(jnp.asarray(X), jnp.asarray(A), jnp.asarray(valid)))
    np.testing.assert_allclose(K_hat, K, atol=1e-3)


def test_mutation_scales_with_the_elite_spread():
    """A child is its crossed parent plus ``mutation_scale * spread(elite) * z``: for the
    same key the step from the parent grows linearly with the scale (the bounds far away),
    and its size per gene matches the elite's spread."""
    lower, upper = jnp.full(2, -1e3), jnp.full(2, 1e3)
    members = jnp.array([[0.0, 0.0], [1.0, 4.0], [-1.0, -4.0]] + [[50.0, 50.0]] * 397)
    fitness = jnp.arange(400.0)  # the three at the top are the elite
    children = {}
    for scale in (1.0, 2.0, 3.0):
        pop = Population(lower=lower, upper=upper, size=400, elite=3, mutation_scale=scale)
        state = pop.tell(PopulationState(members, fitness, members[0], fitness[0], 0.0), fitness)
        children[scale] = np.asarray(pop.ask(jax.random.key(5), state, jnp.zeros((1, 2))).members)
    step = children[2.0] - children[1.0]
    np.testing.assert_allclose(children[3.0] - children[2.0], step, rtol=1e-4, atol=1e-3)
    spread = np.std(np.asarray(members[:3]), axis=0)  # [0.816, 3.27]
    child_steps = step[3:-1]  # the 396 children: mutation noise times the spread
    np.testing.assert_allclose(np.std(child_steps, axis=0), spread, rtol=0.12)


def test_success_rule_moves_the_step_factor_by_the_known_amounts():
    """One-fifth rule with damping 2: ``log factor += (p - 1/5) / (4/5 * 2)``, clipped below
    at 0; no change after init (no children yet) nor with the rule off."""
    pop = Population(lower=jnp.zeros(1), upper=jnp.ones(1), size=8, elite=3, step_adaptation=2.0)
    members = jnp.linspace(0.0, 1.0, 8)[:, None]
    # after an ask: survivors [0:3] (finite old fitness), children [3:7], injected [7]
    asked = PopulationState(
        members, jnp.array([1.0, 2.0, 3.0] + [jnp.inf] * 5), members[0], 1.0, 0.0
    )

    def after(children_fitness, state=asked, population=pop):
        fitness = jnp.array([1.0, 2.0, 3.0, *children_fitness, 9.0])
        return float(population.tell(state, fitness).log_step)

    np.testing.assert_allclose(after([0.5, 0.5, 0.5, 0.5]), 0.8 / 1.6)  # all beat the best
    np.testing.assert_allclose(after([0.5, 5.0, 5.0, 5.0]), 0.05 / 1.6)  # one in four
    assert after([5.0] * 4) == 0.0  # none: would shrink, held at factor 1
    grown = eqx.tree_at(lambda s: s.log_step, asked, jnp.asarray(1.0))
    np.testing.assert_allclose(after([5.0] * 4, grown), 1.0 - 0.2 / 1.6)
    initial = pop.init(jax.random.key(0))
    assert float(pop.tell(initial, jnp.arange(8.0)).log_step) == 0.0
    off = Population(lower=jnp.zeros(1), upper=jnp.ones(1), size=8, elite=3)
    assert after([0.5] * 4, population=off) == 0.0


def test_success_rule_walks_down_a_long_slope_where_the_plain_ga_stalls():
    """On ``f(x) = sum(x)`` from a tight cluster far up the slope (the stall of the
    identification benchmark, ``docs/learner.md`` section 7), the plain GA's elite contract
    faster than they descend; with the success rule the factor grows and the best reaches
    the bottom of the box."""
    lower, upper = jnp.zeros(2), jnp.full(2, 1000.0)
    start = 900.0 + jax.random.uniform(jax.random.key(1), (8, 2))
    bests = {}
    for damping in (0.0, 2.0):
        pop = Population(lower=lower, upper=upper, size=8, elite=3, step_adaptation=damping)
        state = PopulationState(start, jnp.full((8,), jnp.inf), start[0], jnp.inf, 0.0)

        @jax.jit
        def generation(state, key, pop=pop):
            state = pop.tell(state, jnp.sum(state.members, axis=1))
            return pop.ask(key, state, state.best[None])  # no random jumps

        for key in jax.random.split(jax.random.key(2), 60):
            state = generation(state, key)
        bests[damping] = float(jnp.min(jnp.sum(state.members, axis=1)))
    assert bests[0.0] > 1700.0  # stalled near the start (1800)
    assert bests[2.0] < 10.0
