"""The joint multi-camera problem: normal equations from per-image blocks, the POOR_FIT check on
the joint result, convergence on small distorted rigs, a camera that cannot be posed.

Oracles: the dense Jacobian of the residuals (`jax.jacfwd` of the direct residuals, the way the
joint problem was solved before the per-image blocks) for the step and the covariance; the
rigs' exact truth; χ²₂ for the quality statistic of good rigs.
"""

import functools
import warnings

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

from jaxcal import Status
from jaxcal._cameras import calibrate_cameras, calibrate_cameras_batch
from jaxcal._quality import POOR_FIT_THRESHOLD
from jaxcal.geometry.ellipse import fit_ellipse_geometric
from jaxcal.refine.joint import (
    JointData,
    _camera_slices,
    _ImageBlocks,
    _residuals_direct,
    joint_covariance,
)
from jaxcal.refine.refine import Layout
from jaxcal.synth.camera_rigs import random_camera_rig

SIGMA = 0.5

# --- the normal equations from per-image blocks ----------------------------------------------


def _joint_data(rig, camera_ok, hidden_centre):
    """JointData around the truth of `rig` (no calibration needed), camera `~camera_ok` left
    out and centre `hidden_centre` seen by no camera."""
    n_cameras, n_views, n_spheres, n_points = rig.points.shape[:4]
    m = n_views * n_spheres
    points = rig.points.reshape(n_cameras, m, n_points, 2)
    usable = jnp.any(rig.mask, -1).reshape(n_cameras, m) & camera_ok[:, None]
    usable = usable.at[:, hidden_centre].set(False)
    weight = (rig.mask.reshape(n_cameras, m, n_points) & usable[..., None]).astype(points.dtype)
    points = jnp.where(weight[..., None] > 0, points, 0.0)
    fits = jax.vmap(jax.vmap(fit_ellipse_geometric))(points, weight > 0)
    radius = jnp.broadcast_to(rig.radii[None, :], (n_views, n_spheres)).reshape(m)
    return JointData(
        points,
        weight,
        usable,
        fits,
        camera_ok,
        rig.K * 1.01,
        rig.dist,
        rig.R,
        rig.t,
        rig.centres.reshape(m, 3),
        radius,
        jnp.mean(rig.distance),
    )


@pytest.mark.parametrize("distortion", [False, True])
def test_block_step_and_covariance_match_the_dense_jacobian(distortion):
    """The damped step and the covariance from per-image blocks equal those from the dense
    Jacobian `[J; √λ I]` (pins of a left-out camera and of an unseen centre included), to the
    rounding their conditioning allows: a backward-stable solve of a system of condition
    number κ is exact to about κ ε relative to the solution's size. With distortion the focal
    lengths and k1, k2 are nearly collinear (κ(JᵀJ + λI) ≈ 2e9 here, κ ε ≈ 4e-7), which a
    fixed 1e-9 missed; the per-image blocks themselves equal the dense Jacobian's to 1e-15."""
    key = jax.random.PRNGKey(3)
    dist = jnp.array([-0.2, 0.03]) if distortion else None
    rig = random_camera_rig(key, 3, 4, 3, 40, noise_px=SIGMA, dist=dist)
    assert bool(rig.ok)
    camera_ok = jnp.array([True, True, False])
    data = _joint_data(rig, camera_ok, hidden_centre=5)
    layout = Layout.make((), False, False, distortion)
    n_cameras, n_images = data.usable.shape
    _, n_global = _camera_slices(n_cameras, layout.size)
    n = n_global + 3 * n_images
    y = 1e-3 * jax.random.normal(jax.random.PRNGKey(0), (n,))
    lam = 0.37
    n_res = data.points.shape[2] if distortion else 5
    solver = _ImageBlocks(
        n_global=n_global, n_cameras=n_cameras, n_images=n_images, n_res=n_res, size=layout.size
    )

    @jax.jit
    def both(y, data):
        residual = _residuals_direct(y, data, layout)
        jac = jax.jacfwd(_residuals_direct)(y, data, layout)

        def damped(d):
            tangent = jax.jvp(lambda y_: _residuals_direct(y_, data, layout), (y,), (d,))[1]
            return tangent, jnp.sqrt(lam) * d

        operator = lx.FunctionLinearOperator(damped, jax.ShapeDtypeStruct((n,), y.dtype))
        state = solver.init(operator, {})
        step = solver.compute(state, (residual, jnp.zeros(n)), {})[0]
        normal = jac.T @ jac + lam * jnp.eye(n)
        dense = jnp.linalg.solve(normal, jac.T @ residual)
        return step, dense, jac, joint_covariance(y, data, layout), jnp.linalg.cond(normal)

    step, dense, jac, cov, kappa = both(y, data)
    rounding = max(1e-9, float(kappa) * float(jnp.finfo(y.dtype).eps))
    np.testing.assert_allclose(step, dense, rtol=1e-7, atol=rounding * float(jnp.abs(dense).max()))

    full = jnp.linalg.inv(jac.T @ jac)[:n_global, :n_global]
    for c in (0, 1):
        got = cov[c]
        size = layout.size + (6 if c else 0)
        offset = _camera_slices(n_cameras, layout.size)[0][c][0]
        assert np.all(np.isfinite(got))
        # named parameters are scaled copies of the block: compare the diagonal's ratio pattern
        block = full[offset : offset + size, offset : offset + size]
        ours = _named_to_params(got, data, layout, c)
        np.testing.assert_allclose(ours, block, rtol=1e-6, atol=1e-12 * float(block.max()))


