"""Rendered photographs of spheres with exact ground truth, for detection tests and the demo.

A ray tracer in NumPy (not jitted): shaded spheres (Lambert, Blinn–Phong highlight, ambient) in
front of a textured wall (bricks, per-brick tint, fine noise) that receives the spheres' cast
shadows, with optional foreground bars (a stand, a railing) in front of everything.

Anti-aliasing: one ray per pixel first; every pixel whose 3 × 3 neighbourhood sees more than
one surface (a sphere, the lit or shadowed wall, a bar) is then replaced by the mean of
`supersample²` rays on a regular sub-pixel grid: the box-filter coverage of each pixel, exact up
to `1 / supersample²` and unbiased along an edge (the detection tests rely on it). Radial
distortion `(k1, k2)` (OpenCV model, `jaxcal.distort`) is applied by `cv2.remap` of that
supersampled undistorted canvas onto the supersampled distorted grid, before the box filter.

Frames and units: camera frame x right, y down, z forward; pixels as OpenCV (origin at the
centre of the top-left pixel); sphere centres in the units of the radii; the wall is the plane
`z = wall_depth` in the same units.
"""

import cv2
import numpy as np


class _Scene:
    """What the tracer needs, as NumPy arrays."""

    def __init__(self, K, centres, radii, colours, light, ambient, specular, shininess,
                 z_wall, wall_colour, shadows, bars, bar_colour, rng):  # fmt: skip
        self.k_inv = np.linalg.inv(K)
        self.centres, self.radii, self.colours = centres, radii, colours
        self.light = light / np.linalg.norm(light)
        self.ambient, self.specular, self.shininess = ambient, specular, shininess
        self.z_wall, self.wall_colour, self.shadows = z_wall, np.asarray(wall_colour), shadows
        self.bars, self.bar_colour = [tuple(map(float, b)) for b in bars], np.asarray(bar_colour)
        # Bricks about a third of a sphere radius high; per-brick tint and fine noise tables.
        self.brick_h = 0.33 * float(np.mean(radii))
        self.brick_w = 3.0 * self.brick_h
        self.brick_tint = rng.uniform(0.65, 1.2, 997)
        self.fine = rng.uniform(-1, 1, (257, 257))


def _sphere_hits(origins, dirs, centres, radii):
    """Smallest positive ray parameter of each ray `origins + t dirs` with each sphere.

    `origins` `(P, 3)` or `(3,)`, `dirs` `(P, 3)`; returns `(S, P)`, inf on a miss.
    """
    out = np.full((len(centres), dirs.shape[0]), np.inf)
    dd = np.einsum("pi,pi->p", dirs, dirs)
    for i, (c, r) in enumerate(zip(centres, radii, strict=True)):
        oc = np.broadcast_to(origins - c, dirs.shape)
        b = np.einsum("pi,pi->p", oc, dirs)
        disc = b * b - dd * (np.einsum("pi,pi->p", oc, oc) - r * r)
        root = np.sqrt(np.maximum(disc, 0.0))
        t0, t1 = (-b - root) / dd, (-b + root) / dd
        t = np.where(t0 > 1e-9, t0, t1)
        out[i] = np.where((disc >= 0) & (t > 1e-9), t, np.inf)
    return out


def _wall(scene, X, Y):
    """Brick texture at wall coordinates `(X, Y)`: per-brick tint, mortar lines, fine noise."""
    h, w = scene.brick_h, scene.brick_w
    row = np.floor(Y / h)
    shift = 0.5 * (row.astype(np.int64) % 2)
    col = np.floor(X / w + shift)
    fy, fx = Y / h - row, X / w + shift - col
    mortar = np.minimum(np.minimum(fy, 1 - fy) * h, np.minimum(fx, 1 - fx) * w) < 0.07 * h
    tint = scene.brick_tint[(row.astype(np.int64) * 7919 + col.astype(np.int64) * 104729) % 997]
    fine = scene.fine[np.floor(Y / h * 9).astype(np.int64) % 257,
                      np.floor(X / h * 9).astype(np.int64) % 257]  # fmt: skip
    colour = scene.wall_colour[None] * (tint * (1 + 0.2 * fine))[:, None]
    return np.where(mortar[:, None], min(1.0, 1.5 * float(np.mean(scene.wall_colour))), colour)


