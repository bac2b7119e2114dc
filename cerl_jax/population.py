"""Evolution of a stacked actor population (Algorithms 2 and 4): ranking, tournaments, crossover, mutation.

Each random function draws a single block of uint32 bits from its key and slices it, which keeps compiled
programs small."""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cerl_jax.config import CERLConfig

NORMAL, SUPER, RESET = 0, 1, 2  # kinds of a mutation draw


# ---- helpers ----

def _nan_as_worst(fitness):
    fitness = jnp.asarray(fitness)
    if jnp.issubdtype(fitness.dtype, jnp.inexact):
        return jnp.where(jnp.isnan(fitness), -jnp.inf, fitness)
    return fitness


def _bits(key, shape):
    """uint32 bits of the given shape, drawn flat (which compiles faster on CPU than a multi-axis draw)."""
    return jax.random.bits(key, (math.prod(shape),)).reshape(shape)


def _below(bits, bound):
    """Integers uniform in [0, bound) from uint32 bits (relative bias under bound / 2**32)."""
    return (bits % jnp.asarray(bound).astype(jnp.uint32)).astype(jnp.int32)


def _unit_interval(bits):
    """Floats uniform on the open interval (0, 1), from the top 24 bits. The top value's midpoint rounds to 1.0 in
    float32 (an infinite normal draw, once in 2**24), so it is kept at the largest float below 1."""
    return jnp.minimum(((bits >> 8).astype(jnp.float32) + 0.5) * (2.0 ** -24), np.float32(1 - 2.0 ** -24))


def _standard_normal(bits, dtype):
    return (np.float32(np.sqrt(2.0)) * jax.lax.erf_inv(2 * _unit_interval(bits) - 1)).astype(dtype)


def _stack(tree):
    return jax.tree.map(lambda leaf: leaf[None], tree)


def _unstack(tree):
    return jax.tree.map(lambda leaf: leaf[0], tree)


def _per_member(mask, leaf):
    return mask.reshape(mask.shape + (1,) * (leaf.ndim - 1))


# ---- ranking and selection ----

def rank(fitness):
    """Algorithm 2's ranking: member indices best first (descending fitness, ties in index order, NaN worst)."""
    return jnp.argsort(-_nan_as_worst(fitness), stable=True).astype(jnp.int32)


def _tournament(bits, fitness):
    fitness = _nan_as_worst(fitness)
    candidates = _below(bits, fitness.shape[0])
    best = jnp.argmax(fitness[candidates], axis=1)
    return jnp.take_along_axis(candidates, best[:, None], axis=1)[:, 0]


def tournament_select(key, fitness, num: int, tournament_size: int):
    """`num` winners, each the fittest of `tournament_size` members drawn with replacement (the original used 3)."""
    if tournament_size < 1:
        raise ValueError(f"tournament_size must be >= 1, got {tournament_size}")
    return _tournament(_bits(key, (num, tournament_size)), fitness)


# ---- crossover ----

def _crossover_units(tree):
    return [leaf.shape[-1] if leaf.ndim > 1 else 1 for leaf in jax.tree.leaves(tree)]


def _crossover(bits, parents_a, parents_b):
    leaves_a, treedef = jax.tree.flatten(parents_a)
    leaves_b = treedef.flatten_up_to(parents_b)
    units = _crossover_units(parents_a)
    cuts = 1 + _below(bits, np.maximum(units, 2) - 1)  # (m, leaves), uniform in [1, n-1]
    children = [a if n < 2 else jnp.where(jnp.arange(n) < _per_member(cuts[:, i], a), a, b)
                for i, (a, b, n) in enumerate(zip(leaves_a, leaves_b, units))]
    return jax.tree.unflatten(treedef, children)


def crossover_stacked(key, parents_a, parents_b):
    """`single_point_crossover` of m stacked parent pairs (leaves (m, ...)) at once."""
    num = jax.tree.leaves(parents_a)[0].shape[0]
    return _crossover(_bits(key, (num, len(_crossover_units(parents_a)))), parents_a, parents_b)


def single_point_crossover(key, parent_a, parent_b):
    """Per leaf, output units before a cut in [1, n-1] of the last axis from `parent_a`, the rest from `parent_b`.
    The original code swapped random rows between parents; the paper specifies single-point crossover."""
    return _unstack(crossover_stacked(key, _stack(parent_a), _stack(parent_b)))


# ---- mutation ----

class MutationDraws(NamedTuple):
    """Random draws of Algorithm 4 for one matrix: flat entry, kind (NORMAL/SUPER/RESET), N(0,1) noise, reset value."""

    index: jax.Array
    kind: jax.Array
    noise: jax.Array
    reset_value: jax.Array


def num_mutation_draws(size: int, mut_frac: float) -> int:
    """floor(mut_frac * |M|), tolerant of float rounding (0.29 * 100 gives 29)."""
    return int(math.floor(mut_frac * size + 1e-9))


def _draws(bits, bounds, config: CERLConfig, dtype) -> MutationDraws:
    """Draws from bits of shape (5, len(bounds)); draw t picks an entry below bounds[t]."""
    is_super = _unit_interval(bits[1]) < config.super_mut_prob
    is_reset = _unit_interval(bits[2]) < config.reset_mut_prob  # Algorithm 4's elif: a second, independent draw
    kind = jnp.where(is_super, SUPER, jnp.where(is_reset, RESET, NORMAL)).astype(jnp.int32)
    return MutationDraws(_below(bits[0], np.asarray(bounds, np.uint32)), kind,
                         _standard_normal(bits[3], dtype), _standard_normal(bits[4], dtype))


def _blocks(draws: MutationDraws, lengths):
    starts = np.cumsum([0] + list(lengths))
    return [MutationDraws(*(x[start:stop] for x in draws)) for start, stop in zip(starts[:-1], starts[1:])]


