"""OpenCV-compatible radial distortion with two coefficients (k1, k2; p1 = p2 = k3 = 0).

Normalised undistorted image coordinates `x_u = (X/Z, Y/Z)` map to distorted ones
`x_d = x_u (1 + k1 r² + k2 r⁴)`, `r² = |x_u|²`; pixels are then `K (x_d, 1)` (DESIGN,
"Distortion"). This is what `cv2.projectPoints` computes with `distCoeffs = (k1, k2, 0, 0, 0)`.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float


def to_pixels(
    normalised: Float[Array, "*batch 2"], K: Float[Array, "3 3"]
) -> Float[Array, "*batch 2"]:
    """Pixels `K (x, 1)` of normalised image coordinates."""
    return normalised @ K[:2, :2].T + jnp.broadcast_to(K[:2, 2], normalised.shape)


def distort(
    normalised: Float[Array, "*batch 2"], dist: Float[Array, "2"]
) -> Float[Array, "*batch 2"]:
    """Apply radial distortion to normalised image coordinates."""
    r2 = jnp.sum(normalised**2, axis=-1, keepdims=True)
    return normalised * (1 + dist[0] * r2 + dist[1] * r2 * r2)


def project(
    points: Float[Array, "*batch 3"], K: Float[Array, "3 3"], dist: Float[Array, "2"] | None = None
) -> Float[Array, "*batch 2"]:
    """Pixels of camera-frame points through `K` and, if given, radial distortion `(k1, k2)`."""
    normalised = points[..., :2] / points[..., 2:3]
    if dist is not None:
        normalised = distort(normalised, dist)
    return to_pixels(normalised, K)


def _scale_residual(t, r2, dist):
    """`g(t) = t (1 + k1 t² r_d² + k2 t⁴ r_d⁴) − 1` and `g'(t)`: the undistorted point is
    `t x_d`, since `|x_u| = t r_d` must map to `r_d`. Only `r_d²` appears: no square root, so
    the derivative is finite at the principal point."""
    u = t * t * r2
    g = t * (1 + dist[0] * u + dist[1] * u * u) - 1
    return g, 1 + 3 * dist[0] * u + 5 * dist[1] * u * u


def undistort(
    distorted: Float[Array, "*batch 2"], dist: Float[Array, "2"], steps: int = 8
) -> tuple[Float[Array, "*batch 2"], Bool[Array, " *batch"]]:
    """Invert `distort`: undistorted normalised coordinates of distorted ones.

    The undistorted point is `t x_d`; `t` is found by Newton's method on
    `t (1 + k1 t² r_d² + k2 t⁴ r_d⁴) = 1` from `t = 1` (`steps` iterations without gradient,
    then one differentiated step, which gives the derivative of the exact inverse by the
    implicit function theorem).

    **Returns:**

    `(undistorted, converged)`: converged is False where the distortion is not invertible at that
    radius (the radial map is not increasing there) or Newton's method did not converge.
    """
    r2 = jnp.sum(distorted**2, axis=-1)
    r2_const, dist_const = jax.lax.stop_gradient(r2), jax.lax.stop_gradient(dist)
    t = jnp.ones_like(r2)
    for _ in range(steps):
        g, slope = _scale_residual(t, r2_const, dist_const)
        t = t - g / jnp.where(slope > 0, slope, 1.0)
    # One step with gradients: t − g(t)/g'(t) has the implicit-function derivative at the root.
    g, slope = _scale_residual(t, r2, dist)
    t_final = t - g / jax.lax.stop_gradient(jnp.where(slope > 0, slope, 1.0))
    tol = 1e3 * jnp.finfo(distorted.dtype).eps
    converged = (slope > 0) & (jnp.abs(g) <= tol) & (t > 0)
    return distorted * t_final[..., None], converged


def distortion_jacobian(
    normalised: Float[Array, "*batch 2"], dist: Float[Array, "2"]
) -> Float[Array, "*batch 2 2"]:
    """Jacobian `∂x_d / ∂x_u` of `distort` at undistorted normalised coordinates.

    `x_d = x_u s(r²)` with `s = 1 + k1 r² + k2 r⁴`: `J = s I + 2 s'(r²) x_u x_uᵀ`.
    """
    r2 = jnp.sum(normalised**2, axis=-1)
    s = 1 + dist[0] * r2 + dist[1] * r2 * r2
    ds = dist[0] + 2 * dist[1] * r2
    outer = normalised[..., :, None] * normalised[..., None, :]
    eye = jnp.broadcast_to(jnp.eye(2, dtype=normalised.dtype), outer.shape)
    return s[..., None, None] * eye + 2 * ds[..., None, None] * outer
