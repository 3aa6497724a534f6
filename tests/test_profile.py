"""The focal profile's σ (`jaxcal.refine.profile`): exact on quadratic profiles, the plausible grid
points' local σ, the cap, and the aspect-only layout the profile refines with."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.refine.profile import (
    MAX_WIDTH,
    PLAUSIBLE,
    FocalProfile,
    _without_focal,
    profile_std,
    profile_width,
    with_std,
)
from jaxcal.refine.refine import Layout, camera_from_params

NAMES = ("fx", "fy", "u0", "v0", "k1", "k2")


def quadratic_profile(f_hat, sigma, sigma2, grid, ssr_min=100.0, cov=None):
    """A profile whose SSR is exactly `ssr_min + σ̂² ((f − f̂)/σ)²`."""
    grid = jnp.asarray(grid, float)
    ssr = ssr_min + sigma2 * ((grid - f_hat) / sigma) ** 2
    n = len(NAMES)
    cov = jnp.zeros((grid.shape[0], n, n)) if cov is None else cov
    K = jnp.broadcast_to(jnp.eye(3), (grid.shape[0], 3, 3)).at[:, 0, 0].set(grid)
    K = K.at[:, 1, 1].set(grid)
    return FocalProfile(grid, ssr, K, jnp.zeros((grid.shape[0], 2)), jnp.zeros((1, 1, 3)), cov)


@pytest.mark.parametrize("sigma", [3.0, 40.0, 250.0])
@pytest.mark.parametrize("f_hat", [520.0, 700.0])
def test_width_is_sigma_for_a_quadratic_profile(f_hat, sigma):
    grid = 600.0 * 3.0 ** (np.arange(-4, 5) / 4)
    profile = quadratic_profile(f_hat, sigma, 0.09, grid)
    width = profile_width(profile, jnp.asarray(f_hat), jnp.asarray(100.0), jnp.asarray(0.09))
    np.testing.assert_allclose(width, sigma, rtol=1e-12)


def test_width_takes_the_wider_side():
    """A profile steep below f̂ and flat above: the upper side's width is reported."""
    grid = jnp.array([300.0, 350.0, 450.0, 600.0, 900.0])
    f_hat, sigma2 = 400.0, 0.1
    ssr = 100.0 + sigma2 * jnp.where(
        grid < f_hat, ((grid - f_hat) / 10) ** 2, ((grid - f_hat) / 200) ** 2
    )
    profile = quadratic_profile(f_hat, 1.0, sigma2, grid)._replace(ssr=ssr)
    width = profile_width(profile, jnp.asarray(f_hat), jnp.asarray(100.0), jnp.asarray(sigma2))
    # Exact on the upper side's quadratic beyond its first crossing (f = 600, d = 1): 200.
    np.testing.assert_allclose(width, 200.0, rtol=1e-12)


def test_width_of_a_flat_profile_is_capped():
    grid = 600.0 * 3.0 ** (np.arange(-4, 5) / 4)
    profile = quadratic_profile(600.0, 1e9, 0.09, grid)
    width = profile_width(profile, jnp.asarray(600.0), jnp.asarray(100.0), jnp.asarray(0.09))
    np.testing.assert_allclose(width, MAX_WIDTH * 600.0)


def test_width_ignores_failed_grid_points():
    grid = 600.0 * 3.0 ** (np.arange(-4, 5) / 4)
    profile = quadratic_profile(600.0, 50.0, 0.09, grid)
    profile = profile._replace(ssr=profile.ssr.at[3].set(jnp.inf))
    width = profile_width(profile, jnp.asarray(600.0), jnp.asarray(100.0), jnp.asarray(0.09))
    np.testing.assert_allclose(width, 50.0, rtol=1e-12)


