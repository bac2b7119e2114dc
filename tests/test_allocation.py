"""Behaviour of the UCB resource manager."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from cerl_jax import allocation
from cerl_jax.config import CERLConfig

update_jit = jax.jit(allocation.update_values)
ucb_jit = jax.jit(allocation.ucb_scores)
probs_jit = jax.jit(allocation.allocation_probs)
sample_jit = jax.jit(allocation.sample_allocation, static_argnums=4)


def ucb_probs(values, counts, c):
    return np.asarray(probs_jit(ucb_jit(jnp.asarray(values, jnp.float32), jnp.asarray(counts, jnp.int32), c)))


def test_initial_allocation_is_round_robin():
    slots = allocation.initial_allocation(4, 10)
    assert slots.dtype == jnp.int32
    assert slots.tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]
    assert allocation.initial_allocation(1, 5).tolist() == [0] * 5
    assert allocation.initial_allocation(3, 0).shape == (0,)


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_update_values_matches_python_loop(data):
    num_learners = data.draw(st.integers(1, 4), label="L")
    rollout_size = data.draw(st.sampled_from([0, 1, 5, 10]), label="b")
    slots = data.draw(st.lists(st.integers(0, num_learners - 1), min_size=rollout_size, max_size=rollout_size))
    floats = st.floats(-100, 100, allow_nan=False, width=32)
    scores = data.draw(st.lists(floats, min_size=rollout_size, max_size=rollout_size))
    values = data.draw(st.lists(floats, min_size=num_learners, max_size=num_learners))
    counts = data.draw(st.lists(st.integers(0, 50), min_size=num_learners, max_size=num_learners))
    alpha = data.draw(st.floats(0, 1, width=32))

    expected_values, expected_counts = list(values), list(counts)
    for learner, score in zip(slots, scores):
        expected_values[learner] = alpha * score + (1 - alpha) * expected_values[learner]
        expected_counts[learner] += 1

    new_values, new_counts = update_jit(
        np.array(values, np.float32), np.array(counts, np.int32), np.array(slots, np.int32),
        np.array(scores, np.float32), jnp.float32(alpha),
    )
    np.testing.assert_allclose(np.asarray(new_values), expected_values, rtol=1e-5, atol=1e-4)
    assert np.asarray(new_counts).tolist() == expected_counts


def test_repeated_slots_get_sequential_ema_steps():
    values, counts = allocation.update_values(jnp.zeros(2), jnp.zeros(2, jnp.int32), jnp.array([0, 0, 0]),
                                              jnp.array([1.0, 1.0, 1.0]), 0.5)
    np.testing.assert_allclose(np.asarray(values), [0.875, 0.0])  # 0 -> 0.5 -> 0.75 -> 0.875
    assert np.asarray(counts).tolist() == [3, 0]


def test_ucb_prefers_higher_value_at_equal_counts():
    scores = np.asarray(ucb_jit(jnp.array([1.0, -3.0, 2.0]), jnp.array([4, 4, 4]), 0.9))
    assert scores[2] > scores[0] > scores[1]
    probs = ucb_probs([1.0, -3.0, 2.0], [4, 4, 4], 0.9)
    assert probs[2] > probs[0] > probs[1]


def test_ucb_prefers_less_tried_learner_at_equal_values():
    scores = np.asarray(ucb_jit(jnp.array([5.0, 5.0, 5.0]), jnp.array([1, 5, 20]), 0.9))
    assert scores[0] > scores[1] > scores[2]
    expected_bonus = 0.9 * np.sqrt(np.log(26) / np.array([1, 5, 20]))
    np.testing.assert_allclose(scores, expected_bonus, rtol=1e-5)


def test_ucb_normalises_values_by_min_max():
    scores = np.asarray(ucb_jit(jnp.array([-10.0, -5.0, 10.0]), jnp.array([3, 3, 3]), 0.0))
    np.testing.assert_allclose(scores, [0.0, 0.25, 1.0], atol=1e-6)


def original_allocation_probs(values, counts, c):
    """The original code's UCB probabilities, written out in plain Python (all learners tried)."""
    shifted = [v - min(values) for v in values]
    normalised = [v / (sum(shifted) + 0.1) for v in shifted]
    scores = [n + c * np.sqrt(np.log(sum(counts)) / y) for n, y in zip(normalised, counts)]
    scores = [s - min(scores) + abs(min(scores)) for s in scores]  # its roulette wheel's shift (scores are >= 0)
    if sum(scores) == 0:  # all equal at c = 0: the original then always drew learner 0; here the draw is uniform
        return [1 / len(scores)] * len(scores)
    return [s / sum(scores) for s in scores]


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_sum_normalisation_gives_the_original_codes_probabilities(data):
    num_learners = data.draw(st.integers(2, 5), label="L")
    # No subnormal returns: XLA on a CPU flushes them to zero, where the float64 reference keeps them apart.
    finite_returns = st.floats(-5000, 5000, width=32, allow_subnormal=False)
    values = data.draw(st.lists(finite_returns, min_size=num_learners, max_size=num_learners))
    counts = data.draw(st.lists(st.integers(1, 300), min_size=num_learners, max_size=num_learners))
    c = data.draw(st.sampled_from([0.0, 0.9, 5.0]))
    scores = allocation.ucb_scores(jnp.array(values, jnp.float32), jnp.array(counts), c, "sum")
    got = np.asarray(probs_jit(scores))
    np.testing.assert_allclose(got, original_allocation_probs(np.array(values, np.float64), counts, c),
                               rtol=2e-4, atol=1e-6)


