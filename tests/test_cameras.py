"""Several cameras: the rigid fit, rotation errors, synthetic camera rigs, `calibrate_cameras`.

Oracles: SciPy's rotations and an SVD Kabsch in NumPy for the rigid fit and the paper's
quaternion distance; NumPy ray geometry for the synthetic rigs; their exact truth for the
calibration. The joint refinement compiles in two stages: every rig of the accuracy tests,
noise-free, noisy and degenerate, rides in one `calibrate_cameras_batch`; the distortion tests
add the second stage with distortion (and, on their smaller rigs, a first stage of their own).
"""

import functools
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxcal
from jaxcal import Status
from jaxcal._cameras import calibrate_cameras, calibrate_cameras_batch
from jaxcal.geometry.pose import (
    camera_centres,
    quaternion_from_matrix,
    rigid_fit,
    rotation_error,
    translation_error,
)
from jaxcal.synth.camera_rigs import random_camera_rig

SIGMA = 0.5
N_NOISY = 6
SEED = 7


def kabsch_svd(a, b):
    """Reference Kabsch by SVD (NumPy): b ≈ R a + t."""
    am, bm = a.mean(0), b.mean(0)
    h = (a - am).T @ (b - bm)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    R = vt.T @ np.diag([1, 1, d]) @ u.T
    return R, bm - R @ am


# --- rigid fit ------------------------------------------------------------------------------


@pytest.mark.parametrize("n", [3, 4, 30])
def test_rigid_fit_exact(n):
    rng = np.random.default_rng(n)
    R = Rotation.random(random_state=n).as_matrix()
    t = rng.normal(size=3)
    a = rng.normal(size=(n, 3))
    b = a @ R.T + t
    R_fit, t_fit, status = jax.jit(rigid_fit)(jnp.asarray(a), jnp.asarray(b))
    assert status == Status.OK
    np.testing.assert_allclose(R_fit, R, atol=1e-12)
    np.testing.assert_allclose(t_fit, t, atol=1e-12)


def test_rigid_fit_matches_svd_kabsch_and_ignores_masked_rows():
    rng = np.random.default_rng(0)
    R = Rotation.random(random_state=1).as_matrix()
    a = rng.normal(size=(12, 3))
    b = a @ R.T + [1.0, -2.0, 0.5] + 0.05 * rng.normal(size=a.shape)
    keep = np.ones(12, bool)
    keep[[2, 7]] = False
    R_ref, t_ref = kabsch_svd(a[keep], b[keep])
    a_bad, b_bad = a.copy(), b.copy()
    a_bad[2] = np.nan
    b_bad[7] = np.inf
    R_fit, t_fit, status = rigid_fit(jnp.asarray(a_bad), jnp.asarray(b_bad), jnp.asarray(keep))
    assert status == Status.OK
    np.testing.assert_allclose(R_fit, R_ref, atol=1e-12)
    np.testing.assert_allclose(t_fit, t_ref, atol=1e-12)
    assert np.linalg.det(np.asarray(R_fit)) == pytest.approx(1.0, abs=1e-12)


def test_rigid_fit_degenerate_statuses():
    rng = np.random.default_rng(3)
    two = jnp.asarray(rng.normal(size=(2, 3)))
    line = jnp.asarray(np.outer(rng.normal(size=5), [1.0, 2.0, -1.0]) + [0.3, 0.1, 2.0])
    same = jnp.ones((4, 3))
    fit = jax.jit(rigid_fit)
    R, t, status = fit(two, two + 1.0)
    assert status == Status.TOO_FEW_SPHERES
    _, _, status = fit(line, line[:, ::-1])
    assert status == Status.DEGENERATE_CONFIGURATION
    R, t, status = fit(same, same)
    assert status == Status.DEGENERATE_CONFIGURATION
    assert np.all(np.isfinite(R)) and np.all(np.isfinite(t))
    # Three points, one masked out: too few.
    pts = jnp.asarray(rng.normal(size=(3, 3)))
    _, _, status = fit(pts, pts, jnp.array([True, True, False]))
    assert status == Status.TOO_FEW_SPHERES
    # Batched: one degenerate rig does not change the other.
    good = jnp.asarray(rng.normal(size=(5, 3)))
    batch_a = jnp.stack([good, line])
    R_b, t_b, s_b = jax.vmap(rigid_fit)(batch_a, batch_a + 1.0)
    assert list(np.asarray(s_b)) == [Status.OK, Status.DEGENERATE_CONFIGURATION]
    np.testing.assert_allclose(R_b[0], np.eye(3), atol=1e-12)


