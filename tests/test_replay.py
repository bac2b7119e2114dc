"""Behaviour of the shared replay ring buffer."""
import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from cerl_jax import replay
from cerl_jax.replay import Transition

OBS_DIM, ACT_DIM = 3, 2


def example_transition():
    return Transition(
        obs=np.zeros(OBS_DIM, np.float32),
        action=np.zeros(ACT_DIM, np.float32),
        reward=np.zeros((), np.float32),
        next_obs=np.zeros(OBS_DIM, np.float32),
        terminated=np.zeros((), bool),
        truncated=np.zeros((), bool),
    )


def marked_batch(markers):
    """Transitions whose every field encodes the row's marker, so rows can be identified after storage."""
    m = np.asarray(markers, np.float32)
    return Transition(
        obs=np.repeat(m[:, None], OBS_DIM, axis=1),
        action=np.repeat(-m[:, None], ACT_DIM, axis=1),
        reward=m,
        next_obs=np.repeat(m[:, None] + 0.5, OBS_DIM, axis=1),
        terminated=(np.asarray(markers) % 2 == 1),
        truncated=(np.asarray(markers) % 3 == 0),
    )


def assert_rows_consistent(rows):
    """Every field of every row encodes the same marker."""
    m = np.asarray(rows.reward)
    np.testing.assert_array_equal(np.asarray(rows.obs), np.repeat(m[:, None], OBS_DIM, axis=1))
    np.testing.assert_array_equal(np.asarray(rows.action), np.repeat(-m[:, None], ACT_DIM, axis=1))
    np.testing.assert_array_equal(np.asarray(rows.next_obs), np.repeat(m[:, None] + 0.5, OBS_DIM, axis=1))
    np.testing.assert_array_equal(np.asarray(rows.terminated), m.astype(int) % 2 == 1)
    np.testing.assert_array_equal(np.asarray(rows.truncated), m.astype(int) % 3 == 0)


def chronological_markers(buffer):
    """Stored rewards from oldest to newest."""
    rewards = np.asarray(buffer.data.reward)
    size, position = int(buffer.size), int(buffer.position)
    if size < buffer.capacity:
        return rewards[:size].tolist()
    return np.roll(rewards, -position).tolist()


add_jit = jax.jit(replay.add)
sample_jit = jax.jit(replay.sample, static_argnums=2)


def test_init_memory_is_exactly_the_transitions_plus_counters():
    example = Transition(
        obs=np.zeros((4, 2), np.float16),
        action=np.zeros(3, np.int8),
        reward=np.zeros((), np.float32),
        next_obs=np.zeros((4, 2), np.float16),
        terminated=np.zeros((), bool),
        truncated=np.zeros((), bool),
    )
    capacity = 37
    per_transition = sum(leaf.nbytes for leaf in jax.tree.leaves(example))
    for ex in (example, jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), example)):
        buffer = replay.init(ex, capacity)
        assert sum(leaf.nbytes for leaf in jax.tree.leaves(buffer)) == capacity * per_transition + 8
        assert buffer.capacity == capacity
        for stored, leaf in zip(jax.tree.leaves(buffer.data), jax.tree.leaves(example)):
            assert stored.dtype == leaf.dtype
            assert stored.shape == (capacity, *leaf.shape)
            assert not np.any(np.asarray(stored))
        assert buffer.position.dtype == jnp.int32 and buffer.size.dtype == jnp.int32
        assert int(buffer.position) == 0 and int(buffer.size) == 0


def test_add_stores_valid_rows_in_order():
    buffer = replay.init(example_transition(), 20)
    markers = np.arange(1, 9)
    mask = np.array([1, 0, 1, 1, 0, 0, 1, 1], bool)
    buffer = add_jit(buffer, marked_batch(markers), mask)
    assert int(buffer.size) == 5 and int(buffer.position) == 5
    assert np.asarray(buffer.data.reward[:5]).tolist() == markers[mask].tolist()
    assert_rows_consistent(jax.tree.map(lambda x: x[:5], buffer.data))
    assert not np.any(np.asarray(buffer.data.reward[5:]))  # untouched slots stay zero


def test_masked_rows_never_enter():
    rng = np.random.default_rng(0)
    buffer = replay.init(example_transition(), 16)
    for step in range(12):
        markers = 1 + 10 * step + np.arange(10)  # unique across steps
        mask = rng.random(10) < 0.4
        buffer = add_jit(buffer, marked_batch(np.where(mask, markers, -markers)), mask)
    stored = np.asarray(buffer.data.reward)
    assert np.all(stored >= 0), "a masked (negative-marker) row was written"
    assert int(buffer.size) == 16
    assert_rows_consistent(buffer.data)


