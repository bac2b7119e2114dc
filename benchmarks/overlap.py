"""Can the learners' updates run beside the physics? A loop of env steps with a fixed number of TD3 cycles in
each step, against each part alone, with the cycles on the default stream and on a second one (`compute_on`).

The cycles of one step have no loop of their own (their count is static), so the host can issue them and go on
to the physics, whose solver loops it must drive; the second stream needs
XLA_FLAGS=--xla_gpu_experimental_stream_annotation=true and does nothing on a CPU. `--unroll` traces the physics'
inner loops (brax's frames, MJX's line search as its scan) and the cycles fully unrolled, so that a loop iteration
holds no loop of its own and XLA can record it as one CUDA graph, where
`--xla_gpu_command_buffer_scheduling_mode=CONCURRENT` may run the updates' kernels beside the physics'."""
import argparse
import json
import time

import jax
import jax.numpy as jnp

import envs
from cerl_jax import cerl, portfolio
from cerl_jax.config import CERLConfig
from phases import full_buffer, make_task, never_ending, on_side_stream, seconds, unrolled_loops


def traced_unrolled(fn):
    """`fn` whose loops of a static length trace unrolled (`unrolled_loops`)."""
    def wrapped(*args):
        with unrolled_loops():
            return fn(*args)
    return wrapped


def while_loops(compiled) -> int:
    """While loops in a compiled program's optimised HLO (XLA may have unrolled or removed some)."""
    return compiled.as_text().count(" while(")


def programs(task, config: CERLConfig, envs_: int, steps: int, cycles: int, unroll: bool = False):
    """The four loops of `steps` iterations: physics, updates, both on one stream, both on two streams; with
    `unroll`, each iteration's physics and cycles hold no loop of their own."""
    nets = cerl.task_networks(task, config)
    learners = portfolio.init_portfolio(jax.random.PRNGKey(0), nets, task.obs_size, config)
    buffer = full_buffer(config, task, jax.random.PRNGKey(1))
    actors = jax.jit(jax.vmap(lambda key: nets.init_actor(key, task.obs_size)))(
        jax.random.split(jax.random.PRNGKey(2), envs_))
    env_state = jax.jit(jax.vmap(task.reset))(jax.random.split(jax.random.PRNGKey(3), envs_))
    n = jnp.int32(steps)

    def physics(env_state):
        return jax.vmap(task.step)(env_state, jax.vmap(nets.act)(actors, env_state.obs))

    def updates(learners, i):
        return portfolio.train(learners, buffer, jax.random.fold_in(jax.random.PRNGKey(4), i), cycles, nets,
                               config)[0]

    if unroll:
        physics, updates = traced_unrolled(physics), traced_unrolled(updates)

    side = on_side_stream(updates)

    def loop(body):  # the step count is traced, so each iteration ends on the host as a rollout step does
        return lambda env_state, learners, n: jax.lax.fori_loop(0, n, body, (env_state, learners))

    return dict(
        physics=(loop(lambda i, c: (physics(c[0]), c[1])), env_state, learners, n),
        updates=(loop(lambda i, c: (c[0], updates(c[1], i))), env_state, learners, n),
        both_two_streams=(loop(lambda i, c: (physics(c[0]), side(c[1], i))), env_state, learners, n),
        both_one_stream=(loop(lambda i, c: (physics(c[0]), updates(c[1], i))), env_state, learners, n))


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--task", default="humanoid")
    p.add_argument("--envs", type=int, default=70, help="envs stepped together (one seed's generation batch)")
    p.add_argument("--steps", type=int, default=300, help="loop iterations")
    p.add_argument("--cycles", type=int, default=4, help="TD3 cycles of every learner in each iteration")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--small", action="store_true", help="tiny networks and buffer (a CPU check of the script)")
    p.add_argument("--only", default=None, help="comma-separated subset of the loops")
    p.add_argument("--unroll", action="store_true", help="each iteration's physics and cycles without loops of "
                                                         "their own (unrolled)")
    p.add_argument("--solver", default="", metavar="KEY=VALUE,...",
                   help="MuJoCo solver settings replaced on MJX (envs.SOLVER_OPTIONS), e.g. iterations=1")
    p.add_argument("--line_search", choices=envs.LINE_SEARCHES, default=None,
                   help="MJX's line-search loop (envs.LINE_SEARCHES; default: while, or scan with --unroll)")
    a = p.parse_args()
    config = CERLConfig()
    if a.small:
        config = config.replace(hidden_sizes=(16, 16), buffer_capacity=20_000)
    task = never_ending(make_task(a.task, unroll=a.unroll, line_search=a.line_search,
                                  solver_options=envs.parse_solver_options(a.solver)))
    times, loops, compile_s = {}, {}, {}
    for name, (fn, *args) in programs(task, config, a.envs, a.steps, a.cycles, a.unroll).items():
        if a.only and name not in a.only.split(","):
            continue
        try:
            start = time.perf_counter()
            compiled = jax.jit(fn).lower(*args).compile()
            compile_s[name], loops[name] = round(time.perf_counter() - start, 1), while_loops(compiled)
            first, best = seconds(compiled, *args, repeats=a.repeats)
            times[name] = round(first, 2), round(best, 4)
        except Exception as error:  # an XLA that cannot place the work on a second stream says so here
            times[name] = f"{type(error).__name__}: {str(error)[:300]}"
        print(name, times[name], f"compile {compile_s.get(name)} s, {loops.get(name)} while loops", flush=True)
    ms = {n: 1000 * t[1] / a.steps for n, t in times.items() if isinstance(t, tuple)}
    if {"physics", "updates", "both_two_streams"} <= set(ms):
        hidden = ms["physics"] + ms["updates"] - ms["both_two_streams"]
        ms["hidden_by_two_streams"] = hidden
    print("| loop (per iteration) | ms |\n| --- | --- |")
    for n, v in ms.items():
        print(f"| {n} | {v:.3f} |")
    if "hidden_by_two_streams" in ms:
        print(f"two streams hid {ms['hidden_by_two_streams'] / min(ms['physics'], ms['updates']):.0%} of the "
              "shorter part")
    print(json.dumps(dict(device=jax.devices()[0].device_kind, task=a.task, solver=dict(task.solver_options),
                          line_search=task.line_search, envs=a.envs, steps=a.steps, cycles=a.cycles,
                          unroll=a.unroll, seconds=times,
                          per_iteration_ms=ms, compile_s=compile_s, while_loops=loops)))


if __name__ == "__main__":
    main()
