"""The portfolio: TD3 learners (Algorithm 1) that differ in discount, updated as one update vmapped over them."""
from __future__ import annotations

import functools
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import struct

from cerl_jax import replay
from cerl_jax.config import CERLConfig
from cerl_jax.networks import Networks


@struct.dataclass
class LearnerState:
    """One TD3 learner: networks, targets, optimiser states, its gamma and the resource manager's statistics."""

    actor: Any
    critic: Any  # twin critics, stacked on a leading axis of 2
    target_actor: Any
    target_critic: Any
    actor_opt: Any
    critic_opt: Any
    steps: jax.Array  # critic updates done
    gamma: jax.Array
    value: jax.Array  # running value v of the learner's rollout returns
    count: jax.Array  # rollouts run


@struct.dataclass
class UpdateInfo:
    """Diagnostics of the last update."""

    critic_loss: jax.Array
    actor_loss: jax.Array
    q_mean: jax.Array


def optimisers(config: CERLConfig):
    """Adam for the actor and for the twin critic (one Adam over both stacked critics is two Adams)."""
    return optax.adam(config.actor_lr), optax.adam(config.critic_lr)


def init_learner(key, gamma, networks: Networks, obs_size: int, config: CERLConfig) -> LearnerState:
    """Algorithm 1: random actor and twin critic, targets equal to them, value 0 and count 0."""
    actor_key, critic_key = jax.random.split(key)
    actor = networks.init_actor(actor_key, obs_size)
    critic = networks.init_twin_critic(critic_key, obs_size, len(networks.action_low))
    actor_tx, critic_tx = optimisers(config)
    copy = lambda tree: jax.tree.map(jnp.copy, tree)  # distinct buffers, so the state can be donated
    return LearnerState(
        actor=actor, critic=critic, target_actor=copy(actor), target_critic=copy(critic),
        actor_opt=actor_tx.init(actor), critic_opt=critic_tx.init(critic),
        steps=jnp.zeros((), jnp.int32), gamma=jnp.asarray(gamma, jnp.float32),
        value=jnp.zeros((), jnp.float32), count=jnp.zeros((), jnp.int32))


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def init_portfolio(key, networks: Networks, obs_size: int, config: CERLConfig,
                   gammas: Sequence[float] | jax.Array | None = None) -> LearnerState:
    """Learners for the given gammas (default: config.gammas), stacked on a leading axis."""
    gammas = jnp.asarray(config.gammas if gammas is None else gammas, jnp.float32)
    keys = jax.random.split(key, gammas.shape[0])
    return jax.vmap(lambda k, g: init_learner(k, g, networks, obs_size, config))(keys, gammas)


def bootstrap_mask(batch: replay.Transition, config: CERLConfig):
    """1 where the target bootstraps from the next state: not at termination (nor truncation, if so configured)."""
    end = batch.terminated if config.bootstrap_truncation else jnp.logical_or(batch.terminated, batch.truncated)
    return 1.0 - end.astype(jnp.float32)


def smoothed_target_action(target_actor, next_obs, key, networks: Networks, config: CERLConfig):
    """Target-policy smoothing: pi'(s') plus clipped Gaussian noise, clipped to the action bounds."""
    shape = next_obs.shape[:-1] + networks.low.shape
    eps = jnp.clip(config.target_noise * jax.random.normal(key, shape),
                   -config.target_noise_clip, config.target_noise_clip) * networks.half_range
    return jnp.clip(networks.act(target_actor, next_obs) + eps, networks.low, networks.high)


def td3_target(state: LearnerState, batch: replay.Transition, key, networks: Networks, config: CERLConfig,
               next_action=None):
    """Clipped double-Q target with target-policy smoothing: r + gamma * mask * min_j Q'_j(s', pi'(s') + eps)."""
    if next_action is None:
        next_action = smoothed_target_action(state.target_actor, batch.next_obs, key, networks, config)
    next_q = jnp.min(networks.q_values(state.target_critic, batch.next_obs, next_action), axis=0)
    return batch.reward + state.gamma * bootstrap_mask(batch, config) * next_q


