"""Linear calibration from sphere images: vanishing lines, ICP / OVP constraints, ω, K.

All functions work on conics expressed in one normalised image frame shared by the whole rig
(see `jaxcal._calibrate`), on a fixed number `M` of sphere images with a validity mask, so that
they jit and vmap. The mathematics is in DESIGN ("ICP and OVP"); the paper's algorithm uses one
support plane per image and the pairs (1, 2), (1, 3) (`planes="first"`), the default every
sphere image's plane with the best line through all its vanishing points (`planes="all"`).
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .geometry import linalg
from .geometry.algebra import adjugate3, normalize, safe_sqrt, symmetric_eigh3
from .geometry.conic import intersect_line_conic, line_basis
from .geometry.pencil import vanishing_point

# ω = [[w0, w1, w3], [w1, w2, w4], [w3, w4, w5]] as the vector (w0, …, w5).
_OMEGA_INDEX = np.array([[0, 1, 3], [1, 2, 4], [3, 4, 5]])


def omega_row(x: Float[Array, "3"], y: Float[Array, "3"]) -> Float[Array, "6"]:
    """Coefficients of the bilinear constraint `xᵀ ω y = 0` in the six entries of ω."""
    return jnp.stack(
        [
            x[0] * y[0],
            x[0] * y[1] + x[1] * y[0],
            x[1] * y[1],
            x[0] * y[2] + x[2] * y[0],
            x[1] * y[2] + x[2] * y[1],
            x[2] * y[2],
        ]
    )


def omega_from_vector(w: Float[Array, "6"]) -> Float[Array, "3 3"]:
    """The symmetric 3 × 3 ω from its six entries (`omega_row`'s order)."""
    return w[_OMEGA_INDEX]


def omega_basis(constraints: tuple[str, ...], principal_point: bool) -> np.ndarray:
    """`(6, k)` basis `P` of the ω allowed by the constraints, `ω = P θ`.

    `"zero_skew"`: ω₁₂ = 0. `"unit_aspect"` (implies zero skew): ω₁₁ = ω₂₂. A known principal point
    at the frame's origin: ω₁₃ = ω₂₃ = 0. All linear in ω (DESIGN).
    """
    unknown = set(constraints) - {"zero_skew", "unit_aspect"}
    if unknown:
        raise ValueError(f"unknown constraint(s) {sorted(unknown)}; use 'zero_skew', 'unit_aspect'")
    zero_skew = "zero_skew" in constraints or "unit_aspect" in constraints
    columns = []
    if "unit_aspect" in constraints:
        columns.append([1, 0, 1, 0, 0, 0])
    else:
        columns += [[1, 0, 0, 0, 0, 0], [0, 0, 1, 0, 0, 0]]
    if not zero_skew:
        columns.append([0, 1, 0, 0, 0, 0])
    if not principal_point:
        columns += [[0, 0, 0, 1, 0, 0], [0, 0, 0, 0, 1, 0]]
    columns.append([0, 0, 0, 0, 0, 1])
    return np.array(columns, dtype=float).T


def intrinsics_from_omega(
    omega: Float[Array, "3 3"],
) -> tuple[Float[Array, "3 3"], Bool[Array, ""]]:
    """`K` with `ω ∝ K⁻ᵀ K⁻¹`, in closed form, whatever the sign of ω.

    From the dual `ω* = adj(ω) ∝ K Kᵀ` (sign-free for 3 × 3): `u0 = ω*₁₃, v0 = ω*₂₃` after
    scaling `ω*₃₃ = 1`, `fy² = ω*₂₂ − v0²`, `s = (ω*₁₂ − u0 v0) / fy`, `fx² = ω*₁₁ − u0² − s²`.
    This is the Cholesky factorisation of ω*, from the bottom.

    **Returns:**

    `(K, positive_definite)`; K is finite (and meaningless) where ω is not definite.
    """
    dual = adjugate3(omega)
    d33 = dual[2, 2]
    ok = d33 > 0
    dual = dual / jnp.where(ok, d33, 1.0)
    u0, v0 = dual[0, 2], dual[1, 2]
    fy2 = dual[1, 1] - v0**2
    fy = safe_sqrt(fy2)
    ok = ok & (fy2 > 0)
    skew = (dual[0, 1] - u0 * v0) / jnp.where(ok, fy, 1.0)
    fx2 = dual[0, 0] - u0**2 - skew**2
    ok = ok & (fx2 > 0)
    fx = safe_sqrt(fx2)
    zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
    K = jnp.array([[fx, skew, u0], [zero, fy, v0], [zero, zero, one]])
    return jnp.where(ok, K, jnp.eye(3, dtype=K.dtype)), ok


def _vanishing_point_in_frame(conic_a, conic_b):
    return vanishing_point(conic_a, conic_b, pair_frame=False)  # conics are in the rig frame


def pair_indices(n: int) -> np.ndarray:
    """`(P, 2)` index pairs `(i, j)`, `i < j`, of `n` items."""
    return np.array(list(itertools.combinations(range(n), 2)), dtype=np.int32).reshape(-1, 2)


def pairs_of_items(n: int) -> np.ndarray:
    """`(n, n − 1)` indices into `pair_indices(n)` of the pairs that hold each item."""
    pairs = pair_indices(n)
    return np.array([np.flatnonzero(np.any(pairs == i, axis=1)) for i in range(n)], np.int32)


def pair_scatter(
    vectors: Float[Array, "P 3"], pair_ok: Bool[Array, " P"], n: int
) -> tuple[Float[Array, "n 3 3"], Int[Array, " n"]]:
    """For each of `n` items, `Σ v vᵀ` over the valid pairs of `pair_indices(n)` that hold it
    (`vectors` one per pair), and how many there are."""
    held = pairs_of_items(n)
    v = jnp.where(pair_ok[:, None], vectors, 0.0)
    outer = v[:, :, None] * v[:, None, :]
    return jnp.sum(outer[held], axis=1), jnp.sum(pair_ok[held], axis=1)


def vanishing_lines_all(
    conics: Float[Array, "M 3 3"], valid: Bool[Array, " M"]
) -> tuple[Float[Array, "M 3"], Bool[Array, " M"]]:
    """Vanishing line of every sphere image's support plane from all its pairs.

    For sphere image `a`, every `v_ab` (b ≠ a, any view) lies on `l_a ∝ K⁻ᵀ X_a`; `l_a` is the
    line closest to all the unit `v_ab` (smallest eigenvector of `Σ v vᵀ`).

    **Returns:**

    `(lines, ok)`: unit lines, and False for a plane with fewer than two distinct vanishing points.
    """
    m = conics.shape[0]
    pairs = pair_indices(m)
    vps, pair_ok = jax.vmap(_vanishing_point_in_frame)(conics[pairs[:, 0]], conics[pairs[:, 1]])
    pair_ok = pair_ok & valid[pairs[:, 0]] & valid[pairs[:, 1]]
    scatter, count = pair_scatter(vps, pair_ok, m)
    evals, evecs = symmetric_eigh3(scatter)
    lines = evecs[..., 0]
    # Two distinct points: the middle eigenvalue must stand clear of the smallest.
    tol = 10 * jnp.finfo(conics.dtype).eps
    ok = valid & (count >= 2) & (evals[:, 1] > tol * evals[:, 2])
    return lines, ok


def _line_through(p: Float[Array, "3"], q: Float[Array, "3"]) -> Float[Array, "3"]:
    return normalize(jnp.cross(p, q))


def vanishing_lines_first(
    conics: Float[Array, "V S 3 3"], valid: Bool[Array, "V S"]
) -> tuple[Float[Array, "V 3"], Float[Array, "V 2 3"], Bool[Array, " V"]]:
    """The paper's choice: per view, the plane of sphere 1 and the pairs (1, 2), (1, 3).

    **Returns:**

    `(lines, points, ok)`: the vanishing line of each view's first plane, the two vanishing
    points `v_12, v_13` on it, and whether the view has three valid sphere images whose pairs
    gave distinct points.
    """
    v12, ok12 = jax.vmap(_vanishing_point_in_frame)(conics[:, 0], conics[:, 1])
    v13, ok13 = jax.vmap(_vanishing_point_in_frame)(conics[:, 0], conics[:, 2])
    lines = jax.vmap(_line_through)(v12, v13)
    distinct = jnp.sum(jnp.cross(v12, v13) ** 2, axis=-1) > 1e3 * jnp.finfo(conics.dtype).eps
    ok = jnp.all(valid[:, :3], axis=1) & ok12 & ok13 & distinct
    return lines, jnp.stack([v12, v13], axis=1), ok


def icp_rows(
    line: Float[Array, "3"], conic: Float[Array, "3 3"]
) -> tuple[Float[Array, "2 6"], Bool[Array, ""]]:
    """Two ICP rows: the imaged circular points `I = l ∩ c` lie on ω, `Iᵀ ω I = 0` (re and im).

    **Returns:**

    `(rows, ok)`, the pair of unit norm together; not ok where the line meets the conic in real
    points (possible only under heavy noise).
    """
    real, imag, is_real = intersect_line_conic(line, conic)
    re, im = real[0], imag[0]
    rows = jnp.stack([omega_row(re, re) - omega_row(im, im), 2 * omega_row(re, im)])
    # The pair is the real and imaginary part of one complex row, which a change of I's
    # arbitrary complex scale rotates: normalise them together (by the complex row's norm), so
    # that the least-squares weighting does not depend on that scale.
    norm = jnp.sqrt(jnp.sum(rows**2))
    return rows / jnp.where(norm > 0, norm, 1.0), ~is_real


def conjugate_point(
    point: Float[Array, "3"], line: Float[Array, "3"], conic: Float[Array, "3 3"]
) -> Float[Array, "3"]:
    """The point of `line` conjugate to `point` with respect to `conic`: `(c v) × l`."""
    return normalize(jnp.cross(conic @ point, line))


def ovp_rows(
    line: Float[Array, "3"], conic: Float[Array, "3 3"], points: Float[Array, "2 3"] | None = None
) -> Float[Array, "2 6"]:
    """Two OVP rows: conjugate directions of the circle are orthogonal, `vᵀ ω ṽ = 0`.

    `points` are the two points of the line to use (the paper's `v_12, v_13`); by default a
    basis point `u` of the line and the point midway between `u` and its conjugate, so the two
    pairs are never the same.
    """
    if points is None:
        u, _ = line_basis(line)
        u_conj = conjugate_point(u, line, conic)
        mid = normalize(u + u_conj)
        points = jnp.stack([u, mid])
    p, q = normalize(points[0]), normalize(points[1])
    rows = jnp.stack(
        [
            omega_row(p, conjugate_point(p, line, conic)),
            omega_row(q, conjugate_point(q, line, conic)),
        ]
    )
    return normalize(rows)


def solve_omega(
    rows: Float[Array, "R 6"], weights: Float[Array, " R"], basis: Float[Array, "6 k"]
) -> tuple[Float[Array, "3 3"], Bool[Array, ""]]:
    """ω from stacked linear constraints by homogeneous least squares (smallest eigenvector).

    **Returns:**

    `(omega, determined)`; not determined where fewer than `k − 1` independent rows remain.
    """
    # Rows are normalised in ω's coordinates, before the projection onto the constraints:
    # normalising after it would inflate the rows the constraints nearly annihilate.
    reduced = weights[:, None] * (rows @ basis)
    normal = reduced.T @ reduced
    evals, evecs = linalg.eigh(normal)
    theta = evecs[:, 0]
    k = basis.shape[1]
    if k > 1:
        # An exact null space of dimension 2 leaves evals[1] at rounding level, eps·evals[-1].
        determined = evals[1] > 10 * jnp.finfo(rows.dtype).eps * evals[-1]
    else:
        determined = jnp.array(True)
    return omega_from_vector(basis @ theta), determined


def count_rows_needed(basis: np.ndarray) -> int:
    """Independent constraints needed to fix ω up to scale."""
    return basis.shape[1] - 1


def linear_constraints(
    conics: Float[Array, "V S 3 3"],
    valid: Bool[Array, "V S"],
    method: str,
    planes: str,
) -> tuple[Float[Array, "R 6"], Float[Array, " R"], Int[Array, ""]]:
    """Stack the ICP or OVP rows of a rig.

    **Returns:**

    `(rows, weights, n_planes)`: two unit rows per usable support plane, weight 0 for the rows
    of unusable planes, and the number of usable planes.
    """
    if method not in ("icp", "ovp"):
        raise ValueError(f"method must be 'icp' or 'ovp', got {method!r}")
    n_views, n_spheres = conics.shape[:2]
    if planes == "all":
        flat = conics.reshape(n_views * n_spheres, 3, 3)
        lines, ok = vanishing_lines_all(flat, valid.reshape(-1))
        if method == "icp":
            rows, meets = jax.vmap(icp_rows)(lines, flat)
            ok = ok & meets
        else:
            rows = jax.vmap(ovp_rows)(lines, flat)
    elif planes == "first":
        if n_spheres < 3:
            raise ValueError(f"planes='first' needs 3 sphere images per view, got {n_spheres}")
        lines, points, ok = vanishing_lines_first(conics, valid)
        first = conics[:, 0]
        if method == "icp":
            rows, meets = jax.vmap(icp_rows)(lines, first)
            ok = ok & meets
        else:
            rows = jax.vmap(ovp_rows)(lines, first, points)
    else:
        raise ValueError(f"planes must be 'all' or 'first', got {planes!r}")
    rows = jnp.where(jnp.isfinite(rows), rows, 0.0)
    weights = jnp.repeat(ok.astype(conics.dtype), 2)
    return rows.reshape(-1, 6), weights, jnp.sum(ok)