def test_std_takes_plausible_grid_points_local_sigma():
    """Grid points within PLAUSIBLE σ̂² lend their (σ̂²-scaled) local σ; others do not."""
    grid = jnp.array([400.0, 500.0, 600.0, 700.0, 800.0])
    sigma2 = 0.25
    n = len(NAMES)
    cov = (
        jnp.broadcast_to(jnp.eye(n), (5, n, n))
        * jnp.array([1.0, 4.0, 9.0, 16.0, 400.0])[:, None, None]
    )
    profile = quadratic_profile(600.0, 40.0, sigma2, grid, cov=cov)
    # ΔSSR/σ̂² at the grid: 25, 6.25, 0, 6.25, 25 → only 500, 600, 700 are plausible.
    assert PLAUSIBLE == 9.0
    K = jnp.diag(jnp.array([600.0, 600.0, 1.0]))
    local = jnp.diag(jnp.full(n, 0.01))
    std = profile_std(profile, NAMES, K, local, jnp.asarray(100.0), jnp.asarray(sigma2))
    expected = np.full(n, np.sqrt(sigma2 * 16.0))
    expected[:2] = 40.0  # the quadratic profile's width
    np.testing.assert_allclose(std, expected, rtol=1e-12)


def test_std_keeps_a_larger_local_sigma_and_caps_the_focal_lengths():
    grid = jnp.array([500.0, 600.0, 700.0])
    profile = quadratic_profile(600.0, 5.0, 0.1, grid)
    n = len(NAMES)
    K = jnp.diag(jnp.array([600.0, 580.0, 1.0]))
    local = jnp.diag(jnp.array([(1e5) ** 2, 1.0, 4.0, 4.0, 1e-4, 1e-4]))
    std = profile_std(profile, NAMES, K, local, jnp.asarray(100.0), jnp.asarray(0.1))
    assert std.shape == (n,)
    np.testing.assert_allclose(std[0], MAX_WIDTH * 600.0)
    np.testing.assert_allclose(std[2:], [2.0, 2.0, 1e-2, 1e-2], rtol=1e-12)
    assert std[1] >= 5.0 * 580.0 / np.sqrt(600.0 * 580.0) * (1 - 1e-12)


def test_with_std_keeps_correlations():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 4))
    cov = jnp.asarray(a @ a.T + 0.1 * np.eye(4))
    std = jnp.sqrt(jnp.diagonal(cov)) * jnp.array([1.0, 3.0, 1.0, 10.0])
    out = with_std(cov, std)
    np.testing.assert_allclose(jnp.sqrt(jnp.diagonal(out)), std, rtol=1e-12)
    corr = lambda c: c / jnp.sqrt(jnp.outer(jnp.diagonal(c), jnp.diagonal(c)))  # noqa: E731
    np.testing.assert_allclose(corr(out), corr(cov), rtol=1e-12)


@pytest.mark.parametrize(
    "intrinsics, expected",
    [
        (("fx", "fy", "skew", "u0", "v0"), ("aspect", "skew", "u0", "v0")),
        (("f", "u0", "v0"), ("u0", "v0")),
        (("fx", "fy"), ("aspect",)),
    ],
)
def test_profile_layout_holds_the_geometric_mean_focal(intrinsics, expected):
    layout = _without_focal(Layout(intrinsics, True, True))
    assert layout.intrinsics == expected
    assert layout.estimated == tuple(n for n in ("skew", "u0", "v0") if n in expected) + (
        "k1",
        "k2",
    )
    K0 = jnp.array([[700.0, 0.5, 320.0], [0.0, 650.0, 240.0], [0.0, 0.0, 1.0]])
    p = jnp.linspace(0.1, 0.3, layout.size)
    K, _ = camera_from_params(p, K0, jnp.zeros(2), layout)
    np.testing.assert_allclose(K[0, 0] * K[1, 1], 700.0 * 650.0, rtol=1e-12)
    if "aspect" in expected:
        np.testing.assert_allclose(K[0, 0] / K[1, 1], 700.0 / 650.0 * np.exp(2 * 0.1), rtol=1e-12)
