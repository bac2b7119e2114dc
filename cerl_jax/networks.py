"""Actor and twin critic of the paper's appendix: hidden 400-300, LayerNorm before each layer, ELU."""
from __future__ import annotations

import dataclasses
from typing import Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


class MLP(nn.Module):
    """LayerNorm -> Dense -> ELU for each hidden layer, then LayerNorm -> Dense to the output."""

    out_size: int
    hidden_sizes: Sequence[int] = (400, 300)

    @nn.compact
    def __call__(self, x):
        for width in self.hidden_sizes:
            x = nn.elu(nn.Dense(width)(nn.LayerNorm()(x)))
        return nn.Dense(self.out_size)(nn.LayerNorm()(x))


def squash_to_bounds(raw, low, high, squash: str = "tanh"):
    """Maps unbounded actor outputs into [low, high] with tanh or (as the original code) a sigmoid."""
    unit = jnp.tanh(raw) if squash == "tanh" else 2.0 * jax.nn.sigmoid(raw) - 1.0
    return low + (unit + 1.0) * 0.5 * (high - low)


def sigmoid_space_bounds(low, high):
    """The original code's clip of noisy actions, to [low, high] in the sigmoid's [0, 1] space before the map
    u -> low + u * (high - low), in action terms: [low + low * (high - low), low + high * (high - low)]."""
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    return low + low * (high - low), low + high * (high - low)


@dataclasses.dataclass(frozen=True)
class Networks:
    """The actor and critic modules of one task, with the action bounds the actor maps into."""

    actor: MLP
    critic: MLP
    action_low: Tuple[float, ...]
    action_high: Tuple[float, ...]
    squash: str = "tanh"

    @property
    def low(self):
        return jnp.asarray(self.action_low, jnp.float32)

    @property
    def high(self):
        return jnp.asarray(self.action_high, jnp.float32)

    @property
    def half_range(self):
        """Half the action range: noise given for actions in [-1, 1] is scaled by it."""
        return 0.5 * (self.high - self.low)

    def init_actor(self, key, obs_size: int):
        return self.actor.init(key, jnp.zeros((obs_size,), jnp.float32))

    def init_twin_critic(self, key, obs_size: int, action_size: int):
        """Two independent critics' parameters stacked on a leading axis of 2."""
        x = jnp.zeros((obs_size + action_size,), jnp.float32)
        return jax.vmap(lambda k: self.critic.init(k, x))(jax.random.split(key, 2))

    def act(self, actor_params, obs):
        return squash_to_bounds(self.actor.apply(actor_params, obs), self.low, self.high, self.squash)

    def q_values(self, twin_params, obs, action):
        """Both critics' Q(s, a): shape (2, ...batch)."""
        x = jnp.concatenate([obs, action], axis=-1)
        return jax.vmap(lambda p: self.critic.apply(p, x)[..., 0])(twin_params)


def make_networks(action_size: int, action_low, action_high, hidden_sizes=(400, 300), squash="tanh") -> Networks:
    """Actor and critic for a task with the given action bounds."""
    low = tuple(float(v) for v in np.broadcast_to(np.asarray(action_low, np.float64), (action_size,)))
    high = tuple(float(v) for v in np.broadcast_to(np.asarray(action_high, np.float64), (action_size,)))
    return Networks(MLP(action_size, tuple(hidden_sizes)), MLP(1, tuple(hidden_sizes)), low, high, squash)
