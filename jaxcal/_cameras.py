"""Several cameras seeing the same spheres: relative poses and a joint refinement (Section III.F).

Pipeline for one rig of `C` cameras, `V` instants and `S` spheres:

1. every camera alone: `calibrate_rig` (linear start, refinement of its K and the sphere
   centres in its frame; metric centres `X = (r / sin α) · axis`, DESIGN);
2. the pose of every camera relative to camera 0 from the centres both saw, by a least-squares
   rigid fit (`jaxcal._pose.rigid_fit`, Horn / Kabsch), and world centres as the mean of the
   cameras' centres mapped into camera 0's frame;
3. one Levenberg–Marquardt refinement of every camera's intrinsics (and k1, k2), every pose but
   camera 0's (the world frame) and every world sphere centre, on the same pixel residual as the
   single-camera refinement: the 5 whitened ellipse-statistics residuals of each sphere image
   without distortion, one Sampson distance per contour point with it (`jaxcal._refine`).
   With distortion this is staged: first the joint problem without it (statistics), then each
   camera's cone-angle k1, k2 at the joint K, then the per-point joint problem from there.

Each image's residuals depend on its camera's parameters and on one world centre, so the normal
equations are arrow-shaped with the cameras as the global block (`C × intrinsics + 6 (C − 1)`)
and 3 × 3 blocks per world centre; the steps go through its Schur complement. The Jacobian's
non-zero blocks come from `jacfwd` of one image, vmapped over the images (a `custom_jvp` on the
residual), not from `jacfwd` of the whole problem. One camera alone
determines its focal length poorly (the sphere's depth absorbs it); several cameras seeing the
same centres do not share that freedom, which is what the joint problem gains.

Scale is fixed by the radii: a sphere image gives its centre's distance in radius units.
"""

import functools
import warnings
from collections.abc import Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._calibrate import Calibration, calibrate_rig
from ._devices import map_rigs
from ._inputs import as_points, check_chunk, check_options, raise_for_status
from ._parameters import POSE_NAMES
from ._prepare import generic_camera
from ._quality import POOR_FIT_THRESHOLD, fit_excess, sphere_ssr
from ._status import Status
from .geometry.ellipse import fit_ellipse_geometric
from .geometry.pose import camera_centres, rigid_fit
from .geometry.sphere import centre_from_conic
from .refine.joint import JointData, JointResult, joint_covariance, refine_joint
from .refine.refine import (
    UNDETERMINED_RELATIVE_STD,
    Layout,
    init_distortion,
    is_undetermined,
    point_geometry,
    point_residuals,
)

PER_POINT_STEPS = 4
"""The per-point joint stage (with distortion) may take this many times `max_steps`. On small
rigs (6 positions × 100 points) its Gauss–Newton convergence is linear and slow, since the
focal lengths and k1, k2 are only weakly separated, and optimistix's Cauchy test asks every
residual to change by less than ~1e-7 px: measured 1 of 4 such rigs at the 100-step limit
(with values within 1 σ), the same rig's statistics stage converging in 226 steps. A step costs
little (per-image blocks), and converged rigs stop early."""

_POOR_FIT = tuple(s for s in Status if s.name == "POOR_FIT")

_USABLE_SINGLE = (Status.OK, Status.UNDETERMINED, Status.NOT_CONVERGED, *_POOR_FIT)
"""Single-camera outcomes whose K is still a start for the joint problem (one camera alone
often leaves its focal length undetermined: that is what the joint problem fixes; its linear K
fits distorted contours poorly, which the joint problem with distortion fixes)."""

_IMAGE_USED = (Status.OK, *_POOR_FIT)
"""Sphere-image statuses whose centre and contour the joint problem uses (a poor fit of one
camera's linear K is no verdict on the image)."""


class RigCalibration(eqx.Module):
    """Result of a multi-camera calibration. With `calibrate_cameras_batch` every field has a
    leading rig axis `B`. Poses are camera-from-world, `x_cam = R x_world + t`, and the world
    frame is camera 0's (x right, y down, z forward; units of the radii)."""

    K: Float[Array, "*B C 3 3"]
    """Intrinsics of every camera, pixels."""
    dist: Float[Array, "*B C 2"]
    """Radial distortion `(k1, k2)` of every camera; zeros unless estimated."""
    R: Float[Array, "*B C 3 3"]
    """Camera-from-world rotations, `R[0] = I`."""
    t: Float[Array, "*B C 3"]
    """Camera-from-world translations, `t[0] = 0`."""
    centres: Float[Array, "*B V S 3"]
    """Sphere centres in the world frame; zeros where no usable camera saw the sphere."""
    status: Int[Array, "*B C"]
    """`Status` of every camera, the first failure in pipeline order: its own calibration's
    (any single-camera status but `UNDETERMINED` / `NOT_CONVERGED`, which only mean that one
    camera alone does not fix its focal length); then its pose fit's, which reuses two
    single-camera codes rather than adding pose-specific ones: `TOO_FEW_SPHERES` (fewer than 3
    sphere centres seen by both it and camera 0, or camera 0 itself failed) and
    `DEGENERATE_CONFIGURATION` (those centres are collinear or coincide), as in `pose_status`;
    then the joint refinement's (`NOT_CONVERGED`: step limit, non-finite values or
    undistortion that failed; `UNDETERMINED`: a focal length's relative σ above 5 %;
    `POOR_FIT`: one of its images' `fit_excess` above `POOR_FIT_THRESHOLD`, where it was
    otherwise `OK` or `UNDETERMINED`). A camera
    that failed before the joint refinement keeps its single-camera K and the rigid-fit pose
    (identity where the fit failed) and is left out of the joint problem."""
    rms_px: Float[Array, "*B C"]
    """RMS pixel distance of every camera's used contour points to the predicted sphere images."""
    fit_excess: Float[Array, "*B C V S"]
    """The quality statistic of every camera's sphere images under the joint model, as
    `Calibration.fit_excess` (`jaxcal._quality`): the image's squared residual to its sphere
    image under the camera's joint K (and k1, k2), pose and the world centre, minus that to
    its own ellipse fit, over the image's σ̂²; ≈ χ²₂ for a true sphere image. Above
    `POOR_FIT_THRESHOLD` the camera is `POOR_FIT`. 0 for images not used and without the joint
    refinement."""
    std: dict[str, Float[Array, "*B C"]]
    """1-σ standard deviations per camera of the estimated intrinsics (`"fx"`, …, `"k2"`) and the
    pose (`POSE_NAMES`; zero for camera 0), from σ̂² (JᵀJ)⁻¹ of the joint problem."""
    cov: Float[Array, "*B C n n"]
    """Per camera, the covariance of `parameter_names` (the camera's block of the joint one)."""
    single: Calibration
    """Every camera calibrated alone (leading axis `C`): its linear calibration, refined with
    `refine_single=True`; with the joint refinement, its focal lengths then scaled to agree
    with the other cameras' (the joint problem's start, `_consistent_focal_lengths`)."""
    R_single: Float[Array, "*B C 3 3"]
    """Poses from the single-camera centres by the rigid fit, before the joint refinement."""
    t_single: Float[Array, "*B C 3"]
    pose_status: Int[Array, "*B C"]
    """`Status` of each camera's rigid fit to camera 0."""
    converged: Bool[Array, " *B"]
    """Whether the joint refinement met its tolerance."""
    steps: Int[Array, " *B"]
    """Levenberg–Marquardt steps of the joint refinement."""
    names: tuple[str, ...] = eqx.field(static=True, default=())
    """The names of `cov`'s rows, in order."""

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return self.names

    @property
    def camera_centres(self) -> Float[Array, "*B C 3"]:
        """Camera centres `−Rᵀ t` in the world frame (for plotting)."""
        return camera_centres(self.R, self.t)

    @property
    def camera_centres_single(self) -> Float[Array, "*B C 3"]:
        """Camera centres from the single-camera poses."""
        return camera_centres(self.R_single, self.t_single)


