"""Geometric ellipse fits with their information matrix: the conic statistics of a contour.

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
from jaxtyping import Array, Bool, Float

from ._conic import contour_moments, fit_conic_from_moments, hartley_scale, similarity
from ._safe import safe_div, safe_sqrt
from ._small import cholesky_solve_unrolled, cholesky_unrolled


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
    - `steps`: Gauss–Newton iterations (quadratic convergence from the direct fit).

    **Returns:**

    An `EllipseFit`.
    """
    valid = jnp.ones(points.shape[:1], bool) if mask is None else mask
    moments = contour_moments(points, valid)
    conic = fit_conic_from_moments(moments)
    scale = hartley_scale(moments)
    h_inv = _frame_inverse(moments.centroid, scale)
    e = ellipse_from_matrix(h_inv.T @ conic @ h_inv)
    weight = valid.astype(points.dtype)
    x = jnp.where(valid, (points[:, 0] - moments.centroid[0]) * scale, 0.0)
    y = jnp.where(valid, (points[:, 1] - moments.centroid[1]) * scale, 0.0)

    def normal_equations(e):
        r, jac = sampson_residuals(e, x, y)
        r, jac = r * weight, jac * weight[:, None]
        return r, jac.T @ jac, jac.T @ r

    def step(_, e):
        _, jtj, jtr = normal_equations(e)
        damping = 1e-12 * jnp.trace(jtj) * jnp.eye(5, dtype=jtj.dtype)
        return e - cholesky_solve_unrolled(jtj + damping, jtr)

    e = jax.lax.fori_loop(0, steps, step, e)
    r, jtj, _ = normal_equations(e)
    sqrt_info = cholesky_unrolled(jtj).T
    return EllipseFit(
        e, sqrt_info, jnp.sum(r * r) / scale**2, moments.count, moments.centroid, scale
    )