def test_all_masked_batch_changes_nothing():
    buffer = add_jit(replay.init(example_transition(), 8), marked_batch(np.arange(1, 5)), np.ones(4, bool))
    after = add_jit(buffer, marked_batch(np.arange(10, 14)), np.zeros(4, bool))
    for a, b in zip(jax.tree.leaves(buffer), jax.tree.leaves(after)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_wraparound_matches_deque_reference(data):
    capacity = data.draw(st.integers(1, 6), label="capacity")
    masks = data.draw(
        st.lists(st.lists(st.booleans(), min_size=1, max_size=capacity), min_size=1, max_size=8), label="masks"
    )
    buffer = replay.init(example_transition(), capacity)
    reference = collections.deque(maxlen=capacity)
    next_marker = 1
    for mask in masks:
        mask = np.array(mask + [False] * (capacity - len(mask)))  # one batch shape per capacity: few compiles
        markers = np.arange(next_marker, next_marker + capacity)
        next_marker += capacity
        buffer = add_jit(buffer, marked_batch(markers), mask)
        reference.extend(markers[mask].tolist())
        assert int(buffer.size) == len(reference)
        assert chronological_markers(buffer) == list(reference)
    assert_rows_consistent(jax.tree.map(lambda x: x[: int(buffer.size)], buffer.data))


def test_size_saturates_at_capacity():
    capacity = 10
    buffer = replay.init(example_transition(), capacity)
    written = 0
    for valid in (4, 4, 4, 7, 10):
        batch = marked_batch(np.arange(written + 1, written + capacity + 1))
        buffer = add_jit(buffer, batch, np.arange(capacity) < valid)
        written += valid
        assert int(buffer.size) == min(written, capacity)
        assert int(buffer.position) == written % capacity
    assert chronological_markers(buffer) == list(range(written - capacity + 1, written + 1))


def test_sample_only_returns_stored_rows_uniformly():
    capacity = 100
    buffer = replay.init(example_transition(), capacity)
    buffer = add_jit(buffer, marked_batch(np.arange(1, capacity + 1)), np.arange(capacity) < 5)
    rows = sample_jit(buffer, jax.random.key(0), 10_000)
    assert rows.obs.shape == (10_000, OBS_DIM) and rows.terminated.dtype == jnp.bool_
    rewards = np.asarray(rows.reward)
    assert set(np.unique(rewards).tolist()) == {1.0, 2.0, 3.0, 4.0, 5.0}
    assert_rows_consistent(rows)
    observed = np.bincount(rewards.astype(int), minlength=6)[1:]
    expected = 10_000 / 5
    chi_square = np.sum((observed - expected) ** 2 / expected)
    assert chi_square < 30.0  # 4 degrees of freedom: p < 1e-5 under uniformity


def test_sample_from_full_buffer_reaches_every_slot():
    capacity = 100
    buffer = replay.init(example_transition(), capacity)
    valid = np.arange(capacity) < 60
    buffer = add_jit(buffer, marked_batch(np.arange(1, 101)), valid)
    buffer = add_jit(buffer, marked_batch(np.arange(101, 201)), valid)  # wraps: keeps markers 21..60, 101..160
    rewards = np.asarray(sample_jit(buffer, jax.random.key(1), 10_000).reward)
    assert set(np.unique(rewards).tolist()) == set(range(21, 61)) | set(range(101, 161))


def test_too_large_batch_raises():
    buffer = replay.init(example_transition(), 4)
    with pytest.raises(ValueError, match=r"(?s)(?=.*\b5\b)(?=.*\b4\b)"):
        replay.add(buffer, marked_batch(np.arange(1, 6)), np.ones(5, bool))
    with pytest.raises(ValueError, match=r"(?s)(?=.*\b5\b)(?=.*\b4\b)"):
        jax.jit(replay.add)(buffer, marked_batch(np.arange(1, 6)), np.ones(5, bool))


def test_rows_of_another_shape_or_structure_are_refused_naming_the_field():
    buffer = replay.init(example_transition(), 8)
    wide = marked_batch(np.arange(1, 4))
    wide = wide.replace(obs=np.zeros((3, OBS_DIM + 1), np.float32))
    with pytest.raises(ValueError, match=r"transitions\.obs has rows of shape \(4,\), the buffer stores \(3,\)"):
        replay.add(buffer, wide, np.ones(3, bool))
    with pytest.raises(ValueError, match="structure"):
        replay.add(buffer, {"obs": np.zeros((3, OBS_DIM), np.float32)}, np.ones(3, bool))
    with pytest.raises(ValueError, match=r"transitions\.reward with shape \(2,\) does not match mask length 3"):
        replay.add(buffer, marked_batch(np.arange(1, 4)).replace(reward=np.zeros(2, np.float32)), np.ones(3, bool))


def test_donated_add_matches_plain_add():
    buffer = replay.init(example_transition(), 6)
    batch, mask = marked_batch(np.arange(1, 5)), np.array([1, 0, 1, 1], bool)
    expected = add_jit(buffer, batch, mask)
    donated = jax.jit(replay.add, donate_argnums=0)(replay.init(example_transition(), 6), batch, mask)
    for a, b in zip(jax.tree.leaves(expected), jax.tree.leaves(donated)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_jit_and_vmap_over_seed_axis_match_separate_calls():
    num_seeds, capacity, rows = 3, 6, 5
    rng = np.random.default_rng(3)
    stack = lambda trees: jax.tree.map(lambda *x: np.stack(x), *trees)
    empty = replay.init(example_transition(), capacity)
    stacked = stack([empty] * num_seeds)
    assert stacked.capacity == capacity
    batches = [marked_batch(100 * s + np.arange(1, rows + 1)) for s in range(num_seeds)]
    masks = [rng.random(rows) < 0.6 for _ in range(num_seeds)]
    keys = jax.random.split(jax.random.key(7), num_seeds)

    def step(buffer, batch, mask, key):
        buffer = replay.add(buffer, batch, mask)
        buffer = replay.add(buffer, batch, ~mask)  # second add wraps around
        return buffer, replay.sample(buffer, key, 16)

    vmapped = jax.jit(jax.vmap(step))(stacked, stack(batches), np.stack(masks), keys)
    vmapped = jax.tree.map(np.asarray, vmapped)
    step_jit = jax.jit(step)
    for s in range(num_seeds):
        separate = step_jit(empty, batches[s], masks[s], keys[s])
        for a, b in zip(jax.tree.leaves(separate), jax.tree.leaves(vmapped)):
            np.testing.assert_array_equal(np.asarray(a), b[s])
