"""The `Task` record: sizes, action bounds, episode limit and pure `reset`/`step` functions of one environment."""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional, Tuple

import jax

State = Any  # a pytree with float32 `.obs` (obs_size,), `.reward` () and `.done` () fields


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    """One environment; `reset(key)` and `step(state, action)` are pure, jittable and vmappable.

    `state.done` is 1.0 on real termination only. The task never truncates nor auto-resets: the caller
    counts steps, ends an episode after `max_episode_steps`, and must reset once `done` is 1.
    """

    name: str
    backend: str
    obs_size: int
    action_size: int
    action_low: Tuple[float, ...]
    action_high: Tuple[float, ...]
    max_episode_steps: int
    reset: Callable[[jax.Array], State]
    step: Callable[[State, jax.Array], State]
    solver_options: Tuple[Tuple[str, float], ...] = ()  # MuJoCo solver settings replaced on MJX (none: the model's)
    line_search: Optional[str] = None  # MJX's line-search loop: "while" or "scan" (None: no MJX physics)
