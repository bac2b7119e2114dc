"""Evolution of a stacked actor population (Algorithms 2 and 4): ranking, tournaments, crossover, mutation."""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cerl_jax.config import CERLConfig

NORMAL, SUPER, RESET = 0, 1, 2  # kinds of a mutation draw


def _nan_as_worst(fitness):
    fitness = jnp.asarray(fitness)
    if jnp.issubdtype(fitness.dtype, jnp.inexact):
        return jnp.where(jnp.isnan(fitness), -jnp.inf, fitness)
    return fitness


def _stack(tree):
    return jax.tree.map(lambda leaf: leaf[None], tree)


def _unstack(tree):
    return jax.tree.map(lambda leaf: leaf[0], tree)


def _per_member(mask, leaf):
    return mask.reshape(mask.shape + (1,) * (leaf.ndim - 1))


def rank(fitness):
    """Algorithm 2's ranking: member indices best first (descending fitness, ties in index order, NaN worst)."""
    return jnp.argsort(-_nan_as_worst(fitness), stable=True).astype(jnp.int32)


def tournament_select(key, fitness, num: int, tournament_size: int):
    """`num` winners, each the fittest of `tournament_size` members drawn with replacement (the original used 3)."""
    fitness = _nan_as_worst(fitness)
    candidates = jax.random.randint(key, (num, tournament_size), 0, fitness.shape[0])
    best = jnp.argmax(fitness[candidates], axis=1)
    return jnp.take_along_axis(candidates, best[:, None], axis=1)[:, 0].astype(jnp.int32)


def crossover_stacked(key, parents_a, parents_b):
    """Single-point crossover of m stacked parent pairs at once (one batch of random cuts)."""
    leaves_a, treedef = jax.tree.flatten(parents_a)
    leaves_b = treedef.flatten_up_to(parents_b)
    num = leaves_a[0].shape[0]
    units = [a.shape[-1] if a.ndim > 1 else 1 for a in leaves_a]
    cuts = jax.random.randint(key, (num, len(units)), 1, np.maximum(units, 2))
    children = [a if n < 2 else jnp.where(jnp.arange(n) < _per_member(cuts[:, i], a), a, b)
                for i, (a, b, n) in enumerate(zip(leaves_a, leaves_b, units))]
    return jax.tree.unflatten(treedef, children)


def single_point_crossover(key, parent_a, parent_b):
    """Per leaf, output units before a cut in [1, n-1] of the last axis from `parent_a`, the rest from `parent_b`.
    The original code swapped random rows between parents; the paper specifies single-point crossover."""
    return _unstack(crossover_stacked(key, _stack(parent_a), _stack(parent_b)))


class MutationDraws(NamedTuple):
    """Random draws of Algorithm 4 for one matrix: flat entry, kind (NORMAL/SUPER/RESET), N(0,1) noise, reset value."""

    index: jax.Array
    kind: jax.Array
    noise: jax.Array
    reset_value: jax.Array


def num_mutation_draws(size: int, mut_frac: float) -> int:
    """floor(mut_frac * |M|), tolerant of float rounding (0.29 * 100 gives 29)."""
    return int(math.floor(mut_frac * size + 1e-9))


def _draw(key, bounds, config: CERLConfig, dtype) -> MutationDraws:
    total = len(bounds)
    k_index, k_uniform, k_normal = jax.random.split(key, 3)
    index = jax.random.randint(k_index, (total,), 0, np.asarray(bounds, np.int32))
    probs = np.array([[config.super_mut_prob], [config.reset_mut_prob]])
    is_super, is_reset = jax.random.uniform(k_uniform, (2, total)) < probs
    kind = jnp.where(is_super, SUPER, jnp.where(is_reset, RESET, NORMAL)).astype(jnp.int32)
    noise, reset_value = jax.random.normal(k_normal, (2, total), dtype)
    return MutationDraws(index, kind, noise, reset_value)


def _blocks(draws: MutationDraws, lengths):
    starts = np.cumsum([0] + list(lengths))
    return [MutationDraws(*(x[start:stop] for x in draws)) for start, stop in zip(starts[:-1], starts[1:])]


def draw_mutations(key, sizes, config: CERLConfig, dtype=jnp.float32):
    """Draws of floor(mut_frac*size) iterations for each matrix size, in one batch; a reset needs a second
    uniform draw after no super-mutation (Algorithm 4's elif)."""
    counts = [num_mutation_draws(size, config.mut_frac) for size in sizes]
    return _blocks(_draw(key, np.repeat(sizes, counts), config, dtype), counts)


def mutation_factors(draws: MutationDraws, config: CERLConfig):
    """Multiplier of each non-reset draw: 1 + s*z ("relative", as the original) or s*z ("literal", as printed)."""
    std = jnp.where(draws.kind == SUPER, config.super_mut_factor * config.mut_strength, config.mut_strength)
    scaled = std.astype(draws.noise.dtype) * draws.noise
    return 1 + scaled if config.mutation_rule == "relative" else scaled


def apply_mutations(matrix, draws: MutationDraws, config: CERLConfig):
    """The draws run one after another, without a loop: each entry is its last reset's value (else its own)
    times the factors of the draws on it after that reset."""
    flat = matrix.reshape(-1)
    size = flat.shape[0]
    step = jnp.arange(draws.index.shape[0])
    is_reset = draws.kind == RESET
    last_reset = jnp.full((size,), -1, step.dtype).at[draws.index].max(jnp.where(is_reset, step, -1))
    is_last_reset = is_reset & (step == last_reset[draws.index])
    start = flat.at[jnp.where(is_last_reset, draws.index, size)].set(
        draws.reset_value.astype(flat.dtype), mode="drop")
    applies = ~is_reset & (step > last_reset[draws.index])
    factor = jnp.where(applies, mutation_factors(draws, config), 1).astype(flat.dtype)
    product = jnp.ones_like(flat).at[draws.index].multiply(factor)
    limit = jnp.finfo(flat.dtype).max
    return jnp.clip(start * product, -limit, limit).reshape(matrix.shape)


