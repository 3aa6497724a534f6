"""Refinement to the Cramér–Rao bound (`refine=True`, `distortion=True`, `K=...`), `crlb`, the
reported covariance, and derivatives through the refinement.

Ground truth from `tests/helpers.py` (contours projected by `cv2.projectPoints`), never from
`jaxcal.synth`. Compiling a refinement configuration costs 10–60 s on two cores, so each
configuration runs once, as one `calibrate_batch` over every noise draw (the noise-free rig and
the finite-difference probes ride in the same batch), and several tests share its output.
"""

import functools
import warnings
from typing import NamedTuple

import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal import Status, calibrate, calibrate_batch, calibrate_rig

N = 200  # contour points per sphere image
NAMES = ("fx", "fy", "u0", "v0")
INDEX = {"fx": (0, 0), "fy": (1, 1), "skew": (0, 1), "u0": (0, 2), "v0": (1, 2)}

# The refinement rig: the paper's K with skew, 3 views × 3 spheres, σ = 0.5 px.
K_RIG = np.array([[680.0, 0.7, 320.0], [0.0, 650.0, 240.0], [0.0, 0.0, 1.0]])
SIGMA = 0.5
DRAWS = 512
LAYOUT_SEED = 3
FD_STEP = 1e-5  # pixels
N_DIRECTIONS = 3

# The distortion rig: zero skew, k1 = −0.25, k2 = 0.08, σ = 0.3 px.
K_DIST = np.array([[680.0, 0.0, 320.0], [0.0, 650.0, 240.0], [0.0, 0.0, 1.0]])
DIST = (-0.25, 0.08)
SIGMA_DIST = 0.3
DRAWS_DIST = 40
DRAWS_FREE = 6

crlb = jax.jit(
    jaxcal.crlb,
    static_argnames=("n_points", "distortion", "constraints", "principal_point", "K_known"),
)
"""`jaxcal.crlb`, jitted: eagerly it dispatches op by op (≈ 10–20 s a call on two cores)."""


