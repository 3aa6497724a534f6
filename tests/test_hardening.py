"""Hardening: every degenerate input of DESIGN ("Degenerate inputs") gets its status,
the quality check flags contours that do not fit the model, the batched API never raises nor
lets a NaN escape, and a good rig's result does not depend on the rest of its batch.

Compile budget: every batched call here has the rig shape (3 views, 3 spheres, N points) and
runs through `calibrate_batch`'s fixed chunk, so one compiled program serves every batch size
(float64, linear); float32, the eager path and the distortion path compile once more each.
"""

import sys
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from jaxcal import Status, calibrate, calibrate_batch, synth
from jaxcal._quality import POOR_FIT_THRESHOLD

sys.path.insert(0, str(Path(__file__).parent))
import helpers  # noqa: E402

N = 100  # contour points per sphere image
B = 1000  # rigs of the acceptance batch
NOISE = 0.3  # pixels


def make_rigs(seed, n, noise=NOISE, dtype=np.float64):
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    rig = jax.jit(jax.vmap(lambda k: synth.random_rig(k, 3, 3, N, noise_px=noise, dtype=dtype)))
    r = rig(keys)
    return np.array(r.points), np.array(r.mask), np.array(r.K)


def at(K, u, v, depth):
    """Camera-frame point at `depth` on the ray of pixel (u, v)."""
    return depth * np.linalg.inv(K) @ np.array([u, v, 1.0])


def contours(rng, K, centres, noise=0.0):
    return helpers.rig_points(rng, K, centres, N, noise=noise)


def collinear(n):
    t = np.linspace(0.0, 1.0, n)
    return np.stack([100 + 300 * t, 50 + 200 * t], axis=-1)


