"""ICP / OVP constraints on ω and ω → K, against NumPy linear algebra on exact geometry.

The oracles are built here from the definitions: ω = K⁻ᵀK⁻¹ by `numpy.linalg.inv`, sphere image
conics K⁻ᵀ(q qᵀ − (qᵀq − 1) I)K⁻¹, vanishing lines K⁻ᵀX, and imaged circular points K(e₁ ± i e₂)
of planes with orthonormal e₁, e₂. Cameras and layouts come from `tests/helpers.py`, expressed in
a normalised pixel frame (scale 1/600) as the calibration uses them.
"""

import itertools

import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal._linear import (
    icp_rows,
    intrinsics_from_omega,
    linear_constraints,
    omega_basis,
    omega_from_vector,
    omega_row,
    ovp_rows,
    pair_indices,
    solve_omega,
    vanishing_lines_all,
    vanishing_lines_first,
)

DTYPES = [np.float32, np.float64]
RTOL = {np.float32: 1e-4, np.float64: 1e-10}
FRAME = np.diag([1 / 600, 1 / 600, 1.0])  # pixels → a well-conditioned frame

_omega_row = jax.jit(jax.vmap(omega_row))
_omega_from_vector = jax.jit(jax.vmap(omega_from_vector))
_intrinsics = jax.jit(jax.vmap(intrinsics_from_omega))
_icp_rows = jax.jit(jax.vmap(icp_rows))
_ovp_rows = jax.jit(jax.vmap(ovp_rows))
_ovp_rows_at = jax.jit(jax.vmap(ovp_rows))
_solve = jax.jit(solve_omega)


# --- independent NumPy geometry -------------------------------------------------------------


def np_row(x, y):
    """Coefficients of xᵀ ω y in (ω11, ω12, ω22, ω13, ω23, ω33), by differentiating the form."""
    pairs = [(0, 0), (0, 1), (1, 1), (0, 2), (1, 2), (2, 2)]
    return np.array([x[i] * y[j] + (x[j] * y[i] if i != j else 0) for i, j in pairs])


def np_omega(K):
    Ki = np.linalg.inv(K)
    return Ki.T @ Ki


def vec(omega):
    """(ω11, ω12, ω22, ω13, ω23, ω33) of a symmetric matrix."""
    return omega[[0, 0, 1, 0, 1, 2], [0, 1, 1, 2, 2, 2]]


def np_conic(X, K):
    Ki = np.linalg.inv(K)
    C = Ki.T @ (np.outer(X, X) - (X @ X - 1) * np.eye(3)) @ Ki
    return C / np.linalg.norm(C)


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def same_direction(a, b):
    """|sin| of the angle between homogeneous vectors (0 when equal up to scale and sign)."""
    a, b = unit(np.asarray(a, np.float64)), unit(np.asarray(b, np.float64))
    return np.linalg.norm(np.cross(a, b), axis=-1)


def cameras(seed, n, kind="free"):
    """n cameras from helpers.random_K in the normalised frame; kinds as in omega_basis."""
    rng = np.random.default_rng(seed)
    Ks = []
    for _ in range(n):
        K = helpers.random_K(rng)
        if kind in ("zero_skew", "unit_aspect"):
            K[0, 1] = 0.0
        if kind == "unit_aspect":
            K[1, 1] = K[0, 0]
        K = FRAME @ K
        Ks.append(K)
    return np.array(Ks)


def circular_point_rows(K, normals):
    """Two real rows (Re, Im of Iᵀ ω I) per plane, I = K (e1 + i e2), e1 ⊥ e2 ⊥ normal."""
    rows = []
    for n in normals:
        e1 = unit(np.cross(n, [0.3, -0.5, 0.8]))
        e2 = np.cross(n, e1)
        re, im = K @ e1, K @ e2
        # (re + i im)ᵀ ω (re + i im) = reᵀωre − imᵀωim + 2i reᵀωim
        rows += [np_row(re, re) - np_row(im, im), np_row(re, im)]
    return np.array(rows)


# --- ω as a vector --------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_omega_row_is_the_bilinear_form(dtype):
    rng = np.random.default_rng(0)
    x, y, w = (rng.normal(size=(64, k)).astype(dtype) for k in (3, 3, 6))
    rows = np.asarray(_omega_row(x, y), np.float64)
    omega = np.asarray(_omega_from_vector(w), np.float64)
    form = np.einsum("bi,bij,bj->b", x.astype(np.float64), omega, y.astype(np.float64))
    np.testing.assert_allclose(np.sum(rows * w, axis=-1), form, rtol=RTOL[dtype], atol=RTOL[dtype])
    np.testing.assert_allclose(
        rows, np.array([np_row(a, b) for a, b in zip(x, y, strict=True)]), rtol=RTOL[dtype]
    )
    assert _omega_row(x, y).dtype == dtype and _omega_from_vector(w).dtype == dtype


