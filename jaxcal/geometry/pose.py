"""Rigid motions: the least-squares fit between corresponding points, rotations and their errors.

`rigid_fit` is Horn's closed-form absolute orientation (the quaternion form of Kabsch/Umeyama
without scale): the rotation is the eigenvector of the largest eigenvalue of a symmetric 4 × 4
matrix built from the cross-covariance, so a reflection can never come out (no SVD sign fix) and
`eigh` is differentiable wherever the fit is unique (the top eigenvalue is simple, i.e. the points
are not collinear). Degenerate inputs give a `Status`, the identity and finite values.

Rotation errors follow the paper (Section IV): the angular distance `2 arccos |⟨q₀, q⟩|` of unit
quaternions, here computed as the angle of `R₀ᵀ R` by `atan2`, which is the same number and
keeps its precision at small angles (arccos loses half the digits near 1).
"""

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from .._status import Status
from . import linalg
from .algebra import safe_div, safe_norm, safe_sqrt

COLLINEAR_TOLERANCE = 1e-6
"""Points whose second principal variance is below this fraction of the first are collinear."""


def quaternion_matrix(q: Float[Array, "4"]) -> Float[Array, "3 3"]:
    """Rotation matrix of a quaternion `(w, x, y, z)` of any non-zero norm (normalised here)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    n = w * w + x * x + y * y + z * z
    s = 2 / n
    return jnp.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y)],
            [s * (x * y + w * z), 1 - s * (x * x + z * z), s * (y * z - w * x)],
            [s * (x * z - w * y), s * (y * z + w * x), 1 - s * (x * x + y * y)],
        ]
    )


def rotation_from_vector(omega: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """The rotation of the quaternion `(1, ω/2)`: a smooth, singularity-free local chart around the
    identity (to first order the rotation by the vector `ω`, radians), used for increments."""
    one = jnp.ones_like(omega[:1])
    return quaternion_matrix(jnp.concatenate([one, omega / 2]))


def quaternion_from_matrix(R: Float[Array, "3 3"]) -> Float[Array, "4"]:
    """Unit quaternion `(w, x, y, z)`, `w ≥ 0`, of a rotation matrix (Shepperd's method: the
    largest of the four diagonal combinations, so no cancellation)."""
    t = jnp.trace(R)
    a, b, c = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
    d, e, f = R[0, 1] + R[1, 0], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1]
    x, y, z = 1 + 2 * R[0, 0] - t, 1 + 2 * R[1, 1] - t, 1 + 2 * R[2, 2] - t
    cands = jnp.stack(
        [
            jnp.stack([1 + t, a, b, c]),
            jnp.stack([a, x, d, e]),
            jnp.stack([b, d, y, f]),
            jnp.stack([c, e, f, z]),
        ]
    )
    pivot = jnp.argmax(jnp.array([t, R[0, 0], R[1, 1], R[2, 2]]))
    q = cands[pivot]
    q = q / safe_norm(q)
    return jnp.where(q[0] < 0, -q, q)


def rotation_error(
    R_est: Float[Array, "*b 3 3"], R_true: Float[Array, "*b 3 3"]
) -> Float[Array, " *b"]:
    """Angular distance in radians between rotations, the paper's `2 arccos |⟨q₀, q⟩|`.

    Computed as the angle of `R_trueᵀ R_est`: `atan2(|vee(M − Mᵀ)| / 2, (tr M − 1) / 2)`,
    accurate to rounding at small angles too.
    """
    M = jnp.swapaxes(R_true, -1, -2) @ R_est
    vee = jnp.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1
    )
    sin = safe_norm(vee) / 2
    cos = (jnp.trace(M, axis1=-2, axis2=-1) - 1) / 2
    return jnp.arctan2(sin, cos)


def translation_error(
    t_est: Float[Array, "*b 3"], t_true: Float[Array, "*b 3"]
) -> Float[Array, " *b"]:
    """Translation distance `|t_est − t_true|` (the units of `t`)."""
    return safe_norm(t_est - t_true)


def camera_centres(R: Float[Array, "*b 3 3"], t: Float[Array, "*b 3"]) -> Float[Array, "*b 3"]:
    """Camera centres `−Rᵀ t` in the world frame of camera-from-world poses `(R, t)`."""
    return -jnp.einsum("...ji,...j->...i", R, t)


def _horn_matrix(S: Float[Array, "3 3"]) -> Float[Array, "4 4"]:
    """Horn's symmetric 4 × 4 matrix `N` of a cross-covariance `S = Σ w (a − ā)(b − b̄)ᵀ`:
    `qᵀ N q = Σ w (b − b̄) · R(q)(a − ā)` for unit `q`."""
    sxx, sxy, sxz = S[0, 0], S[0, 1], S[0, 2]
    syx, syy, syz = S[1, 0], S[1, 1], S[1, 2]
    szx, szy, szz = S[2, 0], S[2, 1], S[2, 2]
    return jnp.array(
        [
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
        ]
    )


def rigid_fit(
    source: Float[Array, "N 3"],
    target: Float[Array, "N 3"],
    weights: Float[Array, " N"] | Bool[Array, " N"] | None = None,
    *,
    tolerance: float = COLLINEAR_TOLERANCE,
) -> tuple[Float[Array, "3 3"], Float[Array, "3"], Int[Array, ""]]:
    """Least-squares rigid motion `target ≈ R source + t` (Kabsch/Umeyama without scale, in
    Horn's quaternion form). jit/vmap/grad-able.

    **Arguments:**

    - `source`, `target`: `(N, 3)` corresponding points.
    - `weights`: `(N,)` non-negative weights or a bool mask (None: all 1); zero-weight rows may
      hold anything, NaN included.
    - `tolerance`: relative second principal variance below which the points count as collinear.

    **Returns:**

    `(R, t, status)`: `status` is `Status.OK`, `Status.TOO_FEW_SPHERES` (fewer than 3 points of
    positive weight) or `Status.DEGENERATE_CONFIGURATION` (the source or target points are
    collinear or coincide: the rotation about their line is undetermined); then `R = I`, and `t`
    the difference of the centroids (finite, zero-gradient in the singular branch).
    """
    dtype = source.dtype
    w = jnp.ones(source.shape[0], dtype) if weights is None else jnp.asarray(weights).astype(dtype)
    w = jnp.where(jnp.isfinite(w) & (w > 0), w, 0.0)
    valid = w > 0
    src = jnp.where(valid[:, None], source, 0.0)
    dst = jnp.where(valid[:, None], target, 0.0)
    total = jnp.sum(w)
    n_valid = jnp.sum(valid)
    src_mean = safe_div(jnp.sum(w[:, None] * src, 0), total)
    dst_mean = safe_div(jnp.sum(w[:, None] * dst, 0), total)
    a = jnp.where(valid[:, None], src - src_mean[None], 0.0)
    b = jnp.where(valid[:, None], dst - dst_mean[None], 0.0)
    S = jnp.einsum("n,ni,nj->ij", w, a, b)

    def spread_ok(x):
        # Second principal variance against the first: 3 × 3 eigvalsh (ascending).
        lam = linalg.eigvalsh(jnp.einsum("n,ni,nj->ij", w, x, x))
        return lam[1] > tolerance * jnp.maximum(lam[2], jnp.finfo(dtype).tiny)

    status = jnp.array(Status.OK)
    ok_geometry = spread_ok(a) & spread_ok(b)
    status = jnp.where(~ok_geometry, Status.DEGENERATE_CONFIGURATION, status)
    status = jnp.where(n_valid < 3, Status.TOO_FEW_SPHERES, status)
    ok = status == Status.OK
    # Singular branch: feed eigh a matrix with a simple top eigenvalue (double-where trick).
    N = jnp.where(ok, _horn_matrix(S), jnp.diag(jnp.array([1.0, 0.0, 0.0, 0.0], dtype)))
    _, vecs = linalg.eigh(N)
    q = vecs[:, -1]
    R = quaternion_matrix(jnp.where(q[0] < 0, -q, q))
    R = jnp.where(ok, R, jnp.eye(3, dtype=dtype))
    t = dst_mean - R @ src_mean
    return R, t, status


def rigid_fit_residual(
    R: Float[Array, "3 3"], t: Float[Array, "3"], source, target, weights=None
) -> Float[Array, ""]:
    """RMS distance `|R source + t − target|` over the points of positive weight."""
    w = jnp.ones(source.shape[0], source.dtype) if weights is None else jnp.asarray(weights)
    w = w.astype(source.dtype)
    d2 = jnp.sum((source @ R.T + t[None] - target) ** 2, -1)
    return safe_sqrt(safe_div(jnp.sum(jnp.where(w > 0, w * d2, 0.0)), jnp.sum(w)))
