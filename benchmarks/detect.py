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

The reference runs in a worker process (one, started by 'spawn') with a CPU-time limit per image
(`--reference-timeout`, s): on dense texture `cv2.HoughCircles` can run for hours and cannot be
interrupted from Python (`reference_detect`). An image past the limit kills the worker (which is
started again for the next image) and counts as the reference finding nothing there, charged the
limit in CPU time; the summary gives the number of such images. Its CPU time is measured in the
worker (`time.process_time` around `reference_detect`). jaxcal runs in the main process.

    python benchmarks/detect.py --images 500 --seed 0 [--start 0] [--save per_ball.json]
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import multiprocessing
import pathlib
import signal
import sys
import time
import traceback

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
    points per kept detection (at least 40 % of the circle's circumference in inliers).

    Its cost is bounded by the edges rather than by the image size: `cv2.HoughCircles`
    estimates a radius for every accumulator cell over `param2` votes that is a local maximum,
    each by a histogram of the distances to the edge pixels within `maxRadius` of it. On a fine
    texture that passes Canny (scene 382 of seed 0, 1920 × 1080 `texture_fine`: 491,544 edge
    pixels, 24 % of the image) there are 388,000 such cells (at most 316 on the other scenes
    375–399, whose edges are ≤ 1.1 % of the pixels) and 7 · 10¹⁰ distances: over 20 min of CPU
    at the 20 ns a distance measured on crops of it. A smaller `maxRadius` would not save it
    (120 px: still ~100 s). The benchmark hence runs it under a time limit (`ReferenceWorker`)."""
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


def _worker_main(conn, limit):
    """Loop of the reference's worker process: receive an image (`(H, W)` or `(H, W, 3)`,
    uint8 or uint16) through `conn`, send back `("ok", outlines, cpu_s)` (the list of `(N, 2)`
    arrays of `reference_detect`, and its CPU seconds) or `("error", traceback)`; None ends it.
    A CPU-time timer of `limit` s (SIGPROF, whose default action ends the process, even inside
    OpenCV's C++) is armed around each call when the platform has one."""
    cv2.setNumThreads(1)
    timer = hasattr(signal, "setitimer") and limit > 0
    while True:
        image = conn.recv()
        if image is None:
            return
        try:
            if timer:
                signal.setitimer(signal.ITIMER_PROF, limit)
            start = time.process_time()
            out = reference_detect(image)
            msg = ("ok", out, time.process_time() - start)
        except Exception:  # noqa: BLE001 - sent to the parent, which raises it
            msg = ("error", traceback.format_exc())
        finally:
            if timer:
                signal.setitimer(signal.ITIMER_PROF, 0)
        conn.send(msg)


class ReferenceWorker:
    """`reference_detect` in a separate process with a time limit per image.

    `limit` (s) is CPU time of the worker where the platform has `signal.setitimer` (Linux,
    macOS), enforced by the worker itself; the parent also gives up after
    `wall_factor × limit + 30` wall-clock seconds (a worker starved of CPU, or without such a
    timer). Past either, or if the worker dies otherwise, it is killed and a fresh one is
    started on the next call.
    """

    def __init__(self, limit=60.0, wall_factor=5.0):
        self.limit = float(limit)
        self.wall = self.limit * wall_factor + 30.0  # + start-up and transfer
        self._ctx = multiprocessing.get_context("spawn")
        self._proc = self._conn = None

    def _start(self):
        parent, child = self._ctx.Pipe()
        self._proc = self._ctx.Process(target=_worker_main, args=(child, self.limit), daemon=True)
        self._proc.start()
        child.close()
        self._conn = parent

    def _kill(self):
        if self._proc is not None:
            self._proc.kill()
            self._proc.join()
            self._conn.close()
        self._proc = self._conn = None

    def __call__(self, image):
        """`reference_detect(image)` in the worker.

        **Returns:** `(outlines, cpu_s, failure)`: the list of `(N, 2)` arrays (px) and the CPU
        seconds of the call, failure None; or, when the worker ran past the limit or died,
        `(None, limit, why)` with why `"timeout"` or `"died (exit code N)"`.
        """
        if self._proc is None:
            self._start()
        msg = None
        try:
            self._conn.send(np.ascontiguousarray(image))
            if self._conn.poll(self.wall):
                msg = self._conn.recv()
        except (EOFError, OSError):  # the worker ended (its CPU timer fired, or it crashed)
            msg = None
        if msg is None:
            self._proc.join(1)
            code = self._proc.exitcode
            self._kill()
            timer = hasattr(signal, "SIGPROF") and code == -signal.SIGPROF
            why = "timeout" if code is None or timer else f"died (exit code {code})"
            return None, self.limit, why
        if msg[0] == "error":
            raise RuntimeError(f"reference_detect failed in the worker:\n{msg[1]}")
        return msg[1], msg[2], None

    def close(self):
        """End the worker (politely, then by force)."""
        if self._proc is None:
            return
        try:
            self._conn.send(None)
            self._proc.join(5)
        except (BrokenPipeError, OSError):
            pass
        self._kill()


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


def _print(name, rows, cpu, mp, timeouts=None, limit=None):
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
    if timeouts is not None:
        print(f"  timed out  {len(timeouts)} image(s) past {limit:g} s CPU (found nothing, "
              f"charged {limit:g} s each){': ' + str(timeouts) if timeouts else ''}")  # fmt: skip
    return {"recall": rec, "precision": prec, "s_per_mp": spm,
            "centre_median": float(np.median(err[:, 0])) if len(err) else None,
            "centre_p95": float(np.percentile(err[:, 0], 95)) if len(err) else None}  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--images", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=int, default=0,
                    help="first scene (scene i: seed + i, style STYLES[i %% n])")  # fmt: skip
    ap.add_argument("--reference-timeout", type=float, default=60.0,
                    help="CPU seconds the reference may spend on one image")  # fmt: skip
    ap.add_argument("--no-reference", action="store_true", help="skip the OpenCV reference")
    ap.add_argument("--save", type=str, default=None, help="write per-ball records (JSON)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    import jaxcal

    ref_name = "OpenCV HoughCircles + fitEllipse"
    detectors = {"jaxcal.detect_spheres": jaxcal.detect_spheres}
    worker = None
    if not args.no_reference:
        worker = ReferenceWorker(args.reference_timeout)
        detectors[ref_name] = worker
    try:
        _run(args, detectors, worker, ref_name)
    finally:
        if worker is not None:
            worker.close()


def _run(args, detectors, worker, ref_name):
    rows = {k: [] for k in detectors}
    cpu = dict.fromkeys(detectors, 0.0)
    timeouts = []
    styles, mp, records = [], 0.0, []
    t0 = time.perf_counter()
    indices = range(args.start, args.start + args.images)
    for n_done, i in enumerate(indices, 1):
        style = scenes.STYLES[i % len(scenes.STYLES)]
        s = scenes.make_scene(args.seed + i, style)
        styles.append(style)
        mp += s.image.shape[0] * s.image.shape[1] / 1e6
        found, timed_out = {}, False
        for name, fn in detectors.items():
            if fn is worker:
                out, t, why = worker(s.image)
                if out is None:
                    timed_out, out = True, []
                    timeouts.append(i)
                    h, w = s.image.shape[:2]
                    print(f"  image {i} (seed {args.seed + i}, {style}, {w}x{h}): reference "
                          f"{why} (limit {worker.limit:g} s)", flush=True)  # fmt: skip
            else:
                start = time.process_time()
                out = fn(s.image)
                t = time.process_time() - start
            cpu[name] += t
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
            if worker is not None:
                rec["reference_timed_out"] = timed_out
            records.append(rec)
        if n_done % 25 == 0:
            print(f"  {n_done}/{args.images} images, {time.perf_counter() - t0:.0f} s", flush=True)
    first = f", scenes {args.start}–{args.start + args.images - 1}" if args.start else ""
    print(f"{args.images} images ({mp:.1f} MP), seed {args.seed}{first}; balls scored: ≥ 60 % of "
          f"the outline visible; match: centre within 0.25 r, radius within 25 %")  # fmt: skip
    overall = {}
    for name in detectors:
        if name == ref_name:
            overall[name] = _print(name, rows[name], cpu[name], mp, timeouts, worker.limit)
            overall[name]["timed_out"] = timeouts
        else:
            overall[name] = _print(name, rows[name], cpu[name], mp)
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
