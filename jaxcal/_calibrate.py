"""`calibrate` and `calibrate_batch`: sphere-image contours to intrinsics.

The pipeline for one rig (DESIGN, "Pipeline"): fit a conic to every sphere image, express them
in one normalised frame, take the vanishing line of every support plane from the pencils, stack
ICP or OVP constraints, solve for ω, factor K, and recover the sphere centres. `calibrate_rig`
is that pure function of one rig; `calibrate_batch` is its jitted `vmap`; `calibrate` validates
one rig, runs it and raises on failure.
"""

import functools
import warnings
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from ._devices import map_rigs
from ._inputs import (
    as_points,
    check_chunk,
    check_extras,
    check_options,
    duplicate_message,
    poor_fit_message,
    raise_for_status,
    undetermined_message,
)
from ._linear import intrinsics_from_omega, linear_constraints, omega_basis, solve_omega
from ._prepare import generic_camera, prepare_sphere_images, rig_frame
from ._quality import POOR_FIT_THRESHOLD, fit_excess, per_image_ellipse_ssr
from ._status import SPHERE_FAULTS, Status
from .geometry.algebra import safe_sqrt
from .geometry.conic import normalize_conic, sampson_distance, similarity
from .geometry.distortion import to_pixels
from .geometry.ellipse import fit_conic
from .geometry.sphere import centre_from_conic, sphere_conic
from .refine.profile import focal_profile, profile_std, with_std
from .refine.refine import (
    PARAMETER_NAMES,
    Layout,
    init_distortion,
    is_undetermined,
    point_geometry,
    point_residuals,
    prepare,
)
from .refine.refine import refine as refine_rig


class Calibration(eqx.Module):
    """Result of a calibration. With `calibrate_batch` every field has a leading rig axis `B`.

    Pixels follow OpenCV (x right, y down, origin at the centre of the top-left pixel); camera
    frames x right, y down, z forward.
    """

    K: Float[Array, "*B 3 3"]
    """Intrinsics `[[fx, s, u0], [0, fy, v0], [0, 0, 1]]` in pixels."""
    dist: Float[Array, "*B 2"]
    """Radial distortion `(k1, k2)`, OpenCV's model; zeros unless estimated."""
    centres: Float[Array, "*B V S 3"]
    """Sphere centres in each view's camera frame, in the units of `radii` (radius units when
    no radii were given); zeros for sphere images that were absent or left out."""
    status: Int[Array, " *B"] | Status
    """`Status` of the rig: a `Status` from `calibrate`, an int array from `calibrate_batch`."""
    rms_px: Float[Array, " *B"]
    """RMS distance in pixels of the used contour points to the sphere images predicted by K
    and the centres (Sampson's first-order distance)."""
    sphere_status: Int[Array, "*B V S"]
    """`Status` of every sphere image: OK, ABSENT, or the fault that left it out."""
    conics: Float[Array, "*B V S 3 3"]
    """The conic fitted to each sphere image, normalised, in pixels."""
    std: dict[str, Float[Array, " *B"]]
    """1-σ standard deviations of the estimated parameters among "fx", "fy", "skew", "u0",
    "v0", "k1", "k2" (pixels; k1, k2 dimensionless): σ̂² (JᵀJ)⁻¹ with σ̂² from the residuals,
    plus what the outlines' shared errors add (`outline_px`, `jaxcal.refine.outline`); empty
    without refinement."""
    cov: Float[Array, "*B n n"]
    """Their covariance, in that order; `(0, 0)` without refinement."""
    fit_excess: Float[Array, "*B V S"]
    """The quality statistic of every sphere image (`jaxcal._quality`): its squared residual to
    the calibrated sphere image in excess of its own ellipse fit, in units of its own noise
    variance; ≈ χ² with 2 degrees of freedom for a true sphere image. Above
    `POOR_FIT_THRESHOLD` the image (and the rig) is `POOR_FIT`. 0 for images not used and for
    rigs that were not calibrated."""
    outline_px: Float[Array, "*B V S"]
    """The estimated size τ (pixels) of each sphere image's outline error shared by its points
    (the amplitude of its low-order offsets beyond the point noise, `jaxcal.refine.outline`),
    which `std` includes; 0 without refinement and for images not used."""

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """The names of `cov`'s rows, in order."""
        return tuple(n for n in PARAMETER_NAMES if n in self.std)


