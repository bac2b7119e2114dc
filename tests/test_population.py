"""Behaviour of ranking, tournaments, crossover, mutation and one generation of evolution."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from cerl_jax import population as P
from cerl_jax.config import CERLConfig

SETTINGS = settings(max_examples=15, deadline=None)
SHAPES = {"Dense_0": {"kernel": (4, 8), "bias": (8,)}, "LayerNorm_0": {"scale": (8,), "bias": (8,)},
          "Dense_1": {"kernel": (8, 3), "bias": (3,)}}
DEFAULT = CERLConfig()  # k = 10, e = 2

crossover = jax.jit(P.single_point_crossover)
mutate = jax.jit(P.mutate, static_argnums=2)
apply_mutations = jax.jit(P.apply_mutations, static_argnums=2)
draw_mutations = jax.jit(P.draw_mutations, static_argnums=(1, 2))
tournament_select = jax.jit(P.tournament_select, static_argnums=(2, 3))
evolve = jax.jit(P.evolve, static_argnums=3)
plan_generation = jax.jit(P.plan_generation, static_argnums=2)
breed = jax.jit(P.breed, static_argnums=4)


def actor(seed, lead=()):
    """A tiny MLP-like param pytree with distinct random entries (leading axes `lead`)."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda shape: jnp.asarray(rng.normal(size=lead + shape), jnp.float32), SHAPES,
                        is_leaf=lambda x: isinstance(x, tuple))


def population(seed=0, k=10):
    fitness = np.random.default_rng(seed + 1).permutation(k).astype(np.float32)
    return actor(seed, (k,)), jnp.asarray(fitness)


def member(pop, i):
    return jax.tree.map(lambda leaf: np.asarray(leaf)[i], pop)


