"""Shared test helpers: independent synthetic data (OpenCV projection) and tolerances."""

import cv2
import numpy as np

# Tolerances keyed by dtype, as in kornia.
RTOL = {np.float32: 1e-3, np.float64: 1e-9}

PAPER_K = np.array([[680.0, 0.7, 320.0], [0.0, 650.0, 240.0], [0.0, 0.0, 1.0]])


def random_K(rng: np.random.Generator, width=640, height=480) -> np.ndarray:
    """A random camera with skew, aspect ratio and an off-centre principal point."""
    fx = rng.uniform(500, 1200)
    fy = fx / rng.uniform(0.8, 1.25)
    return np.array(
        [
            [fx, rng.uniform(-3, 3), width / 2 + rng.uniform(-0.1, 0.1) * width],
            [0.0, fy, height / 2 + rng.uniform(-0.1, 0.1) * height],
            [0.0, 0.0, 1.0],
        ]
    )


def contour_circle(centre: np.ndarray, radius: float, n: int, phase: float = 0.0) -> np.ndarray:
    """(n, 3) points of the occluding contour of a sphere seen from the origin (camera frame)."""
    d = np.linalg.norm(centre)
    axis = centre / d
    c = axis * (d**2 - radius**2) / d
    rho = radius * np.sqrt(d**2 - radius**2) / d
    e1 = np.cross(axis, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    t = phase + 2 * np.pi * np.arange(n) / n
    return c + rho * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)


def project_cv(points: np.ndarray, K: np.ndarray, dist=(0.0, 0.0)) -> np.ndarray:
    """Pixels of camera-frame points by cv2.projectPoints (identity pose).

    OpenCV's camera model has no skew: project with K's skew removed, then add the skew term
    `s · y_d` from the distorted normalised y, which OpenCV gives back through fy and v0.
    """
    coeffs = np.array([dist[0], dist[1], 0.0, 0.0, 0.0])
    K0 = K.copy()
    K0[0, 1] = 0.0
    pix, _ = cv2.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K0, coeffs)
    pix = pix.reshape(-1, 2)
    pix[:, 0] += K[0, 1] * (pix[:, 1] - K[1, 2]) / K[1, 1]
    return pix


def sphere_image_disc(centre, radius, K):
    """Centre and a generous radius (pixels) of a sphere's image, for layout checks."""
    pts = project_cv(contour_circle(centre, radius, 64), K)
    mid = pts.mean(axis=0)
    return mid, np.max(np.linalg.norm(pts - mid, axis=1))


def random_layout(rng, K, n_views, n_spheres, radius=1.0, width=640, height=480,
                  image_radius=(40, 90), gap=5.0):
    """(V, S, 3) sphere centres, every image inside the image and images of a view apart."""
    k_inv = np.linalg.inv(K)
    centres = np.zeros((n_views, n_spheres, 3))
    for v in range(n_views):
        discs = []
        s = 0
        while s < n_spheres:
            uv = rng.uniform([0, 0], [width, height])
            rho = rng.uniform(*image_radius)
            depth = np.sqrt(K[0, 0] * K[1, 1]) * radius / rho
            centre = depth * (k_inv @ np.array([uv[0], uv[1], 1.0]))
            mid, a = sphere_image_disc(centre, radius, K)
            inside = (mid - a > 5).all() and mid[0] + a < width - 6 and mid[1] + a < height - 6
            apart = all(np.linalg.norm(mid - m) > a + b + gap for m, b in discs)
            if inside and apart:
                discs.append((mid, a))
                centres[v, s] = centre
                s += 1
    return centres


def rig_points(rng, K, centres, n_points=200, radius=1.0, noise=0.0, dist=(0.0, 0.0)):
    """(V, S, N, 2) contour samples projected by OpenCV, with Gaussian pixel noise."""
    V, S = centres.shape[:2]
    out = np.zeros((V, S, n_points, 2))
    for v in range(V):
        for s in range(S):
            circle = contour_circle(centres[v, s], radius, n_points, rng.uniform(0, 2 * np.pi))
            out[v, s] = project_cv(circle, K, dist)
    return out + noise * rng.normal(size=out.shape)
