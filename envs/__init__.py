"""Environments as `Task`s: brax locomotion tasks and the tiny pure-JAX `point`; see `make`."""
from __future__ import annotations

import operator

from envs.task import State, Task

BRAX_BACKENDS = ("mjx", "generalized", "positional", "spring")
BACKENDS = BRAX_BACKENDS + ("jax",)
# Valid backends per task; the first one is the default.
TASK_BACKENDS = {
    "humanoid": BRAX_BACKENDS,
    "hopper": BRAX_BACKENDS,
    "walker2d": BRAX_BACKENDS,
    "halfcheetah": BRAX_BACKENDS,
    "ant": BRAX_BACKENDS,
    "swimmer": ("generalized",),
    "point": ("jax",),
}
TASK_NAMES = tuple(TASK_BACKENDS)


def _episode_steps(value, default: int) -> int:
    if value is None:
        return default
    try:
        steps = operator.index(value)
    except TypeError:
        raise ValueError(f"max_episode_steps must be an integer >= 1, got {value!r}") from None
    if isinstance(value, bool) or steps < 1:
        raise ValueError(f"max_episode_steps must be an integer >= 1, got {value!r}")
    return steps


def make(name: str, backend: str | None = None, max_episode_steps: int | None = None) -> Task:
    """Task `name` on `backend` (default: its first valid backend, mjx for brax tasks except swimmer).

    Arguments are checked before any (slow) brax construction.
    """
    if name not in TASK_BACKENDS:
        raise ValueError(f"unknown task {name!r}; valid names: {', '.join(TASK_NAMES)}")
    valid = TASK_BACKENDS[name]
    backend = valid[0] if backend is None else backend
    if backend not in valid:
        raise ValueError(f"backend {backend!r} is not valid for task {name!r}; valid backends: {', '.join(valid)}")
    if name == "point":
        from envs.point import DEFAULT_MAX_EPISODE_STEPS, make_point_task

        return make_point_task(_episode_steps(max_episode_steps, DEFAULT_MAX_EPISODE_STEPS))
    from envs.brax_tasks import DEFAULT_MAX_EPISODE_STEPS, make_brax_task

    return make_brax_task(name, backend, _episode_steps(max_episode_steps, DEFAULT_MAX_EPISODE_STEPS))


__all__ = ["make", "Task", "State", "TASK_NAMES", "BACKENDS", "TASK_BACKENDS"]
