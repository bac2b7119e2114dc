"""The champion: the population member with the highest fitness of the generation, tested without noise."""
from __future__ import annotations

import jax
import jax.numpy as jnp

from cerl_jax import rollout


def select(population, fitness):
    """Parameters of the fittest member (NaN fitness counts as worst)."""
    best = jnp.argmax(jnp.where(jnp.isnan(fitness), -jnp.inf, fitness))
    return jax.tree.map(lambda x: x[best], population)


def test(task, networks, actors, key, episodes: int, max_steps: int | None = None, active=True):
    """Mean return over `episodes` noise-free episodes of each stacked actor, and the episodes' `Rollout`."""
    return rollout.evaluate(task, networks, actors, key, episodes, max_steps, active)
