"""Refinement to the statistical limit: K, k1, k2 and sphere centres by Levenberg–Marquardt.

The residual is in pixels: the Sampson distance of every contour point to the sphere image
predicted by the camera (K, k1, k2) and the sphere's centre `q` (radius units), measured in the
observed (distorted) image. The cone-angle residual × f of the paper is biased (DESIGN).

Structure (DESIGN, "Refinement"): every sphere's residuals depend only on the camera (at most 7
parameters) and its own three, so `JᵀJ` is arrow-shaped. `optimistix.LevenbergMarquardt` solves
each step through that structure (`jaxcal._arrow.ArrowCholesky`: Schur complement on the camera,
3 × 3 blocks per sphere), and the inverse Schur complement is the covariance of the camera
parameters with every sphere free.

Without distortion, each sphere image's contour is first reduced to its geometric ellipse fit
and that fit's information matrix (`jaxcal._ellipse`): 5 whitened residuals per sphere image
instead of one per point, as efficient as the full problem (DESIGN). With distortion the
residuals are per point.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Bool, Float

from .._parameters import PARAMETER_NAMES
from ..geometry.algebra import (
    cholesky_solve_unrolled,
    forward_substitution,
    safe_div,
    safe_norm,
    safe_sqrt,
)
from ..geometry.distortion import distortion_jacobian, to_pixels, undistort
from ..geometry.ellipse import (
    EllipseFit,
    ellipse_from_matrix,
    fit_conic,
    fit_ellipse_from_direct,
    fit_ellipse_geometric,
    fit_frame_inverse,
    sampson_residuals,
)
from ..geometry.sphere import cone_from_conic, cone_matrix, inverse_intrinsics
from .outline import outline_covariance, outline_modes
from .solver import MIN_FINAL_STEP_SIZE, ArrowCholesky, LevenbergMarquardt, coloured_jacobian

UNDETERMINED_RELATIVE_STD = 0.05
"""A focal length whose relative standard deviation exceeds this is reported UNDETERMINED."""


class Layout(NamedTuple):
    """Which camera parameters are free. Static (hashable) under `jit`."""

    intrinsics: tuple[str, ...]
    """Free intrinsics among `"f"` (fx = fy), `"fx"`, `"fy"`, `"skew"`, `"u0"`, `"v0"`, and
    `"aspect"` (fx / fy with √(fx fy) fixed; not among `PARAMETER_NAMES`)."""
    distortion: bool
    """Whether k1, k2 are free."""
    per_point: bool = False
    """Residuals per contour point (always with distortion) instead of ellipse statistics."""

    @classmethod
    def make(
        cls,
        constraints,
        principal_point_known: bool,
        K_known: bool,
        distortion: bool,
        per_point: bool = False,
    ):
        per_point = per_point or distortion
        if K_known:
            return cls((), distortion, per_point)
        names = ["f"] if "unit_aspect" in constraints else ["fx", "fy"]
        if not ("zero_skew" in constraints or "unit_aspect" in constraints):
            names.append("skew")
        if not principal_point_known:
            names += ["u0", "v0"]
        return cls(tuple(names), distortion, per_point)

    @property
    def size(self) -> int:
        return len(self.intrinsics) + 2 * self.distortion

    @property
    def estimated(self) -> tuple[str, ...]:
        """The `PARAMETER_NAMES` that are estimated."""
        names = set(self.intrinsics)
        if "f" in names:
            names |= {"fx", "fy"}
        if self.distortion:
            names |= {"k1", "k2"}
        return tuple(n for n in PARAMETER_NAMES if n in names)


def _scale(K0):
    """Pixels per unit of the camera parameters: the geometric mean focal length."""
    return jnp.sqrt(jnp.abs(K0[0, 0] * K0[1, 1]))


def camera_from_params(p, K0, dist0, layout: Layout):
    """K and (k1, k2) from the dimensionless parameter vector `p` around `(K0, dist0)`.

    Intrinsics move in units of the focal length (`fx = fx0 + f p_fx`), so all entries of `p`
    are of similar size and LM's identity damping suits them.
    """
    f = _scale(K0)
    K, i = K0, 0
    for name in layout.intrinsics:
        delta = f * p[i]
        if name == "f":
            K = K.at[0, 0].add(delta).at[1, 1].add(delta)
        elif name == "aspect":  # fx / fy, with √(fx fy) held (the focal profile's free shape)
            K = K.at[0, 0].multiply(jnp.exp(p[i])).at[1, 1].multiply(jnp.exp(-p[i]))
        else:
            index = {"fx": (0, 0), "fy": (1, 1), "skew": (0, 1), "u0": (0, 2), "v0": (1, 2)}[name]
            K = K.at[index].add(delta)
        i += 1
    dist = dist0 + p[i : i + 2] if layout.distortion else dist0
    return K, dist


def named_jacobian(K0, layout: Layout):
    """`∂(estimated PARAMETER_NAMES) / ∂p`, constant: `(len(layout.estimated), layout.size)`."""
    f = _scale(K0)
    rows = []
    for name in layout.estimated:
        row = jnp.zeros(layout.size, K0.dtype)
        if name in ("k1", "k2"):
            row = row.at[len(layout.intrinsics) + (name == "k2")].set(1.0)
        else:
            source = "f" if "f" in layout.intrinsics and name in ("fx", "fy") else name
            row = row.at[layout.intrinsics.index(source)].set(f)
        rows.append(row)
    return jnp.stack(rows) if rows else jnp.zeros((0, layout.size), K0.dtype)


# --- residuals -----------------------------------------------------------------------------


def _normalised(points, K):
    """Pixels to normalised (distorted) image coordinates through an upper-triangular K."""
    y = (points[..., 1] - K[1, 2]) / K[1, 1]
    x = (points[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return jnp.stack([x, y], axis=-1)


class PointGeometry(NamedTuple):
    """What the per-point residual needs that does not depend on the spheres."""

    undistorted: Float[Array, "*b N 2"]
    """Undistorted normalised coordinates of the points."""
    grad_map: Float[Array, "*b N 2 2"]
    """`M` with `∇_pixel = M ∇_undistorted`: `A⁻ᵀ J_D⁻ᵀ` (A = K[:2, :2], J_D = ∂x_d/∂x_u)."""
    converged: Bool[Array, "*b N"]
    """Whether undistortion converged at the point."""


def point_geometry(points, K, dist) -> PointGeometry:
    """Undistort the points and the map from undistorted to pixel gradients."""
    undistorted, converged = undistort(_normalised(points, K), dist)
    jd = distortion_jacobian(undistorted, dist)
    # (J_Dᵀ)⁻¹ for 2 × 2, elementwise.
    det = jd[..., 0, 0] * jd[..., 1, 1] - jd[..., 0, 1] * jd[..., 1, 0]
    jd_inv_t = (
        jnp.stack(
            [
                jnp.stack([jd[..., 1, 1], -jd[..., 1, 0]], axis=-1),
                jnp.stack([-jd[..., 0, 1], jd[..., 0, 0]], axis=-1),
            ],
            axis=-2,
        )
        / det[..., None, None]
    )
    a_inv_t = inverse_intrinsics(K)[:2, :2].T
    return PointGeometry(undistorted, a_inv_t @ jd_inv_t, converged)


def point_residuals(q, geometry: PointGeometry, weight):
    """Sampson distances in pixels of one sphere image's points to the image of sphere `q`.

    `g = x̃ᵀ Q x̃` on undistorted normalised `x̃ = (x_u, 1)`, divided by the norm of its gradient
    with respect to the observed pixel (first-order distance in the observed image).
    """
    Q = cone_matrix(q)
    x, y = geometry.undistorted[:, 0], geometry.undistorted[:, 1]
    qx = Q[0, 0] * x + Q[0, 1] * y + Q[0, 2]
    qy = Q[0, 1] * x + Q[1, 1] * y + Q[1, 2]
    qz = Q[0, 2] * x + Q[1, 2] * y + Q[2, 2]
    g = x * qx + y * qy + qz
    m = geometry.grad_map
    gx = 2 * (m[:, 0, 0] * qx + m[:, 0, 1] * qy)
    gy = 2 * (m[:, 1, 0] * qx + m[:, 1, 1] * qy)
    return weight * safe_div(g, safe_sqrt(gx * gx + gy * gy))


@jax.custom_jvp
def statistics_residuals(q, K, fit: EllipseFit):
    """Whitened difference, in pixels, between the predicted and the fitted ellipse of one
    sphere image: `U (e_pred − e_fit) / scale`, `UᵀU` the fit's information.

    **Arguments:**

    - `q`: `(3,)` the sphere's centre in the camera frame, radius units.
    - `K`: `(3, 3)` upper-triangular intrinsics, pixels.
    - `fit`: the image's `EllipseFit`.

    **Returns:**

    `(5,)` pixels. Its derivative by `q` and `K` is `statistics_jacobian`'s (a `custom_jvp`:
    one small Jacobian per image, then a product with every tangent, which is what `jacfwd`
    of the joint problem's images needs); by `fit`, forward mode of the formula.
    """
    return _statistics_residuals(q, K, fit)


def _statistics_residuals(q, K, fit: EllipseFit):
    k_inv = inverse_intrinsics(K)
    h_inv = fit_frame_inverse(fit)
    conic = h_inv.T @ (k_inv.T @ cone_matrix(q) @ k_inv) @ h_inv
    return fit.sqrt_info @ (ellipse_from_matrix(conic) - fit.ellipse) / fit.scale


_K_ENTRIES = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2))
"""The entries of K that `statistics_residuals` depends on (fx, skew, u0, fy, v0)."""


def statistics_jacobian(
    q: Float[Array, "3"], K: Float[Array, "3 3"], fit: EllipseFit
) -> tuple[Float[Array, "5 3"], Float[Array, "5 5"]]:
    """`∂r/∂q (5, 3)` and `∂r/∂(fx, skew, u0, fy, v0) (5, 5)` of `statistics_residuals`.

    The predicted conic in the fit's frame is `C = Aᵀ Q A`, `A = K⁻¹ H⁻¹` (`H⁻¹` the fit's
    frame to pixels), `Q = q qᵀ − (qᵀq − 1) I`. Every direction moves it by a symmetric
    `dC = u vᵀ + v uᵀ + s AᵀA`: for `q_k`, `u = Aᵀ q`, `v = A[k]` (row k), `s = −2 q_k`; for
    `K_ij`, `dA = −K⁻¹ E_ij A`, so `u = −(Aᵀ Q K⁻¹)[:, i]`, `v = A[j]`, `s = 0`. The ellipse's
    derivative along each `dC` is forward mode of `ellipse_from_matrix` (cheap), and
    `∂r = U ∂e / scale`.
    """
    k_inv = inverse_intrinsics(K)
    a = k_inv @ fit_frame_inverse(fit)
    Q = cone_matrix(q)
    conic = a.T @ Q @ a
    b = a.T @ q
    p = a.T @ Q @ k_inv
    u = jnp.stack([b, b, b] + [-p[:, i] for i, _ in _K_ENTRIES])  # (8, 3)
    v = jnp.stack([a[0], a[1], a[2]] + [a[j] for _, j in _K_ENTRIES])
    s = jnp.concatenate([-2 * q, jnp.zeros(len(_K_ENTRIES), q.dtype)])
    outer = u[:, :, None] * v[:, None, :]
    d_conic = outer + jnp.swapaxes(outer, 1, 2) + s[:, None, None] * (a.T @ a)[None]
    d_ellipse = jax.vmap(lambda d: jax.jvp(ellipse_from_matrix, (conic,), (d,))[1])(d_conic)
    jac = fit.sqrt_info @ d_ellipse.T / fit.scale  # (5, 8)
    return jac[:, :3], jac[:, 3:]


@functools.partial(statistics_residuals.defjvp, symbolic_zeros=True)
def _statistics_residuals_jvp(primals, tangents):
    q, K, fit = primals
    q_dot, K_dot, fit_dot = tangents
    out = _statistics_residuals(q, K, fit)
    out_dot = jnp.zeros_like(out)
    if not (isinstance(q_dot, SymbolicZero) and isinstance(K_dot, SymbolicZero)):
        jac_q, jac_k = statistics_jacobian(q, K, fit)
        if not isinstance(q_dot, SymbolicZero):
            out_dot = out_dot + jac_q @ q_dot
        if not isinstance(K_dot, SymbolicZero):
            rows, cols = zip(*_K_ENTRIES, strict=True)
            out_dot = out_dot + jac_k @ K_dot[rows, cols]
    leaves = jax.tree_util.tree_leaves(fit_dot)
    if not all(isinstance(leaf, SymbolicZero) for leaf in leaves):
        dots = jax.tree_util.tree_map(
            lambda x, t: jnp.zeros_like(x) if isinstance(t, SymbolicZero) else t,
            fit,
            fit_dot,
            is_leaf=lambda t: isinstance(t, SymbolicZero),
        )
        out_dot = out_dot + jax.jvp(lambda f: _statistics_residuals(q, K, f), (fit,), (dots,))[1]
    return out, out_dot


# --- the refinement ------------------------------------------------------------------------


class RefineData(NamedTuple):
    """Per-rig inputs of the refinement (flattened over the M = V·S sphere images)."""

    points: Float[Array, "M N 2"]
    """Contour points in pixels, as observed (distorted); zero where not used."""
    weight: Float[Array, "M N"]
    """1 for a used point, 0 otherwise."""
    usable: Bool[Array, " M"]
    """Sphere images that take part."""
    fits: EllipseFit
    """Geometric ellipse fits (batched over M)."""
    q0: Float[Array, "M 3"]
    """Starting sphere centres in radius units (from the linear calibration)."""
    K0: Float[Array, "3 3"]
    dist0: Float[Array, "2"]


class Refinement(NamedTuple):
    """The refined camera and sphere centres of one rig, with their covariance."""

    K: Float[Array, "3 3"]
    """Intrinsics, pixels."""
    dist: Float[Array, "2"]
    """`(k1, k2)`; zeros unless estimated."""
    q: Float[Array, "M 3"]
    """Sphere centres in radius units."""
    cov: Float[Array, "n n"]
    """Covariance of `layout.estimated`, outline errors included (`jaxcal.refine.outline`)."""
    converged: Bool[Array, ""]
    undistorted_ok: Bool[Array, ""]
    rms_px: Float[Array, ""]
    steps: Float[Array, ""]
    outline_var: Float[Array, " M"]
    """τ² of every sphere image: the estimated variance (pixels²) of its outline's low-order
    offsets beyond the point noise; 0 when not estimated."""


def prepare(points, weight, usable, q0, K0, dist0, moments=None, conics=None) -> RefineData:
    """Ellipse statistics of every sphere image (vmapped) for `refine`: `(M, N, 2)` points,
    `(M, N)` weights, `(M,)` usable, the start. With `moments` and `conics` (`(M,)` leading
    axes: the used points' `ContourMoments` and direct fits, as `prepare_sphere_images` has
    them) the fits start from those, without two more passes over the points."""
    if moments is None or conics is None:
        fits = jax.vmap(fit_ellipse_geometric)(points, weight > 0)
    else:
        fits = jax.vmap(fit_ellipse_from_direct)(points, weight > 0, moments, conics)
    # An absent or rejected image's fit may be NaN, and 0 × NaN spoils the residuals: a finite,
    # information-free placeholder (scale 1, zero information) instead.
    fits = jax.tree_util.tree_map(
        lambda x: jnp.where(usable.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0), fits
    )
    fits = fits._replace(scale=jnp.where(usable, fits.scale, 1.0))
    q0 = jnp.where(usable[:, None], q0, jnp.array([0.0, 0.0, 10.0], K0.dtype))
    return RefineData(points, weight, usable, fits, q0, K0, dist0)


def _unpack(y, data: RefineData, layout: Layout):
    """Camera and sphere centres from the parameter vector `[p_camera, δq_1, …, δq_M]`;
    `q = q0 + |q0| δq` keeps every entry dimensionless and of similar size."""
    K, dist = camera_from_params(y[: layout.size], data.K0, data.dist0, layout)
    delta = y[layout.size :].reshape(-1, 3)
    scale = jnp.sqrt(jnp.sum(data.q0**2, axis=-1, keepdims=True))
    return K, dist, data.q0 + scale * delta, delta


def residuals(y, data: RefineData, layout: Layout):
    """All residuals of a rig in pixels: per sphere image, 5 whitened ellipse residuals (no
    distortion) or one Sampson distance per point; then 3 that pin absent spheres' unused
    parameters (zero for the others)."""
    K, dist, q, delta = _unpack(y, data, layout)
    usable = data.usable.astype(y.dtype)
    if layout.per_point:
        geometry = jax.vmap(point_geometry, in_axes=(0, None, None))(data.points, K, dist)
        r = jax.vmap(point_residuals)(q, geometry, data.weight)
    else:
        r = jax.vmap(statistics_residuals, in_axes=(0, None, 0))(q, K, data.fits)
    pin = (1 - usable)[:, None] * delta
    return jnp.concatenate([(usable[:, None] * r).reshape(-1), pin.reshape(-1)])


def residual_blocks(data: RefineData, layout: Layout) -> tuple[int, ...]:
    """The sphere each row of `residuals` depends on (besides the camera): its image's rows,
    then its three pins (`solver.ArrowCholesky.row_blocks`)."""
    m, n = data.points.shape[:2]
    per_image = n if layout.per_point else 5
    rows = np.concatenate([np.repeat(np.arange(m), per_image), np.repeat(np.arange(m), 3)])
    return tuple(rows.tolist())


def camera_covariance(y, data: RefineData, layout: Layout) -> Float[Array, "n n"]:
    """`(JᵀJ)⁻¹` of the estimated `PARAMETER_NAMES` with every sphere free (the inverse Schur
    complement of the arrow-shaped normal equations), for unit pixel noise."""
    if not layout.size:
        return jnp.zeros((0, 0), data.K0.dtype)
    return _camera_covariance(residual_jacobian(y, data, layout), data, layout)


def residual_jacobian(y, data: RefineData, layout: Layout) -> Float[Array, "R n"]:
    """`jax.jacfwd(residuals)(y, data, layout)`, from `layout.size + 3` products rather than
    one per parameter (`solver.coloured_jacobian`: each row depends on one sphere)."""
    fn = lambda y: residuals(y, data, layout)  # noqa: E731
    return coloured_jacobian(fn, y, layout.size, residual_blocks(data, layout))


def _camera_covariance(jac, data: RefineData, layout: Layout, *, internal: bool = False):
    """`(JᵀJ)⁻¹`'s camera block from the Jacobian: named (default) or in the internal units."""
    schur = ArrowCholesky(n_global=layout.size).init(lx.MatrixLinearOperator(jac), {})[-1]
    eye = jnp.eye(layout.size, dtype=jac.dtype)
    cov_p = jax.vmap(cholesky_solve_unrolled, in_axes=(None, 0))(schur, eye)
    if internal:
        return cov_p
    g = named_jacobian(data.K0, layout)
    return g @ cov_p @ g.T


