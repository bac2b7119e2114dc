import jax, jax.numpy as jnp
from cerl_jax import CERLConfig, make_networks, portfolio, replay, population, allocation

config = CERLConfig(hidden_sizes=(64, 64), batch_size=32, buffer_capacity=10_000)
nets = make_networks(action_size=2, action_low=-1.0, action_high=1.0, hidden_sizes=config.hidden_sizes)

# A portfolio of TD3 learners, one per discount, updated as one vmapped function.
learners = portfolio.init_portfolio(jax.random.PRNGKey(0), nets, obs_size=4, config=config)

# The shared replay ring buffer, filled from a batch of transitions with a validity mask.
example = replay.Transition(jnp.zeros(4), jnp.zeros(2), jnp.zeros(()), jnp.zeros(4), jnp.zeros((), bool), jnp.zeros((), bool))
buffer = replay.init(example, config.buffer_capacity)
n = 500
batch = replay.Transition(jax.random.normal(jax.random.PRNGKey(1), (n, 4)), jnp.zeros((n, 2)), jnp.ones(n),
                          jax.random.normal(jax.random.PRNGKey(2), (n, 4)), jnp.zeros(n, bool), jnp.zeros(n, bool))
buffer = replay.add(buffer, batch, mask=jnp.arange(n) < 400)  # the last 100 rows are past an episode's end
learners, info = jax.jit(lambda l, b, k: portfolio.train(l, b, k, 10, nets, config))(learners, buffer, jax.random.PRNGKey(3))
print("buffer size", int(buffer.size), "critic loss per learner", info.critic_loss)

# Evolution on a stacked population of actors, and the UCB resource manager.
pop = jax.vmap(lambda k: nets.init_actor(k, 4))(jax.random.split(jax.random.PRNGKey(4), config.pop_size))
fitness = jnp.arange(config.pop_size, dtype=jnp.float32)
pop, inherited = jax.jit(lambda k, p, f: population.evolve(k, p, f, config))(jax.random.PRNGKey(5), pop, fitness)
slots = allocation.sample_allocation(jax.random.PRNGKey(6), learners.value, learners.count + 1, config.ucb_c,
                                     config.rollout_size)
print("elites keep their fitness", inherited[:config.num_elites], "rollout slots", slots)
