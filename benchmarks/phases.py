"""A late-training CERL generation taken apart: the rollout loop, the buffer insert, the updates, evolution and
the host's logging, each timed alone, against the whole generation, on a task whose episodes last their limit."""
import argparse
import contextlib
import dataclasses
import functools
import json
import pathlib
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from cerl_jax import cerl, champion, population, portfolio, replay, rollout
from cerl_jax.config import CERLConfig
from cerl_jax.run_folder import MetricsLog

WAYS = ("after", "during", "inside")  # the update orders of `_generations`


def make_task(name: str, backend=None, max_episode_steps=None, unroll: bool = False, line_search=None, **kwargs):
    """`envs.make`; with `unroll` and no `line_search`, an MJX task's line search is MJX's scan (it unrolls too)."""
    if line_search is None and unroll and (backend or envs.TASK_BACKENDS.get(name, ("",))[0]) == "mjx":
        line_search = "scan"
    return envs.make(name, backend, max_episode_steps, line_search=line_search, **kwargs)


def never_ending(task):
    """The task with termination switched off: every episode runs to the step limit (the physics is unchanged)."""
    def step(state, action):
        state = task.step(state, action)
        return state.replace(done=jnp.zeros_like(state.done))

    return dataclasses.replace(task, step=step)


def seconds(fn, *args, repeats: int = 3):
    """(first call incl. compile, fastest of `repeats` later calls) in seconds; `fn` must not donate `args`."""
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return first, min(times)


def seconds_chained(fn, carry, *args, repeats: int = 3):
    """As `seconds` for an `fn(carry, *args)` that donates `carry` and returns the next one first."""
    start = time.perf_counter()
    carry = jax.block_until_ready(fn(carry, *args))[0]
    first, times = time.perf_counter() - start, []
    for _ in range(repeats):
        start = time.perf_counter()
        carry = jax.block_until_ready(fn(carry, *args))[0]
        times.append(time.perf_counter() - start)
    return (first, min(times)), carry


def full_buffer(config: CERLConfig, task, key):
    """A buffer filled to capacity with random transitions of the task's sizes."""
    n, ks = config.buffer_capacity, jax.random.split(key, 4)
    data = replay.Transition(jax.random.normal(ks[0], (n, task.obs_size)),
                             jax.random.uniform(ks[1], (n, task.action_size), minval=-0.4, maxval=0.4),
                             jax.random.normal(ks[2], (n,)), jax.random.normal(ks[3], (n, task.obs_size)),
                             jnp.zeros(n, bool), jnp.zeros(n, bool))
    return replay.ReplayBuffer(data, jnp.zeros((), jnp.int32), jnp.asarray(n, jnp.int32))


def on_side_stream(fn, static_argnums=()):
    """`fn` (e.g. `portfolio.train`) issued on a second GPU stream (`compute_on`), so that XLA may run it beside the
    rollout loop; needs XLA_FLAGS=--xla_gpu_experimental_stream_annotation=true, and does nothing on a CPU."""
    import inspect
    from jax.experimental import compute_on as co
    transform = "out_memory_spaces" in inspect.signature(co.compute_on).parameters  # jax >= 0.11

    def wrapped(*args):
        if not transform:  # jax < 0.11: a context manager
            with co.compute_on("gpu_stream:1"):
                return jax.jit(fn, static_argnums=static_argnums)(*args)
        static = {i: args[i] for i in static_argnums}  # a transform of a function of arrays only

        def of_arrays(*arrays):
            rest = iter(arrays)
            return fn(*(static[i] if i in static else next(rest) for i in range(len(args))))

        return co.compute_on(of_arrays, compute_type="gpu_stream:1", out_memory_spaces=jax.memory.Space.Device)(
            *(a for i, a in enumerate(args) if i not in static))

    return wrapped


@contextlib.contextmanager
def unrolled_loops(enabled: bool = True):
    """Within it, `lax.scan` and `lax.fori_loop` of a static length trace fully unrolled (the same computation);
    with `enabled` False it changes nothing."""
    if not enabled:
        yield
        return
    scan, fori_loop = jax.lax.scan, jax.lax.fori_loop

    def static(*bounds):
        return all(isinstance(b, int) for b in bounds)

    def unrolled_fori_loop(lower, upper, body, init, **kwargs):
        return fori_loop(lower, upper, body, init, **(dict(kwargs, unroll=True) if static(lower, upper) else kwargs))

    jax.lax.scan, jax.lax.fori_loop = functools.partial(scan, unroll=True), unrolled_fori_loop
    try:
        yield
    finally:
        jax.lax.scan, jax.lax.fori_loop = scan, fori_loop


