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
NO_MUTATION = CERLConfig(mut_prob=0.0, tournament_size=2)  # size-2 tournaments repeat winners often
HALF_MUTATION = NO_MUTATION.replace(mut_prob=0.5)
ALL_MUTATION = CERLConfig(mut_prob=1.0)

crossover = jax.jit(P.single_point_crossover)
mutate = jax.jit(P.mutate, static_argnums=2)
apply_mutations = jax.jit(P.apply_mutations, static_argnums=2)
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
@given(st.lists(st.integers(-5, 5), min_size=1, max_size=12))
def test_rank_is_descending_and_stable(values):
    order = np.asarray(P.rank(jnp.asarray(values, jnp.float32)))
    assert order.dtype == np.int32
    np.testing.assert_array_equal(order, sorted(range(len(values)), key=lambda i: (-values[i], i)))


def test_rank_puts_nan_last():
    np.testing.assert_array_equal(P.rank(jnp.array([1.0, jnp.nan, 3.0])), [2, 0, 1])


def selected_ranks(tournament_size, k=10, num=5000):
    fitness = jnp.asarray(np.random.default_rng(7).permutation(k), jnp.float32)
    winners = P.tournament_select(jax.random.key(0), fitness, num, tournament_size)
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


def test_mutate_equals_the_sequential_loop_on_its_own_draws():
    config = CERLConfig(mut_frac=0.8, super_mut_prob=0.3, reset_mut_prob=0.3)
    params = actor(3)
    key = jax.random.key(4)
    new = P.mutate(key, params, config)
    draws = P.draw_mutations(key, [params["Dense_0"]["kernel"].size, params["Dense_1"]["kernel"].size], config)
    for name, matrix_draws in zip(["Dense_0", "Dense_1"], draws):
        assert len(np.unique(np.asarray(matrix_draws.index))) < matrix_draws.index.size  # repeats occur
        np.testing.assert_allclose(new[name]["kernel"],
                                   sequential_mutation(params[name]["kernel"], matrix_draws, config),
                                   rtol=1e-4, atol=1e-6)


def test_mutation_draw_counts_and_kind_frequencies():
    config = CERLConfig(super_mut_prob=0.2, reset_mut_prob=0.3)
    draws, small = P.draw_mutations(jax.random.key(0), [400 * 300, 9], config)
    assert draws.index.shape == (12000,) and small.index.shape == (0,)
    assert 0 <= int(draws.index.min()) and int(draws.index.max()) < 400 * 300
    kind = np.asarray(draws.kind)
    assert abs(np.mean(kind == P.SUPER) - 0.2) < 0.015
    assert abs(np.mean(kind == P.RESET) - 0.8 * 0.3) < 0.015  # the elif: a second draw after no super-mutation
    assert P.num_mutation_draws(100, 0.29) == 29


def test_mutate_touches_about_mut_frac_of_each_matrix_and_no_vector():
    rng = np.random.default_rng(0)
    params = {"big": {"kernel": jnp.asarray(rng.normal(size=(400, 300)), jnp.float32), "bias": jnp.ones(300)},
              "LayerNorm_0": {"scale": jnp.ones(400), "bias": jnp.zeros(400)}}
    new = jax.device_get(mutate(jax.random.key(1), params, DEFAULT))
    changed = np.mean(new["big"]["kernel"] != np.asarray(params["big"]["kernel"]))
    assert abs(changed - (1 - np.exp(-DEFAULT.mut_frac))) < 0.005  # 12000 draws with replacement on 120000
    assert same(new["big"]["bias"], params["big"]["bias"]) and same(new["LayerNorm_0"], params["LayerNorm_0"])
    assert np.all(np.isfinite(new["big"]["kernel"]))


def test_mutation_rules_scale_as_specified():
    matrix = jnp.array([[2.0, -3.0, 5.0]])
    draws = P.MutationDraws(index=jnp.array([0, 1, 2]), kind=jnp.array([P.NORMAL, P.SUPER, P.RESET]),
                            noise=jnp.array([0.5, 0.5, 0.5]), reset_value=jnp.array([9.0, 9.0, 0.25]))
    relative = P.apply_mutations(matrix, draws, CERLConfig(mutation_rule="relative"))
    literal = P.apply_mutations(matrix, draws, CERLConfig(mutation_rule="literal"))
    np.testing.assert_allclose(relative, [[2.0 * 1.05, -3.0 * 6.0, 0.25]], rtol=1e-6)  # w (1 + s z), s = 0.1 or 10
    np.testing.assert_allclose(literal, [[2.0 * 0.05, -3.0 * 5.0, 0.25]], rtol=1e-6)  # w * s z