def numpy_tree(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def k_entry(K, name):
    i, j = INDEX[name]
    return np.asarray(K)[..., i, j]


# --- data and runs (built once per module) ----------------------------------------------------


class RigRuns(NamedTuple):
    centres: np.ndarray
    clean: np.ndarray
    """(V, S, N, 2) noise-free contours."""
    z: np.ndarray
    """(DRAWS, V, S, N, 2) standard normal noise; draw i is clean + SIGMA z[i]."""
    directions: np.ndarray
    """(N_DIRECTIONS, V, S, N, 2) random probe directions for d(K)/d(points)."""
    refined: jaxcal.Calibration
    """calibrate_batch(refine=True) of [clean, draws..., probes...], as numpy."""
    linear: jaxcal.Calibration
    """calibrate_batch() of the same batch."""
    bound: jaxcal.CramerRao


def probes(base, tangents, h):
    """Rows base ± h t for every tangent t (central differences)."""
    return np.concatenate([np.stack([base + h * t, base - h * t]) for t in tangents])


def build_rig_runs() -> RigRuns:
    rng = np.random.default_rng(LAYOUT_SEED)
    centres = helpers.random_layout(rng, K_RIG, 3, 3)
    clean = helpers.rig_points(rng, K_RIG, centres, N)
    noise_rng = np.random.default_rng(LAYOUT_SEED + 1000)
    z = noise_rng.normal(size=(DRAWS,) + clean.shape)
    directions = noise_rng.normal(size=(N_DIRECTIONS,) + clean.shape)
    tangents = np.concatenate([z[:1], directions])  # σ-direction first
    batch = np.concatenate(
        [clean[None], clean[None] + SIGMA * z, probes(clean + SIGMA * z[0], tangents, FD_STEP)]
    )
    refined = numpy_tree(calibrate_batch(batch, refine=True))
    linear = numpy_tree(calibrate_batch(batch))
    bound = numpy_tree(crlb(jnp.asarray(K_RIG), jnp.asarray(centres), noise_px=SIGMA))
    return RigRuns(centres, clean, z, directions, refined, linear, bound)


@pytest.fixture(scope="module")
def rig() -> RigRuns:
    return build_rig_runs()


DRAW_ROWS = slice(1, 1 + DRAWS)
"""The noisy draws' rows of a RigRuns batch (row 0 is noise-free, the probes follow)."""


def errors(cal, name):
    return k_entry(cal.K[DRAW_ROWS], name) - k_entry(K_RIG, name)


def rmse(e):
    return float(np.sqrt(np.mean(e**2)))


class DistRuns(NamedTuple):
    centres: np.ndarray
    points: np.ndarray
    """(1 + DRAWS_DIST, V, S, N, 2): row 0 noise-free, then the noisy draws."""
    known: jaxcal.Calibration
    """calibrate_batch(refine=True, distortion=True, K=K_DIST), as numpy."""
    bound_known: jaxcal.CramerRao
    bound_free: jaxcal.CramerRao


def build_dist_runs() -> DistRuns:
    rng = np.random.default_rng(11)
    centres = helpers.random_layout(rng, K_DIST, 3, 3)
    clean = helpers.rig_points(rng, K_DIST, centres, N, dist=DIST)
    z = np.random.default_rng(12).normal(size=(DRAWS_DIST,) + clean.shape)
    points = np.concatenate([clean[None], clean[None] + SIGMA_DIST * z])
    known = numpy_tree(calibrate_batch(points, refine=True, distortion=True, K=K_DIST))
    K, c, d = jnp.asarray(K_DIST), jnp.asarray(centres), jnp.asarray(DIST)
    bound_known = numpy_tree(crlb(K, c, noise_px=SIGMA_DIST, dist=d, distortion=True, K_known=True))
    bound_free = numpy_tree(crlb(K, c, noise_px=SIGMA_DIST, dist=d, distortion=True))
    return DistRuns(centres, points, known, bound_known, bound_free)


@pytest.fixture(scope="module")
def dist_rig() -> DistRuns:
    return build_dist_runs()


def run_free(points):
    """Eager calibrate(refine=True, distortion=True) with K free on each rig (one compile),
    with the warnings each call raised."""
    out = []
    for p in points:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            cal = calibrate(p, refine=True, distortion=True)
        out.append((cal, [w for w in caught]))
    return out


@pytest.fixture(scope="module")
def free_runs(dist_rig):
    return run_free(dist_rig.points[1 : 1 + DRAWS_FREE])


# --- efficiency and coverage without distortion ---------------------------------------------


def test_statuses_ok(rig):
    assert np.all(rig.refined.status == Status.OK)
    assert np.all(rig.linear.status == Status.OK)


@pytest.mark.parametrize("name", NAMES)
def test_refinement_reaches_the_crlb(rig, name):
    """RMSE ≤ 1.15 × the Cramér–Rao σ and |bias| ≤ 0.25 σ over 512 draws."""
    e = errors(rig.refined, name)
    bound = float(rig.bound.std[name])
    assert rmse(e) <= 1.15 * bound, (rmse(e) / bound, bound)
    assert abs(np.mean(e)) <= 0.25 * bound, (np.mean(e) / bound, bound)


@pytest.mark.parametrize("name", NAMES)
def test_linear_is_worse_than_refined(rig, name):
    refined, linear = rmse(errors(rig.refined, name)), rmse(errors(rig.linear, name))
    bound = float(rig.bound.std[name])
    assert linear > refined, (linear / bound, refined / bound)


@pytest.mark.parametrize("name", NAMES)
def test_reported_std_covers_monte_carlo(rig, name):
    """The reported σ (median over draws) is within 25 % of the Monte-Carlo σ."""
    reported = np.median(rig.refined.std[name][DRAW_ROWS])
    spread = np.std(errors(rig.refined, name))
    assert abs(reported / spread - 1) <= 0.25, reported / spread


def test_refinement_keeps_an_exact_start(rig):
    """Noise-free contours: the linear start is exact and refinement must not spoil it."""
    K = rig.refined.K[0]
    for name in ("fx", "fy", "u0", "v0"):
        assert abs(k_entry(K, name) / k_entry(K_RIG, name) - 1) <= 1e-9, name
    assert abs(K[0, 1] - K_RIG[0, 1]) <= 1e-9 * K_RIG[0, 0]
    np.testing.assert_array_equal(K[2], [0.0, 0.0, 1.0])
    assert K[1, 0] == 0.0
    np.testing.assert_allclose(rig.refined.centres[0], rig.centres, rtol=1e-9)
    assert rig.refined.rms_px[0] < 1e-8


def test_covariance_fields(rig):
    cal = rig.refined
    assert cal.parameter_names == ("fx", "fy", "skew", "u0", "v0")
    assert set(cal.std) == set(cal.parameter_names)
    cov = cal.cov[DRAW_ROWS]
    assert cov.shape == (DRAWS, 5, 5)
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), rtol=1e-12, atol=0)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    for i, name in enumerate(cal.parameter_names):
        np.testing.assert_array_equal(cal.std[name], np.sqrt(cal.cov[:, i, i]))
    # The noise-free rig: σ̂ = 0, so the covariance vanishes (and stays finite).
    assert np.all(np.isfinite(cal.cov[0])) and np.max(np.abs(cal.cov[0])) < 1e-12
    # The bound is in the same order.
    assert rig.bound.names == ("fx", "fy", "skew", "u0", "v0")
    np.testing.assert_allclose(rig.bound.cov, rig.bound.cov.T, rtol=1e-12)
    assert np.all(np.linalg.eigvalsh(rig.bound.cov) > 0)