def hyperbola(n):
    t = np.linspace(-1.5, 1.5, n // 2)
    x, y = 40 * np.cosh(t), 30 * np.sinh(t)
    return np.concatenate([np.stack([300 + x, 200 + y], -1), np.stack([300 - x, 200 + y], -1)])


def stretch_tangentially(points, K, eps):
    """An ellipse elongated across its radial direction (a sphere image is elongated along it):
    no sphere image under K looks like that."""
    c = points.mean(axis=0)
    radial = (c - K[:2, 2]) / np.linalg.norm(c - K[:2, 2])
    tangent = np.array([-radial[1], radial[0]])
    d = points - c
    return c + d + eps * (d @ tangent)[:, None] * tangent


# --- the corruptions: each spoils one rig in place and returns its expected statuses ----------


def nan(p, m, K, rng):
    p[2, 1, 17, 0] = np.nan
    return Status.NON_FINITE_INPUT, {(2, 1): Status.NON_FINITE_INPUT}


def inf(p, m, K, rng):
    p[0, 0, 3, 1] = -np.inf
    return Status.NON_FINITE_INPUT, {(0, 0): Status.NON_FINITE_INPUT}


def few_points(p, m, K, rng):
    m[0, 2, 4:] = False
    return Status.TOO_FEW_POINTS, {(0, 2): Status.TOO_FEW_POINTS}


def on_a_line(p, m, K, rng):
    p[1, 0] = collinear(N)
    return Status.NOT_AN_ELLIPSE, {(1, 0): Status.NOT_AN_ELLIPSE}


def duplicated(p, m, K, rng):
    """Four distinct points, each repeated: a pencil of conics passes through them."""
    p[0, 1] = p[0, 1, np.arange(N) % 4]
    return Status.NOT_AN_ELLIPSE, {(0, 1): Status.NOT_AN_ELLIPSE}


def hyperbola_points(p, m, K, rng):
    p[1, 1] = hyperbola(N)
    return Status.NOT_AN_ELLIPSE, {(1, 1): Status.NOT_AN_ELLIPSE}


def two_images(p, m, K, rng):
    m[:] = False
    m[1, :2] = True
    return Status.TOO_FEW_SPHERES, {(1, 2): Status.ABSENT, (1, 0): Status.OK}


def coincident_vanishing_points(p, m, K, rng):
    """Every sphere centre in one plane through the camera centre (image centres on a line):
    every pencil gives the same vanishing point, so no support plane's vanishing line."""
    u = lambda s, v: 100 + 200 * s + 30 * v  # noqa: E731
    centres = np.array(
        [
            [at(K, u(s, v), 240 + 0.2 * (u(s, v) - 320), 10 + 3 * s) for s in range(3)]
            for v in range(3)
        ]
    )
    p[:] = contours(rng, K, centres)
    return Status.DEGENERATE_CONFIGURATION, {}


def collinear_with_camera(p, m, K, rng):
    """Every sphere centre, in every view, on one ray from the camera centre (nested images): no
    pencil has a vanishing point. (The spheres of each view on a ray of its own are not
    degenerate: the cross-view pairs give every plane its vanishing line.)"""
    centres = np.array([[at(K, 250, 200, 8 + 4 * s + 1.3 * v) for s in range(3)] for v in range(3)])
    p[:] = contours(rng, K, centres)
    return Status.DEGENERATE_CONFIGURATION, {}


def not_a_sphere(p, m, K, rng):
    """A 15 % tangential stretch: flagged, or it spoils the linear ω outright."""
    p[2, 0] = stretch_tangentially(p[2, 0], K, 0.15)
    return (Status.POOR_FIT, Status.NOT_POSITIVE_DEFINITE), {}


def parallel_support_plane(p, m, K, rng):
    """Sphere 0 of every view on the principal ray: its support plane is parallel to the image
    plane and its vanishing line the line at infinity. Not a fault."""
    centres = helpers.random_layout(rng, K, 3, 3)
    for v, depth in enumerate((12.0, 9.0, 15.0)):
        centres[v, 0] = at(K, K[0, 2], K[1, 2], depth)
    p[:] = contours(rng, K, centres, NOISE)
    return Status.OK, {(v, 0): Status.OK for v in range(3)}


def behind(a):
    """A sphere centre behind the one at `a` whose image partly overlaps `a`'s: at 1.6 times
    the distance, 1.2 radii off the line of sight."""
    perp = np.cross(a, [0.0, 1.0, 0.0])
    return 1.6 * a + 1.2 * perp / np.linalg.norm(perp)


def overlapping_images(p, m, K, rng):
    """Two sphere images of one view overlapping (one ball partly hides another), their full
    contours given separately: geometrically valid (two cones from one apex cross in at most
    two image points, which the pencil handles), so not a fault."""
    centres = helpers.random_layout(rng, K, 3, 3)
    a = centres[0, 0]
    centres[0, 1] = behind(a)
    p[:] = contours(rng, K, centres)
    return Status.OK, {(0, 0): Status.OK, (0, 1): Status.OK}


CORRUPTIONS = [
    nan,
    inf,
    few_points,
    on_a_line,
    duplicated,
    hyperbola_points,
    two_images,
    coincident_vanishing_points,
    collinear_with_camera,
    not_a_sphere,
    parallel_support_plane,
    overlapping_images,
]
FAULTS = [c for c in CORRUPTIONS if c not in (parallel_support_plane, overlapping_images)]


def check_statuses(cal, rigs, expected):
    status, sphere_status = np.asarray(cal.status), np.asarray(cal.sphere_status)
    wrong = []
    for i, (name, want, spheres) in zip(rigs, expected, strict=True):
        wants = want if isinstance(want, tuple) else (want,)
        if status[i] not in wants:
            names = "/".join(w.name for w in wants)
            wrong.append(f"rig {i} {name}: {Status(int(status[i])).name}, expected {names}")
        for (v, s), w in spheres.items():
            if sphere_status[i, v, s] != w:
                got = Status(int(sphere_status[i, v, s])).name
                wrong.append(f"rig {i} {name}: image ({v}, {s}) {got}, expected {w.name}")
    assert not wrong, "; ".join(wrong)


def assert_finite(cal):
    for name in ("K", "dist", "centres", "status", "rms_px", "sphere_status", "conics", "cov"):
        assert np.all(np.isfinite(np.asarray(getattr(cal, name)))), name
    assert np.all(np.isfinite(np.asarray(cal.fit_excess)))
    for value in cal.std.values():
        assert np.all(np.isfinite(np.asarray(value)))


# --- the acceptance batch -------------------------------------------------------------------


@pytest.fixture(scope="module")
def acceptance():
    """1,000 rigs, 10 % of them corrupted (each corruption about equally often, at random
    positions), calibrated in one batch."""
    points, mask, K = make_rigs(7, B)
    rng = np.random.default_rng(7)
    corrupted = rng.choice(B, B // 10, replace=False)
    expected = []
    for j, i in enumerate(corrupted):
        how = CORRUPTIONS[j % len(CORRUPTIONS)]
        want, spheres = how(points[i], mask[i], K[i], rng)
        expected.append((how.__name__, want, spheres))
    cal = calibrate_batch(points, mask)
    return points, mask, K, corrupted, expected, cal


@pytest.fixture(scope="module")
def acceptance_refined(acceptance):
    """The same 1,000 rigs with `refine=True`."""
    points, mask, K, corrupted, expected, _ = acceptance
    return points, mask, K, corrupted, expected, calibrate_batch(points, mask, refine=True)


def test_acceptance_refined(acceptance_refined):
    """With the refinement: every corrupted rig flagged right (a stretched contour is POOR_FIT
    even where it also leaves the focal length undetermined), no NaN, the good rigs OK but
    for an honestly UNDETERMINED one or two (measured 1/900), K better than the linear
    start's, and bit-identical alone."""
    points, mask, K, corrupted, expected, cal = acceptance_refined
    check_statuses(cal, corrupted, expected)
    assert_finite(cal)
    good = np.setdiff1d(np.arange(B), corrupted)
    status = np.asarray(cal.status)[good]
    assert np.all(np.isin(status, [Status.OK, Status.UNDETERMINED])), np.bincount(status)
    assert np.mean(status == Status.OK) >= 0.995, np.bincount(status)
    ok = status == Status.OK
    err = np.abs(np.asarray(cal.K)[good][ok][:, 0, 0] / K[good][ok][:, 0, 0] - 1)
    assert np.median(err) < 0.012, np.median(err)
    for i in good[[0, -1]]:
        alone = calibrate_batch(points[i : i + 1], mask[i : i + 1], refine=True)
        for a, b in zip(jax.tree.leaves(cal), jax.tree.leaves(alone), strict=True):
            np.testing.assert_array_equal(np.asarray(a)[i], np.asarray(b)[0])


def test_acceptance_every_corrupted_rig_flagged_right(acceptance):
    _, _, _, corrupted, expected, cal = acceptance
    check_statuses(cal, corrupted, expected)


def test_acceptance_good_rigs_ok_and_no_false_alarm(acceptance):
    """The 900 good rigs: OK, which bounds the quality check's false-alarm rate (measured 0.1 %
    per rig on 1,000 good rigs at 0.3 px, 0 here)."""
    _, _, K, corrupted, _, cal = acceptance
    good = np.setdiff1d(np.arange(B), corrupted)
    status = np.asarray(cal.status)[good]
    assert np.mean(status == Status.OK) >= 0.998, np.bincount(status)
    err = (
        np.abs(np.asarray(cal.K)[good] - K[good])[status == Status.OK][:, 0, 0]
        / K[good][status == Status.OK][:, 0, 0]
    )
    assert np.median(err) < 0.02


def test_acceptance_no_nan_anywhere(acceptance):
    assert_finite(acceptance[-1])


def test_acceptance_good_rigs_bit_identical_alone(acceptance):
    """A good rig's results, bit for bit, as a batch of one; and as part of a batch of other
    corrupted rigs (the others replaced)."""
    points, mask, _, corrupted, _, cal = acceptance
    good = np.setdiff1d(np.arange(B), corrupted)
    for i in good[[0, 137, 450, -1]]:
        alone = calibrate_batch(points[i : i + 1], mask[i : i + 1])
        for a, b in zip(jax.tree.leaves(cal), jax.tree.leaves(alone), strict=True):
            np.testing.assert_array_equal(np.asarray(a)[i], np.asarray(b)[0])


# --- individual cases -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def small():
    return make_rigs(11, 64)


@pytest.mark.parametrize("how", CORRUPTIONS, ids=lambda c: c.__name__)
def test_each_case_alone(small, how):
    """Each case in a batch of its own (64 rigs, every one spoiled the same way)."""
    points, mask, K = (x.copy() for x in small)
    rng = np.random.default_rng(3)
    rigs = np.arange(8)
    expected = []
    for i in rigs:
        want, spheres = how(points[i], mask[i], K[i], rng)
        expected.append((how.__name__, want, spheres))
    cal = calibrate_batch(points, mask)
    check_statuses(cal, rigs, expected)
    assert_finite(cal)
    if how in (parallel_support_plane, overlapping_images):
        err = np.abs(np.asarray(cal.K)[rigs, 0, 0] / K[rigs, 0, 0] - 1)
        assert np.median(err) < 0.03, err


def test_parallel_support_plane_exact_without_noise(small):
    _, _, K = small
    rng = np.random.default_rng(5)
    points = np.stack([contours(rng, K[i], _parallel_layout(rng, K[i])) for i in range(4)])
    cal = calibrate_batch(points)
    assert np.all(np.asarray(cal.status) == Status.OK)
    np.testing.assert_allclose(np.asarray(cal.K), K[:4], rtol=1e-7, atol=1e-6)


def _parallel_layout(rng, K):
    centres = helpers.random_layout(rng, K, 3, 3)
    for v, depth in enumerate((12.0, 9.0, 15.0)):
        centres[v, 0] = at(K, K[0, 2], K[1, 2], depth)
    return centres


def test_overlapping_images_with_an_occluded_contour_are_poor_fit(small):
    """Decision: overlap within a view is not a fault by itself (full contours calibrate, see
    `overlapping_images`); a detector's contour of the partly hidden ball, which follows the
    front ball's outline across the overlap, is not a sphere image: POOR_FIT or NOT_AN_ELLIPSE."""
    _, _, K = small
    rng = np.random.default_rng(8)
    out = []
    for i in range(4):
        centres = helpers.random_layout(rng, K[i], 3, 3)
        a = centres[0, 0]
        centres[0, 1] = behind(a)
        p = contours(rng, K[i], centres, NOISE)
        front, back = p[0, 0], p[0, 1]
        # The silhouette of the hidden ball: its own outline outside the front ball, the front
        # ball's outline inside it (points resampled to keep N).
        inside_front = _inside(back, front)
        inside_back = _inside(front, back)
        silhouette = np.concatenate([back[~inside_front], front[inside_back]])
        p[0, 1] = silhouette[np.linspace(0, len(silhouette) - 1, N).astype(int)]
        out.append(p)
    cal = calibrate_batch(np.stack(out))
    sphere_status = np.asarray(cal.sphere_status)[:, 0, 1]
    # Its notch often makes the best conic a hyperbola: NOT_AN_ELLIPSE, left out; otherwise
    # the ellipse fitted to it is no sphere image: POOR_FIT.
    assert np.all(np.isin(sphere_status, [Status.POOR_FIT, Status.NOT_AN_ELLIPSE])), sphere_status
    assert np.all(np.isin(np.asarray(cal.status), [Status.POOR_FIT, Status.NOT_AN_ELLIPSE]))


def _inside(points, outline):
    """Whether points lie inside the convex outline (its polygon around its centroid)."""
    c = outline.mean(axis=0)
    ang = np.arctan2(*(outline - c).T[::-1])
    order = np.argsort(ang)
    rad, ang = np.linalg.norm(outline - c, axis=1)[order], ang[order]
    pa = np.arctan2(*(points - c).T[::-1])
    return np.linalg.norm(points - c, axis=1) < np.interp(pa, ang, rad, period=2 * np.pi)


def test_touching_images_finite_and_calibrated(small):
    """Two sphere images of a view tangent to each other (a double root of the pencil's cubic):
    finite outputs, and the rig still calibrates."""
    _, _, K = small
    rng = np.random.default_rng(9)
    out = []
    for i in range(4):
        centres = helpers.random_layout(rng, K[i], 3, 3)
        a = centres[0, 0]
        # Move sphere 1 so that its cone touches sphere 0's: angle between axes = sum of the
        # half-angles.
        d = 1.3 * np.linalg.norm(a)
        alpha_a, alpha_b = np.arcsin(1 / np.linalg.norm(a)), np.arcsin(1 / d)
        axis = a / np.linalg.norm(a)
        perp = np.cross(axis, [0.0, 0.0, 1.0])
        perp /= np.linalg.norm(perp)
        gamma = alpha_a + alpha_b
        centres[0, 1] = d * (np.cos(gamma) * axis + np.sin(gamma) * perp)
        out.append(contours(rng, K[i], centres))
    cal = calibrate_batch(np.stack(out))
    assert_finite(cal)
    assert np.all(np.asarray(cal.status) == Status.OK)
    np.testing.assert_allclose(np.asarray(cal.K), K[:4], rtol=1e-6, atol=1e-4)


def test_sphere_images_needed(small):
    """TOO_FEW_SPHERES below 3 sphere images; 3 images of one view calibrate (3 planes of 2
    constraints for 5 unknowns)."""
    points, mask, K = (x.copy() for x in small)
    rng = np.random.default_rng(1)
    for i in range(4):
        mask[i] = False
        mask[i, 0, : 2 + i % 2] = True  # 2 or 3 images in view 0
        points[i, 0] = contours(rng, K[i], helpers.random_layout(rng, K[i], 1, 3))[0]
    cal = calibrate_batch(points, mask)
    status = np.asarray(cal.status)[:4]
    np.testing.assert_array_equal(status[[0, 2]], Status.TOO_FEW_SPHERES)
    np.testing.assert_array_equal(status[[1, 3]], Status.OK)
    np.testing.assert_allclose(np.asarray(cal.K)[[1, 3]], K[[1, 3]], rtol=1e-6, atol=1e-4)


def test_omega_not_positive_definite_reported(small):
    """Heavy noise on a single view of 3 spheres: the least-squares ω is often indefinite. Those
    rigs are NOT_POSITIVE_DEFINITE with finite K; the others have a real camera."""
    _, _, K = small
    rng = np.random.default_rng(2)
    points, mask = [], []
    for i in range(64):
        m = np.zeros((3, 3, N), bool)
        m[0] = True
        p = np.zeros((3, 3, N, 2))
        p[0] = contours(rng, K[i], helpers.random_layout(rng, K[i], 1, 3), noise=4.0)[0]
        points.append(p)
        mask.append(m)
    cal = calibrate_batch(np.stack(points), np.stack(mask))
    status = np.asarray(cal.status)
    assert 0 < np.sum(status == Status.NOT_POSITIVE_DEFINITE) < 64, np.bincount(status)
    assert_finite(cal)
    Ks = np.asarray(cal.K)[status == Status.OK]
    assert np.all((Ks[:, 0, 0] > 0) & (Ks[:, 1, 1] > 0))


def test_strong_distortion_undistortion_reports_non_convergence():
    """Distortion so strong that the radial map folds over (k1 = −1.5: r_d has its maximum
    0.27 at r_u = 0.47): beyond the fold `undistort` says it did not converge, and the
    refinement turns that into NOT_CONVERGED (`undistorted_ok` in `jaxcal.refine.refine`)."""
    from jaxcal.geometry.distortion import distort, undistort

    r_u = np.linspace(0.05, 0.8, 16)
    xd = np.asarray(distort(np.stack([r_u, 0 * r_u], -1), np.array([-1.5, 0.0])))
    back, ok = undistort(xd + np.array([0.0, 0.0]), np.array([-1.5, 0.0]))
    ok = np.asarray(ok)
    assert np.all(ok[r_u < 0.4]) and np.all(np.isfinite(np.asarray(back)))
    np.testing.assert_allclose(np.asarray(back)[r_u < 0.4, 0], r_u[r_u < 0.4], rtol=1e-9)
    beyond = np.asarray(undistort(np.array([[0.35, 0.0]]), np.array([-1.5, 0.0]))[1])
    assert not beyond.any()  # r_d = 0.35 lies past the fold: no preimage


def _distorted_rigs(focal, k1, n):
    """`n` rigs (3 × 3 sphere images, N points, 0.3 px noise) under k1 and a centred camera of
    focal length `focal` (640 × 480), and each rig's largest undistorted radius |x_u|."""
    K = np.array([[focal, 0, 320], [0, focal, 240], [0, 0, 1.0]])
    points, r_max = [], []
    for i in range(n):
        rng = np.random.default_rng(i)
        centres = helpers.random_layout(rng, K, 3, 3, image_radius=(40, 80))
        exact = helpers.rig_points(np.random.default_rng(100 + i), K, centres, N)
        points.append(
            helpers.rig_points(np.random.default_rng(100 + i), K, centres, N, dist=(k1, 0.0))
            + NOISE * rng.normal(size=exact.shape)
        )
        r_max.append(np.max(np.linalg.norm((exact - K[:2, 2]) / focal, axis=-1)))
    return np.stack(points), np.broadcast_to(K, (n, 3, 3)), np.array(r_max)


@pytest.mark.parametrize("refine", [False, True], ids=["cone_angle", "refined"])
def test_distortion_folding_within_the_contours_is_not_converged(refine):
    """k1 = −0.8 folds at |x_u| = 1/√2.4 ≈ 0.65 (the distorted radius has its maximum there):
    contours that reach past it cannot be undistorted, and such rigs are NOT_CONVERGED (or
    NOT_AN_ELLIPSE when the fold bends a contour), never OK; rigs whose contours stay inside
    0.9 of it (a longer focal length) are OK with k1 recovered. K known, so only the
    distortion decides. Fails if the undistortion check of the cone-angle start (or of the
    refinement) is removed: the folded rigs then come back OK with a wrong k1 and centres."""
    k1 = -0.8
    fold = np.sqrt(1 / (3 * -k1))
    wide, K_wide, r_wide = _distorted_rigs(400.0, k1, 10)
    narrow, K_narrow, r_narrow = _distorted_rigs(800.0, k1, 4)
    assert np.sum(r_wide > fold) >= 5 and np.all(r_narrow < 0.9 * fold)
    points, K = np.concatenate([wide, narrow]), np.concatenate([K_wide, K_narrow])
    cal = calibrate_batch(
        points, np.ones(points.shape[:-1], bool), K=K, distortion=True, refine=refine, chunk=None
    )
    assert_finite(cal)
    status = np.asarray(cal.status)
    past = np.concatenate([r_wide > fold, np.zeros(4, bool)])
    assert np.all(np.isin(status[past], [Status.NOT_CONVERGED, Status.NOT_AN_ELLIPSE])), status
    inside = np.concatenate([r_wide < 0.9 * fold, np.ones(4, bool)])
    assert np.all(status[inside] == Status.OK), status
    np.testing.assert_allclose(np.asarray(cal.dist)[inside, 0], k1, atol=0.03)
    if not refine:  # the eager API's message (one more compilation: once is enough)
        i = np.argmax(past & (status == Status.NOT_CONVERGED))
        with pytest.raises(ValueError, match="NOT_CONVERGED.*undistortion"):
            calibrate(points[i], K=K[0], distortion=True)


def test_distortion_centres_come_from_the_undistorted_contours():
    """With distortion and no refinement, the centres are those of the undistorted contours'
    fits (0.05 % of the distance with k1 = −0.3; the distorted fits are 7 % off), and the
    quality check runs on the result without false alarms. (Its reference, each image's own
    ellipse fit, misfits a distorted contour, which is no conic: the excess is conservative
    there, median ≈ 0 rather than χ²₂'s 1.39.)"""
    points, K, _ = _distorted_rigs(500.0, -0.3, 8)
    truth = np.stack(
        [
            helpers.random_layout(np.random.default_rng(i), K[0], 3, 3, image_radius=(40, 80))
            for i in range(8)
        ]
    )
    cal = calibrate_batch(
        points, np.ones(points.shape[:-1], bool), K=K, distortion=True, chunk=None
    )
    assert np.all(np.asarray(cal.status) == Status.OK)
    err = np.linalg.norm(np.asarray(cal.centres) - truth, axis=-1) / np.linalg.norm(truth, axis=-1)
    assert np.median(err) < 0.002, np.median(err)
    excess = np.asarray(cal.fit_excess)
    assert np.any(excess != 0) and np.max(excess) < POOR_FIT_THRESHOLD / 3, excess


# --- the quality check ----------------------------------------------------------------------


def test_quality_check_detects_a_non_sphere(small):
    """An ellipse elongated 5 % across its radial direction in one image: flagged in ≥ 90 % of
    rigs (measured 95 % over 1,000 rigs; 88 % at 2 %, 19 % at 1 %), in that image."""
    points, mask, K = (x.copy() for x in small)
    for i in range(64):
        points[i, 1, 2] = stretch_tangentially(points[i, 1, 2], K[i], 0.05)
    cal = calibrate_batch(points, mask)
    flagged = np.asarray(cal.status) == Status.POOR_FIT
    assert np.mean(flagged) >= 0.9, np.bincount(np.asarray(cal.status))
    sphere_status = np.asarray(cal.sphere_status)[flagged]
    assert np.all(sphere_status[:, 1, 2] == Status.POOR_FIT)
    # The spoiled image also pulls the linear K, so other images may be flagged too; it has
    # the largest excess in most rigs (measured 85 %).
    excess = np.asarray(cal.fit_excess)[flagged].reshape(-1, 9)
    assert np.mean(np.argmax(excess, axis=1) == 5) >= 0.75


def test_quality_statistic_is_chi2_like_on_good_rigs(acceptance):
    """On good rigs the excess is ≈ χ²₂ per image (median 2 ln 2 ≈ 1.39), a little more after
    the linear start; far below the threshold."""
    _, _, _, corrupted, _, cal = acceptance
    good = np.setdiff1d(np.arange(B), corrupted)
    excess = np.asarray(cal.fit_excess)[good]
    assert 0.7 < np.median(excess) < 2.5, np.median(excess)
    assert np.quantile(excess, 0.99) < POOR_FIT_THRESHOLD / 3


def test_eager_warns_poor_fit_naming_the_image(small):
    points, mask, K = (x.copy() for x in small)
    for i in range(8):
        points[i, 2, 1] = stretch_tangentially(points[i, 2, 1], K[i], 0.05)
    batch = calibrate_batch(points[:8], mask[:8])
    i = int(np.argmax(np.asarray(batch.sphere_status)[:, 2, 1] == Status.POOR_FIT))
    assert batch.sphere_status[i, 2, 1] == Status.POOR_FIT
    with pytest.warns(UserWarning, match=r"POOR_FIT.*sphere image 1 of view 2"):
        cal = calibrate(points[i], mask[i])
    assert cal.status is Status.POOR_FIT


@pytest.mark.parametrize(
    "how, pattern",
    [
        (hyperbola_points, r"NOT_AN_ELLIPSE.*sphere image 1 of view 1.*hyperbola"),
        (duplicated, r"NOT_AN_ELLIPSE.*sphere image 1 of view 0.*distinct"),
        (coincident_vanishing_points, r"DEGENERATE_CONFIGURATION.*vanishing points coincide"),
        (two_images, r"TOO_FEW_SPHERES.*3 planes"),
    ],
    ids=lambda x: getattr(x, "__name__", ""),
)
def test_eager_raises_naming_the_cause(small, how, pattern):
    points, mask, K = (x.copy() for x in small)
    how(points[0], mask[0], K[0], np.random.default_rng(0))
    with pytest.raises(ValueError, match=pattern):
        calibrate(points[0], mask[0])


MALFORMED = {
    "K_shape": (lambda p: calibrate(p, K=np.eye(2)), r"K must have shape \(3, 3\), got \(2, 2\)"),
    "K_lower": (lambda p: calibrate(p, K=np.tril(np.ones((3, 3)))), r"K must be upper triangular"),
    "batch_K_rigs": (
        lambda p: calibrate_batch(p[None], K=np.tile(np.eye(3), (2, 1, 1))),
        r"K must have shape \(3, 3\) or \(1, 3, 3\), got \(2, 3, 3\)",
    ),
    "bool_points": (lambda p: calibrate(p > 0), r"points must be a real array, got dtype bool"),
    "object_points": (lambda p: calibrate(p.astype(object)), r"points must be a real array"),
    "five_dims_eager": (lambda p: calibrate(p[None]), r"points must have shape \(V, S, N, 2\)"),
    "no_spheres": (lambda p: calibrate(p[:, :0]), r"points must have .*at least one"),
    "no_points": (lambda p: calibrate(p[:, :, :0]), r"points must have .*at least one"),
    "mask_float": (lambda p: calibrate(p, np.ones(p.shape[:-1])), r"mask must be boolean"),
    "pp_text": (lambda p: calibrate(p, principal_point="centre"), r"principal_point must"),
    "chunk": (lambda p: calibrate_batch(p[None], chunk=0), r"chunk must be a positive int"),
}


@pytest.mark.parametrize("case", MALFORMED)
def test_malformed_input_message(small, case):
    call, pattern = MALFORMED[case]
    with pytest.raises(ValueError, match=pattern):
        call(small[0][0])


# --- property-based ---------------------------------------------------------------------------

PROPERTY_BATCH = 8


@pytest.fixture(scope="module")
def rig_pool():
    """64 rigs at unit noise, scaled per example: the pool hypothesis draws from."""
    points, mask, K = make_rigs(21, 64, noise=0.0)
    _, _, _ = make_rigs(22, 1, noise=0.0)
    noise = np.random.default_rng(21).normal(size=points.shape)
    return points, mask, K, noise


@settings(
    max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    picks=st.lists(st.integers(0, 63), min_size=PROPERTY_BATCH, max_size=PROPERTY_BATCH),
    faults=st.lists(
        st.sampled_from(FAULTS + [None]), min_size=PROPERTY_BATCH, max_size=PROPERTY_BATCH
    ),
    noise=st.floats(0.0, 1.0),
)
# A clean but ill-conditioned rig (63) whose linear K misfits one image at 1 px (POOR_FIT alone).
@example(picks=[63, 0, 1, 2, 3, 4, 5, 6], faults=[None] * PROPERTY_BATCH, noise=1.0)
def test_property_batch_status_finite_deterministic(rig_pool, picks, faults, noise):
    points, mask, K, unit = rig_pool
    p, m, k = points[picks] + noise * unit[picks], mask[picks].copy(), K[picks]
    rng = np.random.default_rng(0)
    expected, rigs = [], []
    for i, how in enumerate(faults):
        if how is None:
            continue
        want, spheres = how(p[i], m[i], k[i], rng)
        expected.append((how.__name__, want, spheres))
        rigs.append(i)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cal = calibrate_batch(p, m)
        again = calibrate_batch(p, m)
    assert_finite(cal)
    check_statuses(cal, rigs, expected)
    # The rigs left clean come out as they do on their own (one bad rig never spoils a batch),
    # and exact contours give OK. (Noisy ones may be POOR_FIT on their own: an ill-conditioned
    # rig's linear K can misfit an image at 1 px.)
    clean = [i for i, how in enumerate(faults) if how is None]
    if clean:
        alone = calibrate_batch(p[clean], m[clean])
        np.testing.assert_array_equal(np.asarray(cal.status)[clean], np.asarray(alone.status))
        np.testing.assert_array_equal(np.asarray(cal.K)[clean], np.asarray(alone.K))
        if noise == 0.0:
            assert np.all(np.asarray(alone.status) == Status.OK)
    for a, b in zip(jax.tree.leaves(cal), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_float32_agrees_with_float64(small):
    """float32 against float64 on the same rigs at 0.3 px: K within 1e-3 relative (the float32
    linear solve loses ~1e-4; the noise-driven error is ~1e-2, so both see the same data),
    the same status."""
    points, mask, K = small
    cal64 = calibrate_batch(points, mask)
    cal32 = calibrate_batch(points.astype(np.float32), mask)
    assert np.asarray(cal32.K).dtype == np.float32
    s64, s32 = np.asarray(cal64.status), np.asarray(cal32.status)
    np.testing.assert_array_equal(s32, s64)
    rel = np.abs(np.asarray(cal32.K, np.float64) - np.asarray(cal64.K)) / K[:, :1, :1]
    assert np.quantile(rel, 0.95) < 1e-3, np.quantile(rel, 0.95)
    assert np.max(rel) < 1e-2, np.max(rel)
