"""Placing spheres so that their images are inside every image and clear of each other.

One rule for every generator (one camera's views, several cameras' instants, the demo's
photos): candidates are tried in turn, and one is accepted when every camera sees its image
(a disc around it) at least `margin` pixels inside the image and at least `gap` pixels from
the discs of the spheres accepted before.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..geometry.conic import ellipse_from_conic
from ..geometry.sphere import sphere_conic


def image_disc(
    centre: Float[Array, "3"], radius: Float[Array, ""], K: Float[Array, "3 3"]
) -> tuple[Float[Array, "2"], Float[Array, ""]]:
    """Centre (pixels) and semi-major axis (pixels) of a sphere's image without distortion;
    `centre` in the camera frame, in the units of `radius`."""
    e = ellipse_from_conic(sphere_conic(centre, radius, K))
    return e[:2], e[2]


def fits(footprint, taken_footprints, taken, image_size, margin, gap, separation="disc"):
    """Whether a candidate sphere's images fit: inside every camera's image by `margin` and
    `gap` away from the images of the spheres taken before.

    **Arguments:**

    - `footprint`: the candidate's images in `C` cameras: `(mid (C, 2), a (C,))` discs for
      `separation="disc"`, `(lo (C, 2), hi (C, 2))` bounding boxes for `"box"`; pixels.
    - `taken_footprints`: the same with a leading slot axis `S`; `taken`: `(S,)` bool.
    - `image_size`: `(width, height)`; `margin`, `gap`: pixels.
    - `separation`: discs apart by their radii plus `gap`, or boxes separated along x or y by
      `gap`.
    """
    w, h = image_size
    if separation == "disc":
        mid, a = footprint
        lo, hi = mid - a[:, None], mid + a[:, None]
        t_mid, t_a = taken_footprints
        sep = jnp.linalg.norm(t_mid - mid[None], axis=-1)
        apart = sep > t_a + a[None] + gap
        finite = jnp.isfinite(a)
    else:
        lo, hi = footprint
        t_lo, t_hi = taken_footprints
        apart = jnp.any(lo[None] > t_hi + gap, -1) | jnp.any(hi[None] < t_lo - gap, -1)
        finite = jnp.all(jnp.isfinite(lo) & jnp.isfinite(hi), -1)
    inside = (lo[:, 0] > margin) & (hi[:, 0] < w - 1 - margin)
    inside = inside & (lo[:, 1] > margin) & (hi[:, 1] < h - 1 - margin) & finite
    return jnp.all(inside) & jnp.all(apart | ~taken[:, None])


def place_spheres(
    candidates,
    candidate: Callable,
    n_spheres: int,
    n_cameras: int,
    image_size: tuple[float, float],
    margin: float,
    gap: float,
    dtype,
) -> tuple[Float[Array, "S 3"], Bool[Array, ""]]:
    """Accept candidates in turn (`fits`, disc separation) until `n_spheres` are placed.

    **Arguments:**

    - `candidates`: a pytree of arrays with a leading candidate axis, scanned in order.
    - `candidate(slot, x)`: for sphere slot `slot` (its index among the spheres) and one
      candidate `x`, returns `(centre (3,), mid (C, 2), a (C,), valid (C,))`: the centre to
      store, and in each of the `C` cameras the centre and radius (pixels) of a disc that holds
      the sphere's image and whether the camera sees it (e.g. in front of it).
    - `image_size`: `(width, height)` pixels; `margin`, `gap`: pixels.

    **Returns:** the `(S, 3)` accepted centres (zeros for slots never filled) and whether all
    `S` were placed.
    """

    def step(carry, x):
        centres, mids, radii, count = carry
        slot = jnp.minimum(count, n_spheres - 1)
        centre, mid, a, valid = candidate(slot, x)
        taken = jnp.arange(n_spheres) < count
        ok = fits((mid, a), (mids, radii), taken, image_size, margin, gap) & jnp.all(valid)
        accept = ok & (count < n_spheres)
        centres = jnp.where(accept, centres.at[slot].set(centre), centres)
        mids = jnp.where(accept, mids.at[slot].set(mid), mids)
        radii = jnp.where(accept, radii.at[slot].set(a), radii)
        return (centres, mids, radii, count + accept), None

    init = (
        jnp.zeros((n_spheres, 3), dtype),
        jnp.zeros((n_spheres, n_cameras, 2), dtype),
        jnp.zeros((n_spheres, n_cameras), dtype),
        jnp.array(0),
    )
    (centres, _, _, count), _ = jax.lax.scan(step, init, candidates)
    return centres, count == n_spheres