def _enforce_constraints(K, constraints, principal_point):
    """Make constrained entries of K exact (the linear solve leaves them at rounding level)."""
    if "zero_skew" in constraints or "unit_aspect" in constraints:
        K = K.at[0, 1].set(0.0)
    if "unit_aspect" in constraints:
        f = (K[0, 0] + K[1, 1]) / 2
        K = K.at[0, 0].set(f).at[1, 1].set(f)
    if principal_point is not None:
        K = K.at[0, 2].set(principal_point[0]).at[1, 2].set(principal_point[1])
    return K


def calibrate_rig(
    points: Float[Array, "V S N 2"],
    mask: Bool[Array, "V S N"],
    principal_point: Float[Array, "2"] | None = None,
    radii: Float[Array, " S"] | None = None,
    K: Float[Array, "3 3"] | None = None,
    *,
    method: str = "icp",
    planes: str = "all",
    constraints: tuple[str, ...] = (),
    refine: bool = False,
    distortion: bool = False,
    ssr_ellipse: Float[Array, "V S"] | None = None,
) -> Calibration:
    """Calibration of one rig as a pure, jittable, vmappable function. Never raises on data.

    Arguments as for `calibrate`; `mask` is required. `ssr_ellipse`: where the caller has
    them, every sphere image's SSR (pixels²) against its own geometric ellipse fit on the
    valid points (`EllipseFit.ssr_px`), the quality check's reference; None: the
    refinement's own fits with `refine`, else fitted here (one Gauss–Newton step from the
    direct fits).
    Returns a `Calibration` whose `status` is an int array.
    """
    dtype = points.dtype
    images = prepare_sphere_images(points, mask)
    pts, use, status, moments, conics = images
    usable = images.usable
    pp = None if principal_point is None else jnp.asarray(principal_point, dtype)
    fixed_K = K is not None
    if K is None:
        K, rig_status = _linear_intrinsics(moments, conics, usable, pp, method, planes, constraints)
        if distortion and refine:
            # Strong distortion can make the linear ω indefinite (barrel distortion rounds the
            # sphere images); start the joint refinement from a generic camera instead.
            linear_failed = (rig_status == Status.NOT_POSITIVE_DEFINITE) | (
                rig_status == Status.DEGENERATE_CONFIGURATION
            )
            K = jnp.where(
                linear_failed, generic_camera(moments.count, moments.centroid, usable, pp), K
            )
            rig_status = jnp.where(linear_failed, Status.OK, rig_status)
    else:
        K = jnp.asarray(K, dtype)
        enough = jnp.sum(usable) >= 1
        rig_status = jnp.where(enough, Status.OK, Status.TOO_FEW_SPHERES)
    for fault in reversed(SPHERE_FAULTS):
        rig_status = jnp.where(jnp.any(status == fault), fault, rig_status)
    calibrated = rig_status == Status.OK

    r = jnp.ones(points.shape[1], dtype) if radii is None else jnp.asarray(radii, dtype)
    radius = jnp.broadcast_to(r[None, :], status.shape)
    q = jax.vmap(jax.vmap(centre_from_conic, in_axes=(0, None)), in_axes=(0, None))(conics, K)
    good = usable & calibrated & jnp.all(jnp.isfinite(q), axis=-1)
    q = jnp.where(good[..., None], q, jnp.array([0.0, 0.0, 10.0], dtype))
    dist = jnp.zeros(2, dtype)
    std, cov = {}, jnp.zeros((0, 0), dtype)
    outline_px = jnp.zeros(status.shape, dtype)

    if distortion or refine:
        n_views, n_spheres, n_points = points.shape[:3]
        m = n_views * n_spheres
        flat_points = pts.reshape(m, n_points, 2)
        weight = use.reshape(m, n_points).astype(dtype)
        flat_good = good.reshape(m)
        if distortion:
            dist, dist_ok = init_distortion(flat_points, weight, flat_good, K)
            # The linear centres are those of the distorted contours: take them again from
            # the undistorted ones (also the refinement's start).
            q, undistorted_ok = _undistorted_centres(flat_points, weight, flat_good, q, K, dist)
            dist_ok = dist_ok & undistorted_ok
        if refine:
            layout = Layout.make(constraints, pp is not None, fixed_K, distortion)
            flat_moments = jax.tree.map(lambda x: x.reshape(m, *x.shape[2:]), moments)
            data = prepare(
                flat_points, weight, flat_good, q.reshape(m, 3), K, dist,
                flat_moments, conics.reshape(m, 3, 3),
            )  # fmt: skip
            profiled = (
                distortion
                and not fixed_K
                and any(n in layout.intrinsics for n in ("f", "fx", "fy"))
            )
            if profiled:
                # The focal length trades off against k1, k2 (DESIGN): scan it, start from the
                # best grid point, and take its σ from the profile rather than the curvature.
                profile = focal_profile(data, layout, conics.reshape(m, 3, 3))
                best = jnp.argmin(profile.ssr)
                start_ok = jnp.isfinite(profile.ssr[best])
                data = data._replace(
                    K0=jnp.where(start_ok, profile.K[best], data.K0),
                    dist0=jnp.where(start_ok, profile.dist[best], data.dist0),
                    q0=jnp.where(start_ok, profile.q[best], data.q0),
                )
            result = refine_rig(data, layout)
            if ssr_ellipse is None:
                # The quality check's reference: the refinement's own geometric ellipse fits
                # of the same points (zero for images not used, which are not checked).
                ssr_ellipse = data.fits.ssr_px.reshape(status.shape)
            if profiled:
                n_used = jnp.sum(weight * flat_good[:, None])
                ssr_min = result.rms_px**2 * n_used
                dof = jnp.maximum(n_used - layout.size - 3 * jnp.sum(flat_good), 1.0)
                std_ = profile_std(
                    profile, layout.estimated, result.K, result.cov, ssr_min, ssr_min / dof
                )
                result = result._replace(cov=with_std(result.cov, std_))
            finite = jnp.all(jnp.isfinite(result.K)) & jnp.all(jnp.isfinite(result.cov))
            ok = calibrated & finite
            K = jnp.where(ok, result.K, K)
            dist = jnp.where(ok, result.dist, dist)
            q = jnp.where(ok, result.q.reshape(q.shape), q)
            cov = jnp.where(ok, result.cov, 0.0)
            outline = jnp.where(ok & flat_good, safe_sqrt(result.outline_var), 0.0)
            outline_px = outline.reshape(status.shape)
            std = {name: jnp.sqrt(cov[i, i]) for i, name in enumerate(layout.estimated)}
            # An undetermined focal length explains a slow convergence along its valley: report
            # that first; otherwise a solve that stopped at its step limit is NOT_CONVERGED.
            stalled = ~(result.converged & result.undistorted_ok) | ~finite
            rig_status = jnp.where(calibrated & stalled, Status.NOT_CONVERGED, rig_status)
            rig_status = jnp.where(
                calibrated & finite & is_undetermined(K, std), Status.UNDETERMINED, rig_status
            )
        else:
            rig_status = jnp.where(calibrated & ~dist_ok, Status.NOT_CONVERGED, rig_status)

    centres = jnp.where(good[..., None], q * radius[..., None], 0.0)
    rms, ssr_model = _rms_px(q, pts, use & good[..., None], K, dist, distortion)
    # The quality check: every used sphere image against its own ellipse fit.
    count = jnp.sum(use & good[..., None], axis=-1).astype(dtype)
    if ssr_ellipse is None:
        # One Gauss–Newton step from the direct fits the linear path has (`jaxcal._quality`).
        ssr_ellipse = per_image_ellipse_ssr(pts, use & good[..., None], moments, conics)
    # Checked on every result whose values are returned (UNDETERMINED too: a contour that no
    # sphere explains often makes the focal length look undetermined; POOR_FIT names it).
    checked = good & ((rig_status == Status.OK) | (rig_status == Status.UNDETERMINED))
    excess = jnp.where(checked, fit_excess(ssr_model, ssr_ellipse, count), 0.0)
    poor = excess > POOR_FIT_THRESHOLD
    status = jnp.where(poor, Status.POOR_FIT, status)
    rig_status = jnp.where(jnp.any(poor), Status.POOR_FIT, rig_status)
    return Calibration(
        K=K,
        dist=dist,
        centres=centres,
        status=rig_status,
        rms_px=rms,
        sphere_status=status,
        conics=conics,
        std=std,
        cov=cov,
        fit_excess=excess,
        outline_px=outline_px,
    )


