"""Design studies that need derivatives: how the sphere layout determines K.

Shared by `notebooks/05_sensitivity.ipynb` and `tests/test_sensitivity.py`. Every function is
pure JAX, jit-able and differentiable in the layout.

The bound used here is the Cramér–Rao bound of the five intrinsics from contour points with
isotropic Gaussian pixel noise, every sphere centre free and no distortion: the point-normal
(Fisher) information of the signed distance of each contour point to its predicted sphere image,
with the sphere centres eliminated by a Schur complement. It is the same bound as `jaxcal.crlb`
without distortion (the test checks that), written as a small closed-form Jacobian so that its
derivative in the layout compiles in seconds.

Layouts are given in the image: a sphere of radius `r` whose centre projects to `uv` (pixels)
and whose image has a radius of about `rho` pixels sits at depth `√(fx fy) r / rho` on that
ray (as `jaxcal.synth`).
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..geometry import linalg
from ..geometry.conic import sampson_distance
from ..geometry.sphere import inverse_intrinsics, sphere_conic

PARAMETERS = ("fx", "fy", "skew", "u0", "v0")


def intrinsics(theta: Float[Array, "5"]) -> Float[Array, "3 3"]:
    """`K` from `(fx, fy, skew, u0, v0)`."""
    fx, fy, s, u0, v0 = (theta[i] for i in range(5))
    zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
    return jnp.array([[fx, s, u0], [zero, fy, v0], [zero, zero, one]])


def parameters(K: Float[Array, "3 3"]) -> Float[Array, "5"]:
    """`(fx, fy, skew, u0, v0)` of `K`."""
    return jnp.stack([K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]])


def centres_from_image(
    K: Float[Array, "3 3"],
    uv: Float[Array, "*S 2"],
    rho: Float[Array, " *S"] | float,
    radius: float = 1.0,
) -> Float[Array, "*S 3"]:
    """Camera-frame sphere centres whose images are centred near `uv` with radius `rho` px."""
    rho = jnp.broadcast_to(jnp.asarray(rho, K.dtype), uv.shape[:-1])
    depth = jnp.sqrt(K[0, 0] * K[1, 1]) * radius / rho
    rays = jnp.concatenate([uv, jnp.ones_like(uv[..., :1])], axis=-1) @ inverse_intrinsics(K).T
    return depth[..., None] * rays


def contour_pixels(
    K: Float[Array, "3 3"], centres: Float[Array, "M 3"], n_points: int = 200
) -> Float[Array, "M N 2"]:
    """Equally spaced noise-free contour points of unit spheres at `centres` (the start phase
    as `jaxcal.crlb`'s: `synth.contour_samples` with key 0)."""
    from ..geometry.sphere import contour_samples

    pts = contour_samples(jax.random.PRNGKey(0), K, centres[None], 1.0, n_points)
    return pts[0]


def fisher_crlb(
    K: Float[Array, "3 3"],
    centres: Float[Array, "M 3"],
    n_points: int = 200,
    noise_px: float = 1.0,
    weight: Float[Array, " M"] | None = None,
) -> Float[Array, "5 5"]:
    """Cramér–Rao bound on the covariance of `(fx, fy, skew, u0, v0)` (pixels²) from `n_points`
    contour points of each unit sphere at `centres` (camera frame of one camera; any number of
    views, flattened), noise `noise_px`, every centre free. `weight` (0 or 1 per sphere image)
    leaves sphere images out without changing shapes."""
    points = contour_pixels(K, centres, n_points)
    theta = parameters(K)

    def distances(th, q, pts):
        return sampson_distance(sphere_conic(q, 1.0, intrinsics(th)), pts)

    jac_k = jax.vmap(jax.jacfwd(distances, argnums=0), in_axes=(None, 0, 0))(theta, centres, points)
    jac_q = jax.vmap(jax.jacfwd(distances, argnums=1), in_axes=(None, 0, 0))(theta, centres, points)
    b = jnp.einsum("mni,mnj->mij", jac_k, jac_q)
    c = jnp.einsum("mni,mnj->mij", jac_q, jac_q)
    w = jnp.ones(centres.shape[0], K.dtype) if weight is None else jnp.asarray(weight, K.dtype)
    a = jnp.einsum("mni,mnj,m->ij", jac_k, jac_k, w)
    schur = a - jnp.einsum("mij,mjk,mlk,m->il", b, linalg.inv(c), b, w)
    return noise_px**2 * linalg.inv(schur)


def relative_error(K: Float[Array, "3 3"], cov: Float[Array, "5 5"]) -> Float[Array, ""]:
    """One number for how well a layout determines K: the RMS over the five intrinsics of their
    1-σ bound, relative to the focal length `√(fx fy)` (dimensionless)."""
    f = jnp.sqrt(K[0, 0] * K[1, 1])
    return jnp.sqrt(jnp.mean(jnp.diag(cov))) / f


def layout_error(
    K: Float[Array, "3 3"],
    uv: Float[Array, "M 2"],
    rho: Float[Array, " M"] | float,
    n_points: int = 200,
    noise_px: float = 1.0,
) -> Float[Array, ""]:
    """`relative_error` of the bound for sphere images centred at `uv` with radii `rho` px."""
    cov = fisher_crlb(K, centres_from_image(K, uv, rho), n_points, noise_px)
    return relative_error(K, cov)


def placement_map(
    K: Float[Array, "3 3"],
    fixed_uv: Float[Array, "M 2"],
    fixed_rho: Float[Array, " M"],
    grid_uv: Float[Array, "G 2"],
    rho: float,
    n_points: int = 200,
    noise_px: float = 1.0,
) -> tuple[Float[Array, " G"], Float[Array, "G 2"]]:
    """The bound's `relative_error` with one more sphere image (radius `rho` px) placed at each
    grid position, and its gradient by that position (per pixel), beside fixed sphere images."""

    def error(uv):
        all_uv = jnp.concatenate([fixed_uv, uv[None]], axis=0)
        all_rho = jnp.concatenate([fixed_rho, jnp.asarray(rho, K.dtype)[None]])
        return layout_error(K, all_uv, all_rho, n_points, noise_px)

    return jax.vmap(jax.value_and_grad(error))(grid_uv)


def layout_penalty(
    uv: Float[Array, "M 2"],
    rho: Float[Array, " M"],
    image_size: tuple[float, float] = (640.0, 480.0),
    margin: float = 5.0,
    gap: float = 5.0,
) -> Float[Array, ""]:
    """A smooth penalty (px²) for sphere images leaving the image (`margin` px inside) or
    coming closer than `gap` px to each other (circumscribed discs of radius `1.15 rho`, a
    bound on the elongation within the image)."""
    w, h = image_size
    reach = 1.15 * rho
    out = jnp.concatenate(
        [
            margin + reach - uv[:, 0],
            uv[:, 0] + reach - (w - 1 - margin),
            margin + reach - uv[:, 1],
            uv[:, 1] + reach - (h - 1 - margin),
        ]
    )
    m = uv.shape[0]
    i, j = jnp.triu_indices(m, 1)
    d = jnp.sqrt(jnp.sum((uv[i] - uv[j]) ** 2, axis=-1) + 1e-12)
    overlap = reach[i] + reach[j] + gap - d
    return jnp.sum(jax.nn.relu(out) ** 2) + jnp.sum(jax.nn.relu(overlap) ** 2)


def optimise_layout(
    K: Float[Array, "3 3"],
    uv0: Float[Array, "M 2"],
    rho: Float[Array, " M"],
    *,
    steps: int = 200,
    learning_rate: float = 4.0,
    penalty_weight: float = 1e-3,
    n_points: int = 200,
    noise_px: float = 1.0,
    image_size: tuple[float, float] = (640.0, 480.0),
) -> tuple[Float[Array, "T M 2"], Float[Array, " T"]]:
    """Gradient descent (Adam, step `learning_rate` px) of the sphere-image positions on
    `log layout_error + penalty_weight · layout_penalty`, the radii fixed.

    **Returns:** `(trajectory, errors)`: positions and `layout_error` after each step, the start
    first (`steps + 1` entries).
    """

    def objective(uv):
        err = layout_error(K, uv, rho, n_points, noise_px)
        return jnp.log(err) + penalty_weight * layout_penalty(uv, rho, image_size), err

    grad = jax.value_and_grad(objective, has_aux=True)
    b1, b2, eps = 0.9, 0.999, 1e-8

    def step(carry, t):
        uv, m, v = carry
        (_, err), g = grad(uv)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        m_hat = m / (1 - b1**t)
        v_hat = v / (1 - b2**t)
        uv_next = uv - learning_rate * m_hat / (jnp.sqrt(v_hat) + eps)
        return (uv_next, m, v), (uv, err)

    zeros = jnp.zeros_like(uv0)
    ts = jnp.arange(1, steps + 1, dtype=uv0.dtype)
    (uv_last, _, _), (path, errs) = jax.lax.scan(step, (uv0, zeros, zeros), ts)
    last_err = layout_error(K, uv_last, rho, n_points, noise_px)
    return (
        jnp.concatenate([path, uv_last[None]], axis=0),
        jnp.concatenate([errs, last_err[None]]),
    )


# --- Monte-Carlo comparisons of the estimators ------------------------------------------------

ESTIMATORS = ("ICP (paper)", "OVP (paper)", "ICP", "OVP", "CPP", "dual", "refined")
"""The estimators `estimate_all` runs: the paper's algorithm (`planes="first"`), jaxcal's
default linear methods (every support plane), the two baselines, and `refine=True` (from ICP)."""


def estimate_all(points, mask=None, estimators=ESTIMATORS):
    """K and status of every estimator for a batch of rigs `(B, V, S, N, 2)`.

    **Returns:** `{name: (K (B, 3, 3), status (B,))}` as NumPy arrays.
    """
    import numpy as np

    from .._calibrate import calibrate_batch
    from ..baselines import calibrate_batch as baseline_batch

    calls = {
        "ICP (paper)": lambda: calibrate_batch(points, mask, method="icp", planes="first"),
        "OVP (paper)": lambda: calibrate_batch(points, mask, method="ovp", planes="first"),
        "ICP": lambda: calibrate_batch(points, mask, method="icp"),
        "OVP": lambda: calibrate_batch(points, mask, method="ovp"),
        "CPP": lambda: baseline_batch(points, mask, method="cpp"),
        "dual": lambda: baseline_batch(points, mask, method="dual"),
        "refined": lambda: calibrate_batch(points, mask, refine=True),
    }
    out = {}
    for name in estimators:
        cal = calls[name]()
        out[name] = (np.asarray(cal.K), np.asarray(cal.status))
    return out


RETURNED = (0, 8)
"""Statuses whose estimates count in `summarise`: OK and UNDETERMINED (the refinement's flag
for a relative σ of f above 5 %: the estimate is returned, only its precision is poor; leaving
those trials out would select the lucky ones and bias the statistics)."""


def summarise(K_est, status, K_true, ok_statuses=RETURNED):
    """Per parameter `(fx, fy, skew, u0, v0)`: mean, standard deviation, mean absolute error
    (pixels), RMSE, percentage error `100 · mean |est − true| / |true|`, over the trials with a
    status in `ok_statuses` (default `RETURNED`); and the fraction of such trials.

    **Returns:** a dict of `(5,)` NumPy arrays and `"success"` (a float).
    """
    import numpy as np

    K_true = np.asarray(K_true)
    ok = np.isin(np.asarray(status), ok_statuses)
    idx = ([0, 1, 0, 0, 1], [0, 1, 1, 2, 2])
    est = np.asarray(K_est)[ok][:, idx[0], idx[1]]
    true = K_true[idx]
    err = est - true
    if est.shape[0] == 0:
        nan = np.full(5, np.nan)
        return dict(mean=nan, std=nan, mae=nan, rmse=nan, percent=nan, success=0.0)
    return dict(
        mean=est.mean(0),
        std=est.std(0),
        mae=np.abs(err).mean(0),
        rmse=np.sqrt((err**2).mean(0)),
        percent=100 * np.abs(err).mean(0) / np.abs(true),
        success=float(ok.mean()),
    )
