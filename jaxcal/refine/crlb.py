"""The Cramér–Rao bound of the intrinsics (and k1, k2) for a true rig and pixel noise."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ..geometry.ellipse import fit_ellipse_geometric
from ..geometry.sphere import contour_samples
from .refine import Layout, RefineData, camera_covariance


class CramerRao(eqx.Module):
    """Cramér–Rao bound of the camera parameters for a true rig and pixel noise."""

    std: dict[str, Float[Array, ""]]
    """1-σ bound of each estimated parameter (`PARAMETER_NAMES`)."""
    cov: Float[Array, "n n"]
    """The bound on the covariance of those, in `PARAMETER_NAMES` order."""
    names: tuple[str, ...] = eqx.field(static=True)


def crlb(
    K: Float[Array, "3 3"],
    centres: Float[Array, "V S 3"],
    radii: Float[Array, " S"] | float = 1.0,
    n_points: int = 200,
    noise_px: float = 1.0,
    dist: Float[Array, "2"] | None = None,
    *,
    distortion: bool = False,
    constraints: tuple[str, ...] = (),
    principal_point: bool = False,
    K_known: bool = False,
) -> CramerRao:
    """The Cramér–Rao bound of the intrinsics (and k1, k2) for a true rig and pixel noise.

    Point-normal information of `n_points` contour points per sphere image, equally spaced
    around each contour circle (as `synth.contour_samples`), with isotropic Gaussian noise of
    `noise_px` pixels, every sphere centre free. `distortion`: k1, k2 are estimated too;
    `constraints`, `principal_point` (known) and `K_known` fix parts of K as in `calibrate`.
    jit-able and differentiable (e.g. by the sphere layout).
    """
    dtype = K.dtype
    n_views, n_spheres = centres.shape[:2]
    radii = jnp.broadcast_to(jnp.asarray(radii, dtype), (n_spheres,))
    dist = jnp.zeros(2, dtype) if dist is None else jnp.asarray(dist, dtype)
    points = contour_samples(
        jax.random.PRNGKey(0), K, centres, radii, n_points, noise_px=0.0, dist=dist
    )
    m = n_views * n_spheres
    q = (centres / radii[None, :, None]).reshape(m, 3)
    layout = Layout.make(constraints, principal_point, K_known, distortion, per_point=True)
    fits = jax.vmap(fit_ellipse_geometric)(points.reshape(m, n_points, 2))
    data = RefineData(
        points.reshape(m, n_points, 2),
        jnp.ones((m, n_points), dtype),
        jnp.ones(m, bool),
        fits,
        q,
        K,
        dist,
    )
    y = jnp.zeros(layout.size + 3 * m, dtype)
    cov = noise_px**2 * camera_covariance(y, data, layout)
    names = layout.estimated
    std = {name: jnp.sqrt(cov[i, i]) for i, name in enumerate(names)}
    return CramerRao(std, cov, names)