def _trace(scene, px, py):
    """Colour `(P, 3)` in [0, 1] and surface id `(P,)` of the undistorted rays through pixels.

    Surface ids: sphere `i` → `i`; lit wall → `S`; shadowed wall → `S + 1`; bar `j` → `S + 2 + j`.
    """
    n_s = len(scene.centres)
    dirs = np.stack([px, py, np.ones_like(px)], -1) @ scene.k_inv.T
    t = _sphere_hits(np.zeros(3), dirs, scene.centres, scene.radii)
    nearest = np.argmin(t, axis=0)
    t_near = t[nearest, np.arange(len(px))]
    hit = np.isfinite(t_near)
    colour = np.empty((len(px), 3))
    ident = np.where(hit, nearest, n_s)
    if np.any(hit):
        idx = nearest[hit]
        d = dirs[hit]
        normal = (d * t_near[hit, None] - scene.centres[idx]) / scene.radii[idx, None]
        lam = np.clip(normal @ scene.light, 0, None)
        half = scene.light[None] - d / np.linalg.norm(d, axis=1, keepdims=True)
        half /= np.linalg.norm(half, axis=1, keepdims=True)
        spec = np.clip(np.einsum("pi,pi->p", normal, half), 0, None) ** scene.shininess
        shade = scene.ambient + (1 - scene.ambient) * lam
        colour[hit] = scene.colours[idx] * shade[:, None] + scene.specular * spec[:, None]
    miss = ~hit
    if np.any(miss):
        p = dirs[miss] * (scene.z_wall / dirs[miss, 2])[:, None]
        lit = scene.ambient + (1 - scene.ambient) * max(0.0, -scene.light[2])
        shade = np.full(len(p), lit)
        if scene.shadows:
            ts = _sphere_hits(p, np.broadcast_to(scene.light, p.shape), scene.centres, scene.radii)
            dark = np.isfinite(ts).any(axis=0)
            shade = np.where(dark, scene.ambient, lit)
            ident[miss] = n_s + dark
        colour[miss] = _wall(scene, p[:, 0], p[:, 1]) * shade[:, None]
    for j, (x0, y0, x1, y1, width) in enumerate(scene.bars):
        d = np.array([x1 - x0, y1 - y0]) / np.hypot(x1 - x0, y1 - y0)
        along = (px - x0) * d[0] + (py - y0) * d[1]
        across = (-(px - x0) * d[1] + (py - y0) * d[0]) / (width / 2)
        on = (along >= 0) & (along <= np.hypot(x1 - x0, y1 - y0)) & (np.abs(across) <= 1)
        # A round bar: brighter along its middle.
        shade = 0.7 + 0.6 * np.sqrt(np.clip(1 - across[on] ** 2, 0, 1))
        colour[on] = scene.bar_colour[None] * shade[:, None]
        ident[on] = n_s + 2 + j
    return np.clip(colour, 0, 1), ident


def _canvas(scene, x0, y0, width, height, ss):
    """Undistorted pixels `x0 … x0 + width − 1` × `y0 …`, anti-aliased where surfaces meet.

    Returns `(fine, coarse)`: `fine` `(height·ss, width·ss, 3)` float32 (each pixel's sub-pixel
    samples, or its centre colour repeated where one surface covers its neighbourhood) if
    `ss > 1` and a remap follows, else None; `coarse` `(height, width, 3)` the box-filtered
    pixels.
    """
    gy, gx = np.mgrid[0:height, 0:width]
    colour, ident = _trace(scene, (gx + x0).ravel().astype(float), (gy + y0).ravel().astype(float))
    colour = colour.reshape(height, width, 3)
    ident = ident.reshape(height, width).astype(np.float32)
    kernel = np.ones((3, 3), np.uint8)
    mixed = cv2.dilate(ident, kernel) != cv2.erode(ident, kernel)
    mixed = cv2.dilate(mixed.astype(np.uint8), kernel) > 0
    rows, cols = np.nonzero(mixed)
    offsets = (np.arange(ss) + 0.5) / ss - 0.5
    sub = None
    if ss > 1 and len(rows):
        sx = (cols[:, None, None] + x0 + offsets[None, None, :]) + 0 * offsets[None, :, None]
        sy = (rows[:, None, None] + y0 + offsets[None, :, None]) + 0 * offsets[None, None, :]
        sub, _ = _trace(scene, sx.ravel(), sy.ravel())
        sub = sub.reshape(len(rows), ss, ss, 3)  # (pixel, sub-row, sub-col, rgb)
        colour[rows, cols] = sub.mean(axis=(1, 2))
    return colour, (rows, cols, sub)


