"""Behaviour of `envs`: argument checks, the `point` task, and real brax tasks (hopper on mjx, swimmer)."""
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import point


@pytest.mark.parametrize(
    "kwargs, expected",
    [
        (dict(name="cartpole"), ["humanoid", "hopper", "swimmer", "point"]),
        (dict(name="hopper", backend="physx"), ["mjx", "generalized", "positional", "spring"]),
        (dict(name="swimmer", backend="mjx"), ["generalized"]),
        (dict(name="point", backend="mjx"), ["jax"]),
        (dict(name="humanoid", max_episode_steps=0), ["max_episode_steps"]),
        (dict(name="humanoid", max_episode_steps=2.5), ["max_episode_steps"]),
        (dict(name="point", solver_options={"iterations": 1}), ["mjx", "'jax'"]),
        (dict(name="swimmer", solver_options={"iterations": 1}), ["mjx", "'generalized'"]),
        (dict(name="hopper", solver_options={"solver": 1}), ["'solver'", "iterations, ls_iterations"]),
        (dict(name="hopper", solver_options={"iterations": 0}), ["iterations", "an integer >= 1", "0"]),
        (dict(name="hopper", solver_options={"ls_iterations": 4.0}), ["ls_iterations", "an integer >= 1"]),
        (dict(name="hopper", solver_options={"iterations": True}), ["iterations", "True"]),
        (dict(name="hopper", solver_options={"tolerance": -1e-8}), ["tolerance", "a number >= 0"]),
        (dict(name="hopper", solver_options={"ls_tolerance": float("nan")}), ["ls_tolerance", "nan"]),
        (dict(name="hopper", line_search="zoom"), ["line_search", "'while'", "'scan'", "'zoom'"]),
        (dict(name="swimmer", line_search="scan"), ["line_search", "mjx", "'generalized'"]),
    ],
)
def test_make_rejects_bad_arguments_quickly(kwargs, expected):
    start = time.perf_counter()
    with pytest.raises(ValueError) as error:
        envs.make(**kwargs)
    assert time.perf_counter() - start < 1.0
    for word in expected:
        assert word in str(error.value)


def test_parse_solver_options():
    assert envs.parse_solver_options("") == {}
    options = envs.parse_solver_options(" iterations=1, ls_iterations=4,tolerance=1e-6,")
    assert options == {"iterations": 1, "ls_iterations": 4, "tolerance": 1e-6}
    assert type(options["iterations"]) is int and type(options["tolerance"]) is float
    for text, words in [("iterations", ["KEY=VALUE"]), ("iterations=many", ["iterations", "'many'"]),
                        ("iterations=2.5", ["iterations", "an integer"]), ("cone=1", ["'cone'"])]:
        with pytest.raises(ValueError) as error:
            envs.parse_solver_options(text)
        assert all(word in str(error.value) for word in words), str(error.value)


def test_registry():
    assert set(envs.TASK_NAMES) == {"humanoid", "hopper", "walker2d", "halfcheetah", "swimmer", "ant", "point"}
    assert {"mjx", "generalized", "positional", "spring", "jax"} <= set(envs.BACKENDS)


def _seek_goal(state):
    """Action that lands on the goal, or heads there at the bounds' speed."""
    wanted = (state.goal - state.position) / point.SPEED
    return jnp.clip(wanted, jnp.array(point.ACTION_LOW), jnp.array(point.ACTION_HIGH))


def _episode_return(task, policy, key, steps):
    """Return and length of one episode that stops at termination or after `steps` steps."""
    reset_key, action_key = jax.random.split(key)
    state = task.reset(reset_key)

    def body(carry, action_key):
        state, total, alive, length = carry
        next_state = task.step(state, policy(state, action_key))
        total = total + alive * next_state.reward
        length = length + alive
        alive = alive * (1.0 - next_state.done)
        return (next_state, total, alive, length), None

    init = (state, jnp.float32(0.0), jnp.float32(1.0), jnp.float32(0.0))
    (_, total, _, length), _ = jax.lax.scan(body, init, jax.random.split(action_key, steps))
    return total, length


@pytest.fixture(scope="module")
def point_task():
    return envs.make("point")


def test_point_fields(point_task):
    task = point_task
    assert (task.name, task.backend, task.obs_size, task.action_size) == ("point", "jax", 4, 2)
    assert task.max_episode_steps == 25
    assert task.action_low == (-0.5, -1.0) and task.action_high == (0.5, 1.0)
    assert envs.make("point", max_episode_steps=7).max_episode_steps == 7


def test_point_reset_is_deterministic_per_key(point_task):
    first = point_task.reset(jax.random.PRNGKey(3))
    again = point_task.reset(jax.random.PRNGKey(3))
    other = point_task.reset(jax.random.PRNGKey(4))
    np.testing.assert_array_equal(first.obs, again.obs)
    assert not np.array_equal(first.obs, other.obs)
    assert first.obs.shape == (4,) and first.obs.dtype == jnp.float32
    assert first.reward.dtype == jnp.float32 and first.done.dtype == jnp.float32
    assert float(first.done) == 0.0


