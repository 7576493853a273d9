"""Spreading lanes over several devices with ``jax.shard_map``: each device runs its own copy of
the kernel on its share of a chunk, so no device waits for another's slowest lane."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._compile import kernel
from .._validation import is_traced
from ._kernel import run_lanes, run_queue

__all__ = ["BATCH_AXIS", "batch_params_axis", "pad_lanes", "put_sharded", "queue_sharded",
           "resolve_devices", "segment_sharded"]

BATCH_AXIS = "batch"


def resolve_devices(devices, q0s):
    """(mesh over the devices to use or None, (q sharding, per-lane sharding) to return or None).

    ``devices=None`` uses the sharding of ``q0s`` when it is a ``jax.Array`` spread over several
    devices (and returns results with the same sharding), and one device otherwise.
    """
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    if devices is None:
        sharding = getattr(q0s, "sharding", None)
        if not isinstance(q0s, jax.Array) or is_traced(q0s) or sharding is None \
                or len(sharding.device_set) < 2:
            return None, None
        if isinstance(sharding, NamedSharding):
            devs = list(sharding.mesh.devices.flat)
            spec = sharding.spec
            lane = NamedSharding(sharding.mesh, PartitionSpec(spec[0] if len(spec) else None))
        else:
            devs = sorted(sharding.device_set, key=lambda d: d.id)
            lane = None
        mesh = Mesh(np.array(devs), (BATCH_AXIS,))
        if lane is None:
            lane = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
        return mesh, (sharding, lane)
    if isinstance(devices, str):
        if devices != "all":
            raise ValueError(f"devices must be None, 'all' or a list of jax devices, got "
                             f"{devices!r}")
        devs = jax.devices()
    else:
        devs = list(devices)
        if not devs or not all(isinstance(d, jax.Device) for d in devs):
            raise ValueError(f"devices must be None, 'all' or a non-empty list of jax devices "
                             f"(e.g. jax.devices()), got {devices!r}")
        if len({d.id for d in devs}) != len(devs):
            raise ValueError("devices lists the same device twice")
    return Mesh(np.array(devs), (BATCH_AXIS,)), None


def batch_params_axis(params, B, batch_params):
    """The vmap axis of ``params`` for a batch of B: 0 when ``batch_params`` (every leaf must
    then have a leading axis of length B), else None."""
    if not batch_params:
        return None
    bad = [jnp.shape(x) for x in jax.tree_util.tree_leaves(params)
           if jnp.ndim(x) < 1 or jnp.shape(x)[0] != B]
    if bad or params is None:
        raise ValueError(f"batch_params=True needs every leaf of params to have a leading "
                         f"axis of length B = {B}; got leaves of shapes {bad or 'none'}")
    return 0


def pad_lanes(x, D):
    """``x`` with its last row repeated until its leading axis divides by D devices."""
    x = jnp.asarray(x)
    pad = (-x.shape[0]) % D
    return jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]) if pad else x


def _local(solver, opts, mesh):
    """The step solver and options each device runs inside ``shard_map`` (on CPU devices,
    LAPACK one matrix per call)."""
    platform = mesh.devices.flat[0].platform
    return solver.sharded(platform), opts._replace(per_matrix=opts.per_matrix
                                                   or platform == "cpu")


def lane_spec(ndim):
    """The PartitionSpec of an array whose leading axis is the lanes."""
    from jax.sharding import PartitionSpec

    return PartitionSpec(BATCH_AXIS, *([None] * (ndim - 1)))


def put_sharded(tree, mesh):
    """Every leaf of ``tree`` placed on ``mesh``, split along its leading (lane) axis."""
    from jax.sharding import NamedSharding

    return jax.tree_util.tree_map(
        lambda a: jax.device_put(a, NamedSharding(mesh, lane_spec(np.ndim(a)))), tree)


@kernel(static_argnames=("cons", "solver", "opts", "mesh"))
def segment_sharded(cons, solver, opts, mesh, state, t, params, atol, rtol, exit_active):
    """:func:`run_lanes` on every device's share of the lanes, each device with its own loop."""
    specs = jax.tree_util.tree_map(lambda a: lane_spec(a.ndim), state)
    local_solver, local_opts = _local(solver, opts, mesh)

    def local(st):
        return run_lanes(cons, local_solver, local_opts, st, t, params, atol, rtol,
                         exit_active)

    return jax.shard_map(local, mesh=mesh, in_specs=(specs,), out_specs=specs,
                         check_vma=False)(state)


@kernel(static_argnames=("cons", "solver", "opts", "mesh", "lanes"))
def queue_sharded(cons, solver, opts, mesh, queue, counts, t, params, atol, rtol, lanes,
                  refill_at, exit_active):
    """:func:`run_queue` on every device's share of the queue's rows (``counts``: the real
    rows of each share), each device with its own ``lanes`` lanes."""
    specs = jax.tree_util.tree_map(lambda a: lane_spec(a.ndim), queue)
    local_solver, local_opts = _local(solver, opts, mesh)

    def local(q, count):
        return run_queue(cons, local_solver, local_opts, q, count[0], t, params, atol, rtol,
                         lanes, refill_at, exit_active)

    return jax.shard_map(local, mesh=mesh, in_specs=(specs, lane_spec(1)), out_specs=specs,
                         check_vma=False)(queue, counts)
