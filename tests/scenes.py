"""An independent generator of photos of balls with exact outlines, and the scoring of detectors.

NumPy and OpenCV only (nothing from jaxcal), so that it is an oracle for `jaxcal.detect_spheres`
rather than a second copy of `jaxcal.synth.render`'s assumptions.

**Geometry.** A pinhole camera `K` (OpenCV pixels: x right, y down, origin at the centre of the
top-left pixel), optionally with OpenCV radial distortion `(k1, k2)` on normalised coordinates,
`x_d = x (1 + k1 r² + k2 r⁴)`. A ball with centre `X` (camera frame, z forward) and radius `r`
is seen along the rays `d` that touch it: the angle between `d` and `X` is `asin(r / |X|)`, so
`(dᵀX)² = |d|² (|X|² − r²)`, i.e. `dᵀ (X Xᵀ − (XᵀX − r²) I) d = 0`; with `q = X / r` and
`d = K⁻¹ x` the outline in undistorted pixels is the conic

    C ∝ −K⁻ᵀ (q qᵀ − (qᵀq − 1) I) K⁻¹,

negative inside (the ray through the centre, `d = q`, gives `qᵀ(q qᵀ − (qᵀq − 1) I) q = qᵀq > 0`
before the sign flip). Its points are the images of the occluding circle: centre
`X (1 − r²/|X|²)`, radius `r √(1 − r²/|X|²)`, in the plane orthogonal to `X`. With distortion
the outline in the photo is the distorted image of that circle; the conic stays in undistorted
pixels (undistort detected points with `cv2.undistortPoints(..., P=K)` before comparing).

**Rendering.** Per output pixel (distorted pixels, if any): the ray through its undistorted
position. Balls are painted far to near (by the power of the camera centre, `|X|² − r²`, which
orders disjoint spheres along every ray), each with coverage from 16 × 16 sub-samples of the
exact silhouette in a band of pixels within 1.5 px of it (exactly 0 or 1 elsewhere) and the
colour of the surface point under the pixel centre (clamped onto the limb for the limb pixels).
Shading: Oren–Nayar diffuse (roughness σ) + Cook–Torrance specular (Beckmann, Schlick Fresnel,
Torrance–Sparrow masking) under one directional light, plus an ambient term; surfaces facing
away from the light get the ambient term alone (dark terminators). Occluders (rotated bars and
boxes, in front of everything) are painted last with 4 × 4 sub-sampled coverage.

**Degradations** (in this order): Gaussian or defocus (disc) blur, Poisson–Gaussian sensor noise,
grey conversion, quantisation to 8 or 16 bits, JPEG (8-bit only, via `cv2.imencode`).

`make_scene(seed, style)` is deterministic from `(seed, style)`; `STYLES` lists the families.
`evaluate` scores a detector's outlines against a scene's balls.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

STYLES = (
    "plain",
    "gradient",
    "texture_fine",
    "texture_coarse",
    "clutter",
    "checker",
    "grey_shading",
    "glossy",
    "dark_limb",
    "jpeg",
    "occluded",
    "border",
    "crowd",
    "small",
    "large",
    "distorted",
    "blur_noise",
    "sixteen_bit",
    "mixed",
)

SIZES = ((320, 240), (640, 480), (800, 600), (1024, 768), (1280, 720), (1280, 1024), (1920, 1080))
OUTLINE_SAMPLES = 720
MIN_VISIBLE = 0.6  # balls scored for recall and accuracy: at least this fraction of outline seen


@dataclasses.dataclass
class Ball:
    """One ball of a scene.

    - `centre`: `(3,)` centre in the camera frame (scene units, z forward).
    - `radius`: its radius (scene units).
    - `conic`: `(3, 3)` its exact outline in undistorted pixels, negative inside, unit
      Frobenius norm.
    - `ellipse`: `(cx, cy, a, b, θ)` of that conic: centre (px), semi-axes `a ≥ b` (px), angle
      of the major axis from +x toward +y (radians, in (−π/2, π/2]).
    - `outline`: `(OUTLINE_SAMPLES, 2)` the outline in the photo (distorted pixels), in order.
    - `visible`: `(OUTLINE_SAMPLES,)` whether each outline sample is inside the image and hidden
      neither by an occluder nor by a nearer ball.
    - `visible_fraction`: `visible.mean()`.
    - `contrast`: median over the visible samples of the noise-free brightness difference (grey
      levels of 255, luminance) between 2.5 px outside and 2.5 px inside the outline, signed:
      positive where the ball is darker (NaN if none visible).
    - `abs_contrast`: median of its absolute value.
    """

    centre: np.ndarray
    radius: float
    conic: np.ndarray
    ellipse: np.ndarray
    outline: np.ndarray
    visible: np.ndarray
    visible_fraction: float
    contrast: float = np.nan
    abs_contrast: float = np.nan


@dataclasses.dataclass
class Scene:
    """A photo and its ground truth.

    - `image`: `(H, W)` or `(H, W, 3)` uint8 or uint16 (channels in BGR order, as cv2 writes).
    - `K`: `(3, 3)` camera matrix (px). `dist`: `(2,)` radial `(k1, k2)` (zeros: none).
    - `balls`: the balls, far to near.
    - `style`, `seed`: what made it; `params`: the drawn settings (blur, noise, JPEG quality...).
    """

    image: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    balls: list
    style: str
    seed: int
    params: dict

    @property
    def scored(self):
        """The balls with at least `MIN_VISIBLE` of their outline visible."""
        return [b for b in self.balls if b.visible_fraction >= MIN_VISIBLE]


# --------------------------------------------------------------------------- geometry
def sphere_conic(K, X, r):
    """Outline conic `(3, 3)` (undistorted pixels, negative inside, unit Frobenius norm) of
    the ball with centre `X` `(3,)` and radius `r`, by the tangent cone (module docstring)."""
    q = np.asarray(X, float) / r
    M = np.outer(q, q) - (q @ q - 1.0) * np.eye(3)
    Ki = np.linalg.inv(K)
    C = -(Ki.T @ M @ Ki)
    return C / np.linalg.norm(C)


def conic_to_ellipse(C):
    """`(cx, cy, a, b, θ)` of a real ellipse conic `(3, 3)` (any sign and scale)."""
    A, g = C[:2, :2], C[:2, 2]
    c = -np.linalg.solve(A, g)
    k = -(C[2, 2] + g @ c)  # (x − c)ᵀ A (x − c) = k
    w, v = np.linalg.eigh(A / k)
    if np.any(w <= 0):
        raise ValueError("not a real ellipse")
    a, b = 1 / np.sqrt(w[0]), 1 / np.sqrt(w[1])
    th = np.arctan2(v[1, 0], v[0, 0])
    th = (th + np.pi / 2) % np.pi - np.pi / 2
    return np.array([c[0], c[1], a, b, th])


def ellipse_to_conic(e):
    """Conic `(3, 3)` of `(cx, cy, a, b, θ)`: `(x − c)ᵀ A (x − c) − 1`, negative inside."""
    cx, cy, a, b, th = e
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    A = R @ np.diag([1 / a**2, 1 / b**2]) @ R.T
    c0 = np.array([cx, cy])
    g = -A @ c0
    out = np.empty((3, 3))
    out[:2, :2], out[:2, 2], out[2, :2], out[2, 2] = A, g, g, c0 @ A @ c0 - 1
    return out


def sampson(C, pts):
    """Sampson distances `(N,)` (px, first-order geometric) of points `(N, 2)` to conic `C`."""
    h = np.c_[pts, np.ones(len(pts))]
    val = np.einsum("ni,ij,nj->n", h, C, h)
    grad = 2 * h @ C[:, :2]
    return val / np.linalg.norm(grad, axis=1)


def occluding_circle(X, r, n=OUTLINE_SAMPLES):
    """Points `(n, 3)` of the circle where the rays from the camera centre touch the ball."""
    X = np.asarray(X, float)
    d2 = X @ X
    centre = X * (1 - r * r / d2)
    rho = r * np.sqrt(1 - r * r / d2)
    z = X / np.sqrt(d2)
    u = np.cross(z, [0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(z, u)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return centre + rho * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v)


def distort_normalised(xy, dist):
    """OpenCV radial distortion of normalised points `(..., 2)`."""
    k1, k2 = dist
    r2 = (xy**2).sum(-1, keepdims=True)
    return xy * (1 + k1 * r2 + k2 * r2 * r2)


def undistort_normalised(xy, dist):
    """Inverse of `distort_normalised` (Newton on the radius; exact to ~1e-15)."""
    k1, k2 = dist
    if k1 == 0 and k2 == 0:
        return xy
    rd = np.sqrt((xy**2).sum(-1))
    ru = rd.copy()
    for _ in range(12):
        f = ru * (1 + k1 * ru**2 + k2 * ru**4) - rd
        ru = ru - f / (1 + 3 * k1 * ru**2 + 5 * k2 * ru**4)
    scale = np.where(rd > 0, ru / np.where(rd > 0, rd, 1), 1.0)
    return xy * scale[..., None]


def project(K, P, dist=(0.0, 0.0)):
    """Pixels `(N, 2)` of camera-frame points `P` `(N, 3)`, with radial distortion."""
    xy = P[:, :2] / P[:, 2:3]
    xy = distort_normalised(xy, dist)
    return xy @ K[:2, :2].T + K[:2, 2]


def undistort_pixels(K, pts, dist):
    """Undistorted pixels of distorted pixels `(..., 2)`."""
    if dist[0] == 0 and dist[1] == 0:
        return pts
    Ki = np.linalg.inv(K)
    xy = pts @ Ki[:2, :2].T + Ki[:2, 2]
    return undistort_normalised(xy, dist) @ K[:2, :2].T + K[:2, 2]


# --------------------------------------------------------------------------- shading
def _shade(N, V, L, albedo, light, ambient, sigma, ks, m, f0):
    """Radiance `(P, 3)` at surface points with unit normals `N` `(P, 3)`, unit directions to
    the camera `V` `(P, 3)`: Oren–Nayar diffuse (roughness `sigma`, rad) with albedo `(3,)`,
    Cook–Torrance specular (weight `ks`, Beckmann slope `m`, Fresnel `f0`), light `(3,)`
    toward the light, ambient `(3,)`."""
    cos_i = N @ L
    cos_r = np.clip((N * V).sum(-1), 1e-4, 1.0)
    lit = cos_i > 0
    ci = np.clip(cos_i, 1e-6, 1.0)
    s2 = sigma * sigma
    A = 1 - 0.5 * s2 / (s2 + 0.33)
    B = 0.45 * s2 / (s2 + 0.09)
    ti, tr = np.arccos(ci), np.arccos(cos_r)
    alpha, beta = np.maximum(ti, tr), np.minimum(ti, tr)
    lp = L[None] - ci[:, None] * N
    vp = V - cos_r[:, None] * N
    den = np.linalg.norm(lp, axis=1) * np.linalg.norm(vp, axis=1)
    cphi = np.where(den > 1e-9, (lp * vp).sum(-1) / np.maximum(den, 1e-9), 0.0)
    on = ci * (A + B * np.maximum(cphi, 0) * np.sin(alpha) * np.tan(beta))
    diffuse = np.where(lit, on, 0.0)[:, None] * albedo * light
    H = L[None] + V
    H /= np.linalg.norm(H, axis=1, keepdims=True)
    nh = np.clip((N * H).sum(-1), 1e-6, 1.0)
    vh = np.clip((V * H).sum(-1), 1e-6, 1.0)
    tan2 = (1 - nh * nh) / (nh * nh)
    D = np.exp(-tan2 / (m * m)) / (np.pi * m * m * nh**4)
    F = f0 + (1 - f0) * (1 - vh) ** 5
    G = np.minimum(1, np.minimum(2 * nh * cos_r / vh, 2 * nh * ci / vh))
    spec = np.where(lit, ks * D * F * G / (4 * cos_r), 0.0)  # × cos_i / cos_i
    return diffuse + spec[:, None] * light + ambient * albedo


# --------------------------------------------------------------------------- backgrounds
def _value_noise(rng, h, w, cell, octaves=1):
    out = np.zeros((h, w), np.float32)
    amp, total = 1.0, 0.0
    for _ in range(octaves):
        gh, gw = max(2, int(np.ceil(h / cell)) + 2), max(2, int(np.ceil(w / cell)) + 2)
        grid = rng.random((gh, gw)).astype(np.float32)
        big = cv2.resize(grid, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC)
        out += amp * big[:h, :w]
        total += amp
        amp *= 0.5
        cell = max(1.0, cell / 2)
    out /= total
    return (out - out.min()) / max(out.max() - out.min(), 1e-6)


def _random_colour(rng, grey=False, lo=0.15, hi=0.9):
    if grey:
        return np.full(3, rng.uniform(lo, hi))
    hsv = np.uint8(
        [[[rng.integers(0, 180), rng.integers(60, 256), int(255 * rng.uniform(lo, hi))]]]
    )
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(float) / 255.0


def _coverage(inside, x0, y0, x1, y1, S):
    """Sub-sampled coverage `(y1 − y0, x1 − x0)` of the pixels in a box by `inside(x, y)`."""
    o = (np.arange(S) + 0.5) / S - 0.5
    ys, xs = np.mgrid[y0:y1, x0:x1].astype(float)
    cov = np.zeros(xs.shape)
    for dy in o:
        for dx in o:
            cov += inside(xs + dx, ys + dy)
    return cov / (S * S)


def _rect_inside(cx, cy, hl, hw, ang):
    c, s = np.cos(ang), np.sin(ang)

    def inside(x, y):
        u, v = (x - cx) * c + (y - cy) * s, -(x - cx) * s + (y - cy) * c
        return (np.abs(u) <= hl) & (np.abs(v) <= hw)

    return inside


def _paint(img, inside, bbox, colour, S=4):
    h, w = img.shape[:2]
    x0, y0, x1, y1 = bbox
    x0, y0 = max(0, int(np.floor(x0))), max(0, int(np.floor(y0)))
    x1, y1 = min(w, int(np.ceil(x1)) + 1), min(h, int(np.ceil(y1)) + 1)
    if x1 <= x0 or y1 <= y0:
        return
    a = _coverage(inside, x0, y0, x1, y1, S)[..., None]
    img[y0:y1, x0:x1] = img[y0:y1, x0:x1] * (1 - a) + colour * a


def _rect_bbox(cx, cy, hl, hw, ang):
    ex = abs(hl * np.cos(ang)) + abs(hw * np.sin(ang))
    ey = abs(hl * np.sin(ang)) + abs(hw * np.cos(ang))
    return cx - ex - 1, cy - ey - 1, cx + ex + 1, cy + ey + 1


def _background(rng, kind, h, w, grey):
    c0, c1 = _random_colour(rng, grey), _random_colour(rng, grey)
    if kind == "uniform":
        return np.broadcast_to(c0, (h, w, 3)).astype(np.float32).copy()
    if kind == "gradient":
        ang = rng.uniform(0, 2 * np.pi)
        ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
        t = (xs - w / 2) * np.cos(ang) + (ys - h / 2) * np.sin(ang)
        t = (t - t.min()) / max(t.max() - t.min(), 1)
        return (c0 * (1 - t[..., None]) + c1 * t[..., None]).astype(np.float32)
    if kind in ("texture_fine", "texture_coarse"):
        cell = rng.uniform(2, 6) if kind == "texture_fine" else rng.uniform(24, 96)
        octaves = 2 if kind == "texture_fine" else 4
        t = _value_noise(rng, h, w, cell, octaves)[..., None]
        strength = rng.uniform(0.4, 1.0)
        mid = 0.5 * (c0 + c1)
        return (mid + strength * (t - 0.5) * (c1 - c0) * 1.5).clip(0, 1).astype(np.float32)
    if kind == "checker":
        size = rng.uniform(10, 80)
        ang = rng.uniform(0, np.pi / 2)
        S = 2
        ys, xs = np.mgrid[0 : h * S, 0 : w * S].astype(np.float32) / S
        u = (xs * np.cos(ang) + ys * np.sin(ang)) / size
        v = (-xs * np.sin(ang) + ys * np.cos(ang)) / size
        t = ((np.floor(u) + np.floor(v)) % 2).astype(np.float32)
        t = cv2.resize(t, (w, h), interpolation=cv2.INTER_AREA)[..., None]
        return (c0 * (1 - t) + c1 * t).astype(np.float32)
    raise ValueError(kind)


def _clutter(rng, img, grey, n, scale):
    """Rectangles, lines and flat discs (not balls) painted onto the background."""
    h, w = img.shape[:2]
    for _ in range(n):
        kind = rng.choice(["rect", "line", "disc"], p=[0.45, 0.35, 0.2])
        col = _random_colour(rng, grey)
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        if kind == "disc":
            R = rng.uniform(0.3, 1.2) * scale
            _paint(img, lambda x, y, cx=cx, cy=cy, R=R: (x - cx) ** 2 + (y - cy) ** 2 <= R * R,
                   (cx - R - 1, cy - R - 1, cx + R + 1, cy + R + 1), col)  # fmt: skip
        else:
            hl = rng.uniform(0.3, 2.0) * scale
            hw = rng.uniform(0.2, 1.0) * scale if kind == "rect" else rng.uniform(0.5, 3.0)
            ang = rng.uniform(0, np.pi)
            _paint(img, _rect_inside(cx, cy, hl, hw, ang), _rect_bbox(cx, cy, hl, hw, ang), col)


# --------------------------------------------------------------------------- styles
def _params(style, rng):
    """Settings of one scene of `style` (drawn from `rng`)."""
    p = {
        "size": SIZES[rng.integers(0, len(SIZES))],
        "n_balls": (1, 6),
        "radii": (15.0, 120.0),
        "background": rng.choice(["uniform", "gradient"]),
        "grey_balls": False,
        "grey_output": bool(rng.random() < 0.25),
        "bits": 8,
        "jpeg": None,
        "occluders": 0,
        "clutter": 0,
        "border": False,
        "overlap": False,
        "dist": (0.0, 0.0),
        "blur": ("gauss", rng.uniform(0.0, 0.6)),
        "full_well": rng.uniform(5000, 30000),
        "read_noise": rng.uniform(0.3, 1.5),  # grey levels of 255
        "ambient": rng.uniform(0.15, 0.4),
        "light_dir": None,
        "gloss": rng.choice(["matte", "glossy"]),
        "light_behind": False,
    }
    if style == "mixed":
        for k, v in _params(STYLES[rng.integers(0, len(STYLES) - 1)], rng).items():
            if k != "size":
                p[k] = v
        if rng.random() < 0.3:
            p["jpeg"] = int(rng.integers(60, 99))
        if rng.random() < 0.3:
            p["occluders"] = max(p["occluders"], int(rng.integers(1, 3)))
        if rng.random() < 0.3:
            p["background"] = rng.choice(["texture_fine", "texture_coarse", "checker"])
        return p
    if style in ("gradient",):
        p["background"] = "gradient"
    elif style in ("texture_fine", "texture_coarse", "checker"):
        p["background"] = style
    elif style == "clutter":
        p["clutter"] = int(rng.integers(8, 30))
    elif style == "grey_shading":
        p["grey_balls"] = True
        p["background"] = "uniform"
    elif style == "glossy":
        p["gloss"] = "mirror"
        p["ambient"] = rng.uniform(0.05, 0.2)
    elif style == "dark_limb":
        p["light_behind"] = True
        p["ambient"] = rng.uniform(0.03, 0.12)
    elif style == "jpeg":
        p["jpeg"] = int(rng.integers(60, 99))
        p["background"] = rng.choice(["uniform", "gradient", "texture_coarse", "texture_fine"])
    elif style == "occluded":
        p["occluders"] = int(rng.integers(1, 5))
    elif style == "border":
        p["border"] = True
    elif style == "crowd":
        p["n_balls"] = (10, 20)
        p["radii"] = (15.0, 70.0)
        p["overlap"] = True
    elif style == "small":
        p["n_balls"] = (5, 20)
        p["radii"] = (10.0, 20.0)
    elif style == "large":
        p["size"] = SIZES[rng.integers(4, len(SIZES))]
        p["n_balls"] = (1, 3)
        p["radii"] = (150.0, 400.0)
    elif style == "distorted":
        p["dist"] = (rng.uniform(-0.2, 0.1), rng.uniform(-0.02, 0.05))
    elif style == "blur_noise":
        p["blur"] = ("defocus", rng.uniform(1.0, 2.5)) if rng.random() < 0.5 else (
            "gauss", rng.uniform(0.8, 1.5))  # fmt: skip
        p["full_well"] = rng.uniform(500, 2000)
        p["read_noise"] = rng.uniform(1.5, 4.0)
    elif style == "sixteen_bit":
        p["bits"] = 16
        p["grey_output"] = True
    return p


def _camera(rng, w, h, dist):
    for _ in range(100):
        hfov = np.deg2rad(rng.uniform(40, 90))
        f = 0.5 * w / np.tan(hfov / 2)
        K = np.array([[f, 0, (w - 1) / 2 + rng.uniform(-0.03, 0.03) * w],
                      [0, f * rng.uniform(0.99, 1.01), (h - 1) / 2 + rng.uniform(-0.03, 0.03) * h],
                      [0, 0, 1.0]])  # fmt: skip
        # Distortion must be monotone out to the image corners.
        corner = np.linalg.inv(K) @ [w, h, 1.0]
        r2 = corner[0] ** 2 + corner[1] ** 2
        if 1 + 3 * dist[0] * r2 + 5 * dist[1] * r2 * r2 > 0.3:
            return K
    raise RuntimeError("no camera")


def _place(rng, p, K, w, h):
    """Ball centres and radii: (list of (X, r)) in the camera frame."""
    n_want = int(rng.integers(p["n_balls"][0], p["n_balls"][1] + 1))
    lo, hi = p["radii"]
    hi = min(hi, 0.45 * min(w, h))
    lo = min(lo, hi)
    f = K[0, 0]
    balls, ellipses = [], []
    for _ in range(60 * n_want):
        if len(balls) == n_want:
            break
        rho = np.exp(rng.uniform(np.log(lo), np.log(hi)))
        if p["border"] and (len(balls) == 0 or rng.random() < 0.5):
            # Centre near an edge: 20–80 % of the outline outside the image.
            side = rng.integers(0, 4)
            off = rng.uniform(-0.6, 0.6) * rho
            u, v = rng.uniform(0, w), rng.uniform(0, h)
            u, v = [(off, v), (w - 1 - off, v), (u, off), (u, h - 1 - off)][side]
        else:
            m = 1.05 * rho
            if w - 2 * m <= 0 or h - 2 * m <= 0:
                continue
            u, v = rng.uniform(m, w - m), rng.uniform(m, h - m)
        Z = rng.uniform(3.0, 12.0)
        r = rho * Z / f
        xy = undistort_normalised(((np.array([u, v]) - K[:2, 2]) / np.diag(K)[:2])[None],
                                  p["dist"])[0]  # fmt: skip
        ray = np.array([xy[0], xy[1], 1.0])
        X = Z * ray
        e = conic_to_ellipse(sphere_conic(K, X, r))
        if e[3] < 10.0 or e[2] > 400.0 or e[2] / e[3] > 1.6:
            continue
        ok = True
        for (X2, r2), e2 in zip(balls, ellipses, strict=True):
            if np.linalg.norm(X - X2) < (r + r2) * 1.02:
                ok = False
            gap = np.hypot(*(e[:2] - e2[:2])) - e[2] - e2[2]
            if not p["overlap"] and gap < 6.0:
                ok = False
        if ok:
            balls.append((X, r))
            ellipses.append(e)
    return balls


def make_scene(seed, style=None, size=None):
    """One photo with ground truth, deterministic from `(seed, style)`.

    **Arguments:**

    - `seed`: integer seed.
    - `style`: one of `STYLES`, or None for one drawn from the seed.
    - `size`: optional `(W, H)` overriding the drawn image size.

    **Returns:**

    A `Scene`.
    """
    rng = np.random.default_rng([int(seed), 0 if style is None else 1 + STYLES.index(style)])
    if style is None:
        style = STYLES[int(rng.integers(0, len(STYLES)))]
    p = _params(style, rng)
    if size is not None:
        p["size"] = tuple(size)
    w, h = p["size"]
    dist = np.array(p["dist"], float)
    K = _camera(rng, w, h, dist)
    placed = _place(rng, p, K, w, h)
    grey = p["grey_balls"]
    img = _background(rng, p["background"], h, w, grey)
    if p["clutter"]:
        _clutter(rng, img, False, p["clutter"], rng.uniform(10, 0.15 * min(w, h)))
    if grey:
        wall = float(np.median(img[..., 0]))
    # Light toward the light source (camera frame: x right, y down, z forward).
    if p["light_behind"]:
        ang = rng.uniform(0, 2 * np.pi)
        L = np.array([np.cos(ang), np.sin(ang), rng.uniform(0.0, 0.6)])
    else:
        L = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.3), -rng.uniform(0.3, 1.0)])
    L /= np.linalg.norm(L)
    light = np.full(3, rng.uniform(0.7, 1.0))

    # Far to near: power of the camera centre.
    placed.sort(key=lambda b: -(b[0] @ b[0] - b[1] ** 2))
    conics = [sphere_conic(K, X, r) for X, r in placed]
    balls = []
    for (X, r), C in zip(placed, conics, strict=True):
        outline = project(K, occluding_circle(X, r), dist)
        balls.append(Ball(centre=X, radius=r, conic=C, ellipse=conic_to_ellipse(C),
                          outline=outline, visible=np.ones(len(outline), bool),
                          visible_fraction=1.0))  # fmt: skip
        if grey:
            albedo = np.full(3, wall / max(1e-3, light[0] * 0.6 + p["ambient"]))
            albedo = np.clip(albedo * rng.uniform(0.85, 1.15), 0.05, 1.0)
        else:
            for _ in range(20):
                albedo = _random_colour(rng, lo=0.2, hi=0.95)
                y0, x0 = np.clip(outline[0, ::-1].astype(int), 0, [h - 1, w - 1])
                if np.abs(albedo - img[y0, x0]).max() > 0.12:
                    break
        gloss = p["gloss"]
        mat = {
            "sigma": rng.uniform(0.0, 0.5),
            "ks": {"matte": 0.0, "glossy": rng.uniform(0.05, 0.3), "mirror": rng.uniform(0.3, 1.0)}[gloss],
            "m": {"matte": 0.3, "glossy": rng.uniform(0.15, 0.4), "mirror": rng.uniform(0.04, 0.15)}[gloss],
            "f0": rng.uniform(0.03, 0.08),
        }  # fmt: skip
        _render_ball(img, K, dist, X, r, C, outline, albedo, light, p["ambient"] * light, L, mat)

    occluders = []
    for _ in range(p["occluders"]):
        if not balls:
            break
        b = balls[int(rng.integers(0, len(balls)))]
        cx, cy, a = b.ellipse[:3]
        ang = rng.uniform(0, np.pi)
        off = rng.uniform(0.2, 1.0) * a
        ocx, ocy = cx + off * np.cos(ang + np.pi / 2), cy + off * np.sin(ang + np.pi / 2)
        hl = rng.uniform(1.3, 3.0) * a
        hw = rng.uniform(0.08, 0.3) * a
        col = _random_colour(rng, grey)
        _paint(img, _rect_inside(ocx, ocy, hl, hw, ang), _rect_bbox(ocx, ocy, hl, hw, ang), col)
        occluders.append((ocx, ocy, hl, hw, ang))

    # Visibility of each outline sample.
    for i, b in enumerate(balls):
        b.visible = visibility(b.outline, (w, h), K, dist, [n.conic for n in balls[i + 1 :]],
                               occluders)  # fmt: skip
        b.visible_fraction = float(b.visible.mean())

    clean_lum = img @ np.array([0.299, 0.587, 0.114], np.float32) * 255.0
    for b in balls:
        nrm = np.roll(b.outline, -1, 0) - np.roll(b.outline, 1, 0)
        nrm = np.c_[nrm[:, 1], -nrm[:, 0]]
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        cen = b.outline.mean(0)
        nrm *= np.sign(((b.outline - cen) * nrm).sum(1))[:, None]  # outward
        vals = []
        for sgn in (1, -1):
            q = (b.outline + sgn * 2.5 * nrm).astype(np.float32)
            vals.append(cv2.remap(clean_lum, q[:, 0].reshape(1, -1), q[:, 1].reshape(1, -1),
                                  cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)[0])  # fmt: skip
        diff = (vals[0] - vals[1])[b.visible]
        if len(diff):
            b.contrast = float(np.median(diff))
            b.abs_contrast = float(np.median(np.abs(diff)))

    image = _degrade(rng, img, p)
    params = {k: v for k, v in p.items() if k != "size"}
    params["size"] = (w, h)
    params["light"] = L
    params["n_occluders"] = len(occluders)
    return Scene(
        image=image, K=K, dist=dist, balls=balls, style=style, seed=int(seed), params=params
    )


def visibility(outline, size, K, dist, nearer_conics, occluders):
    """Whether each outline sample `(N, 2)` (distorted px) is seen: inside the image of `size`
    `(W, H)` (pixel edges at −0.5 and W − 0.5), outside the conics `(3, 3)` of the nearer balls
    (undistorted px) and outside the occluders `(cx, cy, half length, half width, angle)`."""
    w, h = size
    x, y = outline[:, 0], outline[:, 1]
    vis = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
    hom = np.c_[undistort_pixels(K, outline, dist), np.ones(len(outline))]
    for C in nearer_conics:
        vis &= np.einsum("ni,ij,nj->n", hom, C, hom) >= 0
    for o in occluders:
        vis &= ~_rect_inside(*o)(x, y)
    return vis


def render_mask(K, dist, X, r, size, S=16):
    """Anti-aliased silhouette coverage `(H, W)` of one ball alone (no shading or noise)."""
    w, h = size
    img = np.zeros((h, w, 3), np.float32)
    C = sphere_conic(K, X, r)
    outline = project(K, occluding_circle(X, r), dist)
    mat = {"sigma": 0.0, "ks": 0.0, "m": 0.3, "f0": 0.04}
    _render_ball(img, K, dist, X, r, C, outline, np.ones(3), np.zeros(3), np.ones(3),
                 np.array([0, 0, -1.0]), mat, S=S)  # fmt: skip
    return img[..., 0].astype(float)


def _render_ball(img, K, dist, X, r, C, outline, albedo, light, ambient, L, mat, S=16):
    h, w = img.shape[:2]
    x0, y0 = np.floor(outline.min(0) - 3).astype(int)
    x1, y1 = np.ceil(outline.max(0) + 3).astype(int)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w - 1), min(y1, h - 1)
    if x1 < x0 or y1 < y0:
        return
    ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1].astype(float)
    pix = np.stack([xs.ravel(), ys.ravel()], -1)
    und = undistort_pixels(K, pix, dist)
    d = sampson(C, und)
    alpha = (d < 0).astype(float)
    band = np.abs(d) < 1.5
    if band.any():
        o = (np.arange(S) + 0.5) / S - 0.5
        sub = (pix[band][:, None, None, :] + np.stack(np.meshgrid(o, o), -1)[None]).reshape(-1, 2)
        hs = np.c_[undistort_pixels(K, sub, dist), np.ones(len(sub))]
        val = np.einsum("ni,ij,nj->n", hs, C, hs).reshape(-1, S * S)
        alpha[band] = (val < 0).mean(1)
    on = alpha > 0
    if not on.any():
        return
    Ki = np.linalg.inv(K)
    ray = np.c_[und[on], np.ones(on.sum())] @ Ki.T
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    t0 = ray @ X
    disc = t0**2 - (X @ X - r * r)
    t = t0 - np.sqrt(np.maximum(disc, 0))
    P = t[:, None] * ray
    N = P - X
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    col = _shade(N, -ray, L, albedo, light, ambient, mat["sigma"], mat["ks"], mat["m"], mat["f0"])
    col = np.clip(col, 0, 1.5)
    a = alpha[on][:, None]
    patch = img[y0 : y1 + 1, x0 : x1 + 1].reshape(-1, 3)
    patch[on] = patch[on] * (1 - a) + col * a
    img[y0 : y1 + 1, x0 : x1 + 1] = patch.reshape(y1 - y0 + 1, x1 - x0 + 1, 3)


def _degrade(rng, img, p):
    kind, amount = p["blur"]
    if kind == "gauss" and amount > 0.05:
        img = cv2.GaussianBlur(img, (0, 0), amount, borderType=cv2.BORDER_REPLICATE)
    elif kind == "defocus":
        R = int(np.ceil(amount))
        yy, xx = np.mgrid[-R : R + 1, -R : R + 1]
        k = _coverage(lambda x, y: x * x + y * y <= amount * amount, -R, -R, R + 1, R + 1, 4)
        k = (k / k.sum()).astype(np.float32)
        img = cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REPLICATE)
    img = np.clip(img, 0, 1)
    fw = p["full_well"]
    img = rng.poisson(img * fw).astype(np.float32) / fw
    img += rng.normal(0, p["read_noise"] / 255.0, img.shape).astype(np.float32)
    if p["grey_output"]:
        img = img @ np.array([0.299, 0.587, 0.114], np.float32)
    else:
        img = img[..., ::-1]  # BGR, as cv2 writes
    img = np.clip(img, 0, 1)
    if p["bits"] == 16:
        return np.round(img * 65535).astype(np.uint16)
    out = np.round(img * 255).astype(np.uint8)
    if p["jpeg"] is not None:
        ok, buf = cv2.imencode(
            ".jpg", np.ascontiguousarray(out), [cv2.IMWRITE_JPEG_QUALITY, int(p["jpeg"])]
        )
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return np.ascontiguousarray(out)


# --------------------------------------------------------------------------- scoring
def fit_ellipse(pts):
    """Ellipse `(cx, cy, a, b, θ)` fitted to points `(N, 2)`: a direct (Fitzgibbon–Halíř–Flusser)
    fit, then Gauss–Newton on the Sampson distances; None if it fails."""
    pts = np.asarray(pts, float)
    if len(pts) < 6:
        return None
    m = pts.mean(0)
    s = np.sqrt(2) / max(np.sqrt(((pts - m) ** 2).sum(1).mean()), 1e-12)
    q = (pts - m) * s
    x, y = q[:, 0], q[:, 1]
    D1 = np.c_[x * x, x * y, y * y]
    D2 = np.c_[x, y, np.ones_like(x)]
    S1, S2, S3 = D1.T @ D1, D1.T @ D2, D2.T @ D2
    try:
        T = -np.linalg.solve(S3, S2.T)
        Mm = S1 + S2 @ T
        Mm = np.array([Mm[2] / 2, -Mm[1], Mm[0] / 2])
        w_, v = np.linalg.eig(Mm)
    except np.linalg.LinAlgError:
        return None
    v = np.real(v)
    cond = 4 * v[0] * v[2] - v[1] ** 2
    if not np.any(cond > 0):
        return None
    a1 = v[:, np.argmax(cond)]
    a, b, c = a1
    d, e, f = T @ a1
    Cn = np.array([[a, b / 2, d / 2], [b / 2, c, e / 2], [d / 2, e / 2, f]])
    H = np.array([[s, 0, -s * m[0]], [0, s, -s * m[1]], [0, 0, 1]])
    try:
        e0 = conic_to_ellipse(H.T @ Cn @ H)
    except (ValueError, np.linalg.LinAlgError):
        return None

    def res(p):
        return sampson(ellipse_to_conic([p[0], p[1], np.exp(p[2]), np.exp(p[3]), p[4]]), pts)

    p = np.array([e0[0], e0[1], np.log(e0[2]), np.log(e0[3]), e0[4]])
    r = res(p)
    hs = np.array([1e-6 * e0[2], 1e-6 * e0[2], 1e-7, 1e-7, 1e-7])
    for _ in range(20):
        J = np.stack([(res(p + hs[k] * np.eye(5)[k]) - r) / hs[k] for k in range(5)], -1)
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        lam = 1.0
        while lam > 1e-4:
            r_new = res(p + lam * step)
            if r_new @ r_new <= r @ r:
                break
            lam /= 2
        else:
            break
        p, r = p + lam * step, r_new
        if np.max(np.abs(lam * step)) < 1e-10:
            break
    out = np.array([p[0], p[1], np.exp(p[2]), np.exp(p[3]), p[4]])
    if out[3] > out[2]:
        out = np.array([out[0], out[1], out[3], out[2], out[4] + np.pi / 2])
    out[4] = (out[4] + np.pi / 2) % np.pi - np.pi / 2
    return out if np.all(np.isfinite(out)) else None


def _radius(e):
    return np.sqrt(e[2] * e[3])


def match(scene, ellipses, centre_tol=0.25, radius_tol=0.25):
    """One-to-one matches of detected ellipses to the scene's balls (greedy by distance).

    A detection matches a ball if its centre is within `centre_tol` × the ball's radius
    `√(ab)` of the ball's ellipse centre and its radius `√(ab)` within `radius_tol` × of the
    ball's. Returns `{detection index: ball index}`.
    """
    pairs = []
    for i, e in enumerate(ellipses):
        if e is None:
            continue
        for j, b in enumerate(scene.balls):
            R = _radius(b.ellipse)
            dc = np.hypot(*(e[:2] - b.ellipse[:2])) / R
            dr = abs(_radius(e) - R) / R
            if dc <= centre_tol and dr <= radius_tol:
                pairs.append((dc + dr, i, j))
    out, used = {}, set()
    for _, i, j in sorted(pairs):
        if i not in out and j not in used:
            out[i] = j
            used.add(j)
    return out


def evaluate(scene, outlines):
    """Score a detector's outlines (a list of `(N, 2)` points in the photo's pixels) on a scene.

    The points are undistorted with the scene's `K, dist` and an ellipse is fitted
    (`fit_ellipse`). Returns a dict: `n_true` (balls with ≥ `MIN_VISIBLE` of the outline
    visible), `n_found` (of those, matched), `n_det` (outlines), `n_false` (outlines matched
    to no ball at all: a match to a mostly hidden ball is not a false positive), `errors`
    `(n_found, 3)`: centre distance, |Δa|, |Δb| (px), and `per_ball`: for every ball
    (index, visible fraction, radius, matched?).
    """
    ells = [fit_ellipse(undistort_pixels(scene.K, np.asarray(o, float), scene.dist))
            if len(o) >= 6 else None for o in outlines]  # fmt: skip
    m = match(scene, ells)
    matched = {j: i for i, j in m.items()}
    errors, per_ball = [], []
    for j, b in enumerate(scene.balls):
        scored = b.visible_fraction >= MIN_VISIBLE
        found = j in matched
        per_ball.append((j, b.visible_fraction, _radius(b.ellipse), found, scored))
        if scored and found:
            e = ells[matched[j]]
            errors.append([np.hypot(*(e[:2] - b.ellipse[:2])), abs(e[2] - b.ellipse[2]),
                           abs(e[3] - b.ellipse[3])])  # fmt: skip
    n_true = sum(b.visible_fraction >= MIN_VISIBLE for b in scene.balls)
    n_found = sum(1 for j, *_ in per_ball if per_ball[j][4] and per_ball[j][3])
    return {
        "n_true": n_true,
        "n_found": n_found,
        "n_det": len(outlines),
        "n_false": len(outlines) - len(m),
        "errors": np.array(errors).reshape(-1, 3),
        "per_ball": per_ball,
        "ellipses": ells,
        "matches": m,
    }
