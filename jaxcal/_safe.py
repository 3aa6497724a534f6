"""NaN-safe elementwise helpers: finite values and finite gradients at singular points."""

import jax.numpy as jnp
from jaxtyping import Array, Float


def safe_sqrt(x: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
    """`sqrt(max(x, 0))` whose gradient is 0 (not inf or NaN) where `x <= 0`."""
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1.0)), 0.0)


def safe_norm(x: Float[Array, "*shape n"], axis: int = -1) -> Float[Array, "*shape"]:
    """Euclidean norm along `axis` with a zero (not NaN) gradient at the zero vector."""
    return safe_sqrt(jnp.sum(x * x, axis=axis))


def normalize(x: Float[Array, "*shape n"], axis: int = -1) -> Float[Array, "*shape n"]:
    """`x / |x|` along `axis`; the zero vector stays zero."""
    n = safe_norm(x, axis=axis)
    return x / jnp.expand_dims(jnp.where(n > 0, n, 1.0), axis)


def safe_div(a: Float[Array, "*shape"], b: Float[Array, "*shape"]) -> Float[Array, "*shape"]:
    """`a / b`, and 0 where `b == 0`, with finite gradients."""
    nz = b != 0
    return jnp.where(nz, a / jnp.where(nz, b, 1.0), 0.0)
