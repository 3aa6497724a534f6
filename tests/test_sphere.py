"""The sphere imaging model, against cv2.projectPoints and camera-frame ground truth."""

import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal import centre_from_conic, cone_from_conic, sphere_conic
from jaxcal.geometry.sphere import contour_points, inverse_intrinsics

DTYPES = [np.float32, np.float64]
S = 16  # spheres per batch: every batched call below has this size, so each compiles once

_sphere_conic = jax.jit(jax.vmap(sphere_conic))
_centre = jax.jit(jax.vmap(centre_from_conic))
_cone = jax.jit(jax.vmap(cone_from_conic))
_inv_k = jax.jit(jax.vmap(inverse_intrinsics))
_contour = jax.jit(jax.vmap(contour_points))


def np_sphere_conic(X, r, K):
    """K⁻ᵀ (q qᵀ − (qᵀq − 1) I) K⁻¹, q = X / r, by numpy.linalg.inv; Frobenius 1, + inside."""
    q = np.asarray(X, np.float64) / r
    Ki = np.linalg.inv(K)
    C = Ki.T @ (np.outer(q, q) - (q @ q - 1) * np.eye(3)) @ Ki
    return C / np.linalg.norm(C)


def np_sampson(C, pts):
    m = np.concatenate([pts, np.ones_like(pts[:, :1])], axis=-1)
    cm = m @ C
    return np.sum(cm * m, -1) / (2 * np.linalg.norm(cm[:, :2], axis=-1))


def assert_below(x, bound):
    x, bound = np.broadcast_arrays(np.asarray(x, np.float64), np.asarray(bound, np.float64))
    np.testing.assert_array_less(x, bound)


def _spheres(seed):
    """S spheres, each with its own random camera: centres, radii, K (sphere image in view)."""
    rng = np.random.default_rng(seed)
    Ks = np.stack([helpers.random_K(rng) for _ in range(S)])
    radii = rng.uniform(0.05, 3.0, S)
    X = np.stack(
        [
            helpers.random_layout(rng, k, 1, 1, radius=r)[0, 0]
            for k, r in zip(Ks, radii, strict=True)
        ]
    )
    return X, radii, Ks


@pytest.mark.parametrize("dtype", DTYPES)
def test_sphere_conic_vanishes_on_projected_contour(dtype):
    X, radii, Ks = _spheres(0)
    C = np.asarray(
        _sphere_conic(jnp.asarray(X, dtype), jnp.asarray(radii, dtype), jnp.asarray(Ks, dtype)),
        np.float64,
    )
    for c, x, r, k in zip(C, X, radii, Ks, strict=True):
        np.testing.assert_allclose(
            np.linalg.norm(c), 1.0, rtol=1e-6 if dtype == np.float32 else 1e-14
        )
        pix = helpers.project_cv(helpers.contour_circle(x, r, 64, phase=0.3), k)
        m = np.c_[pix, np.ones(len(pix))]
        rel = np.abs(np.einsum("ni,ij,nj->n", m, c, m)) / (np.linalg.norm(c) * np.sum(m * m, -1))
        if dtype == np.float64:
            np.testing.assert_array_less(rel, 1e-12)
        np.testing.assert_array_less(
            np.abs(np_sampson(c, pix)), 1e-8 if dtype == np.float64 else 0.05
        )
        centre_image = k @ x
        assert centre_image @ c @ centre_image > 0  # positive inside
        # the same conic as numpy's, sign included
        np.testing.assert_allclose(
            c, np_sphere_conic(x, r, k), atol=1e-13 if dtype == np.float64 else 1e-5
        )


