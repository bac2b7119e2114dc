"""Batched rollouts (Algorithm 3, Evaluate): many actors, one full episode each, stepped together in one batch."""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cerl_jax.networks import Networks
from cerl_jax.replay import Transition


@struct.dataclass
class Rollout:
    """Each episode's return and length; with `collect`, every step as a transition of shape (T, N, ...)."""

    returns: jax.Array  # (N,)
    lengths: jax.Array  # (N,) env steps taken
    transitions: Transition | None
    valid: jax.Array | None  # (T, N): the step belongs to a running episode
    beside: Any = None  # the final carry of `run_episodes`' `beside` work

    @property
    def env_steps(self):
        return jnp.sum(self.lengths)

    @property
    def loop_steps(self):
        """Steps of the batch's loop: its longest episode (all envs step until the last episode has ended)."""
        return jnp.max(self.lengths, initial=0)

    def flat_transitions(self):
        """Transitions and validity mask flattened to one leading axis of T * N."""
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), self.transitions)
        return flat, self.valid.reshape(-1)


def episode_starts(task, key, num_envs: int):
    """The start states `run_episodes` draws from `key` for a batch of `num_envs` episodes."""
    reset_key, _ = jax.random.split(key)
    return jax.vmap(task.reset)(jax.random.split(reset_key, num_envs))


def run_episodes(task, networks: Networks, actors, key, noise_std, collect: bool | int = True,
                 max_steps: int | None = None, active=True, starts=None, beside=None,
                 action_bounds=None) -> Rollout:
    """One episode for each of the N stacked `actors`, with Gaussian action noise of std `noise_std` (N,).

    Noise is relative to the action range: std 1 is half the range, as in TD3. Episodes end on termination,
    on a non-finite step or after `max_steps` (default `task.max_episode_steps`: truncation); the loop stops
    once every episode has ended. `collect` records the transitions of every env (True), of none (False) or
    of the first `collect`. Envs whose `active` flag (scalar or (N,)) is False take no step (return and length 0).
    `starts` (from `episode_starts` with the same key) skips the reset, so that it can be compiled apart.
    `beside` (fn, carry): work independent of the episodes, `carry = fn(carry)` once in each loop step; its
    final carry is `Rollout.beside`. `action_bounds` (low, high), each (N, action size): where each env's noisy
    actions are clipped and recorded (default: the networks' bounds); the task clips what it steps to its own.
    """
    num_envs = jax.tree.leaves(actors)[0].shape[0]
    num_record = num_envs if collect is True else int(collect)
    collect = num_record > 0
    max_steps = task.max_episode_steps if max_steps is None else max_steps
    _, noise_key = jax.random.split(key)
    drawn = None if starts is None else jax.tree.leaves(starts)[0].shape[0]
    if drawn not in (None, num_envs):
        raise ValueError(f"starts hold {drawn} start states for {num_envs} actors")
    env_state = episode_starts(task, key, num_envs) if starts is None else starts
    noise_std = jnp.broadcast_to(jnp.asarray(noise_std, jnp.float32), (num_envs,))
    policy = jax.vmap(networks.act)
    low, high = (networks.low, networks.high) if action_bounds is None else action_bounds

    if collect:
        action_shape = (max_steps, num_record, task.action_size)
        obs_shape = (max_steps, num_record, task.obs_size)
        record = Transition(
            obs=jnp.zeros(obs_shape, jnp.float32), action=jnp.zeros(action_shape, jnp.float32),
            reward=jnp.zeros((max_steps, num_record), jnp.float32), next_obs=jnp.zeros(obs_shape, jnp.float32),
            terminated=jnp.zeros((max_steps, num_record), bool), truncated=jnp.zeros((max_steps, num_record), bool))
        valid = jnp.zeros((max_steps, num_record), bool)
    else:
        record, valid = None, None

    side_step, side = beside if beside is not None else (None, None)

    def cond(carry):
        t, _, ended, *_ = carry
        return jnp.logical_and(t < max_steps, jnp.logical_not(jnp.all(ended)))

    def body(carry):
        t, env_state, ended, returns, lengths, record, valid, side = carry
        running = jnp.logical_not(ended)
        obs = env_state.obs
        noise = jax.random.normal(jax.random.fold_in(noise_key, t), (num_envs, task.action_size))
        action = policy(actors, obs) + noise_std[:, None] * noise * networks.half_range
        action = jnp.clip(action, low, high)
        next_state = jax.vmap(task.step)(env_state, action)
        terminated = jnp.logical_and(next_state.done > 0.5, running)
        truncated = jnp.logical_and(jnp.logical_not(terminated), jnp.logical_and(running, t + 1 >= max_steps))
        returns = returns + jnp.where(running, next_state.reward, 0.0)
        lengths = lengths + running.astype(jnp.int32)
        if collect:
            step = Transition(obs, action, next_state.reward, next_state.obs, terminated, truncated)
            record = jax.tree.map(lambda buf, x: buf.at[t].set(x[:num_record]), record, step)
            valid = valid.at[t].set(running[:num_record])
        # Ended episodes keep stepping in the batch, but nothing they do is counted or recorded. A step whose
        # physics turned NaN or inf also ends its episode: it is counted (and flagged or dropped by the caller).
        broken = ~(jnp.all(jnp.isfinite(next_state.obs), axis=-1) & jnp.isfinite(next_state.reward))
        ended = ended | terminated | truncated | broken
        side = side if side_step is None else side_step(side)
        return t + 1, next_state, ended, returns, lengths, record, valid, side

    inactive = ~jnp.broadcast_to(jnp.asarray(active, bool), (num_envs,))  # these start as ended episodes
    carry = (jnp.zeros((), jnp.int32), env_state, inactive, jnp.zeros(num_envs, jnp.float32),
             jnp.zeros(num_envs, jnp.int32), record, valid, side)
    _, _, _, returns, lengths, record, valid, side = jax.lax.while_loop(cond, body, carry)
    return Rollout(returns, lengths, record, valid, side)


def repeat_actors(actors, episodes: int):
    """Each stacked actor repeated `episodes` times along the leading axis (actor-major)."""
    return jax.tree.map(lambda x: jnp.repeat(x, episodes, axis=0), actors)


def evaluate(task, networks: Networks, actors, key, episodes: int, max_steps: int | None = None, active=True):
    """Mean noise-free return of each of the M stacked actors over `episodes` episodes, shape (M,), and the
    episodes' `Rollout` (without transitions). With `active` False (a traced flag) nothing is stepped and the
    returns are 0."""
    num_actors = jax.tree.leaves(actors)[0].shape[0]
    result = run_episodes(task, networks, repeat_actors(actors, episodes), key, 0.0, collect=False,
                          max_steps=max_steps, active=active)
    return result.returns.reshape(num_actors, episodes).mean(axis=1), result
