"""Ellipse fits: the direct (Fitzgibbon) fit from a contour's moments, and geometric fits with
their information matrix, the conic statistics of a contour.

Without distortion, a sphere image's maximum-likelihood ellipse and the information matrix of
its 5 parameters are a near-sufficient statistic of its contour points: refining the camera on
these instead of on every point is as efficient and far cheaper (DESIGN, "Refinement through
conic statistics").

An ellipse here is `e = (cx, cy, a11, a12, a22)`: `(x − c)ᵀ A (x − c) = 1`, smooth for circles.
Fits run in a per-contour normalised frame (centroid at 0, RMS radius √2) for conditioning.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .algebra import (
    adjugate3,
    cholesky_solve_unrolled,
    cholesky_unrolled,
    cubic_real_roots,
    normal_equations,
    null_vector3,
    pencil_cubic,
    safe_div,
    safe_sqrt,
    symmetric_eigh3,
)
from .homogeneous import conic_from_coefficients, normalize_conic, similarity


def ellipse_from_matrix(conic: Float[Array, "3 3"]) -> Float[Array, "5"]:
    """`(cx, cy, a11, a12, a22)` of a conic (any scale and sign)."""
    a11, a12, a22 = conic[0, 0], conic[0, 1], conic[1, 1]
    b1, b2, f = conic[0, 2], conic[1, 2], conic[2, 2]
    det = a11 * a22 - a12 * a12
    cx = safe_div(a12 * b2 - a22 * b1, det)
    cy = safe_div(a12 * b1 - a11 * b2, det)
    level = -(b1 * cx + b2 * cy) - f  # cᵀ A c − f with c = −A⁻¹ b
    return jnp.stack([cx, cy, a11, a12, a22]) / jnp.stack([1, 1, level, level, level])


def matrix_from_ellipse(e: Float[Array, "5"]) -> Float[Array, "3 3"]:
    """The conic matrix of `(cx, cy, a11, a12, a22)`, scaled so that `C[:2, :2] = A`."""
    c = e[:2]
    a = jnp.array([[e[2], e[3]], [e[3], e[4]]])
    b = -a @ c
    return jnp.block([[a, b[:, None]], [b[None, :], (c @ a @ c - 1)[None, None]]])


def sampson_residuals(
    e: Float[Array, "5"], x: Float[Array, " N"], y: Float[Array, " N"]
) -> tuple[Float[Array, " N"], Float[Array, "N 5"]]:
    """Sampson distances of points to the ellipse `e` and their Jacobian, written by hand.

    `f = dᵀ A d − 1`, `d = x − c`, `r = f / |∇f|` with `∇f = 2 A d` (units of the coordinates).
    """
    cx, cy, a11, a12, a22 = (e[i] for i in range(5))
    d1, d2 = x - cx, y - cy
    w1 = a11 * d1 + a12 * d2
    w2 = a12 * d1 + a22 * d2
    f = d1 * w1 + d2 * w2 - 1
    nw = safe_sqrt(w1 * w1 + w2 * w2)
    g = 2 * nw
    r = safe_div(f, g)
    # ∂f and w·∂w for each parameter; ∂g = 2 (w·∂w) / |w|, ∂r = (∂f − r ∂g) / g.
    df = [-2 * w1, -2 * w2, d1 * d1, 2 * d1 * d2, d2 * d2]
    wdw = [-(w1 * a11 + w2 * a12), -(w1 * a12 + w2 * a22), w1 * d1, w1 * d2 + w2 * d1, w2 * d2]
    ratio = safe_div(2 * r, nw)
    jac = jnp.stack(
        [safe_div(dfi - ratio * wi, g) for dfi, wi in zip(df, wdw, strict=True)], axis=-1
    )
    return r, jac


class EllipseFit(NamedTuple):
    """A contour's geometric ellipse fit, in its normalised frame `x_n = scale (x − centroid)`."""

    ellipse: Float[Array, "5"]
    """`(cx, cy, a11, a12, a22)` in the normalised frame."""
    sqrt_info: Float[Array, "5 5"]
    """Upper factor `U` with `UᵀU = JᵀJ`, the information of the ellipse for unit noise in
    normalised units."""
    ssr_px: Float[Array, ""]
    """Sum of squared Sampson residuals at the fit, in pixels²."""
    count: Float[Array, ""]
    """Number of points used."""
    centroid: Float[Array, "2"]
    scale: Float[Array, ""]


def _frame_inverse(centroid, scale):
    """Pixels from the normalised frame `x_n = scale (x − centroid)`."""
    return similarity(-centroid * scale, 1 / scale)


def fit_frame_inverse(fit: EllipseFit) -> Float[Array, "3 3"]:
    """Pixels from a fit's normalised frame."""
    return _frame_inverse(fit.centroid, fit.scale)


