"""CERL end to end (Algorithm 2): `init` builds the run state, `generation` advances it by one generation."""
from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from cerl_jax import allocation, champion, migration, population, portfolio, replay, rollout
from cerl_jax.config import CERLConfig
from cerl_jax.networks import Networks, make_networks, sigmoid_space_bounds


@struct.dataclass
class Hyperparams:
    """Hyperparameters held as leaves, so a sweep can vmap over them (the gammas live in the portfolio)."""

    ucb_c: jax.Array
    value_alpha: jax.Array
    exploration_noise: jax.Array

    @classmethod
    def from_config(cls, config: CERLConfig) -> "Hyperparams":
        f32 = lambda v: jnp.asarray(v, jnp.float32)
        return cls(f32(config.ucb_c), f32(config.value_alpha), f32(config.exploration_noise))


@struct.dataclass
class CERLState:
    """Everything a run carries from one generation to the next."""

    population: Any  # k actors' parameters, stacked (None without a population)
    portfolio: portfolio.LearnerState | None  # q learners, stacked (None without learners)
    buffer: replay.ReplayBuffer | None
    allocation: jax.Array  # (b,) learner of each rollout slot for the next generation
    hparams: Hyperparams
    key: jax.Array
    generation: jax.Array  # generations completed
    env_steps: jax.Array  # env steps of all training rollouts so far (test episodes not counted)
    update_debt: jax.Array  # learner updates owed but not yet run (a cycle runs policy_delay of them)
    champion: Any  # the fittest member of the last generation (before any, a random actor)
    best_actor: Any  # parameters of the best champion tested so far
    best_score: jax.Array
    # update_order="during_rollouts": (transitions, valid mask) of the last generation, which enter the buffer at
    # the start of the next one (None otherwise).
    pending: Any = None


@struct.dataclass
class Metrics:
    """Per-generation record (learner fields have one entry per learner)."""

    generation: jax.Array
    env_steps: jax.Array
    generation_steps: jax.Array
    rollout_steps: jax.Array  # steps of the generation's rollout loops (each runs to its batch's longest episode)
    champion_score: jax.Array  # mean test return of the champion tested this generation
    champion_steps: jax.Array  # env steps when that champion was selected (its x-axis in plots)
    pop_max: jax.Array
    pop_mean: jax.Array
    fitness: jax.Array  # (k,) fitness of each member evaluated this generation
    buffer_size: jax.Array
    updates: jax.Array
    learner_value: jax.Array
    learner_count: jax.Array
    learner_share: jax.Array
    learner_test: jax.Array
    learner_rollout_return: jax.Array
    critic_loss: jax.Array
    actor_loss: jax.Array
    # Non-finite values found this generation (in the order of NONFINITE_SOURCES); all False in a healthy run.
    nonfinite: jax.Array
    dropped_transitions: jax.Array  # non-finite transitions left out of the buffer


NONFINITE_SOURCES = ("transitions", "returns", "losses", "population", "learners")


def _all_finite(tree):
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree) if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


def _finite_rows(transitions):
    """Per row: every float field of the transition is finite."""
    rows = [jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1) for x in jax.tree.leaves(transitions)
            if jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack(rows), axis=0)


def task_networks(task, config: CERLConfig) -> Networks:
    """The actor and critic modules for a task's sizes and bounds."""
    return make_networks(task.action_size, task.action_low, task.action_high, config.hidden_sizes,
                         config.action_squash)


def episode_limit(config: CERLConfig, task) -> int:
    """Episodes end after the shorter of the task's and the config's step limits."""
    return min(task.max_episode_steps, config.max_episode_steps)


def batch_size(config: CERLConfig) -> int:
    """Envs in a generation's rollout batch: k evaluations, b learner rollouts and, with concurrent_test, the test
    episodes of the champion and of each learner."""
    tested = (1 if config.pop_size else 0) + config.num_learners
    return config.pop_size + config.rollout_size + (tested * config.test_episodes if config.concurrent_test else 0)


