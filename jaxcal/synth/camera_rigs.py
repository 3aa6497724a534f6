"""Synthetic multi-camera rigs with ground truth: cameras around a workspace, spheres moved in it.

`random_camera_rig` places `C` cameras around a spherical workspace (centred at the world
origin, z up), each looking at it from 1–2 m with a focal length that makes the workspace fill
the image, and moves `S` spheres through `V` positions inside it, every sphere image inside
every image and clear of the others of its instant. The truth is expressed as `calibrate_cameras`
reports it: the world frame is camera 0's, `R[0] = I`, `t[0] = 0`. jit/vmap-able over keys;
shape arguments are static.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from ..geometry.algebra import normalize
from ..geometry.pose import camera_centres as _camera_centres
from ..geometry.sphere import contour_samples
from .placement import image_disc, place_spheres


class CameraRig(eqx.Module):
    """A synthetic multi-camera rig: `C` cameras seeing `S` spheres at `V` instants, with truth.
    Poses are camera-from-world (`x_cam = R x_world + t`) in camera 0's frame."""

    points: Float[Array, "C V S N 2"]
    """Contour samples in pixels (distorted and noisy as requested)."""
    mask: Bool[Array, "C V S N"]
    """True for every point."""
    K: Float[Array, "C 3 3"]
    dist: Float[Array, "C 2"]
    R: Float[Array, "C 3 3"]
    """Camera-from-world rotations, `R[0] = I`."""
    t: Float[Array, "C 3"]
    """Camera-from-world translations, `t[0] = 0` (units of the radii)."""
    centres: Float[Array, "V S 3"]
    """Sphere centres in the world frame (camera 0's)."""
    radii: Float[Array, " S"]
    distance: Float[Array, " C"]
    """Each camera's distance to the workspace centre."""
    image_size: Float[Array, "2"]
    ok: Bool[Array, ""]
    """Whether every sphere could be placed at every instant."""

    @property
    def camera_centres(self) -> Float[Array, "*B C 3"]:
        """Camera centres `−Rᵀ t` in the world frame."""
        return _camera_centres(self.R, self.t)

    @property
    def centres_camera(self) -> Float[Array, "*B C V S 3"]:
        """Sphere centres in every camera's frame."""
        return (
            jnp.einsum("...cij,...vsj->...cvsi", self.R, self.centres)
            + self.t[..., :, None, None, :]
        )


def _look_at(position, target, roll, up):
    """Camera-from-world rotation of a camera at `position` looking at `target` (z forward,
    y down towards −up, x right), rolled by `roll` radians about its axis."""
    z = normalize(target - position)
    x = normalize(jnp.cross(z, up))
    y = jnp.cross(z, x)
    c, s = jnp.cos(roll), jnp.sin(roll)
    x, y = c * x + s * y, -s * x + c * y
    return jnp.stack([x, y, z])


def _place_instant(key, R, t, K, radii, workspace, image_size, margin, gap, n_candidates):
    """`S` sphere centres (world) in the workspace ball, each sphere's image inside every
    camera's image and clear of the spheres accepted before at this instant (`place_spheres`)."""
    dtype = K.dtype
    k_dir, k_rad = jax.random.split(key)
    direction = normalize(jax.random.normal(k_dir, (n_candidates, 3), dtype))
    rad = (workspace / 2) * jax.random.uniform(k_rad, (n_candidates, 1), dtype) ** (1 / 3)

    def candidate(slot, x):
        r = radii[slot]
        cam = jnp.einsum("cij,j->ci", R, x) + t
        mid, a = jax.vmap(image_disc, in_axes=(0, None, 0))(cam, r, K)
        return x, mid, a, cam[:, 2] > 2 * r

    n_spheres, n_cameras = radii.shape[0], K.shape[0]
    return place_spheres(
        direction * rad, candidate, n_spheres, n_cameras, image_size, margin, gap, dtype
    )