def fit_ellipse_geometric(
    points: Float[Array, "N 2"], mask: Bool[Array, " N"] | None = None, steps: int = 3
) -> EllipseFit:
    """Maximum-likelihood (Sampson) ellipse fit by Gauss–Newton from the direct fit.

    **Arguments:**

    - `points`: `(N, 2)` pixels; `mask`: `(N,)` valid points (padding may hold anything).
    - `steps`: Gauss–Newton iterations from the direct fit (Sampson's residuals make it
      converge linearly, fast: measured, each step shrinks the distance to the optimum
      ~50× at σ = 0.5 px, to under 1e-6 of its standard deviation after 3).

    **Returns:**

    An `EllipseFit`.
    """
    valid = jnp.ones(points.shape[:1], bool) if mask is None else mask
    moments = contour_moments(points, valid)
    return fit_ellipse_from_direct(points, valid, moments, fit_conic_from_moments(moments), steps)


def fit_ellipse_from_direct(
    points: Float[Array, "N 2"],
    mask: Bool[Array, " N"],
    moments: "ContourMoments",
    conic: Float[Array, "3 3"],
    steps: int = 3,
) -> EllipseFit:
    """`fit_ellipse_geometric` from the contour's moments and direct fit where the caller has
    them (`contour_moments(points, mask)`, `fit_conic_from_moments` of those): the same fit
    without their passes over the points."""
    scale = hartley_scale(moments)
    h_inv = _frame_inverse(moments.centroid, scale)
    e = ellipse_from_matrix(h_inv.T @ conic @ h_inv)
    weight = mask.astype(points.dtype)
    x = jnp.where(mask, (points[:, 0] - moments.centroid[0]) * scale, 0.0)
    y = jnp.where(mask, (points[:, 1] - moments.centroid[1]) * scale, 0.0)

    def residuals(e):
        r, jac = sampson_residuals(e, x, y)
        return r * weight, jac

    # Unrolled (`steps` is static): XLA fuses across the steps, 20 % faster than a loop.
    r, jac = residuals(e)
    jtj, jtr = normal_equations(jac, r, weight)
    for i in range(steps):
        damping = 1e-12 * jnp.trace(jtj) * jnp.eye(5, dtype=jtj.dtype)
        e = e - cholesky_solve_unrolled(jtj + damping, jtr)
        r, jac = residuals(e)
        if i + 1 < steps:
            jtj, jtr = normal_equations(jac, r, weight)
    # The information from the last step's Jacobian (one step before the fit: relative
    # differences ~1e-7 at σ = 0.5 px, none without noise), which spares a fourth pass of
    # normal equations; the residuals at the fit itself.
    sqrt_info = cholesky_unrolled(jtj).T
    return EllipseFit(
        e, sqrt_info, jnp.sum(r * r) / scale**2, moments.count, moments.centroid, scale
    )


_FITZGIBBON = np.array([[0.0, 0.0, 2.0], [0.0, -1.0, 0.0], [2.0, 0.0, 0.0]])


class ContourMoments(NamedTuple):
    """Sufficient statistics of a contour for the direct ellipse fit."""

    count: Float[Array, ""]
    """Number of valid points."""
    centroid: Float[Array, "2"]
    """Their centroid in pixels."""
    central: Float[Array, "14"]
    """Sums of `x^a y^b` over the points centred on the centroid, `1 ≤ a + b ≤ 4`, in the order
    of `_MOMENT_POWERS`."""


_MOMENT_POWERS = [(1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3),
                  (4, 0), (3, 1), (2, 2), (1, 3), (0, 4)]  # fmt: skip


_MOMENT_INDEX = {power: i for i, power in enumerate(_MOMENT_POWERS)}


def contour_moments(
    points: Float[Array, "N 2"], mask: Bool[Array, " N"] | None = None
) -> ContourMoments:
    """Centred monomial moments of a contour's valid points (two passes over the points).

    Masked points may hold anything (NaN included): they are replaced before any arithmetic.
    """
    valid = jnp.ones(points.shape[:1], bool) if mask is None else mask
    pts = jnp.where(valid[:, None], points, 0.0)
    count = jnp.sum(valid.astype(points.dtype))
    centroid = jnp.sum(pts, axis=0) / jnp.maximum(count, 1.0)
    x = jnp.where(valid, pts[:, 0] - centroid[0], 0.0)
    y = jnp.where(valid, pts[:, 1] - centroid[1], 0.0)
    x2, xy, y2 = x * x, x * y, y * y
    terms = [x, y, x2, xy, y2, x2 * x, x2 * y, x * y2, y2 * y,
             x2 * x2, x2 * xy, x2 * y2, xy * y2, y2 * y2]  # fmt: skip
    return ContourMoments(count, centroid, jnp.stack([jnp.sum(t) for t in terms]))


def hartley_scale(moments: ContourMoments) -> Float[Array, ""]:
    """Scale taking a contour's RMS distance to its centroid to √2 (1 for a single point)."""
    n = jnp.maximum(moments.count, 1.0)
    spread = (moments.central[_MOMENT_INDEX[2, 0]] + moments.central[_MOMENT_INDEX[0, 2]]) / n
    return jnp.sqrt(2.0) / jnp.where(spread > 0, jnp.sqrt(jnp.where(spread > 0, spread, 1.0)), 1.0)


