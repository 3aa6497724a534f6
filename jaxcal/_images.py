"""Photos to cameras: detection, calibration and sphere centres from image files.

The library side of `jaxcal calibrate` and `jaxcal locate`; pixels follow OpenCV (x right,
y down, origin at the centre of the top-left pixel), camera frames x right, y down, z forward.
"""

import warnings
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._calibrate import calibrate, calibrate_batch
from ._status import Status
from .photos.camera_file import Camera
from .photos.frames import detect_frames, stack_contours
from .photos.locate import sphere_centres

MIN_SPHERE_IMAGES = 3
"""Sphere images needed in total (all images together) by the linear start: each sphere
image's support plane needs two other sphere images for its vanishing line, and gives two
constraints on ω; 3 planes fix ω's 5 unknowns (2 suffice with zero skew, 1 with zero skew and a
known principal point), so 3 sphere images are the least in every case."""


JACKKNIFE_GROUPS = 32
"""At most this many leave-out groups for the jackknife σ (sphere images dealt round-robin
into groups when there are more)."""

JACKKNIFE_CHUNK = 8
"""Leave-out calibrations compiled and run together (`calibrate_batch`'s `chunk`)."""


class CalibrationRun(NamedTuple):
    """What `calibrate_images` did."""

    calibration: object
    """The `Calibration`."""
    images: list
    """The images as read (`cv2.imread`)."""
    contours: list
    """For each image, the detected `(N, 2)` outlines in pixels, left to right."""
    points: object
    """`(V, S, N, 2)` padded outlines in pixels, as given to `calibrate`."""
    mask: object
    """`(V, S, N)` bool, True for the detected points."""
    used: object
    """`(V, S, N)` bool, the mask of the final calibration (poor fits left out)."""
    image_size: tuple
    """`(width, height)` in pixels."""
    names: list | None = None
    """The name of every view: its path, or `video.mp4#k` for frame `k` of a video."""
    left_out: dict | None = None
    """`{(v, s): reason}` for the detected outlines left out of the calibration (poor fits),
    for `write_report(left_out=...)`."""
    jackknife: dict | None = None
    """The leave-one-out (jackknife) standard deviation of every estimated parameter, which
    the calibration's `std` is at least; None when not computed."""


