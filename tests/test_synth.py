"""Synthetic rigs (`jaxcal.synth`) against the geometry they claim, checked by NumPy and OpenCV.

One jitted, vmapped `random_rig` (noise and distortion passed as arrays) makes every batch of
rigs, so it compiles once: the same keys give the same cameras, layouts and sampling phases
whatever the noise or distortion, which lets the tests compare them point by point.
"""

import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal import synth

N_RIGS, V, S, N = 64, 3, 3, 200
WIDTH, HEIGHT = 640.0, 480.0
MARGIN = GAP = 5.0  # random_spheres' defaults
SIGMA = 0.5
DIST = np.array([-0.2, 0.05])


@jax.jit
def _rigs(keys, noise_px, dist):
    return jax.vmap(lambda k: synth.random_rig(k, V, S, N, noise_px=noise_px, dist=dist))(keys)


KEYS = jax.random.split(jax.random.PRNGKey(2024), N_RIGS)


@pytest.fixture(scope="module")
def clean():
    return _rigs(KEYS, 0.0, np.zeros(2))


@pytest.fixture(scope="module")
def noisy():
    return _rigs(KEYS, SIGMA, np.zeros(2))


@pytest.fixture(scope="module")
def distorted():
    return _rigs(KEYS, 0.0, DIST)


def ok_rigs(rigs):
    ok = np.asarray(rigs.ok)
    return [i for i in range(N_RIGS) if ok[i]]


def rays(points, K):
    """Unit camera-frame rays through pixels (no distortion)."""
    m = np.concatenate([points, np.ones_like(points[..., :1])], axis=-1)
    d = m @ np.linalg.inv(K).T
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def np_conic(X, r, K):
    Ki = np.linalg.inv(K)
    q = X / r
    C = Ki.T @ (np.outer(q, q) - (q @ q - 1) * np.eye(3)) @ Ki
    return C / np.linalg.norm(C)


# --- cameras and layouts ------------------------------------------------------------------


def test_shapes_and_dtypes(clean):
    assert clean.points.shape == (N_RIGS, V, S, N, 2)
    assert clean.mask.shape == (N_RIGS, V, S, N) and bool(jnp.all(clean.mask))
    assert clean.K.shape == (N_RIGS, 3, 3) and clean.centres.shape == (N_RIGS, V, S, 3)
    assert clean.conics.shape == (N_RIGS, V, S, 3, 3)
    assert clean.points.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(clean.radii), 1.0)
    np.testing.assert_array_equal(np.asarray(clean.image_size), [[WIDTH, HEIGHT]] * N_RIGS)


def test_layouts_placed(clean):
    assert len(ok_rigs(clean)) >= 0.95 * N_RIGS
    z = np.asarray(clean.centres)[ok_rigs(clean), ..., 2]
    assert np.all(z > 1.0)  # in front of the camera, beyond the unit sphere's radius


def test_intrinsics_within_documented_ranges(clean):
    K = np.asarray(clean.K)
    fx, fy, s, u0, v0 = K[:, 0, 0], K[:, 1, 1], K[:, 0, 1], K[:, 0, 2], K[:, 1, 2]
    assert np.all((fx >= 500) & (fx <= 1200))
    assert np.all((fx / fy >= 0.8 - 1e-12) & (fx / fy <= 1.25 + 1e-12))
    assert np.all(np.abs(s) <= 3)
    assert np.all(np.abs(u0 - (WIDTH - 1) / 2) <= 0.1 * WIDTH)
    assert np.all(np.abs(v0 - (HEIGHT - 1) / 2) <= 0.1 * HEIGHT)
    np.testing.assert_array_equal(K[:, 1, 0], 0.0)
    np.testing.assert_array_equal(K[:, 2], [[0.0, 0.0, 1.0]] * N_RIGS)
    assert len(np.unique(fx)) == N_RIGS  # a different camera per key


def test_images_inside_the_image_and_apart(clean):
    points = np.asarray(clean.points)
    for i in ok_rigs(clean):
        p = points[i]
        assert np.all(p >= MARGIN - 1e-9)
        assert np.all(p[..., 0] <= WIDTH - 1 - MARGIN + 1e-9)
        assert np.all(p[..., 1] <= HEIGHT - 1 - MARGIN + 1e-9)
        K = np.asarray(clean.K[i])
        for v in range(V):
            for a in range(S):
                for b in range(a + 1, S):
                    gaps = np.linalg.norm(p[v, a][:, None] - p[v, b][None], axis=-1)
                    assert gaps.min() > GAP, (i, v, a, b)
                    # No point of one image inside the other's true conic (positive inside).
                    C = np_conic(np.asarray(clean.centres[i, v, b]), 1.0, K)
                    m = np.c_[p[v, a], np.ones(N)]
                    assert np.all(np.einsum("ni,ij,nj->n", m, C, m) < 0)


