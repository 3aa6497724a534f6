"""Synthetic photo sets with a known camera, for `jaxcal demo` and the command-line tests.

Frames and units: camera frame x right, y down, z forward; sphere centres in radius units;
pixels as OpenCV.
"""

from pathlib import Path

import numpy as np

from .placement import fits

DEMO_K = np.array([[620.0, 0.0, 326.0], [0.0, 612.0, 236.0], [0.0, 0.0, 1.0]])
"""The demo's true intrinsics (pixels), for 640 × 480 images."""


def _outline(K, centre, radius=1.0, n=48):
    """Pixels of a sphere's silhouette without distortion: the projected circle of tangency."""
    d = np.linalg.norm(centre)
    axis = centre / d
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = centre * (1 - radius**2 / d**2) + radius * np.sqrt(d**2 - radius**2) / d * (
        np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2
    )
    uvw = ring @ K.T
    return uvw[:, :2] / uvw[:, 2:]


def sphere_layout(
    K,
    n_views=4,
    n_spheres=3,
    image_size=(640, 480),
    *,
    seed=0,
    image_radius=(40.0, 75.0),
    margin=10.0,
    gap=15.0,
    dist=None,
):
    """Random centres of unit spheres whose images lie inside the image and apart (`fits`
    on the bounding boxes of their outlines, distorted when `dist` is given).

    **Arguments:**

    - `K`: `(3, 3)` intrinsics, pixels; `image_size`: `(width, height)`, pixels.
    - `image_radius`: range of the sphere images' radii, pixels.
    - `margin`, `gap`: least distance of every outline to the image border and to the other
      outlines' bounding boxes, pixels.
    - `dist`: `(k1, k2)`, for the check of the distorted outlines against the border.

    **Returns:** `(V, S, 3)` centres in each view's camera frame, radius units.
    """
    K = np.asarray(K, float)
    rng = np.random.default_rng(seed)
    w, h = image_size
    k_inv = np.linalg.inv(K)
    centres = np.zeros((n_views, n_spheres, 3))
    for v in range(n_views):
        boxes = []
        for s in range(n_spheres):
            for _ in range(10_000):
                rho = rng.uniform(*image_radius)
                uv = rng.uniform([0, 0], [w - 1, h - 1])
                ray = k_inv @ np.append(uv, 1.0)
                depth = np.sqrt(K[0, 0] * K[1, 1]) / rho  # z of the centre, radius 1
                centre = depth * ray
                pts = _outline(K, centre)
                if dist is not None and np.any(np.asarray(dist) != 0):
                    k1, k2 = np.asarray(dist, float)
                    x = pts @ k_inv[:2, :2].T + k_inv[:2, 2]
                    r2 = np.sum(x**2, axis=-1, keepdims=True)
                    pts = (x * (1 + k1 * r2 + k2 * r2 * r2)) @ K[:2, :2].T + K[:2, 2]
                lo, hi = pts.min(axis=0), pts.max(axis=0)
                taken = (
                    np.array([b[0] for b in boxes]).reshape(-1, 1, 2),
                    np.array([b[1] for b in boxes]).reshape(-1, 1, 2),
                )
                box = (lo[None], hi[None])
                if fits(box, taken, np.ones(len(boxes), bool), image_size, margin, gap, "box"):
                    boxes.append((lo, hi))
                    centres[v, s] = centre
                    break
            else:
                raise ValueError(
                    f"could not place {n_spheres} sphere images of radius "
                    f"{image_radius[0]:g}-{image_radius[1]:g} px apart in a {w} x {h} image; "
                    "use fewer spheres"
                )
    return centres


def render_set(K, centres, image_size=(640, 480), *, dist=None, seed=0, supersample=4):
    """Render one photo per view (`jaxcal.synth.render`: shaded spheres, brick wall, shadows).

    **Returns:** `(images, conics)`: `V` uint8 `(H, W, 3)` images in BGR order (for
    `cv2.imwrite`), and `(V, S, 3, 3)` exact sphere-image conics without distortion.
    """
    from .render import render

    images, conics = [], []
    for v, view in enumerate(np.asarray(centres, float)):
        image, c = render(
            K, view, 1.0, image_size, dist=dist, seed=seed + v, supersample=supersample
        )
        images.append(np.ascontiguousarray(image[..., ::-1]))
        conics.append(c)
    return images, np.stack(conics)


def write_set(directory, images, prefix="view") -> list[Path]:
    """Write BGR images as `<prefix>_<v>.png` into `directory` (created); returns the paths."""
    import cv2

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for v, image in enumerate(images):
        path = directory / f"{prefix}_{v}.png"
        if not cv2.imwrite(str(path), image):
            raise OSError(f"{path}: could not write the image")
        paths.append(path)
    return paths