def random_camera_rig(
    key: PRNGKeyArray,
    n_cameras: int = 5,
    n_positions: int = 10,
    n_spheres: int = 3,
    n_points: int = 200,
    *,
    noise_px: float | Float[Array, ""] = 0.0,
    radius: float = 0.05,
    workspace: float = 0.5,
    distance: tuple[float, float] = (1.0, 2.0),
    elevation: tuple[float, float] = (0.1, 0.7),
    image_size: tuple[float, float] = (640.0, 480.0),
    fill: float = 0.85,
    aspect: tuple[float, float] = (0.95, 1.05),
    skew: tuple[float, float] = (-1.0, 1.0),
    principal_offset: float = 0.05,
    dist: Float[Array, "C 2"] | Float[Array, "2"] | None = None,
    margin: float = 5.0,
    gap: float = 5.0,
    n_candidates: int = 128,
    dtype=None,
) -> CameraRig:
    """A random multi-camera rig with ground truth.

    Cameras at azimuths spread around the workspace (`2π c / C` plus up to ±`π / (2C)`),
    `elevation` radians above its equator, `distance` (uniform) from its centre, looking at a
    point near it (±5 % of the workspace) with a roll of up to ±10°. Each camera's focal length
    makes the workspace ball (diameter `workspace`) and a sphere fill `fill` of the half-height;
    aspect ratio, skew (pixels) and principal-point offset (fraction of the image) are uniform.
    `S` spheres of radius `radius` (one radius for all) take `V` positions uniform in the ball.
    `dist`: radial distortion `(k1, k2)`, shared `(2,)` or per camera `(C, 2)`.

    One ball moved through 30 positions: `random_camera_rig(key, n_positions=30, n_spheres=1)`.
    """
    dtype = dtype or jnp.result_type(float)
    keys = jax.random.split(key, 9)
    C = n_cameras
    w, h = image_size
    az = 2 * jnp.pi * jnp.arange(C, dtype=dtype) / C
    az = az + jax.random.uniform(keys[0], (C,), dtype, -jnp.pi / (2 * C), jnp.pi / (2 * C))
    el = jax.random.uniform(keys[1], (C,), dtype, *elevation)
    d = jax.random.uniform(keys[2], (C,), dtype, *distance)
    pos = d[:, None] * jnp.stack(
        [jnp.cos(el) * jnp.cos(az), jnp.cos(el) * jnp.sin(az), jnp.sin(el)], -1
    )
    target = 0.05 * workspace * jax.random.uniform(keys[3], (C, 3), dtype, -1, 1)
    roll = jax.random.uniform(keys[4], (C,), dtype, -jnp.pi / 18, jnp.pi / 18)
    up = jnp.array([0.0, 0.0, 1.0], dtype)
    R_w = jax.vmap(_look_at, in_axes=(0, 0, 0, None))(pos, target, roll, up)
    t_w = -jnp.einsum("cij,cj->ci", R_w, pos)

    # Focal length: the ball's angular radius plus a sphere's, at `fill` of the half-height.
    half = workspace / 2
    reach = half / jnp.sqrt(d**2 - half**2) + radius / (d - half)
    fy = fill * (h / 2 - margin) / reach
    fx = fy * jax.random.uniform(keys[5], (C,), dtype, *aspect)
    s = jax.random.uniform(keys[6], (C,), dtype, *skew)
    off = jax.random.uniform(keys[7], (C, 2), dtype, -principal_offset, principal_offset)
    u0, v0 = (w - 1) / 2 + off[:, 0] * w, (h - 1) / 2 + off[:, 1] * h
    zero, one = jnp.zeros(C, dtype), jnp.ones(C, dtype)
    K = jnp.stack(
        [
            jnp.stack([fx, s, u0], -1),
            jnp.stack([zero, fy, v0], -1),
            jnp.stack([zero, zero, one], -1),
        ],
        -2,
    )

    radii = jnp.full((n_spheres,), radius, dtype)
    k_place, k_points = jax.random.split(keys[8])
    place = lambda k: _place_instant(  # noqa: E731
        k, R_w, t_w, K, radii, workspace, image_size, margin, gap, n_candidates
    )
    centres_w, placed = jax.vmap(place)(jax.random.split(k_place, n_positions))

    # Camera 0's frame as the world: x_c = R_w[c] x_w + t_w[c] = R[c] x_0 + t[c].
    R = jnp.einsum("cij,kj->cik", R_w, R_w[0])
    t = t_w - jnp.einsum("cij,j->ci", R, t_w[0])
    centres = jnp.einsum("ij,vsj->vsi", R_w[0], centres_w) + t_w[0][None, None]

    dist_ = jnp.zeros((C, 2), dtype) if dist is None else jnp.asarray(dist, dtype)
    dist_ = jnp.broadcast_to(dist_, (C, 2))
    cams = jnp.einsum("cij,vsj->cvsi", R, centres) + t[:, None, None, :]
    points = jax.vmap(
        lambda k, Kc, xc, dc: contour_samples(
            k, Kc, xc, radii, n_points, noise_px=noise_px, dist=dc
        )
    )(jax.random.split(k_points, C), K, cams, dist_)
    mask = jnp.ones(points.shape[:-1], bool)
    size = jnp.asarray(image_size, dtype)
    # fields in CameraRig's order
    return CameraRig(points, mask, K, dist_, R, t, centres, radii, d, size, jnp.all(placed))