def _names_and_cov_shape(**options):
    """Parameter names and cov shape of a refined Calibration, by tracing only (no compile)."""
    points = jax.ShapeDtypeStruct((3, 3, N, 2), jnp.float64)
    mask = jax.ShapeDtypeStruct((3, 3, N), jnp.bool_)
    extra = {}
    if options.pop("known_K", False):
        extra["K"] = jnp.asarray(K_DIST)
    if options.pop("known_pp", False):
        extra["principal_point"] = jnp.array([320.0, 240.0])
    fn = functools.partial(calibrate_rig, refine=True, **options, **extra)
    cal = jax.eval_shape(fn, points, mask)
    return cal.parameter_names, tuple(cal.cov.shape)


@pytest.mark.parametrize(
    "options, names",
    [
        (dict(), ("fx", "fy", "skew", "u0", "v0")),
        (dict(constraints=("zero_skew",)), ("fx", "fy", "u0", "v0")),
        (dict(constraints=("unit_aspect",)), ("fx", "fy", "u0", "v0")),
        (dict(known_pp=True), ("fx", "fy", "skew")),
        (dict(distortion=True), ("fx", "fy", "skew", "u0", "v0", "k1", "k2")),
        (dict(known_K=True, distortion=True), ("k1", "k2")),
        (dict(known_K=True), ()),
    ],
)
def test_estimated_parameter_names(options, names):
    got, shape = _names_and_cov_shape(**options)
    assert got == names
    assert shape == (len(names), len(names))


def test_no_std_without_refinement(rig):
    assert rig.linear.std == {} and rig.linear.parameter_names == ()
    assert rig.linear.cov.shape[1:] == (0, 0)


# --- derivatives through the refinement -----------------------------------------------------


@pytest.fixture(scope="module")
def gradient(rig):
    """Reverse-mode derivative of K through calibrate_rig(refine=True) (implicit
    differentiation through optimistix) w.r.t. (σ, a_1, …, a_3) at (SIGMA, 0, …, 0), for
    points = clean + σ z_0 + Σ a_k u_k: the σ-sensitivity of a noise study and the
    directional derivatives of K along the probe directions."""
    clean, z0, U = (jnp.asarray(a) for a in (rig.clean, rig.z[0], rig.directions))
    mask = jnp.ones(clean.shape[:-1], bool)

    def K_of(w):
        points = clean + w[0] * z0 + jnp.tensordot(w[1:], U, axes=1)
        return calibrate_rig(points, mask, refine=True).K[:2]

    w = jnp.zeros(1 + N_DIRECTIONS).at[0].set(SIGMA)
    return np.asarray(jax.jit(jax.jacrev(K_of))(w))  # (2, 3, 1 + N_DIRECTIONS)


