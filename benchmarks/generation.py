"""Wall-clock of CERL generations on a real task with the paper's settings: compile time and env steps/s.

XLA_FLAGS in the environment apply; no compiled program is loaded from or kept in a cache. By default the
programs are built as `experiments/` builds them (the episodes' start states drawn by a second program,
compiled beside the generations in another thread); `--resets inside` compiles the resets into one program.
`--unroll` traces every loop of a static length unrolled (`phases.unrolled_loops`, MJX's line search as its scan):
with `--update_order during_rollouts --cycles_per_rollout_step N` a rollout step's physics and cycles then hold no
loop of their own."""
import argparse
import hashlib
import json
import time

import jax
import numpy as np

from cerl_jax import experiment, sweep
from cerl_jax.config import CERLConfig
from phases import make_task, unrolled_loops


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--task", default="humanoid")
    p.add_argument("--backend", default=None)
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--steps", type=int, default=100_000, help="env-step budget of the timed part")
    p.add_argument("--generations_per_call", type=int, default=1)
    p.add_argument("--resets", choices=("apart", "inside"), default="apart",
                   help="start states drawn by a second program (as the experiments do) or inside the generation")
    p.add_argument("--update_order", default="after_rollouts", help="CERLConfig.update_order")
    p.add_argument("--cycles_per_rollout_step", type=int, default=0,
                   help="CERLConfig.cycles_per_rollout_step (needs --update_order during_rollouts)")
    p.add_argument("--unroll", action="store_true", help="loops of a static length traced unrolled")
    a = p.parse_args()
    task = make_task(a.task, a.backend, unroll=a.unroll)
    config = CERLConfig(update_order=a.update_order, cycles_per_rollout_step=a.cycles_per_rollout_step)
    members = sweep.grid(config, list(range(a.seeds)))
    states = sweep.init(config, task, members)
    t0 = time.time()  # tracing, lowering and XLA's compile
    with unrolled_loops(a.unroll):
        if a.resets == "apart":
            run, _ = experiment.compile_generations(config, task, a.generations_per_call, None, states)
        else:
            run = jax.jit(lambda s: sweep.run(s, config, task, a.generations_per_call), donate_argnums=0)
            run = run.lower(states).compile()
    compile_s = time.time() - t0
    states, m = run(states)
    jax.block_until_ready(m)
    rows, t = [], time.time()
    while int(states.env_steps.min()) < a.steps:
        states, m = run(states)
        m = jax.device_get(m)
        rows.append(dict(gen=int(m.generation[-1, 0]), steps=int(m.env_steps[-1].min()), t=round(time.time() - t, 2),
                         champ=float(m.champion_score[-1].mean()), updates=int(m.updates[-1, 0])))
        if len(rows) % 20 == 0:
            print(json.dumps(rows[-1]), flush=True)
    dt = time.time() - t
    steps = int(states.env_steps.min())
    digest = hashlib.sha256()  # of the final states, buffers included: equal programs give equal digests
    for leaf in jax.tree.leaves(states):  # the states' keys are raw uint32 arrays (jax.random.PRNGKey)
        digest.update(np.ascontiguousarray(jax.device_get(leaf)).tobytes())
    print(json.dumps(dict(task=a.task, seeds=a.seeds, resets=a.resets, update_order=a.update_order,
                          cycles_per_rollout_step=a.cycles_per_rollout_step, unroll=a.unroll,
                          device=jax.devices()[0].device_kind,
                          compile_s=round(compile_s, 1),
                          wall_s=round(dt, 1), env_steps=steps, env_steps_per_s=round(steps / dt),
                          generations=rows[-1]["gen"], final_champion=rows[-1]["champ"],
                          state_sha256=digest.hexdigest()[:16])))


if __name__ == "__main__":
    main()
