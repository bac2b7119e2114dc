"""Sweeps spread over devices (4 host CPU devices here) give the single-device results."""
import jax
import numpy as np
import pytest

from cerl_jax import distribute, sweep
from tests.test_cerl import CONFIG, TASK


@pytest.mark.parametrize("devices, config", [
    (4, CONFIG),
    # TD3 cycles inside the rollout loop: a loop step runs them while a member of its own device still owes some.
    (2, CONFIG.replace(update_order="during_rollouts", cycles_per_rollout_step=1))])
def test_sharded_sweep_equals_single_device_sweep(devices, config):
    members = sweep.grid(config, seeds=[1, 2], overrides={"ucb_c": [0.0, 5.0]})
    single, single_metrics = jax.jit(lambda s: sweep.run(s, config, TASK, 2))(sweep.init(config, TASK, members))
    mesh = distribute.member_mesh(devices)
    states = distribute.shard(sweep.init(config, TASK, members), mesh)
    assert len(states.env_steps.sharding.device_set) == devices
    starts = distribute.start_program(config, TASK, 2, mesh)(states)
    assert starts.obs.sharding.is_equivalent_to(distribute.start_sharding(mesh), starts.obs.ndim)
    spread, spread_metrics = distribute.run_program(config, TASK, 2, mesh)(states, starts)
    assert len(spread_metrics.env_steps.sharding.device_set) == devices
    assert np.asarray(spread_metrics.updates).max() > 0  # the learners trained
    for a, b in zip(jax.tree.leaves((single, single_metrics)), jax.tree.leaves((spread, spread_metrics))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_mesh_and_split_are_validated():
    with pytest.raises(ValueError, match="num_devices=9"):
        distribute.member_mesh(9)
    with pytest.raises(ValueError, match="evenly"):
        distribute.check_divisible(6, distribute.member_mesh(4))