def _generation_keys(key):
    """A generation's keys from its state's: the next state's, then those of the rollouts, evolution, training,
    allocation and tests."""
    return jax.random.split(key, 6)


def next_starts(state: CERLState, config: CERLConfig, task, num_generations: int = 1):
    """The rollout batch's start states of each of the next `num_generations` generations, stacked, as
    `generation` draws them; passed to it, they keep the reset's physics out of its compiled program."""
    def draw(key, _):
        next_key, k_roll = _generation_keys(key)[:2]
        return next_key, rollout.episode_starts(task, k_roll, batch_size(config))

    return jax.lax.scan(draw, state.key, None, length=num_generations)[1]


def example_transition(task) -> replay.Transition:
    obs = jnp.zeros((task.obs_size,), jnp.float32)
    return replay.Transition(obs, jnp.zeros((task.action_size,), jnp.float32), jnp.zeros((), jnp.float32), obs,
                             jnp.zeros((), bool), jnp.zeros((), bool))


@functools.partial(jax.jit, static_argnums=(1, 2))
def init(key, config: CERLConfig, task, hparams: Hyperparams | None = None, gammas=None) -> CERLState:
    """Algorithm 2, lines 1-6: portfolio, uniform allocation, population and an empty shared buffer."""
    networks = task_networks(task, config)
    pop_key, learner_key, best_key, run_key = jax.random.split(key, 4)
    first = networks.init_actor(best_key, task.obs_size)
    pop = None
    if config.pop_size:
        keys = jax.random.split(pop_key, config.pop_size)
        pop = jax.vmap(lambda k: networks.init_actor(k, task.obs_size))(keys)
    learners = buffer = pending = None
    if config.num_learners:
        learners = portfolio.init_portfolio(learner_key, networks, task.obs_size, config, gammas)
        buffer = replay.init(example_transition(task), config.buffer_capacity)
    if keeps_pending(config):
        pending = no_pending(config, task)
    return CERLState(
        population=pop, portfolio=learners, buffer=buffer,
        allocation=allocation.initial_allocation(config.num_learners, config.rollout_size),
        hparams=Hyperparams.from_config(config) if hparams is None else hparams, key=run_key,
        generation=jnp.zeros((), jnp.int32), env_steps=jnp.zeros((), jnp.int32),
        update_debt=jnp.zeros((), jnp.float32), champion=first, best_actor=jax.tree.map(jnp.copy, first),
        best_score=jnp.full((), -jnp.inf, jnp.float32), pending=pending)


def keeps_pending(config: CERLConfig) -> bool:
    """Whether the state carries `pending` transitions: learners trained in the order "during_rollouts"."""
    return bool(config.num_learners) and config.update_order == "during_rollouts"


def no_pending(config: CERLConfig, task):
    """`CERLState.pending` before the first generation: a generation's worth of rows, none of them valid."""
    rows = (config.pop_size + config.rollout_size) * episode_limit(config, task)
    return (jax.tree.map(lambda x: jnp.zeros((rows,) + x.shape, x.dtype), example_transition(task)),
            jnp.zeros((rows,), bool))


def _concat(*trees):
    trees = [t for t in trees if t is not None]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)


def _take(tree, index):
    return jax.tree.map(lambda x: x[index], tree)


def _tested_actors(champion_actor, learners, config: CERLConfig):
    """The actors tested without noise: the champion (with a population), then every learner actor."""
    champ = jax.tree.map(lambda x: x[None], champion_actor) if config.pop_size else None
    return _concat(champ, learners.actor if config.num_learners else None)


def _rollout_action_bounds(config: CERLConfig, networks: Networks, num_envs: int):
    """Per-env clip bounds of the rollout batch's actions: the learner rollouts' (slots k to k + b) as
    config.noisy_action_clip says, the others' the task's; None where all are the task's."""
    if config.noisy_action_clip == "bounds" or not config.rollout_size:
        return None
    k, b = config.pop_size, config.rollout_size
    learner_slot = (jnp.arange(num_envs) >= k) & (jnp.arange(num_envs) < k + b)
    low, high = sigmoid_space_bounds(networks.low, networks.high)
    return (jnp.where(learner_slot[:, None], low, networks.low), jnp.where(learner_slot[:, None], high, networks.high))


