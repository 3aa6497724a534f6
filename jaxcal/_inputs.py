"""The eager API's side: validating what a user passed, and turning a failed status into an
error or a warning that names the cause.

Every eager entry point (`calibrate`, `calibrate_cameras`, `baselines.calibrate`) validates
its arguments here and raises `ValueError` for a failed result; the batched entry points
validate the same way but report each rig's outcome as a status instead.
"""

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from ._linear import omega_basis
from ._prepare import MIN_POINTS
from ._quality import POOR_FIT_THRESHOLD
from ._status import SPHERE_FAULTS, Status
from .refine.refine import UNDETERMINED_RELATIVE_STD


def check_options(method, planes, constraints):
    if method not in ("icp", "ovp"):
        raise ValueError(f"method must be 'icp' or 'ovp', got {method!r}")
    if planes not in ("all", "first"):
        raise ValueError(f"planes must be 'all' or 'first', got {planes!r}")
    if isinstance(constraints, str):
        constraints = (constraints,)
    constraints = tuple(sorted(set(constraints)))
    omega_basis(constraints, False)  # validates the names
    return constraints


def as_extra(value, name, shape, dtype, batch_size):
    """Validate an optional per-rig input (`principal_point`, `radii`, `K`): returns the array
    and its vmap axis (0 when given per rig, None when shared)."""
    if value is None:
        return None, None
    try:
        arr = real_array(value, name, stacklevel=5)
    except TypeError as error:
        raise ValueError(f"{name} must be a real array of shape {shape}, got {value!r}") from error
    arr = arr.astype(dtype)
    if arr.shape == shape:
        return arr, None
    if batch_size is not None and arr.shape == (batch_size, *shape):
        return arr, 0
    want = f"{shape}" + (f" or {(batch_size, *shape)}" if batch_size is not None else "")
    raise ValueError(f"{name} must have shape {want}, got {tuple(arr.shape)}")


def check_extras(pts, principal_point, radii, K, batch: bool):
    dtype = pts.dtype
    n_spheres = pts.shape[-3]
    batch_size = pts.shape[0] if batch else None
    pp = as_extra(principal_point, "principal_point", (2,), dtype, batch_size)
    r = as_extra(radii, "radii", (n_spheres,), dtype, batch_size)
    k = as_extra(K, "K", (3, 3), dtype, batch_size)
    if r[0] is not None and not bool(jnp.all(r[0] > 0)):
        raise ValueError("radii must be positive")
    if k[0] is not None:
        upper = bool(jnp.all(k[0][..., 1, 0] == 0) & jnp.all(k[0][..., 2, :2] == 0))
        if not upper or not bool(jnp.all(k[0][..., 2, 2] == 1)):
            raise ValueError("K must be upper triangular with K[2, 2] == 1")
    return pp, r, k


HALF_PRECISION = ("float16", "bfloat16")
"""Input dtypes converted to float32 (with a warning): JAX's linear algebra has no half-precision
kernels, and half precision rounds a coordinate of 1000 px to 0.5 px (bfloat16: 4 px)."""


def real_array(value, name: str, *, stacklevel: int = 3):
    """`value` as a real floating array (eager dtype checks, for every array a user passes).

    float32 and float64 are kept; integers become the default float (float64 under
    `jax_enable_x64`, else float32); float16 and bfloat16 become float32 with a warning (their
    rounding already in the values); bool, complex, strings and objects raise `ValueError`
    naming the dtype and the remedy.
    """
    if isinstance(value, jax.Array):
        arr = value
    else:
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError) as error:  # ragged nested sequences
            raise ValueError(f"{name} must be a real array, got {type(value).__name__}") from error
    dtype = np.dtype(arr.dtype)
    if dtype.name in HALF_PRECISION:
        warnings.warn(
            f"{name} of dtype {dtype.name} are converted to float32: half precision has no "
            "linear algebra kernels in JAX and has already rounded the values (1000 px to "
            "0.5 px in float16, to 4 px in bfloat16); pass float32 or float64",
            stacklevel=stacklevel,
        )
        return jnp.asarray(arr, jnp.float32)
    if jnp.issubdtype(dtype, jnp.floating):
        return jnp.asarray(arr)
    if jnp.issubdtype(dtype, jnp.integer):
        return jnp.asarray(arr, jnp.result_type(float))
    kind = {"b": "bool", "c": "complex", "O": "object", "U": "string", "S": "bytes"}
    remedy = "np.real(...) first if the imaginary part is zero" if dtype.kind == "c" else ""
    raise ValueError(
        f"{name} must be a real array, got dtype {dtype.name} "
        f"({kind.get(dtype.kind, 'not a number')}): pass float32 or float64 values "
        "(integers are converted)"
        + (f" ({remedy})" if remedy else "")
    )