def same(a, b):
    return jax.tree.structure(a) == jax.tree.structure(b) and all(
        np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


# ---- rank and tournament ----

@SETTINGS
@given(st.sampled_from([1, 2, 12]).flatmap(lambda n: st.lists(st.integers(-5, 5), min_size=n, max_size=n)))
def test_rank_is_descending_and_stable(values):
    order = np.asarray(P.rank(jnp.asarray(values, jnp.float32)))
    assert order.dtype == np.int32
    np.testing.assert_array_equal(order, sorted(range(len(values)), key=lambda i: (-values[i], i)))


def test_rank_puts_nan_last():  # a diverged actor counts as the worst
    np.testing.assert_array_equal(P.rank(jnp.array([1.0, jnp.nan, 3.0])), [2, 0, 1])


def selected_ranks(tournament_size, k=10, num=5000):
    fitness = jnp.asarray(np.random.default_rng(7).permutation(k), jnp.float32)
    winners = tournament_select(jax.random.key(0), fitness, num, tournament_size)
    assert winners.shape == (num,) and winners.dtype == jnp.int32
    return np.asarray(jnp.argsort(P.rank(fitness))[winners])  # 0 = best


def test_tournament_favours_fitter_members():
    ranks = selected_ranks(3)
    expected = sum(((10 - r) / 10) ** 3 for r in range(1, 10))  # E[rank] = sum_r P(rank >= r) = 2.025
    assert abs(ranks.mean() - expected) < 0.15  # uniform choice would give 4.5


def test_tournament_of_one_is_uniform():
    counts = np.bincount(selected_ranks(1), minlength=10)
    assert np.all(np.abs(counts - 500) < 110)  # about 5 standard deviations


def test_large_tournament_picks_the_best():
    assert np.mean(selected_ranks(100) == 0) > 0.99
    with pytest.raises(ValueError, match="tournament_size must be >= 1, got 0"):
        P.tournament_select(jax.random.PRNGKey(0), jnp.arange(5.0), 3, 0)


# ---- crossover ----

def cut_of(child, a, b):
    """Asserts the prefix-from-a / suffix-from-b structure along the last axis and returns the cut."""
    child, a, b = np.asarray(child), np.asarray(a), np.asarray(b)
    from_a = np.all((child == a).reshape(-1, child.shape[-1]), axis=0)
    from_b = np.all((child == b).reshape(-1, child.shape[-1]), axis=0)
    assert np.all(from_a | from_b)
    cut = child.shape[-1] if from_a.all() else int(np.argmin(from_a))
    assert from_a[:cut].all() and from_b[cut:].all()
    return cut


@SETTINGS
@given(st.integers(0, 2**31 - 1))
def test_crossover_is_single_point_with_both_parents(seed):
    a, b = actor(1), actor(2)
    child = crossover(jax.random.key(seed), a, b)
    for c, x, y in zip(jax.tree.leaves(child), jax.tree.leaves(a), jax.tree.leaves(b)):
        assert 1 <= cut_of(c, x, y) <= c.shape[-1] - 1


def test_crossover_cut_is_uniform_and_independent_per_leaf():
    a = {"w": jnp.zeros((2, 5)), "v": jnp.zeros(5), "one": jnp.zeros(1)}
    b = {"w": jnp.ones((2, 5)), "v": jnp.ones(5), "one": jnp.ones(1)}
    children = jax.jit(jax.vmap(P.single_point_crossover, in_axes=(0, None, None)))(
        jax.random.split(jax.random.key(0), 4000), a, b)
    children = jax.device_get(children)
    cut_w, cut_v = 5 - children["w"][:, 0].sum(-1), 5 - children["v"].sum(-1)
    assert np.all(children["w"][:, 0] == children["w"][:, 1])  # a kernel is split by output units
    np.testing.assert_allclose(np.bincount(cut_w.astype(int), minlength=5)[1:] / 4000, 0.25, atol=0.04)
    assert np.mean(cut_w == cut_v) < 0.4  # independent cuts agree about 1/4 of the time
    assert np.all(children["one"] == 0)  # a single unit comes from parent_a


# ---- mutation ----

def sequential_mutation(matrix, draws, config):
    """Algorithm 4's loop, draw by draw, in numpy."""
    flat = np.array(matrix, np.float64).reshape(-1)
    for index, kind, noise, value in zip(*(np.asarray(d) for d in draws)):
        if kind == P.RESET:
            flat[index] = value
            continue
        std = config.mut_strength * (config.super_mut_factor if kind == P.SUPER else 1.0)
        flat[index] *= 1 + std * noise if config.mutation_rule == "relative" else std * noise
    return flat.reshape(np.shape(matrix))


@SETTINGS
@given(st.integers(0, 2**31 - 1), st.sampled_from(["relative", "literal"]), st.sampled_from([1, 7, 40]))
def test_vectorised_mutation_equals_sequential_loop_with_duplicates(seed, rule, num):
    config = CERLConfig(mutation_rule=rule)
    rng = np.random.default_rng(seed)
    matrix = rng.normal(size=(2, 3)).astype(np.float32)
    draws = P.MutationDraws(index=jnp.asarray(rng.integers(0, 6, num), jnp.int32),  # 6 entries: many repeats
                            kind=jnp.asarray(rng.integers(0, 3, num), jnp.int32),
                            noise=jnp.asarray(rng.normal(size=num), jnp.float32),
                            reset_value=jnp.asarray(rng.normal(size=num), jnp.float32))
    result = apply_mutations(jnp.asarray(matrix), draws, config)
    np.testing.assert_allclose(result, sequential_mutation(matrix, draws, config), rtol=1e-4, atol=1e-6)


def test_mutate_applies_its_draws_to_each_matrix_and_leaves_vectors_untouched():
    params = actor(3)
    key = jax.random.key(4)
    new = jax.device_get(mutate(key, params, DEFAULT))
    kernels = ["Dense_0", "Dense_1"]  # flattening order of the 2-D leaves
    draws = draw_mutations(key, tuple(params[name]["kernel"].size for name in kernels), DEFAULT)
    for name, matrix_draws in zip(kernels, draws):
        np.testing.assert_allclose(new[name]["kernel"], sequential_mutation(params[name]["kernel"], matrix_draws,
                                                                            DEFAULT), rtol=1e-5, atol=1e-6)
        assert same(new[name]["bias"], params[name]["bias"])
    assert same(new["LayerNorm_0"], params["LayerNorm_0"])


def test_large_matrix_draw_counts_frequencies_coverage_and_exact_replay():
    config = CERLConfig(super_mut_prob=0.2, reset_mut_prob=0.3)
    draws, small = draw_mutations(jax.random.key(0), (400 * 300, 9), config)
    assert draws.index.shape == (12000,) and small.index.shape == (0,)  # floor(0.1 * 9) = 0
    index, kind = np.asarray(draws.index), np.asarray(draws.kind)
    assert 0 <= index.min() and index.max() < 400 * 300
    assert abs(np.mean(kind == P.SUPER) - 0.2) < 0.015
    assert abs(np.mean(kind == P.RESET) - 0.8 * 0.3) < 0.015  # the elif: a second draw after no super-mutation
    assert abs(index.mean() - 60000) < 1500 and len(np.unique(index)) < 11500  # uniform, many drawn twice
    for normal in (np.asarray(draws.noise), np.asarray(draws.reset_value)):
        assert abs(normal.mean()) < 0.04 and abs(normal.std() - 1) < 0.04
    matrix = np.random.default_rng(0).normal(size=(400, 300)).astype(np.float32)
    new = np.asarray(apply_mutations(jnp.asarray(matrix), draws, config))
    np.testing.assert_allclose(new, sequential_mutation(matrix, draws, config), rtol=1e-4, atol=1e-6)
    assert np.all(np.isfinite(new))
    assert abs(np.mean(new != matrix) - (1 - np.exp(-0.1))) < 0.005  # mut_frac draws with replacement
    assert P.num_mutation_draws(100, 0.29) == 29


def test_every_uint32_gives_a_finite_draw_inside_the_open_interval():
    # The top 24-bit value's midpoint rounds to 1.0 in float32; as an N(0,1) draw it was +inf, once in 2**24
    # draws (about once per 90 Humanoid generations), and its mutation set a weight to +-finfo.max.
    edges = jnp.asarray(np.r_[np.arange(512), 2**32 - 1 - np.arange(512)].astype(np.uint32))
    unit = np.asarray(P._unit_interval(edges))
    assert np.all((unit > 0) & (unit < 1)) and unit.max() == np.float32(1 - 2.0**-24)
    normal = np.asarray(P._standard_normal(edges, jnp.float32))
    assert np.all(np.isfinite(normal)) and 5 < normal.max() < 6 and -6 < normal.min() < -5
    middle = jnp.asarray(np.random.default_rng(0).integers(0, 2**32 - 256, 4096, dtype=np.uint32))
    np.testing.assert_array_equal(P._unit_interval(middle), ((middle >> 8).astype(np.float32) + 0.5) * 2.0**-24)
    # A draw that hit it (Humanoid-sized matrix, super-mutation): the weight stays within a few hundred times itself.
    draws = P.MutationDraws(index=jnp.array([5]), kind=jnp.array([P.SUPER]),
                            noise=P._standard_normal(jnp.array([2**32 - 1], jnp.uint32), jnp.float32),
                            reset_value=jnp.zeros(1))
    assert 1 < float(apply_mutations(jnp.ones((400, 300)), draws, DEFAULT).max()) < 100


def test_mutation_weight_limit_clips_as_the_original_code_or_keeps_only_finite_values():
    matrix = jnp.array([[1e6, -1e6, 2.0]])
    draws = P.MutationDraws(index=jnp.array([0, 1, 2]), kind=jnp.array([P.SUPER, P.SUPER, P.NORMAL]),
                            noise=jnp.array([5.0, 1e33, 1.0]), reset_value=jnp.zeros(3))
    original = apply_mutations(matrix, draws, CERLConfig(mutation_weight_limit=1e7))
    np.testing.assert_allclose(original, [[1e7, -1e7, 2.2]], rtol=1e-6)  # 5.1e7 and -1e40 clipped
    finite = apply_mutations(matrix, draws, DEFAULT)
    np.testing.assert_allclose(finite, [[5.1e7, -np.finfo(np.float32).max, 2.2]], rtol=1e-6)
    with pytest.raises(ValueError, match="mutation_weight_limit=-1.0 is invalid"):
        CERLConfig(mutation_weight_limit=-1.0)


def test_mutation_rules_scale_as_specified():
    matrix = jnp.array([[2.0, -3.0, 5.0]])
    draws = P.MutationDraws(index=jnp.array([0, 1, 2]), kind=jnp.array([P.NORMAL, P.SUPER, P.RESET]),
                            noise=jnp.array([0.5, 0.5, 0.5]), reset_value=jnp.array([9.0, 9.0, 0.25]))
    relative = apply_mutations(matrix, draws, CERLConfig(mutation_rule="relative"))
    literal = apply_mutations(matrix, draws, CERLConfig(mutation_rule="literal"))
    np.testing.assert_allclose(relative, [[2.0 * 1.05, -3.0 * 6.0, 0.25]], rtol=1e-6)  # w (1 + s z), s = 0.1 or 10
    np.testing.assert_allclose(literal, [[2.0 * 0.05, -3.0 * 5.0, 0.25]], rtol=1e-6)  # w * s z


def test_later_reset_discards_earlier_factors_and_earlier_reset_keeps_later_ones():
    draws = P.MutationDraws(index=jnp.array([0, 0, 1, 1]), kind=jnp.array([P.NORMAL, P.RESET, P.RESET, P.NORMAL]),
                            noise=jnp.array([1.0, 0.0, 0.0, 1.0]), reset_value=jnp.array([0.0, 7.0, 4.0, 0.0]))
    result = apply_mutations(jnp.array([[3.0, 3.0]]), draws, DEFAULT)
    np.testing.assert_allclose(result, [[7.0, 4.0 * 1.1]], rtol=1e-6)


# ---- evolve ----

def test_elites_survive_unchanged_in_rank_order():
    pop, fitness = population()
    new, inherited = jax.device_get(evolve(jax.random.key(5), pop, fitness, DEFAULT))
    best = np.argsort(-np.asarray(fitness))
    for slot, idx in enumerate(best[:2]):
        assert same(member(new, slot), member(pop, int(idx)))
    np.testing.assert_array_equal(inherited[:2], np.asarray(fitness)[best[:2]])
    assert set(inherited[2:]) <= set(np.asarray(fitness))
    assert jax.tree.map(np.shape, new) == jax.tree.map(jnp.shape, pop)


def is_crossover_of(child, a, b):
    try:
        for c, x, y in zip(jax.tree.leaves(child), jax.tree.leaves(a), jax.tree.leaves(b)):
            cut_of(c, x, y)
    except AssertionError:
        return False
    return True


def test_without_mutation_offspring_are_copies_or_elite_crossovers_of_the_member_they_inherit_from():
    pop, fitness = population()
    config = DEFAULT.replace(mut_prob=0.0)
    by_fitness = {float(f): i for i, f in enumerate(np.asarray(fitness))}  # fitness values are distinct
    elites = [member(pop, int(i)) for i in np.argsort(-np.asarray(fitness))[:2]]
    copies = 0
    for seed in range(5):
        new, inherited = jax.device_get(evolve(jax.random.key(seed), pop, fitness, config))
        for slot in range(2, 10):
            child, parent = member(new, slot), member(pop, by_fitness[float(inherited[slot])])
            copies += same(child, parent)
            assert same(child, parent) or any(is_crossover_of(child, elite, parent) for elite in elites)
    assert copies >= 5 * 4  # about 6 of 8 slots hold distinct tournament winners


def test_plan_reads_s_as_a_set_and_mutates_with_mut_prob():
    _, fitness = population()
    crossovers, mutated = 0, []
    for seed in range(40):
        plan = jax.device_get(plan_generation(jax.random.key(seed), fitness, DEFAULT))
        parent, cross = plan.parent, plan.is_crossover
        winners = parent[~cross]
        assert len(set(winners)) == len(winners) and not cross[0]  # first occurrences are kept, repeats replaced
        assert set(parent[cross]) <= set(winners)  # a child's S parent is a distinct winner
        assert set(plan.elite_partner) <= set(plan.elites)
        np.testing.assert_array_equal(plan.elites, np.argsort(-np.asarray(fitness))[:2])
        crossovers += cross.sum()
        mutated += list(plan.mutate)
    assert crossovers > 40  # 8 size-3 tournaments of 10 repeat winners often
    assert abs(np.mean(mutated) - DEFAULT.mut_prob) < 0.06  # 320 slots


def make_plan(fitness, parent, is_crossover=None, mutate_mask=None, elite_partner=None):
    parent = jnp.asarray(parent, jnp.int32)
    false = jnp.zeros(parent.shape, bool)
    return P.BreedingPlan(
        elites=P.rank(fitness)[:2], parent=parent,
        is_crossover=false if is_crossover is None else jnp.asarray(is_crossover),
        elite_partner=P.rank(fitness)[jnp.zeros(parent.shape, int)] if elite_partner is None else elite_partner,
        mutate=false if mutate_mask is None else jnp.asarray(mutate_mask))


def test_distinct_winners_without_mutation_are_exact_copies():
    pop, fitness = population()
    parent = [3, 0, 7, 1, 9, 2, 8, 5]
    new, inherited = jax.device_get(breed(jax.random.key(0), pop, fitness, make_plan(fitness, parent), DEFAULT))
    for slot, idx in enumerate(parent):
        assert same(member(new, slot + 2), member(pop, idx))
    np.testing.assert_array_equal(inherited[2:], np.asarray(fitness)[parent])


def test_crossover_slots_combine_their_elite_and_s_parent_without_mutation():
    pop, fitness = population()
    for seed in range(5):
        plan = plan_generation(jax.random.key(seed), fitness, DEFAULT)._replace(mutate=jnp.zeros(8, bool))
        new, inherited = jax.device_get(breed(jax.random.key(seed), pop, fitness, plan, DEFAULT))
        plan = jax.device_get(plan)
        np.testing.assert_array_equal(inherited[2:], np.asarray(fitness)[plan.parent])
        for slot in range(8):
            child, parent = member(new, slot + 2), member(pop, int(plan.parent[slot]))
            if not plan.is_crossover[slot]:
                assert same(child, parent)
                continue
            elite = member(pop, int(plan.elite_partner[slot]))
            for c, x, y in zip(jax.tree.leaves(child), jax.tree.leaves(elite), jax.tree.leaves(parent)):
                cut_of(c, x, y)


def test_only_planned_slots_are_mutated_and_elites_never():
    pop, fitness = population()
    mask = np.array([True, False] * 4)
    plan = make_plan(fitness, [3, 0, 7, 1, 9, 2, 8, 5], mutate_mask=mask)
    new, _ = jax.device_get(breed(jax.random.key(1), pop, fitness, plan, DEFAULT))
    for slot in range(8):
        copied = same(member(new, slot + 2), member(pop, int(plan.parent[slot])))
        assert copied != mask[slot]
    assert all(same(member(new, s), member(pop, int(plan.elites[s]))) for s in range(2))


def test_evolve_rejects_a_population_of_the_wrong_size():
    pop, fitness = population(k=6)
    with pytest.raises(ValueError):
        P.evolve(jax.random.key(0), pop, fitness, DEFAULT)


def test_everything_vmaps_over_seeds_like_separate_calls():
    pop, fitness = population()
    a, b = actor(1), actor(2)
    keys = jax.random.split(jax.random.key(9), 2)
    cases = [  # (batched function of keys, the same jitted function for one key)
        (lambda ks: jax.vmap(P.evolve, (0, None, None, None))(ks, pop, fitness, DEFAULT),
         lambda k: evolve(k, pop, fitness, DEFAULT)),
        (lambda ks: jax.vmap(P.mutate, (0, None, None))(ks, a, DEFAULT), lambda k: mutate(k, a, DEFAULT)),
        (jax.vmap(functools.partial(P.single_point_crossover, parent_a=a, parent_b=b)), lambda k: crossover(k, a, b)),
        (jax.vmap(functools.partial(P.tournament_select, fitness=fitness, num=4, tournament_size=3)),
         jax.jit(functools.partial(P.tournament_select, fitness=fitness, num=4, tournament_size=3))),
    ]
    for batched_fn, single_fn in cases:
        batched = jax.device_get(jax.jit(batched_fn)(keys))
        for i, key in enumerate(keys):
            single = jax.device_get(single_fn(key))
            jax.tree.map(lambda x, y: np.testing.assert_allclose(x[i], y, rtol=1e-6), batched, single)
