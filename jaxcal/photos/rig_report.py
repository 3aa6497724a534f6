"""A report on a rig calibrated from photos or videos (`jaxcal calibrate-rig --report DIR`).

`write_rig_report(directory, run)` writes, for a `RigRun` of `jaxcal.calibrate_rig_images`:

- `summary.txt`: every camera's K ± σ, pose ± σ (relative to the first camera), RMS residual
  and status, the cameras left out and why, the frames and ball images used;
- `rig.png`: the rig in 3-D (every camera as a frustum, the world ball centres), in the world
  frame (the first camera's: x right, y down, z forward; units of the radius);
- `residuals.png`: per camera, the signed distance of every used outline point to the
  predicted ball outline (pixels; positive outside) against the point's angle about the
  outline's centre, and their histogram;
- `frames/NAME_FRAME.png`: a few frames of every camera with the detected outlines (green: used,
  red: left out) and the outlines the calibration predicts (blue);
- `contours.npz`: the matched outlines the joint calibration was given, to calibrate again with
  other options (`calibrate_cameras`, or `calibrate` per camera): `points (C, V, S, N, 2)`
  pixels, `mask (C, V, S, N)` (the points used), `frames (V,)` frame indices, `names (C,)`,
  `image_sizes (C, 2)` (width, height) and `radius`.

Predicted outlines are exact: the image of the cone of rays tangent to the ball (centre
`R X + t` in the camera frame, radius r), distorted by k1, k2 and mapped by K. This module
needs NumPy, OpenCV and matplotlib only (no solver).
"""

import math
import os
from pathlib import Path

import numpy as np

from .._parameters import parameter_lines
from .._status import status_name