def as_points(points, mask, batch: bool, *, leading: int | None = None):
    """Validate shapes and dtypes; returns float arrays and a bool mask (`real_array` for
    the dtypes). `leading`: the number of batch axes before `(V, S, N, 2)` (default 1 with
    `batch`, else 0), so that a caller with several (cameras and rigs) need not reshape, which
    copies a JAX array."""
    original = points.dtype if isinstance(points, (jax.Array, np.ndarray)) else None
    arr = real_array(points, "points", stacklevel=4)
    leading = int(batch) if leading is None else leading
    want = "(" + "B, " * leading + "V, S, N, 2)"
    ndim = 4 + leading
    if arr.ndim != ndim or arr.shape[-1] != 2:
        hint = " (one view? use points[None])" if not batch and arr.ndim == 3 else ""
        raise ValueError(f"points must have shape {want}, got {tuple(arr.shape)}{hint}")
    if min(arr.shape[-4:-1]) == 0:
        raise ValueError(
            f"points must have at least one view, sphere image and point: shape {want}, got "
            f"{tuple(arr.shape)}"
        )
    if original == np.float64 and not jax.config.jax_enable_x64:
        warnings.warn(
            "float64 points are computed in float32 because JAX's x64 mode is off; call "
            "jax.config.update('jax_enable_x64', True) first for full precision",
            stacklevel=3,
        )
    if mask is None:
        m = jnp.ones(arr.shape[:-1], bool)
    else:
        m = jnp.asarray(mask)
        if m.shape != arr.shape[:-1]:
            raise ValueError(f"mask must have shape {tuple(arr.shape[:-1])}, got {tuple(m.shape)}")
        if m.dtype != bool:
            raise ValueError(f"mask must be boolean, got dtype {m.dtype}")
    return arr, m


def raise_for_status(cal, planes: str) -> None:
    status = Status(int(cal.status))
    if status in (Status.OK, Status.UNDETERMINED, Status.POOR_FIT):
        return
    sphere_status = np.asarray(cal.sphere_status)
    if status in SPHERE_FAULTS:
        view, sphere = (int(i) for i in np.argwhere(sphere_status == status)[0])
        cause = {
            Status.NON_FINITE_INPUT: "has NaN or inf among its valid points",
            Status.TOO_FEW_POINTS: f"has fewer than {MIN_POINTS} valid points",
            Status.NOT_AN_ELLIPSE: (
                "does not determine an ellipse (collinear points, fewer than 5 distinct "
                "points, or hyperbola-shaped points)"
            ),
        }[status]
        raise ValueError(f"{status.name}: sphere image {sphere} of view {view} {cause}")
    usable = int(np.sum(sphere_status == Status.OK))
    message = {
        Status.TOO_FEW_SPHERES: (
            f"only {usable} usable sphere image(s) and too few support planes for the unknowns: "
            "each plane gives 2 constraints and needs 2 other sphere images; calibration needs "
            "3 planes (5 unknowns), 2 with zero skew, 1 with zero skew and a known principal "
            "point"
            + (
                "; planes='first' gives one plane per view of 3 spheres"
                if planes == "first"
                else ""
            )
        ),
        Status.DEGENERATE_CONFIGURATION: (
            "the sphere images do not determine ω (sphere centres collinear with the camera "
            "centre, every sphere centre in one plane through the camera centre so that the "
            "vanishing points coincide, or the same support plane every time); move the "
            "spheres apart"
        ),
        Status.NOT_POSITIVE_DEFINITE: (
            "the least-squares image of the absolute conic is not positive definite: the "
            "contours are too noisy for this configuration; add sphere images or constraints"
        ),
        Status.NOT_CONVERGED: (
            "the refinement stopped at its step limit (or undistortion did not converge: "
            "distortion too strong for the contours' extent); check the data, or add "
            "constraints or a known K"
        ),
    }.get(status, status.name)
    raise ValueError(f"{status.name}: {message}")


def poor_fit_message(cal) -> str:
    flagged = np.argwhere(np.asarray(cal.sphere_status) == Status.POOR_FIT)
    excess = np.asarray(cal.fit_excess)
    images = ", ".join(
        f"sphere image {s} of view {v} (excess {excess[v, s]:.0f})" for v, s in flagged
    )
    return (
        f"POOR_FIT: the contours do not fit the sphere model under the calibrated K: {images} "
        f"(threshold {POOR_FIT_THRESHOLD:g}, ≈ χ² with 2 degrees of freedom for a true sphere "
        "image). A contour matched to the wrong sphere, an object that is not a sphere, or an "
        "occluded contour; the values are returned but should not be trusted."
    )


def duplicate_message(cal) -> str | None:
    """The warning for sphere images left out as DUPLICATE (None when there is none)."""
    flagged = np.argwhere(np.asarray(cal.sphere_status) == Status.DUPLICATE)
    if not len(flagged):
        return None
    images = ", ".join(f"sphere image {s} of view {v}" for v, s in flagged)
    return (
        f"DUPLICATE: {images} left out: the same outline as an earlier sphere image (its "
        "fitted conic is equal to one before it, in view-major order), as when a photo or "
        "contour is given twice; each outline is used once."
    )


def undetermined_message(cal) -> str:
    parts = []
    for i, name in ((0, "fx"), (1, "fy")):
        if name in cal.std:
            rel = float(cal.std[name]) / float(cal.K[i, i])
            if rel > UNDETERMINED_RELATIVE_STD:
                parts.append(
                    f"{name} = {float(cal.K[i, i]):.1f} ± {float(cal.std[name]):.1f} px "
                    f"({100 * rel:.0f} %)"
                )
    return (
        "UNDETERMINED: the sphere contours do not determine the focal length: "
        + ", ".join(parts)
        + ". Radial distortion mimics the only focal information in sphere images; fix it with "
        "a known K or focal length (K=...), a known principal point, several cameras seeing the "
        "same spheres, or more and larger sphere images spread to the image corners."
    )


def check_chunk(chunk) -> None:
    """`chunk` of the batched entry points: a positive int, or None."""
    if chunk is not None and (not isinstance(chunk, int) or chunk < 1):
        raise ValueError(f"chunk must be a positive int or None, got {chunk!r}")
