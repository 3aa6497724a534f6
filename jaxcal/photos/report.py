"""Calibration report: a text summary, the images with their outlines and ellipses drawn, and a
plot of the contour residuals, written to one folder.

`write_report(directory, calibration, ...)` writes

- `summary.txt`: every intrinsic parameter with its 1-σ value, the RMS contour residual, the
  status, and each image used or left out with the status of each sphere image in it, its
  ellipse-fit RMS and its centre;
- `image_<v>.png` (or `<v>_<name>.png`) for every image given: the contour points (green when
  used, red when the sphere image was left out, labelled "left out" with the reason:
  DUPLICATE, NOT_AN_ELLIPSE, ..., or the caller's, e.g. a POOR_FIT excess) and the fitted
  ellipse (`Calibration.conics`, yellow) drawn by OpenCV;
- `residuals.png` when contours are given and matplotlib is installed (an optional
  dependency): the signed Sampson distance (pixels, + inside) of every used contour point to
  its sphere image's fitted ellipse, against the point's angle around that ellipse (eccentric
  anomaly from the major axis, degrees), one panel per image. A pattern along the angle shows
  occlusion, a poor detection or distortion; noise alone gives a flat band.

Pixels follow OpenCV (origin at the centre of the top-left pixel).
"""

import math
import os
import re
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from .._parameters import parameter_lines
from .._status import Status, status_name
from ..geometry.conic import ellipse_from_conic, sampson_distance

# Jitted once per shape: eager vmaps dispatch (and compile) every primitive separately.
_ellipses = jax.jit(jax.vmap(jax.vmap(ellipse_from_conic)))
_sampson = jax.jit(jax.vmap(jax.vmap(sampson_distance)))
_USED, _LEFT_OUT, _ELLIPSE = (0, 200, 0), (0, 0, 255), (0, 255, 255)  # BGR


def write_report(
    directory: str | os.PathLike,
    calibration,
    *,
    images: Sequence[np.ndarray | None] | None = None,
    image_names: Sequence[str] | None = None,
    contours=None,
    camera=None,
    left_out=None,
) -> list[Path]:
    """Write a calibration report into `directory` (created if needed; files overwritten).

    **Arguments:**

    - `directory`: the folder to write to.
    - `calibration`: a `Calibration` of one rig (from `calibrate`).
    - `images`: the `V` images in the order of the views, as NumPy arrays `(H, W)` or
      `(H, W, 3)` BGR as `cv2.imread` gives them (uint8; other dtypes are rescaled); None, or a
      None entry, for no drawing.
    - `image_names`: `V` names (e.g. the file names) for the summary and the PNG names.
    - `contours`: the contours given to `calibrate`: `(points, mask)` with points
      `(V, S, N, 2)` in pixels and mask `(V, S, N)` bool (or None), or the points alone.
    - `camera`: a `Camera`, for the image size in the summary.
    - `left_out`: `{(v, s): reason}` for outlines in `contours` that the caller left out of
      the calibration (masked out, so ABSENT in `sphere_status`), e.g. `CalibrationRun.
      left_out`; an outline left out without a reason is said to be left out before the
      calibration.

    **Returns:** the paths written, `summary.txt` first.

    **Raises:** `ValueError` when the shapes of `images`, `image_names` or `contours` do not
    match the calibration's `V` views and `S` spheres.
    """
    directory = Path(directory)
    sphere_status = np.asarray(calibration.sphere_status)
    if sphere_status.ndim != 2:
        raise ValueError(
            f"calibration must be of one rig (sphere_status of shape (V, S)), got shape "
            f"{sphere_status.shape}; index a calibrate_batch result first"
        )
    n_views, n_spheres = sphere_status.shape
    names = _names(image_names, n_views)
    if images is not None and len(images) != n_views:
        raise ValueError(f"images: expected {n_views} (one per view), got {len(images)}")
    points, valid = _contours(contours, n_views, n_spheres)
    labels = _labels(calibration, sphere_status, valid, left_out or {})
    conics = np.asarray(calibration.conics, dtype=np.float64)
    ellipses = np.asarray(_ellipses(conics), dtype=np.float64)
    residuals = None
    if points is not None:
        residuals = _residuals(
            conics, ellipses, points, valid & (sphere_status == Status.OK)[..., None]
        )

    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for v, image in enumerate(images if images is not None else ()):
        if image is None:
            continue
        canvas = _draw(image, v, points, valid, sphere_status, ellipses, labels)
        path = directory / _png_name(v, names[v], image_names is not None)
        if not _imwrite(path, canvas):
            raise ValueError(f"{path}: could not write the image")
        written.append(path)

    if residuals is None:
        plot_note = "skipped (no contours given)"
    else:
        plot_note = _plot(directory / "residuals.png", residuals, names, sphere_status)
        if plot_note is None:
            written.append(directory / "residuals.png")
            plot_note = "residuals.png"
    summary = directory / "summary.txt"
    text = _summary(calibration, sphere_status, names, residuals, camera, images, plot_note, labels)
    summary.write_text(text, encoding="utf-8")
    return [summary, *written]