def _split_test_scores(scores, config: CERLConfig):
    """(champion score, learner scores): without a population the champion is the best learner."""
    if config.pop_size:
        return scores[0], scores[1:]
    return jnp.max(scores), scores


def _owed_cycles(owed, config: CERLConfig):
    """TD3 cycles (policy_delay updates each) that the owed updates pay for."""
    return jnp.floor(owed / config.policy_delay).astype(jnp.int32)


def _portfolio_step(state: CERLState, buffer: replay.ReplayBuffer, episodes: rollout.Rollout, generation_steps,
                    keys, config: CERLConfig, networks: Networks, trained=None):
    """Algorithm 2's learner part: values and counts, the shared buffer, the updates, the next allocation.
    `trained` (update_order="during_rollouts"): the learners, update info and cycles already trained on `buffer`;
    this generation's transitions are then returned as pending, for the next generation to insert."""
    k, b = config.pop_size, config.rollout_size
    train_key, alloc_key = keys
    learners = state.portfolio if trained is None else trained[0]
    slot_scores = episodes.returns[k:k + b]
    if config.drop_nonfinite_transitions:  # a non-finite return leaves the learner's value unchanged
        slot_scores = jnp.where(jnp.isfinite(slot_scores), slot_scores, learners.value[state.allocation])
    values, counts = allocation.update_values(learners.value, learners.count, state.allocation, slot_scores,
                                              state.hparams.value_alpha)
    learners = learners.replace(value=values, count=counts)
    # Every step of every actor enters the shared buffer.
    transitions, valid = episodes.flat_transitions()
    finite_rows = _finite_rows(transitions)
    bad_rows = jnp.sum(valid & ~finite_rows)
    if config.drop_nonfinite_transitions:
        valid = valid & finite_rows
    if trained is None:
        buffer, pending = replay.add(buffer, transitions, valid), None
        size = buffer.size
    else:  # inserted at the start of the next generation, so that XLA need not copy the buffer the updates read
        pending = (transitions, valid)
        size = replay.size_after(buffer, valid)
    # As many updates per learner as env steps were taken, once the buffer holds enough batches.
    ready = size > config.min_buffer_size
    if trained is None:
        owed = jnp.where(ready, state.update_debt + generation_steps * config.updates_per_step, 0.0)
        cycles = _owed_cycles(owed, config)
        learners, info = portfolio.train(learners, buffer, train_key, cycles, networks, config)
        debt = owed - cycles * config.policy_delay
    else:  # this generation's steps are owed to the next one
        info, cycles = trained[1:]
        debt = jnp.where(ready, state.update_debt - cycles * config.policy_delay
                         + generation_steps * config.updates_per_step, 0.0)
    # Recompute the allocation by UCB for the next generation.
    new_allocation = allocation.sample_allocation(alloc_key, learners.value, learners.count, state.hparams.ucb_c, b,
                                                  config.value_normalisation)
    return learners, buffer, new_allocation, dict(
        info=info, updates=cycles * config.policy_delay, update_debt=debt, bad_rows=bad_rows,
        slot_scores=slot_scores, buffer_size=size, pending=pending)


