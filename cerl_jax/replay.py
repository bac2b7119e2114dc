"""Shared replay ring buffer: a fixed-capacity pytree of arrays written in place and sampled uniformly."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """One environment step; `terminated` is a real end, `truncated` a time-limit end."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    truncated: jax.Array


@struct.dataclass
class ReplayBuffer:
    """Ring buffer: every leaf of `data` has leading axis `capacity`; `position` is the next slot to write."""

    data: object
    position: jax.Array
    size: jax.Array

    @property
    def capacity(self) -> int:
        """Slots per buffer (also correct for buffers stacked along leading seed axes)."""
        return jax.tree.leaves(self.data)[0].shape[jnp.ndim(self.position)]


def init(example, capacity: int) -> ReplayBuffer:
    """Empty buffer for transitions shaped like `example` (one unbatched transition: arrays or shape-dtype structs)."""
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1, got {capacity}")

    def zeros(leaf):
        dtype = leaf.dtype if hasattr(leaf, "dtype") else jnp.asarray(leaf).dtype
        return jnp.zeros((capacity, *jnp.shape(leaf)), dtype)

    data = jax.tree.map(zeros, example)
    return ReplayBuffer(data=data, position=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def add(buffer: ReplayBuffer, transitions, mask) -> ReplayBuffer:
    """Write the rows of `transitions` (leading axis N) whose `mask` is True, in order, overwriting the oldest."""
    capacity = buffer.capacity
    mask = jnp.asarray(mask, bool)
    num_rows = mask.shape[0]
    if num_rows > capacity:
        raise ValueError(f"cannot add a batch of {num_rows} rows to a replay buffer of capacity {capacity}")
    if jax.tree.structure(transitions) != jax.tree.structure(buffer.data):
        raise ValueError(f"transitions {jax.tree.structure(transitions)} do not have the structure of the buffer's "
                         f"{jax.tree.structure(buffer.data)}")
    for (path, leaf), stored in zip(jax.tree_util.tree_flatten_with_path(transitions)[0],
                                    jax.tree.leaves(buffer.data)):
        name = jax.tree_util.keystr(path)
        if leaf.shape[:1] != (num_rows,):
            raise ValueError(f"transitions{name} with shape {leaf.shape} does not match mask length {num_rows}")
        if leaf.shape[1:] != stored.shape[1:]:
            raise ValueError(f"transitions{name} has rows of shape {leaf.shape[1:]}, the buffer stores "
                             f"{stored.shape[1:]}")

    offsets = jnp.cumsum(mask, dtype=jnp.int32) - 1
    num_valid = jnp.sum(mask, dtype=jnp.int32)
    # Masked rows point at distinct out-of-range slots, so every index is unique and those writes are dropped.
    slots = jnp.where(mask, (buffer.position + offsets) % capacity, capacity + jnp.arange(num_rows, dtype=jnp.int32))

    def write(stored, rows):
        return stored.at[slots].set(rows.astype(stored.dtype), mode="drop", unique_indices=True)

    return ReplayBuffer(
        data=jax.tree.map(write, buffer.data, transitions),
        position=(buffer.position + num_valid) % capacity,
        size=size_after(buffer, mask),
    )


def size_after(buffer: ReplayBuffer, mask) -> jax.Array:
    """The buffer's size once the rows whose `mask` is True are added."""
    return jnp.minimum(buffer.size + jnp.sum(mask, dtype=jnp.int32), buffer.capacity)


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int):
    """`batch_size` stored transitions drawn uniformly with replacement (zeros rows while the buffer is empty)."""
    indices = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree.map(lambda stored: stored[indices], buffer.data)