class FixedIntrinsics(NamedTuple):
    """Per camera, intrinsics held at given values in the joint refinement (the others free).
    A camera with a known `K` has its k1, k2 held at zero: give it undistorted points."""

    K: Float[Array, "C 3 3"]
    """Known intrinsics (pixels), used where `K_known`."""
    K_known: Bool[Array, " C"]
    principal_point: Float[Array, "C 2"]
    """Known `(u0, v0)` (pixels), used where `principal_point_known` (and not `K_known`)."""
    principal_point_known: Bool[Array, " C"]

    @classmethod
    def none(cls, n_cameras: int, dtype) -> "FixedIntrinsics":
        """Nothing fixed."""
        eye = jnp.broadcast_to(jnp.eye(3, dtype=dtype), (n_cameras, 3, 3))
        no = jnp.zeros(n_cameras, bool)
        return cls(eye, no, jnp.zeros((n_cameras, 2), dtype), no)

    def free(self, dtype) -> Array:
        """`(C, 5)` 1 for the free `fx, fy, skew, u0, v0` of every camera, 0 for the held."""
        free_k = (~self.K_known)[:, None]
        free_pp = (~self.K_known & ~self.principal_point_known)[:, None]
        return jnp.concatenate([jnp.repeat(free_k, 3, 1), jnp.repeat(free_pp, 2, 1)], 1).astype(
            dtype
        )


def _centres_at(conics, K, sphere_status, radii):
    """Sphere centres `(V, S, 3)` of one camera's used images at its intrinsics `K`."""
    q = jax.vmap(jax.vmap(centre_from_conic, in_axes=(0, None)), in_axes=(0, None))(conics, K)
    centres = q * radii[None, :, None]
    ok = jnp.isin(sphere_status, jnp.array(_IMAGE_USED)) & jnp.all(jnp.isfinite(centres), -1)
    return jnp.where(ok[..., None], centres, 0.0)


FOCAL_RANGE = 2.5
"""`_consistent_focal_lengths` tries factors from `1 / FOCAL_RANGE` to `FOCAL_RANGE` on each
camera's linear focal lengths."""

FOCAL_GRID = (13, 7, 5, 3)
"""Factors per level of `_consistent_focal_lengths`' coarse-to-fine search: the first level
spans the whole range, evenly in log; each next one spans ± the previous level's spacing around
the factor chosen there (final spacing 2.5 % in log, the last level at the spacing of the one
before it: it settles each camera against the others' final factors; the joint refinement does
the rest)."""


