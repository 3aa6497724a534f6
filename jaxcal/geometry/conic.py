"""Conic algebra: ellipse parameters, pole and polar, line intersection, Sampson distance.

Fits of conics to points are in `ellipse`.

A conic is a symmetric 3 × 3 matrix `C` with `mᵀ C m = 0` for the homogeneous pixel
`m = (x, y, 1)`. Pixels follow OpenCV: x to the right, y down, origin at the centre of the
top-left pixel. Normalised conics have Frobenius norm 1 and are positive inside the ellipse.
Every function takes one conic (or one point set); `jax.vmap` batches them.
"""

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .algebra import adjugate3, safe_div, safe_sqrt
from .homogeneous import conic_from_coefficients as conic_from_coefficients
from .homogeneous import normalize_conic as normalize_conic
from .homogeneous import similarity as similarity

# The ellipse constraint 4ac − b² of Fitzgibbon's direct fit, as a quadratic form on (a, b, c).


def conic_from_ellipse(ellipse: Float[Array, "5"]) -> Float[Array, "3 3"]:
    """Normalised conic of the ellipse `(cx, cy, a, b, θ)`.

    `(cx, cy)` is the centre in pixels, `a` and `b` the semi-axes in pixels, `θ` the angle in
    radians from the x axis to the axis of length `a` (towards +y, i.e. clockwise on screen).
    """
    cx, cy, a, b, theta = (ellipse[i] for i in range(5))
    c, s = jnp.cos(theta), jnp.sin(theta)
    rot = jnp.array([[c, -s], [s, c]])
    inner = rot @ jnp.diag(jnp.array([1 / a**2, 1 / b**2])) @ rot.T
    centre = jnp.array([cx, cy])
    off = -inner @ centre
    conic = jnp.block(
        [[inner, off[:, None]], [off[None, :], (centre @ inner @ centre - 1)[None, None]]]
    )
    return normalize_conic(conic)


def conic_centre(conic: Float[Array, "3 3"]) -> Float[Array, "2"]:
    """Centre of a central conic in pixels, `−A⁻¹ b` (the pole of the line at infinity)."""
    pole = adjugate3(conic)[:, 2]
    return pole[:2] / pole[2]


def ellipse_from_conic(conic: Float[Array, "3 3"]) -> Float[Array, "5"]:
    """Ellipse parameters `(cx, cy, a, b, θ)` of a conic, `a ≥ b`, `θ ∈ (−π/2, π/2]`.

    Inverse of `conic_from_ellipse`. For a circle θ is 0 (with a zero gradient). A conic that is
    not a real ellipse gives NaN-free but meaningless numbers; check `is_ellipse` first.
    """
    conic = normalize_conic(conic)
    centre = conic_centre(conic)
    m = jnp.append(centre, 1.0)
    value = m @ conic @ m  # > 0 inside a real ellipse with the positive-inside sign
    qa, qb, qc = -conic[0, 0], -2 * conic[0, 1], -conic[1, 1]  # positive definite part
    mean = (qa + qc) / 2
    half_gap = safe_sqrt(((qa - qc) / 2) ** 2 + (qb / 2) ** 2)
    mu_big, mu_small = mean + half_gap, mean - half_gap
    major = safe_sqrt(safe_div(value, mu_small))
    minor = safe_sqrt(safe_div(value, mu_big))
    round_ = half_gap <= 0
    # atan2 has no gradient at (0, 0): the double-where keeps circles finite.
    y = jnp.where(round_, 0.0, qb)
    x = jnp.where(round_, 1.0, qa - qc)
    theta = jnp.where(round_, 0.0, 0.5 * jnp.arctan2(y, x) + jnp.pi / 2)
    theta = jnp.where(theta > jnp.pi / 2, theta - jnp.pi, theta)
    return jnp.stack([centre[0], centre[1], major, minor, theta])


def is_ellipse(conic: Float[Array, "3 3"]) -> Bool[Array, ""]:
    """Whether a conic is a real, non-degenerate ellipse."""
    conic = normalize_conic(conic)
    definite = conic[0, 0] * conic[1, 1] - conic[0, 1] ** 2 > 0
    centre = adjugate3(conic)[:, 2]
    value = centre @ conic @ centre
    return definite & (value > 0) & jnp.all(jnp.isfinite(conic))


def polar(conic: Float[Array, "3 3"], point: Float[Array, "3"]) -> Float[Array, "3"]:
    """Polar line `C m` of the homogeneous point `m`."""
    return conic @ point


def pole(conic: Float[Array, "3 3"], line: Float[Array, "3"]) -> Float[Array, "3"]:
    """Pole `C⁻¹ l` of the line `l`, homogeneous (computed as `adj(C) l`, finite for any C)."""
    return adjugate3(conic) @ line


def line_basis(line: Float[Array, "3"]) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """Two orthonormal homogeneous points `u, w` spanning the line `l` (`lᵀu = lᵀw = 0`).

    Stable for any line, the line at infinity included: `u = l × e_k` with `e_k` the axis of
    `l`'s smallest component.
    """
    k = jnp.argmin(jnp.abs(line))
    axis = jnp.zeros_like(line).at[k].set(1.0)
    u = jnp.cross(line, axis)
    u = u / jnp.sqrt(jnp.sum(u**2))
    w = jnp.cross(line, u)
    w = w / jnp.sqrt(jnp.sum(w**2))
    return u, w


def intersect_line_conic(
    line: Float[Array, "3"], conic: Float[Array, "3 3"]
) -> tuple[Float[Array, "2 3"], Float[Array, "2 3"], Bool[Array, ""]]:
    """The two intersection points of a line and a conic, as homogeneous complex points.

    **Arguments:**

    - `line`: `(3,)` homogeneous line.
    - `conic`: `(3, 3)` symmetric conic.

    **Returns:**

    `(real, imag, is_real)`: the points are `real[i] + 1j * imag[i]`, `i = 0, 1`. Where the line
    misses the conic the points are complex conjugates (`imag[1] = −imag[0]`) and `is_real` is
    False; otherwise `imag` is zero. Homogeneous scale is arbitrary.
    """
    u, w = line_basis(line)
    b11, b12, b22 = u @ conic @ u, u @ conic @ w, w @ conic @ w
    # Points s u + t w with [s t] B [s t]ᵀ = 0: (s, t) = (b22, −b12 ± sqrt(b12² − b11 b22)).
    disc = b12**2 - b11 * b22
    root = safe_sqrt(jnp.abs(disc))
    is_real = disc >= 0
    base = b22 * u - b12 * w
    real = jnp.where(
        is_real, jnp.stack([base + root * w, base - root * w]), jnp.stack([base, base])
    )
    imag = jnp.where(is_real, 0.0, jnp.stack([root * w, -root * w]))
    return real, imag, is_real


def sampson_distance(conic: Float[Array, "3 3"], points: Float[Array, "N 2"]) -> Float[Array, " N"]:
    """First-order geometric distance in pixels of each point to a conic, signed (+ inside).

    `mᵀCm / |∇(mᵀCm)|`, written as elementwise polynomials (several times faster under `vmap`
    on CPU than per-point matrix products).
    """
    x, y = points[:, 0], points[:, 1]
    a, b, c = conic[0, 0], conic[0, 1], conic[1, 1]
    d, e, f = conic[0, 2], conic[1, 2], conic[2, 2]
    gx = a * x + b * y + d  # half the gradient
    gy = b * x + c * y + e
    value = x * (gx + d) + y * (gy + e) + f
    return safe_div(value, 2 * safe_sqrt(gx * gx + gy * gy))