def finite_differences(rig):
    """(1 + N_DIRECTIONS, 3, 3) central differences of K from the probe rows of the batch."""
    K = rig.refined.K[1 + DRAWS :]
    assert np.all(rig.refined.status[1 + DRAWS :] == Status.OK)
    return (K[0::2] - K[1::2]) / (2 * FD_STEP)


def test_gradient_along_random_directions(rig, gradient):
    fd = finite_differences(rig)
    for k in range(1, 1 + N_DIRECTIONS):
        analytic = gradient[..., k]
        numeric = fd[k, :2]
        scale = np.max(np.abs(analytic))
        assert scale > 1e-3
        assert np.max(np.abs(analytic - numeric)) <= 1e-4 * scale, (analytic, numeric)
    np.testing.assert_array_equal(gradient[1, 0], 0.0)  # K[1, 0] is not a parameter


def test_noise_sensitivity_gradient(rig, gradient):
    """d(fx − fx_true)/dσ for points = clean + σ z (fixed z): reverse mode vs finite
    differences in σ, every entry of K."""
    analytic = gradient[..., 0]
    numeric = finite_differences(rig)[0, :2]
    np.testing.assert_allclose(analytic[0, 0], numeric[0, 0], rtol=1e-4)
    assert np.max(np.abs(analytic - numeric)) <= 1e-4 * np.max(np.abs(analytic))


# --- the Cramér–Rao bound --------------------------------------------------------------------


def numpy_fisher_sigma(K, centres, n_points, dist=None, K_known=False):
    """σ of the camera parameters for unit pixel noise, from the point-normal Fisher
    information JᵀJ, J the Jacobian (central finite differences) of the first-order distance
    of exact contour points (OpenCV projection) to the sphere image predicted by the parameters
    (fx, fy, skew, u0, v0, [k1, k2,] every sphere centre): at the truth ∂d/∂θ = (∂g/∂θ)/|∇g|,
    g the point's conic value, ∇ the pixel gradient. NumPy and OpenCV only."""
    import cv2

    dist = None if dist is None else np.asarray(dist, np.float64)
    n_views, n_spheres = centres.shape[:2]
    pix = [
        helpers.project_cv(helpers.contour_circle(c, 1.0, n_points, 0.37), K,
                           (0.0, 0.0) if dist is None else dist)
        for c in centres.reshape(-1, 3)
    ]
    n_cam = (0 if K_known else 5) + (0 if dist is None else 2)
    theta0 = []
    if not K_known:
        theta0 += [K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]]
    if dist is not None:
        theta0 += list(dist)
    theta0 = np.array(theta0 + list(centres.reshape(-1)))

    def unpack(theta):
        Kt, i = K.copy(), 0
        if not K_known:
            Kt = np.array([[theta[0], theta[2], theta[3]], [0, theta[1], theta[4]], [0, 0, 1]])
            i = 5
        d = None if dist is None else theta[i : i + 2]
        return Kt, d, theta[n_cam:].reshape(-1, 3)

    def undistorted(p, Kt, d):
        """Undistorted normalised coordinates of pixels p (skew-aware, OpenCV when distorted)."""
        y = (p[:, 1] - Kt[1, 2]) / Kt[1, 1]
        x = (p[:, 0] - Kt[0, 2] - Kt[0, 1] * y) / Kt[0, 0]
        xd = np.stack([x, y], axis=1)
        if d is None or not np.any(d):
            return xd
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 300, 1e-17)
        return cv2.undistortPoints(xd.reshape(-1, 1, 2), np.eye(3), np.array([d[0], d[1], 0, 0, 0]),
                                   R=np.eye(3), P=np.eye(3), criteria=crit).reshape(-1, 2)

    def g_values(theta, p_list):
        Kt, d, qs = unpack(theta)
        out = []
        for p, q in zip(p_list, qs, strict=True):
            Q = np.outer(q, q) - (q @ q - 1) * np.eye(3)
            xu = np.concatenate([undistorted(p, Kt, d), np.ones((len(p), 1))], axis=1)
            out.append(np.einsum("ni,ij,nj->n", xu, Q, xu))
        return np.concatenate(out)

    # |∇_pixel g| at the truth, by central differences in the pixel coordinates.
    hp = 1e-4
    grad = []
    for axis in range(2):
        e = np.zeros(2)
        e[axis] = hp
        plus = g_values(theta0, [p + e for p in pix])
        minus = g_values(theta0, [p - e for p in pix])
        grad.append((plus - minus) / (2 * hp))
    gnorm = np.hypot(*grad)
    # ∂g/∂θ by central differences with relative steps.
    J = np.zeros((gnorm.size, theta0.size))
    for j in range(theta0.size):
        h = 1e-6 * max(abs(theta0[j]), 1e-2)
        e = np.zeros_like(theta0)
        e[j] = h
        J[:, j] = (g_values(theta0 + e, pix) - g_values(theta0 - e, pix)) / (2 * h)
    J /= gnorm[:, None]
    cov = np.linalg.inv(J.T @ J)
    return np.sqrt(np.diag(cov)[:n_cam])