def test_rigid_fit_gradients():
    """jacfwd, jacrev and central differences of (R, t) by the target points agree; the
    singular branch has a finite gradient (jit(grad))."""
    rng = np.random.default_rng(5)
    a = jnp.asarray(rng.normal(size=(6, 3)))
    b = a @ jnp.asarray(Rotation.random(random_state=2).as_matrix()).T + 0.1 * rng.normal(
        size=(6, 3)
    )

    def f(target):
        R, t, _ = rigid_fit(a, target)
        return jnp.concatenate([R.reshape(-1), t])

    jf = jax.jacfwd(f)(b)
    jr = jax.jacrev(f)(b)
    f = jax.jit(f)  # one compile for the 36 evaluations of the differences
    h = 1e-6
    fd = np.zeros_like(jf)
    for i in range(6):
        for j in range(3):
            e = np.zeros((6, 3))
            e[i, j] = h
            fd[:, i, j] = (f(b + e) - f(b - e)) / (2 * h)
    np.testing.assert_allclose(jf, jr, atol=1e-10)
    np.testing.assert_allclose(jf, fd, atol=1e-7)
    line = jnp.asarray(np.outer(np.arange(4.0), [1.0, 0.0, 0.0]))
    g = jax.jit(jax.grad(lambda x: jnp.sum(rigid_fit(x, x + 1.0)[0] ** 2)))(line)
    assert np.all(np.isfinite(g))


# --- rotation measures ----------------------------------------------------------------------


def test_rotation_error_is_the_papers_quaternion_distance():
    rots = Rotation.random(20, random_state=4)
    ref = Rotation.random(20, random_state=5)
    q0, q = ref.as_quat(), rots.as_quat()  # scalar last; the dot product does not care
    paper = 2 * np.arccos(np.clip(np.abs(np.sum(q0 * q, -1)), 0, 1))
    ours = rotation_error(jnp.asarray(rots.as_matrix()), jnp.asarray(ref.as_matrix()))
    np.testing.assert_allclose(ours, paper, atol=1e-9)
    # Small angles keep their precision (arccos of a number near 1 would not).
    small = Rotation.from_rotvec([3e-10, -4e-10, 0.0]).as_matrix() @ ref.as_matrix()[0]
    err = rotation_error(jnp.asarray(small), jnp.asarray(ref.as_matrix()[0]))
    assert float(err) == pytest.approx(5e-10, rel=1e-3)
    assert float(translation_error(jnp.array([1.0, 2, 3]), jnp.array([1.0, 2, 5]))) == 2.0


def test_quaternion_from_matrix_matches_scipy():
    rots = Rotation.random(50, random_state=6)
    # Include rotations by nearly π, where the trace pivot fails.
    rots = Rotation.concatenate([rots, Rotation.from_rotvec([[np.pi - 1e-9, 0, 0]])])
    q = jax.vmap(quaternion_from_matrix)(jnp.asarray(rots.as_matrix()))
    ref = rots.as_quat()[:, [3, 0, 1, 2]]
    ref = np.where(ref[:, :1] < 0, -ref, ref)
    np.testing.assert_allclose(np.abs(np.sum(np.asarray(q) * ref, -1)), 1.0, atol=1e-12)


# --- synthetic camera rigs ------------------------------------------------------------------