def _names(image_names, n_views) -> list[str]:
    if image_names is None:
        return [f"view {v}" for v in range(n_views)]
    names = [str(n) for n in image_names]
    if len(names) != n_views:
        raise ValueError(f"image_names: expected {n_views} (one per view), got {len(names)}")
    return names


def _contours(contours, n_views, n_spheres):
    """Points `(V, S, N, 2)` and the valid points `(V, S, N)` (mask and finite), or Nones."""
    if contours is None:
        return None, None
    if isinstance(contours, tuple) and len(contours) == 2:
        points, mask = contours
    else:
        points, mask = contours, None
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 4 or points.shape[:2] != (n_views, n_spheres) or points.shape[3] != 2:
        raise ValueError(
            f"contours: points must have shape ({n_views}, {n_spheres}, N, 2), got {points.shape}"
        )
    mask = np.ones(points.shape[:3], bool) if mask is None else np.asarray(mask, bool)
    if mask.shape != points.shape[:3]:
        raise ValueError(f"contours: mask must have shape {points.shape[:3]}, got {mask.shape}")
    return points, mask & np.all(np.isfinite(points), axis=-1)


def _residuals(conics, ellipses, points, use):
    """Per sphere image: (angles in degrees, signed Sampson distances in px) of its used points;
    None for a sphere image with no used point."""
    safe = np.where(use[..., None], points, 0.0)
    distance = np.asarray(_sampson(conics, safe), dtype=np.float64)
    cx, cy, a, b, theta = np.moveaxis(ellipses, -1, 0)
    dx, dy = safe[..., 0] - cx[..., None], safe[..., 1] - cy[..., None]
    c, s = np.cos(theta)[..., None], np.sin(theta)[..., None]
    along, across = c * dx + s * dy, -s * dx + c * dy
    with np.errstate(divide="ignore", invalid="ignore"):
        angle = np.degrees(np.arctan2(across / b[..., None], along / a[..., None])) % 360.0
    out = np.empty(use.shape[:2], dtype=object)
    for index in np.ndindex(out.shape):
        keep = use[index]
        out[index] = (angle[index][keep], distance[index][keep]) if keep.any() else None
    return out


def _as_bgr(image) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise ValueError(f"images: each must be (H, W) or (H, W, 3), got shape {img.shape}")
    if img.dtype != np.uint8:
        img = img.astype(np.float64)
        if img.dtype.kind == "f" and np.nanmax(img) <= 1.0 and np.nanmin(img) >= 0.0:
            img = img * 255.0
        elif np.nanmax(img) > 255.0 or np.nanmin(img) < 0.0:
            low, high = np.nanmin(img), np.nanmax(img)
            img = (img - low) * (255.0 / max(high - low, 1e-12))
        img = np.clip(np.nan_to_num(img), 0, 255).astype(np.uint8)
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img.copy()


_CAUSES = {
    Status.NON_FINITE_INPUT: "NaN or inf among its points",
    Status.TOO_FEW_POINTS: "too few points",
    Status.NOT_AN_ELLIPSE: "its points determine no ellipse",
    Status.DUPLICATE: "the same outline as an earlier sphere image, used once",
}


