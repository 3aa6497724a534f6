"""Residual-based quality check: do the contours fit the sphere model under the calibrated K?

Each sphere image has its own noise reference, the geometric (Sampson) ellipse fit of its
points: 5 free parameters. Under the calibrated model the same points are explained by a sphere
image, 3 parameters (its centre in radius units) given the shared K. If the contours are
sphere images with independent isotropic pixel noise σ, the excess

    e = (SSR_calibrated − SSR_ellipse) / σ̂²,   σ̂² = SSR_ellipse / (n − 5)

is approximately χ² with 2 degrees of freedom per image when K and the centres are the maximum
likelihood ones (a nested-model likelihood-ratio statistic), somewhat more after the linear
start, whose K is not the ML one. A sphere matched to the wrong contour, or an object that is
not a sphere (an ellipse not elongated along its radial direction under K), makes it large.
Every quantity is a per-image sum of elementwise terms: no extra solve beyond the 3-step
Gauss–Newton ellipse fit.
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from .geometry.conic import sampson_distance
from .geometry.ellipse import ContourMoments, fit_ellipse_from_direct, fit_ellipse_geometric
from .geometry.sphere import sphere_conic

POOR_FIT_THRESHOLD = 60.0
"""An image is flagged `POOR_FIT` when its excess `e` exceeds this. χ²₂ exceeds 60 with
probability e^(−30) ≈ 1e-13; the linear start inflates the statistic (its K is not the ML one),
so the threshold is set from a Monte Carlo over good rigs (tests/test_hardening.py): with it a
correct rig is flagged with probability ≪ 1 %."""

NOISE_FLOOR_PX = {jnp.dtype("float32"): 0.05, jnp.dtype("float64"): 1e-3}
"""Lower bound on σ̂ (pixels), by dtype: noise-free contours would otherwise make rounding
errors of the calibration look like misfit."""


def ellipse_ssr(points: Float[Array, "N 2"], use: Bool[Array, " N"]) -> Float[Array, ""]:
    """Sum of squared Sampson distances (pixels²) of a contour's used points to their own
    geometric ellipse fit: one Gauss–Newton step from the direct fit, which converges
    quadratically (measured on 9,216 sphere images at 0.5 px: within 3e-5 σ² of three steps,
    at half their cost; the direct fit alone is up to 0.5 σ² above)."""
    return fit_ellipse_geometric(points, use, steps=1).ssr_px


def sphere_ssr(
    q: Float[Array, "3"],
    points: Float[Array, "N 2"],
    use: Bool[Array, " N"],
    K: Float[Array, "3 3"],
) -> Float[Array, ""]:
    """Sum of squared Sampson distances (pixels²) of the used points to the sphere image of the
    centre `q` (radius units) under `K`."""
    d = jnp.where(use, sampson_distance(sphere_conic(q, 1.0, K), points), 0.0)
    return jnp.sum(d * d)


def fit_excess(
    ssr_model: Float[Array, "*M"], ssr_ellipse: Float[Array, "*M"], count: Float[Array, "*M"]
) -> Float[Array, "*M"]:
    """The excess `(SSR_model − SSR_ellipse) / σ̂²` of every sphere image (0 where unusable).

    σ̂² is the image's own ellipse-fit variance `SSR_ellipse / (n − 5)`, floored at
    `NOISE_FLOOR_PX` for the dtype.
    """
    floor = NOISE_FLOOR_PX.get(jnp.dtype(ssr_model.dtype), 1e-3)
    sigma2 = jnp.maximum(ssr_ellipse / jnp.maximum(count - 5, 1.0), floor**2)
    excess = (ssr_model - ssr_ellipse) / sigma2
    return jnp.where(jnp.isfinite(excess) & (count >= 5), excess, 0.0)


def per_image_ellipse_ssr(
    points: Float[Array, "V S N 2"],
    use: Bool[Array, "V S N"],
    moments: ContourMoments | None = None,
    conics: Float[Array, "V S 3 3"] | None = None,
) -> Float[Array, "V S"]:
    """`ellipse_ssr` of every sphere image of a rig; from the images' `moments` and direct
    fits `conics` of the used points where the caller has them (`prepare_sphere_images`:
    measured, the fit then takes 45 % of its time from the points alone)."""
    if moments is None or conics is None:
        return jax.vmap(jax.vmap(ellipse_ssr))(points, use)

    def one(points, use, moments, conic):
        return fit_ellipse_from_direct(points, use, moments, conic, steps=1).ssr_px

    return jax.vmap(jax.vmap(one))(points, use, moments, conics)