def outline_mode_rows(y, data: RefineData, layout: Layout, r=None):
    """The residuals' response to each sphere image's five unit outline modes
    (`jaxcal.refine.outline.outline_modes`) at the parameters `y`, and each image's residual
    sum of squares beyond its own ellipse fit.

    `r` is `residuals(y, data, layout)` where the caller has it (computed here otherwise).

    **Returns:** `(mode_rows, excess)`: `(M, r, 5)` (r = 5 ellipse residuals, or one per point
    with `layout.per_point`; 0 for images not used) and `(M,)` pixels².
    """
    K, dist, q, _ = _unpack(y, data, layout)
    m, n = data.points.shape[:2]
    if r is None:
        r = residuals(y, data, layout)
    if layout.per_point:
        # A point moved by δ along the outline's normal changes its Sampson distance by
        # |∂r/∂x| δ.
        def gradient(q_i, points, weight):
            one = lambda p: jnp.sum(point_residuals(q_i, point_geometry(p, K, dist), weight))  # noqa: E731
            return jax.grad(one)(points)

        grad = jax.vmap(gradient)(q, data.points, data.weight)
        modes = jax.vmap(outline_modes)(data.points, data.weight)
        mode_rows = safe_norm(grad)[:, :, None] * jnp.swapaxes(modes, 1, 2)
        r_points = r[: m * n].reshape(m, n)
        excess = jnp.sum(r_points * r_points, axis=1) - data.fits.ssr_px
    else:
        # The whitened ellipse residuals `U (e_pred − e_fit) / scale` move with the fit of the
        # moved points: `Δe = (JₑᵀJₑ)⁻¹ Jₑᵀ Δr` (Jₑ the points' Sampson Jacobian at the fit,
        # Δr = scale · u for a unit normal offset u in pixels), so the rows are
        # `U Δe / scale = U (JₑᵀJₑ)⁻¹ Jₑᵀ u = U⁻ᵀ Jₑᵀ u` (UᵀU = JₑᵀJₑ, the fit's information).
        def rows(fit, points, weight):
            x = (points - fit.centroid[None]) * fit.scale
            _, jac_e = sampson_residuals(fit.ellipse, x[:, 0], x[:, 1])
            jtu = jac_e.T @ outline_modes(points, weight).T  # (5, 5 modes); modes 0 where unused
            return forward_substitution(fit.sqrt_info.T, jtu)

        mode_rows = jax.vmap(rows)(data.fits, data.points, data.weight)
        r_ellipse = r[: 5 * m].reshape(m, 5)
        excess = jnp.sum(r_ellipse * r_ellipse, axis=1)
    mode_rows = jnp.where(data.usable[:, None, None], mode_rows, 0.0)
    return mode_rows, jnp.where(data.usable, excess, 0.0)


