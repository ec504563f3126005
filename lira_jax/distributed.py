"""One sweep over several processes (hosts): JAX's multi-controller runtime, and moving agents' data between a
process's share and the global arrays.

Every process runs the same program. The agents of a group lie on one global mesh (axis ``"agents"``) over every
process's devices, a contiguous block of agents per process; each process creates, steps and stores only its own
block, and the functions here move data between that host-local block and the global arrays. With one process
every function is the single-process path (``jax.device_put``, ``jax.device_get``): nothing changes.
"""
from __future__ import annotations

import re
from typing import Optional

import jax
import numpy as np

#: seconds without a heartbeat after which the coordinator declares a process dead and stops the others
HEARTBEAT_TIMEOUT_S = 20


class DistributedError(ValueError):
    """A bad ``--distributed`` value, or a layout the sweep cannot run across processes."""


def parse(spec: str) -> Optional[dict]:
    """``"auto"`` → ``{}`` (JAX detects SLURM, Open MPI, ... itself); ``"HOST:PORT,N,ID"`` → the coordinator address,
    the number of processes and this process's id."""
    if spec == "auto":
        return {}
    m = re.fullmatch(r"([^,\s]+:\d+),(\d+),(\d+)", spec.strip())
    if not m:
        raise DistributedError(f"--distributed {spec!r}: allowed: auto, or HOST:PORT,NUM_PROCESSES,PROCESS_ID "
                               "(e.g. 10.0.0.1:1234,2,0)")
    n, i = int(m.group(2)), int(m.group(3))
    if n < 1 or not 0 <= i < n:
        raise DistributedError(f"--distributed {spec!r}: the process id must be in [0, {n}) and the count >= 1")
    return {"coordinator_address": m.group(1), "num_processes": n, "process_id": i}


def initialize(spec: str) -> None:
    """Join the multi-controller runtime (before anything else touches JAX's backends); CPU collectives go
    through gloo."""
    options = parse(spec)
    if jax.config.jax_platforms in ("cpu", None) or "cpu" in str(jax.config.jax_platforms):
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(heartbeat_timeout_seconds=HEARTBEAT_TIMEOUT_S, **options)


def count() -> int:
    return jax.process_count()


def is_primary() -> bool:
    """The process that writes a run folder's shared files (sweep.json, metrics, tests, the report)."""
    return jax.process_index() == 0


def _spec(axis: int):
    return jax.sharding.PartitionSpec(*([None] * axis + ["agents"]))


def local_agents(mesh, num_agents: int) -> slice:
    """This process's block of the agents (all of them without a mesh or with one process)."""
    if mesh is None or count() == 1:
        return slice(0, num_agents)
    devices = list(mesh.devices.flat)
    per = num_agents // len(devices)
    mine = [i for i, d in enumerate(devices) if d.process_index == jax.process_index()]
    return slice(mine[0] * per, (mine[-1] + 1) * per)


def to_global(local, mesh, axis: int = 0):
    """A global array from this process's block (along ``axis``) of every process's data; one process: the array
    on the mesh (or, without one, on the default device)."""
    if mesh is None:
        return jax.numpy.asarray(local)
    sharding = jax.sharding.NamedSharding(mesh, _spec(axis))
    if count() == 1:
        return jax.device_put(local, sharding)
    local = np.asarray(local)
    shape = list(local.shape)
    shape[axis] *= count()
    return jax.make_array_from_process_local_data(sharding, local, tuple(shape))


def to_local(tree):
    """Host numpy copies of this process's blocks of global arrays (one process: ``jax.device_get``)."""
    if count() == 1:
        return jax.device_get(tree)

    def one(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return np.asarray(jax.device_get(x))
        shards = sorted(x.addressable_shards, key=lambda s: tuple(i.start or 0 for i in s.index))
        axis = next((k for k, i in enumerate(shards[0].index) if i != slice(None)), 0)
        return np.concatenate([np.asarray(s.data) for s in shards], axis=axis)

    return jax.tree.map(one, tree)


def gather(tree):
    """Every agent's values on every process: global arrays, or host-local blocks (stacked in process order)."""
    if count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return jax.tree.map(lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), tree)


def any_process(flag: bool) -> bool:
    """Whether ``flag`` holds on any process (every process gets the same answer: decisions stay in step)."""
    if count() == 1:
        return bool(flag)
    return bool(np.any(gather(np.asarray([bool(flag)]))))


def from_primary(value):
    """The primary process's value (a number or a numpy array) on every process."""
    if count() == 1:
        return value
    from jax.experimental import multihost_utils

    return multihost_utils.broadcast_one_to_all(np.asarray(value))


def barrier(name: str) -> None:
    """Wait until every process has reached the same ``name``."""
    if count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)
