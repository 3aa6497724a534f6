"""Synthetic rigs with ground truth: cameras, sphere layouts, contour samples, pixel noise.

Every function takes one rig and a PRNG key and is jit/vmap-able, so thousands of rigs are one
call: `jax.vmap(lambda k: synth.random_rig(k))(jax.random.split(key, 10_000))`. Shape arguments
(`n_views`, `n_spheres`, `n_points`) must be static under `jit`.

Frames and units: camera frame x right, y down, z forward; pixels as OpenCV; sphere centres
in the units of the radii.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from ..geometry.sphere import contour_samples as contour_samples
from ..geometry.sphere import inverse_intrinsics, sphere_conic
from .placement import image_disc, place_spheres


class Rig(eqx.Module):
    """A synthetic rig: contours of `S` spheres in each of `V` views, with the truth."""

    points: Float[Array, "V S N 2"]
    """Contour samples in pixels (distorted and noisy as requested)."""
    mask: Bool[Array, "V S N"]
    """True for every point (synthetic contours are complete)."""
    K: Float[Array, "3 3"]
    """True intrinsics."""
    dist: Float[Array, "2"]
    """True radial distortion `(k1, k2)`."""
    centres: Float[Array, "V S 3"]
    """True sphere centres in each view's camera frame."""
    radii: Float[Array, " S"]
    """True sphere radii."""
    conics: Float[Array, "V S 3 3"]
    """Exact sphere-image conics without distortion, normalised, in pixels."""
    image_size: Float[Array, "2"]
    """Image width and height in pixels."""
    ok: Bool[Array, ""]
    """Whether the layout sampler placed every sphere (in view, images apart)."""


def random_intrinsics(
    key: PRNGKeyArray,
    image_size: tuple[float, float] = (640.0, 480.0),
    *,
    focal: tuple[float, float] = (500.0, 1200.0),
    aspect: tuple[float, float] = (0.8, 1.25),
    skew: tuple[float, float] = (-3.0, 3.0),
    principal_offset: float = 0.1,
    dtype=None,
) -> Float[Array, "3 3"]:
    """A random `K`: `fx` uniform in `focal`, `fy = fx / aspect`, skew uniform in `skew`
    (pixels), principal point within `principal_offset × (width, height)` of the image centre."""
    dtype = dtype or jnp.result_type(float)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    w, h = image_size
    fx = jax.random.uniform(k1, (), dtype, *focal)
    fy = fx / jax.random.uniform(k2, (), dtype, *aspect)
    s = jax.random.uniform(k3, (), dtype, *skew)
    offset = jax.random.uniform(k4, (2,), dtype, -principal_offset, principal_offset)
    u0, v0 = (w - 1) / 2 + offset[0] * w, (h - 1) / 2 + offset[1] * h
    zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
    return jnp.array([[fx, s, u0], [zero, fy, v0], [zero, zero, one]])


def _place_view(key, K, radii, image_size, image_radius, margin, gap, n_candidates):
    """Centres of `S` spheres in one view: candidates at random pixels and image radii,
    accepted in turn by `place_spheres`."""
    dtype = K.dtype
    k1, k2 = jax.random.split(key)
    w, h = image_size
    uv = jax.random.uniform(k1, (n_candidates, 2), dtype) * jnp.array([[w, h]], dtype)
    rho = jax.random.uniform(k2, (n_candidates,), dtype, *image_radius)
    k_inv = inverse_intrinsics(K)

    def candidate(slot, x):
        uv_c, rho_c = x
        r = radii[slot]
        depth = jnp.sqrt(K[0, 0] * K[1, 1]) * r / rho_c
        centre = depth * (k_inv @ jnp.append(uv_c, 1.0))
        mid, a = image_disc(centre, r, K)
        return centre, mid[None], a[None], jnp.ones(1, bool)

    return place_spheres((uv, rho), candidate, radii.shape[0], 1, image_size, margin, gap, dtype)