def _outline_error(y, r, jac, cov_p, data: RefineData, layout: Layout):
    """τ² and the covariance of `layout.estimated` that outline errors add
    (`jaxcal.refine.outline`), at the solution `y` with residuals `r`, residual Jacobian `jac`
    and camera covariance `cov_p` (internal units, unit noise)."""
    m = data.points.shape[0]
    usable = data.usable.astype(y.dtype)
    mode_rows, excess = outline_mode_rows(y, data, layout, r)
    image_rows = jac[: m * mode_rows.shape[1]].reshape(m, mode_rows.shape[1], -1)
    count = jnp.sum(usable * (data.fits.count - 5))
    sigma2 = jnp.sum(jnp.where(data.usable, data.fits.ssr_px, 0.0)) / jnp.maximum(count, 1.0)
    dof = 2 * jnp.sum(usable) - layout.size
    p = layout.size
    spheres = image_rows[:, :, p:].reshape(m, image_rows.shape[1], m, 3)
    own_sphere = spheres[jnp.arange(m), :, jnp.arange(m)]  # (M, r, 3)
    tau2, cov_c = outline_covariance(
        image_rows[:, :, :p], own_sphere, mode_rows, cov_p, excess, data.usable, sigma2, dof
    )
    g = named_jacobian(data.K0, layout)
    return tau2, g @ cov_c @ g.T