def test_fixed_intrinsics_drop_out_of_the_covariance():
    """Camera 1's K held, camera 2's principal point held: their covariance entries are zero
    and the rest equal the inverse of the reduced problem's `JᵀJ`, the dense Jacobian of the
    direct residuals without the held columns (no pins)."""
    rig = random_camera_rig(jax.random.PRNGKey(5), 3, 4, 3, 40, noise_px=SIGMA)
    assert bool(rig.ok)
    layout = Layout.make((), False, False, False)
    free = jnp.ones((3, layout.size)).at[1].set(0.0).at[2, 3:].set(0.0)
    data = _joint_data(rig, jnp.ones(3, bool), hidden_centre=5)._replace(free=free)
    n_cameras, n_images = data.usable.shape
    slices, n_global = _camera_slices(n_cameras, layout.size)
    y = 1e-3 * jax.random.normal(jax.random.PRNGKey(1), (n_global + 3 * n_images,))
    keep = np.ones(y.size, bool)
    for c, (offset, _) in enumerate(slices):
        keep[offset : offset + layout.size] = np.asarray(free[c]) > 0
    keep[n_global + 3 * 5 : n_global + 3 * 6] = False  # the unseen centre
    y = jnp.where(jnp.asarray(keep), y, 0.0)
    jac = jax.jacfwd(_residuals_direct)(y, data, layout)
    n_rows = n_cameras * n_images * 5
    reduced = np.asarray(jac)[:n_rows][:, keep]
    inverse = np.linalg.inv(reduced.T @ reduced)
    full = np.zeros((y.size, y.size))
    full[np.ix_(keep, keep)] = inverse
    cov = joint_covariance(y, data, layout)
    for c, (offset, size) in enumerate(slices):
        ours = _named_to_params(cov[c], data, layout, c)
        block = full[offset : offset + size, offset : offset + size]
        np.testing.assert_allclose(ours, block, rtol=1e-6, atol=1e-12 * float(np.abs(block).max()))
    assert np.all(np.asarray(cov[1])[:5, :] == 0) and np.all(np.asarray(cov[1])[:, :5] == 0)
    assert np.all(np.asarray(cov[2])[3:5, :] == 0)


def _named_to_params(cov_named, data, layout, c):
    """Undo `joint_covariance`'s change of variables (named parameters → `y`'s)."""
    from jaxcal.refine.refine import named_jacobian

    g = named_jacobian(data.K0[c], layout)
    n_named = g.shape[0]
    g_inv = jnp.linalg.pinv(g)
    block = g_inv @ cov_named[:n_named, :n_named] @ g_inv.T
    if c == 0:
        return block
    pose_scale = jnp.concatenate([jnp.ones(3), jnp.full(3, data.scale)])
    full_g = jax.scipy.linalg.block_diag(g, jnp.diag(pose_scale))
    full_inv = jnp.linalg.pinv(full_g)
    return full_inv @ cov_named @ full_inv.T


# --- POOR_FIT on the joint result -------------------------------------------------------------

SMALL = dict(n_cameras=3, n_positions=6, n_spheres=3, n_points=80)
N_GOOD = 24
STRETCH = (1, 2, 1)
"""Camera, view and sphere of the stretched contour."""


def _stretch(points, mask, c, v, s, factor=1.06):
    """Stretch one contour by `factor` along x about its centroid."""
    points = np.array(points)
    p = points[c, v, s]
    use = np.asarray(mask)[c, v, s]
    centre = p[use].mean(0)
    p[:, 0] = centre[0] + factor * (p[:, 0] - centre[0])
    points[c, v, s] = p
    return jnp.asarray(points)


@functools.cache
def poor_fit_runs():
    """One batch: N_GOOD good rigs (σ = 0.5 px) and rig 0 again with one stretched contour."""
    keys = jax.random.split(jax.random.PRNGKey(11), N_GOOD)
    rigs = jax.jit(jax.vmap(lambda k: random_camera_rig(k, **SMALL, noise_px=SIGMA)))(keys)
    assert bool(jnp.all(rigs.ok))
    bad = _stretch(rigs.points[0], rigs.mask[0], *STRETCH)
    points = jnp.concatenate([rigs.points, bad[None]])
    mask = jnp.concatenate([rigs.mask, rigs.mask[:1]])
    out = calibrate_cameras_batch(points, mask, radii=rigs.radii[0])
    return rigs, jax.tree_util.tree_map(np.asarray, out)