def generation(state: CERLState, config: CERLConfig, task, hold=False, starts=None,
               member_axis=None) -> tuple[CERLState, Metrics]:
    """One generation of Algorithm 2, jit-compilable; `config` and `task` are static. With `hold` True (a traced
    flag: a sweep member past its budget) no env steps and the state stays as it was; its metrics repeat the
    generation number. `starts` (one generation of `next_starts`) replaces the rollout batch's reset.
    `member_axis`: the name of a vmap over members that this runs under, if any (see `sweep.generation`)."""
    networks = task_networks(task, config)
    k, q, b, n_test = config.pop_size, config.num_learners, config.rollout_size, config.test_episodes
    key, k_roll, k_evo, k_train, k_alloc, k_test = _generation_keys(state.key)
    learners, pop, buffer = state.portfolio, state.population, state.buffer

    going = jnp.logical_not(hold)
    # update_order="during_rollouts": the last generation's transitions enter the buffer, and the learners train
    # on it, for the updates owed, while the rollouts (independent of it: they use the learners' actors as they
    # were) run.
    trained, waits = None, keeps_pending(config)
    if waits != (state.pending is not None):
        raise ValueError(f'update_order="{config.update_order}" needs a state made by cerl.init with this config: '
                         + ("this state lacks state.pending, where that order keeps a generation's transitions" if waits
                            else 'this state holds state.pending, which only update_order="during_rollouts" with '
                                 'learners uses'))
    beside = None
    if waits:
        waiting, waiting_valid = state.pending
        buffer = replay.add(buffer, waiting, waiting_valid & going)
        cycles = jnp.where(hold, 0, _owed_cycles(state.update_debt, config))
        if config.cycles_per_rollout_step:
            beside = portfolio.interleaved_train(learners, buffer, k_train, cycles, config.cycles_per_rollout_step,
                                                 networks, config, axis_name=member_axis)
        else:
            trained = (*portfolio.train(learners, buffer, k_train, cycles, networks, config), cycles)

    # Evaluate the population (no noise) and run the b learner rollouts (noise sigma) together in one batch;
    # with concurrent_test the last champion and the learners' test episodes step in the same batch.
    # Test episodes run every test_every generations; in the others their envs take no step.
    actors = _concat(pop, _take(learners.actor, state.allocation) if b else None)
    noise = jnp.concatenate([jnp.zeros(k), jnp.full(b, state.hparams.exploration_noise)])
    testing = (state.generation % config.test_every == 0) & going
    active = jnp.full(k + b, going)
    if config.concurrent_test:
        tested = _tested_actors(state.champion, learners, config)
        n_tested = jax.tree.leaves(tested)[0].shape[0]
        actors = _concat(actors, rollout.repeat_actors(tested, n_test))
        noise = jnp.concatenate([noise, jnp.zeros(n_tested * n_test)])
        active = jnp.concatenate([active, jnp.full(n_tested * n_test, testing)])
    episodes = rollout.run_episodes(task, networks, actors, k_roll, noise, collect=(k + b) if q else False,
                                    max_steps=episode_limit(config, task), active=active, starts=starts,
                                    beside=beside, action_bounds=_rollout_action_bounds(config, networks,
                                                                                          noise.shape[0]))
    if beside is not None:
        trained = (*portfolio.finish_interleaved_train(episodes.beside, buffer, k_train, cycles, networks, config),
                   cycles)
    fitness = episodes.returns[:k]
    generation_steps = jnp.sum(episodes.lengths[:k + b])
    rollout_steps = episodes.loop_steps
    if config.concurrent_test:
        scores = episodes.returns[k + b:].reshape(n_tested, n_test).mean(axis=1)
        tested_at = state.env_steps

    # Rank, keep elites, select, cross over, mutate.
    champion_actor = state.champion
    if k:
        champion_actor = champion.select(pop, fitness)
        pop, inherited = population.evolve(k_evo, pop, fitness, config)

    # The portfolio learns from the shared buffer; the resource manager reallocates the rollouts.
    zeros_q = jnp.zeros((q,), jnp.float32)
    learn = dict(info=portfolio.UpdateInfo(zeros_q, zeros_q, zeros_q), updates=jnp.zeros((), jnp.int32),
                 update_debt=state.update_debt, bad_rows=jnp.zeros((), jnp.int32), slot_scores=zeros_q[:0],
                 buffer_size=jnp.zeros((), jnp.int32), pending=None)
    new_allocation = state.allocation
    if q:
        learners, buffer, new_allocation, learn = _portfolio_step(state, buffer, episodes, generation_steps,
                                                                  (k_train, k_alloc), config, networks, trained)

    gen = state.generation + 1
    env_steps = state.env_steps + generation_steps
    if k and q:
        # Lamarckian transfer every omega generations: learner actors overwrite the weakest members.
        migrated, _ = migration.migrate(pop, inherited, learners.actor, config.num_elites)
        do = gen % config.migration_period == 0
        pop = jax.tree.map(lambda m, p: jnp.where(do, m, p), migrated, pop)

    if not config.concurrent_test:
        # Test this generation's champion and the updated learner actors without noise.
        scores, test_episodes = champion.test(task, networks, _tested_actors(champion_actor, learners, config), k_test,
                                              n_test, episode_limit(config, task), testing)
        tested_at = env_steps
        rollout_steps = rollout_steps + test_episodes.loop_steps
    scores = jnp.where(testing, scores, jnp.nan)  # an untested generation logs NaN test scores
    champion_score, learner_test = _split_test_scores(scores, config)
    if k:
        tested_champion = state.champion if config.concurrent_test else champion_actor
    else:
        tested_learners = state.portfolio.actor if config.concurrent_test else learners.actor
        tested_champion = _take(tested_learners, jnp.argmax(learner_test))
    improved = champion_score > state.best_score
    best_actor = jax.tree.map(lambda n, o: jnp.where(improved, n, o), tested_champion, state.best_actor)

    dropping = config.drop_nonfinite_transitions
    nan = jnp.float32(jnp.nan)
    metrics = Metrics(
        generation=jnp.where(going, gen, state.generation), env_steps=env_steps, generation_steps=generation_steps,
        rollout_steps=rollout_steps, champion_score=champion_score, champion_steps=tested_at,
        pop_max=jnp.max(fitness) if k else nan,
        pop_mean=jnp.mean(fitness) if k else nan,
        fitness=fitness, buffer_size=learn["buffer_size"], updates=learn["updates"],
        learner_value=learners.value if q else zeros_q,
        learner_count=learners.count if q else zeros_q.astype(jnp.int32),
        learner_share=allocation.allocation_shares(state.allocation, q) if q else zeros_q,
        learner_test=learner_test if q else zeros_q,
        learner_rollout_return=(jax.ops.segment_sum(learn["slot_scores"], state.allocation, q) /
                                jnp.maximum(jnp.bincount(state.allocation, length=q), 1)) if q else zeros_q,
        critic_loss=learn["info"].critic_loss, actor_loss=learn["info"].actor_loss,
        nonfinite=going & jnp.stack([
            (learn["bad_rows"] > 0) & (not dropping),
            ~jnp.all(jnp.isfinite(episodes.returns)) & (not dropping),
            ~_all_finite((learn["info"].critic_loss, learn["info"].actor_loss)),
            ~_all_finite(pop), ~_all_finite(learners)]),
        dropped_transitions=learn["bad_rows"] if dropping else jnp.zeros((), jnp.int32))
    new_state = state.replace(
        population=pop, portfolio=learners, buffer=None, allocation=new_allocation, key=key, generation=gen,
        env_steps=env_steps, update_debt=learn["update_debt"], champion=champion_actor, best_actor=best_actor,
        best_score=jnp.fmax(state.best_score, champion_score),  # a NaN test score never becomes the best
        pending=learn["pending"])
    # A held member took no step, so its buffer is unchanged; everything else goes back to the old state.
    new_state = jax.tree.map(lambda n, o: jnp.where(going, n, o), new_state, state.replace(buffer=None))
    new_state = new_state.replace(buffer=buffer)
    return new_state, metrics


def run(state: CERLState, config: CERLConfig, task, num_generations: int, starts=None):
    """`num_generations` generations in one compiled scan; metrics stacked along a leading axis. `starts`: the
    generations' `next_starts`, or None to reset inside."""
    return jax.lax.scan(lambda s, x: generation(s, config, task, starts=x), state, starts, length=num_generations)