def critic_loss(critic, batch: replay.Transition, target, networks: Networks):
    """Sum over the twin critics of the mean squared TD error."""
    q = networks.q_values(critic, batch.obs, batch.action)
    return jnp.sum(jnp.mean((q - target) ** 2, axis=-1))


def actor_loss(actor, critic, batch: replay.Transition, networks: Networks):
    """Deterministic policy gradient objective: -Q_1(s, pi(s)), with critic 1 alone (its twin is not evaluated)."""
    first = jax.tree.map(lambda x: x[0], critic)
    x = jnp.concatenate([batch.obs, networks.act(actor, batch.obs)], axis=-1)
    return -jnp.mean(networks.critic.apply(first, x)[..., 0])


def soft_update(target, online, tau):
    return jax.tree.map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def critic_step(state: LearnerState, batch, key, networks: Networks, config: CERLConfig, next_action=None):
    """One Bellman update of the twin critic and a soft update of its target."""
    target = jax.lax.stop_gradient(td3_target(state, batch, key, networks, config, next_action))
    loss, grads = jax.value_and_grad(critic_loss)(state.critic, batch, target, networks)
    _, critic_tx = optimisers(config)
    updates, critic_opt = critic_tx.update(grads, state.critic_opt, state.critic)
    critic = optax.apply_updates(state.critic, updates)
    state = state.replace(critic=critic, critic_opt=critic_opt, steps=state.steps + 1,
                          target_critic=soft_update(state.target_critic, critic, config.tau))
    return state, loss, jnp.mean(target)


def actor_step(state: LearnerState, batch, networks: Networks, config: CERLConfig):
    """One policy-gradient update of the actor against critic 1 and a soft update of the actor's target."""
    loss, grads = jax.value_and_grad(actor_loss)(state.actor, state.critic, batch, networks)
    actor_tx, _ = optimisers(config)
    updates, actor_opt = actor_tx.update(grads, state.actor_opt, state.actor)
    actor = optax.apply_updates(state.actor, updates)
    return state.replace(actor=actor, actor_opt=actor_opt,
                         target_actor=soft_update(state.target_actor, actor, config.tau)), loss


def td3_update(state: LearnerState, batch, key, networks: Networks, config: CERLConfig):
    """One TD3 step: the critic every call, the actor and its target every policy_delay-th call."""
    state, c_loss, q_mean = critic_step(state, batch, key, networks, config)
    state, a_loss = jax.lax.cond(
        state.steps % config.policy_delay == 0,
        lambda s: actor_step(s, batch, networks, config),
        lambda s: (s, jnp.zeros((), jnp.float32)), state)
    return state, UpdateInfo(c_loss, a_loss, q_mean)


def td3_cycle(state: LearnerState, batches, key, networks: Networks, config: CERLConfig):
    """policy_delay critic steps on successive batches, then one actor step on the last: td3_update unrolled."""
    keys = jax.random.split(key, config.policy_delay)
    # The actor's target changes only in the actor step: every critic step's next action comes from one batch.
    next_actions = jax.vmap(lambda obs, k: smoothed_target_action(state.target_actor, obs, k, networks, config))(
        batches.next_obs, keys)
    for i in range(config.policy_delay):
        batch = jax.tree.map(lambda x: x[i], batches)
        state, c_loss, q_mean = critic_step(state, batch, keys[i], networks, config, next_actions[i])
    state, a_loss = actor_step(state, batch, networks, config)
    return state, UpdateInfo(c_loss, a_loss, q_mean)


def portfolio_update(portfolio: LearnerState, batches, keys, networks: Networks, config: CERLConfig):
    """td3_update vmapped over the learners: each its own batch, key and gamma."""
    return jax.vmap(lambda s, b, k: td3_update(s, b, k, networks, config))(portfolio, batches, keys)


