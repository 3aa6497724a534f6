"""Closed-form scalar and small-matrix algebra that stays finite and differentiable.

- NaN-safe elementwise helpers (`safe_sqrt`, `safe_div`, ...): finite values and finite
  gradients at singular points.
- Real roots of cubics, null vectors of 3 × 3 matrices and the symmetric 3 × 3 eigenproblem
  (`symmetric_eigh3`) in closed form. The pencil of two conics and the direct ellipse fit both
  reduce to a 3 × 3 generalised eigenproblem; solving it through the characteristic cubic keeps
  every step elementwise (fast under `vmap` on CPU, portable to any device) and differentiable;
  `jnp.linalg.eig` has neither property.
- Small dense linear algebra written out elementwise. Under `vmap` on XLA's CPU backend a
  batched LAPACK call costs microseconds per small matrix; the same factorisation unrolled into
  elementwise operations on the batch axis is an order of magnitude faster (DESIGN, "Speed").
  For matrices of a static size up to about 10.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float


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


def det3(m: Float[Array, "*batch 3 3"]) -> Float[Array, " *batch"]:
    """Determinant of 3 × 3 matrices by the rule of Sarrus."""
    return (
        m[..., 0, 0] * (m[..., 1, 1] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 1])
        - m[..., 0, 1] * (m[..., 1, 0] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 0])
        + m[..., 0, 2] * (m[..., 1, 0] * m[..., 2, 1] - m[..., 1, 1] * m[..., 2, 0])
    )


def adjugate3(m: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 3 3"]:
    """Adjugate (transposed cofactor matrix) of 3 × 3 matrices: `adj(m) @ m = det(m) I`."""
    r0, r1, r2 = m[..., 0, :], m[..., 1, :], m[..., 2, :]
    cof = jnp.stack([jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)], axis=-2)
    return jnp.swapaxes(cof, -1, -2)


def null_vector3(m: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 3"]:
    """Unit null vector of a rank-2 3 × 3 matrix.

    The largest of the three cross products of pairs of rows (the largest column of the
    adjugate): for a matrix whose smallest singular value is small but not zero this is the
    right singular vector of that value to first order.
    """
    v, n2 = _largest_row_cross(m)
    return v / safe_sqrt(n2)[..., None]


def _largest_row_cross(m: Float[Array, "*batch 3 3"]):
    """The largest cross product of two rows of `m` and its squared norm."""
    r0, r1, r2 = m[..., 0, :], m[..., 1, :], m[..., 2, :]
    cands = jnp.stack([jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)], axis=-2)
    norms2 = jnp.sum(cands**2, axis=-1)
    best = jnp.argmax(norms2, axis=-1)
    v = jnp.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    return v, jnp.take_along_axis(norms2, best[..., None], axis=-1)[..., 0]


def pencil_cubic(
    a: Float[Array, "*batch 3 3"], b: Float[Array, "*batch 3 3"]
) -> Float[Array, "*batch 4"]:
    """Coefficients `(c0, c1, c2, c3)` of `det(a − λ b) = c0 + c1 λ + c2 λ² + c3 λ³`, exactly.

    From `det(a + t b) = det a + t tr(adj(a) b) + t² tr(a adj(b)) + t³ det b`.
    """
    tr_ab = jnp.sum(jnp.swapaxes(adjugate3(a), -1, -2) * b, axis=(-1, -2))
    tr_ba = jnp.sum(a * jnp.swapaxes(adjugate3(b), -1, -2), axis=(-1, -2))
    return jnp.stack([det3(a), -tr_ab, tr_ba, -det3(b)], axis=-1)


def cubic_real_roots(
    coeffs: Float[Array, "*batch 4"],
) -> tuple[Float[Array, "*batch 3"], Bool[Array, " *batch"]]:
    """Roots of `c0 + c1 x + c2 x² + c3 x³ = 0` (`c3 ≠ 0`), with real arithmetic.

    **Arguments:**

    - `coeffs`: `(c0, c1, c2, c3)`, lowest degree first.

    **Returns:**

    A pair `(roots, three_real)`. Where the cubic has three real roots (non-negative
    discriminant) they are returned in ascending order and `three_real` is True. Otherwise the
    single real root is returned three times and `three_real` is False. Each root is polished by
    two Newton steps on the original cubic; the derivative is that of the exact root (implicit
    function theorem), zero at repeated roots. Finite, with finite gradients, for every input
    with `c3 ≠ 0`.
    """
    c0, c1, c2, c3 = (coeffs[..., i] for i in range(4))
    a, b, c = c2 / c3, c1 / c3, c0 / c3
    # Depressed cubic t³ + p t + q = 0 with x = t − a/3.
    p = b - a * a / 3
    q = 2 * a**3 / 27 - a * b / 3 + c
    half_disc = (q / 2) ** 2 + (p / 3) ** 3  # < 0: three real roots, > 0: one
    three_real = half_disc <= 0

    # Trigonometric form (p < 0 whenever half_disc <= 0).
    m = 2 * safe_sqrt(-p / 3)
    m_safe = jnp.where(m > 0, m, 1.0)
    # cos(3θ) = (3q / 2p) √(−3/p) = −4q / m³
    cos_arg = jnp.clip(jnp.where(m > 0, -4 * q / m_safe**3, 0.0), -1.0, 1.0)
    # arccos has infinite slope at ±1; keep the argument a hair inside for the gradient.
    theta = jnp.arccos(cos_arg * (1 - jnp.finfo(cos_arg.dtype).eps)) / 3
    k = jnp.arange(3, dtype=coeffs.dtype)
    trig = m[..., None] * jnp.cos(theta[..., None] - 2 * jnp.pi * k / 3)
    # Sorted by a three-element network of min / max (`sort` is slow on the CPU for many short
    # rows; the values are the same).
    lo, hi = jnp.minimum(trig[..., 0], trig[..., 1]), jnp.maximum(trig[..., 0], trig[..., 1])
    lo, top = jnp.minimum(lo, trig[..., 2]), jnp.maximum(lo, trig[..., 2])
    mid, hi = jnp.minimum(hi, top), jnp.maximum(hi, top)
    trig = jnp.stack([lo, mid, hi], axis=-1)

    # Cardano's form for the single real root, without cancellation.
    s = safe_sqrt(jnp.where(three_real, 1.0, half_disc))
    w = -q / 2 - jnp.where(q >= 0, s, -s)
    u = jnp.cbrt(w)
    u_safe = jnp.where(u == 0, 1.0, u)
    cardano = jnp.where(u == 0, 0.0, u_safe - p / (3 * u_safe))

    t = jnp.where(three_real[..., None], trig, cardano[..., None])
    x = jax.lax.stop_gradient(t - a[..., None] / 3)
    c = [jax.lax.stop_gradient(ci)[..., None] for ci in (c0, c1, c2, c3)]

    def value_and_slope(x, c):
        value = ((c[3] * x + c[2]) * x + c[1]) * x + c[0]
        slope = (3 * c[3] * x + 2 * c[2]) * x + c[1]
        return value, slope

    for _ in range(2):
        f, df = value_and_slope(x, c)
        x_new = x - jnp.where(df == 0, 0.0, f / jnp.where(df == 0, 1.0, df))
        # Near a double root a Newton step can jump to the other branch: keep it only if it helps.
        x = jnp.where(jnp.abs(value_and_slope(x_new, c)[0]) < jnp.abs(f), x_new, x)
    # A last Newton step carries the derivative: at a root it is the implicit-function
    # derivative −(∂p/∂c) / p'(x), whatever branch choices were made above (zero at double roots).
    f, df = value_and_slope(x, [ci[..., None] for ci in (c0, c1, c2, c3)])
    df = jax.lax.stop_gradient(df)
    x = x - jnp.where(df == 0, 0.0, f / jnp.where(df == 0, 1.0, df))
    return x, three_real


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


def forward_substitution(
    lower: Float[Array, "n n"], b: Float[Array, "n ..."]
) -> Float[Array, "n ..."]:
    """Solve `L y = b` for lower triangular `L`, unrolled; `b`'s trailing axes are columns."""
    n = lower.shape[-1]
    if n == 0:
        return b
    zero = jnp.zeros_like(b[0])
    y = []
    for i in range(n):
        s = b[i] - sum((lower[i, k] * y[k] for k in range(i)), start=zero)
        y.append(safe_div(s, lower[i, i]))
    return jnp.stack(y)


