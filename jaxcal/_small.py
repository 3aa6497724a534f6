"""Small dense linear algebra written out elementwise.

Under `vmap` on XLA's CPU backend a batched LAPACK call costs microseconds per small matrix;
the same factorisation unrolled into elementwise operations on the batch axis is an order of
magnitude faster (DESIGN, "Speed"). For matrices of a static size up to about 10.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float

from ._cubic import adjugate3, det3
from ._safe import safe_div, safe_sqrt


def cholesky_unrolled(a: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """Lower Cholesky factor of a symmetric positive definite matrix (zeros where not PD)."""
    n = a.shape[-1]
    if n == 0:
        return a
    lower = [[jnp.zeros_like(a[0, 0]) for _ in range(n)] for _ in range(n)]
    for j in range(n):
        diag = a[j, j] - sum((lower[j][k] ** 2 for k in range(j)), start=jnp.zeros_like(a[0, 0]))
        lower[j][j] = safe_sqrt(diag)
        for i in range(j + 1, n):
            off = a[i, j] - sum(
                (lower[i][k] * lower[j][k] for k in range(j)), start=jnp.zeros_like(a[0, 0])
            )
            lower[i][j] = safe_div(off, lower[j][j])
    return jnp.stack([jnp.stack(row) for row in lower])


def cho_solve(lower: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    """Solve `L Lᵀ x = b` given the lower Cholesky factor `L`, unrolled."""
    n = lower.shape[-1]
    if n == 0:
        return b
    zero = jnp.zeros_like(b[0])
    y = []
    for i in range(n):
        s = b[i] - sum((lower[i, k] * y[k] for k in range(i)), start=zero)
        y.append(safe_div(s, lower[i, i]))
    x = [zero] * n
    for i in reversed(range(n)):
        s = y[i] - sum((lower[k, i] * x[k] for k in range(i + 1, n)), start=zero)
        x[i] = safe_div(s, lower[i, i])
    return jnp.stack(x)


def cholesky_solve_unrolled(a: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    """Solve `a x = b` for symmetric positive definite `a` by an unrolled Cholesky factorisation."""
    return cho_solve(cholesky_unrolled(a), b)


def solve3(a: Float[Array, "3 3"], b: Float[Array, " 3"]) -> Float[Array, " 3"]:
    """Solve a 3 × 3 system by the adjugate (zero where singular)."""
    return safe_div(adjugate3(a) @ b, det3(a))