def test_crlb_matches_numpy_fisher_information():
    rng = np.random.default_rng(21)
    K = helpers.PAPER_K
    centres = helpers.random_layout(rng, K, 2, 3)
    expected = numpy_fisher_sigma(K, centres, 60)
    bound = crlb(jnp.asarray(K), jnp.asarray(centres), n_points=60, noise_px=1.0)
    assert bound.names == ("fx", "fy", "skew", "u0", "v0")
    got = np.array([float(bound.std[n]) for n in bound.names])
    np.testing.assert_allclose(got, expected, rtol=1e-4)
    # σ scales with the pixel noise.
    half = crlb(jnp.asarray(K), jnp.asarray(centres), n_points=60, noise_px=0.5)
    np.testing.assert_allclose(np.asarray(half.cov), np.asarray(bound.cov) / 4, rtol=1e-12)


def test_crlb_with_distortion_and_known_K_matches_numpy():
    rng = np.random.default_rng(22)
    centres = helpers.random_layout(rng, K_DIST, 2, 3)
    expected = numpy_fisher_sigma(K_DIST, centres, 60, dist=DIST, K_known=True)
    bound = crlb(jnp.asarray(K_DIST), jnp.asarray(centres), n_points=60, noise_px=1.0,
                 dist=jnp.asarray(DIST), distortion=True, K_known=True)
    assert bound.names == ("k1", "k2")
    got = np.array([float(bound.std[n]) for n in bound.names])
    np.testing.assert_allclose(got, expected, rtol=1e-4)


def test_crlb_below_linear_rmse(rig):
    assert float(rig.bound.std["fx"]) < rmse(errors(rig.linear, "fx"))


# --- distortion ------------------------------------------------------------------------------


def test_distortion_known_K_statuses(dist_rig):
    assert np.all(dist_rig.known.status == Status.OK)
    assert np.all(dist_rig.known.K == K_DIST)  # held fixed


def test_distortion_known_K_efficiency(dist_rig):
    """RMSE of k1 ≤ 1.25 × its Cramér–Rao σ (K known), over 40 draws at σ = 0.3 px."""
    e = dist_rig.known.dist[1:, 0] - DIST[0]
    bound = float(dist_rig.bound_known.std["k1"])
    assert rmse(e) <= 1.25 * bound, (rmse(e) / bound, bound)


def test_distortion_known_K_noise_free(dist_rig):
    np.testing.assert_allclose(dist_rig.known.dist[0], DIST, rtol=0, atol=1e-8)
    np.testing.assert_allclose(dist_rig.known.centres[0], dist_rig.centres, rtol=1e-8)


