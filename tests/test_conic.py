"""Conic algebra and the direct ellipse fit, against NumPy geometry, OpenCV, finite differences."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal import (
    conic_from_ellipse,
    ellipse_from_conic,
    fit_conic,
    intersect_line_conic,
    is_ellipse,
    normalize_conic,
    polar,
    pole,
    sampson_distance,
)

DTYPES = [np.float32, np.float64]

# Compiled once per module; every test feeds them the same shapes (B = 8 point sets of N = 40
# points, or of N_MAX = 64 slots with a mask), so each compiles once.
B, N, N_MAX = 8, 40, 64
_fit = jax.jit(fit_conic)
_fit_batch = jax.jit(jax.vmap(fit_conic))
_c_from_e = jax.jit(jax.vmap(conic_from_ellipse))
_e_from_c = jax.jit(jax.vmap(ellipse_from_conic))
# d conic / d points of B masked point sets, (B, 3, 3, N_MAX, 2)
_jacfwd_masked = jax.jit(jax.vmap(jax.jacfwd(fit_conic)))
_jacrev_masked = jax.jit(jax.vmap(jax.jacrev(fit_conic)))


# --- independent NumPy geometry ----------------------------------------------------------------


def ellipse_points(e, t):
    """Points of the ellipse (cx, cy, a, b, θ) at parameters t, by the parametric form."""
    cx, cy, a, b, th = e
    c, s = np.cos(th), np.sin(th)
    return np.stack(
        [cx + a * c * np.cos(t) - b * s * np.sin(t), cy + a * s * np.cos(t) + b * c * np.sin(t)],
        axis=-1,
    )


def ellipse_normals(e, t):
    """Unit inward normals of the ellipse at parameters t."""
    cx, cy, a, b, th = e
    c, s = np.cos(th), np.sin(th)
    tangent = np.stack(
        [-a * c * np.sin(t) - b * s * np.cos(t), -a * s * np.sin(t) + b * c * np.cos(t)], axis=-1
    )
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    # counter-clockwise parametrisation in (x, y): inward normal is the tangent turned +90°
    return np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)


def np_conic(e):
    """Conic of an ellipse as T⁻ᵀ diag(−1, −1, 1) T⁻¹, T the affine map of the unit circle.

    Frobenius norm 1, positive inside.
    """
    cx, cy, a, b, th = e
    c, s = np.cos(th), np.sin(th)
    T = np.array([[a * c, -b * s, cx], [a * s, b * c, cy], [0.0, 0.0, 1.0]])
    Ti = np.linalg.inv(T)
    C = Ti.T @ np.diag([-1.0, -1.0, 1.0]) @ Ti
    return C / np.linalg.norm(C)


def np_sampson(C, pts):
    m = np.concatenate([pts, np.ones_like(pts[:, :1])], axis=-1)
    cm = m @ C
    return np.sum(cm * m, -1) / (2 * np.linalg.norm(cm[:, :2], axis=-1))


def conic_distance(c1, c2, centre, scale):
    """Max entry difference of two conics in a frame where the ellipse has unit size.

    Both are moved by the similarity taking `centre` to 0 and `scale` pixels to 1, then
    normalised (Frobenius 1, sign by their inner product), so that all entries count.
    """
    S = np.array([[scale, 0, centre[0]], [0, scale, centre[1]], [0, 0, 1.0]])
    a, b = S.T @ np.asarray(c1, np.float64) @ S, S.T @ np.asarray(c2, np.float64) @ S
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    b = b * np.sign(np.sum(a * b))
    return np.max(np.abs(a - b))


def random_ellipses(rng, n, *, round_ok=False):
    cx = rng.uniform(100, 540, n)
    cy = rng.uniform(80, 400, n)
    a = rng.uniform(40, 120, n)
    b = a * rng.uniform(0.4 if not round_ok else 1.0, 0.95 if not round_ok else 1.0, n)
    th = rng.uniform(-np.pi / 2 + 0.05, np.pi / 2 - 0.05, n)
    return np.stack([cx, cy, a, b, th], axis=-1)


def angle_diff(t1, t2):
    """Difference of axis angles modulo π."""
    return np.abs((np.asarray(t1) - np.asarray(t2) + np.pi / 2) % np.pi - np.pi / 2)


# --- ellipse parameters <-> conic --------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_conic_from_ellipse_matches_numpy(dtype):
    rng = np.random.default_rng(0)
    ell = random_ellipses(rng, B)
    got = np.asarray(_c_from_e(jnp.asarray(ell, dtype)), np.float64)
    tol = 1e-12 if dtype == np.float64 else 1e-4
    for g, e in zip(got, ell, strict=True):
        np.testing.assert_allclose(np.linalg.norm(g), 1.0, atol=10 * tol)
        assert conic_distance(g, np_conic(e), e[:2], e[2]) < tol
        centre = np.array([e[0], e[1], 1.0])
        assert centre @ g @ centre > 0  # positive inside
        d = np_sampson(g, ellipse_points(e, np.linspace(0, 2 * np.pi, 50)))
        assert np.max(np.abs(d)) < (1e-9 if dtype == np.float64 else 2e-2)


@pytest.mark.parametrize("dtype", DTYPES)
def test_ellipse_round_trip(dtype):
    rng = np.random.default_rng(1)
    ell = random_ellipses(rng, B)
    back = np.asarray(_e_from_c(_c_from_e(jnp.asarray(ell, dtype))), np.float64)
    tol = 1e-9 if dtype == np.float64 else 2e-3
    np.testing.assert_allclose(back[:, :4], ell[:, :4], rtol=tol)
    assert np.all(angle_diff(back[:, 4], ell[:, 4]) < tol * 10)
    assert np.all(back[:, 4] > -np.pi / 2) and np.all(back[:, 4] <= np.pi / 2)
    # (a, b, θ) with a < b is the same ellipse as (b, a, θ + π/2): canonical a ≥ b on the way back
    swapped = ell[:, [0, 1, 3, 2, 4]].copy()
    back = np.asarray(_e_from_c(_c_from_e(jnp.asarray(swapped, dtype))), np.float64)
    np.testing.assert_allclose(back[:, 2:4], ell[:, 2:4], rtol=tol)
    assert np.all(angle_diff(back[:, 4], ell[:, 4] + np.pi / 2) < tol * 10)


_round_trip = lambda e: ellipse_from_conic(conic_from_ellipse(e))  # noqa: E731
_round_trip_jacrev = jax.jit(jax.vmap(jax.jacrev(_round_trip)))


def test_circle_round_trip_and_finite_gradient():
    rng = np.random.default_rng(20)
    circles = random_ellipses(rng, B, round_ok=True)
    circles[0] = [320.0, 240.0, 50.0, 50.0, 0.0]
    circles[1, 3] *= 1 - 1e-9  # and a nearly round one
    conics = _c_from_e(jnp.asarray(circles))
    back = np.asarray(_e_from_c(conics))
    np.testing.assert_allclose(back[:, :4], circles[:, :4], rtol=1e-9)
    assert back[0, 4] == 0.0  # θ is 0 for an exactly round conic
    j = np.asarray(_round_trip_jacrev(jnp.asarray(circles)))
    assert np.all(np.isfinite(j))
    # the centre moves with the centre, whatever happens to the undefined angle
    np.testing.assert_allclose(j[:, :2, :2], np.broadcast_to(np.eye(2), (B, 2, 2)), atol=1e-9)


_normalize = jax.jit(normalize_conic)


@pytest.mark.parametrize("dtype", DTYPES)
def test_normalize_conic(dtype):
    rng = np.random.default_rng(2)
    e = random_ellipses(rng, 1)[0]
    c = np_conic(e)
    for s in [1e-6, -1.0, -3e4, 7.0]:
        got = np.asarray(_normalize(jnp.asarray(s * c, dtype)), np.float64)
        np.testing.assert_allclose(
            got,
            c,
            rtol=1e-4 if dtype == np.float32 else 1e-12,
            atol=1e-6 if dtype == np.float32 else 1e-15,
        )


# --- the direct fit ----------------------------------------------------------------------------


def test_fit_conic_exact_on_noise_free_points():
    rng = np.random.default_rng(3)
    ell = random_ellipses(rng, B)
    spans = [2 * np.pi, 2 * np.pi, np.pi, np.pi / 3]  # full, full, half and a 60° arc
    pts = []
    for i, e in enumerate(ell):
        span = spans[i % len(spans)]
        t0 = rng.uniform(0, 2 * np.pi)
        pts.append(ellipse_points(e, t0 + np.linspace(0, span, N, endpoint=span < 2 * np.pi)))
    conics = np.asarray(_fit_batch(jnp.asarray(np.stack(pts))))
    for c, e, p in zip(conics, ell, pts, strict=True):
        truth = np_conic(e)
        assert np.max(np.abs(c - truth)) < 1e-12  # same normalisation and sign
        assert conic_distance(c, truth, e[:2], e[2]) < 1e-10
        np.testing.assert_array_less(np.abs(np_sampson(c, p)), 1e-9)


def test_fit_conic_exact_on_few_points():
    """5 points determine the ellipse; 6, 7 and 10 noise-free points give it exactly too."""
    rng = np.random.default_rng(4)
    ell = random_ellipses(rng, B)
    counts = [5, 5, 6, 6, 7, 7, 10, 10]
    pts = np.zeros((B, N_MAX, 2))
    mask = np.zeros((B, N_MAX), bool)
    for i, (e, n) in enumerate(zip(ell, counts, strict=True)):
        pts[i, :n] = ellipse_points(e, np.sort(rng.uniform(0, 2 * np.pi, n)))
        mask[i, :n] = True
    conics = np.asarray(_fit_batch(jnp.asarray(pts), jnp.asarray(mask)))
    for c, e in zip(conics, ell, strict=True):
        assert conic_distance(c, np_conic(e), e[:2], e[2]) < 1e-9


def _noisy_ragged(rng, counts, noise=0.3):
    ell = random_ellipses(rng, len(counts))
    pts = np.zeros((len(counts), N_MAX, 2))
    mask = np.zeros((len(counts), N_MAX), bool)
    for i, (e, n) in enumerate(zip(ell, counts, strict=True)):
        pts[i, :n] = ellipse_points(e, rng.uniform(0, 2 * np.pi, n)) + noise * rng.normal(
            size=(n, 2)
        )
        mask[i, :n] = True
    return ell, pts, mask


@pytest.mark.parametrize("padding", ["zeros", "far", "duplicate", "nan"])
def test_fit_conic_ragged_mask(padding):
    """Masked-out padding, whatever its values, changes neither the fit nor its gradient."""
    rng = np.random.default_rng(5)
    counts = [12, 20, 33, 64, 40, 25, 9, 50]
    ell, pts, mask = _noisy_ragged(rng, counts)
    clean = np.asarray(_fit_batch(jnp.asarray(pts), jnp.asarray(mask)))
    padded = pts.copy()
    if padding == "far":
        padded[~mask] = rng.normal(size=(int((~mask).sum()), 2)) * 1e4
    elif padding == "duplicate":
        padded[~mask] = pts[:, :1].repeat(N_MAX, 1)[~mask] + 17.0
    elif padding == "nan":
        padded[~mask] = np.nan
    got = np.asarray(_fit_batch(jnp.asarray(padded), jnp.asarray(mask)))
    assert np.all(np.isfinite(got)), f"{padding} padding leaks into the fit"
    np.testing.assert_allclose(got, clean, rtol=0, atol=1e-13)
    # the same as fitting the valid points alone, with no padding at all (row 4: 40 points)
    alone = np.asarray(_fit_batch(jnp.asarray(pts[:, :N]))[4])
    np.testing.assert_allclose(got[4], alone, atol=1e-12)
    # gradient with respect to the points: finite, and zero on the padding
    for jac in (_jacfwd_masked, _jacrev_masked):
        g = np.moveaxis(np.asarray(jac(jnp.asarray(padded), jnp.asarray(mask))), (1, 2), (-2, -1))
        assert np.all(np.isfinite(g)), f"{padding} padding makes the gradient non-finite"
        np.testing.assert_array_equal(g[~mask], 0.0)
        assert np.all(np.abs(g[mask]).sum(axis=(-3, -2, -1)) > 0)


def _rotated_rect_to_ellipse(rr):
    (cx, cy), (w, h), angle = rr
    return np.array([cx, cy, w / 2, h / 2, np.deg2rad(angle)])


def test_fit_conic_agrees_with_opencv_fit_ellipse_direct():
    rng = np.random.default_rng(6)
    ell = random_ellipses(rng, B)
    pts32 = np.stack(
        [
            ellipse_points(e, rng.uniform(0, 2 * np.pi, N)) + 0.5 * rng.normal(size=(N, 2))
            for e in ell
        ]
    ).astype(np.float32)  # OpenCV 5 wants float32 points; fit exactly the same numbers
    conics = np.asarray(_fit_batch(jnp.asarray(pts32.astype(np.float64))))
    params = np.asarray(_e_from_c(jnp.asarray(conics)))
    for c, p, e32, e in zip(conics, params, pts32, ell, strict=True):
        cv = _rotated_rect_to_ellipse(cv2.fitEllipseDirect(e32))
        np.testing.assert_allclose(p[:2], cv[:2], atol=1e-3)  # centres, pixels
        np.testing.assert_allclose(np.sort(p[2:4]), np.sort(cv[2:4]), atol=1e-3)  # semi-axes
        cv_conic = np_conic(cv)
        assert conic_distance(c, cv_conic, cv[:2], max(cv[2:4])) < 1e-5
        # the two curves lie within 1e-3 px of each other
        on_cv = ellipse_points(cv, np.linspace(0, 2 * np.pi, 90, endpoint=False))
        np.testing.assert_array_less(np.abs(np_sampson(c, on_cv)), 1e-3)
        # and the noise is real: the fit is not just the truth
        assert conic_distance(c, np_conic(e), e[:2], e[2]) > 1e-5


def test_fit_conic_similarity_invariance():
    rng = np.random.default_rng(7)
    e = random_ellipses(rng, 1)[0]
    pts = ellipse_points(e, rng.uniform(0, 2 * np.pi, N)) + 0.8 * rng.normal(size=(N, 2))
    cases, hs = [pts], []
    for _ in range(B - 1):
        s = 10.0 ** rng.uniform(-2, 2)
        ang = rng.uniform(-np.pi, np.pi)
        t = rng.uniform(-1e4, 1e4, 2)
        H = np.array(
            [
                [s * np.cos(ang), -s * np.sin(ang), t[0]],
                [s * np.sin(ang), s * np.cos(ang), t[1]],
                [0, 0, 1.0],
            ]
        )
        if len(hs) % 2:
            H = H @ np.diag([1.0, -1.0, 1.0])  # reflections too
        hs.append(H)
        cases.append(pts @ H[:2, :2].T + H[:2, 2])
    conics = np.asarray(_fit_batch(jnp.asarray(np.stack(cases))))
    base = conics[0]
    for H, c in zip(hs, conics[1:], strict=True):
        Hi = np.linalg.inv(H)
        want = Hi.T @ base @ Hi
        centre = H[:2, :2] @ e[:2] + H[:2, 2]
        assert conic_distance(c, want, centre, e[2] * abs(np.linalg.det(H)) ** 0.5) < 1e-9


def test_fit_conic_vmap_matches_single_fits():
    rng = np.random.default_rng(8)
    ell = random_ellipses(rng, B)
    pts = np.stack(
        [
            ellipse_points(e, rng.uniform(0, 2 * np.pi, N)) + 0.5 * rng.normal(size=(N, 2))
            for e in ell
        ]
    )
    batch = np.asarray(_fit_batch(jnp.asarray(pts)))
    for i in range(len(ell)):
        np.testing.assert_allclose(
            batch[i], np.asarray(_fit(jnp.asarray(pts[i]))), rtol=1e-12, atol=1e-15
        )


def test_fit_conic_float32_agrees_with_float64():
    rng = np.random.default_rng(9)
    ell = random_ellipses(rng, B)
    pts = np.stack(
        [
            ellipse_points(e, rng.uniform(0, 2 * np.pi, N)) + 0.5 * rng.normal(size=(N, 2))
            for e in ell
        ]
    )
    p32 = pts.astype(np.float32)
    e64 = np.asarray(_e_from_c(_fit_batch(jnp.asarray(p32.astype(np.float64)))))
    c32 = _fit_batch(jnp.asarray(p32))
    assert c32.dtype == jnp.float32
    e32 = np.asarray(_e_from_c(c32), np.float64)
    size = e64[:, 2:3]
    np.testing.assert_array_less(np.abs(e32[:, :4] - e64[:, :4]) / size, 1e-3)
    assert np.all(angle_diff(e32[:, 4], e64[:, 4]) < 1e-3)
    # and float64 is near the truth (0.5 px noise)
    np.testing.assert_array_less(np.abs(e64[:, :4] - ell[:, :4]) / size, 0.05)


@pytest.mark.parametrize("mode", ["jacfwd", "jacrev"])
def test_fit_conic_gradient_matches_finite_differences(mode):
    """d(normalised conic)/d(points) under jit(vmap(·)) = central differences (float64)."""
    rng = np.random.default_rng(10)
    counts = [20, 20, 12, 30, 20, 8, 25, 20]
    _, pts, mask = _noisy_ragged(rng, counts, noise=0.5)
    jac = _jacfwd_masked if mode == "jacfwd" else _jacrev_masked
    jac = np.asarray(jac(jnp.asarray(pts), jnp.asarray(mask)))
    assert jac.shape == (B, 3, 3, N_MAX, 2)
    h = 1e-3  # pixels: truncation error ~h², far below the rounding error of smaller steps
    bad = []
    for i, n in enumerate(counts):
        steps = np.zeros((2 * n, N_MAX, 2))
        steps.reshape(2 * n, -1)[:, : 2 * n] = h * np.eye(2 * n)
        masks = jnp.asarray(np.broadcast_to(mask[i], (B, N_MAX)))

        def batched(
            p, masks=masks, n=n
        ):  # perturbed point sets, through the (B, N_MAX) compiled fit
            p = np.concatenate([p, np.repeat(p[:1], -len(p) % B, axis=0)])
            out = [_fit_batch(jnp.asarray(p[k : k + B]), masks) for k in range(0, len(p), B)]
            return np.concatenate([np.asarray(o) for o in out]).reshape(len(p), 9)[: 2 * n]

        fd = ((batched(pts[i] + steps) - batched(pts[i] - steps)) / (2 * h)).T  # (9, 2n)
        j = jac[i].reshape(9, N_MAX * 2)
        np.testing.assert_array_equal(j[:, 2 * n :], 0.0)
        rel = np.linalg.norm(j[:, : 2 * n] - fd) / np.linalg.norm(fd)
        # entry by entry too: the 2 × 2 part is ~1e-5 of the norm and must be right as well
        rel_entry = np.linalg.norm(j[:, : 2 * n] - fd, axis=-1) / np.linalg.norm(fd, axis=-1)
        if rel > 1e-4 or np.any(rel_entry > 1e-4):
            bad.append((i, float(rel), float(rel_entry.max())))
    assert not bad, f"{mode}: (set, rel err, worst entry rel err) {bad}"


def test_fit_conic_jacfwd_equals_jacrev():
    rng = np.random.default_rng(11)
    _, pts, mask = _noisy_ragged(rng, [20, 33, 7, 64, 40, 12, 50, 25], noise=0.5)
    jf = np.asarray(_jacfwd_masked(jnp.asarray(pts), jnp.asarray(mask)))
    jr = np.asarray(_jacrev_masked(jnp.asarray(pts), jnp.asarray(mask)))
    err = np.abs(jf - jr).max(axis=(1, 2, 3, 4)) / np.abs(jf).max(axis=(1, 2, 3, 4))
    assert np.all(err < 1e-9), (
        f"point sets whose jacfwd and jacrev differ: {np.flatnonzero(err >= 1e-9)}"
    )


# --- lines, poles, polars ----------------------------------------------------------------------

_intersect = jax.jit(jax.vmap(intersect_line_conic, in_axes=(0, None)))
_polar = jax.jit(jax.vmap(polar, in_axes=(None, 0)))
_pole = jax.jit(jax.vmap(pole, in_axes=(None, 0)))
_sampson = jax.jit(sampson_distance)


def _line_through(p, d):
    return np.cross(np.append(p, 1.0), np.append(p + d, 1.0))


@pytest.mark.parametrize("dtype", DTYPES)
def test_intersect_line_conic_real(dtype):
    rng = np.random.default_rng(11)
    e = random_ellipses(rng, 1)[0]
    C = np_conic(e)
    lines = []
    for _ in range(16):  # through an interior point, in any direction
        inner = e[:2] + rng.uniform(-0.5, 0.5, 2) * e[3]
        ang = rng.uniform(0, np.pi)
        lines.append(_line_through(inner, np.array([np.cos(ang), np.sin(ang)])))
    lines = np.stack(lines)
    lines /= np.linalg.norm(lines, axis=-1, keepdims=True)
    re, im, is_real = (
        np.asarray(x, np.float64)
        for x in _intersect(jnp.asarray(lines, dtype), jnp.asarray(C, dtype))
    )
    assert np.all(is_real)
    np.testing.assert_array_equal(im, 0.0)
    tol = 1e-12 if dtype == np.float64 else 1e-5
    for line, pts in zip(lines, re, strict=True):
        norms = np.linalg.norm(pts, axis=-1)
        np.testing.assert_array_less(np.abs(pts @ line) / norms, tol)
        xy = pts[:, :2] / pts[:, 2:]
        np.testing.assert_array_less(
            np.abs(np_sampson(C, xy)), 1e-8 if dtype == np.float64 else 0.05
        )
        assert np.linalg.norm(xy[0] - xy[1]) > 1.0  # two distinct points


@pytest.mark.parametrize("dtype", DTYPES)
def test_intersect_line_conic_complex(dtype):
    rng = np.random.default_rng(12)
    e = random_ellipses(rng, 1)[0]
    C = np_conic(e)
    lines = []
    for _ in range(16):  # lines that miss the ellipse: farther than a from its centre
        ang = rng.uniform(0, 2 * np.pi)
        normal = np.array([np.cos(ang), np.sin(ang)])
        foot = e[:2] + rng.uniform(1.2, 5.0) * e[2] * normal
        lines.append(_line_through(foot, np.array([-normal[1], normal[0]])))
    lines = np.stack(lines)
    lines /= np.linalg.norm(lines, axis=-1, keepdims=True)
    re, im, is_real = (
        np.asarray(x, np.float64)
        for x in _intersect(jnp.asarray(lines, dtype), jnp.asarray(C, dtype))
    )
    assert not np.any(is_real)
    pts = re + 1j * im
    tol = 1e-12 if dtype == np.float64 else 1e-5
    norms = np.linalg.norm(pts, axis=-1)
    for line, p, nrm in zip(lines, pts, norms, strict=True):
        np.testing.assert_array_less(np.abs(p @ line) / nrm, tol)
        on_conic = np.einsum("ni,ij,nj->n", p, C, p)  # bilinear, not Hermitian
        np.testing.assert_array_less(np.abs(on_conic) / nrm**2, tol * 10)
        assert np.linalg.norm(p.imag) > 1e-3 * np.linalg.norm(p.real)  # truly complex
        np.testing.assert_allclose(p[1], np.conj(p[0]), atol=tol * nrm[0])  # a conjugate pair


@pytest.mark.parametrize("dtype", DTYPES)
def test_line_at_infinity_meets_a_circle_at_the_circular_points(dtype):
    rng = np.random.default_rng(13)
    circles = random_ellipses(rng, 4, round_ok=True)
    inf = jnp.asarray(np.tile([0.0, 0.0, 1.0], (16, 1)), dtype)  # the batch size used above
    for e in circles:
        re, im, is_real = _intersect(inf, jnp.asarray(np_conic(e), dtype))
        assert not np.any(np.asarray(is_real))
        pts = np.asarray(re, np.float64)[0] + 1j * np.asarray(im, np.float64)[0]
        tol = 1e-12 if dtype == np.float64 else 1e-5
        np.testing.assert_array_less(np.abs(pts[:, 2]), tol * np.abs(pts[:, 0]))
        ratio = pts[:, 1] / pts[:, 0]  # ±i
        np.testing.assert_allclose(np.sort_complex(ratio), [-1j, 1j], atol=tol)


def test_pole_polar_duality_and_tangents():
    rng = np.random.default_rng(14)
    e = random_ellipses(rng, 1)[0]
    C = jnp.asarray(np_conic(e))
    pts = np.concatenate([rng.uniform(0, 640, (8, 2)), np.ones((8, 1))], axis=-1)
    pts = np.concatenate([pts, [[1.0, 0.5, 0.0]]])  # a point at infinity too
    lines = np.asarray(_polar(C, jnp.asarray(pts)))
    back = np.asarray(_pole(C, jnp.asarray(lines)))
    cross = (
        np.cross(back, pts)
        / (np.linalg.norm(back, axis=-1) * np.linalg.norm(pts, axis=-1))[:, None]
    )
    np.testing.assert_array_less(np.abs(cross), 1e-12)  # the pole of the polar is the point
    # polar of a point on the ellipse is its tangent; its pole is the point of tangency
    t = rng.uniform(0, 2 * np.pi, 6)
    on = ellipse_points(e, t)
    tangents = np.asarray(_polar(C, jnp.asarray(np.c_[on, np.ones(6)])))
    direction = np.stack([-tangents[:, 1], tangents[:, 0]], -1)
    deriv = ellipse_points(e, t + 1e-6) - ellipse_points(e, t - 1e-6)
    cross2 = direction[:, 0] * deriv[:, 1] - direction[:, 1] * deriv[:, 0]
    sin = cross2 / (np.linalg.norm(direction, axis=-1) * np.linalg.norm(deriv, axis=-1))
    np.testing.assert_array_less(np.abs(sin), 1e-7)
    np.testing.assert_array_less(
        np.abs(np.sum(tangents * np.c_[on, np.ones(6)], -1)) / np.linalg.norm(tangents, axis=-1),
        1e-10,
    )
    # the pole of the line at infinity is the centre
    c = np.asarray(_pole(C, jnp.array([[0.0, 0.0, 1.0]])))[0]
    np.testing.assert_allclose(c[:2] / c[2], e[:2], rtol=1e-12)


# --- distances and classification --------------------------------------------------------------


def test_sampson_distance_vs_exact_distance():
    rng = np.random.default_rng(15)
    e = np.array([300.0, 220.0, 110.0, 60.0, 0.35])  # min radius of curvature b²/a = 33 px
    t = rng.uniform(0, 2 * np.pi, 40)
    d = rng.uniform(-1.5, 1.5, 40)
    pts = ellipse_points(e, t) + d[:, None] * ellipse_normals(e, t)  # inward is +
    # exact distance by dense sampling of the ellipse, then a local refinement
    ts = np.linspace(0, 2 * np.pi, 200_001)
    dense = ellipse_points(e, ts)
    exact = np.empty(len(pts))
    for i, p in enumerate(pts):
        j = np.argmin(np.sum((dense - p) ** 2, -1))
        fine = ellipse_points(e, ts[j] + np.linspace(-1e-4, 1e-4, 2001))
        exact[i] = np.sqrt(np.min(np.sum((fine - p) ** 2, -1)))
    m = np.c_[pts, np.ones(len(pts))]
    inside = np.einsum("ni,ij,nj->n", m, np_conic(e), m) > 0
    exact = np.where(inside, exact, -exact)
    np.testing.assert_allclose(exact, d, atol=1e-6)  # the construction is what it says
    got = np.asarray(_sampson(jnp.asarray(np_conic(e)), jnp.asarray(pts)))
    # first order: the error is second order in d over the radius of curvature
    np.testing.assert_array_less(np.abs(got - exact), 0.05 * np.abs(exact) + 1e-9)
    assert np.all(np.sign(got) == np.sign(exact))
    # on the ellipse itself it is zero
    on = np.asarray(_sampson(jnp.asarray(np_conic(e)), jnp.asarray(ellipse_points(e, t))))
    np.testing.assert_array_less(np.abs(on), 1e-9)


_is_ellipse = jax.jit(jax.vmap(is_ellipse))


@pytest.mark.parametrize("dtype", DTYPES)
def test_is_ellipse(dtype):
    ell = np_conic(np.array([300.0, 200.0, 80.0, 40.0, 0.3]))
    cases = {
        "ellipse": (ell, True),
        "ellipse_negated": (-ell, True),
        "ellipse_tiny_scale": (1e-12 * ell, True),
        "circle": (np.diag([1.0, 1.0, -1.0]), True),
        "hyperbola": (np.diag([1.0, -1.0, -1.0]), False),
        "imaginary_ellipse": (np.diag([1.0, 1.0, 1.0]), False),  # x² + y² + 1 = 0
        "point_ellipse": (np.diag([1.0, 1.0, 0.0]), False),  # x² + y² = 0
        "line_pair": (np.diag([1.0, -1.0, 0.0]), False),  # x² − y² = 0
        "double_line": (np.diag([1.0, 0.0, 0.0]), False),  # x² = 0
        "parabola": (np.array([[1.0, 0, 0], [0, 0, -0.5], [0, -0.5, 0]]), False),  # y = x²
        "nan": (np.full((3, 3), np.nan), False),
    }
    if dtype == np.float32:
        cases.pop("ellipse_tiny_scale")
    conics = jnp.asarray(np.stack([c for c, _ in cases.values()]), dtype)
    got = np.asarray(_is_ellipse(conics))
    want = np.array([w for _, w in cases.values()])
    wrong = [name for name, g, w in zip(cases, got, want, strict=True) if g != w]
    assert not wrong, wrong