def _focal_offsets() -> list[np.ndarray]:
    """Per level of `FOCAL_GRID`, the log-offsets it tries around the current factor (an exact
    0 in the middle, so that a factor kept is bit-identical)."""
    offsets, half_span = [], np.log(FOCAL_RANGE)
    for n in FOCAL_GRID:
        spacing = 2 * half_span / (n - 1)
        offsets.append(spacing * np.arange(-(n // 2), n // 2 + 1))
        half_span = spacing
    return offsets


def _consistent_focal_lengths(
    single: Calibration, radii, iterations: int = 3, widen: Array | None = None
) -> Calibration:
    """Every camera's linear K with its focal lengths (fx, fy, skew) scaled so that the
    distances between its sphere centres agree with the other cameras', and its centres at it.

    A camera's linear focal length can be far off (tens of per cent, more for a camera that
    sees its spheres nearly head-on), and its centres' depths are off with it, which the rigid
    fits and the world centres inherit: the joint refinement then needs 25–30 steps where the
    median rig needs 7. The distances between the centres of one rig are the same in every
    camera's frame, and the spheres' known radius fixes their scale, so each camera's factor
    is chosen to minimise the squared log-differences of its distances to the median of the
    other cameras' (`iterations` rounds per level of the search `FOCAL_GRID`, all cameras from
    factor 1). A focal length moves a centre along its camera's line of sight only, and the
    cameras look from different directions, so even a common error of every camera shows in
    the distances (measured on `random_camera_rig`'s layout: linear fx errors of median 5.9 %,
    up to 143 %, become 0.6 %, up to 2.6 %; the joint refinement's steps per chunk of 4 rigs
    14.1 → 6.9). A camera with fewer than 3 pairs of centres shared with the others keeps the
    factor it has (from the start: its K).

    `widen` `(C,)`: per camera, a multiplier of every level's log-offsets (default 1), for a
    camera whose start may lie outside `FOCAL_RANGE` (a generic camera in place of a failed
    linear solution is off by up to 4× in focal length).
    """
    n_cameras = single.K.shape[0]
    dtype = single.K.dtype
    focal = (np.arange(3)[:, None] < 2) & (np.arange(3)[None, :] < 2)  # fx, skew, fy
    cameras = jnp.arange(n_cameras)
    # Every pair of centres once (the distances are symmetric): P = M (M − 1) / 2, as a ±1
    # matrix `(P, M)`: its product with the centres is exact (one difference of two non-zero
    # terms) and much cheaper on the CPU than gathering the pairs.
    n_centres = single.centres.shape[1] * single.centres.shape[2]
    first, second = np.triu_indices(n_centres, 1)
    pairs = np.zeros((first.size, n_centres))
    pairs[np.arange(first.size), first] = 1.0
    pairs[np.arange(first.size), second] = -1.0
    pairs = jnp.asarray(pairs, dtype)
    # Row c: the other cameras.
    others = np.array([[k for k in range(n_cameras) if k != c] for c in range(n_cameras)])

    def centres_and_slopes(factor):
        """`(C, M, 3)` centres at `factor (C,)` and their derivatives by the factor."""

        def centres(f, c):
            K = jnp.where(focal, single.K[c] * f, single.K[c])
            X = _centres_at(single.conics[c], K, single.sphere_status[c], radii)
            return X.reshape(-1, 3)

        def one(f, c):
            return jax.jvp(lambda g: centres(g, c), (f,), (jnp.ones_like(f),))

        return jax.vmap(one)(factor, cameras)

    def log_distances(factor, grid):
        """`(G, C, P)` log-distances between the centres at the factors `grid (G, C)` around
        `factor (C,)`, and which pairs every factor of a camera sees (`(C, P)`).

        A centre moves with the focal scale `f` mostly along its depth, in proportion to `f`
        (its lateral position is fixed by its image): exactly so for a small sphere, so the
        centres at every factor of a level come from their value and derivative at its middle
        factor (exact there: a factor kept is bit-identical). Measured on 512 rigs of
        `random_camera_rig`'s layout against exact centres at every factor: every rig's joint
        refinement took the same steps to the same accuracy, and the search cost a third."""
        X, dX = centres_and_slopes(factor)
        seen = jnp.all(jnp.isfinite(X), -1) & jnp.any(X != 0, -1)  # (C, M)
        dX = jnp.where(seen[..., None] & jnp.isfinite(dX), dX, 0.0)
        X_pairs = jnp.einsum("pm,cmi->cpi", pairs, X)
        dX_pairs = jnp.einsum("pm,cmi->cpi", pairs, dX)
        step = grid - factor[None, :]  # (G, C)
        diff = X_pairs[None] + step[:, :, None, None] * dX_pairs[None]  # (G, C, P, 3)
        # The squares summed by hand: a reduction over an axis of 3 is slow on the CPU.
        d2 = diff[..., 0] ** 2 + diff[..., 1] ** 2 + diff[..., 2] ** 2
        valid = seen[:, first] & seen[:, second] & jnp.all(d2 > 0, axis=0)
        return 0.5 * jnp.log(jnp.where(valid[None], d2, 1.0)), valid

    factor = jnp.ones(n_cameras, dtype)
    widen = jnp.ones(n_cameras, dtype) if widen is None else jnp.asarray(widen, dtype)
    for offsets in _focal_offsets():
        grid = factor[None, :] * jnp.exp(jnp.asarray(offsets, dtype)[:, None] * widen[None, :])
        log_d, valid = log_distances(factor, grid)
        index = jnp.full(n_cameras, len(offsets) // 2)  # the current factor
        for _ in range(iterations):
            current = jnp.where(valid, log_d[index, cameras], jnp.nan)  # (C, P)
            if n_cameras > 1:
                reference = _nanmedian_first(jnp.swapaxes(current[others], 0, 1))  # (C, P)
            else:
                reference = jnp.full_like(current, jnp.nan)
            ok = valid & jnp.isfinite(reference)
            cost = jnp.sum(jnp.where(ok[None], (log_d - reference[None]) ** 2, 0.0), axis=2)
            enough = jnp.sum(ok, axis=1) >= 3  # pairs
            index = jnp.where(enough, jnp.argmin(cost, axis=0), index)
        factor = grid[index, cameras]
    K = jnp.where(focal[None], single.K * factor[:, None, None], single.K)
    K = jnp.where(jnp.all(jnp.isfinite(K), axis=(1, 2))[:, None, None], K, single.K)
    centres_new = jax.vmap(_centres_at, in_axes=(0, 0, 0, None))(
        single.conics, K, single.sphere_status, radii
    )
    return eqx.tree_at(lambda c: (c.K, c.centres), single, (K, centres_new))


def _nanmedian_first(x: Float[Array, "n ..."]) -> Float[Array, "..."]:
    """`jnp.nanmedian(x, axis=0)` (the same values) for a short first axis: an odd–even
    transposition sort by elementwise min / max (NaN last), not `sort`, which is slow on the CPU
    for many short rows."""
    n = x.shape[0]
    count = jnp.sum(~jnp.isnan(x), axis=0)
    rows = list(jnp.where(jnp.isnan(x), jnp.inf, x))
    for sweep in range(n):
        for i in range(sweep % 2, n - 1, 2):
            lo, hi = jnp.minimum(rows[i], rows[i + 1]), jnp.maximum(rows[i], rows[i + 1])
            rows[i], rows[i + 1] = lo, hi
    # nanquantile's linear interpolation at q = 0.5 · (count − 1).
    q = 0.5 * (count - 1).astype(x.dtype)
    low, high = jnp.floor(q), jnp.ceil(q)
    high_weight = q - low
    low_weight = 1 - high_weight

    def pick(k):
        out = rows[0]
        for i in range(1, n):
            out = jnp.where(k == i, rows[i], out)
        return out

    median = pick(low) * low_weight + pick(high) * high_weight
    return jnp.where(count > 0, median, jnp.nan)


def _generic_start(points, mask, sphere_status, conics, radii):
    """`calibrate`'s generic camera (where the linear solution failed) from the used sphere
    images, and the sphere centres at that K."""
    used = jnp.isin(sphere_status, jnp.array(_IMAGE_USED))
    weight = (used[..., None] & mask).astype(points.dtype)
    count = jnp.sum(weight, axis=-1)
    centroid = jnp.sum(weight[..., None] * jnp.where(weight[..., None] > 0, points, 0.0), -2)
    centroid = centroid / jnp.maximum(count, 1.0)[..., None]
    K = generic_camera(count, centroid, count > 0)
    return K, _centres_at(conics, K, sphere_status, radii)


def _initial_poses(single: Calibration, usable_camera):
    """Rigid fits of every camera's centres to camera 0's, and the mean world centres."""
    n_cameras = single.K.shape[0]
    good = jnp.isin(single.sphere_status, jnp.array(_IMAGE_USED)) & usable_camera[:, None, None]
    good = good & jnp.all(jnp.isfinite(single.centres), -1) & jnp.any(single.centres != 0, -1)
    flat = single.centres.reshape(n_cameras, -1, 3)
    good = good.reshape(n_cameras, -1)
    fit = jax.vmap(rigid_fit, in_axes=(None, 0, 0))
    R, t, status = fit(flat[0], flat, good & good[0][None])
    dtype = flat.dtype
    R = R.at[0].set(jnp.eye(3, dtype=dtype))
    t = t.at[0].set(0.0)
    status = status.at[0].set(jnp.where(usable_camera[0], Status.OK, Status.TOO_FEW_SPHERES))
    # World centres: the mean over the posed cameras of Rᵀ (X_c − t).
    posed = good & (status == Status.OK)[:, None]
    world = jnp.einsum("cji,cmj->cmi", R, flat - t[:, None, :])
    count = jnp.sum(posed, axis=0)
    X0 = jnp.sum(jnp.where(posed[..., None], world, 0.0), 0) / jnp.maximum(count, 1)[:, None]
    return R, t, status, X0, posed


class _Start(NamedTuple):
    """What the first stage of `calibrate_cameras_rig` hands to the second: every camera alone,
    the rigid fits, the joint problem's inputs and (with `refine`) its solution without
    distortion on the ellipse statistics."""

    single: Calibration
    R0: Array
    t0: Array
    pose_status: Array
    status: Array
    posed: Array
    X0: Array
    data: JointData
    first: JointResult | None


def _rig_start(
    points, mask, radii, fixed=None, *, method, refine, refine_single, single_distortion, max_steps
):
    n_cameras, n_views, n_spheres, n_points = points.shape[:4]
    dtype = points.dtype
    radii = jnp.asarray(radii, dtype)
    m = n_views * n_spheres
    fixed = FixedIntrinsics.none(n_cameras, dtype) if fixed is None else fixed

    # Every sphere image's own geometric ellipse fit, once: the single cameras' quality check
    # and the joint problem's statistics both use it.
    use = mask & jnp.all(jnp.isfinite(points), -1)
    flat_use = use.reshape(n_cameras, m, n_points)
    flat_points = jnp.where(flat_use[..., None], points.reshape(n_cameras, m, n_points, 2), 0.0)
    fits = jax.vmap(jax.vmap(fit_ellipse_geometric))(flat_points, flat_use)
    one = functools.partial(
        calibrate_rig,
        method=method,
        refine=refine_single,
        distortion=single_distortion,
        planes="all",
    )
    ssr = fits.ssr_px.reshape(n_cameras, n_views, n_spheres)
    single = jax.vmap(lambda p, k, e: one(p, k, None, radii, ssr_ellipse=e))(points, mask, ssr)
    # A camera whose linear ω is indefinite (strong barrel distortion makes sphere images
    # round, or noise does) starts from a generic camera instead; the joint problem
    # determines it.
    rescue = single.status == Status.NOT_POSITIVE_DEFINITE
    K_generic, centres_generic = jax.vmap(_generic_start, in_axes=(0, 0, 0, 0, None))(
        points, mask, single.sphere_status, single.conics, radii
    )
    single = eqx.tree_at(
        lambda c: (c.K, c.centres),
        single,
        (
            jnp.where(rescue[:, None, None], K_generic, single.K),
            jnp.where(rescue[:, None, None, None], centres_generic, single.centres),
        ),
    )
    if refine:
        # The joint refinement's start: the cameras' focal lengths made consistent, a generic
        # camera's (a guessed field of view, 25–40 % of the true focal length seen on
        # `random_camera_rig`'s layout) over the square of the range: such a start made the
        # joint refinement crawl for 30–40 steps, and its chunk of rigs with it.
        widen = jnp.where(rescue, 2.0, 1.0).astype(dtype)
        single = _consistent_focal_lengths(single, radii, widen=widen)
    # Known intrinsics replace the linear ones, and the centres follow; a camera of known K
    # needs no linear solution of its own.
    K_fixed = jnp.where(fixed.K_known[:, None, None], fixed.K, single.K)
    pp = fixed.principal_point_known & ~fixed.K_known
    K_fixed = K_fixed.at[:, :2, 2].set(
        jnp.where(pp[:, None], fixed.principal_point, K_fixed[:, :2, 2])
    )
    changed = fixed.K_known | pp
    centres_fixed = jax.vmap(_centres_at, in_axes=(0, 0, 0, None))(
        single.conics, K_fixed, single.sphere_status, radii
    )
    single = eqx.tree_at(
        lambda c: (c.K, c.dist, c.centres),
        single,
        (
            K_fixed,
            jnp.where(fixed.K_known[:, None], 0.0, single.dist),
            jnp.where(changed[:, None, None, None], centres_fixed, single.centres),
        ),
    )
    no_linear = (Status.NOT_POSITIVE_DEFINITE, Status.DEGENERATE_CONFIGURATION)
    rescue = rescue | (fixed.K_known & jnp.isin(single.status, jnp.array(no_linear)))
    usable_single = jnp.isin(single.status, jnp.array(_USABLE_SINGLE)) | rescue
    R0, t0, pose_status, X0, posed = _initial_poses(single, usable_single)
    status = jnp.where(usable_single, pose_status, single.status)
    camera_ok = status == Status.OK

    # Inputs of the joint problem: the points each camera used.
    image_used = jnp.isin(single.sphere_status, jnp.array(_IMAGE_USED))
    image_ok = image_used.reshape(n_cameras, m) & camera_ok[:, None]
    weight = (flat_use & image_ok[..., None]).astype(dtype)
    flat_points = jnp.where(weight[..., None] > 0, flat_points, 0.0)
    radius = jnp.broadcast_to(radii[None, :], (n_views, n_spheres)).reshape(m)
    depth = jnp.linalg.norm(single.centres, axis=-1).reshape(n_cameras, m)
    scale = jnp.sum(jnp.where(image_ok, depth, 0.0)) / jnp.maximum(jnp.sum(image_ok), 1)
    scale = jnp.where(scale > 0, scale, 1.0)
    # An unused image's fit may be NaN; 0 × NaN would spoil the residuals' derivatives.
    fits = jax.tree_util.tree_map(
        lambda x: jnp.where(image_ok.reshape(image_ok.shape + (1,) * (x.ndim - 2)), x, 0), fits
    )
    fits = fits._replace(scale=jnp.where(image_ok, fits.scale, 1.0))
    data = JointData(
        flat_points,
        weight,
        image_ok,
        fits,
        camera_ok,
        single.K,
        single.dist,
        R0,
        t0,
        X0.reshape(m, 3),
        radius,
        scale,
        fixed.free(dtype),
    )
    first = None
    if refine:
        # The joint problem on the ellipse statistics: the answer without distortion, and with
        # it the start of the per-point problem.
        plain = Layout.make((), False, False, False)
        first = refine_joint(data, plain, max_steps=max_steps, covariance=False)
    return _Start(single, R0, t0, pose_status, status, posed, X0, data, first)


def _joint_fit_excess(K, dist, R, t, X, data: JointData, distortion: bool):
    """`(C, M)` `fit_excess` of every used image under the joint model: Sampson distances to
    the sphere image of its world centre (through k1, k2 with `distortion`) against its own
    ellipse fit (`data.fits`)."""
    q = (jnp.einsum("cij,mj->cmi", R, X) + t[:, None, :]) / data.radius[None, :, None]
    use = data.weight > 0
    if distortion:
        geometry = jax.vmap(jax.vmap(point_geometry, in_axes=(0, None, None)))(data.points, K, dist)
        r = jax.vmap(jax.vmap(point_residuals))(q, geometry, data.weight)
        ssr = jnp.sum(jnp.where(use, r * r, 0.0), axis=-1)
    else:
        one = jax.vmap(sphere_ssr, in_axes=(0, 0, 0, None))
        ssr = jax.vmap(one)(q, data.points, use, K)
    count = jnp.sum(use, axis=-1).astype(ssr.dtype)
    excess = fit_excess(ssr, data.fits.ssr_px, count)
    return jnp.where(data.usable, excess, 0.0)


@functools.partial(jax.jit, static_argnames=("distortion",))
def _images_fit_excess(rig: RigCalibration, points, mask, radii, distortion: bool):
    """`(C, V, S)` `fit_excess` of every sphere image in `points (C, V, S, N, 2)` / `mask` under
    the calibrated rig, whether the joint refinement used it or not (0 where fewer than 5
    points); `radii (S,)`. For re-admitting images left out as outliers."""
    n_cameras, n_views, n_spheres, n_points = points.shape[:4]
    m = n_views * n_spheres
    use = (mask & jnp.all(jnp.isfinite(points), -1)).reshape(n_cameras, m, n_points)
    flat = jnp.where(use[..., None], points.reshape(n_cameras, m, n_points, 2), 0.0)
    fits = jax.vmap(jax.vmap(fit_ellipse_geometric))(flat, use)
    usable = jnp.sum(use, -1) >= 5
    radius = jnp.broadcast_to(radii[None, :], (n_views, n_spheres)).reshape(m)
    data = JointData(
        flat, use.astype(flat.dtype), usable, fits, None, None, None, None, None, None, radius, None
    )
    X = rig.centres.reshape(m, 3)
    excess = _joint_fit_excess(rig.K, rig.dist, rig.R, rig.t, X, data, distortion)
    return jnp.where(jnp.isfinite(excess), excess, 0.0).reshape(n_cameras, n_views, n_spheres)


def _rig_finish(start: _Start, *, distortion, refine, max_steps) -> RigCalibration:
    single, R0, t0, pose_status, status, posed, X0, data, first = start
    n_cameras, m = data.usable.shape
    n_views, n_spheres = single.centres.shape[1:3]
    dtype = data.K0.dtype
    camera_ok = data.camera_ok
    layout = Layout.make((), False, False, distortion)
    names = layout.estimated + POSE_NAMES

    if refine:
        if distortion:
            # Staged start (DESIGN, "Distortion and the focal length"): a camera's linear K
            # under distortion is 25–80 % off and the cone-angle k1, k2 at it go wild, but the
            # joint problem without distortion (stage 1) already fixes every focal length and
            # pose to within the distortion's bias. (2) Each camera's k1, k2 by the cone-angle
            # loss at that K; (3) the per-point joint problem with distortion from there.
            good = (
                jnp.all(jnp.isfinite(first.K), axis=(-1, -2))
                & jnp.all(jnp.isfinite(first.R), axis=(-1, -2))
                & jnp.all(jnp.isfinite(first.t), axis=-1)
                & jnp.all(jnp.isfinite(first.X))
            )
            K1 = jnp.where(good[:, None, None], first.K, data.K0)
            R1 = jnp.where(good[:, None, None], first.R, data.R0)
            t1 = jnp.where(good[:, None], first.t, data.t0)
            X1 = jnp.where(jnp.all(good), first.X, data.X0)
            dist1, _ = jax.vmap(init_distortion)(data.points, data.weight, data.usable, K1)
            # A camera of known K keeps k1, k2 = 0 (fx is free exactly when K is unknown).
            free_dist = jnp.repeat(data.free[:, :1], 2, axis=1)
            dist1 = jnp.where(jnp.isfinite(dist1) & (free_dist > 0), dist1, 0.0)
            free = jnp.concatenate([data.free, free_dist], axis=1)
            data = data._replace(K0=K1, dist0=dist1, R0=R1, t0=t1, X0=X1, free=free)
            result = refine_joint(data, layout, max_steps=PER_POINT_STEPS * max_steps)
        else:
            result = first._replace(cov=first.sigma2 * joint_covariance(first.y, data, layout))
        finite = (
            jnp.all(jnp.isfinite(result.K))
            & jnp.all(jnp.isfinite(result.cov))
            & jnp.all(jnp.isfinite(result.X))
            & jnp.all(jnp.isfinite(result.t))
        )
        ok = finite & camera_ok
        K = jnp.where(ok[:, None, None], result.K, single.K)
        dist = jnp.where(ok[:, None], result.dist, single.dist)
        R = jnp.where(ok[:, None, None], result.R, R0)
        t = jnp.where(ok[:, None], result.t, t0)
        seen = jnp.any(data.usable, axis=0).reshape(n_views, n_spheres)
        X = jnp.where(finite, result.X, X0).reshape(n_views, n_spheres, 3)
        centres = jnp.where(seen[..., None], X, 0.0)
        cov = jnp.where(ok[:, None, None], result.cov, 0.0)
        rms = jnp.where(ok, result.rms_px, single.rms_px)
        stalled = ~(result.converged & result.undistorted_ok) | ~finite
        status = jnp.where(camera_ok & stalled, Status.NOT_CONVERGED, status)
        camera_std = {n: jnp.sqrt(cov[:, i, i]) for i, n in enumerate(layout.estimated)}
        undetermined = jax.vmap(is_undetermined)(K, camera_std)
        status = jnp.where((status == Status.OK) & undetermined, Status.UNDETERMINED, status)
        excess = _joint_fit_excess(K, dist, R, t, X.reshape(-1, 3), data, distortion)
        excess = jnp.where(ok[:, None], excess, 0.0).reshape(n_cameras, n_views, n_spheres)
        poor = jnp.any(excess > POOR_FIT_THRESHOLD, axis=(1, 2))
        fitted = (status == Status.OK) | (status == Status.UNDETERMINED)
        status = jnp.where(fitted & poor, Status.POOR_FIT, status)
        converged, steps = result.converged, result.steps
    else:
        K, dist, R, t = single.K, single.dist, R0, t0
        centres = jnp.where(jnp.any(posed, 0)[:, None], X0, 0.0)
        centres = centres.reshape(n_views, n_spheres, 3)
        cov = jnp.zeros((n_cameras, len(names), len(names)), dtype)
        rms = single.rms_px
        excess = jnp.zeros((n_cameras, n_views, n_spheres), dtype)
        converged, steps = jnp.array(True), jnp.array(0)
    std = {name: jnp.sqrt(jnp.maximum(cov[:, i, i], 0.0)) for i, name in enumerate(names)}
    return RigCalibration(
        K=K,
        dist=dist,
        R=R,
        t=t,
        centres=centres,
        status=status,
        rms_px=rms,
        fit_excess=excess,
        std=std,
        cov=cov,
        single=single,
        R_single=R0,
        t_single=t0,
        pose_status=pose_status,
        converged=converged,
        steps=steps,
        names=names,
    )


def _start_options(method, distortion, refine, refine_single, max_steps):
    """The first stage's options: it never estimates distortion in the joint problem, so
    `distortion=True` and `False` share it (and its compilation)."""
    return dict(
        method=method,
        refine=refine,
        refine_single=refine_single,
        # Without the joint refinement, distortion can only come from each camera alone.
        single_distortion=distortion and (refine_single or not refine),
        max_steps=max_steps,
    )


def _finish_options(options):
    return dict(
        distortion=options["distortion"], refine=options["refine"], max_steps=options["max_steps"]
    )


def calibrate_cameras_rig(
    points: Float[Array, "C V S N 2"],
    mask: Bool[Array, "C V S N"],
    radii: Float[Array, " S"],
    fixed: FixedIntrinsics | None = None,
    **options,
) -> RigCalibration:
    """Multi-camera calibration of one rig as a pure, jittable, vmappable function. Never raises
    on data. `mask` is required; `fixed` holds some cameras' intrinsics (None: all free); the
    keyword arguments (`method`, `distortion`, `refine`, `refine_single`, `max_steps`) and their
    defaults are `calibrate_cameras`'."""
    unknown = set(options) - set(_DEFAULTS)
    if unknown:
        raise TypeError(f"calibrate_cameras_rig: unknown options {sorted(unknown)}")
    options = {**_DEFAULTS, **options}
    start = _rig_start(points, mask, radii, fixed, **_start_options(**options))
    return _rig_finish(start, **_finish_options(options))


# --- public entry points --------------------------------------------------------------------

_START = ("method", "refine", "refine_single", "single_distortion", "max_steps")
_FINISH = ("distortion", "refine", "max_steps")

# Two compilations per call, so that `distortion=True` reuses the first stage compiled for
# `distortion=False` (the same batch shapes), and pays only for its own second stage.


@functools.partial(jax.jit, static_argnames=_START)
def _one_start(points, mask, radii, fixed, **options):
    return _rig_start(points, mask, radii, fixed, **options)


@functools.partial(jax.jit, static_argnames=_FINISH)
def _one_finish(start, **options):
    return _rig_finish(start, **options)


@functools.partial(jax.jit, static_argnames=_START + ("radii_axis",))
def _many_start(points, mask, radii, radii_axis, **options):
    fn = functools.partial(_rig_start, **options)
    return jax.vmap(fn, in_axes=(0, 0, radii_axis))(points, mask, radii)


@functools.partial(jax.jit, static_argnames=_FINISH)
def _many_finish(start, **options):
    return jax.vmap(functools.partial(_rig_finish, **options))(start)


def _one(points, mask, radii, fixed, **options):
    start = _one_start(points, mask, radii, fixed, **_start_options(**options))
    return _one_finish(start, **_finish_options(options))


def _many(points, mask, radii, radii_axis, **options):
    start = _many_start(points, mask, radii, radii_axis, **_start_options(**options))
    return _many_finish(start, **_finish_options(options))


def _check(points, mask, radii, method, batch: bool):
    check_options(method, "all", ())
    arr = np.asarray(points) if not isinstance(points, jax.Array) else points
    ndim = 6 if batch else 5
    want = "(B, C, V, S, N, 2)" if batch else "(C, V, S, N, 2)"
    if arr.ndim != ndim or arr.shape[-1] != 2:
        hint = " (one camera? use calibrate)" if arr.ndim == ndim - 1 else ""
        raise ValueError(f"points must have shape {want}, got {tuple(arr.shape)}{hint}")
    lead = arr.shape[:1] if batch else ()
    if mask is not None and jnp.shape(mask) != arr.shape[:-1]:
        raise ValueError(
            f"mask must have shape {tuple(arr.shape[:-1])}, got {tuple(jnp.shape(mask))}"
        )
    pts, m = as_points(arr, mask, batch=True, leading=ndim - 4)
    if radii is None:
        raise ValueError("radii are required: the sphere radii give the scale of the poses")
    r = jnp.asarray(radii, pts.dtype)
    n_spheres = arr.shape[-3]
    if r.shape == (n_spheres,):
        axis = None
    elif batch and r.shape == (*lead, n_spheres):
        axis = 0
    else:
        shapes = f"({n_spheres},)" + (f" or {(*lead, n_spheres)}" if batch else "")
        raise ValueError(f"radii must have shape {shapes}, got {tuple(r.shape)}")
    if not bool(jnp.all(jnp.isfinite(r) & (r > 0))):
        raise ValueError("radii must be positive and finite")
    return pts, m, r, axis


_DEFAULTS = dict(method="icp", distortion=False, refine=True, refine_single=False, max_steps=100)
"""`calibrate_cameras`' options and their defaults."""


def calibrate_cameras(
    points: Float[Array, "C V S N 2"],
    mask: Bool[Array, "C V S N"] | None = None,
    *,
    radii: Float[Array, " S"],
    method: str = "icp",
    distortion: bool = False,
    refine: bool = True,
    refine_single: bool = False,
    max_steps: int = 100,
    K: Sequence | None = None,
    principal_point: Sequence | None = None,
) -> RigCalibration:
    """Calibrate several cameras that see the same spheres: intrinsics, poses and centres.

    **Arguments:**

    - `points`: `(C, V, S, N, 2)` pixel contour samples: camera `c` sees sphere `s` at instant
      `v` (the same physical sphere position for every camera). Pad ragged contours and mark
      the padding in `mask`.
    - `mask`: `(C, V, S, N)` bool, True for valid points; a sphere image whose mask is all False
      is absent (hidden, out of view). None: every point valid.
    - `radii`: `(S,)` sphere radii in world units; they set the scale of `t` and `centres`.
    - `method`: `"icp"` or `"ovp"`, each camera's linear start.
    - `distortion`: estimate every camera's k1, k2 (OpenCV's radial model) in the joint
      refinement, per-point residuals. Staged, since a camera's linear K under distortion is
      25–80 % off and the cone-angle k1, k2 at that K are no start: the joint problem without
      distortion on the ellipse statistics first (the same first stage, and compilation, as
      `distortion=False`), then each camera's cone-angle k1, k2 at the joint K, then the joint
      per-point problem. One camera alone with distortion leaves its focal length undetermined
      (DESIGN); several seeing the same centres determine it. With `refine=False` each camera's
      cone-angle k1, k2 at its linear K.
    - `refine`: the joint refinement (else the single-camera calibrations posed by rigid fits).
    - `refine_single`: refine every camera alone before posing it (`calibrate(refine=True)`),
      for comparison: the joint refinement reaches the same minimum from the linear starts, and
      the single refinements double the compile time.
    - `max_steps`: Levenberg–Marquardt steps of the joint refinement (of each stage; the
      per-point stage with distortion `PER_POINT_STEPS` times as many).
    - `K`: None, or per camera None or its known `(3, 3)` intrinsics (pixels), held fixed
      (bit-exact) while the other cameras, the poses and the centres are refined; such a
      camera's k1, k2 are held at zero, so give its points undistorted. Its `std` and `cov`
      entries of the intrinsics are zero; the others' are those of the reduced problem.
    - `principal_point`: None, or per camera None or its known `(u0, v0)` (pixels), held fixed
      (ignored where `K` is given).

    **Returns:**

    A `RigCalibration`; `status[c]` is `Status.OK` or, with a warning, `Status.UNDETERMINED`,
    `Status.POOR_FIT` (naming camera, view and sphere of every flagged image) or, for a camera
    other than 0 that cannot be posed (fewer than 3 non-collinear sphere centres seen by both
    it and camera 0), `TOO_FEW_SPHERES` / `DEGENERATE_CONFIGURATION`: that camera is named and
    left out, the others are calibrated.

    **Raises:**

    `ValueError` naming the camera and the cause for malformed input and any other failure
    (a camera's own calibration; camera 0's, which defines the world frame; the joint
    refinement's step limit; no camera but camera 0 posed).
    """
    pts, m, r, _ = _check(points, mask, radii, method, batch=False)
    fixed = _fixed_intrinsics(K, principal_point, pts.shape[0], pts.dtype)
    rig = _one(
        pts,
        m,
        r,
        fixed,
        method=method,
        distortion=distortion,
        refine=refine,
        refine_single=refine_single,
        max_steps=max_steps,
    )
    statuses = [Status(int(s)) for s in np.asarray(rig.status)]
    unposed = []
    for c, s in enumerate(statuses):
        if s in (Status.OK, Status.UNDETERMINED, Status.POOR_FIT):
            continue
        single = jax.tree_util.tree_map(lambda a, c=c: a[c], rig.single)
        if Status(int(single.status)) not in _USABLE_SINGLE:
            try:
                raise_for_status(single, "all")
            except ValueError as error:
                raise ValueError(f"camera {c}: {error}") from None
        if s == Status.NOT_CONVERGED:
            raise ValueError(
                f"camera {c}: NOT_CONVERGED: the joint refinement stopped at its step limit "
                f"({max_steps}); check the correspondence of the sphere images across cameras"
            )
        used = np.isin(np.asarray(rig.single.sphere_status), _IMAGE_USED)
        seen = int(np.sum(used[c] & used[0]))
        if c and Status(int(rig.status[0])) not in _CALIBRATED:
            cause = "camera 0, which defines the world frame, failed"
        elif s == Status.TOO_FEW_SPHERES:
            cause = f"only {seen} sphere centre(s) seen by both it and camera 0; the pose needs 3"
        else:
            cause = "the sphere centres it shares with camera 0 are collinear"
        unposed.append(f"camera {c}: {s.name}: {cause}")
    calibrated = [c for c, s in enumerate(statuses) if c and s in _CALIBRATED]
    if unposed and (statuses[0] not in _CALIBRATED or not calibrated):
        raise ValueError("; ".join(unposed))
    if unposed:
        warnings.warn(
            "; ".join(unposed) + f"; it was left out (cameras {calibrated} are calibrated "
            "with camera 0; its K is its own calibration's, its pose the identity or the "
            "rigid fit's)",
            stacklevel=2,
        )
    undetermined = [
        c
        for c, s in enumerate(statuses)
        if s == Status.UNDETERMINED
        or (s == Status.POOR_FIT and bool(is_undetermined(rig.K[c], _camera_std(rig, c))))
    ]
    if undetermined:
        warnings.warn(
            f"UNDETERMINED: the focal length of camera(s) {undetermined} has a relative "
            f"standard deviation above {100 * UNDETERMINED_RELATIVE_STD:.0f} %",
            stacklevel=2,
        )
    if Status.POOR_FIT in statuses:
        warnings.warn(_poor_fit_message(rig), stacklevel=2)
    return rig


def _fixed_intrinsics(K, principal_point, n_cameras: int, dtype) -> FixedIntrinsics:
    """`FixedIntrinsics` from `calibrate_cameras`' per-camera `K` and `principal_point` lists
    (eager checks: lengths, shapes, finite values, an upper-triangular K)."""
    fixed = FixedIntrinsics.none(n_cameras, dtype)
    Ks, K_known = np.array(fixed.K), np.zeros(n_cameras, bool)
    pps, pp_known = np.zeros((n_cameras, 2)), np.zeros(n_cameras, bool)
    for name, given in (("K", K), ("principal_point", principal_point)):
        if given is not None and len(given) != n_cameras:
            raise ValueError(f"{name}: {len(given)} entries for {n_cameras} cameras")
    for c, k in enumerate(() if K is None else K):
        if k is None:
            continue
        k = np.asarray(k, float)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)):
            raise ValueError(f"camera {c}: K must be a finite (3, 3) matrix, got {k.shape}")
        if not (np.allclose(k[2], [0, 0, 1]) and k[1, 0] == 0 and k[0, 0] > 0 and k[1, 1] > 0):
            raise ValueError(
                f"camera {c}: K must be [[fx, s, u0], [0, fy, v0], [0, 0, 1]] with fx, fy > 0"
            )
        Ks[c], K_known[c] = k, True
    for c, p in enumerate(() if principal_point is None else principal_point):
        if p is None:
            continue
        p = np.asarray(p, float)
        if p.shape != (2,) or not np.all(np.isfinite(p)):
            raise ValueError(f"camera {c}: principal_point must be finite (u0, v0), got {p}")
        pps[c], pp_known[c] = p, True
    return FixedIntrinsics(
        jnp.asarray(Ks, dtype), jnp.asarray(K_known), jnp.asarray(pps, dtype), jnp.asarray(pp_known)
    )


_CALIBRATED = (Status.OK, Status.UNDETERMINED, Status.POOR_FIT)
"""Camera statuses of `calibrate_cameras` that return values without raising."""


def _camera_std(rig: RigCalibration, c: int) -> dict:
    return {name: value[c] for name, value in rig.std.items()}


def _poor_fit_message(rig: RigCalibration) -> str:
    """The eager warning for `POOR_FIT` cameras: every flagged image by camera, view, sphere."""
    excess = np.asarray(rig.fit_excess)
    flagged = np.argwhere(excess > POOR_FIT_THRESHOLD)
    images = ", ".join(
        f"camera {c} view {v} sphere {s} ({excess[c, v, s]:.0f})" for c, v, s in flagged
    )
    return (
        f"POOR_FIT: the contours do not fit the sphere model under the joint calibration: "
        f"{images} (threshold {POOR_FIT_THRESHOLD:g}, ≈ χ² with 2 degrees of freedom for a true "
        "sphere image): a contour matched to the wrong sphere or instant, an object that is not "
        "a sphere, or an occluded contour; the values are returned"
    )


CAMERAS_CHUNK = 8
"""Rigs per compiled `vmap` of `calibrate_cameras_batch` (its default `chunk`)."""


def calibrate_cameras_batch(
    points: Float[Array, "B C V S N 2"],
    mask: Bool[Array, "B C V S N"] | None = None,
    *,
    method: str = "icp",
    distortion: bool = False,
    refine: bool = True,
    refine_single: bool = False,
    max_steps: int = 100,
    radii: Float[Array, "*B S"],
    chunk: int | None = CAMERAS_CHUNK,
    devices: Sequence[jax.Device] | None = None,
) -> RigCalibration:
    """`calibrate_cameras` over a leading rig axis, jitted and vmapped. Never raises for a bad
    rig (statuses per camera); malformed arguments raise `ValueError`. `radii` shared `(S,)` or
    per rig `(B, S)`.

    As in `calibrate_batch`, the rigs run in chunks of `chunk` (padded with copies of the last
    rig) spread over `devices` (default every local device) along a 1-D mesh `("rigs",)`, so
    that every rig's result is bit-identical whatever the batch and the number of devices;
    `chunk=None`: one `vmap` over each device's share."""
    pts, m, r, axis = _check(points, mask, radii, method, batch=True)
    check_chunk(chunk)
    values = (method, distortion, refine, refine_single, max_steps)
    options = dict(zip(_DEFAULTS, values, strict=True))
    if pts.shape[0] == 0:
        return _many(pts, m, r, axis, **options)
    per_rig = {"points": pts, "mask": m} | ({"radii": r} if axis == 0 else {})
    shared = {} if axis == 0 else {"radii": r}
    # The two stages chunk by chunk on each device (`then`): the first stage's results are
    # never gathered.
    finish = (_batch_finish, _finish_options(options))
    return map_rigs(
        _batch_start,
        per_rig,
        shared,
        _start_options(**options),
        chunk=chunk,
        devices=devices,
        then=[finish],
    )


def _batch_start(per_rig, shared, **options):
    args = shared | per_rig
    return _rig_start(args["points"], args["mask"], args["radii"], **options)


def _batch_finish(start, shared, **options):
    del shared
    return _rig_finish(start, **options)
