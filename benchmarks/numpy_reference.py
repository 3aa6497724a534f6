"""Plain-NumPy reference implementation of the linear sphere calibration.

A deliberately simple, per-rig implementation of the ICP and OVP methods of Yang, Zhao and
Wang (IEEE Access 8, 2020), with the corrections of DESIGN.md. It uses general LAPACK routines
(``np.linalg.eig``, ``eigvals``, ``svd``) where the JAX implementation uses closed forms, so
it serves as an independent oracle for cross-checks and as the baseline of the benchmarks.

Run ``python benchmarks/numpy_reference.py`` for a self-check on synthetic rigs.
"""

from __future__ import annotations

import time

import numpy as np

_C1_INV = np.linalg.inv(np.array([[0.0, 0.0, 2.0], [0.0, -1.0, 0.0], [2.0, 0.0, 0.0]]))


def _hartley(points: np.ndarray, rms: bool = False) -> np.ndarray:
    """(N, 2) points -> (3, 3) similarity T: centroid to the origin, mean (or RMS) distance
    sqrt(2)."""
    centroid = points.mean(axis=0)
    dist = np.linalg.norm(points - centroid, axis=1)
    scale = np.sqrt(2.0) / (np.sqrt(np.mean(dist**2)) if rms else np.mean(dist))
    return np.array(
        [
            [scale, 0.0, -scale * centroid[0]],
            [0.0, scale, -scale * centroid[1]],
            [0.0, 0.0, 1.0],
        ]
    )


def _normalise_conic(conic: np.ndarray) -> np.ndarray:
    """Scale an ellipse's conic to Frobenius norm 1, positive at (hence inside) the ellipse."""
    centre = np.append(-np.linalg.solve(conic[:2, :2], conic[:2, 2]), 1.0)
    sign = np.sign(centre @ conic @ centre)
    return sign * conic / np.linalg.norm(conic)


def fit_conic(points: np.ndarray) -> np.ndarray:
    """(N, 2) pixel points -> (3, 3) symmetric conic C with x^T C x = 0, Frobenius norm 1,
    positive inside the ellipse. Fitzgibbon direct ellipse fit (Halir-Flusser), after Hartley
    normalisation (centroid to 0, mean distance sqrt(2)), mapped back. Exact on noise-free
    points: the reduced scatter matrix M is then singular, and the wanted eigenvector of
    inv(C1) @ M (eigenvalue 0) is still the only one with 4ac - b^2 > 0.

    Raises ValueError with fewer than 5 points or when no ellipse is found.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 5:
        raise ValueError(f"fit_conic needs at least 5 points of shape (N, 2), got {points.shape}")
    T = _hartley(points)
    x = points[:, 0] * T[0, 0] + T[0, 2]
    y = points[:, 1] * T[1, 1] + T[1, 2]
    D1 = np.column_stack([x * x, x * y, y * y])
    D2 = np.column_stack([x, y, np.ones_like(x)])
    S1, S2, S3 = D1.T @ D1, D1.T @ D2, D2.T @ D2
    linear_part = -np.linalg.solve(S3, S2.T)  # (d, e, f) = linear_part @ (a, b, c)
    M = S1 + S2 @ linear_part
    eigenvalues, eigenvectors = np.linalg.eig(_C1_INV @ M)
    eigenvectors = eigenvectors.real
    ellipticity = 4.0 * eigenvectors[0] * eigenvectors[2] - eigenvectors[1] ** 2
    ellipticity[eigenvalues.imag != 0.0] = -np.inf
    best = np.argmax(ellipticity)
    if not ellipticity[best] > 0.0:
        raise ValueError("fit_conic: the points do not determine an ellipse")
    a, b, c = eigenvectors[:, best]
    d, e, f = linear_part @ eigenvectors[:, best]
    conic_normalised = np.array([[a, b / 2, d / 2], [b / 2, c, e / 2], [d / 2, e / 2, f]])
    return _normalise_conic(T.T @ conic_normalised @ T)


def _vanishing_point(conic_a: np.ndarray, conic_b: np.ndarray) -> np.ndarray | None:
    """Vanishing point of two sphere images: the vertex of the real line pair in their pencil.

    The roots of det(C_a - lam C_b) = 0 are the eigenvalues of inv(C_b) @ C_a. Among the real
    roots, the wanted one is the only one whose member C_a - lam C_b is a pair of real lines
    (its two non-negligible eigenvalues have opposite signs); its null vector is the vanishing
    point (unit norm). Returns None when no root or more than one root qualifies (ellipses that
    cross at four points).
    """
    roots = np.linalg.eigvals(np.linalg.solve(conic_b, conic_a))
    real_pairs = []
    for root in roots:
        if abs(root.imag) > 1e-9 * abs(root):
            continue
        member = conic_a - root.real * conic_b
        eigenvalues = np.linalg.eigvalsh(member)
        eigenvalues = eigenvalues[np.argsort(np.abs(eigenvalues))]
        if eigenvalues[1] * eigenvalues[2] < 0.0:
            real_pairs.append(member)
    if len(real_pairs) != 1:
        return None
    return np.linalg.svd(real_pairs[0])[2][-1]


def _points_on_line(line: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two orthonormal points spanning the line l (homogeneous): the null space of l^T."""
    basis = np.linalg.svd(line[None, :])[2]
    return basis[1], basis[2]