def test_omega_from_vector_round_trip():
    w = np.random.default_rng(1).normal(size=(16, 6))
    omega = np.asarray(_omega_from_vector(w))
    np.testing.assert_array_equal(omega, np.swapaxes(omega, -1, -2))
    np.testing.assert_array_equal(np.array([vec(o) for o in omega]), w)


def test_omega_row_symmetric_in_its_arguments():
    x, y = np.random.default_rng(2).normal(size=(2, 16, 3))
    np.testing.assert_allclose(
        np.asarray(_omega_row(x, y)), np.asarray(_omega_row(y, x)), rtol=1e-15
    )


# --- constraints ----------------------------------------------------------------------------

CONSTRAINT_SETS = [(), ("zero_skew",), ("unit_aspect",), ("unit_aspect", "zero_skew")]


def in_span(basis, w):
    """Relative residual of the least-squares fit of w by the columns of basis."""
    theta = np.linalg.lstsq(basis, w, rcond=None)[0]
    return np.linalg.norm(basis @ theta - w) / np.linalg.norm(w)


@pytest.mark.parametrize("pp", [False, True], ids=["pp_free", "pp_known"])
@pytest.mark.parametrize("constraints", CONSTRAINT_SETS, ids="+".join)
def test_omega_basis_spans_the_constrained_omegas(constraints, pp):
    basis = omega_basis(constraints, pp)
    square = "unit_aspect" in constraints
    k = 6 - (2 if square else 1 if "zero_skew" in constraints else 0) - (2 if pp else 0)
    assert basis.shape == (6, k)
    assert np.linalg.matrix_rank(basis) == k
    kind = "unit_aspect" if square else "zero_skew" if constraints else "free"

    def obeying(seed):
        Ks = cameras(seed, 8, kind)
        if pp:
            Ks[:, :2, 2] = 0.0  # the principal point at the frame's origin
        return Ks

    for K in obeying(3):
        assert in_span(basis, vec(np_omega(K))) < 1e-12
    # Breaking any one imposed constraint leaves the span.
    breaks = []
    if constraints:
        breaks.append(lambda K: K.__setitem__((0, 1), 0.01))
    if square:
        breaks.append(lambda K: K.__setitem__((1, 1), 1.1 * K[0, 0]))
    if pp:
        breaks.append(lambda K: K.__setitem__((slice(0, 2), 2), [0.05, -0.03]))
    for spoil in breaks:
        for K in obeying(4):
            spoil(K)
            assert in_span(basis, vec(np_omega(K))) > 1e-4


def test_omega_basis_rejects_unknown_constraints():
    with pytest.raises(ValueError, match="unknown constraint"):
        omega_basis(("square_pixels",), False)


# --- ω → K ----------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES)
def test_intrinsics_from_omega_any_scale_and_sign(dtype):
    Ks = cameras(5, 32)
    scales = np.random.default_rng(6).uniform(0.1, 10.0, 32) * np.where(np.arange(32) % 2, -1, 1)
    omegas = np.stack([s * np_omega(K) for s, K in zip(scales, Ks, strict=True)]).astype(dtype)
    K, ok = _intrinsics(omegas)
    assert K.dtype == dtype
    assert np.all(np.asarray(ok))
    np.testing.assert_allclose(
        np.asarray(K, np.float64), Ks, rtol=RTOL[dtype] * 10, atol=RTOL[dtype] * 10
    )