def test_random_camera_rig_truth():
    """Truth in camera 0's frame, orthonormal rotations, and every noise-free contour point's
    ray at the sphere's half-angle from its centre's ray (NumPy ray geometry). The noise-free
    rig of `accuracy_runs` (its compilation shared)."""
    rig = jax.tree_util.tree_map(lambda a: a[0], accuracy_rigs())
    assert bool(rig.ok)
    R, t, K = np.asarray(rig.R), np.asarray(rig.t), np.asarray(rig.K)
    np.testing.assert_allclose(R[0], np.eye(3), atol=1e-14)
    np.testing.assert_allclose(t[0], 0.0, atol=1e-14)
    np.testing.assert_allclose(
        R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    world = np.asarray(rig.centres)
    pts = np.asarray(rig.points)
    w, h = np.asarray(rig.image_size)
    assert pts[..., 0].min() > 0 and pts[..., 0].max() < w - 1
    assert pts[..., 1].min() > 0 and pts[..., 1].max() < h - 1
    for c in range(5):
        cam = world @ R[c].T + t[c]
        np.testing.assert_allclose(np.asarray(rig.centres_camera[c]), cam, atol=1e-12)
        rays = (
            np.concatenate([pts[c], np.ones(pts[c].shape[:-1] + (1,))], -1) @ np.linalg.inv(K[c]).T
        )
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        axis = cam / np.linalg.norm(cam, axis=-1, keepdims=True)
        angle = np.arccos(np.clip(np.sum(rays * axis[:, :, None], -1), -1, 1))
        alpha = np.arcsin(0.05 / np.linalg.norm(cam, axis=-1))
        np.testing.assert_allclose(angle, np.broadcast_to(alpha[..., None], angle.shape), atol=1e-9)
    # The camera distances to the workspace centre (the world origin of the placement).
    centres = np.asarray(camera_centres(rig.R, rig.t))
    assert np.all(np.linalg.norm(centres[1:] - centres[0], axis=-1) > 0.1)
    assert np.all((np.asarray(rig.distance) >= 1.0) & (np.asarray(rig.distance) <= 2.0))


# --- calibrate_cameras ----------------------------------------------------------------------


@functools.cache
def accuracy_rigs():
    """[noise-free, N_NOISY rigs with σ = 0.5 px]; the paper-like benchmark layout."""
    keys = jax.random.split(jax.random.PRNGKey(SEED), N_NOISY + 1)
    make = jax.vmap(lambda k, s: random_camera_rig(k, noise_px=s))
    noise = jnp.array([0.0] + [SIGMA] * N_NOISY)
    return jax.jit(make)(keys, noise)


@functools.cache
def accuracy_runs():
    """One batch: `accuracy_rigs` and a rig where camera 3 shares only two instants with
    camera 0."""
    rigs = accuracy_rigs()
    assert bool(jnp.all(rigs.ok))
    # The degenerate rig: rig 1's data, camera 0 sees instants 0–1 only... camera 3 sees 2–9.
    mask = np.array(rigs.mask)
    bad = mask[1].copy()
    bad[0, 2:] = False
    bad[3, :2] = False
    points = jnp.concatenate([rigs.points, rigs.points[1:2]])
    mask = jnp.concatenate([jnp.asarray(mask), jnp.asarray(bad)[None]])
    out = calibrate_cameras_batch(points, mask, radii=rigs.radii[0])
    return rigs, jax.tree_util.tree_map(np.asarray, out)


def errors(out, rigs, i, single=False):
    R = out.R_single[i] if single else out.R[i]
    t = out.t_single[i] if single else out.t[i]
    K = out.single.K[i] if single else out.K[i]
    rot = np.asarray(rotation_error(jnp.asarray(R), rigs.R[i]))[1:]
    dt = np.asarray(translation_error(jnp.asarray(t), rigs.t[i]))[1:]
    fx = np.abs(K[:, 0, 0] / np.asarray(rigs.K[i, :, 0, 0]) - 1)
    return (
        rot,
        dt / np.asarray(rigs.distance[i, 1:]),
        dt / np.linalg.norm(rigs.t[i, 1:], axis=-1),
        fx,
    )


def test_noise_free_rig_is_exact():
    rigs, out = accuracy_runs()
    assert np.all(out.status[0] == Status.OK)
    rot, _, rel, fx = errors(out, rigs, 0)
    assert rot.max() <= 1e-8
    assert rel.max() <= 1e-8
    assert fx.max() <= 1e-8
    np.testing.assert_allclose(out.R[0, 0], np.eye(3), atol=0)
    np.testing.assert_allclose(out.t[0, 0], 0.0, atol=0)
    np.testing.assert_allclose(out.centres[0], rigs.centres[0], atol=1e-9)
    np.testing.assert_allclose(out.K[0], rigs.K[0], rtol=1e-8, atol=1e-7)
    assert np.all(out.rms_px[0] < 1e-6)


def test_noisy_rigs_reach_the_target_accuracy():
    """σ = 0.5 px: median rotation error ≤ 0.35°, median translation error ≤ 1 % of the camera
    distance (and of the baseline to camera 0); the joint refinement beats the single-camera
    calibrations it starts from."""
    rigs, out = accuracy_runs()
    noisy = range(1, N_NOISY + 1)
    assert np.all(out.status[1 : N_NOISY + 1] == Status.OK)
    joint = [np.concatenate(x) for x in zip(*(errors(out, rigs, i) for i in noisy), strict=True)]
    single = [
        np.concatenate(x) for x in zip(*(errors(out, rigs, i, True) for i in noisy), strict=True)
    ]
    rot, dist_rel, base_rel, fx = joint
    print(
        "\nmedian rotation (deg), translation (% distance), translation (% baseline), fx (%)\n"
        f"  single linear + rigid fit: {np.degrees(np.median(single[0])):.3f} "
        f"{100 * np.median(single[1]):.2f} {100 * np.median(single[2]):.2f} "
        f"{100 * np.median(single[3]):.2f}\n"
        f"  joint:                     {np.degrees(np.median(rot)):.3f} "
        f"{100 * np.median(dist_rel):.2f} {100 * np.median(base_rel):.2f} "
        f"{100 * np.median(fx):.2f}"
    )
    assert np.degrees(np.median(rot)) <= 0.35
    assert np.median(dist_rel) <= 0.01
    assert np.median(base_rel) <= 0.01
    assert np.median(rot) < 0.5 * np.median(single[0])
    assert np.median(dist_rel) < 0.5 * np.median(single[1])
    assert np.median(fx) < np.median(single[3])


def test_reported_std_matches_errors():
    """The reported 1-σ values describe the actual errors: normalised errors of fx and of the
    camera position have an RMS within a factor of 2 of 1 over the noisy rigs."""
    rigs, out = accuracy_runs()
    noisy = slice(1, N_NOISY + 1)
    z_fx = (out.K[noisy, :, 0, 0] - np.asarray(rigs.K[noisy, :, 0, 0])) / out.std["fx"][noisy]
    dt = out.t[noisy, 1:] - np.asarray(rigs.t[noisy, 1:])
    std_t = np.stack([out.std[n][noisy, 1:] for n in ("tx", "ty", "tz")], -1)
    z_t = dt / std_t
    for z in (z_fx, z_t):
        rms = np.sqrt(np.mean(z**2))
        assert 0.5 < rms < 2.0, rms
    assert np.all(out.std["rx"][:, 0] == 0)


def test_camera_without_shared_centres_fails_alone():
    """Camera 3 shares two sphere positions with camera 0: its pose is TOO_FEW_SPHERES; the
    other cameras are still calibrated, and camera 3 keeps its single-camera intrinsics."""
    rigs, out = accuracy_runs()
    i = N_NOISY + 1
    assert out.pose_status[i, 3] == Status.TOO_FEW_SPHERES
    assert out.status[i, 3] == Status.TOO_FEW_SPHERES
    assert out.single.status[i, 3] == Status.OK
    assert np.all(out.status[i, [0, 1, 2, 4]] == Status.OK)
    np.testing.assert_allclose(out.K[i, 3], out.single.K[i, 3])
    rot = np.asarray(rotation_error(jnp.asarray(out.R[i]), rigs.R[1]))[[1, 2, 4]]
    assert np.degrees(rot).max() < 2.0
    for leaf in jax.tree_util.tree_leaves(out):
        assert np.all(np.isfinite(leaf[i]))


def test_camera_centres_property():
    rigs, out = accuracy_runs()
    np.testing.assert_allclose(out.camera_centres[0], np.asarray(rigs.camera_centres[0]), atol=1e-9)


# --- calibrate_cameras with distortion ------------------------------------------------------


N_DISTORTED = 2
DISTORTED = dict(n_cameras=5, n_positions=10, n_spheres=3, n_points=200)
"""The benchmark layout. (On smaller rigs, 6 positions × 100 points, the per-point joint problem
sometimes stops at its step limit: NOT_CONVERGED, correctly reported, an open item.)"""


@functools.cache
def distortion_runs():
    """One batch: [a noise-free rig, N_DISTORTED rigs with σ = 0.5 px], every camera with its
    own k1 ∈ [−0.25, −0.1], k2 ∈ [−0.02, 0.05]."""
    n = N_DISTORTED + 1
    keys = jax.random.split(jax.random.PRNGKey(SEED + 1), 24).reshape(8, 3, 2)[:n]

    def make(k, s):
        d = jnp.stack(
            [
                jax.random.uniform(k[1], (5,), minval=-0.25, maxval=-0.1),
                jax.random.uniform(k[2], (5,), minval=-0.02, maxval=0.05),
            ],
            -1,
        )
        return random_camera_rig(k[0], **DISTORTED, noise_px=s, dist=d)

    noise = jnp.array([0.0] + [SIGMA] * (n - 1))
    rigs = jax.jit(jax.vmap(make))(keys, noise)
    assert bool(jnp.all(rigs.ok))
    out = calibrate_cameras_batch(rigs.points, rigs.mask, radii=rigs.radii[0], distortion=True)
    return rigs, jax.tree_util.tree_map(np.asarray, out)


def test_distorted_noise_free_rig_is_exact():
    """The staged start (joint without distortion, cone-angle k1, k2 at its K, joint per
    point) reaches the exact truth from each camera's linear K, tens of % off."""
    rigs, out = distortion_runs()
    assert np.all(out.status[0] == Status.OK) and out.converged[0]
    rot, _, rel, fx = errors(out, rigs, 0)
    assert rot.max() <= 1e-8
    assert rel.max() <= 1e-8
    assert fx.max() <= 1e-8
    np.testing.assert_allclose(out.dist[0], rigs.dist[0], atol=1e-8)
    np.testing.assert_allclose(out.centres[0], rigs.centres[0], atol=1e-9)
    assert np.all(out.rms_px[0] < 1e-6)
    # Each camera's linear K alone, from which the stages start (its focal lengths made
    # consistent across the cameras first): tens of % off.
    alone = jaxcal.calibrate_batch(rigs.points[0], rigs.mask[0], radii=rigs.radii[0])
    fx_alone = np.abs(np.asarray(alone.K)[:, 0, 0] / np.asarray(rigs.K[0, :, 0, 0]) - 1)
    assert np.nanmedian(fx_alone) > 0.2, fx_alone


def test_distorted_rigs_recover_focal_length_distortion_and_poses():
    """σ = 0.5 px with k1 = −0.1 … −0.25: every camera converges; fx lies in its reported σ
    band (normalised errors with RMS within a factor of 2 of 1, none beyond 4σ) and within
    1.5 % (each camera's linear K: tens of %; alone with distortion it is undetermined); k1
    within 4σ, median error below 0.05; rotations to 0.5°, translations to 1.5 %."""
    rigs, out = distortion_runs()
    noisy = slice(1, N_DISTORTED + 1)
    assert np.all(out.status[noisy] == Status.OK)
    assert np.all(out.converged[noisy])
    K_true, dist_true = np.asarray(rigs.K[noisy]), np.asarray(rigs.dist[noisy])
    z_fx = (out.K[noisy, :, 0, 0] - K_true[..., 0, 0]) / out.std["fx"][noisy]
    dk1 = out.dist[noisy, :, 0] - dist_true[..., 0]
    z_k1 = dk1 / out.std["k1"][noisy]
    fx = np.abs(out.K[noisy, :, 0, 0] / K_true[..., 0, 0] - 1)
    fx_single = np.abs(out.single.K[noisy, :, 0, 0] / K_true[..., 0, 0] - 1)
    rows = range(1, N_DISTORTED + 1)
    joint = [np.concatenate(x) for x in zip(*(errors(out, rigs, i) for i in rows), strict=True)]
    single = [
        np.concatenate(x) for x in zip(*(errors(out, rigs, i, True) for i in rows), strict=True)
    ]
    print(
        "\ndistortion: median rotation (deg), translation (% distance), fx (%), |dk1|\n"
        f"  single linear + rigid fit: {np.degrees(np.median(single[0])):.3f} "
        f"{100 * np.median(single[1]):.2f} {100 * np.median(fx_single):.1f}\n"
        f"  joint:                     {np.degrees(np.median(joint[0])):.3f} "
        f"{100 * np.median(joint[1]):.2f} {100 * np.median(fx):.3f} {np.median(np.abs(dk1)):.4f}"
        f"\n  RMS z: fx {np.sqrt(np.mean(z_fx**2)):.2f}, k1 {np.sqrt(np.mean(z_k1**2)):.2f}; "
        f"reported fx 1-sigma median "
        f"{100 * np.median(out.std['fx'][noisy] / out.K[noisy, :, 0, 0]):.2f} %"
    )
    for z in (z_fx, z_k1):
        assert 0.5 < np.sqrt(np.mean(z**2)) < 2.0
        assert np.abs(z).max() < 4.0
    assert fx.max() < 0.015
    # The start (each camera's linear K made consistent with the others') is about 1 % off
    # (measured 0.93 %; 10.7 % with the previous single-level search), the joint result 0.10 %.
    assert np.median(fx) < 0.2 * np.median(fx_single)
    assert np.median(np.abs(dk1)) < 0.05
    assert np.degrees(np.median(joint[0])) <= 0.5
    assert np.median(joint[1]) <= 0.015


# --- validation (raises before any compile) -------------------------------------------------


def test_eager_validation():
    pts = np.zeros((2, 3, 3, 20, 2))
    with pytest.raises(ValueError, match="radii are required"):
        calibrate_cameras(pts, radii=None)
    with pytest.raises(ValueError, match=r"shape \(C, V, S, N, 2\)"):
        calibrate_cameras(pts[0], radii=[1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="radii must have shape"):
        calibrate_cameras(pts, radii=[1.0, 1.0])
    with pytest.raises(ValueError, match="positive"):
        calibrate_cameras(pts, radii=[1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="method"):
        calibrate_cameras(pts, radii=[1.0] * 3, method="dlt")
    with pytest.raises(ValueError, match="mask must have shape"):
        calibrate_cameras(pts, np.ones((2, 3, 3, 19), bool), radii=[1.0] * 3)
    with pytest.raises(ValueError, match="shape"):
        calibrate_cameras_batch(pts, radii=[1.0] * 3)


def test_public_names():
    assert jaxcal.calibrate_cameras is calibrate_cameras
    assert jaxcal.calibrate_cameras_batch is calibrate_cameras_batch


# --- fixed intrinsics -------------------------------------------------------------------------

N_FIXED_RUNS = 16


def test_fixed_intrinsics_stay_exact_and_the_others_sigma_hold():
    """Camera 1's K given (the truth) and camera 2's principal point: both stay bit-exact with
    zero σ, over noisy copies of one rig (σ = 0.5 px, fresh noise each); the free focal lengths'
    errors over their reported σ have an RMS within a factor of 2 of 1."""
    rig = random_camera_rig(jax.random.PRNGKey(21), 3, 8, 2, 60, radius=0.08)
    assert bool(rig.ok)
    K_true = np.asarray(rig.K)
    given_K = K_true[1] * np.array([[1.001, 1, 1], [1, 0.999, 1], [1, 1, 1]])
    given_pp = K_true[2, :2, 2] + 0.3
    rng = np.random.default_rng(0)
    z = []
    for _ in range(N_FIXED_RUNS):
        points = np.asarray(rig.points) + rng.normal(0.0, SIGMA, rig.points.shape)
        out = calibrate_cameras(
            points, radii=rig.radii, K=[None, given_K, None], principal_point=[None, None, given_pp]
        )
        assert np.all(np.asarray(out.status) == Status.OK)
        K = np.asarray(out.K)
        assert np.array_equal(K[1], given_K)
        assert np.array_equal(K[2, :2, 2], given_pp)
        for name in ("fx", "fy", "skew", "u0", "v0"):
            assert float(out.std[name][1]) == 0.0
        assert float(out.std["u0"][2]) == 0.0 and float(out.std["v0"][2]) == 0.0
        assert float(out.std["rx"][1]) > 0
        z.extend((K[c, 0, 0] - K_true[c, 0, 0]) / float(out.std["fx"][c]) for c in (0, 2))
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.5 < rms < 2.0, rms


def test_fixed_intrinsics_validation():
    pts = np.zeros((2, 3, 3, 20, 2))
    with pytest.raises(ValueError, match="2 cameras"):
        calibrate_cameras(pts, radii=[1.0] * 3, K=[None])
    with pytest.raises(ValueError, match=r"camera 1: K must be"):
        calibrate_cameras(pts, radii=[1.0] * 3, K=[None, np.ones((3, 3))])
    with pytest.raises(ValueError, match="principal_point"):
        calibrate_cameras(pts, radii=[1.0] * 3, principal_point=[(1.0, np.nan), None])


def test_focal_lengths_made_consistent_across_cameras():
    """The start's focal scale from the distances between sphere centres, which every camera
    shares: a camera whose focal lengths are 60 % too long is brought back to within the
    search's final step, the exact cameras keep factor 1, a camera that sees no centre with the
    others keeps its K.
    Oracle: the rig's exact truth (noise-free linear calibrations are exact)."""
    from jaxcal._calibrate import calibrate_rig
    from jaxcal._cameras import _centres_at, _consistent_focal_lengths, _focal_offsets

    rig = random_camera_rig(jax.random.PRNGKey(4), 5, 6, 3, 64)
    radii = rig.radii
    single = jax.vmap(lambda p, m: calibrate_rig(p, m, None, radii))(rig.points, rig.mask)
    np.testing.assert_allclose(single.K, rig.K, rtol=1e-8)
    focal = (np.arange(3)[:, None] < 2) & (np.arange(3)[None, :] < 2)
    K = np.array(single.K)
    K[1] = np.where(focal, K[1] * 1.6, K[1])
    status = np.array(single.sphere_status)
    status[3, :] = Status.TOO_FEW_POINTS  # camera 3 uses no image: nothing to compare
    centres = jax.vmap(_centres_at, in_axes=(0, 0, 0, None))(
        single.conics, jnp.asarray(K), jnp.asarray(status), radii
    )
    bad = eqx.tree_at(
        lambda c: (c.K, c.centres, c.sphere_status),
        single,
        (jnp.asarray(K), centres, jnp.asarray(status)),
    )
    fixed = _consistent_focal_lengths(bad, radii)
    final = _focal_offsets()[-1]
    ratio = np.asarray(fixed.K)[:, 0, 0] / np.asarray(rig.K)[:, 0, 0]
    assert abs(np.log(ratio[1])) <= final[1] - final[0], ratio
    np.testing.assert_array_equal(np.asarray(fixed.K)[[0, 2, 4]], np.asarray(single.K)[[0, 2, 4]])
    np.testing.assert_array_equal(np.asarray(fixed.K)[3], K[3])
    # The principal point is not touched; the centres follow the new K.
    np.testing.assert_array_equal(np.asarray(fixed.K)[1, :2, 2], K[1, :2, 2])
    used = np.asarray(status[1]) == Status.OK
    np.testing.assert_allclose(
        np.asarray(fixed.centres)[1][used], np.asarray(rig.centres_camera)[1][used], rtol=0.02
    )


def test_rescued_camera_starts_at_a_consistent_focal_length():
    """A camera whose linear ω is not positive definite starts from a generic camera (a guessed
    field of view, here 0.24 of the true focal length); its focal length is then made consistent
    with the other cameras' like theirs, so the joint start is within a few per cent and the
    joint refinement needs no more steps than a rig without it (it took 41 from the guess).
    Oracle: the rig's truth (`random_camera_rig`, seed 0, rig 370 of 512: found by search)."""
    from jaxcal._cameras import _rig_start, _start_options

    key = jax.random.split(jax.random.PRNGKey(0), 512)[370]
    rig = random_camera_rig(key, noise_px=0.5)
    options = _start_options("icp", False, True, False, 100)
    start = jax.jit(functools.partial(_rig_start, **options))(rig.points, rig.mask, rig.radii)
    status = np.asarray(start.single.status)
    assert status[0] == Status.NOT_POSITIVE_DEFINITE, status
    ratio = np.asarray(start.data.K0)[:, 0, 0] / np.asarray(rig.K)[:, 0, 0]
    assert np.all(np.abs(ratio - 1) < 0.05), ratio
    assert bool(start.first.converged) and int(start.first.steps) <= 8, start.first.steps
    fx = np.asarray(start.first.K)[:, 0, 0] / np.asarray(rig.K)[:, 0, 0]
    assert np.all(np.abs(fx - 1) < 0.02), fx


def test_nanmedian_first_matches_numpy():
    """The consistent focal lengths' median of the other cameras (a min / max sorting network)
    equals `np.nanmedian` for every count of NaN among 1–6 values, ties included."""
    from jaxcal._cameras import _nanmedian_first

    rng = np.random.default_rng(4)
    for n in range(1, 7):
        x = rng.normal(size=(n, 500))
        x[:, :50] = np.round(x[:, :50])  # ties
        x[rng.random(x.shape) < 0.3] = np.nan
        x[:, -1] = np.nan  # all NaN
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            want = np.nanmedian(x, axis=0)
        got = np.asarray(jax.jit(_nanmedian_first)(jnp.asarray(x)))
        np.testing.assert_array_equal(got, want)
