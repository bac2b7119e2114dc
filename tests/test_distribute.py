"""Sweeps spread over devices (4 host CPU devices here) give the single-device results."""
import jax
import numpy as np
import pytest

from cerl_jax import distribute, sweep
from tests.test_cerl import CONFIG, TASK


def test_sharded_sweep_equals_single_device_sweep():
    members = sweep.grid(CONFIG, seeds=[1, 2], overrides={"ucb_c": [0.0, 5.0]})
    single, single_metrics = jax.jit(lambda s: sweep.run(s, CONFIG, TASK, 2))(sweep.init(CONFIG, TASK, members))
    mesh = distribute.member_mesh()
    states = distribute.shard(sweep.init(CONFIG, TASK, members), mesh)
    assert len(states.env_steps.sharding.device_set) == 4
    starts = distribute.start_program(CONFIG, TASK, 2, mesh)(states)
    assert starts.obs.sharding.is_equivalent_to(distribute.start_sharding(mesh), starts.obs.ndim)
    spread, spread_metrics = distribute.run_program(CONFIG, TASK, 2, mesh)(states, starts)
    assert len(spread_metrics.env_steps.sharding.device_set) == 4
    for a, b in zip(jax.tree.leaves((single, single_metrics)), jax.tree.leaves((spread, spread_metrics))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_mesh_and_split_are_validated():
    with pytest.raises(ValueError, match="num_devices=9"):
        distribute.member_mesh(9)
    with pytest.raises(ValueError, match="evenly"):
        distribute.check_divisible(6, distribute.member_mesh(4))