def test_distortion_known_K_covariance_fields(dist_rig):
    cal = dist_rig.known
    assert cal.parameter_names == ("k1", "k2")
    assert dist_rig.bound_known.names == ("k1", "k2")
    cov = cal.cov[1:]
    assert cov.shape == (DRAWS_DIST, 2, 2)
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), rtol=1e-12, atol=0)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    for i, name in enumerate(cal.parameter_names):
        np.testing.assert_array_equal(cal.std[name], np.sqrt(cal.cov[:, i, i]))


def test_distortion_free_K_undetermined(free_runs):
    for cal, _ in free_runs:
        assert cal.status == Status.UNDETERMINED


def test_distortion_free_K_values_finite(free_runs):
    for cal, _ in free_runs:
        for value in (cal.K, cal.dist, cal.centres, cal.rms_px, cal.cov, *cal.std.values()):
            assert np.all(np.isfinite(np.asarray(value)))
        assert cal.parameter_names == ("fx", "fy", "skew", "u0", "v0", "k1", "k2")


def test_distortion_free_K_reports_honest_std(dist_rig, free_runs):
    """The reported σ(fx) is at least half the Cramér–Rao σ(fx) (distortion estimated with K
    free): the refinement must not claim a focal length the data do not determine."""
    bound = float(dist_rig.bound_free.std["fx"])
    reported = np.array([float(cal.std["fx"]) for cal, _ in free_runs])
    fx = np.array([float(cal.K[0, 0]) for cal, _ in free_runs])
    assert np.all(reported >= 0.5 * bound), dict(bound=bound, reported=reported, fx=fx)


def test_distortion_free_K_noise_free(dist_rig):
    """Noise-free contours determine everything, distortion and K free: the focal profile's
    best point starts the refinement close enough to converge to the truth."""
    cal = calibrate(dist_rig.points[0], refine=True, distortion=True)
    assert cal.status == Status.OK
    # The valley is flat: LM's tolerance (1e-7 focal units) leaves ~1e-9 relative.
    np.testing.assert_allclose(cal.K, K_DIST, rtol=0, atol=1e-5)
    np.testing.assert_allclose(cal.dist, DIST, rtol=0, atol=1e-8)


def test_distortion_free_K_warns(free_runs, dist_rig):
    for _, caught in free_runs:
        messages = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
        assert any("fx" in m and "known K" in m for m in messages), messages
    with pytest.warns(UserWarning, match=r"UNDETERMINED.*fx.*known K"):
        cal = calibrate(dist_rig.points[1], refine=True, distortion=True)
    assert cal.status == Status.UNDETERMINED


# --- the ellipse-statistics residual's hand-written derivative --------------------------------


