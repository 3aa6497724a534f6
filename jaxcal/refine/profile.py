"""The focal length's profile likelihood: an honest σ where the local one is not.

With k1, k2 free, one camera's sphere images barely determine the focal length (DESIGN,
"Distortion and the focal length"): the residual is nearly flat along a valley in which f and
the distortion trade off. There the local covariance σ̂² (JᵀJ)⁻¹ at the optimum describes the
curvature at one point of the valley and can be many times too small (measured: σ(fx) 23 px
reported where the Cramér–Rao σ is 860 px). The profile looks at the whole valley: the
focal lengths are held at a grid of values and everything else (principal point, skew,
distortion, every sphere centre) is refined for each; the 1-σ interval is where the profiled
SSR exceeds its minimum by at most σ̂². For a quadratic profile its half-width is exactly the
local σ. A flat valley is also curved: a noise draw can leave a narrow dip in it (measured: the
profile 0.6 σ̂² lower at f = 380 than anywhere from 500 to 1500 px, for a true 680), where both
the local σ and the 1-σ profile interval are small although the data cannot exclude the rest of
the valley. So the reported σ of every parameter is also at least its local σ at each grid point
within the 3-σ profile region (ΔSSR ≤ 9 σ̂²): the uncertainty at the valley's plausible points.

The grid's best point is also a better start for the full refinement than the linear one,
which is poor or indefinite exactly when the valley is flat.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..geometry.sphere import centre_from_conic
from .refine import Layout, RefineData, camera_covariance, init_distortion, refine

PROFILE_SCALES = tuple(3.0 ** (k / 4) for k in range(-4, 5))
"""Focal lengths of the profile grid, as multiples of the start's: 1/3 … 3, log-spaced."""

PLAUSIBLE = 9.0
"""Grid points whose ΔSSR is at most this × σ̂² (the 3-σ profile region) lend their local σ."""

MAX_WIDTH = 10.0
"""Cap of the focal lengths' σ, in multiples of themselves: beyond it a σ says no more than
"undetermined" (a flat profile's extrapolation, or the valley's far end, is unbounded)."""


# Deliberately the fields of `Refinement` with a grid axis: one refinement per focal length.
class FocalProfile(NamedTuple):
    """The refinements with the focal lengths held fixed, one per grid point `G`."""

    focal: Float[Array, " G"]
    """Geometric-mean focal length √(fx fy) of each grid point, pixels."""
    ssr: Float[Array, " G"]
    """Sum of squared residuals (pixels²) after refining everything else; inf if not finite."""
    K: Float[Array, "G 3 3"]
    dist: Float[Array, "G 2"]
    q: Float[Array, "G M 3"]
    """Sphere centres in radius units."""
    cov: Float[Array, "G n n"]
    """`(JᵀJ)⁻¹` of the full layout's estimated parameters at each grid solution (unit noise)."""


def _without_focal(layout: Layout) -> Layout:
    """`layout` with √(fx fy) fixed: the aspect ratio stays free where fx and fy both were."""
    kept = tuple(n for n in layout.intrinsics if n not in ("f", "fx", "fy"))
    aspect = ("aspect",) if "fx" in layout.intrinsics else ()
    return Layout(aspect + kept, layout.distortion, layout.per_point)


def focal_profile(
    data: RefineData,
    layout: Layout,
    conics: Float[Array, "M 3 3"],
    scales: tuple[float, ...] = PROFILE_SCALES,
    *,
    max_steps: int = 50,
) -> FocalProfile:
    """Refinements of one rig with √(fx fy) (and the skew, to keep the pixel angle) scaled by
    each of `scales` from `data.K0` and held there; every other parameter of `layout` free.

    Each grid point starts from its own sphere centres (`conics` under its K) and its own
    cone-angle distortion, so that the grid explores the valley rather than one basin.
    """
    dtype = data.K0.dtype
    fixed = _without_focal(layout)
    placeholder = jnp.array([0.0, 0.0, 10.0], dtype)
    n_points = jnp.sum(data.weight * data.usable[:, None])

    def one(scale):
        K = data.K0.at[0, :2].multiply(scale).at[1, 1].multiply(scale)
        q0 = jax.vmap(centre_from_conic, in_axes=(0, None))(conics, K)
        ok = data.usable & jnp.all(jnp.isfinite(q0), axis=-1)
        q0 = jnp.where(ok[:, None], q0, placeholder)
        dist0 = data.dist0
        if layout.distortion:
            dist0 = init_distortion(data.points, data.weight, data.usable, K)[0]
        result = refine(
            data._replace(q0=q0, K0=K, dist0=dist0), fixed, max_steps=max_steps, outline=False
        )
        ssr = result.rms_px**2 * n_points
        solution = data._replace(q0=result.q, K0=result.K, dist0=result.dist)
        y = jnp.zeros(layout.size + 3 * data.q0.shape[0], dtype)
        cov = camera_covariance(y, solution, layout)
        finite = jnp.isfinite(ssr) & jnp.all(jnp.isfinite(cov))
        return result.K, result.dist, result.q, jnp.where(finite, ssr, jnp.inf), cov

    K, dist, q, ssr, cov = jax.vmap(one)(jnp.asarray(scales, dtype))
    focal = jnp.sqrt(jnp.abs(K[:, 0, 0] * K[:, 1, 1]))
    return FocalProfile(focal, ssr, K, dist, q, cov)


