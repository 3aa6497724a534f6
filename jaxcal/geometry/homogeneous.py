"""Conics and planar similarities as homogeneous 3 × 3 matrices: the matrix of a conic's
coefficients, its normalisation, and the similarity of a normalised frame.

Pixels follow OpenCV: x to the right, y down, origin at the centre of the top-left pixel.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float


def normalize_conic(conic: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Scale a conic to Frobenius norm 1 and sign it positive inside (its 2 × 2 part negative)."""
    sign = jnp.where(conic[0, 0] + conic[1, 1] > 0, -1.0, 1.0).astype(conic.dtype)
    return sign * conic / jnp.sqrt(jnp.sum(conic**2))


def conic_from_coefficients(coeffs: Float[Array, "6"]) -> Float[Array, "3 3"]:
    """`(a, b, c, d, e, f)` of `a x² + b xy + c y² + d x + e y + f = 0` as a symmetric matrix."""
    a, b, c, d, e, f = (coeffs[i] for i in range(6))
    return jnp.array([[a, b / 2, d / 2], [b / 2, c, e / 2], [d / 2, e / 2, f]])


def similarity(centre: Float[Array, "2"], scale: Float[Array, ""]) -> Float[Array, "3 3"]:
    """`[[s, 0, −s cx], [0, s, −s cy], [0, 0, 1]]`: `centre` to the origin, then scaled by `s`.

    Its inverse is `similarity(−s c, 1 / s)`; Hartley normalisation is `similarity(centroid,
    √2 / RMS distance)`."""
    scale = jnp.where(jnp.isfinite(scale) & (scale > 0), scale, 1.0)
    zero, one = jnp.zeros_like(scale), jnp.ones_like(scale)
    return jnp.array(
        [
            [scale, zero, -scale * centre[0]],
            [zero, scale, -scale * centre[1]],
            [zero, zero, one],
        ]
    )