@pytest.mark.parametrize("dtype", DTYPES)
def test_centre_from_conic(dtype):
    X, radii, Ks = _spheres(1)
    C = np.stack([np_sphere_conic(x, r, k) for x, r, k in zip(X, radii, Ks, strict=True)])
    c, k = jnp.asarray(C, dtype), jnp.asarray(Ks, dtype)
    tol = 1e-9 if dtype == np.float64 else 2e-3
    in_radius_units = np.asarray(_centre(c, k, jnp.ones(S, dtype)), np.float64)
    np.testing.assert_allclose(in_radius_units, X / radii[:, None], rtol=tol, atol=tol * 10)
    with_radius = np.asarray(_centre(c, k, jnp.asarray(radii, dtype)), np.float64)
    np.testing.assert_allclose(with_radius, X, rtol=tol, atol=tol * 10 * radii.max())
    # sign and scale of the conic do not matter
    flipped = np.asarray(_centre(-1e3 * c, k, jnp.asarray(radii, dtype)), np.float64)
    np.testing.assert_allclose(flipped, with_radius, rtol=tol, atol=tol)


def test_distance_is_r_over_sin_alpha_not_r_over_tan_alpha():
    """|X| = r / sin α; the paper's Eq. (40) r / tan α is the distance to the tangent points."""
    X, radii, Ks = _spheres(3)
    C = np.stack([np_sphere_conic(x, r, k) for x, r, k in zip(X, radii, Ks, strict=True)])
    _, alpha = _cone(jnp.asarray(C), jnp.asarray(Ks))
    alpha = np.asarray(alpha)
    dist = np.linalg.norm(X, axis=-1)
    np.testing.assert_allclose(radii / np.sin(alpha), dist, rtol=1e-10)
    tangent_len = np.array(
        [
            np.linalg.norm(helpers.contour_circle(x, r, 8), axis=-1).mean()
            for x, r in zip(X, radii, strict=True)
        ]
    )
    np.testing.assert_allclose(radii / np.tan(alpha), tangent_len, rtol=1e-10)
    # Eq. (40) is off by about r² / 2|X|, far above the accuracy of the recovery
    eq40_error = np.abs(radii / np.tan(alpha) - dist) / dist
    np.testing.assert_array_less(0.4 * (radii / dist) ** 2, eq40_error)
    assert np.all(eq40_error > 1e-5)
    got = np.linalg.norm(
        np.asarray(_centre(jnp.asarray(C), jnp.asarray(Ks), jnp.asarray(radii))), axis=-1
    )
    np.testing.assert_array_less(np.abs(got - dist) / dist, 1e-3 * eq40_error)


