"""Radial distortion (`jaxcal.geometry.distortion`) against OpenCV's projection and undistortion.

OpenCV is the independent oracle (DESIGN, "Distortion"): `cv2.projectPoints` with
`distCoeffs = (k1, k2, 0, 0, 0)` for `distort` / `project`, `cv2.undistortPoints` with tight
criteria for `undistort`. Derivatives are checked against central finite differences and
between forward and reverse mode.
"""

import cv2
import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal import distort, project
from jaxcal.geometry.distortion import distortion_jacobian, to_pixels, undistort

DISTORTIONS = [(-0.25, 0.08), (-0.1, 0.0), (0.15, -0.05), (0.3, 0.1), (0.0, 0.0)]
K_CV = np.array([[680.0, 0.0, 320.0], [0.0, 650.0, 240.0], [0.0, 0.0, 1.0]])
TIGHT = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-16)


def normalised_points(seed, n=400, extent=0.6):
    """Undistorted normalised image coordinates in a square of half-width `extent`."""
    return np.random.default_rng(seed).uniform(-extent, extent, size=(n, 2))


def cv_distort(x_u, dist):
    """x_d by cv2.projectPoints of the rays (x_u, 1) through the identity camera."""
    rays = np.concatenate([x_u, np.ones((len(x_u), 1))], axis=1).reshape(-1, 1, 3)
    coeffs = np.array([dist[0], dist[1], 0.0, 0.0, 0.0])
    out, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), np.eye(3), coeffs)
    return out.reshape(-1, 2)


def cv_undistort(pixels, K, dist):
    """Undistorted normalised coordinates of distorted pixels by cv2.undistortPoints."""
    coeffs = np.array([dist[0], dist[1], 0.0, 0.0, 0.0])
    out = cv2.undistortPoints(
        pixels.reshape(-1, 1, 2), K, coeffs, R=np.eye(3), P=np.eye(3), criteria=TIGHT
    )
    return out.reshape(-1, 2)


@pytest.mark.parametrize("dist", DISTORTIONS)
def test_distort_matches_opencv(dist):
    x_u = normalised_points(0)
    ours = np.asarray(distort(jnp.asarray(x_u), jnp.asarray(dist)))
    np.testing.assert_allclose(ours, cv_distort(x_u, dist), rtol=0, atol=1e-13)


@pytest.mark.parametrize("dist", DISTORTIONS[:3])
def test_project_matches_opencv_with_skew(dist):
    """`project` (camera-frame points, K with skew, distortion) vs helpers.project_cv."""
    rng = np.random.default_rng(1)
    K = helpers.random_K(rng)
    points = np.concatenate([rng.uniform(-0.5, 0.5, (300, 2)), np.ones((300, 1))], axis=1)
    points = points * rng.uniform(2.0, 20.0, (300, 1))
    ours = np.asarray(project(jnp.asarray(points), jnp.asarray(K), jnp.asarray(dist)))
    np.testing.assert_allclose(ours, helpers.project_cv(points, K, dist), rtol=0, atol=1e-10)


@pytest.mark.parametrize("dist", DISTORTIONS)
def test_undistort_matches_opencv(dist):
    """undistort(K⁻¹ pixels) equals cv2.undistortPoints for pixels over a 640 × 480 image."""
    rng = np.random.default_rng(2)
    pixels = rng.uniform([0, 0], [640, 480], size=(500, 2))
    distorted = np.asarray(
        jnp.linalg.solve(jnp.asarray(K_CV), jnp.concatenate([pixels, np.ones((500, 1))], 1).T)
    ).T[:, :2]
    ours, converged = undistort(jnp.asarray(distorted), jnp.asarray(dist))
    assert bool(jnp.all(converged))
    np.testing.assert_allclose(np.asarray(ours), cv_undistort(pixels, K_CV, dist), rtol=0,
                               atol=1e-12)


@pytest.mark.parametrize("dist", DISTORTIONS)
def test_round_trip(dist):
    x_u = jnp.asarray(normalised_points(3))
    d = jnp.asarray(dist)
    back, converged = undistort(distort(x_u, d), d)
    assert bool(jnp.all(converged))
    np.testing.assert_allclose(np.asarray(back), np.asarray(x_u), rtol=0, atol=1e-12)
    # And the other way round, from distorted coordinates (the same points read as x_d).
    x_d = x_u
    again, converged = undistort(x_d, d)
    assert bool(jnp.all(converged))
    np.testing.assert_allclose(np.asarray(distort(again, d)), np.asarray(x_d), rtol=0, atol=1e-12)


