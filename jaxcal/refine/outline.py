"""Outline errors shared by the points of one sphere image, and the covariance they add.

A detected outline is never only its points' independent noise: shading, blur, a dark limb or
a highlight move the whole edge a little, smoothly along the outline. Measured on rendered
photos with exact conics (`benchmarks/photo_sigma.py`), the signed normal offset of an outline
from the true silhouette has low-order Fourier amplitudes of similar size in the polar angle φ:
dilation (order 0), shift (order 1) and elongation (order 2), per component about 0.04–0.05 px
at the 90th percentile. Such an error does not average out over the outline's points and moves
K far more than point noise of the same size.

The model (a random effect per sphere image): the outline of image i is offset along its
normal by `Σ_m a_im u_m(φ)`, `u = (1, cos φ, sin φ, cos 2φ, sin 2φ)`, with independent
amplitudes `a_im ~ N(0, τ²)`, on top of independent point noise σ². With `U` the residuals'
response to unit amplitudes (rows of the residual vector, one column per image and order), `J`
the residuals' Jacobian and `P = I − J (JᵀJ)⁻¹ Jᵀ`,

    E[SSR_excess] = σ² ν + τ² tr(P U Uᵀ),        Cov(ŷ) = σ² (JᵀJ)⁻¹ + τ² X Xᵀ,

where `SSR_excess` is the residual sum of squares beyond every image's own ellipse fit (which
absorbs these orders), `ν = 2M − p` its degrees of freedom and `X = (JᵀJ)⁻¹ Jᵀ U` the estimate's
response to the amplitudes. τ² is the method-of-moments estimate from that equation, clipped at
0: without outline errors it is 0 half of the time and σ is the point-noise one. The part of an
outline error that the fit absorbs exactly (a dilation taken up by the sphere's distance) is in
`X` but not in the residuals: the isotropy of the orders is what carries it over, which is why
the model needs all five orders rather than a factor on σ² (the Birge ratio, which measures
only the elongation that no sphere explains).
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ..geometry.algebra import adjugate3, det3


def outline_modes(points: Float[Array, "N 2"], weight: Float[Array, " N"]) -> Float[Array, "5 N"]:
    """The five unit outline modes of one sphere image at its points.

    **Arguments:**

    - `points`: the contour points, pixels; `weight`: 1 for a used point, 0 otherwise.

    **Returns:** `(5, N)`: `u = (1, cos φ, sin φ, cos 2φ, sin 2φ)` at every point, φ its polar
    angle about the used points' centroid: the normal offset (pixels) of each mode of unit
    amplitude (0 where unused).
    """
    centroid = jnp.sum(weight[:, None] * points, axis=0) / jnp.maximum(jnp.sum(weight), 1.0)
    d = points - centroid[None]
    # cos φ, sin φ from the offset itself and the double angle from them: no transcendental
    # function (arctan2, cos, sin were most of the refinement's outline-error cost on CPUs).
    r2 = d[:, 0] ** 2 + d[:, 1] ** 2
    at_centroid = r2 == 0  # φ = 0 there, as arctan2(0, 0)
    inv = jax.lax.rsqrt(jnp.where(at_centroid, 1.0, r2))
    cos = jnp.where(at_centroid, 1.0, d[:, 0] * inv)
    sin = jnp.where(at_centroid, 0.0, d[:, 1] * inv)
    modes = jnp.stack([jnp.ones_like(cos), cos, sin, cos * cos - sin * sin, 2 * cos * sin])
    return modes * weight[None]


OWN_VARIANCE_EXCESS = 9.21
"""A sphere image whose excess beyond its own ellipse fit exceeds this many noise variances
(the 99th percentile of χ²₂) gets its own τ², estimated from its residuals alone: one wrong
edge among good ones is not spread over all of them."""


def outline_covariance(
    camera_rows: Float[Array, "M r p"],
    sphere_rows: Float[Array, "M r 3"],
    mode_rows: Float[Array, "M r 5"],
    camera_cov: Float[Array, "p p"],
    excess: Float[Array, " M"],
    used: Bool[Array, " M"],
    sigma2: Float[Array, ""],
    dof: Float[Array, ""],
) -> tuple[Float[Array, " M"], Float[Array, "p p"]]:
    """Every image's τ² and the covariance `Σ_i τ_i² X_i X_iᵀ` that outline errors add to the
    camera parameters.

    τ² is shared by the images (moments over all of them); those whose excess exceeds
    `OWN_VARIANCE_EXCESS` σ² take the larger of the shared value and their own.

    The normal equations are arrow-shaped (each image's residuals depend on the camera and its
    own sphere), so with `P_i` the projection out of image i's sphere columns and `S⁻¹` the
    camera block of `(JᵀJ)⁻¹`, the camera's response to image i's modes is
    `X_i = S⁻¹ (P_i C_i)ᵀ U_i`, and what the fit leaves of them is
    `tr(P U_i U_iᵀ) = ‖P_i U_i‖² − tr(W_iᵀ S⁻¹ W_i)`, `W_i = (P_i C_i)ᵀ U_i`.

    **Arguments:**

    - `camera_rows`, `sphere_rows`: the residual Jacobian's rows of each sphere image, in the
      camera's columns and in its own sphere's three, `(M, r, ·)` (`r` residuals an image).
    - `mode_rows`: the response of those residuals to the five unit modes, `(M, r, 5)`.
    - `camera_cov`: `S⁻¹`, the camera block of `(JᵀJ)⁻¹`.
    - `excess`: each image's residual sum of squares beyond its own ellipse fit, pixels².
    - `used`: the images that take part.
    - `sigma2`: the point-noise variance σ², pixels²; `dof`: ν = 2M − p of the summed excess.

    **Returns:** `(τ², cov)`: each image's amplitude variance (pixels²) and the `(p, p)`
    covariance they add to the camera parameters (in the units of `camera_rows`' columns).
    """

    def project(a, q):
        """`P a`: `a` without its part in the span of the sphere's columns `q`."""
        qtq = q.T @ q
        # An image that takes no part has no sphere columns: an identity keeps it finite.
        qtq = jnp.where(jnp.abs(det3(qtq)) > 0, qtq, jnp.eye(3, dtype=qtq.dtype))
        return a - q @ ((adjugate3(qtq) @ (q.T @ a)) / det3(qtq))

    projected_camera = jax.vmap(project)(camera_rows, sphere_rows)
    projected_modes = jax.vmap(project)(mode_rows, sphere_rows)
    w = jnp.einsum("irp,irm->ipm", projected_camera, mode_rows)  # (M, p, 5)
    left = jnp.sum(projected_modes**2, axis=(1, 2)) - jnp.einsum("ipm,pq,iqm->i", w, camera_cov, w)
    trace = jnp.where(used, jnp.maximum(left, 0.0), 0.0)
    share = dof / jnp.maximum(jnp.sum(used), 1)  # each image's part of ν
    pooled = jnp.sum(jnp.where(used, excess, 0.0)) - sigma2 * dof
    tau2 = jnp.maximum(pooled, 0.0) / jnp.maximum(jnp.sum(trace), 1e-30)
    own = used & (excess > (share + OWN_VARIANCE_EXCESS) * sigma2)
    alone = jnp.maximum(excess - sigma2 * share, 0.0) / jnp.maximum(trace, 1e-30)
    tau2 = jnp.where(own, jnp.maximum(tau2, alone), tau2)
    tau2 = jnp.where(used & (trace > 0), tau2, 0.0)
    middle = jnp.einsum("i,ipm,iqm->pq", tau2, w, w)
    return tau2, camera_cov @ middle @ camera_cov