def _linear_intrinsics(moments, conics, usable, pp, method, planes, constraints):
    """K by the linear ICP / OVP method in the rig's normalised frame, and its status."""
    dtype = conics.dtype
    frame = rig_frame(moments, usable, pp)
    frame_inv = similarity(frame[:2, 2], 1 / frame[0, 0])
    conics_n = jax.vmap(jax.vmap(normalize_conic))(frame_inv.T @ conics @ frame_inv)
    basis = jnp.asarray(omega_basis(constraints, pp is not None), dtype)
    rows, weights, n_planes = linear_constraints(conics_n, usable, method, planes)
    omega, determined = solve_omega(rows, weights, basis)
    K_n, definite = intrinsics_from_omega(omega)
    K = frame_inv @ K_n
    K = _enforce_constraints(K / K[2, 2], constraints, pp)
    status = jnp.array(Status.OK)
    status = jnp.where(~definite, Status.NOT_POSITIVE_DEFINITE, status)
    status = jnp.where(~determined, Status.DEGENERATE_CONFIGURATION, status)
    unknowns = basis.shape[1] - 1
    # Planes the sphere images could give: with planes="all" one per usable image once there
    # are 3 (each line needs two vanishing points); with "first" one per view whose first 3
    # images are usable. Too few of those is TOO_FEW_SPHERES; enough of them but too few
    # usable lines means the vanishing points coincide (DEGENERATE_CONFIGURATION).
    if planes == "all":
        n_images = jnp.sum(usable)
        possible = jnp.where(n_images >= 3, n_images, 0)
    else:
        possible = jnp.sum(jnp.all(usable[:, :3], axis=1))
    status = jnp.where(2 * n_planes < unknowns, Status.DEGENERATE_CONFIGURATION, status)
    status = jnp.where(2 * possible < unknowns, Status.TOO_FEW_SPHERES, status)
    return K, status