def refine(
    data: RefineData,
    layout: Layout,
    *,
    max_steps: int = 100,
    rtol: float = 1e-6,
    atol: float = 1e-7,
    outline: bool = True,
) -> Refinement:
    """Levenberg–Marquardt refinement of one rig from its linear start.

    `optimistix.LevenbergMarquardt` over the camera parameters and every sphere centre, its
    steps solved through the arrow-shaped normal equations (`ArrowCholesky`).

    **Arguments:**

    - `data`: from `prepare`.
    - `layout`: the free camera parameters.
    - `max_steps`: LM steps before giving up (NOT_CONVERGED).
    - `rtol`, `atol`: optimistix's Cauchy termination on the dimensionless parameters (focal
      units; 1e-7 is 1e-4 px at f = 1000, and the step before it was quadratically converged).
      Tighter tolerances reach rounding level, where LM rejects steps at random and a vmapped
      batch runs until its unluckiest rig stops. A nearly undamped step proposed within them
      ends the solve, taken without evaluating it (`LevenbergMarquardt`'s `final_step_size`):
      3.5 steps a rig on average instead of 5.2.
    - `outline`: whether to estimate the outlines' shared error and add its covariance
      (`jaxcal.refine.outline`); without it `cov` is the point-noise one.

    **Returns:**

    A `Refinement`; `cov` is σ̂² (JᵀJ)⁻¹ of `layout.estimated` with every sphere free,
    σ̂² = SSR / (points − parameters), plus the outline errors' `τ² X Xᵀ`.
    """
    sol = solve(data, layout, max_steps=max_steps, rtol=rtol, atol=atol)
    return finish(sol.value, sol.result, sol.stats["num_steps"], data, layout, outline=outline)