def draw_mutations(key, sizes, config: CERLConfig, dtype=jnp.float32):
    """The draws `mutate` makes for matrices of the given sizes: floor(mut_frac*size) iterations each."""
    counts = [num_mutation_draws(size, config.mut_frac) for size in sizes]
    bits = _bits(key, (5, sum(counts)))
    return _blocks(_draws(bits, np.repeat(sizes, counts), config, dtype), counts)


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
    limit = config.mutation_weight_limit or jnp.finfo(flat.dtype).max
    return jnp.clip(start * product, -limit, limit).reshape(matrix.shape)


def _mutation_layout(stacked_params, config: CERLConfig):
    """Positions of the matrix leaves of stacked actors, each matrix's size and draws per member, and m."""
    leaves = jax.tree.leaves(stacked_params)
    matrices = [i for i, leaf in enumerate(leaves) if leaf.ndim == 3]
    sizes = [math.prod(leaves[i].shape[1:]) for i in matrices]
    counts = [num_mutation_draws(size, config.mut_frac) for size in sizes]
    return matrices, sizes, counts, leaves[matrices[0]].shape[0] if matrices else 0


def _num_mutation_bits(stacked_params, config: CERLConfig) -> int:
    _, _, counts, num = _mutation_layout(stacked_params, config)
    return 5 * num * sum(counts)


def _mutate(bits, stacked_params, config: CERLConfig):
    leaves, treedef = jax.tree.flatten(stacked_params)
    matrices, sizes, counts, num = _mutation_layout(stacked_params, config)
    if not matrices:
        return stacked_params
    dtype = jnp.result_type(*(leaves[i] for i in matrices))
    per_leaf = np.multiply(counts, num)  # leaf-major: all members' draws for one matrix are contiguous
    draws = _draws(bits.reshape(5, bits.shape[0] // 5), np.repeat(sizes, per_leaf), config, dtype)
    for i, size, count, block in zip(matrices, sizes, counts, _blocks(draws, per_leaf)):
        offsets = np.repeat(np.arange(num) * size, count)  # member j's draws address its own entries
        leaves[i] = apply_mutations(leaves[i], block._replace(index=block.index + offsets), config)
    return jax.tree.unflatten(treedef, leaves)


def mutate_stacked(key, stacked_params, config: CERLConfig):
    """`mutate` on each of m stacked actors (leaves (m, ...)) at once; equals `mutate` when m = 1."""
    return _mutate(_bits(key, (_num_mutation_bits(stacked_params, config),)), stacked_params, config)


def mutate(key, params, config: CERLConfig):
    """Algorithm 4 on every weight matrix (2-D leaf), vectors untouched; the original also mutated biases and
    LayerNorm at reduced rates and clamped weights at +-1e7 (here `mutation_weight_limit`, default: finite only)."""
    return _unstack(mutate_stacked(key, _stack(params), config))


# ---- one generation ----

class BreedingPlan(NamedTuple):
    """Discrete choices of a generation: elites, then per non-elite slot its S parent, whether it is a crossover
    child (and of which elite), and whether it is mutated."""

    elites: jax.Array  # (e,) member indices, best first
    parent: jax.Array  # (k-e,) tournament winner, or the S member a crossover child descends from
    is_crossover: jax.Array  # (k-e,) bool: the slot's winner repeated an earlier one
    elite_partner: jax.Array  # (k-e,) member index of the elite a crossover child takes its prefix from
    mutate: jax.Array  # (k-e,) bool, true with probability mut_prob


def plan_generation(key, fitness, config: CERLConfig) -> BreedingPlan:
    """Elites by rank; k-e tournament winners (a repeat becomes a child of a random elite and a random distinct
    winner: S read as a set), each mutated with prob mut_prob; the original's tournament size 3 is configurable."""
    num, e, size = config.pop_size - config.num_elites, config.num_elites, config.tournament_size
    bits = _bits(key, (num, size + 3))
    winners = _tournament(bits[:, :size], fitness)
    earlier = jnp.arange(num)[None, :] < jnp.arange(num)[:, None]
    is_repeat = jnp.any(earlier & (winners[None, :] == winners[:, None]), axis=1)
    distinct_rank = jnp.cumsum(~is_repeat) - 1  # j at the slot of the j-th distinct winner
    chosen = _below(bits[:, size], distinct_rank[-1] + 1)
    partner_slot = jnp.argmax(~is_repeat & (distinct_rank == chosen[:, None]), axis=1)
    elites = rank(fitness)[:e]
    return BreedingPlan(elites=elites, parent=jnp.where(is_repeat, winners[partner_slot], winners),
                        is_crossover=is_repeat, elite_partner=elites[_below(bits[:, size + 1], e)],
                        mutate=_unit_interval(bits[:, size + 2]) < config.mut_prob)


def breed(key, pop_params, fitness, plan: BreedingPlan, config: CERLConfig):
    """New population and inherited fitness from a plan: copies or crossover children, mutated where the plan says
    (elites never)."""
    def take(idx):
        return jax.tree.map(lambda leaf: leaf[idx], pop_params)

    def select(mask, if_true, if_false):
        return jax.tree.map(lambda x, y: jnp.where(_per_member(mask, x), x, y), if_true, if_false)

    copies = take(plan.parent)
    num_cross = plan.parent.shape[0] * len(_crossover_units(copies))
    bits = _bits(key, (num_cross + _num_mutation_bits(copies, config),))
    children = _crossover(bits[:num_cross].reshape(plan.parent.shape[0], -1), take(plan.elite_partner), copies)
    offspring = select(plan.is_crossover, children, copies)
    offspring = select(plan.mutate, _mutate(bits[num_cross:], offspring, config), offspring)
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
