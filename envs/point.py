"""`point`: a tiny pure-JAX 2-D point mass that must reach a random goal; fast to compile, for tests."""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs.task import Task

ACTION_LOW = (-0.5, -1.0)
ACTION_HIGH = (0.5, 1.0)
SPEED = 0.25  # displacement per step per unit of action
GOAL_RADIUS = 0.1  # the episode terminates once the point is this close to the goal
GOAL_DISTANCE = (0.5, 1.5)  # range of the start-to-goal distance at reset
DEFAULT_MAX_EPISODE_STEPS = 25


@struct.dataclass
class PointState:
    """Position, goal, and the observation (position, goal), reward and done of the last step."""

    position: jax.Array
    goal: jax.Array
    obs: jax.Array
    reward: jax.Array
    done: jax.Array


def _observe(position: jax.Array, goal: jax.Array) -> jax.Array:
    return jnp.concatenate([position, goal]).astype(jnp.float32)


def reset(key: jax.Array) -> PointState:
    """Uniform start in [-1, 1]^2; goal at a random direction and distance from it."""
    start_key, angle_key, distance_key = jax.random.split(key, 3)
    position = jax.random.uniform(start_key, (2,), jnp.float32, -1.0, 1.0)
    angle = jax.random.uniform(angle_key, (), jnp.float32, 0.0, 2.0 * jnp.pi)
    distance = jax.random.uniform(distance_key, (), jnp.float32, *GOAL_DISTANCE)
    goal = position + distance * jnp.stack([jnp.cos(angle), jnp.sin(angle)])
    zero = jnp.zeros((), jnp.float32)
    return PointState(position, goal, _observe(position, goal), zero, zero)


def step(state: PointState, action: jax.Array) -> PointState:
    """Moves by SPEED * clipped action; reward is minus the new distance to the goal."""
    action = jnp.clip(action.astype(jnp.float32), jnp.array(ACTION_LOW), jnp.array(ACTION_HIGH))
    position = state.position + SPEED * action
    distance = jnp.linalg.norm(state.goal - position)
    done = (distance < GOAL_RADIUS).astype(jnp.float32)
    return state.replace(
        position=position, obs=_observe(position, state.goal), reward=-distance.astype(jnp.float32), done=done
    )


def make_point_task(max_episode_steps: int = DEFAULT_MAX_EPISODE_STEPS) -> Task:
    return Task(
        name="point",
        backend="jax",
        obs_size=4,
        action_size=2,
        action_low=ACTION_LOW,
        action_high=ACTION_HIGH,
        max_episode_steps=max_episode_steps,
        reset=reset,
        step=step,
    )
