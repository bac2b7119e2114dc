"""Lamarckian transfer: learner actors overwrite the weakest unprotected population members."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def migrate(pop_params, inherited_fitness, learner_actors, num_protected: int):
    """Copy the q stacked learner actors over the q lowest-fitness members of slots [num_protected, k) (NaN
    lowest); returns (population, replaced indices). The original replaced random non-selected members instead."""
    k = jnp.shape(inherited_fitness)[0]
    if {leaf.shape[0] for leaf in jax.tree.leaves(pop_params)} != {k}:
        raise ValueError(f"every population leaf must have a leading axis of {k}, the length of inherited_fitness")
    q = {leaf.shape[0] for leaf in jax.tree.leaves(learner_actors)}
    if len(q) != 1:
        raise ValueError(f"learner actors have differing leading axes {sorted(q)}")
    (q,) = q
    if not 0 <= num_protected <= k:
        raise ValueError(f"num_protected={num_protected} must lie in [0, {k}]")
    if q > k - num_protected:
        raise ValueError(f"{q} learner actors do not fit in the {k - num_protected} unprotected slots of {k}")
    fitness = jnp.asarray(inherited_fitness)
    if jnp.issubdtype(fitness.dtype, jnp.inexact):
        fitness = jnp.where(jnp.isnan(fitness), -jnp.inf, fitness)
    replaced = (jnp.argsort(fitness[num_protected:], stable=True)[:q] + num_protected).astype(jnp.int32)
    new_pop = jax.tree.map(lambda member, actor: member.at[replaced].set(actor.astype(member.dtype)),
                           pop_params, learner_actors)
    return new_pop, replaced
