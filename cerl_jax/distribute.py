"""Sweeps spread over several devices with JAX's own sharding: each device runs its block of sweep members."""
from __future__ import annotations

import jax
from jax.sharding import NamedSharding, PartitionSpec

from cerl_jax import sweep
from cerl_jax.config import CERLConfig

AXIS = "members"


def member_mesh(num_devices: int | None = None) -> jax.sharding.Mesh:
    """A one-axis mesh over the first `num_devices` devices (default: all, across hosts after jax.distributed)."""
    available = len(jax.devices())
    num_devices = available if num_devices is None else num_devices
    if not 1 <= num_devices <= available:
        raise ValueError(f"num_devices={num_devices} is invalid: between 1 and the {available} visible devices")
    return jax.make_mesh((num_devices,), (AXIS,), axis_types=(jax.sharding.AxisType.Auto,),
                         devices=jax.devices()[:num_devices])


def check_divisible(num_members: int, mesh: jax.sharding.Mesh):
    """Every device must get the same number of sweep members."""
    devices = mesh.devices.size
    if num_members % devices:
        raise ValueError(f"{num_members} sweep members cannot be split evenly over {devices} devices; "
                         f"use a number of seeds x values divisible by {devices}")


def shard(states, mesh: jax.sharding.Mesh):
    """Places stacked states with their leading member axis split over the mesh."""
    check_divisible(jax.tree.leaves(states)[0].shape[0], mesh)
    return jax.device_put(states, NamedSharding(mesh, PartitionSpec(AXIS)))


def run_program(config: CERLConfig, task, num_generations: int, mesh: jax.sharding.Mesh):
    """A jitted `sweep.run` where each device advances its own members; no communication between devices."""
    spec = PartitionSpec(AXIS)
    local = jax.shard_map(lambda s: sweep.run(s, config, task, num_generations), mesh=mesh,
                          in_specs=spec, out_specs=(spec, PartitionSpec(None, AXIS)), check_vma=False)
    return jax.jit(local, donate_argnums=0)