# Cycles per chunk of a traced cycle count: a GPU reads a loop's condition back to the host in each iteration,
# unless the compiler knows the loop's trip count, so a traced count runs in chunks of this many cycles.
CYCLES_PER_CHUNK = 8


def train(portfolio: LearnerState, buffer: replay.ReplayBuffer, key, num_cycles, networks: Networks,
          config: CERLConfig, first_cycle=0):
    """num_cycles (may be traced) TD3 cycles of every learner, each learner sampling its own minibatches;
    cycle i (counted from first_cycle) draws its keys from fold_in(key, i), so how the cycles are split changes
    nothing."""
    num_learners = jax.tree.leaves(portfolio)[0].shape[0]
    per_cycle = num_learners * config.policy_delay

    def sample(k):
        flat = jax.vmap(lambda kk: replay.sample(buffer, kk, config.batch_size))(jax.random.split(k, per_cycle))
        return jax.tree.map(lambda x: x.reshape((num_learners, config.policy_delay) + x.shape[1:]), flat)

    def body(i, carry):
        portfolio, _ = carry
        sample_key, update_key = jax.random.split(jax.random.fold_in(key, first_cycle + i))
        cycle = jax.vmap(lambda s, b, k: td3_cycle(s, b, k, networks, config))
        return cycle(portfolio, sample(sample_key), jax.random.split(update_key, num_learners))

    zeros = jnp.zeros((num_learners,), jnp.float32)
    carry = (portfolio, UpdateInfo(zeros, zeros, zeros))
    if isinstance(num_cycles, int):
        return jax.lax.fori_loop(0, num_cycles, body, carry)
    chunks = num_cycles // CYCLES_PER_CHUNK

    def chunk(c, carry):
        first = c * CYCLES_PER_CHUNK
        return jax.lax.fori_loop(0, CYCLES_PER_CHUNK, lambda j, carry: body(first + j, carry), carry)

    carry = jax.lax.fori_loop(0, chunks, chunk, carry)
    return jax.lax.fori_loop(chunks * CYCLES_PER_CHUNK, num_cycles, body, carry)


def interleaved_train(portfolio: LearnerState, buffer: replay.ReplayBuffer, key, num_cycles, per_step: int,
                      networks: Networks, config: CERLConfig, axis_name=None):
    """`train` spread over a loop of the caller's: (step, carry), where `carry = step(carry)` runs the next
    `per_step` of the num_cycles cycles while that many are left; `finish_interleaved_train` runs the rest.
    Under `vmap(..., axis_name=axis_name)` a step computes its cycles only while some member still needs them."""
    def step(carry):
        due = carry[2] + per_step <= num_cycles

        def run(carry):
            learners, info = train(carry[0], buffer, key, per_step, networks, config, first_cycle=carry[2])
            ran = (learners, info, carry[2] + per_step)
            if axis_name is None:  # the condition below was this learner set's own
                return ran
            return jax.tree.map(lambda new, old: jnp.where(due, new, old), ran, carry)  # members not due keep theirs
        # Under vmap a condition that differs between members would become a select, running both branches.
        any_due = due if axis_name is None else jax.lax.pmax(due.astype(jnp.int32), axis_name) > 0
        return jax.lax.cond(any_due, run, lambda carry: carry, carry)

    zeros = jnp.zeros(portfolio.gamma.shape, jnp.float32)
    return step, (portfolio, UpdateInfo(zeros, zeros, zeros), jnp.zeros((), jnp.int32))


def finish_interleaved_train(carry, buffer: replay.ReplayBuffer, key, num_cycles, networks: Networks,
                             config: CERLConfig):
    """The cycles an `interleaved_train` loop left: (learners, info) as `train` of all num_cycles gives them."""
    learners, info, done = carry
    learners, rest = train(learners, buffer, key, num_cycles - done, networks, config, first_cycle=done)
    return learners, jax.tree.map(lambda r, i: jnp.where(num_cycles > done, r, i), rest, info)
