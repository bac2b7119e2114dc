"""Brax MuJoCo-style locomotion tasks wrapped as `Task`s (no time limit, no auto-reset)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs.task import Task

DEFAULT_MAX_EPISODE_STEPS = 1000
# TF32 matmuls destabilise MJX physics on recent GPUs; the physics traces at full float32 precision.
PHYSICS_PRECISION = "highest"


def _as_float32(state):
    return state.replace(
        obs=jnp.asarray(state.obs, jnp.float32),
        reward=jnp.asarray(state.reward, jnp.float32),
        done=jnp.asarray(state.done, jnp.float32),
    )


def _as_floats(values) -> tuple:
    """Python floats with the shortest decimal form of each float32 value (so 0.4, not 0.4000000059604645)."""
    return tuple(float(str(np.float32(x))) for x in values)


class _ClipKeywords:
    """jax.numpy, whose `clip` also takes the `a_min`/`a_max` keywords that jax has since removed."""

    def __getattr__(self, name):
        return getattr(jnp, name)

    @staticmethod
    def clip(x, a_min=None, a_max=None, **bounds):
        return jnp.clip(x, bounds.pop("min", a_min), bounds.pop("max", a_max), **bounds)


def _brax_fluid_compatible():
    """brax 0.14's fluid drag (Swimmer's viscosity) still calls jnp.clip(a_min=...); lets it run on this jax."""
    from brax import fluid

    if not isinstance(fluid.jp, _ClipKeywords):
        fluid.jp = _ClipKeywords()


def make_brax_task(name: str, backend: str, max_episode_steps: int, solver_options: dict | None = None) -> Task:
    """Builds brax env `name` on `backend` (slow: seconds) with bounds read from its actuators; `solver_options`
    (checked by `envs.make`) replace fields of the model's `opt`."""
    from brax import envs as brax_envs

    _brax_fluid_compatible()
    env = brax_envs.get_environment(name, backend=backend)
    if solver_options:
        env.sys = env.sys.tree_replace({f"opt.{key}": value for key, value in solver_options.items()})
    low, high = np.asarray(env.sys.actuator.ctrl_range, dtype=np.float32).T
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ValueError(f"brax task {name!r} has unbounded actuators: low={low}, high={high}")
    low32, high32 = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)

    def reset(key: jax.Array):
        with jax.default_matmul_precision(PHYSICS_PRECISION):
            return _as_float32(env.reset(key))

    def step(state, action: jax.Array):
        with jax.default_matmul_precision(PHYSICS_PRECISION):
            return _as_float32(env.step(state, jnp.clip(action, low32, high32)))

    obs_shape = jax.eval_shape(reset, jax.random.PRNGKey(0)).obs.shape
    return Task(
        name=name,
        backend=backend,
        obs_size=int(obs_shape[-1]),
        action_size=int(env.action_size),
        action_low=_as_floats(low),
        action_high=_as_floats(high),
        max_episode_steps=max_episode_steps,
        reset=reset,
        step=step,
        solver_options=tuple(sorted((solver_options or {}).items())),
    )
