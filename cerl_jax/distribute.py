"""Sweeps spread over several devices with JAX's own sharding: each device runs its block of sweep members.

Across hosts, every process calls `initialize` first; the mesh then spans all processes' devices.
"""
from __future__ import annotations

import jax
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding, PartitionSpec

from cerl_jax import sweep
from cerl_jax.config import CERLConfig

AXIS = "members"
BY_MEMBER = PartitionSpec(AXIS)  # stacked states: the leading member axis split over the devices
BY_MEMBER_PER_GENERATION = PartitionSpec(None, AXIS)  # metrics and start states, (generations, members, ...)
REPLICATED = PartitionSpec()  # every device holds the whole value


def initialize(coordinator: str, num_processes: int, process_id: int):
    """Joins this process to a run over several hosts (`jax.distributed`); before anything touches a device."""
    if num_processes < 1 or not 0 <= process_id < num_processes:
        raise ValueError(f"process_id={process_id} must lie in [0, num_processes={num_processes})")
    jax.distributed.initialize(coordinator, num_processes=num_processes, process_id=process_id)


def is_primary() -> bool:
    """The process that writes the run folder's files."""
    return jax.process_index() == 0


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


def member_sharding(mesh: jax.sharding.Mesh) -> NamedSharding:
    """Stacked states' placement: the leading member axis split over the mesh's devices."""
    return NamedSharding(mesh, BY_MEMBER)


def shard(states, mesh: jax.sharding.Mesh):
    """Moves stacked states of this process onto the mesh, split by member. Across processes, build them in
    place instead: jit their initialisation with `out_shardings=member_sharding(mesh)`."""
    check_divisible(jax.tree.leaves(states)[0].shape[0], mesh)
    return jax.device_put(states, member_sharding(mesh))


def gather(tree):
    """Host copies of a tree of arrays, also of those spread over several processes."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    return multihost_utils.process_allgather(tree, tiled=True)


def barrier(name: str):
    """Waits until every process reaches this point (nothing to wait for in one process)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def start_sharding(mesh: jax.sharding.Mesh) -> NamedSharding:
    """Placement of `sweep.next_starts` (generations, members, ...): split by member like the states."""
    return NamedSharding(mesh, BY_MEMBER_PER_GENERATION)


def start_program(config: CERLConfig, task, num_generations: int, mesh: jax.sharding.Mesh):
    """A jitted `sweep.next_starts` where each device draws the start states of its own members."""
    local = jax.shard_map(lambda s: sweep.next_starts(s, config, task, num_generations), mesh=mesh,
                          in_specs=BY_MEMBER, out_specs=BY_MEMBER_PER_GENERATION, check_vma=False)
    return jax.jit(local)


def run_program(config: CERLConfig, task, num_generations: int, mesh: jax.sharding.Mesh):
    """A jitted `sweep.run` from the states, the `start_program` start states and the budget (env steps, traced;
    None: no member holds), where each device advances its own members; no communication between devices."""
    local = jax.shard_map(lambda s, x, budget: sweep.run(s, config, task, num_generations, budget, x), mesh=mesh,
                          in_specs=(BY_MEMBER, BY_MEMBER_PER_GENERATION, REPLICATED),
                          out_specs=(BY_MEMBER, BY_MEMBER_PER_GENERATION), check_vma=False)
    return jax.jit(lambda states, starts, budget=None: local(states, starts, budget), donate_argnums=0)
