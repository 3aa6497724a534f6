"""Sphere outlines in photographs: proposals, robust ellipse fits, sub-pixel silhouette edges.

NumPy and OpenCV, not jitted: one image at a time, about 0.5 CPU-seconds a megapixel on one
thread over the generated images of `benchmarks/detect.py` (the 2-core machine the tests run on).

1. **Gradients**: each colour channel is smoothed by a Gaussian of `sigma` pixels and
   differentiated (Scharr); a point's edge strength along a direction `n` is
   `|g_n| = √(Σ_channels (∇I_c · n)²)`, so an edge between equally bright colours still counts
   and the polarity (ball brighter or darker than its background, which changes around one
   outline) does not matter.
2. **Proposals**: circles from `cv2.HoughCircles` (both accumulators) on a downscaled image.
3. **Robust fit**: along `M` normals of the proposal every local maximum of `|g_n|` within a wide
   band whose gradient is aligned with the normal is a candidate edge; RANSAC on 5-point conics
   (one point per normal) keeps the ellipse that the most normals support.
4. **Sub-pixel refinement**: along the normals of the current ellipse, the nearest aligned
   maximum of `|g_n|` in a narrow band, located by parabolic interpolation; a geometric
   (Sampson-distance) ellipse fit with Tukey weights; repeated until the ellipse settles. Edges
   of occluders, shadows and highlights are off the ellipse or misaligned with its normal and
   are dropped as outliers.
5. **Verification**: a sphere is kept if enough of its outline (`min_coverage`) is supported
   within `inlier_px`, with a small robust residual, its interior is shaded (not a flat
   painted disc), and it is not a cast shadow on a textured surface (inside a shadow the
   texture goes on; inside a ball, once the smooth shading is removed, it does not). Of two verified
   outlines of one sphere the outer is kept: the silhouette is the outermost contour, an inner
   one runs partly along an occluder's edge, a shadow terminator or a print ring.
6. **Edge-profile correction**: the gradient maximum of a smoothed image is pulled toward the
   side whose brightness slopes toward the edge (a shaded limb brightens inward: 0.1–0.3 px on
   renders). Along each normal a blurred step with a linear background on each side is fitted
   to the unsmoothed image; the points move by the running median of the difference and the
   ellipse is refitted.
7. **Unlit limb**: where a ball darker than its background is lit from the side, the shading's
   terminator can be a stronger edge than the silhouette just outside it; on arcs where an
   edge of the opposite polarity (or a separate one of the same polarity: a limb between the
   lit side's and the wall's brightness) lies outside the outline, the points move out to it,
   and the refitted ellipse is kept if it fits as well and is larger
   (`_limb_beyond_terminator`). An outline that fails verification is moved out the same way
   and verified again.
8. **Lit limb**: a matte ball brighter than its background falls off steeply toward its lit
   limb (`n·l` grows like `√d` with the distance inside), with the step, and the step fit of 6
   sits 0.2–1.5 px inside. The final outlines under `LIMB_SHADING_MAX_PX` are fitted once
   more with that falloff inside the step, one amplitude per channel for the whole outline,
   and the points of the arcs it fits move (`_limb_shading_correct`).

Pixels follow OpenCV: x right, y down, origin at the centre of the top-left pixel.
"""

import cv2
import numpy as np

_ALIGN = np.cos(np.deg2rad(25.0))  # an edge's gradient within 25° of the ellipse normal
# Largest systematic residual (running median, RMS) of an outline under `small_radius`, px:
# 0.02-0.08 on the generated small balls, 0.08-0.4 on texture and brick corners.
SMALL_BIAS_PX = 0.15
# Largest spread (px) of a small outline accepted with less than `small_coverage` of it
# supported: on the generated balls of 10–17 px cut by the border, occluders or neighbours
# (50–70 % supported) 0.02–0.07; on texture and JPEG outlines of that size and support
# 0.09–0.40.
SMALL_PARTIAL_SPREAD_PX = 0.08
# Hough circles are tried `proposals` at a time per radius band and accumulator; while such a
# round adds at least `CROWD_YIELD` spheres (a crowd), the next round is tried too, up to
# `CROWD_ROUNDS` rounds.
CROWD_YIELD = 4
CROWD_ROUNDS = 5
# Canny's upper threshold in the Hough search of the bands searched at full resolution (under
# 15 px): at 100, balls of 13–16 px with under ~40 grey levels of contrast leave no edges.
HOUGH_CANNY = 50
# Least fraction of a small proposal's normals in the coarse RANSAC consensus (`_fit_candidate`).
SMALL_SUPPORT = 0.45
# The proposals' radius bands are [15, 30), [30, 60), ... px (and [7.5, 15) below): `_proposals`.
BAND_EDGE_PX = 15.0
# A found outline whose systematic residual is under this (px) is not fitted again from other
# proposals of the same circle (one above may be a mix of its silhouette and other edges).
SETTLED_BIAS_PX = 0.2
# A verified outline with a systematic residual over this (px) is fitted again from other
# random streams (good fits: 0.02–0.1 px), at most `RANSAC_RETRIES` times (`_fit_proposal`).
RETRY_BIAS_PX = 0.1
RANSAC_RETRIES = 2
# A verified outline with under `min_coverage + MARGINAL_COVERAGE` of its normals supported is
# checked against the fit started from its proposal circle, which needs `CHECK_COVERAGE_SHARE
# × min_coverage` (`_fit_candidate`).
MARGINAL_COVERAGE = 0.15
CHECK_COVERAGE_SHARE = 0.8
# `_refine` gives up after its third iteration if under this share of `min_coverage` of the
# normals hold kept points within `inlier_px` (most proposals on texture and bricks).
EARLY_COVERAGE_SHARE = 0.8
# A ball's unlit limb against another background: on the normals of an arc, an edge of the
# opposite polarity to the outline's (or a separate one of the same), at least `LIMB_RATIO` of
# its strength, within `LIMB_REACH` of the semi-minor axis (+ 2 px) outside it, is the
# silhouette and the outline's edge the shading's terminator (`_limb_beyond_terminator`).
# Measured on the 500 generated scenes of benchmarks/detect.py: unlit limbs 5 grey levels under
# their background against a terminator's ramp of 6–8 levels a pixel (0.3–0.5 of it, with the
# noise), unlit crescents 8 px wide on a 22 px ball; at 0.5 and 0.3 seven outlines stayed on the
# terminator (centres 1–4 px off) and five balls were missed, at 0.25 and 0.5 none of them, no
# centre more than 0.15 px worse.
LIMB_RATIO = 0.25
LIMB_REACH = 0.5
# A ball brighter than its background falls off toward its lit limb (`_limb_shading_offsets`):
# the final outlines' points on a lit arc move to the step under that falloff by up to this
# (measured on the generated scenes: 0.2–1.2 px inward before, the steps within 1 px).
LIMB_SHADING_MOVE_PX = 1.5
LIMB_SHADING_POINTS = 128  # normals fitted on an outline, at most about
# ... and the outline is left as it is unless its lit arcs move by this much (median): on ideal
# Lambert balls over 60 px the plain step is within 0.05 px and the falloff's own error
# (a weak falloff taken normal by normal, the blur's shape) about +0.1 px.
LIMB_SHADING_LEAST_PX = 0.15
# Only outlines whose semi-minor axis is under this (px) are corrected: on ideal Lambert balls
# (no roughness) the step with the falloff is 0.02 px off at 15 px, where the plain step is
# 0.14 px inside, but +0.06–0.12 px at 30–100 px, where the plain step is within 0.08 px, and
# on the demo video's balls it moved fx by +1.7 %; the generated scenes' rough balls gain at
# every size (p95 0.218 → 0.185 px with no limit, → 0.203 with this one).
LIMB_SHADING_MAX_PX = 20.0
# An outline wholly inside a larger one is a nearer sphere in front of it, not the edge of a
# highlight or of the shading, if it fits its ellipse like a silhouette: a systematic residual
# under `ENCLOSED_BIAS_PX`, or under `ENCLOSED_COMPLETE_BIAS_PX` with at least
# `ENCLOSED_COVERAGE` of it supported. Measured on the generated crowds, such spheres: 0.03–0.05
# px at coverage 0.59–1.0, 0.076 at 0.85; not silhouettes: 0.090 at 0.70 (an outline 2.3 px off
# a partly hidden ball), 0.23 at 0.5 (a shading edge inside a ball of the demo photos).
ENCLOSED_BIAS_PX = 0.06
ENCLOSED_COMPLETE_BIAS_PX = 0.12
ENCLOSED_COVERAGE = 0.8


# --------------------------------------------------------------------------- ellipse helpers
def _ellipse_points(e, t):
    """Points `(M, 2)` and outward unit normals `(M, 2)` of the ellipse `e = (cx, cy, a, b, θ)`
    at parameters `t` (radians)."""
    cx, cy, a, b, th = e
    c, s = np.cos(th), np.sin(th)
    u, v = a * np.cos(t), b * np.sin(t)
    pts = np.stack([cx + c * u - s * v, cy + s * u + c * v], -1)
    nu, nv = np.cos(t) / a, np.sin(t) / b
    nrm = np.stack([c * nu - s * nv, s * nu + c * nv], -1)
    return pts, nrm / np.linalg.norm(nrm, axis=1, keepdims=True)


def _conic_to_ellipse(C):
    """`(cx, cy, a, b, θ)` of a conic `(3, 3)`, or None if it is not a real ellipse (the
    2 × 2 eigenproblem in closed form: this runs thousands of times an image)."""
    if not np.all(np.isfinite(C)):
        return None
    p, q, r = float(C[0, 0]), float(C[0, 1]), float(C[1, 1])
    det = p * r - q * q
    if det <= 0:
        return None
    u, v = float(C[0, 2]), float(C[1, 2])
    cx, cy = (q * v - r * u) / det, (q * u - p * v) / det  # A c = −(u, v)
    value = -(float(C[2, 2]) + u * cx + v * cy)  # (x − c)ᵀ A (x − c) = value
    if value == 0:
        return None
    p, q, r = p / value, q / value, r / value
    mean, half = 0.5 * (p + r), np.hypot(0.5 * (p - r), q)
    lo, hi = mean - half, mean + half  # eigenvalues, ascending: major axis first
    if lo <= 0:
        return None
    # Eigenvector of `lo`: (q, lo − p) or (lo − r, q), whichever is longer (for a circle,
    # q = 0 and lo = p = r: θ = 0).
    if abs(p - lo) >= abs(r - lo):
        vx, vy = q, lo - p
    else:
        vx, vy = lo - r, q
    if vx == 0 and vy == 0:
        vx = 1.0
    th = np.arctan2(vy, vx)
    return np.array([cx, cy, 1 / np.sqrt(lo), 1 / np.sqrt(hi), th])


def _ellipse_to_conic(e):
    """Conic `(3, 3)` of `(cx, cy, a, b, θ)`, `(x − c)ᵀ A (x − c) − 1` scaled so that A is the
    2 × 2 block."""
    cx, cy, a, b, th = e
    c, s = np.cos(th), np.sin(th)
    ia, ib = 1 / (a * a), 1 / (b * b)
    a11, a12, a22 = c * c * ia + s * s * ib, c * s * (ia - ib), s * s * ia + c * c * ib
    b1, b2 = -(a11 * cx + a12 * cy), -(a12 * cx + a22 * cy)
    f = a11 * cx * cx + 2 * a12 * cx * cy + a22 * cy * cy - 1
    return np.array([[a11, a12, b1], [a12, a22, b2], [b1, b2, f]])


