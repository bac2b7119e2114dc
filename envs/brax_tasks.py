"""Brax MuJoCo-style locomotion tasks wrapped as `Task`s (no time limit, no auto-reset)."""
from __future__ import annotations

import contextlib
import contextvars

import jax
import jax.numpy as jnp
import numpy as np

from envs.task import Task

DEFAULT_MAX_EPISODE_STEPS = 1000
# A model's line search of at most this many steps stays MJX's scan by default (Brax's Humanoid sets 4, and its
# searches take 2-4 steps, so a while loop would save nothing); longer ones (MuJoCo's 50) run as a while loop.
SHORT_LINE_SEARCH = 4
# TF32 matmuls destabilise MJX physics on recent GPUs; the physics traces at full float32 precision.
PHYSICS_PRECISION = "highest"


# Whether the step being traced runs MJX's line search as a while loop that ends with the batch's last search.
_EARLY_EXIT = contextvars.ContextVar("cerl_jax_line_search_early_exit", default=False)


def _line_search_loop(mjx_loop):
    """MJX's line-search loop, or within `_early_exit_line_search` a while loop computing the same values: MJX's
    scan runs all `max_iter` steps (under vmap each skipped step is computed and discarded), this one stops once
    no env of the batch goes on. It cannot be reverse-differentiated."""
    def loop(cond_fun, body_fun, init_val, max_iter):
        if not _EARLY_EXIT.get():
            return mjx_loop(cond_fun, body_fun, init_val, max_iter)

        def step(carry):
            count, value, _ = carry
            value = body_fun(value)
            return count + 1, value, cond_fun(value)

        carry = (jnp.int32(0), init_val, cond_fun(init_val))
        return jax.lax.while_loop(lambda c: c[2] & (c[0] < max_iter), step, carry)[1]

    loop.mjx_loop = mjx_loop
    return loop


@contextlib.contextmanager
def _early_exit_line_search():
    """Within it MJX's line search (once `_install_line_search_loop` has run) traces as the while loop."""
    token = _EARLY_EXIT.set(True)
    try:
        yield
    finally:
        _EARLY_EXIT.reset(token)


def _install_line_search_loop():
    """Puts `_line_search_loop` in place of mujoco-mjx's `solver._while_loop_scan` (3.17.0 has it), once; outside
    `_early_exit_line_search` it runs MJX's own."""
    from mujoco.mjx._src import solver

    if not callable(getattr(solver, "_while_loop_scan", None)):
        raise ValueError("line_search='while' needs mujoco-mjx's solver._while_loop_scan, which this mujoco-mjx "
                         "lacks: install mujoco-mjx 3.17.0 or pass line_search='scan'")
    if not hasattr(solver._while_loop_scan, "mjx_loop"):
        solver._while_loop_scan = _line_search_loop(solver._while_loop_scan)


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


def make_brax_task(name: str, backend: str, max_episode_steps: int, solver_options: dict | None = None,
                   line_search: str | None = None) -> Task:
    """Builds brax env `name` on `backend` (slow: seconds) with bounds read from its actuators; `solver_options`
    and `line_search` (checked by `envs.make`) replace fields of the model's `opt` and pick MJX's line-search loop."""
    from brax import envs as brax_envs

    _brax_fluid_compatible()
    env = brax_envs.get_environment(name, backend=backend)
    if solver_options:
        env.sys = env.sys.tree_replace({f"opt.{key}": value for key, value in solver_options.items()})
    if backend == "mjx" and line_search is None:
        line_search = "scan" if int(env.sys.opt.ls_iterations) <= SHORT_LINE_SEARCH else "while"
    if line_search == "while":
        _install_line_search_loop()
    low, high = np.asarray(env.sys.actuator.ctrl_range, dtype=np.float32).T
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ValueError(f"brax task {name!r} has unbounded actuators: low={low}, high={high}")
    low32, high32 = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    physics = _early_exit_line_search if line_search == "while" else contextlib.nullcontext

    def reset(key: jax.Array):
        with jax.default_matmul_precision(PHYSICS_PRECISION), physics():
            return _as_float32(env.reset(key))

    def step(state, action: jax.Array):
        with jax.default_matmul_precision(PHYSICS_PRECISION), physics():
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
        line_search=line_search,
    )