def predicted_outline(K, dist, R, t, X, radius, n: int = 180) -> np.ndarray:
    """Pixels `(n, 2)` of a ball's outline in a camera (NaN when the ball is not in front).

    **Arguments:** `K` `(3, 3)` pixels; `dist` `(k1, k2)`; `R` `(3, 3)`, `t` `(3,)`
    camera-from-world; `X` `(3,)` world centre and `radius` in world units; `n` points.
    """
    c = np.asarray(R, float) @ np.asarray(X, float) + np.asarray(t, float)
    d = float(np.linalg.norm(c))
    if not (d > radius and c[2] > 0):
        return np.full((n, 2), np.nan)
    axis = c / d
    e1 = np.cross(axis, [0.0, 1.0, 0.0] if abs(axis[1]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    sin_a = radius / d
    cos_a = math.sqrt(1 - sin_a * sin_a)
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rays = cos_a * axis + sin_a * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)
    if np.any(rays[:, 2] <= 0):
        return np.full((n, 2), np.nan)
    x = rays[:, :2] / rays[:, 2:3]
    k1, k2 = (float(v) for v in np.asarray(dist, float).ravel()[:2])
    r2 = np.sum(x * x, 1, keepdims=True)
    x = x * (1 + k1 * r2 + k2 * r2 * r2)
    K = np.asarray(K, float)
    return np.stack(
        [K[0, 0] * x[:, 0] + K[0, 1] * x[:, 1] + K[0, 2], K[1, 1] * x[:, 1] + K[1, 2]], 1
    )


def _signed_distances(outline, points):
    """Distance of `points` `(M, 2)` to the closed polyline `outline`, positive outside."""
    import cv2

    poly = outline.astype(np.float32).reshape(-1, 1, 2)
    return np.array([-cv2.pointPolygonTest(poly, (float(x), float(y)), True) for x, y in points])


def _pose_text(camera, std) -> list[str]:
    rvec = np.degrees(camera.rvec)
    lines = []
    for axis, i in (("rx", 0), ("ry", 1), ("rz", 2)):
        sigma = f" ± {std[axis]:.4f}" if axis in std else ""
        lines.append(f"  {axis:5s} = {rvec[i]:14.4f}{sigma} deg")
    for axis, i in (("tx", 0), ("ty", 1), ("tz", 2)):
        sigma = f" ± {std[axis]:.4g}" if axis in std else ""
        lines.append(f"  {axis:5s} = {camera.t[i]:14.6g}{sigma} (units of R)")
    centre = camera.centre
    lines.append(f"  centre = ({centre[0]:.6g}, {centre[1]:.6g}, {centre[2]:.6g}) (world frame)")
    return lines


def rig_lines(run) -> list[str]:
    """The text of a `RigRun`: per camera K ± σ, pose ± σ (Rodrigues vector in degrees and the
    translation, camera-from-world relative to the first camera; σ of a small rotation about
    each axis), RMS residual and status; then the cameras left out."""
    calibration, rig = run.calibration, run.rig
    distortion = bool(np.any(np.asarray(calibration.dist) != 0)) or "k1" in calibration.std
    n_images = int(np.asarray(run.mask).any(-1).sum())
    lines = [
        f"{len(rig.cameras)} camera(s) posed, {len(run.frames)} instant(s), {n_images} ball "
        f"images, radius {run.radius:g}; world frame: camera {rig.cameras[0].name}"
    ]
    for c, camera in enumerate(rig.cameras):
        w, h = camera.size
        lines.append(f"camera {camera.name} ({w} x {h} px)")
        intrinsic = {
            k: float(np.asarray(v)[c])
            for k, v in calibration.std.items()
            if k in ("fx", "fy", "skew", "u0", "v0", "k1", "k2")
        }
        dist = np.asarray(calibration.dist)[c]
        lines.extend(parameter_lines(camera.K, dist, intrinsic, distortion=distortion, indent="  "))
        if c == 0:
            lines.append("  pose: the world frame (R = I, t = 0)")
        else:
            lines.append("  pose (camera from world):")
            lines.extend(_pose_text(camera, camera.std))
        lines.append(f"  RMS contour residual {camera.rms_px:.4f} px")
        lines.append(f"  status {camera.status}")
    for name, why in run.dropped.items():
        lines.append(f"camera {name} left out: {why}")
    return lines


def _residuals(run):
    """Per posed camera: (angles in degrees, signed distances in px) of its used points."""
    cal = run.calibration
    K, dist = np.asarray(cal.K), np.asarray(cal.dist)
    R, t, X = np.asarray(cal.R), np.asarray(cal.t), np.asarray(cal.centres)
    points, mask = np.asarray(run.points), np.asarray(run.mask)
    out = []
    for c in range(points.shape[0]):
        angles, distances = [], []
        for v, s in zip(*np.nonzero(mask[c].any(-1)), strict=True):
            outline = predicted_outline(K[c], dist[c], R[c], t[c], X[v, s], run.radius)
            if np.isnan(outline).any():
                continue
            p = points[c, v, s][mask[c, v, s]]
            centre = outline.mean(0)
            angles.append(np.degrees(np.arctan2(p[:, 1] - centre[1], p[:, 0] - centre[0])) % 360)
            distances.append(_signed_distances(outline, p))
        out.append(
            (np.concatenate(angles or [np.zeros(0)]), np.concatenate(distances or [np.zeros(0)]))
        )
    return out


def _plot_rig(path, run):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rig = run.rig
    points = rig.points if rig.points is not None else np.zeros((0, 3))
    centres = np.array([c.centre for c in rig.cameras])
    everything = np.concatenate([points, centres])
    scale = 0.15 * float(np.ptp(everything, 0).max() or 1.0)
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    if len(points):
        ax.scatter(points[:, 0], points[:, 2], -points[:, 1], s=8, c="C1", label="ball centres")
    for i, camera in enumerate(rig.cameras):
        w, h = camera.size
        Kinv = np.linalg.inv(camera.K)
        corners = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], float)
        rays = corners @ Kinv.T
        rays = scale * rays / rays[:, 2:3]
        world = (rays - camera.t) @ camera.R  # Rᵀ (x − t)
        o = camera.centre
        colour = f"C{i % 10}"
        for p in world:
            ax.plot(*_xzy(np.stack([o, p])), color=colour, lw=0.8)
        ax.plot(*_xzy(np.concatenate([world, world[:1]])), color=colour, lw=1.2)
        ax.text(*_xzy(o[None])[:, 0], camera.name, color=colour)
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_zlabel("-y")
    lo, hi = everything.min(0), everything.max(0)
    mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-9) * 1.1
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[2] - half, mid[2] + half)
    ax.set_zlim(-mid[1] - half, -mid[1] + half)
    ax.set_title(f"rig: {len(rig.cameras)} cameras, world frame {rig.cameras[0].name}")
    if len(points):
        ax.legend(loc="upper left")
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _xzy(p):
    """World points as plot coordinates (x, z, −y): y down becomes up."""
    p = np.asarray(p)
    return np.stack([p[:, 0], p[:, 2], -p[:, 1]])


