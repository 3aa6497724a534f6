"""Linear baselines from the literature, for comparison with jaxcal's ICP / OVP methods.

- **CPP**, the common pole–polar of two sphere images (Zhang, Wong & Zhang, "Camera
  calibration from images of spheres", TPAMI 2007).
- **Dual**, the dual-conic relation `c* ∝ ω* − o oᵀ` (Agrawal & Davis, ICCV 2003; Ying & Zha,
  TPAMI 2006), linear in ω* and two scales per sphere image.

Both are pure JAX functions of one rig (`calibrate_rig`), batched by `calibrate_batch`
(`jax.vmap`, jitted), with the same conic fit, rig normalisation and `Status` codes as
`jaxcal.calibrate`. They estimate all five intrinsics (no constraints).

Derivations (camera frame, sphere centre `X` and radius `r`, `q = X / r`, `β = qᵀq − 1`):

- The tangent cone is `Q = q qᵀ − β I`, its image `c ∝ K⁻ᵀ Q K⁻¹` (DESIGN). For two spheres `a`,
  `b` let `n = q_a × q_b`. Then `Q_a n = −β_a n` and `Q_b n = −β_b n`, so `n` is a common
  eigenvector of the pencil; in the image `v = K n` is the vertex of the pencil's real line pair
  (jaxcal's vanishing point) and `c_a v ∝ c_b v ∝ K⁻ᵀ n = ω v` with `ω = K⁻ᵀ K⁻¹`. The common
  pole–polar `(v, l)` is thus a pole–polar pair of ω: `l ∝ ω v`. That is two linear equations
  in ω: `pᵀ ω v = 0` for the two points `p` spanning the line `l` (every direction of the plane
  through the camera centre and both sphere centres is orthogonal to its normal `n`). Each pair
  of sphere images (in any views: all share K) gives two rows; three sphere images determine ω
  (6 rows of rank 5 when the Gram matrix of `q_1, q_2, q_3` is not diagonal).
- By Sherman–Morrison `Q⁻¹ = −(1/β)(I − q qᵀ)`, so the dual sphere image is
  `c* = adj(c) ∝ K Q⁻¹ Kᵀ ∝ ω* − o oᵀ` with `ω* = K Kᵀ` and `o = K q`, the image of the sphere
  centre. The dual pencil `c*_a − t c*_b` has the degenerate member `o_b o_bᵀ − o_a o_aᵀ`, a
  pair of real points whose null vector is the line `o_a o_b`, the common polar `l` above: so
  `o_a` is the point common to the lines `l` of all pairs `(a, b)`, from the images alone.
  With its direction known, `ω* = λ_a c*_a + κ_a ô_a ô_aᵀ` is linear in ω* and the unknown
  scales `λ_a, κ_a` of every sphere image; eliminating the scales by least squares leaves the
  projector onto the complement of `span(c*_a, ô_a ô_aᵀ)` (four rows per sphere image: ω* and
  the sphere image are in double contact, Ying & Zha), and ω* is the smallest eigenvector of
  their sum. Two sphere images then fix ω*, but the `o_a` need three.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._inputs import raise_for_status
from ._linear import (
    intrinsics_from_omega,
    omega_from_vector,
    omega_row,
    pair_indices,
    pair_scatter,
)
from ._prepare import prepare_sphere_images, rig_frame
from ._status import SPHERE_FAULTS, Status
from .geometry import linalg
from .geometry.algebra import adjugate3, normalize, symmetric_eigh3
from .geometry.conic import (
    line_basis,
    normalize_conic,
    similarity,
)
from .geometry.pencil import vanishing_point

METHODS = ("cpp", "dual")

# Symmetric 3 × 3 matrices as 6-vectors in `omega_row`'s order (w0 … w5 = m00, m01, m11, m02,
# m12, m22); scaling the off-diagonal entries by √2 makes the Euclidean norm the Frobenius norm.
_SVEC_SCALE = np.sqrt(np.array([1.0, 2.0, 1.0, 2.0, 2.0, 1.0]))
_SVEC_INDEX = (np.array([0, 0, 1, 0, 1, 2]), np.array([0, 1, 1, 2, 2, 2]))


class BaselineCalibration(eqx.Module):
    """Result of a baseline calibration; with `calibrate_batch` every field has a leading `B`."""

    K: Float[Array, "*B 3 3"]
    """Intrinsics `[[fx, s, u0], [0, fy, v0], [0, 0, 1]]` in pixels (identity on failure)."""
    status: Int[Array, " *B"]
    """`Status` of the rig (OK, a sphere-image fault, TOO_FEW_SPHERES,
    DEGENERATE_CONFIGURATION or NOT_POSITIVE_DEFINITE)."""
    sphere_status: Int[Array, "*B V S"]
    """`Status` of every sphere image."""


# --- rows on ω (CPP) and ω* (dual) from conics in one frame ---------------------------------


def common_pole_polar(
    conic_a: Float[Array, "3 3"], conic_b: Float[Array, "3 3"]
) -> tuple[Float[Array, "3"], Float[Array, "3"], Bool[Array, ""]]:
    """The common pole–polar `(v, l)` of two sphere images that is a pole–polar pair of ω.

    `v` is the vertex of the pencil's real line pair (`jaxcal.vanishing_point`), `l` its polar,
    the same for both conics without noise (the average of the two, signs aligned, under
    noise). `l` is the line through the images of both sphere centres.

    **Returns:** `(v, l, ok)`, unit vectors; not ok where the images cross at four points (the
    pair is ambiguous) or the result is not finite.
    """
    v, ok = vanishing_point(conic_a, conic_b, pair_frame=False)
    la = normalize(normalize_conic(conic_a) @ v)
    lb = normalize(normalize_conic(conic_b) @ v)
    line = normalize(la + jnp.where(la @ lb < 0, -1.0, 1.0) * lb)
    ok = ok & jnp.all(jnp.isfinite(line)) & jnp.all(jnp.isfinite(v))
    return v, line, ok


def cpp_rows(
    conic_a: Float[Array, "3 3"], conic_b: Float[Array, "3 3"]
) -> tuple[Float[Array, "2 6"], Bool[Array, ""]]:
    """Two CPP rows on ω from one pair of sphere images: `pᵀ ω v = 0` for the points `p` of
    the common polar `l` of the common pole `v` (module docstring).

    **Arguments:** two sphere-image conics in a well-conditioned frame.

    **Returns:** `(rows, ok)`, rows of unit norm together (coefficients on `omega_row`'s six
    entries), and False where the pair is ambiguous or degenerate.
    """
    v, line, ok = common_pole_polar(conic_a, conic_b)
    p1, p2 = line_basis(line)
    rows = normalize(jnp.stack([omega_row(p1, v), omega_row(p2, v)]))
    ok = ok & jnp.all(jnp.isfinite(rows))
    return jnp.where(ok, rows, 0.0), ok


def omega_cpp(
    conics: Float[Array, "M 3 3"], valid: Bool[Array, " M"]
) -> tuple[Float[Array, "3 3"], Bool[Array, ""], Int[Array, ""]]:
    """ω (up to scale and sign) from the CPP rows of every pair of valid sphere images.

    **Returns:** `(omega, determined, n_pairs)`.
    """
    pairs = pair_indices(conics.shape[0])
    rows, ok = jax.vmap(cpp_rows)(conics[pairs[:, 0]], conics[pairs[:, 1]])
    ok = ok & valid[pairs[:, 0]] & valid[pairs[:, 1]]
    rows = jnp.where(ok[:, None, None], rows, 0.0).reshape(-1, 6)
    w, determined = _smallest_eigenvector(rows.T @ rows)
    return omega_from_vector(w), determined, jnp.sum(ok)


def sphere_centre_images(
    conics: Float[Array, "M 3 3"], valid: Bool[Array, " M"]
) -> tuple[Float[Array, "M 3"], Bool[Array, " M"]]:
    """Images `o_a` (unit homogeneous) of the sphere centres, from the sphere images alone.

    For every pair `(a, b)` the common polar `l` is the line `o_a o_b` (the null vector of the
    dual pencil's member `o_b o_bᵀ − o_a o_aᵀ`; taken from the primal pencil, because for
    disjoint images all three dual members are real point pairs, the dual of four crossings);
    `o_a` is the point closest to all its lines (smallest eigenvector of `Σ l lᵀ`).

    **Returns:** `(centres, ok)`; not ok with fewer than two distinct lines.
    """
    m = conics.shape[0]
    pairs = pair_indices(m)
    _, lines, pair_ok = jax.vmap(common_pole_polar)(conics[pairs[:, 0]], conics[pairs[:, 1]])
    pair_ok = pair_ok & valid[pairs[:, 0]] & valid[pairs[:, 1]]
    scatter, count = pair_scatter(lines, pair_ok, m)
    evals, evecs = symmetric_eigh3(scatter)
    tol = 10 * jnp.finfo(conics.dtype).eps
    ok = valid & (count >= 2) & (evals[:, 1] > tol * evals[:, 2])
    return evecs[..., 0], ok


def dual_projector(dual: Float[Array, "3 3"], centre: Float[Array, "3"]) -> Float[Array, "6 6"]:
    """`I − B Bᵀ`, `B` an orthonormal basis of `span(c*, o oᵀ)` in Frobenius-scaled 6-vectors:
    `|P svec(ω*)|²` is the least-squares residual of `ω* = λ c* + κ o oᵀ` over `λ, κ`."""
    x1 = normalize(_svec(dual))
    x2 = _svec(jnp.outer(centre, centre))
    x2 = x2 - (x1 @ x2) * x1
    x2 = normalize(x2)
    basis = jnp.stack([x1, x2], axis=1)
    return jnp.eye(6, dtype=dual.dtype) - basis @ basis.T


def omega_star_dual(
    conics: Float[Array, "M 3 3"], valid: Bool[Array, " M"]
) -> tuple[Float[Array, "3 3"], Bool[Array, ""], Int[Array, ""]]:
    """ω* (up to scale and sign) from the dual relation `c*_a ∝ ω* − o_a oᵀ_a` of every valid
    sphere image, with `o_a` from the dual pencils (module docstring).

    **Returns:** `(omega_star, determined, n_used)`.
    """
    duals = jax.vmap(lambda c: normalize_conic(adjugate3(c)))(conics)
    centres, ok = sphere_centre_images(conics, valid)
    projectors = jax.vmap(dual_projector)(duals, centres)
    ok = ok & jnp.all(jnp.isfinite(projectors), axis=(1, 2))
    normal = jnp.sum(jnp.where(ok[:, None, None], projectors, 0.0), axis=0)
    w, determined = _smallest_eigenvector(normal)
    # Back from Frobenius-scaled entries to the matrix.
    return _unsvec(w), determined, jnp.sum(ok)


def _svec(m: Float[Array, "3 3"]) -> Float[Array, "6"]:
    return m[_SVEC_INDEX] * jnp.asarray(_SVEC_SCALE, m.dtype)


def _unsvec(w: Float[Array, "6"]) -> Float[Array, "3 3"]:
    return omega_from_vector(w / jnp.asarray(_SVEC_SCALE, w.dtype))


def _smallest_eigenvector(normal):
    """The smallest eigenvector of a 6 × 6 normal matrix, and whether it is separated from
    the next (rank 5)."""
    evals, evecs = linalg.eigh(normal)
    determined = evals[1] > 10 * jnp.finfo(normal.dtype).eps * evals[-1]
    return evecs[:, 0], determined


# --- one rig ------------------------------------------------------------------------------


def _prepare(points, mask):
    """Conic fits in the rig's Hartley frame, per-image status, and the frame's inverse."""
    images = prepare_sphere_images(points, mask, strict=False)
    frame = rig_frame(images.moments, images.usable, None)
    frame_inv = similarity(frame[:2, 2], 1 / frame[0, 0])
    conics_n = jax.vmap(jax.vmap(normalize_conic))(frame_inv.T @ images.conics @ frame_inv)
    return conics_n, images.usable, images.status, frame_inv


def intrinsics_from_dual(
    omega_star: Float[Array, "3 3"],
) -> tuple[Float[Array, "3 3"], Bool[Array, ""]]:
    """`K` with `ω* ∝ K Kᵀ`, whatever the sign of ω*: `adj(ω*) ∝ ω`, then
    `intrinsics_from_omega`."""
    return intrinsics_from_omega(adjugate3(omega_star))


def calibrate_rig(
    points: Float[Array, "V S N 2"],
    mask: Bool[Array, "V S N"],
    *,
    method: str = "cpp",
) -> BaselineCalibration:
    """A baseline calibration of one rig; pure, jit- and vmap-able, never raises on data.

    **Arguments:**

    - `points`: `(V, S, N, 2)` contour pixels of `S` sphere images in each of `V` views (all
      sphere images share K), as for `jaxcal.calibrate`.
    - `mask`: `(V, S, N)` bool, True for valid points.
    - `method`: `"cpp"` (common pole–polar, Zhang et al. 2007) or `"dual"` (dual conics,
      Agrawal & Davis 2003, Ying & Zha 2006).

    **Returns:** a `BaselineCalibration` with an int `status`.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    dtype = points.dtype
    conics_n, usable, sphere_status, frame_inv = _prepare(points, mask)
    flat = conics_n.reshape(-1, 3, 3)
    valid = usable.reshape(-1)
    if method == "cpp":
        omega, determined, _ = omega_cpp(flat, valid)
        K_n, definite = intrinsics_from_omega(omega)
    else:
        omega_star, determined, _ = omega_star_dual(flat, valid)
        K_n, definite = intrinsics_from_dual(omega_star)
    K = frame_inv @ K_n
    K = K / K[2, 2]
    status = jnp.array(Status.OK)
    status = jnp.where(~definite, Status.NOT_POSITIVE_DEFINITE, status)
    status = jnp.where(~determined, Status.DEGENERATE_CONFIGURATION, status)
    status = jnp.where(jnp.sum(valid) < 3, Status.TOO_FEW_SPHERES, status)
    for fault in reversed(SPHERE_FAULTS):
        status = jnp.where(jnp.any(sphere_status == fault), fault, status)
    ok = (status == Status.OK) & jnp.all(jnp.isfinite(K))
    K = jnp.where(ok, K, jnp.eye(3, dtype=dtype))
    return BaselineCalibration(K=K, status=status, sphere_status=sphere_status)