def calibrate_images(
    paths,
    *,
    radius=1.0,
    method="icp",
    constraints=(),
    principal_point=None,
    distortion=False,
    refine=True,
    detect_options=None,
    drop_poor_fits=True,
    jackknife=True,
    log=None,
    every=1,
    frames=None,
) -> CalibrationRun:
    """Detect the spheres in the images of one camera and calibrate it.

    With `drop_poor_fits`, while the calibration is `POOR_FIT` the sphere image that fits
    worst is left out and the camera recalibrated (at most half of them, and never below
    `MIN_SPHERE_IMAGES`).

    **Arguments:**

    - `paths`: image files and video files of one camera, all of one size. Every kept frame
      of a video is a view named `video.mp4#k`; frames with no sphere are skipped (their
      count told through `log`). An image identical to an earlier one is used once.
    - `every`, `frames`: which frames of each video to keep (`jaxcal.read_frames`): every
      `every`-th of frames `A ≤ k < B` for `frames=(A, B)` or `"A:B"`.
    - `radius`: the spheres' radius (the centres come out in its units).
    - `method`, `constraints`, `principal_point`, `distortion`, `refine`: as for `calibrate`.
    - `detect_options`: passed to `detect_spheres` (`max_spheres`, `min_radius`, ...).
    - `drop_poor_fits`: leave out poorly fitting sphere images one at a time (above).
    - `jackknife`: with `refine`, widen each parameter's σ to at least its jackknife σ over
      the sphere images (`jackknife_std`): the spread of the calibration when one image (or
      one group of images) is left out, which measures what a single wrong outline does to K
      whether or not its residual shows it.
    - `log`: a function of one string told each step (e.g. `print`); None: silent.

    **Returns:** a `CalibrationRun`.

    **Raises:** `OSError` for an unreadable image or video; `ValueError` for images of
    different sizes, a still image with no sphere, a bad frame range, fewer than
    `MIN_SPHERE_IMAGES` sphere images, and every failure of `calibrate`.
    """
    log = log or (lambda message: None)
    paths = [str(p) for p in paths]
    detected = detect_frames(paths, every=every, frames=frames, log=log, **(detect_options or {}))
    names, images, contours, size = detected[:4]
    for path, found in zip(names, contours, strict=True):
        if "#" not in path or len(names) <= 20:
            log(f"{path}: {len(found)} sphere(s)")
    empty = [p for p, found in zip(names, contours, strict=True) if not found]
    if empty:
        raise ValueError(
            f"no sphere found in {', '.join(empty)}; remove the image or check the detection "
            "(--min-radius)"
        )
    total = sum(len(found) for found in contours)
    if total < MIN_SPHERE_IMAGES:
        raise ValueError(
            f"only {total} sphere image(s) in {len(names)} image(s); calibration needs at least "
            f"{MIN_SPHERE_IMAGES} in total over all images (each sphere image's support plane "
            "needs two others; 3 planes fix the 5 unknowns of K)"
        )
    points, mask = stack_contours(contours)
    if principal_point is not None:
        w, h = size
        u, v = principal_point
        if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
            raise ValueError(f"principal point {u:g},{v:g} lies outside the {w} x {h} px image")
    log(
        f"calibrating from {total} sphere images in {len(names)} image(s), method {method}"
        + (", refining" if refine else "")
        + (" with distortion" if distortion else "")
        + (" (compiling takes a while the first time)" if refine else "")
    )
    options = dict(
        method=method,
        refine=refine,
        distortion=distortion,
        radii=np.full(points.shape[1], float(radius)),
        constraints=tuple(constraints),
        principal_point=principal_point,
    )

    def run(used):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            return calibrate(points, used, **options), caught

    used = mask.copy()
    left_out = {}
    cal, caught = run(used)
    poor = getattr(Status, "POOR_FIT", None)
    # Left out one at a time, the worst first: one wrong outline can spoil K enough that good
    # ones look poor too. Same shapes, so no recompilation.
    while drop_poor_fits and poor is not None and cal.status == poor:
        excess = np.asarray(getattr(cal, "fit_excess", np.zeros(used.shape[:2])), float)
        flagged = np.asarray(cal.sphere_status) == poor
        remaining = int(used.any(-1).sum()) - 1
        if remaining < max(MIN_SPHERE_IMAGES, total // 2):
            break
        v, s = np.unravel_index(np.argmax(np.where(flagged, excess, -np.inf)), flagged.shape)
        log(
            f"leaving out sphere {s} of {names[v]}: its outline does not fit the calibrated "
            f"sphere model (excess {excess[v, s]:.0f}); recalibrating"
        )
        used[v, s] = False
        left_out[int(v), int(s)] = f"POOR_FIT (excess {excess[v, s]:.0f})"
        cal, caught = run(used)
    for w in caught:
        warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    spread = None
    returned = (Status.OK, Status.UNDETERMINED, Status.POOR_FIT)
    if jackknife and refine and cal.std and cal.status in returned:
        spread = jackknife_std(points, used, **options)
        if spread is None:
            log("too few sphere images for the jackknife σ; σ from the residuals alone")
        else:
            cal = widen(cal, spread)
            log(
                "σ at least the leave-one-out spread: "
                + ", ".join(f"{name} {value:.3g}" for name, value in spread.items())
            )
    return CalibrationRun(cal, images, contours, points, mask, used, size, names, left_out, spread)


def jackknife_std(points, used, **options) -> dict | None:
    """The jackknife standard deviation of each refined parameter over the sphere images.

    Each used sphere image (or, beyond `JACKKNIFE_GROUPS` of them, each group of images dealt
    round-robin) is left out in turn and the camera recalibrated (`calibrate_batch`, the same
    options); the standard deviation is `√((G − 1)/G · Σ (θ_g − θ̄)²)` over the G leave-outs
    that return a result.

    **Arguments:**

    - `points`, `used`: `(V, S, N, 2)` pixels and the `(V, S, N)` mask of the calibration.
    - `options`: `calibrate`'s keyword arguments (with `refine=True`).

    **Returns:** `{name: σ}` for "fx", "fy", "skew", "u0", "v0", "k1", "k2" as estimated; None
    with fewer than 4 sphere images or fewer than 3 leave-outs that return a result.
    """
    images = np.argwhere(np.asarray(used).any(-1))
    if len(images) < 4:
        return None
    groups = min(len(images), JACKKNIFE_GROUPS)
    masks = np.repeat(np.asarray(used)[None], groups, axis=0)
    for k, (v, s) in enumerate(images):
        masks[k % groups, v, s] = False
    batch = np.repeat(np.asarray(points)[None], groups, axis=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal = calibrate_batch(batch, masks, chunk=JACKKNIFE_CHUNK, **options)
    status = np.asarray(cal.status)
    ok = np.isin(status, [int(Status.OK), int(Status.UNDETERMINED), int(Status.POOR_FIT)])
    if ok.sum() < 3:
        return None
    g = int(ok.sum())
    spread = {}
    for i, name in enumerate(cal.parameter_names):
        x = _parameter(cal, name, i)[ok]
        spread[name] = float(np.sqrt((g - 1) / g * np.sum((x - x.mean()) ** 2)))
    return spread


def _parameter(cal, name, i):
    """The values of parameter `name` (the `i`-th estimated) over a batch of calibrations."""
    K, dist = np.asarray(cal.K, float), np.asarray(cal.dist, float)
    index = {"fx": (0, 0), "fy": (1, 1), "skew": (0, 1), "u0": (0, 2), "v0": (1, 2)}
    if name in index:
        return K[(slice(None), *index[name])]
    return dist[:, 0 if name == "k1" else 1]


def widen(cal, spread: dict):
    """`cal` with each parameter's σ at least `spread[name]` (the covariance scaled by the same
    factors on both sides, so the correlations are kept)."""
    names = cal.parameter_names
    factor = np.array(
        [max(1.0, spread.get(n, 0.0) / max(float(cal.std[n]), 1e-300)) for n in names]
    )
    cov = np.asarray(cal.cov, float) * np.outer(factor, factor)
    dtype = cal.cov.dtype
    std = {n: jnp.asarray(float(cal.std[n]) * f, dtype) for n, f in zip(names, factor, strict=True)}
    return eqx.tree_at(lambda c: (c.std, c.cov), cal, (std, jnp.asarray(cov, dtype)))


def locate_images(
    paths, camera: Camera, radius=1.0, *, detect_options=None, log=None, every=1, frames=None
):
    """Detect the spheres in images of a calibrated camera and locate their centres.

    **Arguments:**

    - `paths`: image files and video files of the camera, of its `image_size`; every kept
      frame of a video is an image named `video.mp4#k` (frames with no sphere skipped, their
      count told through `log`).
    - `every`, `frames`: which frames of each video to keep, as for `calibrate_images`.
    - `camera`: the calibrated `Camera` (K and distortion).
    - `radius`: the spheres' radius; the centres come out in its units.
    - `detect_options`: passed to `detect_spheres`; `log`: as for `calibrate_images`.

    **Returns:** for each image (and kept video frame with a sphere) `{"image": name,
    "centres": [[x, y, z], ...]}` in the camera frame (x right, y down, z forward), the spheres
    left to right; empty for a still image where none was found.

    **Raises:** `OSError` for an unreadable image; `ValueError` for an image of another size
    than the camera's, or a distortion that is not invertible at some outline points.
    """
    log = log or (lambda message: None)
    paths = [str(p) for p in paths]
    detected = detect_frames(
        paths,
        description="locating spheres",
        same_size=False,
        expected_size=tuple(camera.image_size),
        every=every,
        frames=frames,
        log=log,
        drop_duplicates=False,
        **(detect_options or {}),
    )
    paths, contours = detected.names, detected.contours
    dist = camera.dist if np.any(camera.dist != 0) else None
    results = []
    for path, found in zip(paths, contours, strict=True):
        centres = []
        if found:
            points, mask = stack_contours([found])
            X, ok = sphere_centres(points[0], mask[0], camera.K, float(radius), dist)
            if not np.all(ok):
                raise ValueError(
                    f"{path}: the camera's distortion is not invertible at some outline points"
                )
            centres = X.tolist()
        else:
            log(f"warning: no sphere found in {path}")
        results.append({"image": path, "centres": centres})
    return results
