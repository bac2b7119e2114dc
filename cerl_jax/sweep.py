"""Sweeps: many seeds and values of shape-preserving hyperparameters trained together by vmapping the run state."""
from __future__ import annotations

import itertools
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp

from cerl_jax import cerl
from cerl_jax.config import CERLConfig

SWEEPABLE = ("ucb_c", "value_alpha", "exploration_noise", "gammas")
MEMBERS = "members"  # the name of the vmap over sweep members


def grid(config: CERLConfig, seeds: Sequence[int], overrides: Mapping[str, Sequence] | None = None):
    """Every combination of seed and override values, as a list of dicts (the seed first); validated eagerly."""
    overrides = dict(overrides or {})
    for name, values in overrides.items():
        if name not in SWEEPABLE:
            raise ValueError(f"cannot sweep {name!r}: only {', '.join(SWEEPABLE)} keep the shapes unchanged")
        if not values:
            raise ValueError(f"sweep over {name!r} needs at least one value")
        for value in values:  # each value must make a valid config
            config.replace(**{name: tuple(value) if name == "gammas" else value})
            if name == "gammas" and len(tuple(value)) != config.num_learners:
                raise ValueError(f"swept gammas {tuple(value)} must have {config.num_learners} entries like "
                                 f"config.gammas={config.gammas}")
    if not seeds:
        raise ValueError("a sweep needs at least one seed")
    # A repeated seed or value would repeat a member, and count one run twice in the seeds' statistics.
    for name, values in dict(seeds=[int(s) for s in seeds], **overrides).items():
        repeated = sorted({repr(v) for v in values if list(values).count(v) > 1})
        if repeated:
            raise ValueError(f"{name} lists {', '.join(repeated)} more than once: members would repeat each other")
    names = list(overrides)
    return [dict(seed=int(seed), **dict(zip(names, combo)))
            for seed in seeds for combo in itertools.product(*(overrides[n] for n in names))]


def init(config: CERLConfig, task, members: Sequence[Mapping]) -> cerl.CERLState:
    """Run states for the sweep members (from `grid`), stacked on a leading axis."""
    base = cerl.Hyperparams.from_config(config)
    hparams = [base.replace(**{n: jnp.asarray(v, jnp.float32) for n, v in m.items() if n in ("ucb_c", "value_alpha",
                                                                                           "exploration_noise")})
               for m in members]
    gammas = jnp.asarray([m.get("gammas", config.gammas) for m in members], jnp.float32)
    if config.num_learners == 0:
        gammas = jnp.zeros((len(members), 0), jnp.float32)
    keys = jnp.stack([jax.random.PRNGKey(m["seed"]) for m in members])
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *hparams)
    return jax.jit(jax.vmap(lambda k, h, g: cerl.init(k, config, task, h, g)))(keys, stacked, gammas)


def state_bytes(states: cerl.CERLState) -> tuple[int, int]:
    """Bytes of stacked run states (arrays, or their shapes from `jax.eval_shape(init, ...)`), and of their replay
    buffers among them."""
    size = lambda tree: sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(tree))  # noqa: E731
    return size(states), size(states.buffer)


def generation(states: cerl.CERLState, config: CERLConfig, task, budget=None, starts=None):
    """One generation of every sweep member; with `budget`, members that have taken that many env steps hold.
    `starts`: the members' start states of this generation (from `next_starts`), or None to reset inside."""
    held = (lambda s: False) if budget is None else (lambda s: s.env_steps >= budget)
    return jax.vmap(lambda s, x: cerl.generation(s, config, task, hold=held(s), starts=x, member_axis=MEMBERS),
                    axis_name=MEMBERS)(states, starts)


def next_starts(states: cerl.CERLState, config: CERLConfig, task, num_generations: int = 1):
    """`cerl.next_starts` of every member, shaped (generations, members, envs, ...) as `run` takes them."""
    return jax.vmap(lambda s: cerl.next_starts(s, config, task, num_generations), out_axes=1)(states)


def run(states: cerl.CERLState, config: CERLConfig, task, num_generations: int, budget=None, starts=None):
    """`num_generations` generations of every member in one program; metrics shaped (generations, members, ...).

    With `budget` (env steps, may be traced) a member stops where it reaches it: the members step in lockstep,
    and one that got there first holds its state while the others catch up. `starts` (from `next_starts`) keeps
    the episodes' resets out of this program; None resets inside."""
    return jax.lax.scan(lambda s, x: generation(s, config, task, budget, x), states, starts, length=num_generations)