def _fine(coarse, patches, ss):
    """The `ss`-times supersampled canvas: centre colours repeated, sub-pixel samples where
    traced."""
    h, w = coarse.shape[:2]
    fine = np.repeat(np.repeat(coarse.astype(np.float32), ss, axis=0), ss, axis=1)
    rows, cols, sub = patches
    if sub is not None:
        view = fine.reshape(h, ss, w, ss, 3)
        view[rows, :, cols, :] = sub.astype(np.float32)
    return fine


def _undistort_pixels(K, dist, xs, ys, steps=10):
    """Undistorted pixels of the distorted pixel grid `xs × ys`: `(x, y, ok)`, each
    `(len(ys), len(xs))`. The same Newton iteration as `jaxcal._distortion.undistort` on the
    scale `t` (the undistorted point is `t x_d`), in NumPy for tens of millions of points."""
    fx, s, u0, fy, v0 = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    yn = ((ys - v0) / fy)[:, None]
    xn = (xs[None, :] - u0 - s * yn) / fx
    r2 = xn * xn + yn * yn
    t = np.ones_like(r2)
    for _ in range(steps):
        u = t * t * r2
        g = t * (1 + dist[0] * u + dist[1] * u * u) - 1
        slope = 1 + 3 * dist[0] * u + 5 * dist[1] * u * u
        t = t - g / np.where(slope > 0, slope, 1.0)
    ok = (slope > 0) & (np.abs(g) < 1e-9) & (t > 0)
    xu, yu = xn * t, yn * t
    return fx * xu + s * yu + u0, fy * yu + v0, ok


