"""Geometric ellipse fits and their information matrix (`jaxcal.geometry.ellipse`).

The conic statistics replace a contour's points in the refinement without distortion (DESIGN,
"Refinement through conic statistics"), so the fit must be exact on exact points and its
information matrix must predict the fit's Monte-Carlo spread.
"""

import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.geometry.ellipse import (
    contour_moments,
    ellipse_from_matrix,
    fit_conic_from_moments,
    fit_ellipse_from_direct,
    fit_ellipse_geometric,
    matrix_from_ellipse,
    sampson_residuals,
)


def explicit_ellipse(n, centre=(300.3, 210.7), axes=(60.0, 35.0), angle=0.4, phase=0.1):
    """(n, 2) points on an ellipse given by centre, semi-axes and angle; and its pixel
    parameters (cx, cy, a11, a12, a22) with (x − c)ᵀ A (x − c) = 1."""
    t = phase + 2 * np.pi * np.arange(n) / n
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s], [s, c]])
    unit = np.stack([np.cos(t), np.sin(t)])
    pts = np.asarray(centre) + (R @ (np.asarray(axes)[:, None] * unit)).T
    A = R @ np.diag(1 / np.asarray(axes) ** 2) @ R.T
    return pts, np.array([centre[0], centre[1], A[0, 0], A[0, 1], A[1, 1]])


def to_pixel_parameters(fit):
    """The fit's ellipse in pixels: x_n = scale (x − centroid), so c = c_n / s + centroid and
    A = s² A_n."""
    e, s, centroid = np.asarray(fit.ellipse), np.asarray(fit.scale), np.asarray(fit.centroid)
    centre = e[..., :2] / s[..., None] + centroid
    return np.concatenate([centre, e[..., 2:] * s[..., None] ** 2], axis=-1)


def numpy_ellipse_of_conic(C):
    """(cx, cy, a11, a12, a22) of a 3 × 3 conic, in numpy (independent of the library)."""
    A, b, f = C[:2, :2], C[:2, 2], C[2, 2]
    centre = -np.linalg.solve(A, b)
    level = centre @ A @ centre - f
    A = A / level
    return np.array([centre[0], centre[1], A[0, 0], A[0, 1], A[1, 1]])


def test_sampson_jacobian_matches_autodiff():
    rng = np.random.default_rng(0)
    pts, _ = explicit_ellipse(40)
    # A normalised-frame-sized ellipse and points near (not on) it.
    e = jnp.array([0.1, -0.2, 0.9, 0.15, 1.3])
    x = jnp.asarray((pts[:, 0] - 300) / 40 + 0.05 * rng.normal(size=40))
    y = jnp.asarray((pts[:, 1] - 210) / 40 + 0.05 * rng.normal(size=40))
    r, jac = sampson_residuals(e, x, y)
    auto = jax.jacfwd(lambda ee: sampson_residuals(ee, x, y)[0])(e)
    assert jac.shape == (40, 5)
    np.testing.assert_allclose(np.asarray(jac), np.asarray(auto), rtol=0, atol=1e-13)
    # The residual is the first-order distance: f / |∇f| with f = dᵀAd − 1.
    d = np.stack([np.asarray(x) - 0.1, np.asarray(y) + 0.2], axis=1)
    A = np.array([[0.9, 0.15], [0.15, 1.3]])
    f = np.einsum("ni,ij,nj->n", d, A, d) - 1
    grad = 2 * d @ A
    np.testing.assert_allclose(np.asarray(r), f / np.linalg.norm(grad, axis=1), rtol=1e-13)


def test_round_trip_matrix_ellipse():
    rng = np.random.default_rng(1)
    for _ in range(20):
        M = rng.normal(size=(2, 2))
        A = M @ M.T + 0.1 * np.eye(2)
        e = np.array([*rng.normal(size=2) * 3, A[0, 0], A[0, 1], A[1, 1]])
        C = np.asarray(matrix_from_ellipse(jnp.asarray(e)))
        np.testing.assert_allclose(C, C.T, atol=0)
        np.testing.assert_allclose(C[:2, :2], A, rtol=1e-15)
        np.testing.assert_allclose(numpy_ellipse_of_conic(C), e, rtol=1e-12, atol=1e-12)
        for scale in (1.0, -3.7, 1e-6, 2e5):  # any scale and sign
            back = np.asarray(ellipse_from_matrix(jnp.asarray(scale * C)))
            np.testing.assert_allclose(back, e, rtol=1e-11, atol=1e-12)


def test_fit_exact_on_noise_free_ellipse():
    pts, truth = explicit_ellipse(100)
    fit = fit_ellipse_geometric(jnp.asarray(pts))
    np.testing.assert_allclose(to_pixel_parameters(fit), truth, rtol=1e-10)
    assert float(fit.ssr_px) < 1e-18
    assert float(fit.count) == 100
    # The normalised frame: centroid at 0 and RMS radius √2.
    normalised = float(fit.scale) * (pts - np.asarray(fit.centroid))
    np.testing.assert_allclose(normalised.mean(axis=0), 0, atol=1e-12)
    np.testing.assert_allclose(np.sqrt(np.mean(np.sum(normalised**2, 1))), np.sqrt(2), rtol=1e-12)
    # The information is that of the normalised Sampson residuals: UᵀU = JᵀJ.
    xn, yn = jnp.asarray(normalised[:, 0]), jnp.asarray(normalised[:, 1])
    _, jac = sampson_residuals(fit.ellipse, xn, yn)
    U = np.asarray(fit.sqrt_info)
    np.testing.assert_allclose(np.tril(U, -1), 0, atol=0)
    jtj = np.asarray(jac.T @ jac)
    # Entries that vanish by symmetry are rounding noise, whatever the order of summation.
    np.testing.assert_allclose(U.T @ U, jtj, rtol=1e-10, atol=1e-12 * np.abs(jtj).max())