def mutate_stacked(key, stacked_params, config: CERLConfig):
    """`mutate` on each of m stacked actors (leaves (m, ...)), all draws in one batch; equals `mutate` when m = 1."""
    leaves, treedef = jax.tree.flatten(stacked_params)
    matrices = [i for i, leaf in enumerate(leaves) if leaf.ndim == 3]
    if not matrices:
        return stacked_params
    num = leaves[matrices[0]].shape[0]
    sizes = [leaves[i][0].size for i in matrices]
    counts = [num_mutation_draws(size, config.mut_frac) for size in sizes]
    dtype = jnp.result_type(*(leaves[i] for i in matrices))
    draws = _draw(key, np.repeat(sizes, np.multiply(counts, num)), config, dtype)
    for i, size, count, block in zip(matrices, sizes, counts, _blocks(draws, np.multiply(counts, num))):
        offsets = np.repeat(np.arange(num) * size, count)  # member j's draws address its own entries
        leaves[i] = apply_mutations(leaves[i], block._replace(index=block.index + offsets), config)
    return jax.tree.unflatten(treedef, leaves)


def mutate(key, params, config: CERLConfig):
    """Algorithm 4 on every weight matrix (2-D leaf), vectors untouched; the original also mutated biases and
    LayerNorm at reduced rates and clamped weights at +-1e7 (here values are only kept finite)."""
    return _unstack(mutate_stacked(key, _stack(params), config))


class BreedingPlan(NamedTuple):
    """Who fills each slot: elites, then per non-elite slot its S parent, crossover flag and elite partner."""

    elites: jax.Array  # (e,) member indices, best first
    parent: jax.Array  # (k-e,) tournament winner, or the S member a crossover child descends from
    is_crossover: jax.Array  # (k-e,) bool: the slot's winner repeated an earlier one
    elite_partner: jax.Array  # (k-e,) member index of the elite a crossover child takes its prefix from


def plan_generation(key, fitness, config: CERLConfig) -> BreedingPlan:
    """Elites by rank; k-e tournament winners, each repeat replaced by a child of a random elite and a random
    distinct winner (S read as a set); the original's tournament of size 3 is config.tournament_size."""
    num, e = config.pop_size - config.num_elites, config.num_elites
    k_tour, k_elite, k_partner = jax.random.split(key, 3)
    winners = tournament_select(k_tour, fitness, num, config.tournament_size)
    earlier = jnp.arange(num)[None, :] < jnp.arange(num)[:, None]
    is_repeat = jnp.any(earlier & (winners[None, :] == winners[:, None]), axis=1)
    partner_slot = jax.random.categorical(k_partner, jnp.where(is_repeat, -jnp.inf, 0.0), shape=(num,))
    elites = rank(fitness)[:e]
    elite_partner = elites[jax.random.randint(k_elite, (num,), 0, e)]
    parent = jnp.where(is_repeat, winners[partner_slot], winners)
    return BreedingPlan(elites, parent.astype(jnp.int32), is_repeat, elite_partner)


def breed(key, pop_params, fitness, plan: BreedingPlan, config: CERLConfig):
    """New population and inherited fitness from a plan; each non-elite is mutated with prob mut_prob, elites never."""
    num = plan.parent.shape[0]
    k_cross, k_gate, k_mut = jax.random.split(key, 3)

    def take(idx):
        return jax.tree.map(lambda leaf: leaf[idx], pop_params)

    def select(mask, if_true, if_false):
        return jax.tree.map(lambda x, y: jnp.where(_per_member(mask, x), x, y), if_true, if_false)

    copies = take(plan.parent)
    offspring = select(plan.is_crossover, crossover_stacked(k_cross, take(plan.elite_partner), copies), copies)
    gate = jax.random.uniform(k_gate, (num,)) < config.mut_prob
    offspring = select(gate, mutate_stacked(k_mut, offspring, config), offspring)
    new_pop = jax.tree.map(lambda elite, rest: jnp.concatenate([elite, rest]), take(plan.elites), offspring)
    return new_pop, jnp.concatenate([fitness[plan.elites], fitness[plan.parent]])


def evolve(key, pop_params, fitness, config: CERLConfig):
    """One generation of Algorithm 2's evolution on k stacked actors: elites (the original's 2 of 10) unchanged in
    slots [0, e) in rank order, then offspring; returns (new population, inherited fitness) for migration."""
    k, e = config.pop_size, config.num_elites
    sizes = {leaf.shape[0] for leaf in jax.tree.leaves(pop_params)} | {jnp.shape(fitness)[0]}
    if sizes != {k}:
        raise ValueError(f"population and fitness leading axes {sorted(sizes)} must all equal pop_size={k}")
    fitness = jnp.asarray(fitness)
    if k == e:
        order = rank(fitness)
        return jax.tree.map(lambda leaf: leaf[order], pop_params), fitness[order]
    k_plan, k_breed = jax.random.split(key)
    return breed(k_breed, pop_params, fitness, plan_generation(k_plan, fitness, config), config)
