"""The joint problem of several cameras seeing the same spheres: residuals, Jacobian blocks,
the Levenberg–Marquardt refinement and the covariance.

Unknowns: every camera's free intrinsics (and k1, k2; `JointData.free` holds some of them at
their given values), every pose but camera 0's (camera 0's frame is the world) as a left
rotation increment and a translation, and every world sphere centre in radius units. Each image's residuals depend on its camera's parameters and on one
world centre, so the normal equations are arrow-shaped with the cameras as the global block
(`C × intrinsics + 6 (C − 1)`) and 3 × 3 blocks per world centre; the steps go through its
Schur complement. The Jacobian's non-zero blocks come from `jacfwd` of one image, vmapped over
the images (a `custom_jvp` on the residual), not from `jacfwd` of the whole problem.
"""

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jax.custom_derivatives import SymbolicZero
from jaxtyping import Array, Bool, Float

from ..geometry import linalg
from ..geometry.algebra import cho_solve, cholesky_unrolled
from ..geometry.pose import rotation_from_vector
from .refine import (
    Layout,
    camera_from_params,
    named_jacobian,
    point_geometry,
    point_residuals,
    statistics_residuals,
)
from .solver import MIN_FINAL_STEP_SIZE, ArrowCholesky, LevenbergMarquardt

# --- the linear solver: arrow-shaped normal equations with a dense Schur complement ----------


class _ArrowDenseSchur(ArrowCholesky):
    """`ArrowCholesky` whose Schur complement is factored densely (`_dense_spd_solve`): the
    camera block of a rig (tens of parameters) is too large to unroll."""

    def schur_solve(self, schur, rhs):
        return _dense_spd_solve(schur, rhs)


def _dense_spd_solve(a, b):
    """Solve with a symmetric positive semidefinite `a` (Jacobi-scaled Cholesky; rows and
    columns that are exactly zero give zero). LAPACK one rig at a time (`geometry.linalg`)."""
    return _factored_solve(a, _dense_spd_factor(a), b)


def _dense_spd_factor(a):
    """`(chol, d)` of `_dense_spd_solve`: the Cholesky factor of `a` scaled by `d = √diag(a)`.
    Not differentiable (`_factored_solve` differentiates through `a` itself)."""
    a = jax.lax.stop_gradient(a)
    d = jnp.sqrt(jnp.where(jnp.diag(a) > 0, jnp.diag(a), 1.0))
    scaled = a / (d[:, None] * d[None, :])
    n = a.shape[0]
    return linalg.cholesky(scaled + 1e-14 * jnp.eye(n, dtype=a.dtype)), d


def _factored_solve(a, factor, b):
    """`a⁻¹ b` for one right-hand side `b (n,)` with `factor = _dense_spd_factor(a)`;
    differentiable in `a` and `b` (`lax.custom_linear_solve`: `dx = a⁻¹ (db − da x)`)."""
    chol, d = factor
    return jax.lax.custom_linear_solve(
        lambda x: a @ x, b, lambda _, r: linalg.cho_solve(chol, r / d) / d, symmetric=True
    )


def _dense_spd_inverse(a):
    """`a⁻¹` (`_dense_spd_solve` of every unit vector, one factorisation)."""
    chol, d = _dense_spd_factor(a)
    eye = jnp.eye(a.shape[0], dtype=a.dtype)
    return jax.lax.custom_linear_solve(
        lambda x: a @ x, eye, lambda _, r: linalg.cho_solve(chol, r / d[:, None]) / d[:, None],
        symmetric=True,
    )