def _undistorted_centres(points, weight, usable, q, K, dist):
    """Sphere centres (radius units) from direct fits to the undistorted contours, and whether
    every used point undistorts (False when the distortion folds over within the contours:
    no preimage past the radial map's maximum).

    `points` `(M, N, 2)`, `weight` `(M, N)`, `usable` `(M,)`; `q` `(V, S, 3)` is kept where a
    sphere image is unusable or its undistorted fit fails."""
    geometry = jax.vmap(point_geometry, in_axes=(0, None, None))(points, K, dist)
    pixels = to_pixels(geometry.undistorted, K)
    conics = jax.vmap(fit_conic)(pixels, weight > 0)
    q_new = jax.vmap(centre_from_conic, in_axes=(0, None))(conics, K).reshape(q.shape)
    keep = usable.reshape(q.shape[:-1]) & jnp.all(jnp.isfinite(q_new), axis=-1)
    ok = jnp.all(geometry.converged | (weight == 0) | ~usable[:, None])
    return jnp.where(keep[..., None], q_new, q), ok


def _rms_px(q, points, use, K, dist, distortion: bool):
    """RMS Sampson distance in pixels of the used points to the predicted sphere images (in
    the observed image, through the distortion when it is estimated)."""
    v, s_, n = points.shape[:3]
    flat_points = points.reshape(v * s_, n, 2)
    weight = use.reshape(v * s_, n).astype(points.dtype)
    if distortion:
        geometry = jax.vmap(point_geometry, in_axes=(0, None, None))(flat_points, K, dist)
        residual = jax.vmap(point_residuals)(q.reshape(v * s_, 3), geometry, weight)
    else:
        conics = jax.vmap(sphere_conic, in_axes=(0, None, None))(q.reshape(v * s_, 3), 1.0, K)
        residual = weight * jax.vmap(sampson_distance)(conics, flat_points)
    count = jnp.sum(weight)
    rms = jnp.sqrt(jnp.sum(residual**2) / jnp.maximum(count, 1.0))
    ssr = jnp.sum(residual**2, axis=-1).reshape(v, s_)
    return jnp.where(jnp.isfinite(rms) & (count > 0), rms, 0.0), ssr