@pytest.mark.parametrize("dtype", DTYPES)
def test_cone_from_conic_axis_and_half_angle(dtype):
    X, radii, Ks = _spheres(4)
    C = np.stack([np_sphere_conic(x, r, k) for x, r, k in zip(X, radii, Ks, strict=True)])
    axis, alpha = _cone(jnp.asarray(C, dtype), jnp.asarray(Ks, dtype))
    assert axis.dtype == dtype and alpha.dtype == dtype
    axis, alpha = np.asarray(axis, np.float64), np.asarray(alpha, np.float64)
    dist = np.linalg.norm(X, axis=-1)
    tol = 1e-10 if dtype == np.float64 else 1e-3
    np.testing.assert_allclose(np.linalg.norm(axis, axis=-1), 1.0, atol=tol)
    assert np.all(axis[:, 2] > 0)
    np.testing.assert_allclose(axis, X / dist[:, None], atol=tol)
    np.testing.assert_allclose(alpha, np.arcsin(radii / dist), rtol=tol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_inverse_intrinsics(dtype):
    rng = np.random.default_rng(5)
    Ks = np.stack([helpers.random_K(rng) for _ in range(S)])
    Ks[0, 0, 1] = 0.0  # no skew
    Ks[1] = helpers.PAPER_K
    got = np.asarray(_inv_k(jnp.asarray(Ks, dtype)), np.float64)
    want = np.linalg.inv(Ks)
    tol = 1e-14 if dtype == np.float64 else 1e-6
    np.testing.assert_allclose(got, want, rtol=tol * 10, atol=tol)
    np.testing.assert_allclose(got @ Ks, np.broadcast_to(np.eye(3), Ks.shape), atol=tol * 1e3)


@pytest.mark.parametrize("dtype", DTYPES)
def test_contour_points_on_sphere_and_tangent_cone(dtype):
    X, radii, Ks = _spheres(6)
    n = 24
    angles = np.broadcast_to(np.linspace(0, 2 * np.pi, n, endpoint=False), (S, n))
    P = np.asarray(
        _contour(jnp.asarray(X, dtype), jnp.asarray(radii, dtype), jnp.asarray(angles, dtype)),
        np.float64,
    )
    assert P.shape == (S, n, 3)
    d = P - X[:, None]
    tol = 1e-12 if dtype == np.float64 else 1e-5
    scale = (np.linalg.norm(X, axis=-1) / radii)[:, None]  # rounding grows with |X| / r
    assert_below(np.abs(np.linalg.norm(d, axis=-1) / radii[:, None] - 1), tol * scale)
    # tangent: the ray to P is perpendicular to the sphere's normal at P
    cos = np.sum(d * P, -1) / (np.linalg.norm(d, axis=-1) * np.linalg.norm(P, axis=-1))
    assert_below(np.abs(cos), tol * scale)
    # angle 0 is the camera's x axis projected onto the contour plane; angles run at equal steps
    centre = P.mean(axis=1)
    axis = X / np.linalg.norm(X, axis=-1, keepdims=True)
    ex = np.array([1.0, 0.0, 0.0]) - axis[:, :1] * axis
    first = P[:, 0] - centre
    cos0 = np.sum(first * ex, -1) / (np.linalg.norm(first, axis=-1) * np.linalg.norm(ex, axis=-1))
    np.testing.assert_allclose(cos0, 1.0, atol=tol * 10)
    # and they are where cv2.projectPoints puts the contour: on the sphere's image conic
    if dtype == np.float64:
        for p, x, r, k in zip(P, X, radii, Ks, strict=True):
            pix = helpers.project_cv(p, k)
            np.testing.assert_array_less(np.abs(np_sampson(np_sphere_conic(x, r, k), pix)), 1e-8)


# --- derivatives -----------------------------------------------------------------------------


def _round_trip(x, K):
    """Centre → image conic → centre, in radius units; the identity, so its Jacobian is I."""
    return centre_from_conic(sphere_conic(x, 1.0, K), K)


_rt_jacfwd = jax.jit(jax.vmap(jax.jacfwd(_round_trip)))
_rt_jacrev = jax.jit(jax.vmap(jax.jacrev(_round_trip)))


def _round_trip_cases():
    X, radii, Ks = _spheres(7)
    q = X / radii[:, None]
    # row 0: a sphere on the axis of a camera without skew has an exactly diagonal cone, with
    # an exactly repeated eigenvalue (eigh-based code gives NaN gradients there)
    Ks[0] = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])
    q[0] = [0.0, 0.0, 10.0]
    return jnp.asarray(q), jnp.asarray(Ks)


@pytest.mark.parametrize("mode", ["jacfwd", "jacrev"])
def test_centre_round_trip_jacobian_is_identity(mode):
    """d centre_from_conic(sphere_conic(q)) / dq = I, under jit(vmap(·))."""
    jac = (_rt_jacfwd if mode == "jacfwd" else _rt_jacrev)(*_round_trip_cases())
    err = np.abs(np.asarray(jac) - np.eye(3)).max(axis=(1, 2))
    assert np.all(err < 1e-7), (
        f"{mode}: spheres with a wrong Jacobian {np.flatnonzero(err >= 1e-7)}"
    )


def test_jit_grad_finite_for_a_sphere_on_the_optical_axis():
    """NaN regression (jaxlie's test_so3_nan) at row 0 of the cases above."""
    q, Ks = _round_trip_cases()
    for jac in (_rt_jacfwd, _rt_jacrev):
        assert np.all(np.isfinite(np.asarray(jac(q, Ks))[0]))
