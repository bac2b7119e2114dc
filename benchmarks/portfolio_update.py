"""Learner updates per second of the TD3 portfolio at the paper's sizes (Humanoid 244/17, 400-300, batch 256)."""
import argparse
import json
import time

import jax
import jax.numpy as jnp

from cerl_jax import portfolio, replay
from cerl_jax.config import CERLConfig
from cerl_jax.networks import make_networks


def paper_sized(learners: int = 4, obs: int = 244, act: int = 17, capacity: int = 100_000):
    """(config, networks, stacked learners, a full buffer of random transitions) at the paper's sizes."""
    gammas = tuple(jnp.resize(jnp.array([0.9, 0.99, 0.997, 0.9995]), (learners,)).tolist())
    config = CERLConfig(gammas=gammas, buffer_capacity=capacity)
    nets = make_networks(act, -1.0, 1.0, config.hidden_sizes)
    portfolio_state = portfolio.init_portfolio(jax.random.PRNGKey(0), nets, obs, config)
    ks = jax.random.split(jax.random.PRNGKey(1), 5)
    data = replay.Transition(jax.random.normal(ks[0], (capacity, obs)),
                             jax.random.uniform(ks[1], (capacity, act), minval=-1),
                             jax.random.normal(ks[2], (capacity,)), jax.random.normal(ks[3], (capacity, obs)),
                             jnp.zeros(capacity, bool), jnp.zeros(capacity, bool))
    buf = replay.ReplayBuffer(data, jnp.zeros((), jnp.int32), jnp.asarray(capacity, jnp.int32))
    return config, nets, portfolio_state, buf


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--learners", type=int, default=4)
    p.add_argument("--steps", type=int, default=4000, help="update steps per learner")
    p.add_argument("--obs", type=int, default=244)
    p.add_argument("--act", type=int, default=17)
    p.add_argument("--capacity", type=int, default=100_000)
    p.add_argument("--traced", action="store_true",
                   help="the cycle count a traced value, as in a generation (default: known to the compiler)")
    p.add_argument("--chunk", type=int, default=None,
                   help=f"cycles per chunk of a traced count (default: {portfolio.CYCLES_PER_CHUNK})")
    a = p.parse_args()
    if a.chunk:
        portfolio.CYCLES_PER_CHUNK = a.chunk
    config, nets, learners, buf = paper_sized(a.learners, a.obs, a.act, a.capacity)
    cycles = a.steps // config.policy_delay
    # The buffer is an argument of the compiled program, as in a generation; a constant of it (as in the
    # baseline) would be copied into the program, which at 1M Humanoid transitions (2 GB) takes minutes.
    if a.traced:
        counted = jax.jit(lambda l, b, k, n: portfolio.train(l, b, k, n, nets, config)[0])
        train = lambda l, k: counted(l, buf, k, jnp.int32(cycles))
    else:
        compiled = jax.jit(lambda l, b, k: portfolio.train(l, b, k, cycles, nets, config)[0])
        train = lambda l, k: compiled(l, buf, k)
    t = time.time()
    learners = jax.block_until_ready(train(learners, jax.random.PRNGKey(2)))
    compile_s = time.time() - t
    t = time.time(); jax.block_until_ready(train(learners, jax.random.PRNGKey(3))); dt = time.time() - t
    steps = cycles * config.policy_delay
    print(json.dumps(dict(impl="cerl_jax", learners=a.learners, device=jax.devices()[0].device_kind,
                          traced=a.traced, chunk=portfolio.CYCLES_PER_CHUNK if a.traced else None,
                          compile_s=round(compile_s, 1), scan_steps_per_s=round(steps / dt),
                          learner_updates_per_s=round(a.learners * steps / dt))))


if __name__ == "__main__":
    main()