def _labels(calibration, sphere_status, valid, left_out):
    """Per sphere image `(short, long, dropped)`: the drawn label, the summary's words and
    whether a given outline was left out; `(None, "ABSENT", False)` where nothing was given."""
    excess = np.asarray(getattr(calibration, "fit_excess", np.zeros(sphere_status.shape)))
    out = np.empty(sphere_status.shape, dtype=object)
    for v, s in np.ndindex(sphere_status.shape):
        st = int(sphere_status[v, s])
        name = status_name(st)
        given = valid is not None and bool(valid[v, s].any())
        if st == Status.OK:
            out[v, s] = ("", "OK", False)
        elif st == getattr(Status, "POOR_FIT", -1):
            why = f"POOR_FIT (used; excess {float(excess[v, s]):.0f})"
            out[v, s] = (f"POOR_FIT {float(excess[v, s]):.0f}", why, False)
        elif st == Status.ABSENT and (v, s) in left_out:
            why = str(left_out[v, s])
            out[v, s] = (f"left out: {why}", f"LEFT OUT: {why}", True)
        elif st == Status.ABSENT and given:
            out[v, s] = ("left out", "LEFT OUT (masked out before the calibration)", True)
        elif st == Status.ABSENT:
            out[v, s] = (None, "ABSENT", False)
        else:
            cause = _CAUSES.get(st, "")
            text = f"{name}, left out" + (f": {cause}" if cause else "")
            out[v, s] = (f"left out: {name}", text, True)
    return out


def _draw(image, v, points, valid, sphere_status, ellipses, labels) -> np.ndarray:
    """The image with view `v`'s contour points, fitted ellipses and sphere numbers drawn."""
    import cv2

    canvas = _as_bgr(image)
    height, width = canvas.shape[:2]
    thick = max(1, round(min(height, width) / 600))
    shift = 4  # sub-pixel drawing: coordinates in 1/16 pixel
    scale = 1 << shift
    t = np.linspace(0.0, 2 * np.pi, 256, endpoint=False)
    for s in range(sphere_status.shape[1]):
        ok = sphere_status[v, s] == Status.OK
        label_at = None
        if points is not None and valid[v, s].any():
            pts = points[v, s][valid[v, s]]
            colour = _USED if ok else _LEFT_OUT
            for x, y in np.round(pts * scale).astype(np.int64):
                cv2.circle(canvas, (int(x), int(y)), thick * scale, colour, -1, cv2.LINE_AA, shift)
            label_at = pts.mean(axis=0)
        if ok:
            cx, cy, a, b, theta = ellipses[v, s]
            c, sn = math.cos(theta), math.sin(theta)
            curve = np.stack(
                [
                    cx + a * c * np.cos(t) - b * sn * np.sin(t),
                    cy + a * sn * np.cos(t) + b * c * np.sin(t),
                ],
                axis=-1,
            )
            curve = np.round(curve * scale).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(canvas, [curve], True, _ELLIPSE, thick, cv2.LINE_AA, shift)
            label_at = np.array([cx, cy])
        if label_at is not None and np.all(np.isfinite(label_at)):
            text = f"{s} {labels[v, s][0] or ''}".strip()
            org = (int(label_at[0]), int(label_at[1]))
            cv2.putText(
                canvas,
                text,
                org,
                cv2.FONT_HERSHEY_SIMPLEX,
                0.5 * thick,
                _ELLIPSE if ok else _LEFT_OUT,
                thick,
                cv2.LINE_AA,
            )
    return canvas


def _png_name(v: int, name: str, named: bool) -> str:
    if not named:
        return f"image_{v:03d}.png"
    # A video frame, "clip.mp4#12": keep the video's name and the frame number.
    stem = name.replace("#", "_") if "#" in name else Path(name).stem
    stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", stem).strip("._") or "image"
    return f"{v:03d}_{stem}.png"


def _imwrite(path: Path, image: np.ndarray) -> bool:
    import cv2

    # cv2.imwrite cannot take non-ASCII paths on every platform: encode, then write bytes.
    ok, data = cv2.imencode(".png", image)
    if ok:
        path.write_bytes(data.tobytes())
    return bool(ok)