class _ImageBlocks(_ArrowDenseSchur):
    """The joint problem's Levenberg–Marquardt step from per-image Jacobian blocks, never the
    dense Jacobian.

    The damped operator `[J; √λ I]` is probed with `size + 6 + 3` tangents (a colouring of the
    columns: parameter `i` of every camera at once, coordinate `j` of every centre at once),
    since no image depends on two cameras or two centres. That yields every image's blocks
    `(k, size + 6)` and `(k, 3)`, the pins' diagonal and the damping; `JᵀJ` and `Jᵀr` are then
    sums over images (`_arrow_normal`, `_arrow_gradient`)."""

    n_cameras: int = eqx.field(static=True, default=1)
    n_images: int = eqx.field(static=True, default=1)
    n_res: int = eqx.field(static=True, default=1)
    size: int = eqx.field(static=True, default=0)

    def init(self, operator, options):
        del options
        C, M, k, size = self.n_cameras, self.n_images, self.n_res, self.size
        struct = operator.in_structure()
        probes = jnp.asarray(_probes(C, M, size), struct.dtype)
        # The operator is linear: its JVP at zero is itself, and unlike a vmapped call this
        # leaves the (closure-converted) function's own argument unbatched.
        zero = jnp.zeros(struct.shape, struct.dtype)
        jd, damped = jax.vmap(lambda v: jax.jvp(operator.mv, (zero,), (v,))[1])(probes)
        n_rows = C * M * k
        cols = jd[:, :n_rows].reshape(-1, C, M, k)
        jac_p = jnp.moveaxis(cols[: size + 6], 0, -1)
        jac_x = jnp.moveaxis(cols[size + 6 :], 0, -1)
        pins = jnp.sum(jd[:, n_rows:], axis=0)
        damping = jnp.sum(damped * damped, axis=0)
        state = _arrow_normal(jac_p, jac_x, pins + damping, size)
        return state, jac_p, jac_x, pins, jnp.sqrt(damping)

    def compute(self, state, vector, options):
        del options
        arrow, jac_p, jac_x, pins, root_damping = state
        residual, damped = vector
        C, M, k = self.n_cameras, self.n_images, self.n_res
        n_rows = C * M * k
        r = residual[:n_rows].reshape(C, M, k)
        rhs = _arrow_gradient(jac_p, jac_x, r, self.size)
        rhs = rhs + pins * residual[n_rows:] + root_damping * damped
        return _arrow_solve(arrow, rhs, self.n_global), lx.RESULTS.successful, {}


def _probes(n_cameras: int, n_images: int, size: int) -> np.ndarray:
    """`(size + 9, n)` 0/1 tangents in `y`'s layout: camera parameter `i` (intrinsics, then
    pose) of every camera that has it, then centre coordinate `j` of every centre."""
    slices, n_global = _camera_slices(n_cameras, size)
    probes = np.zeros((size + 9, n_global + 3 * n_images))
    for offset, n in slices:
        probes[np.arange(n), offset + np.arange(n)] = 1.0
    for j in range(3):
        probes[size + 6 + j, n_global + j :: 3] = 1.0
    return probes


def _padded_index(n_cameras: int, size: int) -> np.ndarray:
    """Positions in the padded `(C · (size + 6))` camera parameters of the global block's
    entries (camera 0 has no pose)."""
    width = size + 6
    return np.array([c * width + p for c in range(n_cameras) for p in range(width if c else size)])


def _arrow_normal(jac_p, jac_x, diag, size: int):
    """The arrow blocks of `JᵀJ + diag(diag)` from the image blocks `jac_p (C, M, k, size+6)`
    (camera 0's pose columns zero) and `jac_x (C, M, k, 3)`: the centre blocks' Cholesky
    factors, `V⁻¹ Wᵀ` and the Schur complement of the global block."""
    n_cameras, n_images = jac_p.shape[:2]
    index = _padded_index(n_cameras, size)
    n_global = index.size
    width = jac_p.shape[-1]
    u_c = jnp.einsum("cmkp,cmkq->cpq", jac_p, jac_p)
    eye = jnp.eye(n_cameras, dtype=jac_p.dtype)
    u = (eye[:, None, :, None] * u_c[:, :, None, :]).reshape(n_cameras * width, -1)
    u = u[index][:, index] + jnp.diag(diag[:n_global])
    w = jnp.einsum("cmkp,cmkj->mcpj", jac_p, jac_x).reshape(n_images, -1, 3)[:, index]
    v = jnp.einsum("cmki,cmkj->mij", jac_x, jac_x)
    v = v + jax.vmap(jnp.diag)(diag[n_global:].reshape(n_images, 3))
    v_chol = jax.vmap(cholesky_unrolled)(v)
    v_inv_wt = jax.vmap(lambda lo, wm: jax.vmap(lambda c: cho_solve(lo, c))(wm))(v_chol, w)
    schur = u - jnp.einsum("mgb,mhb->gh", w, v_inv_wt)
    return w, v_chol, v_inv_wt, schur