def random_spheres(
    key: PRNGKeyArray,
    K: Float[Array, "3 3"],
    n_views: int = 3,
    n_spheres: int = 3,
    *,
    radii: Float[Array, " S"] | float = 1.0,
    image_size: tuple[float, float] = (640.0, 480.0),
    image_radius: tuple[float, float] = (40.0, 90.0),
    margin: float = 5.0,
    gap: float = 5.0,
    n_candidates: int = 64,
) -> tuple[Float[Array, "V S 3"], Bool[Array, ""]]:
    """Random sphere centres in each view's camera frame, every sphere image in the image.

    Each sphere's image has a radius of about `image_radius` pixels and lies at least `margin`
    pixels inside the image; sphere images of one view are at least `gap` pixels apart (their
    circumscribed discs). Returns `(centres, ok)`; `ok` is False if `n_candidates` draws per
    view did not place every sphere (then the unplaced centres are zero).
    """
    radii = jnp.broadcast_to(jnp.asarray(radii, K.dtype), (n_spheres,))
    keys = jax.random.split(key, n_views)
    place = lambda k: _place_view(  # noqa: E731
        k, K, radii, image_size, image_radius, margin, gap, n_candidates
    )
    centres, ok = jax.vmap(place)(keys)
    return centres, jnp.all(ok)


# make_rig takes contour_samples' arguments, in the same order, deliberately: a rig is those
# samples with the truth beside them.
def make_rig(
    key: PRNGKeyArray,
    K: Float[Array, "3 3"],
    centres: Float[Array, "V S 3"],
    radii: Float[Array, " S"] | float = 1.0,
    n_points: int = 200,
    *,
    noise_px: float | Float[Array, ""] = 0.0,
    dist: Float[Array, "2"] | None = None,
    image_size: tuple[float, float] = (640.0, 480.0),
    ok: Bool[Array, ""] | bool = True,
) -> Rig:
    """A `Rig` for a given camera and sphere layout."""
    n_views, n_spheres = centres.shape[:2]
    radii = jnp.broadcast_to(jnp.asarray(radii, K.dtype), (n_spheres,))
    dist_ = jnp.zeros(2, K.dtype) if dist is None else jnp.asarray(dist, K.dtype)
    points = contour_samples(key, K, centres, radii, n_points, noise_px=noise_px, dist=dist_)
    conic = jax.vmap(jax.vmap(sphere_conic, in_axes=(0, 0, None)), in_axes=(0, None, None))
    return Rig(
        points=points,
        mask=jnp.ones(points.shape[:-1], bool),
        K=K,
        dist=dist_,
        centres=centres,
        radii=radii,
        conics=conic(centres, radii, K),
        image_size=jnp.asarray(image_size, K.dtype),
        ok=jnp.asarray(ok),
    )


def random_rig(
    key: PRNGKeyArray,
    n_views: int = 3,
    n_spheres: int = 3,
    n_points: int = 200,
    *,
    noise_px: float | Float[Array, ""] = 0.0,
    K: Float[Array, "3 3"] | None = None,
    dist: Float[Array, "2"] | None = None,
    radii: Float[Array, " S"] | float = 1.0,
    image_size: tuple[float, float] = (640.0, 480.0),
    image_radius: tuple[float, float] = (40.0, 90.0),
    dtype=None,
) -> Rig:
    """A random rig: a random camera (unless `K` is given), random sphere layouts in every
    view, contour samples and noise. `Rig.ok` says whether every sphere could be placed."""
    dtype = dtype or (jnp.result_type(float) if K is None else jnp.asarray(K).dtype)
    k_cam, k_layout, k_points = jax.random.split(key, 3)
    K = random_intrinsics(k_cam, image_size, dtype=dtype) if K is None else jnp.asarray(K, dtype)
    centres, ok = random_spheres(
        k_layout,
        K,
        n_views,
        n_spheres,
        radii=radii,
        image_size=image_size,
        image_radius=image_radius,
    )
    return make_rig(
        k_points,
        K,
        centres,
        radii,
        n_points,
        noise_px=noise_px,
        dist=dist,
        image_size=image_size,
        ok=ok,
    )
