"""Pencils of two sphere-image conics and the vanishing points they give (Propositions 1–3).

For sphere images `c_a`, `c_b` (same camera) the pencil `c_a − λ c_b` has exactly one
degenerate member that is a pair of real lines; its vertex is the vanishing point
`v_ab ∝ K (X_a × X_b)`, the normal direction of the plane through the camera centre and both
sphere centres (DESIGN, "Pencils and vanishing points"). Everything here is closed form.
"""

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .algebra import (
    adjugate3,
    cubic_real_roots,
    det3,
    normalize,
    null_vector3,
    pencil_cubic,
    safe_div,
    safe_sqrt,
)
from .homogeneous import normalize_conic


def _unit_determinant(conic: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Scale a conic to determinant 1, which balances the pencil's cubic."""
    det = det3(conic)
    return conic / jnp.cbrt(jnp.where(det == 0, 1.0, det))


def _pair_frame_inverse(conic_a, conic_b):
    """`T⁻¹` of the similarity `x_n = s (x − m)` to a frame where both ellipses are of unit
    size around the origin (m their midpoint, 1/s their mean size): the pencil's cubic is then
    well conditioned in float32 too, for nested or distant images alike."""

    def centre_and_size(conic):
        conic = normalize_conic(conic)
        pole = adjugate3(conic)[:, 2]
        centre = pole[:2] / pole[2]
        m = jnp.append(centre, 1.0)
        det_a = conic[0, 0] * conic[1, 1] - conic[0, 1] ** 2
        return centre, safe_sqrt(safe_div(m @ conic @ m, safe_sqrt(det_a)))

    ca, ra = centre_and_size(conic_a)
    cb, rb = centre_and_size(conic_b)
    size = safe_sqrt(ra * rb)
    size = jnp.where(size > 0, size, 1.0)
    mid = (ca + cb) / 2
    zero, one = jnp.zeros_like(size), jnp.ones_like(size)
    return jnp.array([[size, zero, mid[0]], [zero, size, mid[1]], [zero, zero, one]])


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
    conic_a: Float[Array, "3 3"], conic_b: Float[Array, "3 3"], pair_frame: bool = True
) -> tuple[Float[Array, "3"], Bool[Array, ""]]:
    """Vanishing point of the pencil of two sphere images.

    The member chosen is the one that is most a real line pair (`line_pair_score`), which is
    continuous under noise. Two ellipses crossing at two points have one real root, the wanted
    one; crossing at four points every root is a real line pair and the pair is ambiguous.

    **Arguments:**

    - `conic_a`, `conic_b`: `(3, 3)` sphere-image conics, positive inside.
    - `pair_frame`: solve in a frame fitted to the pair (well conditioned in float32 for raw
      pixel conics); False where the conics are already in a normalised frame.

    **Returns:**

    `(v, valid)`: the unit homogeneous vanishing point, and False where the pair is ambiguous
    (four crossings) or degenerate (non-finite).
    """
    if pair_frame:
        frame_inv = _pair_frame_inverse(conic_a, conic_b)
        conic_a = frame_inv.T @ conic_a @ frame_inv
        conic_b = frame_inv.T @ conic_b @ frame_inv
    a, b = _unit_determinant(conic_a), _unit_determinant(conic_b)
    lambdas, three_real = cubic_real_roots(pencil_cubic(a, b))
    members = a[None] - lambdas[:, None, None] * b[None]
    scores = line_pair_score(members)
    best = jnp.argmax(scores)
    v = null_vector3(members[best])
    if pair_frame:
        v = normalize(frame_inv @ v)
    real_pairs = jnp.sum(scores > 0)
    valid = (~three_real | (real_pairs == 1)) & jnp.all(jnp.isfinite(v)) & (scores[best] > 0)
    return v, valid