def _sampson(C, pts):
    """Sampson distances `(…)` of points `(…, 2)` to conics `C` (broadcast `(…, 3, 3)`), px."""
    x, y = pts[..., 0], pts[..., 1]
    a, b, c = C[..., 0, 0], C[..., 0, 1], C[..., 1, 1]
    d, e, f = C[..., 0, 2], C[..., 1, 2], C[..., 2, 2]
    gx, gy = a * x + b * y + d, b * x + c * y + e
    val = x * (gx + d) + y * (gy + e) + f
    return val / (2 * np.sqrt(gx * gx + gy * gy) + 1e-300)


def _sampson_residuals(p, xy, sw, scale2, jacobian=False):
    """Weighted Sampson distances `sw · d` `(N,)` (px) of points `xy` `(2, N)` to the ellipse
    `p = (cx, cy, M00, M01, M11)`: `(x − c)ᵀ A (x − c) = 1`, `A = M / scale2`; with
    `jacobian`, also their derivatives `(5, N)` in `p`.

    With `u = x − c`, `g = A u` (half the conic's gradient) and `v = uᵀ A u − 1`,
    `d = v / s`, `s = 2 |g|`, so `∂d = ∂v / s − v ∂s / s²` and `∂s = 2 (gx ∂gx + gy ∂gy) / |g|`;
    per parameter `(∂v, ∂gx, ∂gy)`: cx `(−2 gx, −a, −b)`, cy `(−2 gy, −b, −c)`, M00
    `(ux², ux, 0) / scale2`, M01 `(2 ux uy, uy, ux) / scale2`, M11 `(uy², 0, uy) / scale2`
    (`a, b, c` the entries of `A`)."""
    ux, uy = xy[0] - p[0], xy[1] - p[1]
    a, b, c = p[2] / scale2, p[3] / scale2, p[4] / scale2
    gx, gy = a * ux + b * uy, b * ux + c * uy
    v = ux * gx + uy * gy - 1
    norm = np.sqrt(gx * gx + gy * gy)
    s = 2 * norm + 1e-300
    r = sw * (v / s)
    if not jacobian:
        return r
    q = sw * v / (s * s) * 2 / (norm + 1e-300)  # multiplies (gx ∂gx + gy ∂gy)
    t = sw / s  # multiplies ∂v
    qx, qy, tux = q * gx, q * gy, t * ux
    J = np.empty((5, len(ux)))  # rows: contiguous for JJᵀ
    J[0] = -2 * t * gx + (qx * a + qy * b)
    J[1] = -2 * t * gy + (qx * b + qy * c)
    J[2] = (tux * ux - qx * ux) / scale2
    J[3] = (2 * tux * uy - (qx * uy + qy * ux)) / scale2
    J[4] = (t * uy * uy - qy * uy) / scale2
    return r, J


_DIAGONAL = np.arange(5), np.arange(5)


def _fit_geometric(pts, e0, weights=None, iters=8):
    """Ellipse `(cx, cy, a, b, θ)` minimising `Σ w d²` (d: Sampson distance) over points `pts`
    `(N, 2)`, Gauss–Newton with step halving, from `e0`.

    The parameters are the centre and the quadratic form `(x − c)ᵀ M (x − c) = 1`, `M` scaled
    by the squared radius: unlike `(a, b, θ)` they are not degenerate for a circle, where θ is
    undetermined and a step in it would be rejected (`_sampson_residuals`). This runs some
    150 times an image on a few hundred points: its scalars stay Python floats."""
    w = np.ones(len(pts)) if weights is None else weights
    sw = np.sqrt(w)
    xy = np.ascontiguousarray(pts.T)
    scale2 = max(float(e0[2]), 1.0) ** 2
    M0 = _ellipse_to_conic(e0)[:2, :2] * scale2
    p = np.array([e0[0], e0[1], M0[0, 0], M0[0, 1], M0[1, 1]], float)
    r, J = _sampson_residuals(p, xy, sw, scale2, jacobian=True)
    rr = float(r @ r)
    for _ in range(iters):
        JtJ = J @ J.T
        JtJ[_DIAGONAL] = (JtJ[_DIAGONAL] + 1e-12) * (1 + 1e-9)  # a trace of damping
        step = np.linalg.solve(JtJ, -(J @ r))
        for halving in range(4):
            p_new = p + step
            m00, m01, m11 = float(p_new[2]), float(p_new[3]), float(p_new[4])
            if m00 > 0 and m00 * m11 > m01 * m01:  # still an ellipse
                # The first trial carries its Jacobian (most steps are taken whole): the next
                # iteration's, without evaluating the residuals a second time.
                if halving == 0:
                    r_new, J_new = _sampson_residuals(p_new, xy, sw, scale2, jacobian=True)
                else:
                    r_new, J_new = _sampson_residuals(p_new, xy, sw, scale2), None
                rr_new = float(r_new @ r_new)
                if rr_new <= rr:  # False for NaN
                    break
            step = 0.5 * step
        else:
            break
        p = p_new
        if max(abs(step[0]), abs(step[1])) < 1e-5 and np.max(np.abs(step[2:])) < 1e-8:
            break
        if J_new is None:  # a halved step: its Jacobian (the residuals are those tried)
            r_new, J_new = _sampson_residuals(p, xy, sw, scale2, jacobian=True)
        r, J, rr = r_new, J_new, rr_new
    A = np.array([[p[2], p[3]], [p[3], p[4]]]) / scale2
    b = -A @ p[:2]
    C = np.array([[A[0, 0], A[0, 1], b[0]], [A[1, 0], A[1, 1], b[1]],
                  [b[0], b[1], p[:2] @ A @ p[:2] - 1]])  # fmt: skip
    e = _conic_to_ellipse(C)
    return e if e is not None else np.full(5, np.nan)


def _conics_through_5(pts):
    """Conics `(T, 3, 3)` through each set of 5 points `(T, 5, 2)` (px).

    Of the pencil of conics through the first four points, spanned by the line pairs
    (p₁p₃, p₂p₄) and (p₁p₄, p₂p₃), the member through the fifth: `C = B(p₅) A − A(p₅) B`.
    Where the points do not determine one ellipse (three on a line) it is a line pair or zero,
    which `_is_ellipse_batch` rejects. The lines are formed about the points' centroid (for the
    rounding), then moved to pixels."""
    centre = pts.mean(axis=1)  # (T, 2)
    x, y = np.moveaxis(pts - centre[:, None], -1, 0)  # (T, 5) each
    cx, cy = centre[:, 0], centre[:, 1]

    def line(i, j):  # p_i × p_j, homogeneous (x, y, 1), moved from the centroid to pixels
        l0, l1, l2 = y[:, i] - y[:, j], x[:, j] - x[:, i], x[:, i] * y[:, j] - x[:, j] * y[:, i]
        at5 = l0 * x[:, 4] + l1 * y[:, 4] + l2
        return np.stack([l0, l1, l2 - l0 * cx - l1 * cy], -1), at5

    (l13, a13), (l24, a24), (l14, a14), (l23, a23) = line(0, 2), line(1, 3), line(0, 3), line(1, 2)
    pair_a = l13[:, :, None] * l24[:, None, :]
    pair_b = l14[:, :, None] * l23[:, None, :]
    C = (a14 * a23)[:, None, None] * pair_a - (a13 * a24)[:, None, None] * pair_b
    return C + np.swapaxes(C, 1, 2)


def _is_ellipse_batch(C):
    """Whether each conic `(T, 3, 3)` is a real ellipse."""
    det2 = C[:, 0, 0] * C[:, 1, 1] - C[:, 0, 1] ** 2
    return (det2 > 0) & (np.linalg.det(C) * C[:, 0, 0] < 0)