# --- contour samples ------------------------------------------------------------------------


def test_noise_free_points_are_tangent_to_the_spheres(clean):
    """The ray through every sample grazes its sphere: angle to the centre = asin(r / |X|)."""
    for i in ok_rigs(clean):
        K, X = np.asarray(clean.K[i]), np.asarray(clean.centres[i])
        d = rays(np.asarray(clean.points[i]), K)
        axis = X / np.linalg.norm(X, axis=-1, keepdims=True)
        cos_angle = np.einsum("vsni,vsi->vsn", d, axis)
        cos_alpha = np.sqrt(1 - 1 / np.sum(X**2, axis=-1))  # sin α = r / |X|, r = 1
        expected = np.broadcast_to(cos_alpha[..., None], cos_angle.shape)
        np.testing.assert_allclose(cos_angle, expected, rtol=0, atol=1e-12)


def test_noise_free_points_lie_on_the_true_conics(clean):
    for i in ok_rigs(clean):
        K = np.asarray(clean.K[i])
        for v in range(V):
            for s in range(S):
                C = np_conic(np.asarray(clean.centres[i, v, s]), 1.0, K)
                m = np.c_[np.asarray(clean.points[i, v, s]), np.ones(N)]
                value = np.einsum("ni,ij,nj->n", m, C, m)
                grad = 2 * np.linalg.norm((m @ C)[:, :2], axis=-1)
                assert np.max(np.abs(value / grad)) < 1e-8  # pixels, first order
                # Rig.conics: the same conic, normalised and positive inside.
                np.testing.assert_allclose(np.asarray(clean.conics[i, v, s]), C, atol=1e-12)


def test_samples_equally_spaced_around_the_contour(clean):
    """Back-projected onto the contour circle, consecutive samples are 2π/N apart."""
    for i in ok_rigs(clean)[:8]:
        K = np.asarray(clean.K[i])
        for v in range(V):
            for s in range(S):
                X = np.asarray(clean.centres[i, v, s])
                d = rays(np.asarray(clean.points[i, v, s]), K)
                dist = np.linalg.norm(X)
                axis = X / dist
                centre = axis * (dist**2 - 1) / dist  # the contour circle's centre
                hits = d * ((centre @ axis) / (d @ axis))[:, None] - centre
                e1 = np.cross(axis, [0.0, 1.0, 0.0])
                e1 /= np.linalg.norm(e1)
                e2 = np.cross(axis, e1)
                angle = np.unwrap(np.arctan2(hits @ e2, hits @ e1))
                steps = np.abs(np.diff(angle))
                np.testing.assert_allclose(steps, 2 * np.pi / N, atol=1e-9)


def test_noise_has_the_requested_sigma(clean, noisy):
    idx = ok_rigs(clean)
    noise = (np.asarray(noisy.points) - np.asarray(clean.points))[idx].reshape(-1, 2)
    assert abs(noise.std(axis=0) / SIGMA - 1).max() < 0.02, noise.std(axis=0)
    assert np.abs(noise.mean(axis=0)).max() < 0.01
    assert abs(np.corrcoef(noise.T)[0, 1]) < 0.02
    # Same cameras and layouts: noise is the only difference.
    np.testing.assert_array_equal(np.asarray(noisy.K), np.asarray(clean.K))
    np.testing.assert_array_equal(np.asarray(noisy.centres), np.asarray(clean.centres))


def test_distortion_matches_opencv(clean, distorted):
    """Distorted samples = cv2.projectPoints with (k1, k2, 0, 0, 0) of the same contour points
    (recovered from the undistorted samples of the same key)."""
    np.testing.assert_array_equal(np.asarray(distorted.dist), [DIST] * N_RIGS)
    moved = 0.0
    for i in ok_rigs(clean):
        K = np.asarray(clean.K[i])
        undistorted = np.asarray(clean.points[i]).reshape(-1, 2)
        d = rays(undistorted, K)
        expected = helpers.project_cv(d, K, DIST)
        got = np.asarray(distorted.points[i]).reshape(-1, 2)
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
        moved = max(moved, np.abs(got - undistorted).max())
    assert moved > 1.0  # the distortion is not negligible, so the test can fail


# --- determinism -----------------------------------------------------------------------------


def test_deterministic_for_a_fixed_key(clean):
    again = _rigs(KEYS, 0.0, np.zeros(2))
    for name in ("points", "K", "centres", "conics", "ok"):
        np.testing.assert_array_equal(
            np.asarray(getattr(again, name)), np.asarray(getattr(clean, name)), err_msg=name
        )
    other = _rigs(jax.random.split(jax.random.PRNGKey(7), N_RIGS), 0.0, np.zeros(2))
    assert not np.any(np.asarray(other.K[:, 0, 0]) == np.asarray(clean.K[:, 0, 0]))
