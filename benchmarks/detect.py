"""Sphere detection on generated photos with exact outlines: jaxcal.detect_spheres against an
OpenCV reference (cv2.HoughCircles, then cv2.fitEllipse on the Canny edge points near each
circle).

The photos come from tests/scenes.py, a generator independent of jaxcal.synth (its own camera,
tangent-cone conics, Oren–Nayar + Cook–Torrance shading, textured and cluttered backgrounds,
occluders, border cuts, blur, Poisson–Gaussian noise, JPEG, 8/16-bit, grey/colour); scene `i`
is of family `STYLES[i % len(STYLES)]` with seed `seed + i`.

Scoring (tests/scenes.py `evaluate`): a detector's outline points are undistorted with the
scene's K and (k1, k2) and an ellipse is fitted (direct fit, then Gauss–Newton on Sampson
distances). A detection matches a ball if its centre is within 0.25 × the ball's radius √(ab)
of the exact ellipse centre and its radius √(ab) within 25 %; matches are one-to-one, greedy by
distance. Recall: matched balls / balls with ≥ 60 % of the outline visible. Precision: detections
matched to some ball (a mostly hidden ball too) / detections. Errors on matched balls with
≥ 60 % visible: centre distance and |Δa|, |Δb| of the semi-axes (px). Time: CPU seconds per
megapixel (one thread: OpenCV and BLAS are limited to one).

    python benchmarks/detect.py --images 500 --seed 0 [--save per_ball.json]
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import pathlib
import sys
import time

import cv2
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
import scenes  # noqa: E402

TARGETS = {"recall": 0.99, "precision": 0.99, "median": 0.05, "p95": 0.2, "s_per_mp": 0.5}


def _grey8(image):
    img = image.astype(np.float32)
    if image.dtype == np.uint16:
        img = img / 257.0
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def reference_detect(image, min_radius=8):
    """The OpenCV baseline: circles from cv2.HoughCircles (gradient method) on the Gaussian-
    smoothed grey image, then for each circle the Canny edge points (same thresholds as the
    Hough's) within max(2, 12 %) of its radius, an ellipse by cv2.fitEllipse, and a second fit
    on the edge points within 1.5 px of the first ellipse. Returns a list of `(N, 2)` edge
    points per kept detection (at least 40 % of the circle's circumference in inliers)."""
    g = cv2.GaussianBlur(_grey8(image), (0, 0), 1.5)
    h, w = g.shape
    high = 100
    circles = cv2.HoughCircles(g, cv2.HOUGH_GRADIENT, dp=1, minDist=2 * min_radius,
                               param1=high, param2=30, minRadius=min_radius,
                               maxRadius=int(0.5 * min(h, w)))  # fmt: skip
    if circles is None:
        return []
    edges = cv2.Canny(g, high // 2, high)
    ey, ex = np.nonzero(edges)
    pts_all = np.c_[ex, ey].astype(float)
    out = []
    for cx, cy, r in circles[0]:
        d = np.abs(np.hypot(pts_all[:, 0] - cx, pts_all[:, 1] - cy) - r)
        pts = pts_all[d < max(2.0, 0.12 * r)]
        if len(pts) < 0.4 * 2 * np.pi * r or len(pts) < 10:
            continue
        (ecx, ecy), (W, H), ang = cv2.fitEllipse(pts.astype(np.float32))
        if min(W, H) <= 0:
            continue
        C = scenes.ellipse_to_conic([ecx, ecy, W / 2, H / 2, np.deg2rad(ang)])
        pts = pts[np.abs(scenes.sampson(C, pts)) < 1.5]
        if len(pts) < 0.4 * 2 * np.pi * r:
            continue
        out.append(pts)
    return out


def _summary(rows):
    true = sum(r["n_true"] for r in rows)
    found = sum(r["n_found"] for r in rows)
    det = sum(r["n_det"] for r in rows)
    false = sum(r["n_false"] for r in rows)
    err = np.concatenate([r["errors"] for r in rows]) if rows else np.zeros((0, 3))
    return true, found, det, false, err


def _fmt_err(x):
    if len(x) == 0:
        return "   n/a     n/a"
    return f"{np.median(x):7.3f} {np.percentile(x, 95):7.3f}"


def _print(name, rows, cpu, mp):
    true, found, det, false, err = _summary(rows)
    rec = found / max(true, 1)
    prec = 1 - false / max(det, 1)
    ax = np.maximum(err[:, 1], err[:, 2]) if len(err) else err[:, 0]
    spm = cpu / mp
    print(f"\n{name}")
    print(f"  recall     {100 * rec:6.2f} %  ({found}/{true})          target ≥ 99 %")
    print(f"  precision  {100 * prec:6.2f} %  ({det - false}/{det})          target ≥ 99 %")
    print(f"  centre error     median / p95 {_fmt_err(err[:, 0])} px   target ≤ 0.05 / 0.2")
    print(f"  semi-axis error  median / p95 {_fmt_err(ax)} px   (max of |Δa|, |Δb|)")
    print(f"  time       {spm:6.3f} s/MP  ({cpu:.1f} s CPU for {mp:.1f} MP)  target ≤ 0.5")
    return {"recall": rec, "precision": prec, "s_per_mp": spm,
            "centre_median": float(np.median(err[:, 0])) if len(err) else None,
            "centre_p95": float(np.percentile(err[:, 0], 95)) if len(err) else None}  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-reference", action="store_true", help="skip the OpenCV reference")
    ap.add_argument("--save", type=str, default=None, help="write per-ball records (JSON)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    import jaxcal

    detectors = {"jaxcal.detect_spheres": jaxcal.detect_spheres}
    if not args.no_reference:
        detectors["OpenCV HoughCircles + fitEllipse"] = reference_detect
    rows = {k: [] for k in detectors}
    cpu = dict.fromkeys(detectors, 0.0)
    styles, mp, records = [], 0.0, []
    t0 = time.perf_counter()
    for i in range(args.images):
        style = scenes.STYLES[i % len(scenes.STYLES)]
        s = scenes.make_scene(args.seed + i, style)
        styles.append(style)
        mp += s.image.shape[0] * s.image.shape[1] / 1e6
        found = {}
        for name, fn in detectors.items():
            start = time.process_time()
            out = fn(s.image)
            cpu[name] += time.process_time() - start
            res = scenes.evaluate(s, out)
            rows[name].append(res)
            found[name] = res
        for j, b in enumerate(s.balls):
            rec = {"image": i, "seed": args.seed + i, "style": style, "ball": j,
                   "size": list(s.params["size"]), "a": float(b.ellipse[2]),
                   "b": float(b.ellipse[3]), "visible": b.visible_fraction,
                   "contrast": b.contrast, "abs_contrast": b.abs_contrast,
                   "jpeg": s.params["jpeg"], "background": str(s.params["background"]),
                   "n_balls": len(s.balls)}  # fmt: skip
            for name, res in found.items():
                key = "jaxcal" if name.startswith("jaxcal") else "reference"
                inv = {bj: di for di, bj in res["matches"].items()}
                rec[key] = j in inv
                if j in inv:
                    e = res["ellipses"][inv[j]]
                    rec[key + "_centre_err"] = float(np.hypot(*(e[:2] - b.ellipse[:2])))
            records.append(rec)
        if (i + 1) % 25 == 0:
            print(f"  {i + 1}/{args.images} images, {time.perf_counter() - t0:.0f} s", flush=True)
    print(f"{args.images} images ({mp:.1f} MP), seed {args.seed}; balls scored: ≥ 60 % of the "
          f"outline visible; match: centre within 0.25 r, radius within 25 %")  # fmt: skip
    overall = {name: _print(name, rows[name], cpu[name], mp) for name in detectors}
    print(
        "\nper style: recall (found/true), precision (true detections/detections), "
        "centre error median/p95 px"
    )
    head = "".join(f" | {n[:30]:^44s}" for n in detectors)
    print(f"{'style':15s}{head}")
    for style in scenes.STYLES:
        line = f"{style:15s}"
        for name in detectors:
            sel = [r for r, st in zip(rows[name], styles, strict=True) if st == style]
            true, found, det, false, err = _summary(sel)
            line += (f" | {found:3d}/{true:<3d} {det - false:3d}/{det:<3d} "
                     f"{_fmt_err(err[:, 0]) if len(err) else '    n/a     n/a'}          ")  # fmt: skip
        print(line)
    if args.save:
        pathlib.Path(args.save).write_text(json.dumps({"overall": overall, "balls": records},
                                                      default=float))  # fmt: skip


if __name__ == "__main__":
    main()
