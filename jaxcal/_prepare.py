"""Sphere images before calibration: which points are used, the status of each image, its
direct conic fit, the rig's normalised frame and a generic start for K.

Shared by the linear pipeline (`calibrate_rig`), the multi-camera start and the baselines, so
that every method sees the same sphere images.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._status import Status
from .geometry.algebra import safe_sqrt
from .geometry.conic import is_ellipse, similarity
from .geometry.ellipse import (
    ContourMoments,
    conic_fit_checks,
    contour_moments,
    fit_conic_from_moments,
)

MIN_POINTS = 5
"""Valid points a sphere image needs (a conic has 5 degrees of freedom)."""

DUPLICATE_TOLERANCE = 1e-6
"""Two usable sphere images are one (`Status.DUPLICATE`) when their ellipses' centres differ
by less than this fraction of the earlier ellipse's size (the geometric mean of its semi-axes)
and their shape matrices by less than this, relatively (100 ε where the dtype's ε is larger).
"""


def sphere_status(points, mask):
    """Per sphere image: which points are used, and its `Status` before fitting."""
    finite = jnp.all(jnp.isfinite(points), axis=-1)
    present = jnp.any(mask, axis=-1)
    bad = jnp.any(mask & ~finite, axis=-1)
    use = mask & finite
    few = jnp.sum(use, axis=-1) < MIN_POINTS
    status = jnp.where(few, Status.TOO_FEW_POINTS, Status.OK)
    status = jnp.where(bad, Status.NON_FINITE_INPUT, status)
    status = jnp.where(present, status, Status.ABSENT)
    return use & (status == Status.OK)[..., None], status


def collinear(moments: ContourMoments):
    """Whether a contour's points lie on a line (or coincide): their 2 × 2 scatter is singular.

    The direct fit of collinear points is a degenerate conic that can pass for an ellipse.
    """
    c20, c11, c02 = moments.central[..., 2], moments.central[..., 3], moments.central[..., 4]
    det = c20 * c02 - c11 * c11
    trace = c20 + c02
    tol = jnp.maximum(1e-6, 100 * jnp.finfo(c20.dtype).eps)
    return det <= tol * trace * trace


def rig_frame(moments: ContourMoments, usable, principal_point):
    """Similarity taking the rig's pixels to a well-conditioned frame: Hartley normalisation of
    all used points (centroid to 0, RMS distance √2), from the per-image moments.

    With a known principal point the frame's origin is that point, so that its constraint is
    ω₁₃ = ω₂₃ = 0 there.
    """
    count = jnp.where(usable, moments.count, 0.0)
    total = jnp.maximum(jnp.sum(count), 1.0)
    centroid = jnp.sum(count[..., None] * moments.centroid, axis=(0, 1)) / total
    origin = centroid if principal_point is None else principal_point
    spread2 = moments.central[..., 2] + moments.central[..., 4]  # Σ x² + Σ y², centred
    offset2 = jnp.sum((moments.centroid - origin[None, None]) ** 2, axis=-1)
    spread = jnp.sum(jnp.where(usable, spread2 + count * offset2, 0.0)) / total
    return similarity(origin, jnp.sqrt(2.0) / safe_sqrt(spread))


def generic_camera(
    count: Float[Array, "V S"],
    centroid: Float[Array, "V S 2"],
    usable: Bool[Array, "V S"],
    principal_point: Float[Array, "2"] | None = None,
) -> Float[Array, "3 3"]:
    """A start for K where the linear solution failed: zero skew, unit aspect, the principal
    point at the count-weighted centroid of the used sphere images (or the known one), and a
    53° field of view across their extent (f = twice the largest distance of an image's
    centroid from there).

    **Arguments:** per sphere image its number of used points, the centroid of those points
    (pixels) and whether it is used; optionally the known principal point (pixels).
    """
    count = jnp.where(usable, count, 0.0)
    total = jnp.maximum(jnp.sum(count), 1.0)
    centre = jnp.sum(count[..., None] * centroid, axis=(0, 1)) / total
    centre = centre if principal_point is None else principal_point
    offset = jnp.sqrt(jnp.sum((centroid - centre[None, None]) ** 2, -1))
    reach = jnp.max(jnp.where(usable, offset, 0.0))
    f = jnp.maximum(2 * reach, 1.0)
    zero, one = jnp.zeros_like(f), jnp.ones_like(f)
    return jnp.array([[f, zero, centre[0]], [zero, f, centre[1]], [zero, zero, one]])


def _ellipse_shape(conic):
    """Centre `c` (pixels), size `r` (pixels) and dimensionless shape `r² S` of a conic whose
    points are `(x − c)ᵀ S (x − c) = 1`."""
    A, b, f = conic[:2, :2], conic[:2, 2], conic[2, 2]
    det = A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0]
    det = jnp.where(det != 0, det, 1.0)
    inv = jnp.array([[A[1, 1], -A[0, 1]], [-A[1, 0], A[0, 0]]]) / det
    centre = -inv @ b
    k = b @ inv @ b - f
    k = jnp.where(k != 0, k, 1.0)
    det_s = jnp.abs(det) / (k * k)
    size = 1.0 / safe_sqrt(safe_sqrt(det_s))
    return centre, size, (A / k) * size * size


def duplicates(conics: Float[Array, "V S 3 3"], usable: Bool[Array, "V S"]) -> Bool[Array, "V S"]:
    """Usable sphere images whose conic equals that of an earlier usable one (view-major
    order) within `DUPLICATE_TOLERANCE`: centres and shapes compared relative to the earlier
    ellipse's size, so that the test does not depend on where in the image it lies."""
    dtype = conics.dtype
    tol = jnp.maximum(DUPLICATE_TOLERANCE, 100 * jnp.finfo(dtype).eps).astype(dtype)
    centre, size, shape = jax.vmap(_ellipse_shape)(conics.reshape(-1, 3, 3))
    ok = usable.reshape(-1)
    d_centre = jnp.sqrt(jnp.sum((centre[:, None] - centre[None]) ** 2, -1)) / size[:, None]
    d_shape = jnp.sqrt(jnp.sum((shape[:, None] - shape[None]) ** 2, (-2, -1)))
    m = ok.shape[0]
    earlier = jnp.arange(m)[:, None] < jnp.arange(m)[None, :]  # [i, j]: i before j
    same = earlier & ok[:, None] & ok[None, :] & (d_centre <= tol) & (d_shape <= tol)
    return jnp.any(same, axis=0).reshape(usable.shape)


class SphereImages(NamedTuple):
    """The sphere images of one camera, `V` views × `S` spheres, prepared for calibration."""

    points: Float[Array, "V S N 2"]
    """The points, zero where not used."""
    use: Bool[Array, "V S N"]
    """Used points: valid, finite, and of a usable sphere image."""
    status: Array
    """`Status` per sphere image (`V S`): OK, ABSENT, DUPLICATE, or the fault that left it
    out."""
    moments: ContourMoments
    """Moments of the used points of every sphere image."""
    conics: Float[Array, "V S 3 3"]
    """Direct conic fits in pixels; a placeholder circle where the image is not usable."""

    @property
    def usable(self) -> Bool[Array, "V S"]:
        return self.status == Status.OK


def prepare_sphere_images(
    points: Float[Array, "V S N 2"], mask: Bool[Array, "V S N"], *, strict: bool = True
) -> SphereImages:
    """Status, used points, moments and direct conic fit of every sphere image: fewer than
    `MIN_POINTS` valid points is TOO_FEW_POINTS, a NaN/inf valid point NON_FINITE_INPUT, an
    all-False mask ABSENT, and collinear points or a fit that is no real ellipse (also when
    the ellipse constraint would force one on hyperbola-shaped points, with `strict`)
    NOT_AN_ELLIPSE; a usable image whose fit equals an earlier one's (`duplicates`)
    DUPLICATE. The baselines take `strict=False`: their methods use the direct fit as
    it comes."""
    use, status = sphere_status(points, mask)
    pts = jnp.where(use[..., None], points, 0.0)
    moments = jax.vmap(jax.vmap(contour_moments))(pts, use)
    conics = jax.vmap(jax.vmap(fit_conic_from_moments))(moments)
    ellipse = jax.vmap(jax.vmap(is_ellipse))(conics) & ~collinear(moments)
    if strict:
        determined, unconstrained_ellipse = jax.vmap(jax.vmap(conic_fit_checks))(moments)
        ellipse = ellipse & determined & unconstrained_ellipse
    status = jnp.where((status == Status.OK) & ~ellipse, Status.NOT_AN_ELLIPSE, status)
    # The same outline twice: used once (it adds no information, and equal conics have no
    # vanishing point).
    status = jnp.where(duplicates(conics, status == Status.OK), Status.DUPLICATE, status)
    usable = status == Status.OK
    use = use & usable[..., None]
    placeholder = jnp.diag(jnp.array([-1.0, -1.0, 1.0], points.dtype)) / jnp.sqrt(3.0)
    conics = jnp.where(usable[..., None, None], conics, placeholder.astype(points.dtype))
    return SphereImages(jnp.where(use[..., None], pts, 0.0), use, status, moments, conics)