def _arrow_gradient(jac_p, jac_x, r, size: int):
    """`Jᵀ r` of the image residuals `r (C, M, k)`, in `y`'s layout."""
    n_cameras = jac_p.shape[0]
    g_p = jnp.einsum("cmkp,cmk->cp", jac_p, r).reshape(-1)[_padded_index(n_cameras, size)]
    g_x = jnp.einsum("cmkj,cmk->mj", jac_x, r).reshape(-1)
    return jnp.concatenate([g_p, g_x])


def _arrow_solve(arrow, rhs, n_global: int):
    """Solve the arrow system of `_arrow_normal` for `rhs` (`y`'s layout)."""
    w, v_chol, v_inv_wt, schur = arrow
    rhs_g, rhs_s = rhs[:n_global], rhs[n_global:].reshape(-1, 3)
    v_inv_rhs = jax.vmap(cho_solve)(v_chol, rhs_s)
    x_g = _dense_spd_solve(schur, rhs_g - jnp.einsum("mgb,mb->g", w, v_inv_rhs))
    x_s = v_inv_rhs - jnp.einsum("mgb,g->mb", v_inv_wt, x_g)
    return jnp.concatenate([x_g, x_s.reshape(-1)])


def _solver(rtol, atol, n_global, n_cameras, n_images, n_res, size):
    lm = LevenbergMarquardt(
        rtol=rtol, atol=atol, n_global=n_global, final_step_size=MIN_FINAL_STEP_SIZE
    )
    linear = _ImageBlocks(
        n_global=n_global, n_cameras=n_cameras, n_images=n_images, n_res=n_res, size=size
    )
    descent = optx.DampedNewtonDescent(linear_solver=linear)
    return eqx.tree_at(lambda s: s.descent, lm, descent)


# --- the joint problem -----------------------------------------------------------------------


# The fields deliberately mirror `RefineData`'s (one camera's inputs), with a camera axis.
class JointData(NamedTuple):
    """Inputs of the joint refinement of one rig (images flattened, M = V·S)."""

    points: Float[Array, "C M N 2"]
    weight: Float[Array, "C M N"]
    usable: Bool[Array, "C M"]
    """Sphere images used (their camera usable too)."""
    fits: object
    """`EllipseFit` batched over `(C, M)`."""
    camera_ok: Bool[Array, " C"]
    K0: Float[Array, "C 3 3"]
    dist0: Float[Array, "C 2"]
    R0: Float[Array, "C 3 3"]
    t0: Float[Array, "C 3"]
    X0: Float[Array, "M 3"]
    """Starting world centres."""
    radius: Float[Array, " M"]
    scale: Float[Array, ""]
    """World units of one unit of a translation or centre parameter: the mean camera distance."""
    free: Float[Array, "C size"] | None = None
    """1 for every camera's free intrinsics (the layout's, k1 and k2 included), 0 for those held
    at `K0` / `dist0`; None: all free. A fixed parameter's columns of the Jacobian are zero and
    a pin holds it, so it stays bit-exact and drops out of the covariance."""


def _camera_slices(n_cameras: int, n_int: int):
    """Offsets into the global block: camera c's intrinsics, then (c > 0) its 6 pose values."""
    slices, offset = [], 0
    for c in range(n_cameras):
        size = n_int + (6 if c else 0)
        slices.append((offset, size))
        offset += size
    return slices, offset


def _free(data: JointData, layout: Layout):
    """`(C, size)` the free-parameter mask (ones when `data.free` is None)."""
    if data.free is None:
        return jnp.ones((data.K0.shape[0], layout.size), data.K0.dtype)
    return jnp.asarray(data.free, data.K0.dtype)