def test_later_reset_discards_earlier_factors_and_earlier_reset_keeps_later_ones():
    draws = P.MutationDraws(index=jnp.array([0, 0, 1, 1]), kind=jnp.array([P.NORMAL, P.RESET, P.RESET, P.NORMAL]),
                            noise=jnp.array([1.0, 0.0, 0.0, 1.0]), reset_value=jnp.array([0.0, 7.0, 4.0, 0.0]))
    result = P.apply_mutations(jnp.array([[3.0, 3.0]]), draws, DEFAULT)
    np.testing.assert_allclose(result, [[7.0, 4.0 * 1.1]], rtol=1e-6)


# ---- evolve ----

def test_elites_survive_unchanged_in_rank_order_and_all_others_change():
    pop, fitness = population()
    new, inherited = jax.device_get(evolve(jax.random.key(5), pop, fitness, ALL_MUTATION))
    best = np.argsort(-np.asarray(fitness))
    for slot, idx in enumerate(best[:2]):
        assert same(member(new, slot), member(pop, int(idx)))
    np.testing.assert_array_equal(inherited[:2], np.asarray(fitness)[best[:2]])
    assert not any(same(member(new, slot), member(pop, i)) for slot in range(2, 10) for i in range(10))
    assert set(inherited[2:]) <= set(np.asarray(fitness))
    assert jax.tree.map(np.shape, new) == jax.tree.map(jnp.shape, pop)


def test_plan_reads_s_as_a_set():
    _, fitness = population()
    for seed in range(20):
        plan = jax.device_get(plan_generation(jax.random.key(seed), fitness, NO_MUTATION))
        parent, cross = plan.parent, plan.is_crossover
        winners = parent[~cross]
        assert len(set(winners)) == len(winners) and not cross[0]  # first occurrences are kept, repeats replaced
        assert set(parent[cross]) <= set(winners)  # a child's S parent is a distinct winner
        assert set(plan.elite_partner) <= set(plan.elites)
        np.testing.assert_array_equal(plan.elites, np.argsort(-np.asarray(fitness))[:2])


def test_distinct_winners_without_mutation_are_exact_copies():
    pop, fitness = population()
    parent = jnp.array([3, 0, 7, 1, 9, 2, 8, 5], jnp.int32)
    plan = P.BreedingPlan(elites=P.rank(fitness)[:2], parent=parent, is_crossover=jnp.zeros(8, bool),
                          elite_partner=jnp.zeros(8, jnp.int32))
    new, inherited = jax.device_get(breed(jax.random.key(0), pop, fitness, plan, NO_MUTATION))
    for slot, idx in enumerate(np.asarray(parent)):
        assert same(member(new, slot + 2), member(pop, int(idx)))
    np.testing.assert_array_equal(inherited[2:], np.asarray(fitness)[parent])


def test_offspring_without_mutation_are_copies_or_crossovers_of_an_elite_and_their_s_parent():
    pop, fitness = population()
    crossovers = 0
    for seed in range(10):
        key = jax.random.key(seed)
        plan = plan_generation(key, fitness, NO_MUTATION)
        new, inherited = jax.device_get(breed(key, pop, fitness, plan, NO_MUTATION))
        plan = jax.device_get(plan)
        np.testing.assert_array_equal(inherited[2:], np.asarray(fitness)[plan.parent])
        for slot in range(8):
            child, parent = member(new, slot + 2), member(pop, int(plan.parent[slot]))
            if not plan.is_crossover[slot]:
                assert same(child, parent)
                continue
            crossovers += 1
            elite = member(pop, int(plan.elite_partner[slot]))
            for c, x, y in zip(jax.tree.leaves(child), jax.tree.leaves(elite), jax.tree.leaves(parent)):
                cut_of(c, x, y)
    assert crossovers > 0


def test_mutation_is_gated_by_mut_prob_and_spares_elites():
    pop, fitness = population()
    mutated = []
    for seed in range(40):
        plan = plan_generation(jax.random.key(seed), fitness, NO_MUTATION)._replace(is_crossover=jnp.zeros(8, bool))
        new, _ = jax.device_get(breed(jax.random.key(seed), pop, fitness, plan, HALF_MUTATION))
        plan = jax.device_get(plan)
        mutated += [not same(member(new, s + 2), member(pop, int(plan.parent[s]))) for s in range(8)]
        assert all(same(member(new, s), member(pop, int(plan.elites[s]))) for s in range(2))
    assert abs(np.mean(mutated) - 0.5) < 0.12  # 320 slots


def test_evolve_rejects_a_population_of_the_wrong_size():
    pop, fitness = population(k=6)
    with pytest.raises(ValueError):
        P.evolve(jax.random.key(0), pop, fitness, ALL_MUTATION)


def test_everything_vmaps_over_seeds_like_separate_calls():
    pop, fitness = population()
    a, b = actor(1), actor(2)
    keys = jax.random.split(jax.random.key(9), 2)
    cases = [  # (batched function of keys, the same jitted function for one key)
        (lambda ks: jax.vmap(P.evolve, (0, None, None, None))(ks, pop, fitness, ALL_MUTATION),
         lambda k: evolve(k, pop, fitness, ALL_MUTATION)),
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