class PrintedTimes(dict):
    """{phase: (first s, best s)} that prints each phase as it is measured, so a run cut short shows what it got."""

    def __setitem__(self, name, value):
        super().__setitem__(name, value)
        print(f"{name}: {value[0]:.3f} s first call, {value[1]:.4f} s after", flush=True)


def measure(task, config: CERLConfig, repeats: int = 3, generation_only: bool = False, ways=WAYS,
            unroll: bool = False) -> dict:
    """Seconds of each phase of one generation in which every episode runs `max_episode_steps` steps; `unroll`
    traces the generations' loops of a static length unrolled (`unrolled_loops`)."""
    task = never_ending(task)
    nets = cerl.task_networks(task, config)
    limit = cerl.episode_limit(config, task)
    k, b = config.pop_size, config.rollout_size
    tested = (1 + config.num_learners) * config.test_episodes
    state = cerl.init(jax.random.PRNGKey(0), config, task)
    state = state.replace(buffer=full_buffer(config, task, jax.random.PRNGKey(1)))
    actors = jax.vmap(lambda key: nets.init_actor(key, task.obs_size))(jax.random.split(jax.random.PRNGKey(2),
                                                                                       k + b + tested))
    noise = jnp.concatenate([jnp.zeros(k), jnp.full(b, config.exploration_noise), jnp.zeros(tested)])
    times, steps = PrintedTimes(), (k + b) * limit
    if generation_only:
        _generations(state, config, task, repeats, times, ways, unroll)
        return dict(task=task.name, backend=task.backend, device=jax.devices()[0].device_kind, env_steps=steps,
                    updates=int(steps * config.updates_per_step), phases=_rounded(times))

    def episodes(acts, nse):
        return rollout.run_episodes(task, nets, acts, jax.random.PRNGKey(3), nse, collect=k + b, max_steps=limit)

    roll = jax.jit(episodes)
    times["rollout loop, training and test envs"] = seconds(roll, actors, noise, repeats=repeats)
    first = jax.tree.map(lambda x: x[:k + b], actors)
    times["rollout loop, training envs only"] = seconds(roll, first, noise[:k + b], repeats=repeats)
    flat, valid = roll(first, noise[:k + b]).flat_transitions()
    add = jax.jit(lambda buffer, rows, mask: (replay.add(buffer, rows, mask),), donate_argnums=0)
    times["buffer insert"], buffer = seconds_chained(add, state.buffer, flat, valid, repeats=repeats)
    state = state.replace(buffer=buffer)
    cycles = int(steps * config.updates_per_step) // config.policy_delay
    train = jax.jit(lambda learners, buffer, key: portfolio.train(learners, buffer, key, cycles, nets, config)[0])
    times["updates, cycle count known to the compiler"] = seconds(train, state.portfolio, state.buffer,
                                                                  jax.random.PRNGKey(4), repeats=repeats)
    # In a generation the count is a traced value: each cycle's loop test then waits on the device.
    counted = jax.jit(lambda learners, buffer, key, n: portfolio.train(learners, buffer, key, n, nets, config)[0])
    times["updates, cycle count traced (as in a generation)"] = seconds(
        counted, state.portfolio, state.buffer, jax.random.PRNGKey(4), jnp.int32(cycles), repeats=repeats)
    fitness = jnp.arange(k, dtype=jnp.float32)
    evolve = jax.jit(lambda key, pop: (champion.select(pop, fitness), population.evolve(key, pop, fitness, config)))
    times["selection and evolution"] = seconds(evolve, jax.random.PRNGKey(5), state.population, repeats=repeats)
    state, whole = _generations(state, config, task, repeats, times, ways, unroll)
    metrics = jax.device_get(whole(state)[1])
    stacked = jax.tree.map(lambda x: np.asarray(x)[None, None], metrics)  # (generations, members, ...)
    with tempfile.TemporaryDirectory() as folder:
        log = MetricsLog(pathlib.Path(folder), [dict(seed=0)], 0, [0])
        start = time.perf_counter()
        log.append(stacked, [0.0])
        log.sync()
        times["host: metrics.csv, timing.csv, TensorBoard"] = (0.0, time.perf_counter() - start)
        log.close()
    return dict(task=task.name, backend=task.backend, device=jax.devices()[0].device_kind, env_steps=steps,
                updates=cycles * config.policy_delay, envs=dict(training=k + b, tested=tested),
                loop_steps=limit, phases=_rounded(times))


