"""Data parallelism with JAX's own machinery: a 1-D mesh over all visible devices ('data').

The env/task batch of data collection and the window batch of meta-training are split along
'data'; parameters, optimiser state, normaliser and dataset are replicated. The same code runs
unchanged on one device (a mesh of one), and XLA inserts the gradient all-reduce. For several
hosts, call `jax.distributed.initialize()` first; `jax.devices()` then spans all of them.
"""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from gralb_jax.errors import GralbError

try:  # jax.core.Tracer is public in jax 0.10 and 0.11; fall back should it move
    from jax.core import Tracer as _Tracer
except ImportError:  # pragma: no cover
    from jax._src.core import Tracer as _Tracer

AXIS = "data"


def data_mesh(devices=None) -> Mesh:
    return Mesh(np.asarray(devices if devices is not None else jax.devices()), (AXIS,))


def check_divisible(name: str, n: int, mesh: Mesh) -> None:
    d = mesh.devices.size
    if n % d:
        procs = {dev.process_index for dev in mesh.devices.flat}
        where = f", {len(procs)} processes x {d // len(procs)}" if len(procs) > 1 else ""
        raise GralbError(f"{name}={n} must be divisible by the number of devices ({d}{where})")


def shard_leading(tree, mesh: Mesh):
    """Constrain every leaf's leading axis to be split over 'data' (inside jit)."""
    s = NamedSharding(mesh, PartitionSpec(AXIS))
    return jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, s), tree)


def replicate(tree, mesh: Mesh):
    """Place a pytree on every device of the mesh (outside jit)."""
    return jax.device_put(tree, NamedSharding(mesh, PartitionSpec()))


def place(state, key, mesh: Mesh):
    """An init function's state: replicated over the mesh, or left as it is where `key` is traced (under
    jit or eval_shape the caller places it)."""
    return state if isinstance(key, _Tracer) else replicate(state, mesh)
