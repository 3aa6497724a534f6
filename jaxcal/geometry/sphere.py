"""The sphere imaging model: sphere → tangent cone → image conic, and back.

Frames: the camera frame has its origin at the camera centre, x right, y down, z forward (OpenCV).
A sphere of centre `X` and radius `r` is written in radius units, `q = X / r`. Its tangent cone
from the camera centre is `dᵀ Q d = 0` with `Q = q qᵀ − (qᵀq − 1) I` (positive inside), its
image conic `C ∝ K⁻ᵀ Q K⁻¹`, and its half-angle `α` has `sin α = 1 / |q|` (derived in DESIGN).
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from .algebra import (
    cubic_real_roots,
    det3,
    null_vector3,
    pencil_cubic,
    safe_div,
    safe_sqrt,
    solve3,
)
from .distortion import project
from .homogeneous import normalize_conic


def inverse_intrinsics(K: Float[Array, "3 3"]) -> Float[Array, "3 3"]:
    """Inverse of an upper-triangular `K = [[fx, s, u0], [0, fy, v0], [0, 0, 1]]`, closed form."""
    fx, s, u0, fy, v0 = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    zero, one = jnp.zeros_like(fx), jnp.ones_like(fx)
    return jnp.array(
        [
            [1 / fx, -s / (fx * fy), (s * v0 - u0 * fy) / (fx * fy)],
            [zero, 1 / fy, -v0 / fy],
            [zero, zero, one],
        ]
    )


def cone_matrix(q: Float[Array, "3"]) -> Float[Array, "3 3"]:
    """Tangent cone `Q = q qᵀ − (qᵀq − 1) I` of the unit sphere centred at `q` (camera frame)."""
    return jnp.outer(q, q) - (q @ q - 1) * jnp.eye(3, dtype=q.dtype)


def sphere_conic(
    centre: Float[Array, "3"], radius: Float[Array, ""] | float, K: Float[Array, "3 3"]
) -> Float[Array, "3 3"]:
    """Normalised image conic of a sphere (centre in the camera frame, same units as `radius`)."""
    k_inv = inverse_intrinsics(K)
    return normalize_conic(k_inv.T @ cone_matrix(centre / radius) @ k_inv)


@jax.custom_jvp
def _simple_eigenpair(cone: Float[Array, "3 3"]) -> tuple[Float[Array, ""], Float[Array, "3"]]:
    """The largest eigenvalue of a symmetric 3 × 3 matrix whose other two are close or equal,
    and its unit eigenvector: the cubic's largest root and the null vector of `Q − λ I`.

    The derivative is first-order perturbation of a simple eigenpair (`dλ = vᵀ dQ v`,
    `dv = −(Q − λ I + v vᵀ)⁻¹ (I − v vᵀ) dQ v`), not the closed form's own: that passes through
    the cubic's near-double root, where rounding decides the branch (XLA's CPU backend gave a
    wrong derivative under `jit(vmap(jacrev))` on one CPU and not another).
    """
    eye = jnp.eye(3, dtype=cone.dtype)
    roots, _ = cubic_real_roots(pencil_cubic(cone, eye))
    lam = jnp.max(roots)
    return lam, null_vector3(cone - lam * eye)


@_simple_eigenpair.defjvp
def _simple_eigenpair_jvp(primals, tangents):
    (cone,), (cone_dot,) = primals, tangents
    lam, v = _simple_eigenpair(cone)
    cone_dot = 0.5 * (cone_dot + cone_dot.T)
    w = cone_dot @ v
    lam_dot = v @ w
    eye = jnp.eye(3, dtype=cone.dtype)
    v_dot = -solve3(cone - lam * eye + jnp.outer(v, v), w - lam_dot * v)
    return (lam, v), (lam_dot, v_dot)


def cone_from_conic(
    conic: Float[Array, "3 3"], K: Float[Array, "3 3"]
) -> tuple[Float[Array, "3"], Float[Array, ""]]:
    """Axis and half-angle of the right circular cone whose image through `K` is `conic`.

    `Q̂ = Kᵀ C K` has one eigenvalue `λ₁` of one sign (its eigenvector is the axis) and two of
    the other (equal without noise): `tan² α = −λ₁ / mean(λ₂, λ₃) = −2 λ₁ / (tr Q̂ − λ₁)`.
    `λ₁` is the largest root of the characteristic cubic and the axis the null vector of
    `Q̂ − λ₁ I`, in closed form: no eigensolver, and no derivative through the repeated pair.

    **Returns:**

    `(axis, alpha)`: the unit axis in the camera frame (z > 0) and the half-angle in radians.
    """
    cone = K.T @ conic @ K
    cone = cone / jnp.sqrt(jnp.sum(cone**2))
    # With det > 0 the single eigenvalue is the positive (largest) one.
    cone = jnp.where(det3(cone) > 0, cone, -cone)
    lam, axis = _simple_eigenpair(cone)
    axis = jnp.where(axis[2] < 0, -axis, axis)
    tan2 = safe_div(-2 * lam, jnp.trace(cone) - lam)
    alpha = jnp.arctan(safe_sqrt(tan2))
    return axis, alpha


def centre_from_conic(
    conic: Float[Array, "3 3"], K: Float[Array, "3 3"], radius: Float[Array, ""] | float = 1.0
) -> Float[Array, "3"]:
    """Sphere centre in the camera frame from its image conic: `X = (r / sin α) · axis`.

    Not the paper's Eq. (40), which takes the distance to the tangent circle for the distance to
    the centre (DESIGN, "Sphere centres").
    """
    axis, alpha = cone_from_conic(conic, K)
    return safe_div(radius, jnp.sin(alpha)) * axis


def contour_points(
    centre: Float[Array, "3"],
    radius: Float[Array, ""] | float,
    angles: Float[Array, " N"],
) -> Float[Array, "N 3"]:
    """Points of the occluding contour of a sphere, in the camera frame.

    The contour is the circle where the tangent cone touches the sphere: in the plane normal to
    `X` at distance `(|X|² − r²) / |X|` from the camera centre, of radius `r √(|X|² − r²) / |X|`.
    `angles` (radians) place the points around it, starting from the direction of the camera's
    x axis projected onto that plane.
    """
    dist = jnp.sqrt(centre @ centre)
    axis = centre / dist
    tangent_len2 = dist**2 - radius**2
    circle_centre = axis * tangent_len2 / dist
    circle_radius = radius * jnp.sqrt(tangent_len2) / dist
    e1 = jnp.array([1.0, 0.0, 0.0], dtype=centre.dtype) - axis[0] * axis
    e1 = e1 / jnp.sqrt(e1 @ e1)
    e2 = jnp.cross(axis, e1)
    return circle_centre[None] + circle_radius * (
        jnp.cos(angles)[:, None] * e1[None] + jnp.sin(angles)[:, None] * e2[None]
    )


def contour_samples(
    key: PRNGKeyArray,
    K: Float[Array, "3 3"],
    centres: Float[Array, "V S 3"],
    radii: Float[Array, " S"] | float = 1.0,
    n_points: int = 200,
    *,
    noise_px: float | Float[Array, ""] = 0.0,
    dist: Float[Array, "2"] | None = None,
) -> Float[Array, "V S N 2"]:
    """Pixel samples of every sphere's occluding contour, equally spaced around the contour
    circle from a random start, projected through `K` and radial distortion `dist` (OpenCV
    model), plus isotropic Gaussian pixel noise of standard deviation `noise_px`."""
    n_views, n_spheres = centres.shape[:2]
    radii = jnp.broadcast_to(jnp.asarray(radii, K.dtype), (n_spheres,))
    k_phase, k_noise = jax.random.split(key)
    phase = jax.random.uniform(k_phase, (n_views, n_spheres), K.dtype, 0, 2 * jnp.pi)
    steps = jnp.arange(n_points, dtype=K.dtype) * (2 * jnp.pi / n_points)

    def one(centre, radius, ph):
        return project(contour_points(centre, radius, ph + steps), K, dist)

    per_view = jax.vmap(one, in_axes=(0, 0, 0))
    points = jax.vmap(per_view, in_axes=(0, None, 0))(centres, radii, phase)
    noise = jax.random.normal(k_noise, points.shape, K.dtype)
    return points + noise_px * noise