def render(
    K,
    centres,
    radii=1.0,
    image_size=(640, 480),
    *,
    dist=None,
    seed=0,
    colours=None,
    light=(-0.5, -0.7, -0.5),
    ambient=0.3,
    specular=0.5,
    shininess=40.0,
    wall_depth=None,
    wall_colour=(0.6, 0.33, 0.25),
    shadows=True,
    bars=(),
    bar_colour=(0.12, 0.12, 0.14),
    noise=1.0,
    supersample=8,
    gray=False,
):
    """Render spheres in front of a textured wall, with the exact sphere-image conics.

    **Arguments:**

    - `K`: `(3, 3)` intrinsics, pixels.
    - `centres`: `(S, 3)` sphere centres in the camera frame (z > radius).
    - `radii`: `(S,)` or a scalar, same units as `centres`.
    - `image_size`: `(width, height)` in pixels.
    - `dist`: `(k1, k2)` OpenCV radial distortion, or None for none.
    - `seed`: seed of the texture, the default sphere colours and the pixel noise; the image is
      a deterministic function of the arguments.
    - `colours`: `(S, 3)` RGB albedo in [0, 1] per sphere, or None (random light greys).
    - `light`: direction towards a distant light, camera frame (default: upper left, in front).
      Shading: `albedo (ambient + (1 − ambient) max(0, n·l)) + specular (n·h)^shininess`.
    - `wall_depth`: z of the wall plane (default 1.5 × the farthest centre's z, which must be
      beyond every sphere); `wall_colour` its mean brick colour.
    - `shadows`: cast the spheres' shadows from the light onto the wall.
    - `bars`: foreground bars in front of everything, each `(x0, y0, x1, y1, width)` in
      undistorted pixels (the bar's centre segment and its full width), shaded like a rod.
    - `bar_colour`: their RGB colour.
    - `noise`: standard deviation of Gaussian pixel noise, in grey levels of 255.
    - `supersample`: rays per pixel along each axis where surfaces meet (anti-aliasing), ≥ 1.
    - `gray`: return an `(H, W)` luminance image (0.299 R + 0.587 G + 0.114 B).

    **Returns:**

    `(image, conics)`: `image` uint8 `(H, W, 3)` in RGB channel order (reverse it for
    `cv2.imwrite`), or `(H, W)` if `gray`; `conics` `(S, 3, 3)` float64, the exact sphere-image
    conics without distortion (`jaxcal.sphere_conic`: normalised, pixels).
    """
    from ..geometry.sphere import sphere_conic

    K = np.asarray(K, float)
    centres = np.atleast_2d(np.asarray(centres, float))
    n_spheres = centres.shape[0]
    radii = np.broadcast_to(np.asarray(radii, float), (n_spheres,)).copy()
    width, height = (int(v) for v in image_size)
    ss = int(supersample)
    if K.shape != (3, 3) or centres.ndim != 2 or centres.shape[1] != 3:
        raise ValueError(f"render: K must be (3, 3) and centres (S, 3), got {K.shape}, "
                         f"{centres.shape}")  # fmt: skip
    if ss < 1 or width < 1 or height < 1:
        raise ValueError("render: supersample and the image size must be ≥ 1")
    if np.any(centres[:, 2] <= radii):
        raise ValueError("render: every sphere must lie in front of the camera (z > radius)")
    rng = np.random.default_rng(seed)
    if colours is None:
        grey = np.clip(0.75 + 0.08 * rng.standard_normal(n_spheres), 0.5, 0.95)
        colours = grey[:, None] * np.array([[1.0, 0.98, 0.93]])
    colours = np.broadcast_to(np.asarray(colours, float), (n_spheres, 3))
    z_wall = 1.5 * centres[:, 2].max() if wall_depth is None else float(wall_depth)
    if np.any(centres[:, 2] + radii >= z_wall):
        raise ValueError("render: the wall must lie behind every sphere")
    scene = _Scene(K, centres, radii, colours, np.asarray(light, float), ambient, specular,
                   shininess, z_wall, wall_colour, shadows, bars, bar_colour, rng)  # fmt: skip

    if dist is None or not np.any(np.asarray(dist, float) != 0):
        img, _ = _canvas(scene, 0, 0, width, height, ss)
    else:
        # Undistorted pixels of the distorted image's sub-pixel grid, then the undistorted
        # canvas that covers them, remapped and box-filtered (at most 4 × 4 samples a pixel
        # here: the remap's bilinear blur of 1/4 px is symmetric, so edges stay unbiased).
        ss = min(ss, 4)
        offsets = (np.arange(ss) + 0.5) / ss - 0.5
        fx = (np.arange(width)[:, None] + offsets[None]).ravel()
        fy = (np.arange(height)[:, None] + offsets[None]).ravel()
        pix_x, pix_y, ok = _undistort_pixels(K, np.asarray(dist, float), fx, fy)
        lo = np.floor([pix_x[ok].min(), pix_y[ok].min()]) - 2
        hi = np.ceil([pix_x[ok].max(), pix_y[ok].max()]) + 2
        cw, ch = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
        coarse, patches = _canvas(scene, lo[0], lo[1], cw, ch, ss)
        fine = _fine(coarse, patches, ss)
        # Canvas sample (i, j) of pixel (r, c) sits at pixel c + offsets[j]: fine index c·ss + j.
        map_x = np.where(ok, (pix_x - lo[0] + 0.5) * ss - 0.5, -10).astype(np.float32)
        map_y = np.where(ok, (pix_y - lo[1] + 0.5) * ss - 0.5, -10).astype(np.float32)
        warped = cv2.remap(fine, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        img = warped.reshape(height, ss, width, ss, 3).mean(axis=(1, 3))
    if gray:
        img = img @ np.array([0.299, 0.587, 0.114])
    img = img * 255 + noise * rng.standard_normal(img.shape)
    image = np.clip(np.round(img), 0, 255).astype(np.uint8)
    conics = np.stack(
        [np.asarray(sphere_conic(c, r, K)) for c, r in zip(centres, radii, strict=True)]
    )
    return image, conics