def test_point_done_only_near_goal(point_task):
    task = point_task
    reset = jax.jit(jax.vmap(task.reset))
    step = jax.jit(jax.vmap(task.step))
    state = reset(jax.random.split(jax.random.PRNGKey(0), 64))
    low, high = jnp.array(task.action_low), jnp.array(task.action_high)
    key = jax.random.PRNGKey(1)
    for _ in range(25):
        key, action_key = jax.random.split(key)
        mix = jax.random.uniform(action_key, (64, 1))
        random_action = jax.random.uniform(action_key, (64, 2), minval=low, maxval=high)
        action = jnp.where(mix < 0.5, jax.vmap(_seek_goal)(state), random_action)
        state = step(state, action)
        distance = np.linalg.norm(np.asarray(state.goal - state.position), axis=-1)
        np.testing.assert_array_equal(np.asarray(state.done), (distance < point.GOAL_RADIUS).astype(np.float32))
        np.testing.assert_allclose(np.asarray(state.reward), -distance, rtol=1e-5, atol=1e-6)
    assert set(np.unique(np.asarray(state.done))) <= {0.0, 1.0}


def test_goal_seeking_terminates_early_and_beats_random(point_task):
    task = point_task
    low, high = jnp.array(task.action_low), jnp.array(task.action_high)

    def random_policy(state, key):
        return jax.random.uniform(key, (2,), minval=low, maxval=high)

    run = lambda policy: jax.jit(jax.vmap(lambda k: _episode_return(task, policy, k, task.max_episode_steps)))
    keys = jax.random.split(jax.random.PRNGKey(5), 32)
    seek_return, seek_length = run(lambda state, _: _seek_goal(state))(keys)
    random_return, _ = run(random_policy)(keys)
    assert np.all(np.asarray(seek_length) < task.max_episode_steps)
    assert float(jnp.mean(seek_return)) > float(jnp.mean(random_return)) + 1.0


def test_point_vmap_over_8_envs(point_task):
    keys = jax.random.split(jax.random.PRNGKey(0), 8)
    state = jax.vmap(point_task.reset)(keys)
    state = jax.jit(jax.vmap(point_task.step))(state, jnp.ones((8, 2)))
    assert state.obs.shape == (8, 4) and state.reward.shape == (8,) and state.done.shape == (8,)
    assert len(set(map(tuple, np.asarray(state.obs).tolist()))) == 8


@pytest.fixture(scope="module")
def hopper():
    return envs.make("hopper")


def test_hopper_sizes_and_bounds(hopper):
    assert (hopper.name, hopper.backend) == ("hopper", "mjx")
    assert (hopper.obs_size, hopper.action_size) == (11, 3)
    assert hopper.max_episode_steps == 1000
    assert hopper.action_low == (-1.0,) * 3 and hopper.action_high == (1.0,) * 3


def test_hopper_vmapped_rollout_is_finite_and_falls(hopper):
    steps = 150

    def rollout(key):
        state = jax.vmap(hopper.reset)(jax.random.split(key, 2))

        def body(state, _):
            state = jax.vmap(hopper.step)(state, jnp.zeros((2, hopper.action_size), jnp.float32))
            return state, (state.obs, state.reward, state.done)

        return jax.lax.scan(body, state, None, length=steps)

    first, (obs, reward, done) = jax.jit(rollout)(jax.random.PRNGKey(0))
    assert first.obs.shape == (2, 11) and first.obs.dtype == jnp.float32
    assert obs.shape == (steps, 2, 11) and reward.shape == (steps, 2) and done.shape == (steps, 2)
    assert obs.dtype == reward.dtype == done.dtype == jnp.float32
    assert np.all(np.isfinite(np.asarray(obs))) and np.all(np.isfinite(np.asarray(reward)))
    assert set(np.unique(np.asarray(done))) <= {0.0, 1.0}
    assert np.all(np.asarray(done).max(axis=0) == 1.0)  # a passive hopper falls over


def test_swimmer_in_its_viscous_fluid_coasts_to_rest():
    """Swimmer is brax's one fluid task (generalized backend): pushed, then left alone, it slows down."""
    swimmer = envs.make("swimmer")
    assert (swimmer.backend, swimmer.obs_size, swimmer.action_size) == ("generalized", 8, 2)

    def speeds(key):
        def body(state, push):
            state = swimmer.step(state, jnp.full((swimmer.action_size,), push, jnp.float32))
            return state, jnp.linalg.norm(state.obs[3:])  # the obs ends with the 5 velocities

        return jax.lax.scan(body, swimmer.reset(key), jnp.array([1.0] * 20 + [0.0] * 40))[1]

    speed = np.asarray(jax.jit(speeds)(jax.random.PRNGKey(0)))
    assert np.all(np.isfinite(speed))
    assert speed[-1] < 0.5 * speed[19]