_STATIC = ("method", "planes", "constraints", "refine", "distortion")


@functools.partial(jax.jit, static_argnames=_STATIC)
def _calibrate_one(points, mask, principal_point, radii, K, **options):
    return calibrate_rig(points, mask, principal_point, radii, K, **options)


@functools.partial(jax.jit, static_argnames=_STATIC + ("axes",))
def _calibrate_many(points, mask, principal_point, radii, K, axes, **options):
    rig = functools.partial(calibrate_rig, **options)
    return jax.vmap(rig, in_axes=(0, 0) + axes)(points, mask, principal_point, radii, K)


def calibrate(
    points: Float[Array, "V S N 2"],
    mask: Bool[Array, "V S N"] | None = None,
    *,
    method: str = "icp",
    planes: str = "all",
    refine: bool = False,
    distortion: bool = False,
    radii: Float[Array, " S"] | Sequence[float] | None = None,
    constraints: Sequence[str] = (),
    principal_point: tuple[float, float] | None = None,
    K: Float[Array, "3 3"] | None = None,
) -> Calibration:
    """Calibrate one camera from the contours of sphere images.

    All sphere images share the camera's intrinsics, so the views can be different camera poses
    or frames of one static camera with balls moved between them.

    **Arguments:**

    - `points`: `(V, S, N, 2)` pixel coordinates of `N` contour samples of `S` sphere images in
      each of `V` views. Pad ragged contours and mark the padding in `mask`.
    - `mask`: `(V, S, N)` bool, True for valid points; a sphere image whose mask is all False is
      absent. None: every point valid.
    - `method`: `"icp"` (imaged circular points) or `"ovp"` (orthogonal vanishing points), the
      linear start.
    - `planes`: `"all"` (every sphere image's support plane and all pairs, the default) or
      `"first"` (the paper's algorithm: sphere 1 of each view and the pairs (1, 2), (1, 3)).
    - `refine`: Levenberg–Marquardt refinement of K (within the constraints), the distortion
      and every sphere centre on the pixel residual, with `std` and `cov`.
    - `distortion`: estimate radial distortion k1, k2 (OpenCV's model): the cone-angle start,
      then, with `refine`, the joint refinement.
    - `radii`: `(S,)` sphere radii, for `centres` in their units; None: radius units.
    - `constraints`: any of `"zero_skew"`, `"unit_aspect"` (which implies zero skew).
    - `principal_point`: `(u0, v0)` in pixels when known.
    - `K`: known intrinsics `(3, 3)`, held fixed while distortion and centres are estimated.

    **Returns:**

    A `Calibration` whose `status` is `Status.OK`, or `Status.UNDETERMINED` (with a warning
    naming the parameter) when the data do not determine a focal length, or `Status.POOR_FIT`
    (with a warning naming the view and sphere image) when a contour does not fit the model.
    A sphere image equal to an earlier one is left out with a warning (`Status.DUPLICATE` in
    `sphere_status`).

    **Raises:**

    `ValueError` naming the cause (and the view and sphere image) for malformed input and for
    every other failure status.
    """
    constraints = check_options(method, planes, constraints)
    pts, m = as_points(points, mask, batch=False)
    (pp, _), (r, _), (k, _) = check_extras(pts, principal_point, radii, K, batch=False)
    cal = _calibrate_one(
        pts,
        m,
        pp,
        r,
        k,
        method=method,
        planes=planes,
        constraints=constraints,
        refine=refine,
        distortion=distortion,
    )
    raise_for_status(cal, planes)
    cal = eqx.tree_at(lambda c: c.status, cal, Status(int(cal.status)))
    duplicate = duplicate_message(cal)
    if duplicate is not None:
        warnings.warn(duplicate, stacklevel=2)
    if cal.status == Status.POOR_FIT:
        warnings.warn(poor_fit_message(cal), stacklevel=2)
    undetermined = cal.status == Status.POOR_FIT and bool(is_undetermined(cal.K, cal.std))
    if cal.status == Status.UNDETERMINED or undetermined:
        warnings.warn(undetermined_message(cal), stacklevel=2)
    return cal