def test_round_trip_through_pixels_and_opencv():
    """cv2.projectPoints pixels → K⁻¹ → undistort recovers the rays' (X/Z, Y/Z)."""
    dist = (-0.25, 0.08)
    x_u = normalised_points(4, extent=0.45)
    rays = np.concatenate([x_u, np.ones((len(x_u), 1))], axis=1)
    pixels = helpers.project_cv(rays, K_CV, dist)
    K = jnp.asarray(K_CV)
    distorted = (jnp.asarray(pixels) - K[None, :2, 2]) / jnp.diag(K)[None, :2]
    back, converged = undistort(distorted, jnp.asarray(dist))
    assert bool(jnp.all(converged))
    np.testing.assert_allclose(np.asarray(back), x_u, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        np.asarray(to_pixels(distort(back, jnp.asarray(dist)), K)), pixels, rtol=0, atol=1e-9
    )


def test_not_invertible_flagged():
    """k1 = −0.5: ρ(1 − ρ²/2) peaks at ρ = √(2/3), r_d = 0.544; beyond it there is no inverse."""
    dist = jnp.array([-0.5, 0.0])
    r_max = np.sqrt(2 / 3) * (1 - 1 / 3)
    angles = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    direction = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    inside = jnp.asarray(direction * 0.8 * r_max)
    outside = jnp.asarray(np.concatenate([direction * 1.2 * r_max, direction * 2.0]))
    x_in, ok_in = undistort(inside, dist)
    x_out, ok_out = undistort(outside, dist)
    assert bool(jnp.all(ok_in))
    np.testing.assert_allclose(np.asarray(distort(x_in, dist)), np.asarray(inside), atol=1e-12)
    assert not bool(jnp.any(ok_out))
    del x_out  # no inverse exists there: the values are unspecified (not even finite)
    # Batched shapes: the flag has the batch shape.
    _, ok = undistort(jnp.stack([inside, inside]), dist)
    assert ok.shape == (2, 16)


def _fd(f, x, h):
    """Central finite-difference Jacobian of f: R^n → R^m (numpy, float64)."""
    x = np.asarray(x, np.float64)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x).reshape(-1)
        e[i] = h
        e = e.reshape(x.shape)
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))).reshape(-1) / (2 * h))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("dist", [(-0.25, 0.08), (0.15, -0.05)])
def test_undistort_gradients(dist):
    """Jacobian of undistort w.r.t. dist and the points: jacfwd = jacrev = finite differences."""
    x_d = jnp.asarray(normalised_points(5, n=6, extent=0.5))
    d = jnp.asarray(dist)
    of_dist = lambda dd: undistort(x_d, dd)[0]  # noqa: E731
    of_points = lambda xx: undistort(xx, d)[0]  # noqa: E731
    for fn, arg in ((of_dist, d), (of_points, x_d)):
        fwd = np.asarray(jax.jacfwd(fn)(arg)).reshape(x_d.size, -1)
        rev = np.asarray(jax.jacrev(fn)(arg)).reshape(x_d.size, -1)
        fd = _fd(lambda a, fn=fn: fn(jnp.asarray(a)), arg, 1e-6)
        np.testing.assert_allclose(fwd, rev, rtol=0, atol=1e-12 * np.abs(fwd).max())
        assert np.abs(fwd - fd).max() <= 1e-4 * np.abs(fd).max()
        assert np.abs(fwd).max() > 1e-3  # not trivially zero
    # The implicit-function derivative: J_undistort = (∂x_d/∂x_u)⁻¹ at the undistorted point.
    x_u = of_points(x_d)
    jac = jax.vmap(jax.jacfwd(lambda p: undistort(p, d)[0]))(x_d)
    inverse = np.linalg.inv(np.asarray(distortion_jacobian(x_u, d)))
    np.testing.assert_allclose(np.asarray(jac), inverse, rtol=0, atol=1e-12)


def test_undistort_gradient_at_the_principal_point():
    """A point exactly at the principal point (x_d = 0): undistortion is the identity to first
    order, and forward and reverse mode must agree (finite, identity Jacobian)."""
    d = jnp.array([-0.2, 0.05])
    x = jnp.zeros((1, 2))
    fn = lambda xx: undistort(xx, d)[0]  # noqa: E731
    fwd = np.asarray(jax.jacfwd(fn)(x)).reshape(2, 2)
    rev = np.asarray(jax.jacrev(fn)(x)).reshape(2, 2)
    np.testing.assert_allclose(fwd, np.eye(2), atol=1e-12)
    np.testing.assert_allclose(rev, np.eye(2), atol=1e-12)


@pytest.mark.parametrize("dist", DISTORTIONS)
def test_distortion_jacobian_matches_autodiff(dist):
    x_u = jnp.asarray(normalised_points(6, n=50))
    d = jnp.asarray(dist)
    ours = distortion_jacobian(x_u, d)
    auto = jax.vmap(jax.jacfwd(lambda p: distort(p, d)))(x_u)
    assert ours.shape == (50, 2, 2)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(auto), rtol=0, atol=1e-14)
    # And against OpenCV's projection by finite differences.
    fd = np.stack([_fd(lambda p: cv_distort(p[None], dist)[0], p, 1e-7) for p in np.asarray(x_u)])
    np.testing.assert_allclose(np.asarray(ours), fd, rtol=0, atol=1e-7)
