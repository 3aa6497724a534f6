"""OpenCV-compatible radial distortion with two coefficients (k1, k2; p1 = p2 = k3 = 0).

Normalised undistorted image coordinates `x_u = (X/Z, Y/Z)` map to distorted ones
`x_d = x_u (1 + k1 r² + k2 r⁴)`, `r² = |x_u|²`; pixels are then `K (x_d, 1)` (DESIGN,
"Distortion"). This is what `cv2.projectPoints` computes with `distCoeffs = (k1, k2, 0, 0, 0)`.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float


def distort(normalised: Float[Array, "*batch 2"], dist: Float[Array, "2"]) -> Float[Array, "*batch 2"]:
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
    return normalised @ K[:2, :2].T + K[:2, 2]