def _unpack(y, data: JointData, layout: Layout):
    n_cameras = data.K0.shape[0]
    slices, n_global = _camera_slices(n_cameras, layout.size)
    free = _free(data, layout)
    Ks, dists, Rs, ts, blocks = [], [], [], [], []
    for c, (offset, size) in enumerate(slices):
        p = y[offset : offset + size]
        blocks.append(p)
        intrinsics = p[: layout.size] * free[c]
        K, dist = camera_from_params(intrinsics, data.K0[c], data.dist0[c], layout)
        if c == 0:
            R, t = data.R0[0], data.t0[0]
        else:
            pose = p[layout.size :]
            R = rotation_from_vector(pose[:3]) @ data.R0[c]
            t = data.t0[c] + data.scale * pose[3:]
        Ks.append(K)
        dists.append(dist)
        Rs.append(R)
        ts.append(t)
    delta = y[n_global:].reshape(-1, 3)
    X = data.X0 + data.scale * delta
    return jnp.stack(Ks), jnp.stack(dists), jnp.stack(Rs), jnp.stack(ts), X, blocks, delta


def _image_residuals(K, dist, R, t, X, data: JointData, layout: Layout):
    """(C, M, k) residuals of every image: 5 statistics, or N per-point Sampson distances."""
    q = (jnp.einsum("cij,mj->cmi", R, X) + t[:, None, :]) / data.radius[None, :, None]
    if layout.per_point:
        geometry = jax.vmap(jax.vmap(point_geometry, in_axes=(0, None, None)))(data.points, K, dist)
        r = jax.vmap(jax.vmap(point_residuals))(q, geometry, data.weight)
    else:
        r = jax.vmap(jax.vmap(statistics_residuals, in_axes=(0, None, 0)))(q, K, data.fits)
    return jnp.where(data.usable[..., None], r, 0.0)


def _pins(y, data: JointData, layout: Layout):
    """Residuals that pin unused parameters (an unusable camera's, a fixed intrinsic, an unseen
    centre's) to zero; linear in `y`."""
    n_cameras = data.K0.shape[0]
    slices, n_global = _camera_slices(n_cameras, layout.size)
    seen = jnp.any(data.usable, axis=0)
    fixed = 1.0 - _free(data, layout)
    pins = []
    for c, (o, n) in enumerate(slices):
        held = jnp.concatenate([fixed[c], jnp.zeros(n - layout.size, fixed.dtype)])
        pins.append(jnp.where(data.camera_ok[c], held * y[o : o + n], y[o : o + n]))
    delta = y[n_global:].reshape(-1, 3)
    pins.append(jnp.where(seen[:, None], 0.0, delta).reshape(-1))
    return jnp.concatenate(pins)


def _residuals_direct(y, data: JointData, layout: Layout):
    K, dist, R, t, X, _, _ = _unpack(y, data, layout)
    r = _image_residuals(K, dist, R, t, X, data, layout)
    return jnp.concatenate([r.reshape(-1), _pins(y, data, layout)])


def _camera_params(y, n_cameras: int, layout: Layout):
    """`(C, size + 6)`: every camera's intrinsics and pose parameters (camera 0's pose zeros)."""
    slices, _ = _camera_slices(n_cameras, layout.size)
    rows = [jnp.concatenate([y[: layout.size], jnp.zeros(6, y.dtype)])]
    rows += [y[o : o + n] for o, n in slices[1:]]
    return jnp.stack(rows)


def _one_image(p, delta, camera, image, X0, radius, scale, layout: Layout):
    """Residuals of one sphere image from its camera's parameters `p` (intrinsics, pose) and
    its world centre's `delta`; `camera = (K0, dist0, R0, t0, free)`, `image = (points,
    weight, fit, usable)`."""
    K0, dist0, R0, t0, free = camera
    points, weight, fit, usable = image
    K, dist = camera_from_params(p[: layout.size] * free, K0, dist0, layout)
    pose = p[layout.size :]
    R = rotation_from_vector(pose[:3]) @ R0
    t = t0 + scale * pose[3:]
    q = (R @ (X0 + scale * delta) + t) / radius
    if layout.per_point:
        r = point_residuals(q, point_geometry(points, K, dist), weight)
    else:
        r = statistics_residuals(q, K, fit)
    return jnp.where(usable, r, 0.0)