def _plot_residuals(path, run, residuals):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(residuals)
    fig, axes = plt.subplots(n, 2, figsize=(9, 2.2 * n + 0.5), squeeze=False)
    for c, (angle, distance) in enumerate(residuals):
        name = run.names[c]
        axes[c, 0].plot(angle, distance, ".", ms=1.5)
        axes[c, 0].axhline(0, color="k", lw=0.5)
        axes[c, 0].set_ylabel(f"{name}: px")
        axes[c, 1].hist(distance, bins=60)
        rms = float(np.sqrt(np.mean(distance**2))) if len(distance) else float("nan")
        axes[c, 1].set_title(f"{name}: RMS {rms:.3f} px", fontsize=9)
    axes[-1, 0].set_xlabel("angle about the outline centre (deg)")
    axes[-1, 1].set_xlabel("signed distance to the predicted outline (px, + outside)")
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _draw_frames(directory, run) -> list[Path]:
    import cv2

    from .report import _as_bgr

    cal = run.calibration
    K, dist = np.asarray(cal.K), np.asarray(cal.dist)
    R, t, X = np.asarray(cal.R), np.asarray(cal.t), np.asarray(cal.centres)
    frame_row = {int(v): k for k, v in enumerate(np.asarray(run.frames))}
    mask = np.asarray(run.mask)
    written = []
    directory.mkdir(parents=True, exist_ok=True)
    for name, images in run.images.items():
        c = run.names.index(name) if name in run.names else None
        for index, image in sorted(images.items()):
            canvas = _as_bgr(image)
            k = frame_row.get(int(index))
            used = set()
            if c is not None and k is not None:
                for s in range(mask.shape[2]):
                    if mask[c, k, s].any():
                        p = np.asarray(run.points)[c, k, s][mask[c, k, s]]
                        used.add(round(float(p[:, 0].mean()), 3))
                        outline = predicted_outline(K[c], dist[c], R[c], t[c], X[k, s], run.radius)
                        if not np.isnan(outline).any():
                            poly = np.round(outline).astype(np.int32).reshape(-1, 1, 2)
                            cv2.polylines(canvas, [poly], True, (255, 80, 0), 1, cv2.LINE_AA)
            for outline in run.detections[name].get(index, []):
                outline = np.asarray(outline)
                colour = (
                    (0, 200, 0) if round(float(outline[:, 0].mean()), 3) in used else (0, 0, 255)
                )
                for x, y in np.round(outline).astype(int):
                    cv2.circle(canvas, (int(x), int(y)), 1, colour, -1)
            cv2.putText(canvas, f"{name} frame {index}", (8, 20), cv2.FONT_HERSHEY_SIMPLEX,
                        0.5, (255, 255, 255), 1, cv2.LINE_AA)  # fmt: skip
            path = directory / f"{name}_{int(index):06d}.png"
            cv2.imwrite(str(path), canvas)
            written.append(path)
    return written


def write_rig_report(directory: str | os.PathLike, run) -> list[Path]:
    """Write the report of a `RigRun` into `directory` (created): `summary.txt`, `rig.png`,
    `residuals.png`, `frames/` and `contours.npz` (module docstring).

    **Returns:** the files written.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    residuals = _residuals(run)
    lines = rig_lines(run)
    lines.append("")
    lines.append("contour residuals to the predicted outlines (pixels, + outside):")
    for name, (_, d) in zip(run.names, residuals, strict=True):
        if len(d):
            lines.append(
                f"  {name}: {len(d)} points, RMS {np.sqrt(np.mean(d**2)):.4f}, median "
                f"|d| {np.median(np.abs(d)):.4f}, max |d| {np.max(np.abs(d)):.4f}"
            )
    frames = np.asarray(run.frames)
    lines.append(f"instants used (frame indices): {', '.join(str(int(v)) for v in frames)}")
    for name, found in run.detections.items():
        counts = np.bincount([len(f) for f in found.values()]) if found else np.zeros(1, int)
        text = ", ".join(f"{n} ball(s) in {k}" for n, k in enumerate(counts) if k)
        lines.append(f"detections {name}: {len(found)} frame(s); {text}")
    statuses = ", ".join(status_name(int(s)) for s in np.asarray(run.calibration.status))
    lines.append(f"statuses: {statuses}")
    summary = directory / "summary.txt"
    summary.write_text("\n".join(lines) + "\n", encoding="utf-8")
    written = [summary]
    _plot_rig(directory / "rig.png", run)
    _plot_residuals(directory / "residuals.png", run, residuals)
    written += [directory / "rig.png", directory / "residuals.png"]
    written += _draw_frames(directory / "frames", run)
    contours = directory / "contours.npz"
    np.savez_compressed(
        contours,
        points=np.asarray(run.points),
        mask=np.asarray(run.mask),
        frames=np.asarray(run.frames),
        names=np.array(run.names, dtype=str),
        image_sizes=np.array(run.image_sizes, dtype=int),
        radius=np.float64(run.radius),
    )
    return [*written, contours]