def test_fit_exact_on_opencv_sphere_images():
    """Sphere images projected by OpenCV (skewed K): the fit is the image conic K⁻ᵀ Q K⁻¹."""
    rng = np.random.default_rng(2)
    K = helpers.random_K(rng)
    centres = helpers.random_layout(rng, K, 1, 4)[0]
    k_inv = np.linalg.inv(K)
    for q in centres:
        pts = helpers.project_cv(helpers.contour_circle(q, 1.0, 80, 0.3), K)
        Q = np.outer(q, q) - (q @ q - 1) * np.eye(3)
        truth = numpy_ellipse_of_conic(k_inv.T @ Q @ k_inv)
        fit = fit_ellipse_geometric(jnp.asarray(pts))
        np.testing.assert_allclose(to_pixel_parameters(fit), truth, rtol=1e-9)


def test_fit_ignores_masked_padding():
    pts, truth = explicit_ellipse(60)
    padded = np.concatenate([pts, np.full((15, 2), 1e6), np.full((5, 2), np.nan)])
    mask = np.arange(80) < 60
    fit = fit_ellipse_geometric(jnp.asarray(padded), jnp.asarray(mask))
    np.testing.assert_allclose(to_pixel_parameters(fit), truth, rtol=1e-10)
    assert float(fit.count) == 60
    assert bool(jnp.all(jnp.isfinite(fit.sqrt_info)))


def test_fit_from_the_direct_fit_is_the_same_fit():
    """Given the contour's moments and direct fit (as `prepare_sphere_images` has them), the
    geometric fit is the one from the points alone, to the bit, padding and noise included."""
    pts, _ = explicit_ellipse(60)
    noisy = pts + 0.5 * np.random.default_rng(4).standard_normal(pts.shape)
    padded = jnp.asarray(np.concatenate([noisy, np.full((20, 2), np.nan)]))
    mask = jnp.arange(80) < 60

    @jax.jit
    def both(points, mask):
        moments = contour_moments(jnp.where(mask[:, None], points, 0.0), mask)
        conic = fit_conic_from_moments(moments)
        return (
            fit_ellipse_geometric(points, mask, steps=1),
            fit_ellipse_from_direct(points, mask, moments, conic, steps=1),
        )

    alone, given = both(padded, mask)
    for a, b in zip(jax.tree.leaves(alone), jax.tree.leaves(given), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(alone.ssr_px) > 0


def test_fit_exact_on_an_arc():
    """A quarter arc (the hard case for direct fits): still exact without noise."""
    t = np.linspace(0.2, 0.2 + np.pi / 2, 50)
    pts, truth = explicit_ellipse(4)
    centre, A = truth[:2], np.array([[truth[2], truth[3]], [truth[3], truth[4]]])
    w, V = np.linalg.eigh(A)
    arc = centre + (V @ (np.stack([np.cos(t), np.sin(t)]) / np.sqrt(w)[:, None])).T
    fit = fit_ellipse_geometric(jnp.asarray(arc))
    np.testing.assert_allclose(to_pixel_parameters(fit), truth, rtol=1e-8)


@pytest.fixture(scope="module")
def monte_carlo():
    """2000 noisy draws (σ = 0.5 px) of one 100-point contour, fitted in one vmap."""
    pts, truth = explicit_ellipse(100)
    sigma = 0.5
    noise = np.random.default_rng(3).normal(size=(2000, 100, 2))
    fits = jax.jit(jax.vmap(fit_ellipse_geometric))(jnp.asarray(pts[None] + sigma * noise))
    return fits, truth, sigma


def test_fit_spread_matches_information(monte_carlo):
    """The covariance σ² (JᵀJ)⁻¹ from sqrt_info, mapped to pixel parameters, predicts the
    Monte-Carlo spread of the fitted ellipse (each parameter's σ within 15 %, and the
    Mahalanobis distances average to 5)."""
    fits, truth, sigma = monte_carlo
    params = to_pixel_parameters(fits)
    U = np.asarray(fits.sqrt_info)
    s = np.asarray(fits.scale)
    cov_n = np.linalg.inv(np.einsum("rki,rkj->rij", U, U)) * (sigma * s[:, None, None]) ** 2
    D = np.stack([1 / s, 1 / s, s**2, s**2, s**2], axis=-1)
    cov_px = D[:, :, None] * cov_n * D[:, None, :]
    predicted = cov_px.mean(axis=0)
    deviation = params - truth
    measured_std = deviation.std(axis=0)
    ratio = measured_std / np.sqrt(np.diag(predicted))
    assert np.all(np.abs(ratio - 1) < 0.15), ratio
    # Bias well below the spread, and the joint shape of the spread.
    assert np.all(np.abs(deviation.mean(axis=0)) < 0.2 * measured_std)
    mahalanobis = np.einsum("ri,ij,rj->r", deviation, np.linalg.inv(predicted), deviation)
    assert abs(mahalanobis.mean() / 5 - 1) < 0.15
    # The residual sum of squares estimates σ²: SSR / (N − 5).
    sigma_hat = np.sqrt(np.asarray(fits.ssr_px) / (100 - 5))
    assert abs(np.median(sigma_hat) / sigma - 1) < 0.05