def test_joint_poor_fit_flags_a_stretched_contour_only():
    """A contour stretched by 6 % in one camera is flagged (that image only, that camera
    POOR_FIT); on good rigs the statistic behaves as χ²₂ (mean near 2) and no camera of the
    good rigs is flagged (false alarms ≤ 1 %)."""
    _, out = poor_fit_runs()
    good = slice(0, N_GOOD)
    excess = out.fit_excess[good]
    used = excess != 0
    print(
        f"\njoint fit_excess on good rigs: mean {excess[used].mean():.2f}, "
        f"99.9 % {np.quantile(excess[used], 0.999):.1f}, max {excess[used].max():.1f}; "
        f"stretched image {out.fit_excess[N_GOOD][STRETCH]:.0f}"
    )
    assert 1.0 < excess[used].mean() < 4.0
    flagged = np.mean(np.any(excess > POOR_FIT_THRESHOLD, axis=(-1, -2)))
    assert flagged <= 0.01
    assert np.all(out.status[good] == Status.OK)
    bad = out.fit_excess[N_GOOD]
    assert bad[STRETCH] > POOR_FIT_THRESHOLD
    others = np.ones(bad.shape, bool)
    others[STRETCH] = False
    assert np.all(bad[others] <= POOR_FIT_THRESHOLD)
    assert out.status[N_GOOD, STRETCH[0]] == Status.POOR_FIT
    assert np.all(np.delete(out.status[N_GOOD], STRETCH[0]) == Status.OK)


# --- the eager API: a stretched contour, a camera that cannot be posed -----------------------


def test_eager_warns_of_poor_fit_and_of_a_camera_that_cannot_be_posed():
    """Camera 2 shares two instants with camera 0 (TOO_FEW_SPHERES): named in a warning and
    left out, the others calibrated; camera 1's stretched contour is named by camera, view and
    sphere."""
    rigs, _ = poor_fit_runs()
    points = _stretch(rigs.points[0], rigs.mask[0], *STRETCH)
    mask = np.array(rigs.mask[0])
    mask[0, 2:] = False  # camera 0 sees instants 0-1, camera 2 instants 2-5
    mask[2, :2] = False
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = calibrate_cameras(points, mask, radii=rigs.radii[0])
    messages = [str(w.message) for w in caught]
    assert any("camera 2: TOO_FEW_SPHERES" in m and "left out" in m for m in messages), messages
    c, v, s = STRETCH
    assert any("POOR_FIT" in m and f"camera {c} view {v} sphere {s}" in m for m in messages)
    assert out.status[2] == Status.TOO_FEW_SPHERES
    assert out.status[1] == Status.POOR_FIT
    assert out.status[0] == Status.OK
    assert np.all(np.isfinite(np.asarray(out.K)))


# --- convergence on small distorted rigs -----------------------------------------------------

SMALL_DISTORTED = dict(n_cameras=5, n_positions=6, n_spheres=3, n_points=100)


def test_small_distorted_rigs_converge():
    """Four rigs of 6 positions × 100 points, every camera with its own k1 ∈ [−0.25, −0.1]:
    the per-point joint problem converges on every rig, fx and k1 within 4 σ of the truth."""
    keys = jax.random.split(jax.random.PRNGKey(8), 24).reshape(8, 3, 2)[:4]

    def make(k):
        d = jnp.stack(
            [
                jax.random.uniform(k[1], (5,), minval=-0.25, maxval=-0.1),
                jax.random.uniform(k[2], (5,), minval=-0.02, maxval=0.05),
            ],
            -1,
        )
        return random_camera_rig(k[0], **SMALL_DISTORTED, noise_px=SIGMA, dist=d)

    rigs = jax.jit(jax.vmap(make))(keys)
    assert bool(jnp.all(rigs.ok))
    out = calibrate_cameras_batch(rigs.points, rigs.mask, radii=rigs.radii[0], distortion=True)
    out = jax.tree_util.tree_map(np.asarray, out)
    z_fx = (out.K[..., 0, 0] - np.asarray(rigs.K[..., 0, 0])) / out.std["fx"]
    z_k1 = (out.dist[..., 0] - np.asarray(rigs.dist[..., 0])) / out.std["k1"]
    print(f"\nsteps {out.steps}, max |z| fx {np.abs(z_fx).max():.2f}, k1 {np.abs(z_k1).max():.2f}")
    assert np.all(out.converged)
    assert np.all(out.status == Status.OK)
    assert np.abs(z_fx).max() < 4.0
    assert np.abs(z_k1).max() < 4.0