def _image_jacobians(y, data: JointData, layout: Layout):
    """Residuals `(C, M, k)` and their derivatives by the image's camera parameters
    `(C, M, k, size + 6)` and by its centre's `(C, M, k, 3)`: the only non-zero blocks of the
    joint Jacobian, from `jacfwd` of one image (size + 9 tangents) vmapped over the images,
    instead of `jacfwd` of the whole problem (`n_global + 3M` tangents through every image).
    The ellipse statistics' derivative by the centre and K is written by hand
    (`statistics_jacobian`, 2× faster than forward mode through the formula here)."""
    n_cameras = data.K0.shape[0]
    _, n_global = _camera_slices(n_cameras, layout.size)
    params = _camera_params(y, n_cameras, layout)
    delta = y[n_global:].reshape(-1, 3)

    def value_and_jac(p, d, camera, image, x0, radius):
        f = lambda p_, d_: _one_image(p_, d_, camera, image, x0, radius, data.scale, layout)  # noqa: E731
        jp, jd = jax.jacfwd(f, argnums=(0, 1))(p, d)
        return f(p, d), jp, jd

    over_images = jax.vmap(value_and_jac, in_axes=(None, 0, None, 0, 0, 0))
    over_cameras = jax.vmap(over_images, in_axes=(0, None, 0, 0, None, None))
    camera = (data.K0, data.dist0, data.R0, data.t0, _free(data, layout))
    image = (data.points, data.weight, data.fits, data.usable)
    return over_cameras(params, delta, camera, image, data.X0, data.radius)


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def joint_residuals(y, data: JointData, layout: Layout):
    """All residuals of the joint problem (pixels), then pins of unused parameters.

    Its derivative by `y` is built from the per-image blocks (`_image_jacobians`), which is
    what `optimistix` linearises and the covariance differentiates; derivatives by `data`
    (the points, for implicit differentiation of the solution) go the direct way."""
    return _residuals_direct(y, data, layout)


@functools.partial(joint_residuals.defjvp, symbolic_zeros=True)
def _joint_residuals_jvp(layout, primals, tangents):
    y, data = primals
    y_dot, data_dot = tangents
    n_cameras, n_images = data.usable.shape
    r, jac_p, jac_x = _image_jacobians(y, data, layout)
    out = jnp.concatenate([r.reshape(-1), _pins(y, data, layout)])
    if isinstance(y_dot, SymbolicZero):
        out_dot = jnp.zeros_like(out)
    else:
        _, n_global = _camera_slices(n_cameras, layout.size)
        p_dot = _camera_params(y_dot, n_cameras, layout)
        d_dot = y_dot[n_global:].reshape(n_images, 3)
        r_dot = jnp.einsum("cmkp,cp->cmk", jac_p, p_dot) + jnp.einsum("cmkj,mj->cmk", jac_x, d_dot)
        out_dot = jnp.concatenate([r_dot.reshape(-1), _pins(y_dot, data, layout)])
    leaves = jax.tree_util.tree_leaves(data_dot)
    if not all(isinstance(leaf, SymbolicZero) for leaf in leaves):
        primal_leaves, tree = jax.tree_util.tree_flatten(data)
        dots = [
            _zero_tangent(x) if isinstance(t, SymbolicZero) else t
            for x, t in zip(primal_leaves, leaves, strict=True)
        ]
        _, extra = jax.jvp(
            lambda d: _residuals_direct(y, d, layout),
            (data,),
            (jax.tree_util.tree_unflatten(tree, dots),),
        )
        out_dot = out_dot + extra
    return out, out_dot


def _zero_tangent(x):
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return jnp.zeros_like(x)
    return np.zeros(x.shape, jax.dtypes.float0)


class JointResult(NamedTuple):
    K: Array
    dist: Array
    R: Array
    t: Array
    X: Array
    cov: Array
    """(C, n, n) per camera, in `names` order."""
    rms_px: Array
    converged: Array
    steps: Array
    undistorted_ok: Array
    y: Array
    """The solution's parameter vector."""
    sigma2: Array
    """σ̂² = SSR / (residuals − parameters), pixels²."""


