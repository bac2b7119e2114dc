"""Behaviour of the Lamarckian transfer of learner actors into the population."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from cerl_jax.migration import migrate

SHAPES = {"Dense_0": {"kernel": (4, 8), "bias": (8,)}, "LayerNorm_0": {"scale": (8,), "bias": (8,)}}
migrate_jit = jax.jit(migrate, static_argnums=3)


def stacked(seed, k):
    """k tiny MLP-like actors with distinct random entries, stacked on a leading axis."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda shape: jnp.asarray(rng.normal(size=(k,) + shape), jnp.float32), SHAPES,
                        is_leaf=lambda x: isinstance(x, tuple))


def member(tree, i):
    return jax.tree.map(lambda leaf: np.asarray(leaf)[i], tree)


def same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(0, 3), st.integers(1, 4))
def test_learners_replace_the_weakest_unprotected_members(seed, num_protected, q):
    k = 8
    rng = np.random.default_rng(seed)
    fitness = jnp.asarray(rng.integers(-3, 3, k), jnp.float32)  # ties included
    pop, learners = stacked(seed, k), stacked(seed + 1, q)
    new, replaced = jax.device_get(migrate_jit(pop, fitness, learners, num_protected))
    fitness = np.asarray(fitness)
    assert replaced.shape == (q,) and len(set(replaced)) == q
    assert np.all(replaced >= num_protected)
    kept = [i for i in range(num_protected, k) if i not in replaced]
    assert all(fitness[i] >= fitness[j] for i in kept for j in replaced)
    for j, slot in enumerate(replaced):
        assert same(member(new, int(slot)), member(learners, j))
    for i in range(k):
        if i not in replaced:
            assert same(member(new, i), member(pop, i))


def test_protected_slots_are_never_overwritten_even_when_weakest():
    fitness = jnp.array([-9.0, -8.0, 1.0, 5.0, 0.0, 3.0])
    pop, learners = stacked(0, 6), stacked(1, 2)
    new, replaced = migrate_jit(pop, fitness, learners, 2)
    np.testing.assert_array_equal(replaced, [4, 2])
    assert same(member(new, 0), member(pop, 0)) and same(member(new, 1), member(pop, 1))


def test_nan_fitness_counts_as_weakest():
    fitness = jnp.array([1.0, 2.0, jnp.nan, 0.5])
    _, replaced = migrate_jit(stacked(0, 4), fitness, stacked(1, 1), 1)
    np.testing.assert_array_equal(replaced, [2])


@pytest.mark.parametrize("num_protected, q", [(2, 5), (0, 7), (6, 1)])
def test_too_many_learners_raise(num_protected, q):
    with pytest.raises(ValueError):
        migrate(stacked(0, 6), jnp.zeros(6), stacked(1, q), num_protected)


def test_population_and_fitness_sizes_must_agree():
    with pytest.raises(ValueError):
        migrate(stacked(0, 6), jnp.zeros(5), stacked(1, 1), 0)