def _plot(path: Path, residuals, names, sphere_status) -> str | None:
    """Draw the residual plot; None when written, else the reason it was skipped."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        return "skipped (matplotlib is not installed: pip install matplotlib)"
    n_views, n_spheres = sphere_status.shape
    cols = min(n_views, 3)
    rows = math.ceil(n_views / cols)
    # The object API, not pyplot: no global backend switch, nothing left open.
    fig = Figure(figsize=(4.5 * cols, 3.0 * rows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, sharex=True, sharey=True, squeeze=False)
    for v in range(rows * cols):
        ax = axes.flat[v]
        if v >= n_views:
            ax.set_visible(False)
            continue
        for s in range(n_spheres):
            if residuals[v, s] is None:
                continue
            angle, distance = residuals[v, s]
            rms = float(np.sqrt(np.mean(distance**2)))
            ax.plot(angle, distance, ".", markersize=2, label=f"sphere {s}: rms {rms:.3f} px")
        ax.axhline(0.0, color="black", linewidth=0.5)
        ax.set_title(names[v], fontsize=9)
        ax.set_xlim(0, 360)
        ax.set_xticks(range(0, 361, 90))
        if ax.lines[:-1]:
            ax.legend(fontsize=7, loc="upper right", markerscale=4)
    for ax in axes[-1]:
        ax.set_xlabel("angle around the fitted ellipse (deg)")
    for ax in axes[:, 0]:
        ax.set_ylabel("Sampson distance (px, + inside)")
    fig.suptitle("Contour residuals to the fitted ellipses")
    fig.savefig(path, dpi=100)
    return None


def _parameter_lines(calibration) -> list[str]:
    return parameter_lines(calibration.K, calibration.dist, calibration.std, indent="  ")


def _left_out_counts(labels) -> str:
    """`"; left out: 2 DUPLICATE, 1 POOR_FIT (excess ...)"`, or "" when nothing was left out."""
    reasons = {}
    for short, _, dropped in labels.flat:
        if dropped:
            reason = short.removeprefix("left out").removeprefix(": ") or "masked out"
            reason = reason.split(" (")[0]
            reasons[reason] = reasons.get(reason, 0) + 1
    if not reasons:
        return ""
    return "; outlines left out: " + ", ".join(f"{n} {r}" for r, n in reasons.items())


def _summary(
    calibration, sphere_status, names, residuals, camera, images, plot_note, labels
) -> str:
    status = status_name(calibration.status)
    n_views, n_spheres = sphere_status.shape
    ok = sphere_status == Status.OK
    lines = ["jaxcal calibration report", "", f"Status: {status}"]
    if camera is not None:
        w, h = camera.image_size
        lines.append(f"Image size: {w} x {h} px")
    elif images is not None:
        shape = next((np.shape(i) for i in images if i is not None), None)
        if shape is not None:
            lines.append(f"Image size: {shape[1]} x {shape[0]} px")
    lines += [
        f"RMS contour residual: {float(np.asarray(calibration.rms_px)):.4f} px "
        "(Sampson distance of the used points to the sphere images predicted by K and the "
        "centres)",
        "",
        "Parameters (value ± 1-sigma; pixels, OpenCV origin at the centre of the top-left "
        "pixel; k1, k2 OpenCV radial distortion):",
        *_parameter_lines(calibration),
        "",
        f"Images: {int(np.sum(ok.any(axis=1)))} of {n_views} used; sphere images: "
        f"{int(np.sum(ok))} of {int(np.sum(sphere_status != Status.ABSENT))} used"
        + _left_out_counts(labels),
    ]
    centres = np.asarray(calibration.centres, np.float64)
    for v in range(n_views):
        used = "used" if ok[v].any() else "LEFT OUT (no usable sphere image)"
        lines.append(f"  [{v}] {names[v]}: {used}")
        for s in range(n_spheres):
            st = int(sphere_status[v, s])
            row = f"      sphere {s}: {labels[v, s][1]}"
            if residuals is not None and residuals[v, s] is not None:
                rms = float(np.sqrt(np.mean(residuals[v, s][1] ** 2)))
                row += f", {residuals[v, s][1].size} points, ellipse-fit rms {rms:.4f} px"
            if st == Status.OK:
                x, y, z = centres[v, s]
                row += f", centre ({x:.4g}, {y:.4g}, {z:.4g})"
            lines.append(row)
    lines += [
        "",
        "Centres are in the camera frame (x right, y down, z forward), in the units of the "
        "radii given to calibrate (sphere radii when none were given).",
        f"Residual plot: {plot_note}",
    ]
    return "\n".join(lines) + "\n"