def _reduced_scatter(moments: ContourMoments):
    """The direct fit's reduced 3 × 3 scatter matrix on the quadratic coefficients `(a, b, c)`
    (normalised frame), the map `T` to the linear ones, and the frame's scale."""
    count, centroid, central = moments
    n = jnp.maximum(count, 1.0)
    scale = hartley_scale(moments)
    # Moments of the Hartley-normalised points (centroid 0, RMS distance √2), divided by n.
    norm = {(0, 0): jnp.ones_like(n)}
    for power, i in _MOMENT_INDEX.items():
        norm[power] = central[i] * scale ** sum(power) / n

    def block(rows):
        return jnp.array([[norm[p] for p in row] for row in rows])

    s1 = block([[(4, 0), (3, 1), (2, 2)], [(3, 1), (2, 2), (1, 3)], [(2, 2), (1, 3), (0, 4)]])
    s2 = block([[(3, 0), (2, 1), (2, 0)], [(2, 1), (1, 2), (1, 1)], [(1, 2), (0, 3), (0, 2)]])
    s3 = block([[(2, 0), (1, 1), (1, 0)], [(1, 1), (0, 2), (0, 1)], [(1, 0), (0, 1), (0, 0)]])
    adj_s3 = adjugate3(s3)
    det_s3 = jnp.sum(s3[0] * adj_s3[:, 0])
    # Linear part as a function of the quadratic part: a2 = T a1, T = −S3⁻¹ S2ᵀ.
    t = -safe_div(adj_s3 @ s2.T, det_s3)
    reduced = s1 + s2 @ t
    reduced = (reduced + reduced.T) / 2
    return reduced, t, scale


def conic_fit_checks(moments: ContourMoments) -> tuple[Bool[Array, ""], Bool[Array, ""]]:
    """Whether a contour's points determine a conic, and whether that conic is an ellipse.

    The direct fit always returns an ellipse (its constraint forces one), whatever the points.
    The unconstrained algebraic fit (the reduced scatter's eigenvector of the smallest
    eigenvalue) says what the points are: `(determined, ellipse)` with `determined` False when
    the scatter has a second (near-)zero eigenvalue (fewer than 5 distinct points, or points
    on a line: a pencil of conics fits them exactly) and `ellipse` False when the best conic is
    a hyperbola or parabola (4ac − b² ≤ 0).
    """
    reduced, _, _ = _reduced_scatter(jax.lax.stop_gradient(moments))
    reduced = jnp.where(jnp.all(jnp.isfinite(reduced)), reduced, jnp.eye(3, dtype=reduced.dtype))
    evals, evecs = symmetric_eigh3(reduced)
    a, b, c = evecs[0, 0], evecs[1, 0], evecs[2, 0]
    # Rounding leaves a zero eigenvalue at about eps relative to the entries (O(1) in the
    # normalised frame), not to the largest eigenvalue; full contours give a ratio near 0.5.
    tol = 10 * jnp.sqrt(jnp.finfo(reduced.dtype).eps)
    determined = evals[1] > tol * jnp.abs(evals[2])
    return determined, 4 * a * c - b * b > 0


def fit_conic_from_moments(moments: ContourMoments) -> Float[Array, "3 3"]:
    """The direct ellipse fit of `fit_conic` from a contour's moments."""
    reduced, t, scale = _reduced_scatter(moments)
    centroid = moments.centroid
    constraint = _FITZGIBBON.astype(reduced.dtype)
    roots, _ = cubic_real_roots(pencil_cubic(reduced, constraint))
    # One positive generalised eigenvalue (zero for exact points), the ellipse; two negative.
    lam = jnp.max(roots)
    a1 = null_vector3(reduced - lam * constraint)
    coeffs = jnp.concatenate([a1, t @ a1])
    h = similarity(centroid, scale)
    return normalize_conic(h.T @ conic_from_coefficients(coeffs) @ h)


def fit_conic(
    points: Float[Array, "N 2"], mask: Bool[Array, " N"] | None = None
) -> Float[Array, "3 3"]:
    """Direct least-squares ellipse fit (Fitzgibbon et al. 1999, Halír and Flusser 1998).

    Minimises the algebraic error `Σ (mᵀ C m)²` subject to `4ac − b² = 1` after Hartley
    normalisation of the points, which makes it invariant to similarity transforms of the image
    and agree with `cv2.fitEllipseDirect`. The scatter matrix comes from the contour's monomial
    moments, and the 3 × 3 generalised eigenproblem is solved by its characteristic cubic in
    closed form, so the fit is exact on noise-free points, where the scatter matrix is singular.

    **Arguments:**

    - `points`: `(N, 2)` pixel coordinates, `N ≥ 5` valid.
    - `mask`: `(N,)` bool, False for points to ignore (ragged point counts; their values may be
      anything, NaN included), or None.

    **Returns:**

    The normalised `(3, 3)` conic, in pixels.
    """
    return fit_conic_from_moments(contour_moments(points, mask))
