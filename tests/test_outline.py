"""Outline errors shared by an image's points (`jaxcal.refine.outline`): the modes' residual
rows against finite differences, τ recovered, and the σ covering the error by Monte Carlo."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal import synth
from jaxcal.refine.refine import Layout, outline_mode_rows, prepare, residuals

V, S, N = 4, 3, 200
SIGMA = 0.3
ENTRY = {"fx": (0, 0), "fy": (1, 1), "u0": (0, 2), "v0": (1, 2)}


def _normals_and_modes(points, conics):
    """Unit normals of the exact conics at the points and the five modes `(…, N, 5)`."""
    x = np.concatenate([points, np.ones(points.shape[:-1] + (1,))], -1)
    g = np.einsum("...nc,...cd->...nd", x, conics)[..., :2]
    normals = g / np.linalg.norm(g, axis=-1, keepdims=True)
    d = points - points.mean(-2, keepdims=True)
    phi = np.arctan2(d[..., 1], d[..., 0])
    modes = np.stack(
        [np.ones_like(phi), np.cos(phi), np.sin(phi), np.cos(2 * phi), np.sin(2 * phi)], -1
    )
    return normals, modes


@pytest.mark.parametrize("distortion", [False, True])
def test_mode_rows_are_the_residuals_derivative(distortion):
    """Each mode's rows equal the finite-difference change of the residuals (the ellipse fits
    redone) when the outline is moved along its normal by that mode, at noise-free contours."""
    dist = jnp.array([-0.2, 0.05]) if distortion else None
    rig = synth.random_rig(jax.random.PRNGKey(4), 2, 2, 120, dist=dist)
    m = 4
    points = np.asarray(rig.points).reshape(m, 120, 2)
    weight = jnp.ones((m, 120))
    usable = jnp.ones(m, bool)
    q0 = jnp.asarray(rig.centres / rig.radii[None, :, None]).reshape(m, 3)
    layout = Layout.make((), False, False, distortion)
    dist0 = rig.dist
    data = prepare(jnp.asarray(points), weight, usable, q0, rig.K, dist0)
    y = jnp.zeros(layout.size + 3 * m)
    rows, excess = outline_mode_rows(y, data, layout)
    assert np.all(np.asarray(excess) < 1e-12)
    r0 = np.asarray(residuals(y, data, layout))
    r_per = rows.shape[1]
    _, modes = _normals_and_modes(points, np.asarray(rig.conics).reshape(m, 3, 3))
    # Normals of the observed (distorted) outline from its ordered samples' central differences.
    tangent = np.roll(points, -1, axis=1) - np.roll(points, 1, axis=1)
    normals = np.stack([tangent[..., 1], -tangent[..., 0]], -1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    eps = 1e-6
    for i in range(m):
        for k in range(5):
            moved = points.copy()
            moved[i] += eps * modes[i, :, k, None] * normals[i]
            moved_data = prepare(jnp.asarray(moved), weight, usable, q0, rig.K, dist0)
            fd = (np.asarray(residuals(y, moved_data, layout)) - r0)[: m * r_per] / eps
            fd = fd.reshape(m, r_per)
            # the orientation of the normal is the residual's own: compare up to sign
            got = np.asarray(rows[i, :, k])
            sign = np.sign(np.dot(got, fd[i])) or 1.0
            np.testing.assert_allclose(sign * got, fd[i], atol=1e-4 * np.abs(fd[i]).max())
            others = np.delete(fd, i, axis=0)
            assert np.abs(others).max() < 1e-6  # no other image moves


def _with_outline_errors(rigs, tau, seed):
    """The rigs' contours with every outline offset along its exact normal by five random
    Fourier amplitudes of standard deviation `tau` (pixels)."""
    points = np.asarray(rigs.points)
    normals, modes = _normals_and_modes(points, np.asarray(rigs.conics))
    a = np.random.default_rng(seed).normal(size=points.shape[:3] + (5,)) * tau
    offset = np.einsum("...nm,...m->...n", modes, a)
    return jnp.asarray(points + offset[..., None] * normals)


@pytest.fixture(scope="module")
def monte_carlo():
    keys = jax.random.split(jax.random.PRNGKey(11), 64)
    rigs = jax.vmap(lambda k: synth.random_rig(k, V, S, N, noise_px=SIGMA))(keys)
    out = {}
    for tau in (0.0, 0.05):
        cal = jaxcal.calibrate_batch(_with_outline_errors(rigs, tau, 3), rigs.mask, refine=True)
        ok = (np.asarray(cal.status) == jaxcal.Status.OK) & np.asarray(rigs.ok)
        z = np.stack(
            [
                (np.asarray(cal.K)[:, i, j] - np.asarray(rigs.K)[:, i, j]) / np.asarray(cal.std[p])
                for p, (i, j) in ENTRY.items()
            ],
            -1,
        )[ok]
        out[tau] = cal, ok, z
    return out


def test_outline_error_size_recovered(monte_carlo):
    """τ estimated from the residuals: about the injected 0.05 px, and small without it."""
    cal, ok, _ = monte_carlo[0.05]
    tau = np.asarray(cal.outline_px)[ok]
    assert 0.04 < np.median(tau) < 0.06, np.median(tau)
    cal0, ok0, _ = monte_carlo[0.0]
    assert np.median(np.asarray(cal0.outline_px)[ok0]) < 0.01


@pytest.mark.parametrize("tau", [0.0, 0.05])
def test_sigma_covers_the_error(monte_carlo, tau):
    """RMS of error / σ near 1 with and without outline errors (point noise alone: ~2.1 with
    them, measured)."""
    _, ok, z = monte_carlo[tau]
    assert ok.mean() > 0.9
    rms = np.sqrt(np.mean(z**2, axis=0))
    assert np.all(rms < 1.25) and np.all(rms > 0.75), rms


def test_jackknife_std_is_the_leave_one_out_spread():
    """`jackknife_std` against an explicit loop of `calibrate` with one sphere image left out
    at a time, and `widen` keeps the correlations while raising σ to it."""
    from jaxcal._images import jackknife_std, widen

    rig = synth.random_rig(jax.random.PRNGKey(5), 3, 2, 100, noise_px=0.5)
    points, mask = np.asarray(rig.points), np.asarray(rig.mask)
    spread = jackknife_std(points, mask, refine=True)
    estimates = []
    for v in range(3):
        for s in range(2):
            m = mask.copy()
            m[v, s] = False
            K = np.asarray(jaxcal.calibrate(points, m, refine=True).K)
            estimates.append([K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]])
    x = np.array(estimates)
    g = len(x)
    expected = np.sqrt((g - 1) / g * np.sum((x - x.mean(0)) ** 2, axis=0))
    np.testing.assert_allclose(
        [spread[n] for n in ("fx", "fy", "skew", "u0", "v0")], expected, rtol=1e-6
    )
    cal = jaxcal.calibrate(points, mask, refine=True)
    wide = widen(cal, spread)
    for n in cal.parameter_names:
        assert float(wide.std[n]) == pytest.approx(max(float(cal.std[n]), spread[n]), rel=1e-12)
    corr = lambda c: np.asarray(c.cov) / np.outer(np.sqrt(np.diag(c.cov)), np.sqrt(np.diag(c.cov)))  # noqa: E731
    np.testing.assert_allclose(corr(wide), corr(cal), atol=1e-12)
    assert jackknife_std(points[:1, :1], mask[:1, :1], refine=True) is None  # too few images


def test_outline_modes_are_the_polar_harmonics():
    """`outline_modes` (no transcendental functions) against arctan2, cos and sin of the polar
    angle about the used points' centroid; a point at the centroid has φ = 0; unused points 0."""
    from jaxcal.refine.outline import outline_modes

    rng = np.random.default_rng(3)
    points = rng.normal(size=(40, 2)) * 30 + 400
    weight = (rng.random(40) > 0.2).astype(float)
    weight[0] = 0.0
    points[0] = (weight[:, None] * points).sum(0) / weight.sum()  # the others' centroid,
    weight[0] = 1.0  # which stays the centroid with it: φ = arctan2(0, 0) = 0 there
    centroid = (weight[:, None] * points).sum(0) / weight.sum()
    d = points - centroid
    phi = np.arctan2(d[:, 1], d[:, 0])
    phi[0] = 0.0
    want = np.stack([np.ones(40), np.cos(phi), np.sin(phi), np.cos(2 * phi), np.sin(2 * phi)])
    got = np.asarray(outline_modes(jnp.asarray(points), jnp.asarray(weight)))
    np.testing.assert_allclose(got, want * weight, atol=1e-12)


def test_forward_substitution_solves_lower_triangular_systems():
    from jaxcal.geometry.algebra import forward_substitution

    rng = np.random.default_rng(0)
    lower = np.tril(rng.normal(size=(5, 5))) + 3 * np.eye(5)
    b = rng.normal(size=(5, 4))
    np.testing.assert_allclose(
        np.asarray(forward_substitution(jnp.asarray(lower), jnp.asarray(b))),
        np.linalg.solve(lower, b),
        rtol=1e-12,
    )
