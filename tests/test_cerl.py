"""The whole generation on the tiny task: invariants of Algorithm 2, sweeps equal separate runs, baselines."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from cerl_jax import baselines, cerl, population, sweep
from cerl_jax.config import CERLConfig

TASK = envs.make("point", max_episode_steps=12)
CONFIG = CERLConfig(pop_size=5, gammas=(0.9, 0.99), rollout_size=3, hidden_sizes=(8,), batch_size=16,
                    buffer_capacity=600, learning_starts_batches=2, test_episodes=2, migration_period=2)


@functools.lru_cache(maxsize=None)
def step_fn(config):
    return jax.jit(lambda s: cerl.generation(s, config, TASK))


def leaves_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.fixture(scope="module")
def trajectory():
    """States and metrics of five generations from one seed."""
    state = cerl.init(jax.random.PRNGKey(0), CONFIG, TASK)
    states, metrics = [state], []
    for _ in range(5):
        state, m = step_fn(CONFIG)(state)
        states.append(state)
        metrics.append(jax.device_get(m))
    return states, metrics


def test_step_count_and_buffer_grow_by_exactly_the_valid_transitions(trajectory):
    states, metrics = trajectory
    total = 0
    for before, after, m in zip(states, states[1:], metrics):
        assert 0 < m.generation_steps <= (CONFIG.pop_size + CONFIG.rollout_size) * TASK.max_episode_steps
        total += int(m.generation_steps)
        assert int(m.env_steps) == total == int(after.env_steps)
        expected = min(int(before.buffer.size) + int(m.generation_steps), CONFIG.buffer_capacity)
        assert int(after.buffer.size) == expected == int(m.buffer_size)
        assert int(after.buffer.position) == total % CONFIG.buffer_capacity


def test_updates_follow_env_steps_once_the_buffer_is_ready(trajectory):
    states, metrics = trajectory
    owed = 0.0
    for before, after, m in zip(states, states[1:], metrics):
        ready = int(m.buffer_size) > CONFIG.min_buffer_size
        owed = owed + int(m.generation_steps) if ready else 0.0
        cycles = int(owed // CONFIG.policy_delay)
        owed -= cycles * CONFIG.policy_delay
        assert int(m.updates) == cycles * CONFIG.policy_delay
        np.testing.assert_array_equal(after.portfolio.steps - before.portfolio.steps, m.updates)
    assert sum(int(m.updates) for m in metrics) > 0


def test_learning_during_rollouts_trains_on_the_buffer_before_them_for_the_steps_owed(trajectory):
    """update_order="during_rollouts" (the original code): the updates of generation g use the buffer as it was
    before g's rollouts (the state's buffer plus the transitions pending from g-1), and as many updates as the env
    steps of the generations before g; a held member owes updates but runs none."""
    from cerl_jax import portfolio, replay
    from cerl_jax.cerl import task_networks
    _, metrics = trajectory
    config = CONFIG.replace(update_order="during_rollouts")
    step = jax.jit(lambda s, hold: cerl.generation(s, config, TASK, hold))
    train = jax.jit(lambda learners, buffer, key, n: portfolio.train(learners, buffer, key, n,
                                                                     task_networks(TASK, config), config)[0])
    state, owed, total = cerl.init(jax.random.PRNGKey(0), config, TASK), 0.0, 0
    for g in range(5):
        before = state
        state, m = step(state, False)
        total += int(m.generation_steps)
        seen = replay.add(state.buffer, *state.pending)  # every transition so far, as in the default order
        assert int(seen.size) == min(total, config.buffer_capacity) == int(m.buffer_size)
        assert int(seen.position) == total % config.buffer_capacity
        assert int(jnp.sum(state.pending[1])) == int(m.generation_steps)
        cycles = int(owed // config.policy_delay)
        assert int(m.updates) == cycles * config.policy_delay
        owed = owed - cycles * config.policy_delay + int(m.generation_steps) if int(m.buffer_size) > \
            config.min_buffer_size else 0.0
        np.testing.assert_allclose(float(state.update_debt), owed)
        # The learners equal a train on the old buffer with the generation's train key.
        trained = train(before.portfolio, replay.add(before.buffer, *before.pending),
                        jax.random.split(before.key, 6)[3], cycles)
        for field in ("actor", "critic", "target_actor", "target_critic", "steps"):
            for a, b in zip(jax.tree.leaves(getattr(trained, field)), jax.tree.leaves(getattr(state.portfolio, field))):
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        if g == 0:  # nothing trained yet: the first generation's rollouts are the same in both orders
            for name in ("fitness", "learner_value", "buffer_size", "env_steps"):
                np.testing.assert_array_equal(getattr(m, name), getattr(metrics[0], name))
    assert sum(int(m.updates) for m in metrics) > 0 and int(state.portfolio.steps[0]) > 0
    assert owed >= config.policy_delay
    held, m = step(state, True)
    assert int(m.updates) == 0 and leaves_equal(held, state)
    with pytest.raises(ValueError, match="lacks"):  # a state made for the other order says so before compiling
        cerl.generation(cerl.init(jax.random.PRNGKey(0), CONFIG, TASK), config, TASK)
    with pytest.raises(ValueError, match="holds"):  # and the other way round
        cerl.generation(cerl.init(jax.random.PRNGKey(0), config, TASK), CONFIG, TASK)


def test_cycles_inside_the_rollout_loop_are_the_same_cycles():
    """cycles_per_rollout_step moves the owed TD3 cycles into the rollout loop's steps (the rest after it): the
    same generations as training them beside the loop, whether the loop runs them all or leaves some."""
    beside = CONFIG.replace(update_order="during_rollouts")
    states = {}
    for per_step in (0, 1, 50):  # 50: more than any generation owes, so every cycle runs after the loop
        config = beside.replace(cycles_per_rollout_step=per_step)
        state, updates = cerl.init(jax.random.PRNGKey(0), config, TASK), []
        for _ in range(5):
            state, m = step_fn(config)(state)
            updates.append(int(m.updates))
        states[per_step] = state, updates
    base, base_updates = states[0]
    # Episodes of the point task last up to 12 steps: at one cycle per step the loop runs some cycles, not all.
    assert max(base_updates) > 12 * CONFIG.policy_delay
    for per_step in (1, 50):
        state, updates = states[per_step]
        assert updates == base_updates
        for a, b in zip(jax.tree.leaves(state.portfolio), jax.tree.leaves(base.portfolio)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
        for a, b in zip(jax.tree.leaves(state.population), jax.tree.leaves(base.population)):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match='cycles_per_rollout_step.*update_order="during_rollouts"'):
        CONFIG.replace(cycles_per_rollout_step=2)
    # In a sweep (vmapped members owing different cycles, one of them held) the members train the same way too.
    swept = {}
    for per_step in (0, 1):
        config = beside.replace(cycles_per_rollout_step=per_step)
        states = sweep.init(config, TASK, sweep.grid(config, seeds=[3, 4]))
        swept[per_step] = jax.jit(lambda s: sweep.run(s, config, TASK, 5, 280))(states)
    for a, b in zip(jax.tree.leaves(swept[1]), jax.tree.leaves(swept[0])):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    metrics = swept[0][1]
    updates, generations = np.asarray(metrics.updates), np.asarray(metrics.generation)
    assert updates.max() > 12 * CONFIG.policy_delay and (updates[:, 0] != updates[:, 1]).any()
    assert generations[-1, 0] < generations[-1, 1]  # the first member reached the budget first and held


@pytest.mark.parametrize("order, per_step", [("after_rollouts", 0), ("during_rollouts", 0), ("during_rollouts", 2)])
def test_a_donated_generation_needs_no_second_buffer(order, per_step):
    """XLA writes the buffer in place in either update order, and with the cycles inside the rollout loop: the
    compiled generation's scratch memory is far below the buffer's bytes (a copy would add a whole buffer)."""
    config = CONFIG.replace(buffer_capacity=100_000, update_order=order, cycles_per_rollout_step=per_step)
    state = cerl.init(jax.random.PRNGKey(0), config, TASK)
    compiled = jax.jit(lambda s: cerl.generation(s, config, TASK), donate_argnums=0).lower(state).compile()
    buffer_bytes = sum(x.nbytes for x in jax.tree.leaves(state.buffer))
    assert compiled.memory_analysis().temp_size_in_bytes < 0.25 * buffer_bytes


def test_elites_survive_unchanged(trajectory):
    states, metrics = trajectory
    e = CONFIG.num_elites
    for before, after, m in zip(states, states[1:], metrics):
        elites = population.rank(jnp.asarray(m.fitness))[:e]
        for slot, member in enumerate(np.asarray(elites)):
            assert leaves_equal(jax.tree.map(lambda x: x[slot], after.population),
                                jax.tree.map(lambda x: x[member], before.population))


def test_migrated_members_equal_the_learner_actors(trajectory):
    states, metrics = trajectory
    for after, m in zip(states[1:], metrics):
        learners = [jax.tree.map(lambda x: x[i], after.portfolio.actor) for i in range(CONFIG.num_learners)]
        members = [jax.tree.map(lambda x: x[j], after.population) for j in range(CONFIG.pop_size)]
        found = [any(leaves_equal(a, p) for p in members[CONFIG.num_elites:]) for a in learners]
        if int(m.generation) % CONFIG.migration_period == 0:
            assert all(found)


def test_allocation_fills_b_slots_and_learner_statistics_count_rollouts(trajectory):
    states, metrics = trajectory
    for before, after, m in zip(states, states[1:], metrics):
        assert after.allocation.shape == (CONFIG.rollout_size,)
        assert np.all((after.allocation >= 0) & (after.allocation < CONFIG.num_learners))
        np.testing.assert_allclose(np.sum(m.learner_share), 1.0, rtol=1e-6)
        counts = np.bincount(np.asarray(before.allocation), minlength=CONFIG.num_learners)
        np.testing.assert_array_equal(after.portfolio.count - before.portfolio.count, counts)


def test_champion_score_is_tested_and_best_is_tracked(trajectory):
    states, metrics = trajectory
    scores = [float(m.champion_score) for m in metrics]
    assert all(np.isfinite(scores))
    np.testing.assert_allclose(float(states[-1].best_score), max(scores))
    # Concurrent testing: each generation tests the champion selected at the end of the previous one.
    for before, after, m in zip(states, states[1:], metrics):
        assert int(m.champion_steps) == int(before.env_steps)
        best = int(np.argmax(m.fitness))
        assert leaves_equal(after.champion, jax.tree.map(lambda x: x[best], before.population))


def test_sequential_test_scores_this_generations_champion():
    config = CONFIG.replace(concurrent_test=False)
    state = cerl.init(jax.random.PRNGKey(0), config, TASK)
    before = state
    state, m = step_fn(config)(state)
    assert int(m.champion_steps) == int(m.env_steps)
    # The champion tested after learning is this generation's fittest member.
    best = jax.tree.map(lambda x: x[int(np.argmax(m.fitness))], before.population)
    assert leaves_equal(state.champion, best)
    assert np.isfinite(float(m.champion_score)) and m.learner_test.shape == (config.num_learners,)


@pytest.mark.parametrize("concurrent", [True, False])
def test_testing_every_other_generation_leaves_training_unchanged(trajectory, concurrent):
    """test_every=2: generations 2 and 4 log NaN test scores and step no test episode; training is identical."""
    states, metrics = trajectory
    config = CONFIG.replace(test_every=2, concurrent_test=concurrent)
    state = cerl.init(jax.random.PRNGKey(0), config, TASK)
    best = []
    for g in range(1, 5):
        state, m = step_fn(config)(state)
        assert np.isnan(m.champion_score) == (g % 2 == 0) and np.all(np.isnan(m.learner_test) == (g % 2 == 0))
        if concurrent:  # the same batch and keys: the training rollouts and updates match the every-generation run
            ref = metrics[g - 1]
            for name in ("env_steps", "fitness", "learner_value", "critic_loss", "buffer_size"):
                np.testing.assert_array_equal(getattr(m, name), getattr(ref, name))
            if g % 2:
                np.testing.assert_array_equal(m.champion_score, ref.champion_score)
        best.append(float(np.nanmax([float(m.champion_score), *best, -np.inf])))
    assert float(state.best_score) == best[-1]  # untested generations never change the best


def test_inactive_envs_take_no_step():
    from cerl_jax import rollout
    from cerl_jax.cerl import task_networks
    nets = task_networks(TASK, CONFIG)
    actors = jax.vmap(lambda k: nets.init_actor(k, TASK.obs_size))(jax.random.split(jax.random.PRNGKey(1), 4))
    key, noise = jax.random.PRNGKey(2), jnp.full(4, 0.1)
    every = rollout.run_episodes(TASK, nets, actors, key, noise)
    some = rollout.run_episodes(TASK, nets, actors, key, noise, active=jnp.array([True, False, True, False]))
    np.testing.assert_array_equal(some.lengths, every.lengths * jnp.array([1, 0, 1, 0]))
    np.testing.assert_array_equal(some.returns, every.returns * jnp.array([1, 0, 1, 0]))
    assert not some.valid[:, 1].any() and np.array_equal(some.valid[:, 0], every.valid[:, 0])


def test_loop_steps_count_the_loop_and_the_generation_logs_its_loops(monkeypatch):
    from cerl_jax import rollout
    from cerl_jax.cerl import task_networks
    nets = task_networks(TASK, CONFIG)
    actors = jax.vmap(lambda k: nets.init_actor(k, TASK.obs_size))(jax.random.split(jax.random.PRNGKey(1), 6))
    episodes = rollout.run_episodes(TASK, nets, actors, jax.random.PRNGKey(2), jnp.full(6, 0.5),
                                    beside=(lambda n: n + 1, jnp.zeros((), jnp.int32)))
    # `beside` runs once in each loop step, so it counts them
    assert int(episodes.loop_steps) == int(episodes.beside) == int(np.max(episodes.lengths))
    assert int(rollout.run_episodes(TASK, nets, actors, jax.random.PRNGKey(2), 0.5, active=False).loop_steps) == 0
    batches = []  # the generation's rollout batches, run eagerly so that their lengths can be kept

    def recording(*args, **kwargs):
        batches.append(real(*args, **kwargs))
        return batches[-1]
    real = rollout.run_episodes
    monkeypatch.setattr(rollout, "run_episodes", recording)
    for concurrent_test in (True, False):
        # no updates: run eagerly they would take most of a minute, and the loop steps do not depend on them
        config = CONFIG.replace(concurrent_test=concurrent_test, updates_per_step=0.0)
        batches.clear()
        with jax.disable_jit():
            _, m = cerl.generation(cerl.init(jax.random.PRNGKey(3), config, TASK), config, TASK)
        assert len(batches) == (1 if concurrent_test else 2)  # with the tests apart, their own loop
        assert int(m.rollout_steps) == sum(int(np.max(batch.lengths)) for batch in batches) > 0


def test_sweep_of_two_seeds_equals_separate_runs():
    members = sweep.grid(CONFIG, seeds=[3, 4], overrides={"ucb_c": [0.0, 5.0]})
    assert [(m["seed"], m["ucb_c"]) for m in members] == [(3, 0.0), (3, 5.0), (4, 0.0), (4, 5.0)]
    states = sweep.init(CONFIG, TASK, members)
    swept, swept_metrics = jax.jit(lambda s: sweep.run(s, CONFIG, TASK, 2))(states)
    for i in (0, 3):
        hp = cerl.Hyperparams.from_config(CONFIG.replace(ucb_c=members[i]["ucb_c"]))
        alone = cerl.init(jax.random.PRNGKey(members[i]["seed"]), CONFIG, TASK, hp)
        for g in range(2):
            alone, alone_metrics = step_fn(CONFIG)(alone)
            member_metrics = jax.tree.map(lambda x: x[g, i], swept_metrics)
            for a, b in zip(jax.tree.leaves(alone_metrics), jax.tree.leaves(member_metrics)):
                np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
        for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(jax.tree.map(lambda x: x[i], swept))):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_sweep_members_hold_once_they_reach_the_budget():
    members = sweep.grid(CONFIG, seeds=[3, 4])
    states = sweep.init(CONFIG, TASK, members)
    states = states.replace(env_steps=jnp.array([0, 200], jnp.int32))  # member 1 starts near the budget
    run = jax.jit(lambda s, budget: sweep.run(s, CONFIG, TASK, 4, budget))
    free, free_metrics = run(states, 10 ** 6)
    steps = np.asarray(free_metrics.env_steps)
    budget = int(steps[0, 1])  # member 1 reaches it in its first generation, member 0 in its fourth
    assert steps[2, 0] < budget <= steps[3, 0]
    held, metrics = run(states, budget)
    assert list(np.asarray(metrics.generation[:, 1])) == [1, 1, 1, 1]  # a held member repeats its generation
    assert list(np.asarray(metrics.generation[:, 0])) == [1, 2, 3, 4]
    np.testing.assert_array_equal(metrics.env_steps[:, 1], budget)
    assert not np.any(metrics.generation_steps[1:, 1]) and not np.any(metrics.updates[1:, 1])
    # A held member steps no env, so its rollout loop runs no step.
    assert not np.any(metrics.rollout_steps[1:, 1]) and np.all(metrics.rollout_steps[:, 0] > 0)
    assert np.all(np.isnan(metrics.champion_score[1:, 1])) and not np.any(metrics.nonfinite)
    # Member 1 is as after its one generation, buffer included; member 0 as in the run without a budget.
    alone = step_fn(CONFIG)(jax.tree.map(lambda x: x[1], states))[0]
    for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(jax.tree.map(lambda x: x[1], held))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    assert leaves_equal(jax.tree.map(lambda x: x[0], held), jax.tree.map(lambda x: x[0], free))


@pytest.mark.parametrize("algorithm", ["cerl", "cerl_sequential_test", "td3", "ea"])
def test_start_states_drawn_apart_give_the_same_generations(algorithm):
    config = {"cerl": CONFIG, "cerl_sequential_test": CONFIG.replace(concurrent_test=False)}.get(algorithm)
    config = config or baselines.configure(algorithm, CONFIG)
    states = sweep.init(config, TASK, sweep.grid(config, seeds=[5, 6]))
    states = states.replace(env_steps=jnp.array([0, 150], jnp.int32))  # member 1 holds after a generation or two
    inside = jax.jit(lambda s: sweep.run(s, config, TASK, 3, 160))(states)
    starts = jax.jit(lambda s: sweep.next_starts(s, config, TASK, 3))(states)
    assert jax.tree.leaves(starts)[0].shape[:3] == (3, 2, cerl.batch_size(config))
    apart = jax.jit(lambda s, x: sweep.run(s, config, TASK, 3, 160, x))(states, starts)
    for a, b in zip(jax.tree.leaves(inside), jax.tree.leaves(apart)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="start states"):
        one = jax.tree.map(lambda x: x[0, 0, :2], starts)
        cerl.generation(jax.tree.map(lambda x: x[0], states), config, TASK, starts=one)


def test_sweep_rejects_shape_changing_or_invalid_values():
    with pytest.raises(ValueError, match="pop_size"):
        sweep.grid(CONFIG, [0], {"pop_size": [4, 6]})
    with pytest.raises(ValueError, match="value_alpha"):
        sweep.grid(CONFIG, [0], {"value_alpha": [0.5, 2.0]})
    with pytest.raises(ValueError, match="entries"):
        sweep.grid(CONFIG, [0], {"gammas": [(0.9,)]})
    with pytest.raises(ValueError, match="seeds lists 3 more than once"):
        sweep.grid(CONFIG, [3, 4, 3])
    with pytest.raises(ValueError, match="ucb_c lists 0.9 more than once"):
        sweep.grid(CONFIG, [0], {"ucb_c": [0.9, 5.0, 0.9]})


@pytest.mark.parametrize("algorithm", ["td3", "ea"])
def test_baselines_are_configurations_of_the_same_generation(algorithm):
    config = baselines.configure(algorithm, CONFIG)
    state = cerl.init(jax.random.PRNGKey(1), config, TASK)
    state, m = step_fn(config)(state)
    assert np.isfinite(float(m.champion_score)) and int(m.generation_steps) > 0
    if algorithm == "td3":
        assert state.population is None and config.num_learners == 1
        assert int(m.generation_steps) <= TASK.max_episode_steps  # one learner episode per generation
    else:
        assert state.portfolio is None and state.buffer is None
        assert int(m.generation_steps) <= CONFIG.pop_size * TASK.max_episode_steps


def test_td3_baseline_can_step_several_episodes_per_generation():
    config = baselines.configure("td3", CONFIG, 0.99, td3_episodes=3)
    assert (config.pop_size, config.rollout_size) == (0, 3)
    state, stored = cerl.init(jax.random.PRNGKey(2), config, TASK), 0
    for generation in range(1, 4):
        state, m = step_fn(config)(state)
        stored += int(m.generation_steps)
        assert int(m.learner_count[0]) == 3 * generation  # three learner rollouts per generation
        assert 3 <= int(m.generation_steps) <= 3 * TASK.max_episode_steps
        assert int(m.buffer_size) == stored
    with pytest.raises(ValueError, match="td3_episodes"):
        baselines.configure("td3", CONFIG, td3_episodes=0)
    with pytest.raises(ValueError, match="td3 baseline only"):
        baselines.configure("erl", CONFIG, td3_episodes=2)
    for algorithm in ("cerl", "ea"):  # their discounts are config.gammas (none for ea), not the baselines' gamma
        with pytest.raises(ValueError, match="td3 and erl baselines only"):
            baselines.configure(algorithm, CONFIG, gamma=0.9)


def test_sigmoid_space_clip_keeps_the_learner_rollouts_in_the_originals_range():
    """noisy_action_clip="sigmoid_space" (the original's defect): the learner rollouts' actions are clipped to
    [low + low * (high - low), low + high * (high - low)], on point's first action (bounds +-0.5) [-1, 0]: never
    positive. Only the learner slots of the batch are clipped so; the task still clips what it steps."""
    from cerl_jax import networks, rollout
    np.testing.assert_allclose(networks.sigmoid_space_bounds(-0.4, 0.4), (-0.72, -0.08), rtol=1e-6)  # Humanoid
    low, high = networks.sigmoid_space_bounds(TASK.action_low, TASK.action_high)
    np.testing.assert_allclose(np.stack([low, high]), [[-1.0, -3.0], [0.0, 1.0]])
    td3 = baselines.configure("td3", CONFIG, 0.99, td3_episodes=3).replace(action_squash="sigmoid",
                                                                          exploration_noise=0.5)
    stored = {}
    for clip in ("bounds", "sigmoid_space"):
        config = td3.replace(noisy_action_clip=clip)
        state = cerl.init(jax.random.PRNGKey(4), config, TASK)
        for _ in range(3):
            state, _ = step_fn(config)(state)
        stored[clip] = np.asarray(state.buffer.data.action[:int(state.buffer.size)])
    assert stored["bounds"][:, 0].max() > 0.1 and stored["bounds"].min() >= -1.0  # the task's bounds
    first, second = stored["sigmoid_space"].T
    assert first.max() <= 0.0 and first.min() >= -1.0 and second.min() < -1.0  # recorded before the task's clip
    # In a CERL batch only the learner slots (k to k + b) take those bounds; the population and the tests keep
    # the task's.
    config = CONFIG.replace(action_squash="sigmoid", noisy_action_clip="sigmoid_space")
    nets = cerl.task_networks(TASK, config)
    k, b = config.pop_size, config.rollout_size
    per_env_low, per_env_high = cerl._rollout_action_bounds(config, nets, k + b + 9)
    np.testing.assert_array_equal(per_env_high[:, 0], [0.5] * k + [0.0] * b + [0.5] * 9)
    np.testing.assert_array_equal(per_env_low[:, 1], [-1.0] * k + [-3.0] * b + [-1.0] * 9)
    assert cerl._rollout_action_bounds(CONFIG, nets, k + b) is None
    actors = jax.vmap(lambda key: nets.init_actor(key, TASK.obs_size))(jax.random.split(jax.random.PRNGKey(5), 2))
    bounds = (jnp.stack([nets.low, low]), jnp.stack([nets.high, high]))  # env 1 alone clipped the original's way
    clipped = rollout.run_episodes(TASK, nets, actors, jax.random.PRNGKey(6), 0.5, action_bounds=bounds)
    plain = rollout.run_episodes(TASK, nets, actors, jax.random.PRNGKey(6), 0.5)
    valid = np.asarray(plain.valid[:, 0])
    np.testing.assert_array_equal(clipped.transitions.action[:, 0][valid], plain.transitions.action[:, 0][valid])
    assert float(jnp.max(jnp.where(clipped.valid[:, 1], clipped.transitions.action[:, 1, 0], -9.0))) <= 0.0
    with pytest.raises(ValueError, match='noisy_action_clip.*action_squash="sigmoid"'):
        CERLConfig(noisy_action_clip="sigmoid_space")
    with pytest.raises(ValueError, match="noisy_action_clip"):
        CERLConfig(noisy_action_clip="sigmoid")


def test_nonfinite_transitions_are_flagged_or_dropped():
    """A task whose reward turns NaN: flagged by default, left out of the buffer with drop_nonfinite_transitions."""
    import dataclasses

    def step(state, action):
        nxt = TASK.step(state, action)
        return nxt.replace(reward=jnp.where(nxt.obs[2] > nxt.obs[0], jnp.nan, nxt.reward))

    task = dataclasses.replace(TASK, step=step)
    for drop in (False, True):
        config = CONFIG.replace(drop_nonfinite_transitions=drop, pop_size=0, rollout_size=6, concurrent_test=False)
        state = cerl.init(jax.random.PRNGKey(0), config, task)
        state, m = jax.jit(lambda s: cerl.generation(s, config, task))(state)
        flags = dict(zip(cerl.NONFINITE_SOURCES, np.asarray(m.nonfinite)))
        if drop:
            assert not any(flags.values()) and int(m.dropped_transitions) > 0
            assert int(state.buffer.size) == int(m.generation_steps) - int(m.dropped_transitions)
            assert np.all(np.isfinite(state.buffer.data.reward))
            # A NaN step ends its episode, so each of the b episodes drops at most its last step.
            assert int(m.dropped_transitions) <= config.rollout_size
            assert not np.isnan(state.best_score)  # a NaN test score never becomes the best
        else:
            assert flags["transitions"] and flags["returns"]
            assert int(state.buffer.size) == int(m.generation_steps)


def test_integration_on_a_real_brax_task():
    """Two generations of CERL on brax hopper (MJX physics) with tiny settings: finite, counted, buffered."""
    task = envs.make("hopper", max_episode_steps=20)
    config = CONFIG.replace(pop_size=4, rollout_size=2, test_episodes=1, buffer_capacity=400)
    state = cerl.init(jax.random.PRNGKey(0), config, task)
    run = jax.jit(lambda s: cerl.run(s, config, task, 2))
    state, m = run(state)
    assert not np.any(m.nonfinite)
    assert int(state.env_steps) == int(np.sum(m.generation_steps)) > 0
    assert int(state.buffer.size) == min(int(state.env_steps), config.buffer_capacity)
    assert np.all(m.generation_steps <= (config.pop_size + config.rollout_size) * 20)
    assert np.all(np.isfinite(m.champion_score)) and np.all(np.isfinite(m.fitness))
    stored = state.buffer.data.action[: int(state.buffer.size)]
    assert np.all(np.abs(stored) <= 1.0 + 1e-6)  # hopper's actuators are bounded by +-1