def _rounded(times: dict) -> dict:
    return {n: dict(first_s=round(f, 3), s=round(s, 4)) for n, (f, s) in times.items()}


def _generations(state, config: CERLConfig, task, repeats: int, times: dict, ways=WAYS, unroll: bool = False):
    """Time the whole generation in each of `ways`: after or during the rollouts, or inside the rollout loop (the
    updates owed are set to a full generation's, and spread evenly over the loop's steps); returns the last way's
    state and compiled generation (the state of the ways before was donated to them)."""
    limit = cerl.episode_limit(config, task)
    steps = (config.pop_size + config.rollout_size) * limit
    per_step = -(-int(steps * config.updates_per_step) // config.policy_delay // limit)  # ceil(cycles / steps)
    during = config.replace(update_order="during_rollouts")
    named = dict(after=("whole generation", config),
                 during=("whole generation, learning during the rollouts", during),
                 inside=(f"whole generation, learning inside the rollout loop ({per_step} cycles per step)",
                         during.replace(cycles_per_rollout_step=per_step)))
    for name, cfg in (named[way] for way in ways):
        name += ", unrolled" if unroll else ""
        order = cfg.update_order
        waits = cerl.keeps_pending(cfg)  # whether the state carries the transitions waiting
        if waits != (state.pending is not None):
            state = state.replace(pending=cerl.no_pending(cfg, task) if waits else None)
        # A late generation of either order runs the same number of updates: one per env step.
        owed = 0.0 if order == "after_rollouts" else float(steps * config.updates_per_step)
        start = time.perf_counter()
        with unrolled_loops(unroll):
            whole = jax.jit(lambda s: cerl.generation(s, cfg, task), donate_argnums=0).lower(state).compile()
        compile_s = time.perf_counter() - start
        # Async calls XLA made of work on another stream (call-start instructions of the optimised program).
        async_calls = whole.as_text().count("call-start(")
        (first, best), state = seconds_chained(lambda s: whole(s.replace(update_debt=jnp.float32(owed))), state,
                                               repeats=repeats)
        times[name] = (first + compile_s, best)
        if async_calls:
            print(f"{name}: {async_calls} async call(s) on another stream", flush=True)
    return state, whole


def table(result: dict) -> str:
    """Markdown rows: each phase's time and its share of the first whole generation measured."""
    whole = next(t["s"] for name, t in result["phases"].items() if name.startswith("whole generation"))
    lines = [f"| phase ({result['device']}, {result['task']}, {result['env_steps']:,} env steps, "
             f"{result['updates']:,} updates per learner) | ms | share of the generation |", "| --- | --- | --- |"]
    for name, t in result["phases"].items():
        lines.append(f"| {name} | {1000 * t['s']:.1f} | {t['s'] / whole:.0%} |")
    return "\n".join(lines)


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--task", default="humanoid")
    p.add_argument("--backend", default=None)
    p.add_argument("--small", action="store_true", help="tiny networks and buffer (a CPU check of the script)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--max_episode_steps", type=int, default=None, help="a shorter episode limit (default: 1000)")
    p.add_argument("--side_stream", action="store_true",
                   help="only the whole generations, the updates issued on a second GPU stream")
    p.add_argument("--whole_only", action="store_true", help="only the whole generations")
    p.add_argument("--ways", default=",".join(WAYS),
                   help=f"comma-separated update orders of the whole generations, of {', '.join(WAYS)}")
    p.add_argument("--unroll", action="store_true", help="the generations' loops of a static length traced unrolled, "
                                                         "so that with `inside` a loop step holds no loop of its own")
    a = p.parse_args()
    ways = tuple(a.ways.split(","))
    if set(ways) - set(WAYS):
        p.error(f"--ways must name some of {', '.join(WAYS)}, got {a.ways!r}")
    if a.side_stream:
        portfolio.train = on_side_stream(portfolio.train, static_argnums=(4, 5))  # networks and config
    config = CERLConfig()
    if a.small:
        config = config.replace(hidden_sizes=(16, 16), buffer_capacity=20_000, max_episode_steps=50)
    if a.max_episode_steps:
        config = config.replace(max_episode_steps=a.max_episode_steps)
    task = make_task(a.task, a.backend, config.max_episode_steps, a.unroll)
    result = measure(task, config, a.repeats, a.side_stream or a.whole_only, ways, a.unroll)
    print(table(result))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