def solve(data: RefineData, layout: Layout, *, max_steps: int, rtol: float, atol: float):
    """The Levenberg–Marquardt solve of `refine` alone: an `optimistix.Solution` whose `value`
    is the parameter vector `[p_camera, δq_1, …, δq_M]` (`_unpack`)."""
    n_spheres = data.q0.shape[0]
    fn = lambda y, args: residuals(y, data, layout)  # noqa: E731
    y0 = jnp.zeros(layout.size + 3 * n_spheres, data.K0.dtype)
    # float32 cannot meet float64 tolerances: no tighter than 1000 ulp.
    floor = 1000 * float(jnp.finfo(data.K0.dtype).eps)
    solver = LevenbergMarquardt(
        rtol=max(rtol, floor),
        atol=max(atol, floor),
        n_global=layout.size,
        row_blocks=residual_blocks(data, layout),
        final_step_size=MIN_FINAL_STEP_SIZE,
    )
    return optx.least_squares(
        fn, solver, y0, max_steps=max_steps, throw=False, adjoint=optx.ImplicitAdjoint()
    )


def finish(y, result, steps, data: RefineData, layout: Layout, *, outline: bool = True):
    """`refine`'s `Refinement` at the solution `y` of `solve` (with its `optimistix.RESULTS`
    `result` and step count): σ̂², the covariance and the outline errors."""
    K, dist, q, _ = _unpack(y, data, layout)
    r = residuals(y, data, layout)

    used = jnp.sum(data.usable)
    n_points = jnp.sum(data.weight * data.usable[:, None])
    ssr = jnp.sum(r * r)
    if not layout.per_point:
        ssr = ssr + jnp.sum(jnp.where(data.usable, data.fits.ssr_px, 0.0))
    dof = jnp.maximum(n_points - layout.size - 3 * used, 1.0)
    sigma2 = ssr / dof
    if layout.size:
        jac = residual_jacobian(y, data, layout)
        cov_p = _camera_covariance(jac, data, layout, internal=True)
        g = named_jacobian(data.K0, layout)
        cov = sigma2 * (g @ cov_p @ g.T)
        if outline:
            outline_var, outline_cov = _outline_error(y, r, jac, cov_p, data, layout)
            cov = cov + outline_cov
        else:
            outline_var = jnp.zeros(data.usable.shape, y.dtype)
    else:
        cov, outline_var = jnp.zeros((0, 0), y.dtype), jnp.zeros(data.usable.shape, y.dtype)
    if layout.per_point:
        geometry = jax.vmap(point_geometry, in_axes=(0, None, None))(data.points, K, dist)
        undistorted_ok = jnp.all(geometry.converged | (data.weight == 0))
    else:
        undistorted_ok = jnp.array(True)
    rms = jnp.sqrt(ssr / jnp.maximum(n_points, 1.0))
    converged = result == optx.RESULTS.successful
    return Refinement(K, dist, q, cov, converged, undistorted_ok, rms, steps, outline_var)


