"""One chunk of a study: its rigs generated from their keys, calibrated, as NumPy arrays.

Rig `j` of every grid point is drawn from `fold_in(PRNGKey(seed), j)`: the grid points share
their random draws (common random numbers), so that differences between grid points are not
swamped by rig-to-rig variation, and a rig's draw does not depend on the chunk size.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._calibrate import calibrate_batch
from ..synth.rigs import random_rig
from ._config import ConfigError
from ._store import GEN_BLOCK, Plan


def make_plan(config: dict) -> Plan:
    """The plan of a normalised configuration (`load_config`), with the standard deviations
    `calibrate_batch` reports for it (none without refinement), found by `jax.eval_shape`; this
    also checks `[calibrate]` against `calibrate_batch`'s own validation.

    **Raises:**

    `ConfigError` naming `[calibrate]` for options `calibrate_batch` refuses.
    """
    bare = Plan.make(config, ())
    point, dtype = bare.grid[0], config["study"]["dtype"]
    shape = (1, point.get("n_views", 3), point.get("n_spheres", 3), point.get("n_points", 200), 2)
    kwargs = bare.calibrate_kwargs()
    try:
        cal = jax.eval_shape(
            lambda p: calibrate_batch(p, None, **kwargs), jax.ShapeDtypeStruct(shape, dtype)
        )
    except (ValueError, TypeError) as error:
        raise ConfigError(f"[calibrate]: {error}") from error
    return Plan.make(config, tuple(cal.std))


@functools.cache
def _generator(n_views: int, n_spheres: int, n_points: int, has_K: bool, dtype: str):
    """Jitted `(keys, parameters) -> (points, K, dist, ok)` for one rig shape; the
    floating-point parameters are traced, so grid points of one shape share a compilation."""

    def one(key, noise_px, dist, radii, image_size, image_radius, K):
        rig = random_rig(
            key,
            n_views,
            n_spheres,
            n_points,
            noise_px=noise_px,
            K=K if has_K else None,
            dist=dist,
            radii=radii,
            image_size=image_size,
            image_radius=image_radius,
            dtype=jnp.dtype(dtype),
        )
        return rig.points, rig.K, rig.dist, rig.ok

    def many(base, index, *params):
        keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(base, index)
        out = jax.vmap(one, in_axes=(0,) + (None,) * 6)(keys, *params)
        return keys, out

    return jax.jit(many)


def _rig_arguments(point: dict, dtype: str):
    """Static shape arguments and traced parameters of one grid point."""
    n_views = point.get("n_views", 3)
    n_spheres = point.get("n_spheres", 3)
    n_points = point.get("n_points", 200)
    f = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    radii = jnp.broadcast_to(f(point.get("radii", 1.0)), (n_spheres,))
    params = (
        f(point.get("noise_px", 0.0)),
        f(point.get("dist", [0.0, 0.0])),
        radii,
        f(point.get("image_size", [640.0, 480.0])),
        f(point.get("image_radius", [40.0, 90.0])),
        f(point.get("K", np.eye(3))),
    )
    return (n_views, n_spheres, n_points, "K" in point, dtype), params


def generate(plan: Plan, start: int, stop: int):
    """The rigs `start:stop` of the study (global rig indices): a list of segments, one per
    grid point they span, each `(grid_index, rig_indices, keys, points, K, dist, ok)`."""
    dtype = plan.config["study"]["dtype"]
    rigs = plan.config["study"]["rigs"]
    base = jax.random.PRNGKey(plan.config["study"]["seed"])
    block = min(GEN_BLOCK, plan.chunk)
    segments = []
    for g in range(start // rigs, (stop - 1) // rigs + 1):
        lo, hi = max(start, g * rigs), min(stop, (g + 1) * rigs)
        index = np.arange(lo - g * rigs, hi - g * rigs)
        static, params = _rig_arguments(plan.grid[g], dtype)
        gen = _generator(*static)
        n_pad = -len(index) % block
        padded = np.concatenate([index, np.repeat(index[-1:], n_pad)])
        parts = [
            gen(base, jnp.asarray(padded[i : i + block]), *params)
            for i in range(0, len(padded), block)
        ]
        n = len(index)
        keys, (points, K, dist, ok) = jax.tree.map(lambda *xs, n=n: jnp.concatenate(xs)[:n], *parts)
        segments.append((g, index, keys, points, K, dist, ok))
    return segments


def calibrate(plan: Plan, segments) -> dict[str, np.ndarray]:
    """Calibrate generated segments: the chunk's arrays, by field name (`Plan.fields`)."""
    kwargs = plan.calibrate_kwargs()
    out = {name: [] for name in plan.fields}
    for g, index, keys, points, K, dist, ok in segments:
        cal = calibrate_batch(points, None, **kwargs)
        n = len(index)
        values = {
            "key": keys,
            "grid_index": np.full(n, g, np.int32),
            "rig_index": index.astype(np.int64),
            "K": cal.K,
            "dist": cal.dist,
            "status": cal.status,
            "rms_px": cal.rms_px,
            "K_true": K,
            "dist_true": dist,
            "layout_ok": ok,
            **{f"std_{name}": s for name, s in cal.std.items()},
        }
        for name in plan.grid_axes:
            values[name] = np.broadcast_to(
                np.asarray(plan.grid[g][name]), (n, *plan.fields[name].shape)
            )
        for name, spec in plan.fields.items():
            out[name].append(np.asarray(values[name]).astype(spec.dtype, copy=False))
    return {name: np.concatenate(parts) for name, parts in out.items()}


def compute_chunk(plan: Plan, c: int) -> dict[str, np.ndarray]:
    """Generate and calibrate the rigs of chunk `c`."""
    start, stop = plan.chunk_range(c)
    return calibrate(plan, generate(plan, start, stop))
