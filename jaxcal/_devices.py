"""The rig axis of a batch over every local device, in fixed chunks.

A batch of rigs is padded (with copies of its last rig) to a multiple of `devices × chunk`
and split into one contiguous block per device; every device maps its block through the same
compiled single-device `vmap` of `chunk` rigs, one chunk a call. Each device's results become
its shard of one array with `NamedSharding(Mesh(devices, ("rigs",)), P("rigs"))`, and the pad
is dropped. Every chunk runs the same program whatever the batch and the number of devices, so
every rig's result is bit-identical to a batch of one on one device.

The devices run at the same time, GPUs and CPU host devices alike, with every call dispatched
from the calling thread: dispatch returns before the program has run (XLA's CPU client runs it
on a thread of its own pool, after the device's previous program), so the only care is that no
device's work is queued behind another device's. Every device's inputs are cut and placed
before any chunk is dispatched (a block cut on the device that holds the batch after that
device's chunks would wait for them: the devices took turns), and only single-device programs
run, the inputs and outputs of several devices handled through their shards (one program over
the mesh waits for all the devices).

Not a program partitioned over the mesh (`shard_map`, or `jit` with sharded inputs): XLA
compiles those through its SPMD pipeline, whose code differs from the single-device program's
in the last bits, which moves the refinement's stopping point (relative differences ~1e-11 in
float64). The price of one program per device is one compilation per device.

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
    then: Sequence[tuple[Callable, dict]] = (),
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
    - `then`: later stages `(fn_k, options_k)`, each a function like `fn` applied to the
      previous stage's output for the same chunk (`fn_k(previous, {}, **options_k)`), on the
      same device: a pipeline of separately compiled programs whose intermediate results are
      never gathered and cut again (for a pytree of many leaves, those eager slices and
      concatenations cost as much as a small program).

    **Returns:**

    The last stage's output with a leading rig axis `B`, sharded along `rigs` over the devices.
    """
    mesh = rig_mesh(devices)
    devices = list(mesh.devices.flat)
    n_rigs = jax.tree.leaves(per_rig)[0].shape[0]
    stages = [(fn, options), *then]
    stages = [(f, tuple(sorted((o or {}).items()))) for f, o in stages]
    if not n_rigs:
        out = _vmapped(per_rig, shared, *stages[0])
        for f, o in stages[1:]:
            out = _vmapped(out, {}, f, o)
        return out
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((per_rig, shared))):
        # Traced (under the caller's `jit` or `eval_shape`): the same chunks, placed by the
        # caller's program rather than by device.
        mesh = rig_mesh(devices[:1])
        devices = [None]
    per_device = -(-n_rigs // mesh.size)  # rigs
    if chunk is not None:
        per_device = -(-per_device // chunk) * chunk
    size = per_device if chunk is None else chunk
    starts = range(0, per_device, size)
    # Every device runs its contiguous block of rigs, `size` at a time, through the same
    # single-device program (`_vmapped`): the same compiled code on every device, hence the
    # same bits as one device. (A program partitioned over the mesh — `shard_map`, or `jit`
    # with sharded inputs — is compiled by XLA's SPMD pipeline, whose code differs from the
    # single-device program's in the last bits, enough to move the refinement's stopping
    # point.) All from this thread (the devices run at once: see the module's docstring), in
    # three passes: (1) every device's block is cut and placed; (2) the chunks are dispatched
    # in turn over the devices, chunk `i` of every device before chunk `i + 1` of any (the CPU
    # client lets a device hold 32 programs in flight, then dispatch waits for one to finish:
    # by then every device has its share); (3) the results are gathered.
    inputs = []
    for d, device in enumerate(devices):
        lo = d * per_device
        block = jax.tree.map(
            lambda x, lo=lo, device=device: _block(x, lo, lo + per_device, device), per_rig
        )
        common = shared if device is None else jax.device_put(shared, device)
        chunks = _split(block, size, len(starts))
        inputs.append((chunks, common))
    # Every chunk of a stage is dispatched before any of the next (a later stage waiting on
    # its input would hold one of the device's workers).
    parts = [list(chunks) for chunks, _ in inputs]
    for k, (f, o) in enumerate(stages):
        for i in range(len(starts)):
            for d, (_, common) in enumerate(inputs):
                parts[d][i] = _vmapped(parts[d][i], common if k == 0 else {}, f, o)
    shards = [_concatenated(done) for done in parts]
    if mesh.size == 1:
        return jax.tree.map(lambda x: x[:n_rigs], shards[0])
    if n_rigs == mesh.size * per_device:
        sharding, pieces = NamedSharding(mesh, P("rigs")), shards
    else:
        # The pad dropped: every device gets all the rigs (a replicated array, as slicing
        # the sharded array would give), copied from the devices' blocks by single-device
        # programs rather than by one program over the mesh.
        kept = [
            jax.tree.map(lambda x, k=k: x[:k], shard)
            for d, shard in enumerate(shards)
            if (k := min(per_device, n_rigs - d * per_device)) > 0
        ]
        sharding = NamedSharding(mesh, P())
        pieces = [
            _concatenated([jax.device_put(part, device) for part in kept]) for device in devices
        ]
    return jax.tree.map(
        lambda *xs: jax.make_array_from_single_device_arrays(
            (n_rigs, *xs[0].shape[1:]), sharding, xs
        ),
        *pieces,
    )


def _concatenated(parts):
    return parts[0] if len(parts) == 1 else _joined(parts)


# Cutting a block into chunks and joining the chunks' results are each one program: eager
# slices and concatenations cost a dispatch per leaf and chunk (measured: 7.4 and 1.8 ms for
# 16 chunks of 64 rigs, against 4.2 and 0.5 ms as programs; the linear path's whole batch
# takes ~100 ms).


@functools.partial(jax.jit, static_argnames=("size", "count"))
def _split(tree, size: int, count: int):
    """The first `count` chunks of `size` rigs of every leaf of `tree`, in order."""
    if count == 1 and all(x.shape[0] == size for x in jax.tree.leaves(tree)):
        return [tree]
    return [
        jax.tree.map(lambda x, i=i: jax.lax.slice_in_dim(x, i * size, (i + 1) * size), tree)
        for i in range(count)
    ]


@jax.jit
def _joined(parts):
    """The chunks' results `parts` (a list of pytrees) joined along the rig axis."""
    return jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)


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


def _block(x, lo: int, hi: int, device: jax.Device | None):
    """Rigs `lo:hi` of `x` (padded with copies of its last rig) on `device` (None: traced, where
    the caller's program puts them).

    An array over several devices (the output of an earlier `map_rigs`) is cut from its
    shards, preferring those on `device`, by single-device programs: slicing the array itself
    would run one program over all its devices, which waits for all of them.
    """
    if device is None or not isinstance(x, jax.Array) or len(x.sharding.device_set) == 1:
        part = _padded(x, lo, hi)
        return part if device is None else jax.device_put(part, device)
    n = x.shape[0]
    shards = {}
    for shard in x.addressable_shards:
        if any(s != slice(None) for s in shard.index[1:]):  # split along another axis
            return jax.device_put(_padded(x, lo, hi), device)
        start, stop, _ = shard.index[0].indices(n)
        if (start, stop) not in shards or shard.device == device:
            shards[start, stop] = shard.data
    # The real rigs `a:b` (at least the last rig, the pad's model), then the pad.
    a = min(lo, n - 1)
    b = max(min(hi, n), a + 1)
    pieces = []
    while a < b:
        start, stop = max((k for k in shards if k[0] <= a < k[1]), key=lambda k: k[1])
        end = min(stop, b)
        pieces.append(jax.device_put(shards[start, stop][a - start : end - start], device))
        a = end
    part = pieces[0] if len(pieces) == 1 else jnp.concatenate(pieces)
    if lo >= n:
        return jnp.repeat(part[-1:], hi - lo, axis=0)
    pad = hi - min(hi, n)
    return jnp.concatenate([part, jnp.repeat(part[-1:], pad, axis=0)]) if pad else part