@functools.partial(jax.jit, static_argnames=("method",))
def _calibrate_many(points, mask, method):
    return jax.vmap(functools.partial(calibrate_rig, method=method))(points, mask)


def calibrate_batch(
    points: Float[Array, "B V S N 2"],
    mask: Bool[Array, "B V S N"] | None = None,
    *,
    method: str = "cpp",
) -> BaselineCalibration:
    """`calibrate_rig` mapped over a leading rig axis and jitted; a status per rig."""
    points, mask = _checked(points, mask, method, "(B, V, S, N, 2)")
    return _calibrate_many(points, mask, method)


@functools.partial(jax.jit, static_argnames=("method",))
def _calibrate_one(points, mask, method):
    return calibrate_rig(points, mask, method=method)


def calibrate(
    points: Float[Array, "V S N 2"],
    mask: Bool[Array, "V S N"] | None = None,
    *,
    method: str = "cpp",
) -> BaselineCalibration:
    """A baseline calibration of one rig, jitted, with the eager contract of `jaxcal.calibrate`:
    a failed rig raises `ValueError` naming the cause (the sphere image and view for a faulty
    image); the returned `status` is a `Status`. `calibrate_batch` never raises on data."""
    points, mask = _checked(points, mask, method, "(V, S, N, 2)")
    cal = _calibrate_one(points, mask, method)
    raise_for_status(cal, "all")
    return eqx.tree_at(lambda c: c.status, cal, Status(int(cal.status)))


def _checked(points, mask, method, shape: str):
    """Validate the method and the `points` / `mask` arrays of the axes `shape` names (raises
    `ValueError`); floating points and a boolean mask (None: every point valid)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    points = jnp.asarray(points)
    if points.ndim != shape.count(",") + 1 or points.shape[-1] != 2:
        raise ValueError(f"points must have shape {shape}, got {tuple(points.shape)}")
    if not jnp.issubdtype(points.dtype, jnp.floating):
        points = points.astype(jnp.result_type(float))
    mask = jnp.ones(points.shape[:-1], bool) if mask is None else jnp.asarray(mask, bool)
    if mask.shape != points.shape[:-1]:
        raise ValueError(f"mask must have shape {tuple(points.shape[:-1])}, got {mask.shape}")
    return points, mask