def test_sum_normalisation_weighs_the_exploration_bonus_more_than_min_max():
    values, counts = jnp.array([300.0, 4000.0, 4500.0, 4300.0]), jnp.array([200, 800, 850, 780])
    minmax, total = (np.asarray(allocation.normalise_values(values, n)) for n in ("minmax", "sum"))
    np.testing.assert_allclose(minmax, [0.0, 3700 / 4200, 1.0, 4000 / 4200], rtol=1e-6)
    np.testing.assert_allclose(total, np.array([0.0, 3700, 4200, 4000]) / (11900 + 0.1), rtol=1e-6)
    shares = [ucb_probs_with(values, counts, n)[0] for n in ("minmax", "sum")]
    assert shares[1] > 1.5 * shares[0]  # the weakest learner keeps more rollouts under "sum"
    with pytest.raises(ValueError, match="not one of"):
        allocation.normalise_values(values, "max")
    with pytest.raises(ValueError, match="value_normalisation"):
        CERLConfig(value_normalisation="max")


def ucb_probs_with(values, counts, normalisation):
    return np.asarray(probs_jit(allocation.ucb_scores(values, counts, 0.9, normalisation)))


def test_untried_learners_get_all_the_probability():
    scores = np.asarray(ucb_jit(jnp.array([100.0, 0.0, -5.0]), jnp.array([0, 7, 0]), 0.9))
    assert np.isposinf(scores[0]) and np.isposinf(scores[2]) and np.isfinite(scores[1])
    np.testing.assert_allclose(ucb_probs([100.0, 0.0, -5.0], [0, 7, 0], 0.9), [0.5, 0.0, 0.5])
    np.testing.assert_allclose(ucb_probs([1.0, 2.0], [0, 0], 0.0), [0.5, 0.5])  # nothing tried yet, even at c = 0
    slots = np.asarray(sample_jit(jax.random.key(0), jnp.array([100.0, 0.0, -5.0]), jnp.array([0, 7, 0]), 0.9, 200))
    assert set(slots.tolist()) == {0, 2}


def test_c_zero_gives_probabilities_proportional_to_normalised_values():
    np.testing.assert_allclose(ucb_probs([0.0, 1.0, 3.0], [2, 5, 1], 0.0), [0.0, 0.25, 0.75], atol=1e-6)
    np.testing.assert_allclose(ucb_probs([-7.0, -7.0, -7.0], [2, 5, 1], 0.0), [1 / 3] * 3, atol=1e-6)
    # The lowest learner gets no slot under either normalisation, so its value and count stay as they are.
    values, counts = jnp.array([52.0, 90.0, 56.0]), jnp.array([2, 3, 2])
    for normalisation in ("minmax", "sum"):
        slots = allocation.sample_allocation(jax.random.key(1), values, counts, 0.0, 1000, normalisation)
        assert 0 not in np.asarray(slots).tolist()
        new_values, new_counts = update_jit(values, counts, slots, jnp.full(1000, 500.0), 0.2)
        assert float(new_values[0]) == 52.0 and int(new_counts[0]) == 2 and float(new_values.min()) == 52.0


def test_allocation_probs_special_cases():
    np.testing.assert_allclose(np.asarray(probs_jit(jnp.zeros(4))), [0.25] * 4)
    np.testing.assert_allclose(np.asarray(probs_jit(jnp.array([1.0, 3.0]))), [0.25, 0.75])
    np.testing.assert_allclose(np.asarray(probs_jit(jnp.array([jnp.inf, 2.0, jnp.inf]))), [0.5, 0.0, 0.5])
    np.testing.assert_allclose(np.asarray(probs_jit(jnp.array([3e38, 3e38, 0.0]))), [0.5, 0.5, 0.0])
    np.testing.assert_allclose(np.asarray(probs_jit(jnp.array([jnp.nan, -1.0, 2.0]))), [0.0, 0.0, 1.0])
    np.testing.assert_allclose(np.asarray(probs_jit(jnp.array([3e-30, 1e-30, 0.0]))), [0.75, 0.25, 0.0], rtol=1e-5)


values_strategy = st.floats(-1e6, 1e6, allow_nan=False, width=32)


@settings(max_examples=50, deadline=None)
@given(
    values=st.lists(values_strategy, min_size=3, max_size=3) | st.lists(st.just(2.5), min_size=3, max_size=3),
    counts=st.lists(st.integers(0, 100), min_size=3, max_size=3),
    c=st.floats(0, 5, width=32),
)
def test_probs_are_finite_and_sum_to_one(values, counts, c):
    probs = ucb_probs(values, counts, c)
    assert np.all(np.isfinite(probs)) and np.all(probs >= 0)
    np.testing.assert_allclose(probs.sum(), 1.0, rtol=1e-5)