def _side_width(grid, d, centre, side):
    """Distance from `grid[centre]` to where `d` (√(ΔSSR/σ̂²), sorted by `grid`) first reaches 1
    on one side (`side` = +1 upward, -1 downward), linearly interpolated; extrapolated from the
    outermost point when it never does; 0 when the side has no points."""
    n = grid.shape[0]
    index = jnp.arange(n)
    distance = side * (index - centre)
    beyond = (distance > 0) & jnp.isfinite(d)
    crossed = beyond & (d >= 1)
    # The first crossing in the direction of travel; else the outermost point of the side.
    first = jnp.argmin(jnp.where(crossed, distance, n + 1))
    outermost = jnp.argmax(jnp.where(beyond, distance, -1))
    any_crossed = jnp.any(crossed)
    j = jnp.where(any_crossed, first, outermost)
    # Its neighbour towards the centre, skipping failed grid points.
    inner = (beyond | (distance == 0)) & (distance < distance[j])
    i = jnp.argmax(jnp.where(inner, distance, -1))
    f_i, d_i, f_j, d_j = grid[i], d[i], grid[j], d[j]
    tiny = jnp.finfo(grid.dtype).tiny
    interpolated = f_i + (1 - d_i) / jnp.maximum(d_j - d_i, tiny) * (f_j - f_i)
    extrapolated = grid[centre] + (f_j - grid[centre]) / jnp.maximum(d_j, tiny)
    end = jnp.where(any_crossed, interpolated, extrapolated)
    return jnp.where(jnp.any(beyond), jnp.abs(end - grid[centre]), 0.0)


def profile_width(
    profile: FocalProfile,
    focal: Float[Array, ""],
    ssr_min: Float[Array, ""],
    sigma2: Float[Array, ""],
) -> Float[Array, ""]:
    """Half-width (pixels) of the 1-σ profile-likelihood interval of the geometric-mean focal
    length, the larger of its two sides: the interval where the profiled SSR stays within `σ̂²`
    of `ssr_min`, the full refinement's SSR at `focal`. Exactly σ for a quadratic profile; at
    most `MAX_WIDTH × focal`."""
    grid = jnp.concatenate([profile.focal, focal[None]])
    excess = jnp.maximum(jnp.concatenate([profile.ssr, ssr_min[None]]) - ssr_min, 0.0)
    d = jnp.sqrt(excess / jnp.maximum(sigma2, jnp.finfo(grid.dtype).tiny))
    order = jnp.argsort(grid)
    grid, d = grid[order], d[order]
    centre = jnp.argmax(order == profile.focal.shape[0])
    width = jnp.maximum(_side_width(grid, d, centre, 1), _side_width(grid, d, centre, -1))
    return jnp.minimum(width, MAX_WIDTH * focal)


def profile_std(
    profile: FocalProfile,
    names: tuple[str, ...],
    K: Float[Array, "3 3"],
    cov: Float[Array, "n n"],
    ssr_min: Float[Array, ""],
    sigma2: Float[Array, ""],
) -> Float[Array, " n"]:
    """Standard deviations of `names` (the estimated `PARAMETER_NAMES`, `cov`'s order) that
    do not understate a flat focal valley: each at least its local value (`cov`), its σ̂²-scaled
    local value at every grid point within `PLAUSIBLE` σ̂² of `ssr_min`, and for fx, fy the
    profile's half-width (scaled from √(fx fy) to each); the focal lengths' at most
    `MAX_WIDTH` × themselves."""
    tiny = jnp.finfo(cov.dtype).tiny
    local = jnp.sqrt(jnp.maximum(jnp.diagonal(cov), 0.0))
    plausible = profile.ssr - ssr_min <= PLAUSIBLE * jnp.maximum(sigma2, tiny)
    grid_var = sigma2 * jnp.diagonal(profile.cov, axis1=-2, axis2=-1)
    grid_var = jnp.where(plausible[:, None] & (grid_var > 0), grid_var, 0.0)
    std = jnp.maximum(local, jnp.sqrt(jnp.max(grid_var, axis=0)))
    focal = jnp.sqrt(jnp.abs(K[0, 0] * K[1, 1]))
    width = profile_width(profile, focal, ssr_min, sigma2)
    for i, name in enumerate(names):
        if name in ("fx", "fy"):
            k = ("fx", "fy").index(name)
            std = std.at[i].max(width * jnp.abs(K[k, k]) / jnp.maximum(focal, tiny))
            std = std.at[i].min(MAX_WIDTH * jnp.abs(K[k, k]))
    return std


def with_std(cov: Float[Array, "n n"], std: Float[Array, " n"]) -> Float[Array, "n n"]:
    """`cov` rescaled to the standard deviations `std`, its correlations kept."""
    local = jnp.sqrt(jnp.maximum(jnp.diagonal(cov), 0.0))
    ratio = jnp.where(local > 0, std / jnp.where(local > 0, local, 1.0), 1.0)
    return cov * ratio[:, None] * ratio[None, :]