# --------------------------------------------------------------------------- image sampling
class _Gradients:
    """Smoothed per-channel gradients of an image, sampled at arbitrary points."""

    def __init__(self, image, sigma):
        img = image.astype(np.float32)
        if img.ndim == 2:
            img = img[..., None]
        self.channels = []
        self.raw = []
        for k in range(img.shape[2]):
            ch = np.ascontiguousarray(img[..., k])
            self.raw.append(ch)
            if sigma > 0:
                ch = cv2.GaussianBlur(ch, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
            gx = cv2.Scharr(ch, cv2.CV_32F, 1, 0, scale=1 / 32, borderType=cv2.BORDER_REPLICATE)
            gy = cv2.Scharr(ch, cv2.CV_32F, 0, 1, scale=1 / 32, borderType=cv2.BORDER_REPLICATE)
            self.channels.append((gx, gy))
        # Noise of |g_n| for unit white pixel noise: the filters' response to an impulse.
        imp = np.zeros((41, 41), np.float32)
        imp[20, 20] = 1
        if sigma > 0:
            imp = cv2.GaussianBlur(imp, (0, 0), sigma)
        kx = cv2.Scharr(imp, cv2.CV_32F, 1, 0, scale=1 / 32)
        self.gain = float(np.sqrt((kx.astype(float) ** 2).sum()))

    def values(self, pts):
        """Unsmoothed channel values `(…, C)` at points `(…, 2)` (bilinear)."""
        shape = pts.shape[:-1]
        mx, my, size = _remap_grid(pts)
        out = [cv2.remap(ch, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
               .ravel()[:size] for ch in self.raw]  # fmt: skip
        return np.stack(out, -1).astype(float).reshape(*shape, len(out))

    def along(self, pts, nrm):
        """`(g_n², |∇|²)` summed over channels at points `(…, 2)`, directions `(…, 2)`."""
        shape = pts.shape[:-1]
        mx, my, size = _remap_grid(pts)
        nx, ny = nrm[..., 0].reshape(-1), nrm[..., 1].reshape(-1)
        gn2 = np.zeros(size)
        g2 = np.zeros(size)
        for gx, gy in self.channels:
            sx = cv2.remap(gx, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            sy = cv2.remap(gy, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            sx, sy = sx.ravel()[:size].astype(float), sy.ravel()[:size].astype(float)
            gn = sx * nx + sy * ny
            gn2 += gn * gn
            g2 += sx * sx + sy * sy
        return gn2.reshape(shape), g2.reshape(shape)


def _remap_grid(pts):
    """`cv2.remap` maps for points `(…, 2)`: maps must be under 32767 on a side, so the points
    go on a `(rows, 1024)` grid, padded off the image. Returns `(map_x, map_y, n_points)`."""
    size = int(np.prod(pts.shape[:-1]))
    width = 1024
    padded = -(-size // width) * width
    mx = np.full(padded, -10, np.float32)
    my = np.full(padded, -10, np.float32)
    mx[:size], my[:size] = pts[..., 0].ravel(), pts[..., 1].ravel()
    return mx.reshape(-1, width), my.reshape(-1, width), size


def _noise_level(gray):
    """Pixel noise standard deviation (Immerkær 1996: Laplacian-difference MAD estimator)."""
    k = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], np.float32)
    resp = np.abs(cv2.filter2D(gray.astype(np.float32), -1, k)[1:-1, 1:-1]).ravel()
    return float(1.4826 * _median_large(resp) / 6.0)


def _profile_peaks(strength, aligned, offsets, threshold):
    """Local maxima of `strength` `(M, J)` along each row above `threshold` where `aligned`;
    returns `(peak offsets (M, J), valid (M, J))` with parabolic sub-sample positions."""
    s = strength
    is_max = np.zeros_like(s, bool)
    is_max[:, 1:-1] = (s[:, 1:-1] >= s[:, :-2]) & (s[:, 1:-1] > s[:, 2:])
    valid = is_max & aligned & (s >= threshold)
    left, right = np.empty_like(s), np.empty_like(s)  # np.roll's values (wrapping round)
    left[:, 1:], left[:, 0] = s[:, :-1], s[:, -1]
    right[:, :-1], right[:, -1] = s[:, 1:], s[:, 0]
    denom = left - 2 * s + right
    delta = np.where(denom < 0, 0.5 * (left - right) / np.where(denom < 0, denom, -1), 0.0)
    delta = np.clip(delta, -0.5, 0.5)
    step = offsets[1] - offsets[0]
    return offsets[None] + delta * step, valid


def _sample_profiles(grads, e, n_normals, half_width, step):
    """Edge strength `(M, J)` and alignment along `M` normals of `e`, offsets `(J,)`."""
    t = np.linspace(0, 2 * np.pi, n_normals, endpoint=False)
    pts, nrm = _ellipse_points(e, t)
    offsets = np.arange(-half_width, half_width + 1e-9, step)
    line = pts[:, None] + offsets[None, :, None] * nrm[:, None]
    gn2, g2 = grads.along(line, np.broadcast_to(nrm[:, None], line.shape))
    strength = np.sqrt(gn2)
    aligned = gn2 >= _ALIGN**2 * g2
    return pts, nrm, offsets, strength, aligned


# --------------------------------------------------------------------------- per-candidate fit
def _ransac(cands, valid, weight, rng, threshold, n_trials):
    """The ellipse with the strongest support: `cands` `(M, P, 2)` candidate edge points per
    normal, `valid` `(M, P)`, `weight` `(M, P)` their edge strengths. The score of an ellipse
    sums, over the normals, the strongest candidate within `threshold` px of it (the silhouette
    is usually the strongest edge, stronger than texture on the ball or behind it). Returns
    `(conic, number of supporting normals)` or `(None, 0)`."""
    rows = np.nonzero(valid.any(axis=1))[0]
    if len(rows) < 8:
        return None, 0
    # 5 normals from 5 different sectors of the outline (a well-conditioned sample), then on
    # each a candidate drawn with probability ∝ strength² (the silhouette is usually the
    # strongest edge, so most samples are all-silhouette).
    sector = (rows * 5) // len(valid)
    pick_rows = np.empty((n_trials, 5), int)
    for k in range(5):
        members = rows[sector == k]
        if len(members) == 0:
            members = rows
        pick_rows[:, k] = members[rng.integers(0, len(members), n_trials)]
    w2 = np.where(valid, weight, 0.0) ** 2
    cdf = np.cumsum(w2, axis=1)
    cdf = cdf / np.maximum(cdf[:, -1:], 1e-300)
    u = rng.random(pick_rows.shape)
    col = (cdf[pick_rows] < u[..., None]).sum(axis=-1)
    col = np.minimum(col, valid.shape[1] - 1)
    C = _conics_through_5(cands[pick_rows, col])
    good = _is_ellipse_batch(C)
    if not np.any(good):
        return None, 0
    C = C[good]
    score = _ransac_scores(C, cands, np.where(valid, weight, 0.0), threshold)  # (T, M)
    best = int(np.argmax(score.sum(axis=1)))
    return C[best], int((score[best] > 0).sum())


def _ransac_scores(C, cands, weight, threshold, block=64):
    """Support of each conic `C` `(T, 3, 3)` on each normal: the largest `weight` `(M, P)`
    of the normal's candidates `cands` `(M, P, 2)` within Sampson distance `threshold` (px) of
    the conic, 0 if none. Returns `(T, M)`.

    The Sampson test `|v| / (2 |g|) < threshold` (`v = xᵀ C x`, `g` the first two entries of
    `C x`) is evaluated squared, with `C x` as one matrix product, in blocks of `block`
    conics that stay in cache; the candidates lie candidate-major so that the largest over a
    normal's candidates is taken across contiguous rows."""
    m, p = weight.shape
    x = np.moveaxis(cands, 1, 0).reshape(-1, 2)  # (P M, 2)
    xh = np.c_[x, np.ones(len(x))]
    w = np.moveaxis(weight, 1, 0).reshape(-1)
    t4 = 4.0 * threshold * threshold
    score = np.empty((len(C), m))
    for start in range(0, len(C), block):
        Cb = C[start : start + block]
        g = (Cb.reshape(-1, 3) @ xh.T).reshape(len(Cb), 3, -1)  # C x: (B, 3, P M)
        gx, gy = g[:, 0], g[:, 1]
        v = x[:, 0] * gx + x[:, 1] * gy + g[:, 2]
        near = v * v < t4 * (gx * gx + gy * gy)
        score[start : start + block] = np.where(near, w, 0.0).reshape(len(Cb), p, m).max(axis=1)
    return score


def _tukey(r, scale):
    u = r / (4.685 * scale)
    return np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)


def _median(x):
    """`np.median` of a 1-D array of finite values (the same value, a tenth of the overhead on
    the short arrays of the outline fits; NaN if empty)."""
    n = len(x)
    if n == 0:
        return np.nan
    k = n // 2
    part = np.partition(x, k if n % 2 else (k - 1, k))
    return part[k] if n % 2 else (part[k - 1] + part[k]) / 2


def _median_large(x):
    """`np.median` of a large 1-D array of finite values (the same value): the middle ranks
    are bracketed by the 45th and 55th percentiles of a sample of ~4,000 values, and only the
    values in the bracket are partitioned (a third of the time of partitioning them all on an
    image's million values); where the bracket misses them, all are partitioned."""
    n = len(x)
    k = n // 2
    ranks = (k,) if n % 2 else (k - 1, k)
    if n >= 65536:
        lo, hi = np.quantile(x[:: n // 4096], [0.45, 0.55])
        below = np.count_nonzero(x < lo)
        inside = x[(x >= lo) & (x <= hi)]
        if below <= ranks[0] and ranks[-1] < below + len(inside):
            inside.partition([r - below for r in ranks])
            mid = [inside[r - below] for r in ranks]
            return mid[0] if n % 2 else (mid[0] + mid[1]) / 2
    return _median(x)


def _percentile(x, q):
    """`np.percentile(x, q)` of a 1-D array of finite values, `q` a percentage (the same value,
    NumPy's linear interpolation and its rounding, by one partition)."""
    n = len(x)
    virtual = (n - 1) * (q / 100)  # NumPy's virtual index, as it rounds
    lo = int(np.clip(np.floor(virtual), 0, n - 1))
    hi = min(lo + 1, n - 1)
    part = np.partition(x, (lo, hi))
    a, b, t = part[lo], part[hi], virtual - np.floor(virtual)
    diff = b - a
    return b - diff * (1 - t) if t >= 0.5 else a + diff * t


def _nanmedian_rows(v):
    """`np.nanmedian(v, axis=1)` of `v` `(N, W)` (the same values: NaN where a row has none),
    by sorting the rows (NaN sort last)."""
    v = np.sort(v, axis=1)
    k = np.isfinite(v).sum(axis=1)
    rows = np.arange(len(v))
    lo, hi = v[rows, np.maximum(k - 1, 0) // 2], v[rows, np.minimum(k // 2, v.shape[1] - 1)]
    return np.where(k > 0, np.where(k % 2, lo, (lo + hi) / 2), np.nan)


def _rolling_median(x, window, nan=False):
    """Median of each point's `window` (odd) neighbours along the (closed) outline (ignoring
    NaN if `nan`)."""
    half = window // 2
    index = np.arange(len(x))[:, None] + np.arange(-half, half + 1)
    view = x[index % len(x)]  # (N, window)
    if nan:
        return _nanmedian_rows(view)
    return np.partition(view, half, axis=1)[:, half]  # np.median's value, less overhead


def _local_weights(r, scale):
    """Robust weights of outline points with residuals `r` (in outline order).

    A point is kept if it is near the ellipse (Tukey, `scale` px) *and* on a locally smooth
    curve: silhouette edges form a continuous curve whose residuals vary slowly along the
    outline, while occluders, shadows and texture give points that scatter. `noise` is the
    local scatter of the kept points (1.4826 × median absolute deviation from the rolling
    median), a model-free measure of the sub-pixel precision.
    """
    if len(r) < 16:
        return _tukey(r, scale), 0.0
    dev = np.abs(r - _rolling_median(r, 9))
    scatter = _rolling_median(dev, 15)
    noise = max(1.4826 * _median(dev), 0.02)
    smooth = (dev < 4 * noise + 0.1) & (scatter < 2 * noise + 0.1)
    w = _tukey(r, scale) * smooth
    kept = w > 0
    noise = 1.4826 * _median(dev[kept]) if kept.any() else np.inf
    return w, noise


def _isolated(index, n, keep, min_run):
    """Which kept points lie on short arcs: `index` `(N,)` the normal (of `n` around the
    outline) each point was found on, `keep` `(N,)` whether it is kept. Kept points on
    consecutive normals (gaps of at most one normal, wrapping round) form an arc; those on
    arcs of fewer than `min_run` points are isolated: edges of texture or of a dark wall that
    happen to cross the ellipse, not the silhouette, which is a continuous curve."""
    k = np.nonzero(keep)[0]
    out = np.zeros(len(index), bool)
    if len(k) == 0:
        return out
    gaps = np.diff(np.r_[index[k], index[k[0]] + n]) > 2  # gap after each kept point
    if not gaps.any():
        return out
    # Arcs between gaps, starting after the first gap (so that the wrap-round arc is one).
    start = int(np.argmax(gaps)) + 1
    order = np.roll(np.arange(len(k)), -start)
    arc = np.cumsum(np.r_[0, gaps[order][:-1]])
    sizes = np.bincount(arc)
    out[k[order]] = sizes[arc] < min_run
    return out


def _refine(grads, e, threshold, params):
    """Sub-pixel iterations on ellipse `e`.

    Returns `(e, points, weights, noise, n_normals)` or None: the edge points of the last
    iteration in outline order, their robust weights (0 for outliers) and the local scatter of
    the kept ones (px).
    """
    sigma = params["sigma"]
    narrow = max(2.0, 2.5 * sigma + 1.0)
    scale = 1.0
    for it in range(params["iterations"]):
        # A wider band while the ellipse may still be pixels off.
        half = max(narrow, (6.0, 4.0)[it] if it < 2 else 0.0)
        n = int(np.clip(2 * np.pi * np.sqrt((e[2] ** 2 + e[3] ** 2) / 2) / params["spacing"],
                        64, params["max_normals"]))  # fmt: skip
        base, nrm, offsets, strength, aligned = _sample_profiles(grads, e, n, half, 0.5)
        peak, valid = _profile_peaks(strength, aligned, offsets, threshold)
        has = valid.any(axis=1)
        if has.sum() < 8:
            return None
        # On each normal the strongest aligned maximum while the ellipse may be pixels off,
        # then the strongest weighted by closeness to the current ellipse (1.5 px scale).
        near = 1.0 if it < 2 else np.exp(-0.5 * (peak / 1.5) ** 2)
        j = np.argmax(np.where(valid, strength * near, -1.0), axis=1)
        if it >= 2 and params["outermost"] > 0:
            # The silhouette is the outermost edge of the ball: a thin bright rim (Fresnel
            # reflection) or a print ring just inside it gives a second, inner maximum.
            best = strength[np.arange(n), j]
            strong = valid & (strength >= params["outermost"] * best[:, None])
            last = strong.shape[1] - 1 - np.argmax(strong[:, ::-1], axis=1)
            j = np.where(strong.any(axis=1), last, j)
        off = peak[np.arange(n), j]
        edge = base + off[:, None] * nrm
        pts = edge[has]
        index = np.nonzero(has)[0]
        # Reweighted fits on this point set, the robust scale shrinking with the residuals.
        for _ in range(2):
            r = _sampson(_ellipse_to_conic(e), pts)
            w, noise = _local_weights(r, scale)
            if it >= 2:  # once the ellipse is near: the silhouette's continuous arcs only
                w[_isolated(index, n, w > 0, params["min_arc"])] = 0.0
            if (w > 0).sum() < 8:
                return None
            e_new = _fit_geometric(pts, e, w, iters=3)
            if not np.all(np.isfinite(e_new)) or min(e_new[2:4]) <= 0:
                return None
            moved = np.max(np.abs(e_new[:4] - e[:4]))
            e = e_new
            if it >= 1:
                r = _sampson(_ellipse_to_conic(e), pts)
                scale = min(1.0, max(1.4826 * _median(np.abs(r[w > 0])), 0.1))
        if it == 2 and np.sum((w > 0) & (np.abs(r) < params["inlier_px"])) < (
            EARLY_COVERAGE_SHARE * params["min_coverage"] * n
        ):
            return None  # far from the coverage a verified outline needs: not a silhouette
        if it >= 3 and moved < 1e-3:
            break
    # Isolated points (short arcs) out, and the ellipse refitted to the continuous arcs; they
    # still count as support of the outline (`isolated`: how many lie within 1 px).
    for final in (False, True):
        r = _sampson(_ellipse_to_conic(e), pts)
        w, noise = _local_weights(r, scale)
        alone = _isolated(index, n, w > 0, params["min_arc"])
        w[alone] = 0.0
        if (w > 0).sum() < 8:
            return None
        if not final:
            e = _fit_geometric(pts, e, w, iters=3)
    isolated = int((alone & (np.abs(r) < params["inlier_px"])).sum())
    return e, pts, w, noise, n, isolated


def _step_bases(offsets, centres, widths):
    """Orthonormal bases `(S, W, J, 4)` of the blurred-step model along a profile sampled at
    `offsets` `(J,)`: `(1 − Φ)(l₀ + l₁ s) + Φ (r₀ + r₁ s)`, `Φ = Φ((s − s₀) / w)`, for each
    step position `s₀` in `centres` `(S,)` and blur `w` in `widths` `(W,)`."""
    q, _ = np.linalg.qr(np.stack(_step_columns(offsets, centres, widths), -1))
    return q


def _step_columns(offsets, centres, widths):
    """The four columns `(S, W, J)` of `_step_bases`' model, before orthonormalisation."""
    from math import erf

    z = (offsets[None, None] - centres[:, None, None]) / widths[None, :, None]
    phi = 0.5 * (1 + np.vectorize(erf)(z / np.sqrt(2)))
    s = offsets[None, None] / max(offsets[-1], 1e-9)
    return [1 - phi, (1 - phi) * s, phi, phi * s]


_STEP_CACHE = {}


def _step_grid(half):
    """The step fits' samples along a normal (every 0.5 px within ±`half`), step positions
    (every 0.1 px within ±1.5 px) and blurs (px)."""
    offsets = np.arange(-half, half + 1e-9, 0.5)
    centres = np.arange(-1.5, 1.5 + 1e-9, 0.1)
    widths = np.array([0.5, 0.75, 1.1, 1.6, 2.3])
    return offsets, centres, widths


def _profile_edges(grads, pts, nrm, half):
    """Sub-pixel silhouette positions along the normals `nrm` `(N, 2)` through `pts` `(N, 2)`
    by fitting a blurred step with a linear background on each side to the unsmoothed image.

    The gradient maximum of a smoothed image is pulled toward the side whose brightness
    slopes toward the edge (the shaded limb of a ball brightens inward); the step model with
    its own linear background on each side is not. All channels share the step position and
    blur. Returns `(offsets (N,), ok (N,))`: the step positions along the normals (px) and
    whether the fit is inside the window with a clear minimum.
    """
    offsets, centres, widths = _step_grid(half)
    key = (len(offsets), half)
    if key not in _STEP_CACHE:
        _STEP_CACHE[key] = _step_bases(offsets, centres, widths)
    q = _STEP_CACHE[key]  # (S, W, J, 4)
    y = grads.values(pts[:, None] + offsets[None, :, None] * nrm[:, None])  # (N, J, C)
    y = y - y.mean(axis=1, keepdims=True)
    n_s, n_w, n_j, _ = q.shape
    qm = np.ascontiguousarray(np.moveaxis(q, 2, 3).reshape(-1, n_j))  # (S W 4, J)
    ym = np.moveaxis(y, 1, 0).reshape(n_j, -1)  # (J, N C)
    proj = (qm @ ym).reshape(n_s * n_w, 4, len(pts), -1)
    # The sums over the basis and the channels as sums of slices: numpy's reductions over
    # short strided axes are several times slower.
    p2 = proj * proj
    e = p2[:, 0] + p2[:, 1] + p2[:, 2] + p2[:, 3]  # (S W, N, C)
    energy = e[..., 0]
    for k in range(1, e.shape[-1]):
        energy = energy + e[..., k]
    energy = energy.reshape(n_s, n_w, len(pts))
    cost = (y * y).sum(axis=(1, 2))[:, None, None] - np.moveaxis(energy, 2, 0)  # (N, S, W)
    return _best_steps(cost, centres)


def _best_steps(cost, centres):
    """The step position of least cost `(N, S, W)` on each normal (over the positions
    `centres` `(S,)` and the blurs), refined by a parabola through its neighbours at the best
    blur: `(offsets (N,), inner (N,))`, inner where the minimum is not at an end."""
    n = cost.shape[0]
    si, wi = np.unravel_index(cost.reshape(n, -1).argmin(axis=1), cost.shape[1:])
    rows = np.arange(n)
    c = cost[rows, :, wi]  # (N, S) at the best blur
    inner = (si > 0) & (si < len(centres) - 1)
    l, m, r = (c[rows, np.clip(si + d, 0, len(centres) - 1)] for d in (-1, 0, 1))
    den = l - 2 * m + r
    delta = np.where(inner & (den > 0), 0.5 * (l - r) / np.where(den > 0, den, 1), 0.0)
    off = centres[si] + np.clip(delta, -0.5, 0.5) * (centres[1] - centres[0])
    return off, inner


def _limb_bases(offsets, centres, widths):
    """`_step_bases` with a fifth column, the falloff of a lit limb: the Gaussian-blurred
    `√max(s₀ − s, 0)` (px^½) inside the step. Returns `(q, r55)`: orthonormal bases
    `(S, W, J, 5)` (the fifth column's sign such that R₅₅ > 0) and R₅₅ `(S, W)`, so that the
    falloff's coefficient in the model is `q₅ · y / R₅₅`."""
    columns = _step_columns(offsets, centres, widths)
    fine = np.linspace(offsets[0] - 8.0, offsets[-1] + 8.0, 4001)  # px, for the blur
    falloff = np.empty(columns[0].shape)
    for a, c in enumerate(centres):
        root = np.sqrt(np.maximum(c - fine, 0.0))
        for b, w in enumerate(widths):
            k = np.exp(-0.5 * ((offsets[:, None] - fine[None]) / w) ** 2)
            falloff[a, b] = (k @ root) / k.sum(axis=1)
    q, r = np.linalg.qr(np.stack([*columns, falloff], -1))
    sign = np.sign(r[..., 4, 4])
    q[..., 4] *= sign[..., None]
    return q, r[..., 4, 4] * sign


_LIMB_CACHE = {}


def _limb_shading_offsets(grads, pts, nrm, half):
    """Step positions along the outward normals `nrm` `(N, 2)` through `pts` `(N, 2)` where a
    ball brighter than its background falls off toward its lit limb.

    Near the limb of a matte ball lit by a distant light, `n·l` grows with the distance `d`
    inside the silhouette as `l_z √(2 d / R)`: the brightness falls steeply over the last
    pixels, with the step to a darker background, and pulls the gradient maximum and the
    linear-sided step fit (`_profile_edges`) inward (0.2–0.8 px on the generated scenes). The
    model here adds `B √(s₀ − s)` inside the blurred step, with one amplitude `B` per channel
    for the whole outline (it is the albedo times `l_z`), on the normals whose inside is
    brighter than their outside and whose cost it lowers. `B` is the median of the normals'
    own free amplitudes (at each normal's best step), first over the better half of them,
    then over those that take it. With orthonormal bases, the cost at a fixed `B` is the free
    five-column cost plus `Σ_c (p₅c − B_c R₅₅)²`, `p₅ = q₅ · y`.

    **Returns:**

    `(offsets (N,), ok (N,), lit (N,))`: the step positions along the normals (px), whether
    the fit is inside the window, and whether the normal took the falloff.
    """
    offsets, centres, widths = _step_grid(half)
    key = (len(offsets), half)
    if key not in _LIMB_CACHE:
        _LIMB_CACHE[key] = _limb_bases(offsets, centres, widths)
    q, r55 = _LIMB_CACHE[key]
    n_s, n_w, n_j, n_k = q.shape
    n = len(pts)
    rows = np.arange(n)
    y = grads.values(pts[:, None] + offsets[None, :, None] * nrm[:, None])  # (N, J, C)
    y = y - y.mean(axis=1, keepdims=True)
    # Against the step (a ball darker than its background) the falloff only sharpens it.
    half_j = n_j // 2
    brighter = (y[:, :half_j].mean(axis=1) - y[:, -half_j:].mean(axis=1)).sum(axis=1) > 0
    lit = np.zeros(n, bool)
    if brighter.sum() < 8:
        return np.zeros(n), lit, lit
    qm = np.ascontiguousarray(np.moveaxis(q, 2, 3).reshape(-1, n_j))  # (S W 5, J)
    ym = np.moveaxis(y, 1, 0).reshape(n_j, -1)  # (J, N C)
    proj = (qm @ ym).reshape(n_s * n_w, n_k, n, -1)  # (S W, 5, N, C)
    # Sums over the short basis and channel axes as sums of slices (numpy's reductions over
    # them are several times slower).
    p2 = proj * proj
    e4 = p2[:, 0] + p2[:, 1] + p2[:, 2] + p2[:, 3]  # (S W, N, C)
    energy, p5sq = e4[..., 0], p2[:, 4, :, 0]
    for k in range(1, y.shape[2]):
        energy, p5sq = energy + e4[..., k], p5sq + p2[:, 4, :, k]
    p5 = proj[:, 4]  # (S W, N, C)
    free = (y * y).sum(axis=(1, 2))[None] - energy  # (S W, N): the four-column cost
    cost5 = free - p5sq
    r = r55.reshape(-1)[:, None]  # (S W, 1)
    best = cost5.argmin(axis=0)
    beta = p5[best, rows] / r[best]  # (N, C): each normal's own amplitude
    gain = p5sq[best, rows]
    pick = brighter & (gain >= np.percentile(gain[brighter], 50))
    least = free.min(axis=0)
    for _ in range(3):
        amplitude = np.median(beta[pick], axis=0)  # (C,)
        # cost5 + Σ_c (p5_c − B_c R55)², expanded.
        fixed = free - 2 * r * (p5 @ amplitude) + r * r * float(amplitude @ amplitude)
        lit = brighter & (fixed.min(axis=0) < least)
        if lit.sum() < 8:
            break
        pick = lit
    cost = np.where(lit[None], fixed, free)
    off, inner = _best_steps(np.moveaxis(cost.reshape(n_s, n_w, n), 2, 0), centres)
    return off, inner, lit


def _outward_normals(e, pts):
    """Unit normals `(N, 2)` of ellipse `e` at points `pts` `(N, 2)` on or near it (the conic's
    gradient), pointing away from its centre."""
    C = _ellipse_to_conic(e)
    g = pts @ C[:2, :2].T + C[:2, 2]
    nrm = g / np.linalg.norm(g, axis=1, keepdims=True)
    return nrm * np.where(np.sum(nrm * (pts - e[:2]), axis=1) < 0, -1.0, 1.0)[:, None]


def _limb_shading_correct(grads, fit, params):
    """Verified outline `fit` with the points on its lit limb moved to the step positions
    under the limb's falloff (`_limb_shading_offsets`; running median along the outline, at
    most `LIMB_SHADING_MOVE_PX`) and the ellipse refitted; `fit` itself where too few points
    take the falloff or the refitted ellipse is implausible.

    Applied to the final outlines only, after every choice between outlines of one ball:
    those choices weigh the outlines' systematic residuals, which the moved points change;
    and only to outlines under `LIMB_SHADING_MAX_PX` whose lit arcs move by at least
    `LIMB_SHADING_LEAST_PX` (median).
    """
    e, pts = fit["ellipse"], np.asarray(fit["points"], float)
    if len(pts) < 16 or e[3] >= LIMB_SHADING_MAX_PX:
        return fit
    nrm = _outward_normals(e, pts)
    # A long outline is fitted at every k-th point and the correction, smooth along it,
    # interpolated between them (the cost grows with the points: 5 ms for 80).
    every = max(1, len(pts) // LIMB_SHADING_POINTS)
    sub = np.arange(0, len(pts), every)
    off, ok, lit = _limb_shading_offsets(grads, pts[sub], nrm[sub], params["profile_half"])
    use = lit & ok & (np.abs(off) < LIMB_SHADING_MOVE_PX)
    if use.sum() < 8:
        return fit
    window = max(9, int(np.clip(0.1 * len(pts), 9, 61)) // every) | 1
    corr = _rolling_median(np.where(use, off, np.nan), window, nan=True)
    # Moved where most of the window took the falloff: a lit arc, not a stray normal.
    share = _rolling_median(lit.astype(float), window)
    corr = np.where(np.isfinite(corr) & (share > 0.5), corr, 0.0)
    moving = corr != 0
    if not moving.any() or abs(_median(corr[moving])) < LIMB_SHADING_LEAST_PX:
        return fit
    if every > 1:
        corr = np.interp(np.arange(len(pts)), sub, corr, period=len(pts))
    moved = pts + corr[:, None] * nrm
    e_new = e
    for _ in range(2):
        w, noise = _local_weights(_sampson(_ellipse_to_conic(e_new), moved), 1.0)
        if (w > 0).sum() < 8:
            return fit
        e_new = _fit_geometric(moved, e_new, w, iters=4)
    if not np.all(np.isfinite(e_new)) or not _plausible(e_new, params):
        return fit
    close = np.abs(_sampson(_ellipse_to_conic(e_new), moved)) < max(0.3, 4.0 * noise)
    return dict(fit, ellipse=e_new, points=moved[(w > 0) & close])


def _is_found(circle, found):
    """Whether the circle `(cx, cy, r)` is one of the `found` outlines: its centre within
    0.2 r of the outline's ellipse centre and r within 10 % of the ellipse's radius √(ab)."""
    cx, cy, r = circle
    return any(np.hypot(cx - f["ellipse"][0], cy - f["ellipse"][1]) < 0.2 * r
               and abs(r - np.sqrt(f["ellipse"][2] * f["ellipse"][3])) < 0.1 * r
               for f in found)  # fmt: skip


def _fit_candidate(grads, circle, threshold, rng, params, settled=()):
    """From a proposal circle `(cx, cy, r)` to a verified sphere outline, or None (also when
    RANSAC's ellipse is one of the `settled` outlines, found before and well fitted: the
    sub-pixel fit would end on it again)."""
    cx, cy, r = circle
    e = np.array([cx, cy, r, r, 0.0])
    # Coarse: all aligned maxima within ±35 % of the radius, RANSAC.
    n = int(np.clip(2 * np.pi * r / 3.0, 64, 360))
    half = max(4.0, 0.35 * r)
    step = max(0.5, half / 60)
    base, nrm, offsets, strength, aligned = _sample_profiles(grads, e, n, half, step)
    peak, valid = _profile_peaks(strength, aligned, offsets, threshold)
    # Keep the strongest few maxima per normal.
    k = 4
    score = np.where(valid, strength, -1.0)
    order = np.argsort(-score, axis=1)[:, :k]
    rows = np.arange(n)[:, None]
    valid = valid[rows, order]
    cands = base[:, None] + peak[rows, order][..., None] * nrm[:, None]
    weight = np.where(valid, strength[rows, order], 0.0)
    C, support = _ransac(cands, valid, weight, rng, max(1.0, 1.5 * step), params["trials"])
    # Coarse support: a quarter of the normals at the default coverage; for proposals under
    # `small_radius`, which texture and brick corners make by the dozen, under 0.45 (the
    # generated balls of 10–17 px: 0.48 and more) is not fitted further.
    least = params["min_coverage"] * 0.5
    if r < params["small_radius"]:
        least = max(least, SMALL_SUPPORT)
    if C is None or support < least * n:
        return None
    e = _conic_to_ellipse(C)
    if e is None or not _plausible(e, params, slack=0.8):
        return None
    if _is_found((e[0], e[1], np.sqrt(e[2] * e[3])), settled):
        return None
    fit = _verified_outline(grads, e, threshold, params)
    if fit is None or fit.get("rejected") or (
        fit["coverage"] >= params["min_coverage"] + MARGINAL_COVERAGE
    ):
        return fit
    # A marginal outline: RANSAC's consensus may join part of the silhouette with edges
    # beyond a low-contrast limb (a dark limb on dark bricks: 30 × 26 px for a 25 × 25 px
    # ball, coverage 0.53). Fitted again from the proposal circle itself, with a little less
    # coverage required: if that ends on another ellipse, the outline is ambiguous; the
    # straighter of the two (smaller systematic residual) is kept if it has the coverage.
    relaxed = dict(params, min_coverage=CHECK_COVERAGE_SHARE * params["min_coverage"])
    alt = _verified_outline(grads, np.array([cx, cy, r, r, 0.0]), threshold, relaxed)
    if (alt is None or alt.get("rejected") or _same_outline(alt, fit) or fit["bias"] <= alt["bias"]
            or (_fallback(alt) and not _fallback(fit))):
        return fit  # fmt: skip
    return alt if alt["coverage"] >= params["min_coverage"] else None


def _same_outline(a, b):
    """Whether outlines `a` and `b` are one ellipse: centres within max(1 px, 5 % of the
    semi-minor axis), areas within 10 %."""
    ea, eb = a["ellipse"], b["ellipse"]
    near = np.hypot(*(ea[:2] - eb[:2])) <= max(1.0, 0.05 * min(ea[3], eb[3]))
    return near and abs(ea[2] * ea[3] / (eb[2] * eb[3]) - 1.0) <= 0.1


def _verified_outline(grads, e, threshold, params):
    """From a start ellipse `e` near a sphere's silhouette to a verified outline (a dict of
    `ellipse`, `points`, `coverage`, `spread`, `bias`; `rejected` for a shadow or flat disc),
    or None.

    Where the sub-pixel outline fails verification, it may follow a dark ball's terminator
    over part of its limb (an ellipse through the terminator and the lit side's silhouette
    is smaller than the ball, bends away from the outline, or its edge profiles are off
    the step); the outline moved out to the silhouette where an unlit limb lies beyond
    (`_limb_beyond_terminator`) is verified instead, marked `fallback`: it neither replaces
    an outline of the same sphere verified directly nor keeps other proposals of it from
    being tried (`detect_spheres`)."""
    out = _refine(grads, e, threshold, params)
    if out is None:
        return None
    e, pts, w, noise, n_normals, isolated = out
    fit = _verified(grads, e, pts, w, noise, n_normals, isolated, params)
    if fit is None:
        limb = _limb_beyond_terminator(grads, e, pts, w, params)
        if limb is not None:
            fit = _verified(grads, *limb, n_normals, isolated, params)
            if fit is not None:
                fit["fallback"] = True  # second to any outline verified directly
    return fit


def _fallback(fit):
    """Whether verified outline `fit` came from `_verified_outline`'s fallback."""
    return fit.get("fallback", False)


def _verified(grads, e, pts, w, noise, n_normals, isolated, params):
    """`_verified_outline` of the sub-pixel outline `pts` `(N, 2)` (robust weights `w`, local
    scatter `noise`, found on `n_normals` normals, `isolated` more points within `inlier_px`
    on short arcs) fitted by `e`: verification, the edge-profile correction and the unlit
    limb."""
    if not _plausible(e, params):
        return None

    def verified(e, pts, w, noise):
        res = _sampson(_ellipse_to_conic(e), pts)
        inlier = (w > 0) & (np.abs(res) < params["inlier_px"])
        coverage = (inlier.sum() + isolated) / n_normals
        # The systematic part of the residuals: their running median along the outline (the
        # silhouette of a sphere is an ellipse, so it is ~0; an ellipse through part of the
        # silhouette and part of an occluder's or terminator's edge, or through bricks, bends
        # away from them over whole arcs).
        r_in = res[inlier]
        bias = float(np.sqrt(np.mean(_rolling_median(r_in, 9) ** 2))) if len(r_in) >= 16 else 0.0
        ok = (coverage >= params["min_coverage"] and noise <= params["max_spread_px"]
              and bias <= max(params["max_bias_px"], 0.0025 * np.sqrt(e[2] * e[3])))  # fmt: skip
        if e[3] < params["small_radius"]:
            # Small outlines are easily made of texture or brick corners: stricter limits. A
            # smooth arc (spread under `SMALL_PARTIAL_SPREAD_PX`) needs only `min_coverage`:
            # a small ball cut by the border, an occluder or a neighbour.
            partial = noise <= SMALL_PARTIAL_SPREAD_PX
            least = params["min_coverage"] if partial else params["small_coverage"]
            ok = ok and (coverage >= least
                         and noise <= params["small_spread_px"]
                         and bias <= SMALL_BIAS_PX)  # fmt: skip
        return ok, inlier, coverage, bias

    ok, inlier, coverage, bias = verified(e, pts, w, noise)
    if not ok:
        return None
    if _not_a_ball(grads, e, params["min_shading"]):
        # Kept aside: a partial outline of the same shadow or disc must not pass either.
        return {"ellipse": e, "points": pts[inlier], "coverage": coverage, "rejected": True}
    if params["profile"]:
        out = _profile_correct(grads, e, pts, w, params)
        if out is None:
            return None
        e, pts, w, noise = out
        ok, inlier, coverage, bias = verified(e, pts, w, noise)
        if not ok:
            return None
    limb = _limb_beyond_terminator(grads, e, pts, w, params)
    if limb is not None:
        checked = verified(*limb)
        if checked[0] and _plausible(limb[0], params):
            (e, pts, w, noise), (ok, inlier, coverage, bias) = limb, checked
    # Returned: the inliers within 4 × the spread (at least 0.3 px) of the ellipse, the
    # confident silhouette (the ends of arcs next to an occluder scatter more).
    close = np.abs(_sampson(_ellipse_to_conic(e), pts)) < max(0.3, 4.0 * noise)
    return {"ellipse": e, "points": pts[inlier & close], "coverage": coverage, "spread": noise,
            "bias": bias}


def _fit_proposal(grads, circle, threshold, seed, params, settled=()):
    """`_fit_candidate` of a proposal circle from its own random streams (seeded by `seed` and
    the circle, rounded to 0.5 px), drawn again up to `RANSAC_RETRIES` times while the
    outline bends away from its ellipse (systematic residual over `RETRY_BIAS_PX`) and its
    semi-minor axis is at least `small_radius`: a RANSAC sample through a foreign edge can
    settle on a mixed outline (2 in 12 streams on a ball half in a cast shadow; 3 of 4, each
    ~1 % too large, on a 27 px ball against bricks after JPEG). The verified fit with the
    smallest systematic residual wins. `settled`: the outlines found before and well fitted,
    which a RANSAC ellipse is not refined again into (`_fit_candidate`)."""
    key = [int(seed)] + [int(v) for v in np.round(2.0 * np.asarray(circle)) + 2**20]
    best = None
    for k in range(1 + RANSAC_RETRIES):
        rng = np.random.default_rng(key + [k])
        fit = _fit_candidate(grads, circle, threshold, rng, params, settled)
        if fit is None or fit.get("rejected"):
            return fit if best is None else best
        if best is None or (_fallback(fit), fit["bias"]) < (_fallback(best), best["bias"]):
            best = fit  # the straightest, one verified directly first
        if best["bias"] <= RETRY_BIAS_PX or best["ellipse"][3] < params["small_radius"]:
            break  # small outlines are not drawn again: more draws pass more texture
    return best


def _profile_correct(grads, e, pts, w, params):
    """Final positions from step fits to the unsmoothed image along the ellipse normals
    (`_profile_edges`), and the ellipse refitted: `(e, pts, w, noise)` or None."""
    keep = w > 0
    C = _ellipse_to_conic(e)
    g = pts @ C[:2, :2].T + C[:2, 2]
    nrm = g / np.linalg.norm(g, axis=1, keepdims=True)
    off, ok = _profile_edges(grads, pts[keep], nrm[keep], params["profile_half"])
    # The step fits are unbiased but noisier than the gradient maxima, and the bias of the
    # latter varies slowly along the outline (with the shading and the background): each
    # point is moved by the running median of the differences over its neighbours.
    ok &= np.abs(off) < 1.0
    if ok.sum() < 8:
        return None
    window = int(np.clip(0.1 * len(off), 9, 61)) | 1
    corr = _rolling_median(np.where(ok, off, np.nan), window, nan=True)
    corr = np.where(np.isfinite(corr), corr, _median(off[ok]))
    pts = pts.copy()
    pts[keep] = pts[keep] + corr[:, None] * nrm[keep]
    for _ in range(2):
        r = _sampson(_ellipse_to_conic(e), pts)
        w2, noise = _local_weights(r, 1.0)
        w2 = w2 * (w > 0)
        if (w2 > 0).sum() < 8:
            return None
        e = _fit_geometric(pts, e, w2, iters=4)
    r = _sampson(_ellipse_to_conic(e), pts)
    w, noise = _local_weights(r, min(1.0, max(1.4826 * _median(np.abs(r[w2 > 0])), 0.1)))
    w = w * (w2 > 0)
    if not _plausible(e, params):
        return None
    return e, pts, w, noise


def _limb_beyond_terminator(grads, e, pts, w, params):
    """The outline moved out to the silhouette on arcs where it follows the terminator of a
    ball darker than its background: `(e, pts, w, noise)`, or None where nothing moves.

    Lit from the side, a matte ball's shading falls along a ramp to its unlit limb, which can
    be darker than the background; the ramp's end (the terminator) can then be a stronger
    edge than the silhouette a few pixels outside it, and an ellipse through the lit side's
    silhouette and the terminator is smooth (measured on the generated scenes: 3–7 px inside
    over a quarter of the outline, centres 1–4 px off, systematic residual 0.04 px). Along
    each normal the unsmoothed profile's derivative (all channels) at the outline gives the
    edge's polarity; the strongest edge of the opposite polarity (its whole strength over the
    channels: the limb's step toward the wall need not run along the ramp's colour), or else
    a separate edge of the same polarity (an unlit limb between the lit side's and the wall's
    brightness), beyond 1.5 px and within `LIMB_REACH` × the semi-minor axis + 2 px is a
    silhouette candidate if it is at least `LIMB_RATIO` of the outline edge's strength.
    Candidates on arcs of consecutive normals (`min_arc` points and 6 % of the outline) at
    distances within 1 px of their running median move there, and the ellipse is refitted;
    the move is kept if the refitted outline is larger and fits no worse (median residual
    under 1.2 × the old one + 0.03 px, the moved arc's under twice + 0.1 px): the silhouette
    is the outermost contour. A cast shadow or a texture edge beyond a true silhouette does
    not make a smooth arc on one ellipse with the rest of the outline (on the generated
    scenes no centre got worse).
    """
    C = _ellipse_to_conic(e)
    nrm = _outward_normals(e, pts)
    step = 0.5
    reach = float(np.clip(LIMB_REACH * e[3], 3.0, 15.0)) + 2.0
    offsets = np.arange(-3.0, reach + 1e-9, step)
    values = grads.values(pts[:, None] + offsets[None, :, None] * nrm[:, None])  # (N, J, C)
    slope = np.gradient(values, step, axis=1)
    rows = np.arange(len(pts))
    at = int(np.searchsorted(offsets, 0.0))
    near = np.argmax(np.linalg.norm(slope[:, at - 2 : at + 3], axis=2), axis=1) + at - 2
    edge = slope[rows, near]  # (N, C): the outline's edge, signed
    strength = np.linalg.norm(edge, axis=1)
    along = np.einsum("njc,nc->nj", slope, edge) / np.maximum(strength, 1e-12)[:, None]
    # An edge of the opposite polarity (its slope against the outline edge's over the
    # channels) counts with its whole strength: the unlit limb meets a wall of another colour
    # than the lit side's ramp runs along (a pink ball's ramp is along pink, its dark limb's
    # step toward a green wall is mostly along green). Where a normal has none strong enough,
    # an edge of the same polarity counts if the slope between it and the outline falls under
    # a third of it (a separate edge: an unlit limb darker than the lit side but brighter than
    # the wall); second only, as in noise such a maximum lies on most normals. 0: not a
    # candidate.
    norm = np.linalg.norm(slope, axis=2)
    beyond = offsets[None] >= 1.5
    dip = np.minimum.accumulate(np.where(offsets[None] >= 0.0, norm, np.inf), axis=1)
    dip = np.concatenate([np.full((len(pts), 1), np.inf), dip[:, :-1]], axis=1)  # before j
    opposite = np.where(beyond & (along < 0), norm, 0.0)
    same = np.where(beyond & (along >= 0) & (dip <= norm / 3.0), norm, 0.0)
    j_opposite, j_same = np.argmax(opposite, axis=1), np.argmax(same, axis=1)
    first = opposite[rows, j_opposite] >= LIMB_RATIO * strength
    j = np.where(first, j_opposite, j_same)
    opposite = np.where(first[:, None], opposite, same)
    ok = (w > 0) & (opposite[rows, j] >= LIMB_RATIO * strength) & (j < len(offsets) - 1)
    # The candidate's position by parabolic interpolation of the opposite edge's strength.
    lo, mid, hi = (opposite[rows, np.clip(j + d, 0, len(offsets) - 1)] for d in (-1, 0, 1))
    den = lo - 2 * mid + hi
    usable = (lo > 0) & (hi > 0) & (den < 0)  # both neighbours candidates
    shift = np.where(usable, 0.5 * (lo - hi) / np.where(usable, den, -1.0), 0.0)
    dist = offsets[j] + np.clip(shift, -0.5, 0.5) * step
    smooth = _rolling_median(np.where(ok, dist, np.nan), 7, nan=True)
    ok &= np.abs(dist - smooth) < 1.0
    min_run = max(params["min_arc"], int(0.06 * len(pts)))
    arc = ok & ~_isolated(rows, len(pts), ok, min_run)
    if arc.sum() < min_run:
        return None
    moved = pts.copy()
    moved[arc] += dist[arc, None] * nrm[arc]
    e_new = _fit_geometric(moved, e, (w > 0).astype(float), iters=4)
    for _ in range(2):
        r = _sampson(_ellipse_to_conic(e_new), moved)
        w_new, _ = _local_weights(r, max(0.1, 1.4826 * _median(np.abs(r))))
        e_new = _fit_geometric(moved, e_new, w_new * (w > 0), iters=4)
    if not np.all(np.isfinite(e_new)) or min(e_new[2:4]) <= 0:
        return None
    r_old = np.abs(_sampson(C, pts))[w > 0]
    r = _sampson(_ellipse_to_conic(e_new), moved)
    fits = (_median(np.abs(r[w > 0])) <= 1.2 * _median(r_old) + 0.03
            and _median(np.abs(r[arc])) <= 2.0 * _median(r_old) + 0.1)  # fmt: skip
    if not fits or e_new[2] * e_new[3] <= e[2] * e[3]:
        return None
    w_new, noise = _local_weights(r, min(1.0, max(1.4826 * _median(np.abs(r[w > 0])), 0.1)))
    return e_new, moved, w_new * (w > 0), noise


def _ring_texture(grads, e, lo, hi):
    """Texture and brightness in the ring `lo`–`hi` (fractions of the axes) of ellipse `e`:
    `(texture, brightness, shading, local_texture)` in grey levels, or None if under 100
    samples lie in the image.

    The channel-mean brightness at 5 × 360 samples, less a cubic in the position (the smooth
    shading of a ball or the illumination of a wall), fitted twice (the second time without
    the samples beyond 2.5 × the median residual: an occluder or a highlight). `texture` is
    the 30th percentile of the absolute residuals, so that an occluder over part of the
    ring does not count as texture; `brightness` the median sample; `shading` the span (5th to
    95th percentile) of the cubic. `local_texture` is what is left at the scale of the
    surface's grain: the ring cut into 12 sectors of 30°, a quadratic fitted in each, the
    median absolute residual, the median over the sectors. A ball's shading that no cubic
    follows (a terminator, a highlight, a neighbouring ball across the outer ring) leaves
    `texture` but not `local_texture`, which stays at the pixel noise on a ball and keeps
    the wall's texture inside a cast shadow.
    """
    t = np.linspace(0, 2 * np.pi, 360, endpoint=False)
    h, w = grads.raw[0].shape
    q = np.stack([_ellipse_points(np.r_[e[:2], f * e[2:4], e[4]], t)[0]
                  for f in np.linspace(lo, hi, 5)], axis=1)  # (360 angles, 5 rings, 2); fmt: skip
    inside = (q[..., 0] >= 0) & (q[..., 0] <= w - 1) & (q[..., 1] >= 0) & (q[..., 1] <= h - 1)
    if inside.sum() < 100:
        return None
    b_all = grads.values(q).mean(axis=-1)
    x_all, y_all = (q[..., 0] - e[0]) / e[2], (q[..., 1] - e[1]) / e[2]
    b, x, y = b_all[inside], x_all[inside], y_all[inside]
    A = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y, x**3, x * x * y, x * y * y,
                  y**3], -1)  # fmt: skip
    keep = np.ones(len(b), bool)
    for _ in range(2):
        # Normal equations (the monomials of coordinates within ±1.5 are well conditioned):
        # LAPACK's least squares on this small problem costs 10× more, and 100× when its
        # threads compete for busy cores.
        Ak = A[keep]
        c = np.linalg.solve(Ak.T @ Ak, Ak.T @ b[keep])
        res = np.abs(b - A @ c)
        keep = res < 2.5 * _median(res)
    fit = A @ c
    shading = float(_percentile(fit, 95) - _percentile(fit, 5))
    return float(_percentile(res, 30)), float(_median(b)), shading, _local_texture(
        b_all, x_all, y_all, inside)


def _local_texture(b, x, y, inside, sectors=12):
    """Median over `sectors` angular sectors of the median absolute residual of a quadratic
    fitted in each (`b`, `x`, `y`, `inside`: `(angles, rings)` samples); sectors with under
    30 samples in the image are left out (NaN if all are)."""
    shape = (sectors, -1)
    b, x, y, m = (v.reshape(shape) for v in (b, x, y, inside.astype(float)))
    A = np.stack([np.ones_like(x), x, y, x * x, x * y, y * y], -1)
    AtA = np.einsum("snk,sn,snl->skl", A, m, A) + 1e-9 * np.eye(6)
    c = np.linalg.solve(AtA, np.einsum("snk,sn,sn->sk", A, m, b)[..., None])[..., 0]
    r = np.where(m > 0, np.abs(b - np.einsum("snk,sk->sn", A, c)), np.nan)
    full = m.sum(axis=1) >= 30
    if not full.any():
        return float("nan")
    return float(_median(_nanmedian_rows(r[full])))


def _not_a_ball(grads, e, min_shading):
    """Whether the verified outline `e` is a flat painted disc, a patch of textured wall or a
    cast shadow (`_cast_shadow`).

    - A ball's brightness varies over its image with the shading (the smooth model of
      `_ring_texture` inside the outline spans at least 15 % of its median brightness on the
      generated and rendered balls tried, dark ones included), a disc's is uniform (under
      2 %): discs whose smooth brightness spans less than `min_shading` × the median are
      rejected.
    - A circle fitted through the edges of bricks, tiles or texture encloses a patch of the
      same wall: inside and outside look alike. Where both rings are textured (over
      1.5 × max(σ, 1) grey levels, σ the pixel noise), their textures within a factor 2 of
      each other and their median brightnesses within a factor 1.25, the outline is
      rejected. A ball differs from its surroundings in one or the other (on the generated
      and rendered scenes tried no ball is within both bands; a real exercise ball with a
      printed pattern is textured like the wall behind it but 2–3 × brighter).
    """
    inner = _ring_texture(grads, e, 0.55, 0.85)
    if inner is None:
        return False
    if inner[2] < min_shading * max(inner[1], 1.0):
        return True
    outer = _ring_texture(grads, e, 1.15, 1.45)
    if outer is None:
        return False
    gate = 1.5 * max(grads.noise, 1.0)
    if (inner[0] > gate and outer[0] > gate and 0.5 < inner[0] / outer[0] < 2.0
            and 0.8 < inner[1] / max(outer[1], 1.0) < 1.25):  # fmt: skip
        return True
    return _cast_shadow(grads, e, inner, outer)


def _cast_shadow(grads, e, inner=None, outer=None):
    """Whether the outline `e` looks like a cast shadow on a textured surface rather than a
    sphere: inside it the surface's texture goes on, only darker.

    Texture is measured in a ring inside the outline (0.55–0.85 of the axes) and one outside
    it (1.15–1.45), in two ways (`_ring_texture`): what a cubic over the ring leaves, and what
    a quadratic per 30° sector leaves (`local_texture`). A shadow keeps the wall's texture,
    scaled down with the light, in both (inside a shadow on the rendered brick wall: 2.4–2.8
    and 3.0–3.3 grey levels, 1.0–1.4 σ, σ the pixel noise). A ball's shading leaves only pixel
    noise in one of them at least: uneven shading that no cubic follows (a dark limb, a
    highlight, a terminator, a neighbouring ball across the outer ring) stays out of the
    local texture (0.3–0.4 σ on the generated crowds, glossy and dark-limb balls), and the
    8 × 8 blocks of JPEG, which the local quadratics do not follow (up to 3 σ of the noise
    left after compression), stay under the cubic's threshold. A shadow is declared where the
    inside is darker (median under 0.8 × outside's: a textured ball on a dark wall is not a
    shadow) and, for both measures, the outside ring is textured (cubic: above σ and 1 grey
    level; local: above 0.7 σ and 0.5), the inside one too (cubic: above 0.5 σ and 1; local:
    above 0.5 σ and 0.5) and the relative texture (texture / brightness) inside is at least
    0.8 (cubic) or 0.6 (local) × that outside (0.9–1.1 in the rendered shadows); a ball on a
    plain wall, or a plain ball on a textured wall, is never rejected by this test.
    """
    if inner is None:
        inner = _ring_texture(grads, e, 0.55, 0.85)
    if outer is None:
        outer = _ring_texture(grads, e, 1.15, 1.45)
    if inner is None or outer is None:
        return False
    (c_in, b_in, _, l_in), (c_out, b_out, _, l_out) = inner, outer
    noise = grads.noise
    if not (b_in < 0.8 * b_out):  # a shadow is darker than the lit surface around it
        return False
    cubic = (c_out > max(noise, 1.0) and c_in > max(0.5 * noise, 1.0)
             and c_in / max(b_in, 1.0) >= 0.8 * c_out / max(b_out, 1.0))  # fmt: skip
    local = (np.isfinite(l_in) and np.isfinite(l_out)
             and l_out > max(0.7 * noise, 0.5) and l_in > max(0.5 * noise, 0.5)
             and l_in / max(b_in, 1.0) >= 0.6 * l_out / max(b_out, 1.0))  # fmt: skip
    return bool(cubic and local)


def _plausible(e, params, slack=1.0):
    """Whether ellipse `e` is within the radius and aspect limits; `slack` < 1 widens the
    radius limits (for the rough RANSAC ellipse, which refinement moves by pixels)."""
    a, b = e[2], e[3]
    return (
        np.all(np.isfinite(e))
        and b >= slack * params["min_radius"]
        and a <= params["max_radius"] / slack
        and a / b <= params["max_aspect"]
    )


# --------------------------------------------------------------------------- proposals
def _proposals(gray, params):
    """Candidate circles in full-resolution pixels: a list of `(K, 3)` arrays `(cx, cy, r)`,
    one per radius band and accumulator, best voted first, at most `CROWD_ROUNDS ×
    params["proposals"]` each (`detect_spheres` tries the first `proposals`, and more in
    crowds).

    Radii from `min_radius` to `max_radius` are split into bands of a factor 2 on a fixed grid
    (edges at 15 · 2^k px, so that a smaller `min_radius` adds bands without moving the
    others); each band is searched by both Hough accumulators of `cv2.HoughCircles` on the
    image downscaled so that the band's radii are 10–20 pixels there (cheap, and smooth enough
    to ignore fine texture), bands under 15 px at full resolution (with Canny's upper threshold
    at `HOUGH_CANNY` instead of 100: a small ball's edge is spread over fewer pixels).
    """
    h, w = gray.shape
    out = []
    edge = BAND_EDGE_PX * 2.0 ** np.floor(np.log2(params["min_radius"] / BAND_EDGE_PX))
    r_lo = params["min_radius"]
    while r_lo <= params["max_radius"]:
        edge = 2 * edge
        r_hi = min(edge, params["max_radius"])
        f = max(1.0, edge / 20.0)  # the band's lower edge at 10 px
        sw, sh = int(round(w / f)), int(round(h / f))
        if min(sw, sh) < 16:
            break
        small = cv2.resize(gray, (sw, sh), interpolation=cv2.INTER_AREA) if f > 1 else gray
        small = cv2.GaussianBlur(small, (0, 0), 1.0)
        small8 = cv2.normalize(small, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        rmin, rmax = max(3, int(np.floor(r_lo / f * 0.9))), int(np.ceil(r_hi / f * 1.1))
        methods = [(cv2.HOUGH_GRADIENT, HOUGH_CANNY if f == 1 else 100, 12)]
        if sw * sh <= 700 * 560:  # the ALT accumulator is slow on large images
            methods.append((cv2.HOUGH_GRADIENT_ALT, 150, 0.5))
        for method, p1, p2 in methods:
            found = cv2.HoughCircles(small8, method, 1, max(4, rmin), param1=p1, param2=p2,
                                     minRadius=rmin, maxRadius=rmax)  # fmt: skip
            if found is None:
                continue
            c = found[0][: params["proposals"] * CROWD_ROUNDS].astype(float)
            # Pixel-centre convention of the downscaled image: x_full = (x_small + 0.5) f − 0.5.
            c[:, :2] = (c[:, :2] + 0.5) * f - 0.5
            c[:, 2] *= f
            out.append(c)
        if r_hi >= params["max_radius"]:
            break
        r_lo = r_hi
    return out


def _drop_nested(found, rejected=()):
    """The verified outlines less those nested in another, or in (or around) one of the
    `rejected` outlines (cast shadows, flat discs and wall patches: `_not_a_ball`).

    An outline whose supported points lie mostly (over half) inside or on (within 1 px of)
    another's ellipse, a fifth of them or more *on* it, is a second outline of one sphere:
    an ellipse through part of the silhouette and part of a shading terminator, a
    highlight's edge or an occluder's edge. Of such a pair the one with the smaller
    `coverage` (supported fraction of its ellipse) goes. A nearer sphere in front of a
    farther one lies inside the farther one's ellipse but shares at most the two points
    where the outlines cross, so both stay. An outline inside another (four fifths of its points
    more than 1 px within its ellipse) and of less than half its size is the edge of a
    highlight or of the shading within that sphere, and goes too, unless it fits its ellipse
    like a silhouette (`ENCLOSED_BIAS_PX`, `ENCLOSED_COMPLETE_BIAS_PX`): then it is a nearer
    sphere in front of the other.
    """

    def nested(a, b):
        d = _sampson(_ellipse_to_conic(b["ellipse"]), a["points"])
        return np.mean(d < 1.0) > 0.5 and np.mean(np.abs(d) < 1.0) >= 0.2

    def size(f):
        return np.sqrt(abs(f["ellipse"][2] * f["ellipse"][3]))

    def enclosed(a, b):
        d = _sampson(_ellipse_to_conic(b["ellipse"]), a["points"])
        inside = size(a) < 0.5 * size(b) and np.mean(d < -1.0) >= 0.8
        silhouette = a["bias"] <= ENCLOSED_BIAS_PX or (
            a["bias"] <= ENCLOSED_COMPLETE_BIAS_PX and a["coverage"] >= ENCLOSED_COVERAGE
        )
        return inside and not silhouette

    found = [f for f in found
             if not any(nested(f, g) or nested(g, f) for g in rejected)]  # fmt: skip
    found = [f for f in found if not any(enclosed(f, g) for g in found if g is not f)]
    order = sorted(range(len(found)), key=lambda i: -found[i]["coverage"])
    kept = []
    for i in order:
        if not any(nested(found[i], found[k]) or nested(found[k], found[i]) for k in kept):
            kept.append(i)
    return [found[i] for i in sorted(kept)]


def _replaces(new, old):
    """Whether verified outline `new` replaces `old` of the same sphere (`detect_spheres`)."""
    if _fallback(new) != _fallback(old):
        return _fallback(old)  # one verified directly wins
    ratio = new["ellipse"][2] * new["ellipse"][3] / (old["ellipse"][2] * old["ellipse"][3])
    if ratio > 1.0:
        return new["bias"] <= max(2.0 * old["bias"], old["bias"] + 0.1)
    return ratio > 0.85 and new["bias"] < min(0.5 * old["bias"], old["bias"] - 0.05)


# --------------------------------------------------------------------------- public API
def _as_image(image):
    if not isinstance(image, np.ndarray):
        raise ValueError(f"detect_spheres: expected an image as a NumPy array, got "
                         f"{type(image).__name__}")  # fmt: skip
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[..., 0]
    if image.ndim == 3 and image.shape[2] == 4:
        image = image[..., :3]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"detect_spheres: expected an (H, W) or (H, W, 3) image, got shape "
                         f"{image.shape}")  # fmt: skip
    if image.dtype == np.uint8:
        img = image.astype(np.float32)
    elif image.dtype == np.uint16:
        img = image.astype(np.float32) * (255.0 / 65535.0)
    elif image.dtype in (np.float32, np.float64):
        if not np.all(np.isfinite(image)):
            raise ValueError("detect_spheres: the image holds NaN or inf")
        img = image.astype(np.float32) * 255.0  # floating images are in [0, 1]
    else:
        raise ValueError(f"detect_spheres: unsupported dtype {image.dtype} (uint8, uint16, "
                         f"float32 or float64 in [0, 1])")  # fmt: skip
    if min(img.shape[:2]) < 16:
        raise ValueError(f"detect_spheres: image too small, {img.shape[:2]}")
    return img


def detect_spheres(
    image: np.ndarray,
    *,
    max_spheres: int | None = None,
    min_radius: float = 9.0,
    max_radius: float | None = None,
    proposals: int = 40,
    seed: int = 0,
    sigma: float = 1.0,
    min_contrast: float | None = None,
    outermost: float = 0.4,
    inlier_px: float = 1.0,
    min_coverage: float = 0.5,
    max_spread_px: float = 0.4,
    max_bias_px: float | None = None,
    small_radius: float = 17.0,
    small_coverage: float = 0.7,
    small_spread_px: float = 0.15,
    max_aspect: float = 2.0,
    min_shading: float = 0.05,
) -> list[np.ndarray]:
    """Find spheres in an image and return their silhouette outlines as sub-pixel points.

    **Arguments:**

    - `image`: `(H, W)` grey or `(H, W, 3)` colour (any channel order; `(H, W, 4)` drops the
      alpha) NumPy array: uint8, uint16, or float32/float64 in [0, 1].
    - `max_spheres`: keep at most this many (those with the longest supported outline), or
      None for all found.
    - `min_radius`, `max_radius`: limits on the sphere images' semi-minor and semi-major axes
      in pixels (default 9, for balls from about 10 px; default maximum: half the image
      diagonal). Outlines under `small_radius` meet stricter limits (below), which guard
      against texture; raising `min_radius` to what the photos hold saves time (the radius
      bands under it are not searched) and never changes the bands above it.
    - `sigma`: Gaussian smoothing before differentiation, pixels. Larger resists noise and
      texture; smaller keeps the edge sharp.
    - `min_coverage`: fraction of the outline that must be supported by silhouette edges (the
      rest may be occluded or in shadow).
    - `max_aspect`: largest accepted ratio of the ellipse's axes.
    - `inlier_px`: distance to the fitted ellipse within which an edge point is kept, pixels.
    - `max_spread_px`: largest accepted robust residual (1.4826 × MAD) of the kept points.
    - `max_bias_px`: largest accepted systematic residual of the kept points (RMS of their
      running median along the outline, px), or 0.25 % of the radius √(ab) if larger; None
      (default) for no limit. An ellipse through part of the silhouette and part of
      another edge (a terminator, an occluder) gives 0.3–0.6 px, a good fit 0.02–0.1 px on
      the generated scenes; lens distortion, JPEG and real balls give more (up to 0.25 px on
      the MJPG frames of a rendered 50 px ball, 0.39 px on a real 200 px ball).
    - `small_radius`, `small_coverage`, `small_spread_px`: outlines whose semi-minor axis is
      under `small_radius` px (default 17) must have at least `small_coverage` (default 0.7)
      of the outline supported (`min_coverage` where their spread is under 0.08 px,
      `SMALL_PARTIAL_SPREAD_PX`: a smooth arc of a partly hidden ball), a spread under
      `small_spread_px` (default 0.15) and a
      systematic residual under 0.15 px (`SMALL_BIAS_PX`): small circles are easily made of
      texture or brick corners (on those: coverage 0.5–0.66, spread 0.05–0.38, systematic
      residual 0.08–0.39; on the generated balls of radius 10–15: coverage ≥ 0.71, spread
      ≤ 0.08, systematic residual ≤ 0.08).
    - `min_contrast`: smallest edge strength considered, in grey levels per pixel of 255; None
      for 6 × the gradient noise estimated from the image (Immerkær), at least 1.
    - `seed`: seed of the RANSAC sampler (the result is deterministic; each proposal draws
      from its own streams, seeded by `seed` and the proposal's circle, so that one ball's
      outline does not depend on what else the image holds).
    - `outermost`: in the sub-pixel iterations, prefer the outermost aligned maximum on a
      normal that is at least this fraction of the strongest one (a Fresnel rim or a print
      ring gives a second, inner maximum); 0 takes the strongest. Default 0.4.
    - `proposals`: Hough circles tried per radius band and accumulator (best voted first),
      default 40; while a round of them adds at least 4 spheres (a crowd), the next as many
      are tried too, up to 5 rounds. Raise it for crowds of many similar balls on a busy
      background; each proposal that is not a sphere costs about 12 ms.
    - `min_shading`: a flat painted disc is rejected if the smooth brightness model inside
      its outline spans less than this fraction of its median brightness (balls: ≥ 0.15 on
      the generated and rendered scenes tried, flat discs ≤ 0.02). Default 0.05; 0 turns the
      test off (e.g. for a uniformly lit, matte, self-luminous target).

    **Returns:**

    A list with one `(N, 2)` float64 array per sphere: points on its silhouette boundary in
    pixels (OpenCV convention: x right, y down, origin at the centre of the top-left pixel),
    in order around the outline; occluded, shadowed and outlying parts are left out. Spheres
    are ordered left to right by the centre of their fitted ellipse (then top to bottom). An
    image with no sphere gives an empty list.

    **Raises:**

    `ValueError` for anything that is not an image of a supported shape and dtype.
    """
    img = _as_image(image)
    h, w = img.shape[:2]
    params = {
        "min_radius": float(min_radius),
        "max_radius": float(max_radius) if max_radius is not None else 0.5 * np.hypot(h, w),
        "sigma": float(sigma),
        "min_coverage": float(min_coverage),
        "max_aspect": float(max_aspect),
        "inlier_px": float(inlier_px),
        "max_spread_px": float(max_spread_px),
        "max_bias_px": np.inf if max_bias_px is None else float(max_bias_px),
        "small_radius": float(small_radius),
        "small_coverage": float(small_coverage),
        "small_spread_px": float(small_spread_px),
        "trials": 300,
        "proposals": int(proposals),
        "min_shading": float(min_shading),
        "iterations": 6,
        "spacing": 1.0,
        "max_normals": 2048,
        "min_arc": 6,
        "outermost": outermost,
        "profile": True,
        "profile_half": 4.0,
    }
    gray = img if img.ndim == 2 else img @ np.array([0.299, 0.587, 0.114], np.float32)
    grads = _Gradients(img, params["sigma"])
    noise = _noise_level(gray)
    grads.noise = noise
    # Median gradient magnitude from pixel noise alone (Rayleigh median 1.18 σ per direction,
    # summed over the channels).
    grads.noise_gradient = 1.18 * noise * grads.gain * np.sqrt(img.shape[2] if img.ndim == 3 else 1)
    if min_contrast is None:
        threshold = max(1.0, 6.0 * noise * grads.gain * np.sqrt(1 if img.ndim == 2 else 3))
    else:
        threshold = float(min_contrast)
    found, rejected, tried = [], [], []

    def consider(circle):
        """Fit proposal `circle` unless it is a known one; whether it added a sphere."""
        nonlocal found
        if any(np.array_equal(circle, c) for c in tried):
            return False  # the same circle from both accumulators
        tried.append(circle)
        settled = [f for f in found if f["bias"] < SETTLED_BIAS_PX and not _fallback(f)
                   and f["coverage"] >= params["min_coverage"] + MARGINAL_COVERAGE]  # fmt: skip
        if _is_found(circle, settled):
            return False  # a proposal of a sphere already found (and well fitted)
        # Each proposal draws from its own stream, so that a sphere's fit does not depend on
        # how many proposals came before it.
        fit = _fit_proposal(grads, circle, threshold, seed, params, settled)
        if fit is None:
            return False
        if fit.get("rejected"):
            rejected.append(fit)
            return False
        dup = [i for i, f in enumerate(found)
               if np.hypot(*(fit["ellipse"][:2] - f["ellipse"][:2]))
               < 0.5 * min(fit["ellipse"][3], f["ellipse"][3])]  # fmt: skip
        if dup:
            # Two verified outlines of one sphere: the silhouette is the outermost closed
            # contour of the sphere's image; an inner one runs partly along edges inside it
            # (an occluder's edge across the lower part, a shadow terminator, a print ring).
            # Unless the outer one bends away from its ellipse much more (its systematic
            # residual over twice the inner's and 0.1 px more): then it is the one made of
            # part of this silhouette and other edges (a neighbour's, a checker's, 0.37–0.46 px
            # on the generated scenes against 0.05–0.13 px for the ball's own).
            # A slightly smaller one (over 0.85 of the other's area) replaces it if it is much
            # straighter (systematic residual under half and 0.05 px less): the same
            # silhouette, fitted without the foreign edges.
            if all(_replaces(fit, found[i]) for i in dup):
                found = [f for i, f in enumerate(found) if i not in dup] + [fit]
            return False
        found.append(fit)
        return True

    per_round = params["proposals"]
    for circles in _proposals(gray, params):
        for start in range(0, len(circles), per_round):
            added = sum(consider(c) for c in circles[start : start + per_round])
            if added < CROWD_YIELD:
                break  # not a crowd: the band's weaker circles are not tried
    found = _drop_nested(found, rejected)
    found = [_limb_shading_correct(grads, f, params) for f in found]
    if max_spheres is not None:
        # The best supported: the most silhouette (edge points, i.e. arc length in pixels).
        found = sorted(found, key=lambda f: -len(f["points"]))[: int(max_spheres)]
    found.sort(key=lambda f: (round(f["ellipse"][0], 6), f["ellipse"][1]))
    return [np.asarray(f["points"], np.float64) for f in found]
