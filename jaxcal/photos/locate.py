"""A sphere's centre from its outline in one image of a calibrated camera."""

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from ..geometry.distortion import to_pixels, undistort
from ..geometry.ellipse import fit_conic
from ..geometry.sphere import centre_from_conic, inverse_intrinsics


def padded_length(n: int) -> int:
    """The padded length of an outline of `n` points: the next power of two (at least 64), so
    that outlines of similar lengths share one compiled function."""
    return max(64, 1 << max(0, int(n) - 1).bit_length())


@jax.jit
def _centre_padded(pts, mask, K, radius, dist):
    """The computation of `sphere_centre` on points padded to a bucketed length (`mask`), so
    that a new point count rarely means a new compilation."""
    if dist is not None:
        k_inv = inverse_intrinsics(K)
        normalised = pts @ k_inv[:2, :2].T + k_inv[None, :2, 2]
        und, ok = undistort(normalised, dist)
        pts = to_pixels(und, K)
        ok = jnp.all(ok | ~mask)
    else:
        ok = jnp.array(True)
    return centre_from_conic(fit_conic(pts, mask), K, radius), ok


def sphere_centre(
    points: Float[Array, "N 2"],
    K: Float[Array, "3 3"],
    radius: float | Float[Array, ""],
    dist: Float[Array, "2"] | None = None,
) -> Float[Array, "3"]:
    """Centre of a sphere in the camera frame from points on its image outline.

    The points are undistorted if `dist` is given (`jaxcal._distortion.undistort`, OpenCV
    radial model), fitted by the direct ellipse fit (`jaxcal.fit_conic`), and the centre is
    read from the conic's cone (`jaxcal.centre_from_conic`, DESIGN "Sphere centres").

    **Arguments:**

    - `points`: `(N, 2)` outline points in pixels (OpenCV convention), `N ≥ 5`, e.g. one entry
      of `jaxcal.detect_spheres`.
    - `K`: `(3, 3)` intrinsics.
    - `radius`: the sphere's radius; the centre comes out in its units.
    - `dist`: `(k1, k2)` radial distortion of the image the points come from, or None.

    **Returns:**

    The `(3,)` centre `X` in the camera frame (x right, y down, z forward), units of `radius`.

    **Raises:**

    `ValueError` for points of the wrong shape, fewer than 5, or not finite, a `K` that is not
    3 × 3, or a non-positive radius (eager checks; the computation itself is jit-able through
    the functions it calls).
    """
    # Checks and padding in NumPy (the points are concrete here): cheaper than JAX dispatch.
    pts = np.asarray(points)
    dtype = jnp.asarray(pts[:0]).dtype  # float64 under jax_enable_x64, else float32
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"sphere_centre: points must be (N, 2), got {tuple(pts.shape)}")
    if pts.shape[0] < 5:
        raise ValueError(f"sphere_centre: need at least 5 points, got {pts.shape[0]}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("sphere_centre: points hold NaN or inf")
    K = np.asarray(K)
    if K.shape != (3, 3):
        raise ValueError(f"sphere_centre: K must be (3, 3), got {tuple(K.shape)}")
    if not np.all(np.asarray(radius) > 0):
        raise ValueError(f"sphere_centre: radius must be positive, got {radius}")
    if dist is not None:
        dist = np.asarray(dist, dtype)
        if dist.shape != (2,):
            raise ValueError(f"sphere_centre: dist must be (k1, k2), got {tuple(dist.shape)}")
    n = pts.shape[0]
    size = padded_length(n)
    mask = np.arange(size) < n
    pts = np.concatenate([pts, np.broadcast_to(pts[:1], (size - n, 2))]).astype(dtype)
    K = K.astype(dtype)
    radius = np.asarray(radius, dtype)
    X, ok = _centre_padded(pts, mask, K, radius, dist)
    if dist is not None and not bool(ok):
        raise ValueError("sphere_centre: the distortion is not invertible at some points")
    return X


_centres_padded = jax.jit(jax.vmap(_centre_padded, in_axes=(0, 0, None, None, None)))


def sphere_centres(
    points: Float[Array, "S N 2"],
    mask: Bool[Array, "S N"],
    K: Float[Array, "3 3"],
    radius: float,
    dist: Float[Array, "2"] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """`sphere_centre` of every outline of one image at once, on padded outlines (as
    `jaxcal.photos.stack_contours` makes them: pad to `padded_length` to share compilations).

    **Returns:** `(centres, ok)`: `(S, 3)` centres in the camera frame (units of `radius`) and
    `(S,)` bool, False where the distortion is not invertible at some of the outline's points.
    """
    points, mask = np.asarray(points), np.asarray(mask, bool)
    if points.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros(0, bool)
    # padding repeats a real point, so that undistortion sees only image points
    points = np.where(mask[..., None], points, points[:, :1])
    dtype = jnp.asarray(points[:0]).dtype
    dist = None if dist is None else np.asarray(dist, dtype)
    X, ok = _centres_padded(
        points.astype(dtype), mask, np.asarray(K, dtype), np.asarray(radius, dtype), dist
    )
    return np.asarray(X, float), np.asarray(ok, bool)
