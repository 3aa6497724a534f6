"""Pencils of two sphere-image conics and the vanishing points they give (Propositions 1–3).

For sphere images `c_a`, `c_b` (same camera) the pencil `c_a − λ c_b` has exactly one
degenerate member that is a pair of real lines; its vertex is the vanishing point
`v_ab ∝ K (X_a × X_b)`, the normal direction of the plane through the camera centre and both
sphere centres (DESIGN, "Pencils and vanishing points"). Everything here is closed form.
"""

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._cubic import adjugate3, cubic_real_roots, det3, null_vector3, pencil_cubic


def _unit_determinant(conic: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Scale a conic to determinant 1, which balances the pencil's cubic."""
    det = det3(conic)
    return conic / jnp.cbrt(jnp.where(det == 0, 1.0, det))


def line_pair_score(member: Float[Array, "*batch 3 3"]) -> Float[Array, " *batch"]:
    """How much a (near-)degenerate conic is a pair of real lines, continuously.

    For a rank-2 symmetric matrix the sum of its principal 2 × 2 minors is the product of its two
    non-zero eigenvalues: negative for a real line pair (opposite signs), positive for a complex
    pair. The score is that product negated and made scale-free: > 0 means real lines.
    """
    minors = jnp.trace(adjugate3(member), axis1=-2, axis2=-1)
    return -minors / jnp.sum(member**2, axis=(-1, -2))


def generalized_eigenvalues(
    conic_a: Float[Array, "3 3"], conic_b: Float[Array, "3 3"]
) -> tuple[Float[Array, "3"], Bool[Array, ""]]:
    """Roots of `det(c_a − λ c_b) = 0` by the closed-form cubic, after scaling both to det 1.

    **Returns:**

    `(lambdas, three_real)` as in `cubic_real_roots`. The `λ` refer to the conics scaled to unit
    determinant.
    """
    a, b = _unit_determinant(conic_a), _unit_determinant(conic_b)
    return cubic_real_roots(pencil_cubic(a, b))


def vanishing_point(
    conic_a: Float[Array, "3 3"], conic_b: Float[Array, "3 3"]
) -> tuple[Float[Array, "3"], Bool[Array, ""]]:
    """Vanishing point of the pencil of two sphere images.

    The member chosen is the one that is most a real line pair (`line_pair_score`), which is
    continuous under noise. Two ellipses crossing at two points have one real root, the wanted
    one; crossing at four points every root is a real line pair and the pair is ambiguous.

    **Arguments:**

    - `conic_a`, `conic_b`: `(3, 3)` sphere-image conics, positive inside.

    **Returns:**

    `(v, valid)`: the unit homogeneous vanishing point, and False where the pair is ambiguous
    (four crossings) or degenerate (non-finite).
    """
    a, b = _unit_determinant(conic_a), _unit_determinant(conic_b)
    lambdas, three_real = cubic_real_roots(pencil_cubic(a, b))
    members = a - lambdas[:, None, None] * b
    scores = line_pair_score(members)
    best = jnp.argmax(scores)
    v = null_vector3(members[best])
    real_pairs = jnp.sum(scores > 0)
    valid = (~three_real | (real_pairs == 1)) & jnp.all(jnp.isfinite(v)) & (scores[best] > 0)
    return v, valid
