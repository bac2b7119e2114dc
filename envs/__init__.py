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


def _count(value) -> int | None:
    """`value` as an int if it is an integer >= 1 (a bool is not), else None."""
    try:
        number = operator.index(value)
    except TypeError:
        return None
    return None if isinstance(value, bool) or number < 1 else number


def _episode_steps(value, default: int) -> int:
    if value is None:
        return default
    steps = _count(value)
    if steps is None:
        raise ValueError(f"max_episode_steps must be an integer >= 1, got {value!r}")
    return steps


# MuJoCo solver settings that `solver_options` may replace on MJX: counts (integers >= 1) and tolerances (>= 0).
SOLVER_OPTIONS = {"iterations": int, "ls_iterations": int, "tolerance": float, "ls_tolerance": float}
_ALLOWED = {int: "an integer >= 1", float: "a number >= 0"}


def _tolerance(value) -> float | None:
    """`value` as a float if it is a number >= 0 (a bool is not), else None."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return None if isinstance(value, bool) or not number >= 0 else number


def check_solver_options(options) -> dict:
    """`options` checked against SOLVER_OPTIONS, as a plain dict of Python numbers."""
    checked = {}
    for key, value in dict(options or {}).items():
        if key not in SOLVER_OPTIONS:
            raise ValueError(f"unknown solver option {key!r}; valid: {', '.join(SOLVER_OPTIONS)}")
        kind = SOLVER_OPTIONS[key]
        number = _count(value) if kind is int else _tolerance(value)
        if number is None:
            raise ValueError(f"solver option {key} must be {_ALLOWED[kind]}, got {value!r}")
        checked[key] = number
    return checked


def parse_solver_options(text: str) -> dict:
    """'iterations=1,ls_iterations=4' as {'iterations': 1, 'ls_iterations': 4}, checked."""
    options = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"solver option {item!r} is not KEY=VALUE; valid keys: {', '.join(SOLVER_OPTIONS)}")
        try:
            options[key.strip()] = int(value)
        except ValueError:
            try:
                options[key.strip()] = float(value)
            except ValueError:
                raise ValueError(f"solver option {key.strip()} must be a number, got {value.strip()!r}") from None
    return check_solver_options(options)


# How MJX's line search loops: "while" stops with the batch's last search, "scan" (MJX's own) runs every one of
# the model's ls_iterations steps. Both compute the same values; only "scan" can be reverse-differentiated. By
# default a model's line search of more than brax_tasks.SHORT_LINE_SEARCH steps runs as "while".
LINE_SEARCHES = ("while", "scan")


def make(name: str, backend: str | None = None, max_episode_steps: int | None = None,
         solver_options: dict | None = None, line_search: str | None = None) -> Task:
    """Task `name` on `backend` (default: its first valid backend, mjx for brax tasks except swimmer).

    `solver_options` replace the model's MuJoCo solver settings on MJX (SOLVER_OPTIONS): this changes the
    physics. `line_search` (LINE_SEARCHES, MJX only) changes only its speed. Arguments are checked before any
    (slow) brax construction.
    """
    if name not in TASK_BACKENDS:
        raise ValueError(f"unknown task {name!r}; valid names: {', '.join(TASK_NAMES)}")
    valid = TASK_BACKENDS[name]
    backend = valid[0] if backend is None else backend
    if backend not in valid:
        raise ValueError(f"backend {backend!r} is not valid for task {name!r}; valid backends: {', '.join(valid)}")
    options = check_solver_options(solver_options)
    if options and backend != "mjx":
        raise ValueError(f"solver_options apply to the mjx backend only, not {backend!r} (task {name!r})")
    if line_search is not None and line_search not in LINE_SEARCHES:
        raise ValueError(f"line_search must be one of {', '.join(map(repr, LINE_SEARCHES))}, got {line_search!r}")
    if line_search is not None and backend != "mjx":
        raise ValueError(f"line_search applies to the mjx backend only, not {backend!r} (task {name!r})")
    if name == "point":
        from envs.point import DEFAULT_MAX_EPISODE_STEPS, make_point_task

        return make_point_task(_episode_steps(max_episode_steps, DEFAULT_MAX_EPISODE_STEPS))
    from envs.brax_tasks import DEFAULT_MAX_EPISODE_STEPS, make_brax_task

    return make_brax_task(name, backend, _episode_steps(max_episode_steps, DEFAULT_MAX_EPISODE_STEPS), options,
                          line_search)


__all__ = ["make", "check_solver_options", "parse_solver_options", "Task", "State", "TASK_NAMES", "BACKENDS",
           "TASK_BACKENDS", "SOLVER_OPTIONS", "LINE_SEARCHES"]