@settings(max_examples=30, deadline=None)
@given(scores=st.lists(st.floats(0, float(np.finfo(np.float32).max), width=32) | st.just(float("inf")),
                       min_size=3, max_size=3))
def test_probs_of_arbitrary_scores_are_valid(scores):
    probs = np.asarray(probs_jit(jnp.array(scores, jnp.float32)))
    assert np.all(np.isfinite(probs)) and np.all(probs >= 0)
    np.testing.assert_allclose(probs.sum(), 1.0, rtol=1e-5)


@settings(max_examples=30, deadline=None)
@given(
    num_learners=st.sampled_from([1, 3]),
    rollout_size=st.sampled_from([0, 7]),
    seed=st.integers(0, 2**31 - 1),
    counts_seed=st.integers(0, 1000),
)
def test_sample_allocation_returns_b_valid_slots(num_learners, rollout_size, seed, counts_seed):
    rng = np.random.default_rng(counts_seed)
    values = rng.normal(size=num_learners).astype(np.float32)
    counts = rng.integers(0, 4, size=num_learners).astype(np.int32)
    slots = np.asarray(sample_jit(jax.random.key(seed), values, counts, 0.9, rollout_size))
    assert slots.shape == (rollout_size,) and slots.dtype == np.int32
    assert np.all((slots >= 0) & (slots < num_learners))
    shares = np.asarray(allocation.allocation_shares(slots, num_learners))
    assert shares.shape == (num_learners,)
    if rollout_size:
        np.testing.assert_allclose(shares.sum(), 1.0, rtol=1e-6)


def test_empirical_frequencies_match_probs():
    values, counts, c = jnp.array([0.0, 1.0, 4.0, 2.0]), jnp.array([3, 6, 2, 9]), 0.5
    probs = ucb_probs(values, counts, c)
    draws = 20_000
    shares = np.asarray(allocation.allocation_shares(sample_jit(jax.random.key(3), values, counts, c, draws), 4))
    tolerance = 5 * np.sqrt(probs * (1 - probs) / draws) + 1e-3
    assert np.all(np.abs(shares - probs) < tolerance), (shares, probs)


def test_allocation_shares():
    np.testing.assert_allclose(np.asarray(allocation.allocation_shares(jnp.array([0, 0, 1, 2]), 4)),
                               [0.5, 0.25, 0.25, 0.0])
    np.testing.assert_allclose(np.asarray(allocation.allocation_shares(jnp.zeros(0, jnp.int32), 2)), [0.0, 0.0])


def test_single_learner():
    assert allocation.initial_allocation(1, 3).tolist() == [0, 0, 0]
    values, counts = update_jit(jnp.zeros(1), jnp.zeros(1, jnp.int32), jnp.zeros(3, jnp.int32),
                                jnp.array([1.0, 2.0, 3.0]), 0.2)
    assert np.asarray(counts).tolist() == [3]
    np.testing.assert_allclose(ucb_probs(values, counts, 0.9), [1.0])
    np.testing.assert_allclose(ucb_probs(values, jnp.zeros(1, jnp.int32), 0.9), [1.0])
    assert np.asarray(sample_jit(jax.random.key(0), values, counts, 0.9, 4)).tolist() == [0] * 4


def test_jit_and_vmap_over_keys_c_and_alpha_match_separate_calls():
    values, counts = jnp.array([0.0, 1.0, 4.0]), jnp.array([1, 6, 2])
    keys = jax.random.split(jax.random.key(11), 5)
    cs = jnp.array([0.0, 0.3, 0.9, 2.0, 5.0])
    sample = jax.jit(lambda key, c: allocation.sample_allocation(key, values, counts, c, 16))

    c_default = jnp.float32(0.9)
    by_key = np.asarray(jax.jit(jax.vmap(sample, in_axes=(0, None)))(keys, c_default))
    by_c = np.asarray(jax.jit(jax.vmap(sample, in_axes=(None, 0)))(keys[0], cs))
    probs_by_c = np.asarray(jax.vmap(lambda c: probs_jit(ucb_jit(values, counts, c)))(cs))
    for i in range(5):
        np.testing.assert_array_equal(by_key[i], np.asarray(sample(keys[i], c_default)))
        np.testing.assert_array_equal(by_c[i], np.asarray(sample(keys[0], cs[i])))
        np.testing.assert_allclose(probs_by_c[i], ucb_probs(values, counts, cs[i]), rtol=1e-6)

    slots, scores, alphas = jnp.array([0, 2, 2, 1]), jnp.array([3.0, -1.0, 2.0, 5.0]), jnp.array([0.0, 0.2, 1.0])
    update = jax.jit(lambda alpha: allocation.update_values(values, counts, slots, scores, alpha))
    vmapped_values, vmapped_counts = jax.jit(jax.vmap(update))(alphas)
    for i in range(3):
        v, y = update(alphas[i])
        np.testing.assert_allclose(np.asarray(vmapped_values[i]), np.asarray(v), rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(vmapped_counts[i]), np.asarray(y))