CHUNK = 64
"""Rigs per compiled call of `calibrate_batch` (its default `chunk`)."""


def calibrate_batch(
    points: Float[Array, "B V S N 2"],
    mask: Bool[Array, "B V S N"] | None = None,
    *,
    radii: Float[Array, "*B S"] | None = None,
    principal_point: Float[Array, "*B 2"] | None = None,
    K: Float[Array, "*B 3 3"] | None = None,
    method: str = "icp",
    planes: str = "all",
    refine: bool = False,
    distortion: bool = False,
    constraints: Sequence[str] = (),
    chunk: int | None = CHUNK,
    devices: Sequence[jax.Device] | None = None,
) -> Calibration:
    """Calibrate `B` rigs at once: `calibrate` mapped over a leading rig axis, jitted.

    Never raises for a bad rig: each rig's outcome is in `status` (an int array, `Status`
    values) with finite outputs, and a bad rig does not change the results of the others.
    `radii`, `principal_point` and `K` are shared by all rigs, or given per rig with a leading
    `B`. Malformed arguments (shapes, dtypes, option names) still raise `ValueError`.

    The rigs run in chunks of `chunk` (the last one padded with copies of the last rig) through
    one compiled `vmap` of that size. XLA vectorises reductions and small matrix products
    differently for different batch sizes (last bits), so a fixed chunk is what makes every
    rig's result bit-identical whatever the batch size and whatever the other rigs, a batch of
    one included. `chunk=None`: one `vmap` over each device's share of the batch (results then
    agree across batch sizes to rounding only).

    The rig axis is spread over `devices` (default every local device: `jax.local_devices()`;
    on a CPU run with `XLA_FLAGS=--xla_force_host_platform_device_count=N` for N devices): the
    batch is padded to a multiple of devices × `chunk`, each device runs its contiguous block
    through the same single-device compiled `vmap` of `chunk` rigs (one compilation per
    device), and the results form one array sharded along "rigs"
    (`NamedSharding(Mesh(devices, ("rigs",)), P("rigs"))`), the pad dropped. Results are
    bit-identical to one device (a program partitioned over devices by XLA differs in the last
    bits, enough to move where a refinement stops).
    """
    constraints = check_options(method, planes, constraints)
    pts, m = as_points(points, mask, batch=True)
    (pp, pp_axis), (r, r_axis), (k, k_axis) = check_extras(pts, principal_point, radii, K, True)
    check_chunk(chunk)
    options = dict(
        method=method,
        planes=planes,
        constraints=constraints,
        refine=refine,
        distortion=distortion,
    )
    axes = (pp_axis, r_axis, k_axis)
    if pts.shape[0] == 0:
        return _calibrate_many(pts, m, pp, r, k, axes, **options)
    extras = {"principal_point": pp, "radii": r, "K": k}
    per_rig = {"points": pts, "mask": m}
    per_rig |= {name: x for (name, x), a in zip(extras.items(), axes, strict=True) if a == 0}
    shared = {name: x for name, x in extras.items() if name not in per_rig}
    return map_rigs(_batch_rig, per_rig, shared, options, chunk=chunk, devices=devices)


def _batch_rig(per_rig, shared, **options):
    """`calibrate_rig` of one rig of `calibrate_batch` (its per-rig and shared arguments)."""
    args = shared | per_rig
    extras = (args[name] for name in ("principal_point", "radii", "K"))
    return calibrate_rig(args["points"], args["mask"], *extras, **options)