def cho_solve(lower: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    """Solve `L Lᵀ x = b` given the lower Cholesky factor `L`, unrolled."""
    n = lower.shape[-1]
    if n == 0:
        return b
    zero = jnp.zeros_like(b[0])
    y = forward_substitution(lower, b)
    x = [zero] * n
    for i in reversed(range(n)):
        s = y[i] - sum((lower[k, i] * x[k] for k in range(i + 1, n)), start=zero)
        x[i] = safe_div(s, lower[i, i])
    return jnp.stack(x)


def cholesky_solve_unrolled(a: Float[Array, "n n"], b: Float[Array, " n"]) -> Float[Array, " n"]:
    """Solve `a x = b` for symmetric positive definite `a` by an unrolled Cholesky factorisation."""
    return cho_solve(cholesky_unrolled(a), b)


def normal_equations(
    jac: Float[Array, "N n"], r: Float[Array, " N"], weight: Float[Array, " N"]
) -> tuple[Float[Array, "n n"], Float[Array, " n"]]:
    """`(JᵀJ, Jᵀr)` of the rows of a tall Jacobian with few columns scaled by `weight` (`r`
    already weighted), as sums of elementwise products (the `n (n + 1) / 2` distinct entries):
    under `vmap` XLA's CPU backend runs the same matrix products two to three times slower.
    The columns are weighted one by one, so that a Jacobian built by `stack` is not formed."""
    n = jac.shape[-1]
    cols = [jac[:, i] * weight for i in range(n)]
    entries = {(i, j): jnp.sum(cols[i] * cols[j]) for i in range(n) for j in range(i, n)}
    jtj = jnp.stack(
        [jnp.stack([entries[min(i, j), max(i, j)] for j in range(n)]) for i in range(n)]
    )
    return jtj, jnp.stack([jnp.sum(c * r) for c in cols])


def solve3(a: Float[Array, "3 3"], b: Float[Array, " 3"]) -> Float[Array, " 3"]:
    """Solve a 3 × 3 system by the adjugate (zero where singular)."""
    return safe_div(adjugate3(a) @ b, det3(a))


def _unit_or(v: Float[Array, "*batch 3"], n2: Float[Array, " *batch"], fallback: Array):
    """`v / |v|` given `n2 = |v|²`, and `fallback` where `v` is zero."""
    positive = n2 > 0
    unit = v / safe_sqrt(jnp.where(positive, n2, 1.0))[..., None]
    return jnp.where(positive[..., None], unit, jnp.broadcast_to(fallback, v.shape))


def _sorted_pair(w_a, v_a, w_b, v_b):
    swap = w_b < w_a
    w_lo, w_hi = jnp.where(swap, w_b, w_a), jnp.where(swap, w_a, w_b)
    v_lo = jnp.where(swap[..., None], v_b, v_a)
    v_hi = jnp.where(swap[..., None], v_a, v_b)
    return w_lo, v_lo, w_hi, v_hi


def _symmetric_eigh3(a: Float[Array, "*batch 3 3"]):
    dtype = a.dtype
    a = 0.5 * (a + jnp.swapaxes(a, -1, -2))
    size = jnp.max(jnp.abs(a), axis=(-1, -2))
    size = jnp.where(size > 0, size, 1.0)
    b = a / size[..., None, None]
    axes = jnp.eye(3, dtype=dtype)
    eye = jnp.broadcast_to(axes, a.shape)
    # Rough eigenvalues (the trigonometric form on the shifted, scaled matrix): enough to find
    # the eigenvalue farthest from the other two, whose eigenvector is well conditioned.
    q = jnp.trace(b, axis1=-2, axis2=-1) / 3
    c = b - q[..., None, None] * eye
    p = safe_sqrt(jnp.sum(c * c, axis=(-1, -2)) / 6)
    p_safe = jnp.where(p > 0, p, 1.0)
    r = jnp.clip(det3(c / p_safe[..., None, None]) / 2, -1.0, 1.0)
    phi = jnp.arccos(r) / 3
    top = r >= 0  # the largest eigenvalue is the isolated one (else the smallest)
    iso = q + 2 * p * jnp.where(top, jnp.cos(phi), jnp.cos(phi + 2 * jnp.pi / 3))
    # Its eigenvector: the largest cross product of two rows of b − λ I (rank 2).
    v_iso, n2 = _largest_row_cross(b - iso[..., None, None] * eye)
    v_iso = _unit_or(v_iso, n2, axes[0])
    # An orthonormal basis (u, w) of its complement, where b is the 2 × 2 symmetric matrix
    # `mm`; a rotation by θ diagonalises it (accurate for a close or repeated pair).
    axis = jnp.argmin(jnp.abs(v_iso), axis=-1)
    u = jnp.cross(v_iso, axes[axis])
    u = _unit_or(u, jnp.sum(u * u, axis=-1), axes[1])
    w = jnp.cross(v_iso, u)
    bu, bw = jnp.einsum("...ij,...j->...i", b, u), jnp.einsum("...ij,...j->...i", b, w)
    m00, m01, m11 = jnp.sum(u * bu, -1), jnp.sum(u * bw, -1), jnp.sum(w * bw, -1)
    mean, half = (m00 + m11) / 2, jnp.hypot((m00 - m11) / 2, m01)
    theta = jnp.arctan2(2 * m01, m00 - m11) / 2
    cos, sin = jnp.cos(theta)[..., None], jnp.sin(theta)[..., None]
    v_hi, v_lo = cos * u + sin * w, cos * w - sin * u
    w_hi, w_lo = mean + half, mean - half
    w_iso = jnp.sum(v_iso * jnp.einsum("...ij,...j->...i", b, v_iso), -1)  # Rayleigh quotient
    # Ascending (a network of three compare-exchanges, which also settles rounding ties).
    top_v = top[..., None]
    w0, v0 = jnp.where(top, w_lo, w_iso), jnp.where(top_v, v_lo, v_iso)
    w1, v1 = jnp.where(top, w_hi, w_lo), jnp.where(top_v, v_hi, v_lo)
    w2, v2 = jnp.where(top, w_iso, w_hi), jnp.where(top_v, v_iso, v_hi)
    w0, v0, w1, v1 = _sorted_pair(w0, v0, w1, v1)
    w1, v1, w2, v2 = _sorted_pair(w1, v1, w2, v2)
    w0, v0, w1, v1 = _sorted_pair(w0, v0, w1, v1)
    values = jnp.stack([w0, w1, w2], axis=-1) * size[..., None]
    return values, jnp.stack([v0, v1, v2], axis=-1)


@jax.custom_jvp
def symmetric_eigh3(
    a: Float[Array, "*batch 3 3"],
) -> tuple[Float[Array, "*batch 3"], Float[Array, "*batch 3 3"]]:
    """Eigenvalues (ascending) and unit eigenvectors (columns) of symmetric 3 × 3 matrices, as
    `jnp.linalg.eigh` (the input symmetrised; eigenvectors up to sign), in closed form.

    The eigenvalue farthest from the other two is found by the trigonometric formula, its
    eigenvector as the largest cross product of two rows of `a − λ I`, and the other two by a
    plane rotation in its orthogonal complement; every eigenvalue is then a Rayleigh quotient,
    accurate to rounding relative to the largest, as LAPACK's (a repeated or close pair
    included, where the trigonometric formula alone loses half the digits). Elementwise
    arithmetic only: on XLA's CPU backend under `vmap` an order of magnitude faster than a
    LAPACK call per matrix. The derivative is `eigh`'s (infinite for the vectors of a repeated
    eigenvalue); a zero matrix gives the identity's vectors.
    """
    return _symmetric_eigh3(a)


@symmetric_eigh3.defjvp
def _symmetric_eigh3_jvp(primals, tangents):
    (a,), (a_dot,) = primals, tangents
    w, v = symmetric_eigh3(a)
    a_dot = 0.5 * (a_dot + jnp.swapaxes(a_dot, -1, -2))
    projected = jnp.swapaxes(v, -1, -2) @ a_dot @ v
    eye = jnp.broadcast_to(jnp.eye(3, dtype=a.dtype), a.shape)
    gaps = 1.0 / (eye + w[..., None, :] - w[..., :, None]) - eye  # 1 / (w_j − w_i), 0 diagonal
    return (w, v), (jnp.diagonal(projected, axis1=-2, axis2=-1), v @ (gaps * projected))