def _conjugate_point(conic: np.ndarray, line: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Conjugate of a point of l with respect to C: its polar C v meets l at (C v) x l."""
    return np.cross(conic @ point, line)


def _planes_all(conics: dict) -> list:
    """Support planes of every sphere image: (conic, vanishing line, two points on the line).

    The line is the best line through all vanishing points v_ab, b != a (last right singular
    vector of the stacked unit v_ab); a sphere image with fewer than 2 is left out. The points
    are u (unit, on the line) and u + normalise(u~), u~ its conjugate, for the OVP rows.
    """
    keys = list(conics)
    vanishing = {a: [] for a in keys}
    for i, a in enumerate(keys):
        for b in keys[i + 1 :]:
            point = _vanishing_point(conics[a], conics[b])
            if point is not None:
                vanishing[a].append(point)
                vanishing[b].append(point)
    planes = []
    for a in keys:
        if len(vanishing[a]) < 2:
            continue
        line = np.linalg.svd(np.array(vanishing[a]))[2][-1]
        u = _points_on_line(line)[0]
        u_conjugate = _conjugate_point(conics[a], line, u)
        planes.append((conics[a], line, (u, u + u_conjugate / np.linalg.norm(u_conjugate))))
    return planes


def _planes_first(conics: dict, n_views: int) -> list:
    """The paper's choice: per view, only sphere image 0, with l = v_01 x v_02 of that view.

    Returns (conic, vanishing line, (v_01, v_02)); a view without sphere images 0, 1, 2 or
    whose pairs (0, 1), (0, 2) give no vanishing point is left out.
    """
    planes = []
    for view in range(n_views):
        if not all((view, s) in conics for s in range(3)):
            continue
        c0 = conics[(view, 0)]
        v01 = _vanishing_point(c0, conics[(view, 1)])
        v02 = _vanishing_point(c0, conics[(view, 2)])
        if v01 is None or v02 is None:
            continue
        planes.append((c0, np.cross(v01, v02), (v01, v02)))
    return planes


def _omega_row(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Coefficients of x^T omega y = 0 in w = [w11, w12, w22, w13, w23, w33] (not normalised)."""
    return np.array(
        [
            x[0] * y[0],
            x[0] * y[1] + x[1] * y[0],
            x[1] * y[1],
            x[0] * y[2] + x[2] * y[0],
            x[1] * y[2] + x[2] * y[1],
            x[2] * y[2],
        ]
    )


def _icp_rows(conic: np.ndarray, line: np.ndarray) -> list:
    """ICP: I = l ∩ C (complex); real and imaginary parts of I^T omega I = 0.

    With I = u + t w on the line, (w^T C w) t^2 + 2 (u^T C w) t + u^T C u = 0. A line that
    meets the ellipse in real points (possible only under heavy noise) gives no rows.
    """
    u, w = _points_on_line(line)
    qa, qb, qc = w @ conic @ w, 2.0 * (u @ conic @ w), u @ conic @ u
    discriminant = qb * qb - 4.0 * qa * qc
    if discriminant >= 0.0:
        return []
    t = (-qb + 1j * np.sqrt(-discriminant)) / (2.0 * qa)
    row = _omega_row(u + t * w, u + t * w)
    # Real and imaginary parts together have unit norm: invariant to the complex scale of I.
    row = row / np.sqrt(np.sum(np.abs(row) ** 2))
    return [row.real, row.imag]


def _ovp_rows(conic: np.ndarray, line: np.ndarray, points: tuple) -> list:
    """OVP: for each point v on l and its conjugate v~ = (C v) x l, v^T omega v~ = 0."""
    return [_omega_row(v, _conjugate_point(conic, line, v)) for v in points]


def calibrate_numpy(
    points: np.ndarray,
    mask: np.ndarray | None = None,
    method: str = "icp",
    planes: str = "all",
) -> np.ndarray:
    """points (V, S, N, 2) float64 pixels of V views x S sphere images x N contour samples;
    mask (V, S, N) bool or None (points with mask False ignored; a sphere image whose mask is
    all False is absent). method "icp" or "ovp"; planes "all" (every sphere image's support
    plane, its line fitted through all its vanishing points, pairs across views included) or
    "first" (the paper: sphere image 0 of each view, l = v_01 x v_02 of that view).
    Returns K (3, 3) upper triangular with K[2,2] = 1.

    Raises ValueError when the constraints are too few or omega is not positive definite.
    """
    if method not in ("icp", "ovp"):
        raise ValueError(f"method must be 'icp' or 'ovp', got {method!r}")
    if planes not in ("all", "first"):
        raise ValueError(f"planes must be 'all' or 'first', got {planes!r}")
    points = np.asarray(points, dtype=np.float64)
    n_views, n_spheres = points.shape[:2]
    mask = np.ones(points.shape[:3], dtype=bool) if mask is None else np.asarray(mask, bool)

    # One Hartley frame for the whole rig: x_n = T x, so C_n = T^-T C T^-1.
    T = _hartley(points[mask], rms=True)
    T_inv = np.linalg.inv(T)
    conics = {}
    for view in range(n_views):
        for sphere in range(n_spheres):
            valid = mask[view, sphere]
            if valid.any():
                conic = fit_conic(points[view, sphere][valid])
                conics[(view, sphere)] = _normalise_conic(T_inv.T @ conic @ T_inv)

    support_planes = _planes_all(conics) if planes == "all" else _planes_first(conics, n_views)
    rows = []
    for conic, line, line_points in support_planes:
        if method == "icp":
            rows.extend(_icp_rows(conic, line))
        else:
            rows.extend(_ovp_rows(conic, line, line_points))
    if len(rows) < 5:
        raise ValueError(f"calibrate_numpy: {len(rows)} constraints on omega, at least 5 needed")
    A = np.array(rows)
    if method == "ovp":
        A /= np.linalg.norm(A, axis=1, keepdims=True)

    w11, w12, w22, w13, w23, w33 = np.linalg.svd(A)[2][-1]
    omega = np.array([[w11, w12, w13], [w12, w22, w23], [w13, w23, w33]])
    if np.trace(omega) < 0.0:
        omega = -omega
    if np.linalg.eigvalsh(omega)[0] <= 0.0:
        raise ValueError("calibrate_numpy: the estimated omega is not positive definite")
    K_normalised = np.linalg.inv(np.linalg.cholesky(omega)).T
    K_normalised /= K_normalised[2, 2]
    K = T_inv @ K_normalised
    return K / K[2, 2]


# ----------------------------------------------------------------------------------------------
# Self-check on synthetic rigs
# ----------------------------------------------------------------------------------------------

K_TRUE = np.array([[680.0, 0.7, 320.0], [0.0, 650.0, 240.0], [0.0, 0.0, 1.0]])
WIDTH, HEIGHT = 640, 480


def _sphere_conic(K: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Image conic of the unit sphere at `centre`: K^-T (q q^T - (q^T q - 1) I) K^-1."""
    K_inv = np.linalg.inv(K)
    cone = np.outer(centre, centre) - (centre @ centre - 1.0) * np.eye(3)
    return K_inv.T @ cone @ K_inv


def _contour(K: np.ndarray, centre: np.ndarray, n_points: int) -> np.ndarray:
    """(n_points, 2) projections of the occluding-contour circle of the unit sphere at `centre`.

    The circle lies in the plane perpendicular to X at distance (|X|^2 - 1) / |X| from the
    camera centre, with radius sqrt(|X|^2 - 1) / |X|.
    """
    norm = np.linalg.norm(centre)
    axis = centre / norm
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    theta = np.linspace(0.0, 2.0 * np.pi, n_points, endpoint=False)
    radius = np.sqrt(norm**2 - 1.0) / norm
    circle = (norm**2 - 1.0) / norm * axis + radius * (
        np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2
    )
    image = circle @ K.T
    return image[:, :2] / image[:, 2:]


def _random_sphere(rng: np.random.Generator, K: np.ndarray, n_points: int) -> tuple:
    """A unit sphere whose image has mean radius 40-90 px and lies inside the image."""
    focal = 0.5 * (K[0, 0] + K[1, 1])
    while True:
        pixel = np.array([rng.uniform(0, WIDTH - 1), rng.uniform(0, HEIGHT - 1), 1.0])
        ray = np.linalg.solve(K, pixel)
        distance = np.sqrt(1.0 + (focal / rng.uniform(40.0, 90.0)) ** 2)
        centre = distance * ray / np.linalg.norm(ray)
        contour = _contour(K, centre, n_points)
        radius = np.mean(np.linalg.norm(contour - contour.mean(axis=0), axis=1))
        inside = np.all((contour >= 0) & (contour <= [WIDTH - 1, HEIGHT - 1]))
        if inside and 40.0 <= radius <= 90.0:
            return centre, contour


def _apart(K: np.ndarray, sphere_a: tuple, sphere_b: tuple, margin: float = 2.0) -> bool:
    """True when two sphere images neither overlap nor come within `margin` pixels."""
    for (centre, _), (_, contour) in ((sphere_a, sphere_b), (sphere_b, sphere_a)):
        homogeneous = np.column_stack([contour, np.ones(len(contour))])
        if np.any(np.einsum("ni,ij,nj->n", homogeneous, _sphere_conic(K, centre), homogeneous) > 0):
            return False
    gaps = np.linalg.norm(sphere_a[1][:, None] - sphere_b[1][None], axis=-1)
    return gaps.min() > margin


def make_rig(
    rng: np.random.Generator,
    K: np.ndarray = K_TRUE,
    n_views: int = 3,
    n_spheres: int = 3,
    n_points: int = 200,
) -> np.ndarray:
    """(n_views, n_spheres, n_points, 2) noise-free contour samples of a random synthetic rig."""
    views = []
    for _ in range(n_views):
        spheres = []
        while len(spheres) < n_spheres:
            candidate = _random_sphere(rng, K, n_points)
            if all(_apart(K, candidate, other) for other in spheres):
                spheres.append(candidate)
        views.append([contour for _, contour in spheres])
    return np.array(views)


def _relative_error(K: np.ndarray) -> float:
    """Max relative error of the five free entries of K against K_TRUE."""
    free = ([0, 0, 0, 1, 1], [0, 1, 2, 1, 2])  # fx, s, u0, fy, v0
    return float(np.max(np.abs(K[free] - K_TRUE[free]) / np.abs(K_TRUE[free])))


def _self_check() -> None:
    """Exactness on noise-free rigs, accuracy under 0.5 px noise, and speed."""
    rng = np.random.default_rng(0)
    variants = [(m, p) for m in ("icp", "ovp") for p in ("all", "first")]

    clean_rigs = [make_rig(rng) for _ in range(20)]
    print("noise-free, 20 rigs of 3 views x 3 spheres x 200 points: max relative error of K")
    for method, planes in variants:
        errors = [
            _relative_error(calibrate_numpy(rig, method=method, planes=planes))
            for rig in clean_rigs
        ]
        print(f"  {method}/{planes:5s}  {max(errors):.2e}")

    sigma, n_rigs = 0.5, 100
    noisy_rigs = [make_rig(rng) for _ in range(n_rigs)]
    noisy_rigs = [rig + sigma * rng.standard_normal(rig.shape) for rig in noisy_rigs]
    print(f"sigma = {sigma} px, {n_rigs} rigs: median |fx error| (px), failed rigs")
    for method, planes in variants:
        fx_errors = []
        for rig in noisy_rigs:
            try:
                K = calibrate_numpy(rig, method=method, planes=planes)
            except ValueError:
                continue
            fx_errors.append(abs(K[0, 0] - K_TRUE[0, 0]))
        failures = n_rigs - len(fx_errors)
        print(f"  {method}/{planes:5s}  {np.median(fx_errors):7.2f}   {failures}")

    print("speed, 3 x 3 x 200 rigs, one at a time")
    for method, planes in variants:
        start = time.perf_counter()
        for rig in noisy_rigs:
            try:
                calibrate_numpy(rig, method=method, planes=planes)
            except ValueError:
                pass
        rate = len(noisy_rigs) / (time.perf_counter() - start)
        print(f"  {method}/{planes:5s}  {rate:7.0f} rigs/s")


if __name__ == "__main__":
    _self_check()