def refine_joint(
    data: JointData,
    layout: Layout,
    *,
    max_steps: int = 100,
    rtol: float = 1e-6,
    atol=1e-7,
    covariance: bool = True,
) -> JointResult:
    """Levenberg–Marquardt on the joint problem from its start (`optimistix.least_squares`).
    `covariance=False` skips the covariance (zeros): a stage whose result only starts another."""
    n_cameras, n_images = data.usable.shape
    _, n_global = _camera_slices(n_cameras, layout.size)
    dtype = data.K0.dtype
    fn = lambda y, args: joint_residuals(y, data, layout)  # noqa: E731
    y0 = jnp.zeros(n_global + 3 * n_images, dtype)
    floor = 1000 * float(jnp.finfo(dtype).eps)
    n_res = data.points.shape[2] if layout.per_point else 5
    solver = _solver(
        max(rtol, floor), max(atol, floor), n_global, n_cameras, n_images, n_res, layout.size
    )
    sol = optx.least_squares(
        fn, solver, y0, max_steps=max_steps, throw=False, adjoint=optx.ImplicitAdjoint()
    )
    y = sol.value
    K, dist, R, t, X, _, _ = _unpack(y, data, layout)

    r = _image_residuals(K, dist, R, t, X, data, layout)
    ssr_c = jnp.sum(r * r, axis=(1, 2))
    if not layout.per_point:
        ssr_c = ssr_c + jnp.sum(jnp.where(data.usable, data.fits.ssr_px, 0.0), axis=1)
    count_c = jnp.sum(data.weight * data.usable[..., None], axis=(1, 2))
    seen = jnp.any(data.usable, axis=0)
    n_free = jnp.sum(_free(data, layout), axis=1)
    n_params = (
        jnp.sum(jnp.where(data.camera_ok, n_free, 0.0))
        + 6 * jnp.sum(data.camera_ok[1:])
        + 3 * jnp.sum(seen)
    )
    sigma2 = jnp.sum(ssr_c) / jnp.maximum(jnp.sum(count_c) - n_params, 1.0)
    if covariance:
        cov = sigma2 * joint_covariance(y, data, layout)
    else:
        n = len(layout.estimated) + 6
        cov = jnp.zeros((n_cameras, n, n), dtype)
    rms = jnp.sqrt(ssr_c / jnp.maximum(count_c, 1.0))
    if layout.per_point:
        geometry = jax.vmap(jax.vmap(point_geometry, in_axes=(0, None, None)))(data.points, K, dist)
        undistorted_ok = jnp.all(geometry.converged | (data.weight == 0) | ~data.usable[..., None])
    else:
        undistorted_ok = jnp.array(True)
    converged = sol.result == optx.RESULTS.successful
    return JointResult(
        K, dist, R, t, X, cov, rms, converged, sol.stats["num_steps"], undistorted_ok, y, sigma2
    )


def joint_covariance(y, data: JointData, layout: Layout):
    """Per camera, `(JᵀJ)⁻¹` of its named intrinsics and pose with everything else free (the
    inverse Schur complement's diagonal blocks), for unit pixel noise. `(C, n, n)`."""
    n_cameras = data.K0.shape[0]
    slices, n_global = _camera_slices(n_cameras, layout.size)
    _, jac_p, jac_x = _image_jacobians(y, data, layout)
    jac_p = jac_p.at[0, ..., layout.size :].set(0.0)  # camera 0's pose is the world frame
    pins = _pins(jnp.ones_like(y), data, layout)
    schur = _arrow_normal(jac_p, jac_x, pins, layout.size)[-1]
    cov_g = _dense_spd_inverse(schur)
    n_named = len(layout.estimated)
    free = _free(data, layout)
    out = []
    for c, (offset, size) in enumerate(slices):
        # A fixed intrinsic's pin gives it a unit variance, uncoupled: not a variance.
        keep = jnp.concatenate([free[c], jnp.ones(size - layout.size, y.dtype)])
        block = cov_g[offset : offset + size, offset : offset + size] * jnp.outer(keep, keep)
        g = jnp.zeros((n_named + 6, size), y.dtype)
        g = g.at[:n_named, : layout.size].set(named_jacobian(data.K0[c], layout))
        if c:
            pose_scale = jnp.concatenate([jnp.ones(3, y.dtype), jnp.full(3, data.scale)])
            g = g.at[n_named:, layout.size :].set(jnp.diag(pose_scale))
        out.append(g @ block @ g.T)
    return jnp.stack(out)


# --- one rig ------------------------------------------------------------------------------
