"""UCB resource manager (CERL paper Sec. 4, Eq. 1, Algorithm 2): which learner runs each of the b rollouts.

The paper normalises the learner values into (0, 1) without saying how. "minmax" maps them onto [0, 1];
"sum", the original code's, divides the values less the smallest by their sum plus 0.1, so the normalised
values add up to less than 1 and the exploration bonus weighs relatively more.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from cerl_jax.config import VALUE_NORMALISATIONS

MAX_FINITE_SCORE = 1e30


def initial_allocation(num_learners: int, rollout_size: int) -> jax.Array:
    """Round-robin start: slot j goes to learner j % L (uniform, as in the paper)."""
    if rollout_size and num_learners < 1:
        raise ValueError(f"cannot allocate {rollout_size} rollouts among {num_learners} learners")
    return jnp.arange(rollout_size, dtype=jnp.int32) % max(num_learners, 1)


def update_values(values, counts, slot_learner, slot_score, alpha):
    """Per slot in order: v[i] <- alpha * score + (1 - alpha) * v[i] and y[i] += 1 (Algorithm 2)."""
    values = jnp.asarray(values)
    values = values.astype(jnp.result_type(values.dtype, jnp.float32))
    counts = jnp.asarray(counts)

    def step(carry, slot):
        vals, cnts = carry
        learner, score = slot
        new_value = alpha * score + (1.0 - alpha) * vals[learner]
        return (vals.at[learner].set(new_value.astype(vals.dtype)), cnts.at[learner].add(1)), None

    slots = (jnp.asarray(slot_learner, jnp.int32), jnp.asarray(slot_score, values.dtype))
    (values, counts), _ = jax.lax.scan(step, (values, counts), slots)
    return values, counts


def normalise_values(values, normalisation: str = "minmax") -> jax.Array:
    """"minmax": (v - min) / (max - min), 0 when all are equal; "sum": (v - min) / (sum(v - min) + 0.1)."""
    if normalisation not in VALUE_NORMALISATIONS:
        raise ValueError(f"value normalisation {normalisation!r} is not one of {VALUE_NORMALISATIONS}")
    values = jnp.asarray(values, jnp.float32)
    shifted = values - jnp.min(values)
    if normalisation == "sum":
        return shifted / (jnp.sum(shifted) + 0.1)
    spread = jnp.max(shifted)
    return jnp.where(spread > 0, shifted / jnp.where(spread > 0, spread, 1.0), 0.0)


def ucb_scores(values, counts, c, normalisation: str = "minmax") -> jax.Array:
    """Eq. 1: U_i = vn_i + c * sqrt(ln(sum y) / y_i), vn from `normalise_values`; untried learners get +inf."""
    counts = jnp.asarray(counts, jnp.float32)
    normalised = normalise_values(values, normalisation)
    tried = counts > 0
    log_total = jnp.log(jnp.maximum(jnp.sum(counts), 1.0))
    bonus = c * jnp.sqrt(log_total / jnp.where(tried, counts, 1.0))
    return jnp.where(tried, normalised + bonus, jnp.inf)


def allocation_probs(scores) -> jax.Array:
    """Probabilities proportional to the scores (negatives and NaN count as 0); uniform over +inf scores if any,
    uniform if all are zero."""
    scores = jnp.asarray(scores, jnp.float32)
    infinite = jnp.isposinf(scores)
    # Finite scores are capped at MAX_FINITE_SCORE (far above any UCB score) so their sum cannot overflow.
    weights = jnp.where(jnp.isfinite(scores), jnp.clip(scores, 0.0, MAX_FINITE_SCORE), 0.0)
    weights = jnp.where(jnp.any(infinite), infinite.astype(jnp.float32), weights)
    weights = jnp.where(jnp.sum(weights) > 0, weights, 1.0)
    return weights / jnp.sum(weights)


def sample_allocation(key: jax.Array, values, counts, c, rollout_size: int, normalisation: str = "minmax"):
    """Draw the b slots' learners i.i.d. from the UCB probabilities (a learner may get no slot)."""
    probs = allocation_probs(ucb_scores(values, counts, c, normalisation))
    return jax.random.categorical(key, jnp.log(probs), shape=(rollout_size,)).astype(jnp.int32)


def allocation_shares(slot_learner, num_learners: int) -> jax.Array:
    """Fraction of the slots each learner got (zeros when there are no slots)."""
    slot_learner = jnp.asarray(slot_learner, jnp.int32)
    counts = jnp.bincount(slot_learner, length=num_learners).astype(jnp.float32)
    return counts / max(slot_learner.shape[0], 1)