def test_solver_options_reach_the_physics(hopper):
    """One Newton iteration a frame (Brax's Humanoid setting) moves a falling hopper otherwise than the model's 4."""
    lowered = envs.make("hopper", solver_options={"iterations": 1, "ls_iterations": 4})
    assert lowered.solver_options == (("iterations", 1), ("ls_iterations", 4)) and hopper.solver_options == ()
    assert (lowered.line_search, hopper.line_search) == ("scan", "while")  # 4 line-search steps stay a scan

    def passive_obs(task):
        def body(state, _):
            state = jax.vmap(task.step)(state, jnp.zeros((2, task.action_size), jnp.float32))
            return state, state.obs
        state = jax.vmap(task.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
        return jax.lax.scan(body, state, None, length=150)[1]

    model, changed = (np.asarray(jax.jit(passive_obs, static_argnums=0)(task)) for task in (hopper, lowered))
    assert np.all(np.isfinite(changed))
    np.testing.assert_allclose(changed[:5], model[:5], atol=1e-5)  # in the air at first: no contact to solve
    assert np.abs(changed - model).max() > 1e-2  # on the ground the solver's iterations show


def _scan_lengths(jaxpr) -> list:
    """Lengths of every lax.scan in a (closed) jaxpr, nested ones included."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    lengths = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            lengths.append(eqn.params["length"])
        for value in eqn.params.values():
            for inner in value if isinstance(value, (tuple, list)) else (value,):
                if hasattr(inner, "eqns") or hasattr(inner, "jaxpr"):
                    lengths += _scan_lengths(inner)
    return lengths


def test_line_search_while_loop_is_mjx_loop_cut_short():
    """Batched or not, the while loop returns what MJX's scan-based loop does, with and without hitting max_iter."""
    from mujoco.mjx._src import solver

    from envs.brax_tasks import _early_exit_line_search, _line_search_loop

    mjx_loop = getattr(solver._while_loop_scan, "mjx_loop", solver._while_loop_scan)
    ours = _line_search_loop(mjx_loop)

    def collatz(loop, start):  # steps to reach 1, at most 12: members stop after different counts
        def body(carry):
            x, steps = carry
            return jnp.where(x % 2 == 0, x // 2, 3 * x + 1), steps + 1
        return loop(lambda carry: carry[0] != 1, body, (start, jnp.int32(0)), 12)

    starts = jnp.arange(1, 40, dtype=jnp.int32)
    with _early_exit_line_search():
        batched = jax.jit(jax.vmap(lambda x: collatz(ours, x)))(starts)
        single = jax.jit(lambda x: collatz(ours, x))(starts[6])
    expected = jax.vmap(lambda x: collatz(mjx_loop, x))(starts)
    assert np.array_equal(np.asarray(batched), np.asarray(expected))
    assert set(np.asarray(batched[1]).tolist()) >= {0, 3, 12} and int(single[1]) == int(expected[1][6]) == 12
    # Outside the context the loop is MJX's own, vmapped to a scan of all 12 steps.
    assert 12 in _scan_lengths(jax.make_jaxpr(jax.vmap(lambda x: collatz(ours, x)))(starts))


def test_line_search_while_loop_steps_hopper_as_mjx_scan_does(hopper):
    """The default line search stops with the batch's last search, MJX's scan runs all 50 steps: the same physics
    (equal up to XLA's rounding, which on this CPU's fast-compile settings shows in the last digits)."""
    mjx_scan = envs.make("hopper", line_search="scan")
    assert (hopper.line_search, mjx_scan.line_search) == ("while", "scan")
    actions = jax.random.uniform(jax.random.PRNGKey(1), (40, 3, 3), minval=-1.0, maxval=1.0)

    def rollout(task):
        def body(state, action):
            state = jax.vmap(task.step)(state, action)
            return state, (state.obs, state.reward, state.done)
        state = jax.vmap(task.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
        return jax.lax.scan(body, state, actions)[1]

    ours, theirs = (jax.jit(rollout, static_argnums=0)(task) for task in (hopper, mjx_scan))
    for a, b in zip(ours, theirs):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-4)
    assert np.asarray(ours[0]).std(axis=1).max() > 1e-2  # the envs took different paths
    state = jax.vmap(hopper.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    lengths = {task.line_search: _scan_lengths(jax.make_jaxpr(jax.vmap(task.step))(state, actions[0]))
               for task in (hopper, mjx_scan)}
    assert 50 in lengths["scan"] and 50 not in lengths["while"]  # hopper.xml keeps MuJoCo's 50 line-search steps