def test_intrinsics_from_omega_in_pixels():
    rng = np.random.default_rng(7)
    Ks = np.stack([helpers.random_K(rng) for _ in range(8)])
    K, ok = _intrinsics(np.stack([np_omega(k) for k in Ks]))
    assert np.all(np.asarray(ok))
    np.testing.assert_allclose(np.asarray(K), Ks, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize(
    "signature", [(1, 1, -1), (1, -1, 1), (-1, 1, 1), (1, -1, -1)], ids=["++-", "+-+", "-++", "+--"]
)
def test_intrinsics_from_omega_flags_indefinite_omega(signature):
    Ks = cameras(8, 8)
    omegas = []
    for K in Ks:
        Ki = np.linalg.inv(K)
        omegas.append(Ki.T @ np.diag(signature).astype(float) @ Ki)
    K, ok = _intrinsics(np.stack(omegas))
    assert not np.any(np.asarray(ok))
    assert np.all(np.isfinite(np.asarray(K)))


def test_intrinsics_from_omega_derivative():
    K0 = cameras(9, 1)[0]
    omega = np_omega(K0)
    f = jax.jit(lambda o: intrinsics_from_omega(o)[0])
    jac_fwd = np.asarray(jax.jacfwd(f)(omega))
    jac_rev = np.asarray(jax.jacrev(f)(omega))
    h = 1e-6
    fd = np.zeros((3, 3, 3, 3))
    for i, j in itertools.product(range(3), range(3)):
        e = np.zeros((3, 3))
        e[i, j] = h
        fd[..., i, j] = (np.asarray(f(omega + e)) - np.asarray(f(omega - e))) / (2 * h)
    scale = np.max(np.abs(fd))
    np.testing.assert_allclose(jac_fwd, fd, atol=1e-6 * scale)
    np.testing.assert_allclose(jac_rev, fd, atol=1e-6 * scale)


# --- solving for ω --------------------------------------------------------------------------


def normalised_vec(omega):
    w = vec(omega)
    w = w / np.linalg.norm(w)
    return w * np.sign(w[-1])


@pytest.mark.parametrize(
    "kind, constraints, pp, n_planes",
    [
        ("free", (), False, 3),
        ("zero_skew", ("zero_skew",), False, 2),
        ("unit_aspect", ("unit_aspect",), False, 2),
        ("zero_skew", ("zero_skew",), True, 1),
    ],
)
def test_solve_omega_exact_rows(kind, constraints, pp, n_planes):
    """The fewest planes that fix ω under each constraint set recover it exactly."""
    rng = np.random.default_rng(10)
    basis = omega_basis(constraints, pp)
    for K in cameras(11, 6, kind):
        if pp:
            K[:2, 2] = 0.0
        rows = circular_point_rows(K, unit(rng.normal(size=(n_planes, 3))))
        assert np.max(np.abs(rows @ vec(np_omega(K)))) < 1e-12  # the oracle itself
        omega, determined = _solve(rows, np.ones(len(rows)), basis)
        assert bool(determined)
        np.testing.assert_allclose(
            normalised_vec(np.asarray(omega)), normalised_vec(np_omega(K)), atol=1e-9
        )


def test_solve_omega_ignores_rows_of_weight_zero():
    rng = np.random.default_rng(12)
    K = cameras(13, 1)[0]
    rows = circular_point_rows(K, unit(rng.normal(size=(3, 3))))
    garbage = rng.normal(size=(4, 6))
    weights = np.r_[np.ones(6), np.zeros(4)]
    omega, determined = _solve(np.r_[rows, garbage], weights, np.eye(6))
    assert bool(determined)
    np.testing.assert_allclose(
        normalised_vec(np.asarray(omega)), normalised_vec(np_omega(K)), atol=1e-9
    )


def test_solve_omega_too_few_rows_not_determined():
    rng = np.random.default_rng(14)
    K = cameras(15, 1)[0]
    rows = circular_point_rows(K, unit(rng.normal(size=(2, 3))))  # 4 rows, 5 unknowns
    _, determined = _solve(rows, np.ones(4), np.eye(6))
    assert not bool(determined)


def test_solve_omega_grad_finite():
    rng = np.random.default_rng(16)
    K = cameras(17, 1)[0]
    rows = circular_point_rows(K, unit(rng.normal(size=(4, 3)))) + 1e-3 * rng.normal(size=(8, 6))
    g = jax.jit(jax.grad(lambda r: solve_omega(r, jnp.ones(8), jnp.eye(6))[0][0, 0]))(rows)
    assert np.all(np.isfinite(np.asarray(g)))


# --- rows from sphere images ------------------------------------------------------------------


@pytest.fixture(scope="module")
def scene():
    """Two views of three unit spheres (helpers layout), conics in the normalised frame."""
    rng = np.random.default_rng(18)
    K_pix = helpers.random_K(rng)
    X = helpers.random_layout(rng, K_pix, 2, 3)
    K = FRAME @ K_pix
    conics = np.array([[np_conic(x, K) for x in view] for view in X])
    return K, X, conics


def test_icp_and_ovp_rows_vanish_on_the_true_omega(scene):
    K, X, conics = scene
    Xf, Cf = X.reshape(-1, 3), conics.reshape(-1, 3, 3)
    lines = unit(Xf @ np.linalg.inv(K))  # K⁻ᵀ X as row vectors
    w = vec(np_omega(K))
    w = w / np.linalg.norm(w)
    rows, meets = _icp_rows(lines, Cf)
    assert not np.any(np.asarray(~meets))
    assert np.max(np.abs(np.asarray(rows) @ w)) < 1e-10
    # the (re, im) pair is normalised together: invariant to the complex scale of I
    np.testing.assert_allclose(np.linalg.norm(np.asarray(rows), axis=(-2, -1)), 1.0, rtol=1e-12)
    rows = np.asarray(_ovp_rows(lines, Cf))
    assert np.max(np.abs(rows @ w)) < 1e-10
    assert np.all(np.linalg.matrix_rank(rows, tol=1e-6) == 2)  # two different constraints
    # OVP at given points of the line: the vanishing points K (X_a × X_b) of the other spheres.
    others = [[b for b in range(6) if b != a][:2] for a in range(6)]
    points = np.array([[K @ np.cross(Xf[a], Xf[b]) for b in bs] for a, bs in enumerate(others)])
    rows = np.asarray(_ovp_rows_at(lines, Cf, points))
    assert np.max(np.abs(rows @ w)) < 1e-10


def test_vanishing_lines_all_exact(scene):
    K, X, conics = scene
    lines, ok = jax.jit(vanishing_lines_all)(conics.reshape(-1, 3, 3), np.ones(6, bool))
    assert np.all(np.asarray(ok))
    assert np.max(same_direction(lines, X.reshape(-1, 3) @ np.linalg.inv(K))) < 1e-9


def test_vanishing_lines_all_with_invalid_images(scene):
    K, X, conics = scene
    valid = np.array([True, False, True, True, False, True])
    lines, ok = jax.jit(vanishing_lines_all)(conics.reshape(-1, 3, 3), valid)
    np.testing.assert_array_equal(np.asarray(ok), valid)
    truth = X.reshape(-1, 3) @ np.linalg.inv(K)
    assert np.max(same_direction(np.asarray(lines)[valid], truth[valid])) < 1e-9
    # One valid sphere image left with only one partner: no line through one point.
    valid = np.array([True, True, False, False, False, False])
    _, ok = jax.jit(vanishing_lines_all)(conics.reshape(-1, 3, 3), valid)
    assert not np.any(np.asarray(ok))


def test_vanishing_lines_first_exact(scene):
    K, X, conics = scene
    lines, points, ok = jax.jit(vanishing_lines_first)(conics, np.ones((2, 3), bool))
    assert np.all(np.asarray(ok))
    assert np.max(same_direction(lines, X[:, 0] @ np.linalg.inv(K))) < 1e-9
    v12 = np.cross(X[:, 0], X[:, 1]) @ K.T
    v13 = np.cross(X[:, 0], X[:, 2]) @ K.T
    assert np.max(same_direction(np.asarray(points)[:, 0], v12)) < 1e-9
    assert np.max(same_direction(np.asarray(points)[:, 1], v13)) < 1e-9
    valid = np.array([[True, True, False], [True, True, True]])
    _, _, ok = jax.jit(vanishing_lines_first)(conics, valid)
    np.testing.assert_array_equal(np.asarray(ok), [False, True])


_linear_constraints = jax.jit(linear_constraints, static_argnames=("method", "planes"))


@pytest.mark.parametrize("method, planes, expected", [("icp", "all", 6), ("ovp", "first", 2)])
def test_linear_constraints_rows_vanish_on_the_true_omega(scene, method, planes, expected):
    """Two unit rows per support plane (every sphere image's, or each view's first)."""
    K, _, conics = scene
    rows, weights, n_planes = _linear_constraints(
        conics, np.ones((2, 3), bool), method=method, planes=planes
    )
    assert int(n_planes) == expected
    assert np.sum(np.asarray(weights)) == 2 * expected
    w = vec(np_omega(K))
    used = np.asarray(weights) > 0
    assert np.max(np.abs(np.asarray(rows)[used] @ (w / np.linalg.norm(w)))) < 1e-10


def test_linear_constraints_rejects_unknown_options(scene):
    _, _, conics = scene
    with pytest.raises(ValueError, match="method"):
        linear_constraints(conics, np.ones((2, 3), bool), "dlt", "all")
    with pytest.raises(ValueError, match="planes"):
        linear_constraints(conics, np.ones((2, 3), bool), "icp", "some")


def test_pair_indices():
    for n in (0, 1, 2, 5, 9):
        expected = np.array(list(itertools.combinations(range(n), 2))).reshape(-1, 2)
        np.testing.assert_array_equal(pair_indices(n).reshape(-1, 2), expected)