# --- distortion initialisation: the cone-angle loss (Section III.D) --------------------------


def cone_angle_residuals(dist, points, weight, usable, K):
    """Angles (radians × f, about pixels) between each undistorted contour ray and its sphere's
    cone axis, minus the cone's half-angle; the cone is that of the direct fit to the
    undistorted contour. Zero for every point at the true distortion (a residual to a
    per-sphere half-angle rather than the paper's consecutive differences, Eq. 47)."""
    undistorted, _ = undistort(_normalised(points, K), dist)
    pixels = to_pixels(undistorted, K)
    conics = jax.vmap(fit_conic)(pixels, weight > 0)
    axis, alpha = jax.vmap(cone_from_conic, in_axes=(0, None))(conics, K)
    rays = jnp.concatenate([undistorted, jnp.ones_like(undistorted[..., :1])], axis=-1)
    cross = jnp.cross(rays, axis[:, None, :])
    angle = jnp.arctan2(safe_sqrt(jnp.sum(cross**2, axis=-1)), jnp.sum(rays * axis[:, None], -1))
    residual = (angle - alpha[:, None]) * weight * usable[:, None]
    return _scale(K) * residual.reshape(-1)


def init_distortion(points, weight, usable, K, *, max_steps: int = 50):
    """(k1, k2) minimising the cone-angle loss from k1 = k2 = 0 (optimistix LM), for given K.

    **Returns:**

    `(dist, converged)`.
    """
    fn = lambda d, args: cone_angle_residuals(d, points, weight, usable, K)  # noqa: E731
    solver = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-9)
    sol = optx.least_squares(
        fn,
        solver,
        jnp.zeros(2, K.dtype),
        max_steps=max_steps,
        throw=False,
        adjoint=optx.ImplicitAdjoint(),
    )
    return sol.value, sol.result == optx.RESULTS.successful


def is_undetermined(K, std):
    """Whether a focal length's relative standard deviation exceeds the threshold."""
    flags = [
        std[n] > UNDETERMINED_RELATIVE_STD * K[i, i] for i, n in ((0, "fx"), (1, "fy")) if n in std
    ]
    return jnp.any(jnp.stack(flags)) if flags else jnp.array(False)
