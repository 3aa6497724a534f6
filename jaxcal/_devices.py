"""The rig axis of a batch over every local device, in fixed chunks.

A batch of rigs is padded (with copies of its last rig) to a multiple of `devices × chunk`,
placed on a 1-D mesh `("rigs",)` with `NamedSharding(mesh, P("rigs"))`, and run by a
compiled `shard_map`: every device maps its shard through the same compiled `vmap` of `chunk`
rigs (`lax.map` over the `(n / chunk, chunk)` reshaped shard), `CALL_CHUNKS` chunks per device
a call, then one chunk a call for the rest. The per-chunk program is the same whatever the
batch and the number of devices, so every rig's result is bit-identical to a batch of one on
one device; the pad is dropped.

On a CPU, JAX sees one device unless told otherwise: `XLA_FLAGS=
--xla_force_host_platform_device_count=N` (set before JAX starts) makes N host devices, one
per core. `default_host_devices` sets it for the command line and the benchmarks.
"""

import functools
import os
import sys
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

HOST_DEVICE_FLAG = "--xla_force_host_platform_device_count"

CALL_CHUNKS = 8
"""Chunks per device in one compiled call of `map_rigs`. A batch runs as calls of 8 chunks
per device, then single chunks: two compilations per rig shape, whatever the batch size."""


def default_host_devices(count: int | None = None) -> bool:
    """Make every CPU core a JAX host device: set `XLA_FLAGS=
    --xla_force_host_platform_device_count=count` (default `os.cpu_count()`), unless the user
    has set `XLA_FLAGS` or JAX's backends are already initialised (then it has no effect).

    **Returns:**

    Whether the flag was set.
    """
    if "XLA_FLAGS" in os.environ or _backends_initialised():
        return False
    count = os.cpu_count() if count is None else count
    if not count or count < 2:
        return False
    os.environ["XLA_FLAGS"] = f"{HOST_DEVICE_FLAG}={count}"
    return True


def _backends_initialised() -> bool:
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # pragma: no cover - a JAX without that helper
        return True


def rig_mesh(devices: Sequence[jax.Device] | None = None) -> Mesh:
    """A 1-D mesh `("rigs",)` over `devices` (default: every local device)."""
    devices = jax.local_devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("devices must name at least one device")
    return Mesh(np.asarray(devices), ("rigs",))


def map_rigs(
    fn: Callable,
    per_rig,
    shared,
    options: dict | None = None,
    *,
    chunk: int | None,
    devices: Sequence[jax.Device] | None = None,
):
    """`fn(per_rig, shared, **options)` mapped over the leading rig axis of every leaf of
    `per_rig` (`shared` is the same for all rigs), on every device of `devices`, in chunks.

    **Arguments:**

    - `fn`: a pure function of one rig; a module-level function (it is a static argument of
      the compiled program, as are the `options`, which must be hashable).
    - `per_rig`: a pytree of arrays (None leaves allowed) with a leading rig axis `B`.
    - `shared`: a pytree of arrays passed whole to every rig.
    - `options`: keyword arguments of `fn`, static.
    - `chunk`: rigs per compiled `vmap`; None: one `vmap` over each device's shard (results
      then depend on the batch size in the last bits).
    - `devices`: default every local device.

    **Returns:**

    `fn`'s output with a leading rig axis `B`.
    """
    mesh = rig_mesh(devices)
    n_rigs = jax.tree.leaves(per_rig)[0].shape[0]
    shared = jax.tree.map(lambda x: jax.device_put(x, NamedSharding(mesh, P())), shared)
    options = tuple(sorted((options or {}).items()))
    if chunk is None:
        per_device = -(-n_rigs // mesh.size)
        calls = [(0, per_device)]
    else:
        n_chunks = -(-n_rigs // (mesh.size * chunk))  # per device
        many, few = divmod(n_chunks, CALL_CHUNKS)
        calls = [(i * CALL_CHUNKS, CALL_CHUNKS) for i in range(many)]
        calls += [(many * CALL_CHUNKS + i, 1) for i in range(few)]
        calls = [(start * chunk, length * chunk) for start, length in calls]
    if mesh.size == 1 and chunk is None:
        return _vmapped(per_rig, shared, fn, options)
    if mesh.size == 1:
        # One device: the compiled `vmap` of one chunk, called chunk by chunk (no shard_map:
        # under it, `lax.map` over the optimistix solves of the distortion start fails to
        # trace), the same per-chunk program as on several devices' blocks.
        return _chunked(fn, per_rig, shared, options, chunk, n_rigs)
    parts = []
    for start, length in calls:  # in rigs per device
        lo, hi = start * mesh.size, (start + length) * mesh.size
        part = jax.tree.map(lambda x, lo=lo, hi=hi: _placed(x, lo, hi, mesh), per_rig)
        parts.append(_sharded(part, shared, fn, options, mesh, chunk))
    if len(parts) == 1:
        out = parts[0]
    else:
        out = jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    return jax.tree.map(lambda x: x[:n_rigs], out)


def _chunked(fn, per_rig, shared, options, chunk: int, n_rigs: int):
    """`fn` over the rigs of one device, `chunk` rigs per call of one compiled `vmap`."""
    n_chunks = -(-n_rigs // chunk)
    parts = []
    for i in range(n_chunks):
        lo, hi = i * chunk, (i + 1) * chunk
        part = jax.tree.map(lambda x, lo=lo, hi=hi: _padded(x, lo, hi), per_rig)
        parts.append(_vmapped(part, shared, fn, options))
    out = parts[0] if len(parts) == 1 else jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
    return jax.tree.map(lambda x: x[:n_rigs], out)


@functools.partial(jax.jit, static_argnames=("fn", "options"))
def _vmapped(per_rig, shared, fn, options):
    return jax.vmap(functools.partial(fn, **dict(options)), in_axes=(0, None))(per_rig, shared)


def _padded(x, lo: int, hi: int):
    """Rigs `lo:hi` of `x`, padded with copies of its last rig."""
    part = x[lo:hi]
    pad = hi - lo - part.shape[0]
    if pad:
        part = jnp.concatenate([part, jnp.repeat(x[-1:], pad, axis=0)])
    return part


def _placed(x, lo: int, hi: int, mesh: Mesh):
    """Rigs `lo:hi` of `x`, padded with copies of its last rig, on the mesh along `rigs`."""
    return jax.device_put(_padded(x, lo, hi), NamedSharding(mesh, P("rigs")))


@functools.partial(jax.jit, static_argnames=("fn", "options", "mesh", "chunk"))
def _sharded(per_rig, shared, fn, options, mesh, chunk):
    one = jax.vmap(functools.partial(fn, **dict(options)), in_axes=(0, None))

    def local(args, shared):
        if chunk is None:
            return one(args, shared)
        n = jax.tree.leaves(args)[0].shape[0]
        blocks = jax.tree.map(lambda x: x.reshape(n // chunk, chunk, *x.shape[1:]), args)
        # By hand rather than `lax.map(..., batch_size=chunk)`, which fails on outputs of
        # zero size (the linear path's empty `cov`).
        out = jax.lax.map(lambda a: one(a, shared), blocks)
        return jax.tree.map(lambda x: x.reshape(n, *x.shape[2:]), out)

    return jax.shard_map(
        local, mesh=mesh, in_specs=(P("rigs"), P()), out_specs=P("rigs"), check_vma=False
    )(per_rig, shared)