def _statistics_image(dtype):
    """A noisy sphere image (skewed K, cv2 projection) with its geometric fit, the camera, and a
    centre off the fitted one (non-zero residuals), in `dtype`."""
    from jaxcal.geometry.ellipse import fit_ellipse_geometric

    rng = np.random.default_rng(11)
    K = helpers.random_K(rng)
    centre = np.array([0.9, -0.6, 8.0])
    points = helpers.project_cv(helpers.contour_circle(centre, 1.0, 120), K)
    points = points + 0.4 * rng.standard_normal(points.shape)
    fit = fit_ellipse_geometric(jnp.asarray(points, dtype))
    q = jnp.asarray(centre * 1.03 + np.array([0.05, -0.04, 0.2]), dtype)
    return q, jnp.asarray(K, dtype), fit


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_statistics_jacobian_matches_jacfwd_jacrev_and_differences(dtype):
    """`statistics_jacobian` (by q and fx, skew, u0, fy, v0) equals `jacfwd` of the residual's
    formula without the custom derivative, `jacfwd` / `jacrev` through the custom derivative
    (under `jit` and `vmap`) agree with it, and central finite differences agree to their own
    truncation error."""
    from jaxcal.refine.refine import (
        _K_ENTRIES,
        _statistics_residuals,
        statistics_jacobian,
        statistics_residuals,
    )

    q, K, fit = _statistics_image(dtype)
    rows, cols = (np.array(x) for x in zip(*_K_ENTRIES, strict=True))
    jac_q, jac_k = jax.jit(statistics_jacobian)(q, K, fit)
    ref_q, ref_K = jax.jacfwd(_statistics_residuals, argnums=(0, 1))(q, K, fit)
    ref_k = ref_K[:, rows, cols]
    tol = 1e-10 if dtype == jnp.float64 else 1e-4
    for got, want in ((jac_q, ref_q), (jac_k, ref_k)):
        assert got.dtype == dtype
        np.testing.assert_allclose(got, want, rtol=tol, atol=tol * float(jnp.abs(want).max()))
    # The residual's unused entries of K have zero derivative (K is upper triangular).
    assert float(jnp.abs(ref_K[:, 2, :]).max()) == 0.0 and float(jnp.abs(ref_K[:, 1, 0]).max()) == 0

    for transform in (jax.jacfwd, jax.jacrev):
        got_q, got_K = jax.jit(transform(statistics_residuals, argnums=(0, 1)))(q, K, fit)
        scale_q, scale_k = float(jnp.abs(ref_q).max()), float(jnp.abs(ref_k).max())
        np.testing.assert_allclose(got_q, ref_q, rtol=tol, atol=tol * scale_q)
        np.testing.assert_allclose(got_K[:, rows, cols], ref_k, rtol=tol, atol=tol * scale_k)
    # vmapped over images: each image's own Jacobian.
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), (q, K, fit))
    batch = (batch[0].at[1].multiply(1.01), *batch[1:])
    vq = jax.jit(jax.vmap(jax.jacfwd(statistics_residuals)))(*batch)
    np.testing.assert_allclose(vq[0], ref_q, rtol=tol, atol=tol * float(jnp.abs(ref_q).max()))
    want_1 = jax.jacfwd(_statistics_residuals)(batch[0][1], K, fit)
    np.testing.assert_allclose(vq[1], want_1, rtol=tol, atol=tol * float(jnp.abs(want_1).max()))

    if dtype == jnp.float64:
        q64, K64 = np.asarray(q), np.asarray(K)
        f = jax.jit(statistics_residuals)
        h = 1e-6
        for i in range(3):
            dq = np.zeros(3)
            dq[i] = h * np.linalg.norm(q64)
            fd = (f(q64 + dq, K64, fit) - f(q64 - dq, K64, fit)) / (2 * dq[i])
            atol = 1e-6 * float(jnp.abs(jac_q).max())
            np.testing.assert_allclose(fd, jac_q[:, i], rtol=1e-6, atol=atol)
        for n, (i, j) in enumerate(_K_ENTRIES):
            dK = np.zeros((3, 3))
            dK[i, j] = h * K64[0, 0]
            fd = (f(q64, K64 + dK, fit) - f(q64, K64 - dK, fit)) / (2 * dK[i, j])
            atol = 1e-6 * float(jnp.abs(jac_k).max())
            np.testing.assert_allclose(fd, jac_k[:, n], rtol=1e-6, atol=atol)


def test_statistics_residuals_derivative_by_the_fit():
    """Derivatives by the fit (the points, as implicit differentiation of a solution takes
    them) go through the formula: the same as without the custom derivative, also when q and K
    move too."""
    from jaxcal.geometry.ellipse import fit_ellipse_geometric
    from jaxcal.refine.refine import _statistics_residuals, statistics_residuals

    q, K, fit = _statistics_image(jnp.float64)
    rng = np.random.default_rng(2)
    centre = np.array([0.9, -0.6, 8.0])
    points = helpers.project_cv(helpers.contour_circle(centre, 1.0, 60), np.asarray(K))
    points = jnp.asarray(points + 0.4 * rng.standard_normal(points.shape))

    def through(residual):
        return lambda p: residual(q * (1 + 1e-3 * p[0, 0]), K, fit_ellipse_geometric(p))

    got = jax.jit(jax.jacfwd(through(statistics_residuals)))(points)
    want = jax.jit(jax.jacfwd(through(_statistics_residuals)))(points)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * float(jnp.abs(want).max()))
    assert float(jnp.abs(want).max()) > 0
