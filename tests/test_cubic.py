"""Closed-form cubic roots, 3 × 3 helpers and the symmetric 3 × 3 eigensolver, against NumPy
and finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.geometry.algebra import (
    adjugate3,
    cubic_real_roots,
    det3,
    null_vector3,
    pencil_cubic,
    symmetric_eigh3,
)

DTYPES = [np.float32, np.float64]
EPS = {np.float32: float(np.finfo(np.float32).eps), np.float64: float(np.finfo(np.float64).eps)}

_roots_batch = jax.jit(jax.vmap(cubic_real_roots))
_PAD = 64


def _roots(coeffs):
    """Batched roots, padded to one batch size so that each dtype compiles once."""
    n = coeffs.shape[0]
    assert n <= _PAD
    filler = jnp.broadcast_to(jnp.asarray([-6.0, 11.0, -6.0, 1.0], coeffs.dtype), (_PAD - n, 4))
    roots, three_real = _roots_batch(jnp.concatenate([coeffs, filler]))
    return roots[:n], three_real[:n]


_roots_only = lambda c: cubic_real_roots(c)[0]  # noqa: E731
_one_roots = jax.jit(cubic_real_roots)
_one_jacfwd = jax.jit(jax.jacfwd(_roots_only))
_one_jacrev = jax.jit(jax.jacrev(_roots_only))


def _coeffs(roots, scale=1.0):
    """Lowest-degree-first coefficients of `scale · Π (x − rᵢ)` (real for conjugate pairs)."""
    return np.real(scale * np.poly(roots))[::-1].copy()


def _np_real_roots(coeffs):
    """Real roots by numpy.roots (companion-matrix eigenvalues), ascending; float64."""
    r = np.roots(np.asarray(coeffs, np.float64)[::-1])
    return np.sort(r[np.abs(r.imag) <= 1e-7 * np.maximum(1.0, np.abs(r))].real)


def _root_tolerance(coeffs, x, eps):
    """Forward error bound of a root from rounding the coefficients: eps Σ|cᵢ||x|ⁱ / |p'(x)|."""
    c = np.asarray(coeffs, np.float64)
    powers = np.abs(x)[..., None] ** np.arange(4)
    dp = c[..., 1:2] + 2 * c[..., 2:3] * x + 3 * c[..., 3:4] * x**2
    return eps * np.sum(np.abs(c)[..., None, :] * powers, axis=-1) / np.abs(dp)


def _three_real_cases(rng, n):
    roots = np.sort(rng.uniform(-5, 5, (n, 3)), axis=-1)
    # keep the roots apart: near-double roots have their own test
    roots[:, 1] = np.maximum(roots[:, 1], roots[:, 0] + 0.3)
    roots[:, 2] = np.maximum(roots[:, 2], roots[:, 1] + 0.3)
    scale = 10.0 ** rng.uniform(-3, 3, n) * rng.choice([-1.0, 1.0], n)
    return roots, np.stack([_coeffs(r, s) for r, s in zip(roots, scale, strict=True)])


def _one_real_cases(rng, n):
    real = rng.uniform(-5, 5, n)
    pair = rng.uniform(-5, 5, n) + 1j * rng.uniform(0.5, 4, n)
    scale = 10.0 ** rng.uniform(-3, 3, n) * rng.choice([-1.0, 1.0], n)
    coeffs = np.stack(
        [_coeffs([r, p, np.conj(p)], s) for r, p, s in zip(real, pair, scale, strict=True)]
    )
    return real, coeffs


@pytest.mark.parametrize("dtype", DTYPES)
def test_three_real_roots_match_numpy(dtype):
    rng = np.random.default_rng(0)
    roots, coeffs = _three_real_cases(rng, 64)
    coeffs = coeffs.astype(dtype)
    got, three_real = _roots(jnp.asarray(coeffs))
    assert got.dtype == dtype
    assert np.all(np.asarray(three_real))
    got = np.asarray(got, np.float64)
    want = np.stack([_np_real_roots(c) for c in coeffs])
    assert want.shape == (64, 3)
    assert np.all(np.diff(got, axis=-1) >= 0), "roots must be ascending"
    np.testing.assert_array_less(np.abs(got - want), 20 * _root_tolerance(coeffs, want, EPS[dtype]))
    # and against the roots the cubics were built from (an oracle independent of numpy.roots)
    np.testing.assert_array_less(
        np.abs(got - roots), 20 * _root_tolerance(coeffs, roots, EPS[dtype])
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_one_real_root_matches_numpy(dtype):
    rng = np.random.default_rng(1)
    real, coeffs = _one_real_cases(rng, 64)
    coeffs = coeffs.astype(dtype)
    got, three_real = _roots(jnp.asarray(coeffs))
    assert not np.any(np.asarray(three_real))
    got = np.asarray(got, np.float64)
    want = np.stack([_np_real_roots(c) for c in coeffs])
    assert want.shape == (64, 1)
    # the single real root, three times
    tol = np.broadcast_to(20 * _root_tolerance(coeffs, want, EPS[dtype]), got.shape)
    np.testing.assert_array_less(np.abs(got - want), tol)
    np.testing.assert_array_less(np.abs(got - real[:, None]), tol)


@pytest.mark.parametrize("gap", [1e-2, 1e-4, 1e-6])
def test_near_double_roots(gap):
    rng = np.random.default_rng(2)
    centre = rng.uniform(-3, 3, 16)
    other = centre + rng.choice([-1.0, 1.0], 16) * rng.uniform(1, 4, 16)
    roots = np.sort(np.stack([centre, centre + gap, other], axis=-1), axis=-1)
    coeffs = np.stack([_coeffs(r, s) for r, s in zip(roots, rng.uniform(0.5, 2, 16), strict=True)])
    got, three_real = _roots(jnp.asarray(coeffs))
    assert np.all(np.asarray(three_real))
    got = np.asarray(got)
    want = np.stack([_np_real_roots(c) for c in coeffs])
    tol = 20 * _root_tolerance(coeffs, roots, EPS[np.float64])
    np.testing.assert_array_less(np.abs(got - roots), tol)
    np.testing.assert_array_less(
        np.abs(want - roots), tol
    )  # the bound is realistic: numpy meets it
    # the two close roots stay distinct, in order, and `gap` apart
    assert np.all(np.diff(got, axis=-1) >= 0)
    low_pair = roots[:, 0] == centre
    close = np.where(low_pair, got[:, 1] - got[:, 0], got[:, 2] - got[:, 1])
    np.testing.assert_allclose(close, gap, rtol=0.05)


@pytest.mark.parametrize("gap", [1e-2, 1e-4, 1e-6])
def test_near_double_complex_pair(gap):
    """A complex pair `u ± i·gap` near the real axis: one real root, the far one."""
    coeffs = np.stack([_coeffs([r, 1 + 1j * gap, 1 - 1j * gap], 1.5) for r in (-2.0, 0.3, 4.0)])
    got, three_real = _roots(jnp.asarray(coeffs))
    assert not np.any(np.asarray(three_real))
    np.testing.assert_allclose(
        np.asarray(got), np.array([[-2.0] * 3, [0.3] * 3, [4.0] * 3]), atol=1e-12
    )


@pytest.mark.parametrize("dtype", DTYPES)
def test_scaled_coefficients(dtype):
    """Roots do not depend on the scale (or sign) of the coefficients."""
    top = 150 if dtype == np.float64 else 15
    scales = np.concatenate(
        [10.0 ** np.linspace(-top, top, 7), -(10.0 ** np.linspace(-top, top, 7))]
    )
    base = [np.array([1.0, 2.0, 3.0]), np.array([-0.5, 1 + 2j, 1 - 2j])]
    coeffs = np.stack([_coeffs(r, s) for r in base for s in scales]).astype(dtype)
    got, three_real = _roots(jnp.asarray(coeffs))
    got = np.asarray(got, np.float64).reshape(2, len(scales), 3)
    three_real = np.asarray(three_real).reshape(2, len(scales))
    assert np.all(three_real[0]) and not np.any(three_real[1])
    tol = 1e-13 if dtype == np.float64 else 2e-5
    np.testing.assert_allclose(got[0], np.broadcast_to([1.0, 2.0, 3.0], got[0].shape), atol=tol * 3)
    np.testing.assert_allclose(got[1], -0.5, atol=tol)


def test_widely_spread_roots_relative_accuracy():
    """Small roots next to large ones keep their relative accuracy (no cancellation)."""
    cases = [[1e-3, 1.0, 1e3], [1e-4, 1.0, 1e4], [-1e-4, 2.0, -3e3], [1e-5, -1.0, 1e5]]
    coeffs = np.stack([_coeffs(r) for r in cases])
    got, three_real = _roots(jnp.asarray(coeffs))
    assert np.all(np.asarray(three_real))
    want = np.sort(np.array(cases), axis=-1)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-10)


def test_special_depressed_cubics():
    """p, q = 0 edge cases: x³ − x (q = 0), x³ + x (p > 0, q = 0), x³ − 1 (p = 0)."""
    coeffs = np.array(
        [[0.0, -1.0, 0.0, 1.0], [0.0, 1.0, 0.0, 1.0], [-1.0, 0.0, 0.0, 1.0], [-8.0, 0.0, 0.0, 1.0]]
    )
    got, three_real = _roots(jnp.asarray(coeffs))
    np.testing.assert_array_equal(np.asarray(three_real), [True, False, False, False])
    np.testing.assert_allclose(
        np.asarray(got), [[-1, 0, 1], [0, 0, 0], [1, 1, 1], [2, 2, 2]], atol=1e-14
    )


# --- derivatives ------------------------------------------------------------------------------


def _implicit_jacobian(coeffs, x):
    """dxᵢ/dcⱼ = −xᵢʲ / p'(xᵢ) (implicit function theorem at a simple root)."""
    c = np.asarray(coeffs)
    dp = c[1] + 2 * c[2] * x + 3 * c[3] * x**2
    return -(x[:, None] ** np.arange(4)) / dp[:, None]


def _central_difference(f_batched, x, h):
    """Jacobian of f at x by central differences; `f_batched` maps a batch of inputs."""
    steps = h * np.eye(x.size).reshape((x.size,) + x.shape)
    fp = np.asarray(f_batched(jnp.asarray(x + steps)))
    fm = np.asarray(f_batched(jnp.asarray(x - steps)))
    return np.moveaxis((fp - fm) / (2 * h), 0, -1)


@pytest.mark.parametrize("kind", ["three_real", "one_real"])
def test_root_gradients(kind):
    """jit(jacfwd) = jit(jacrev) = central differences = implicit-function gradient."""
    rng = np.random.default_rng(3)
    cases = _three_real_cases if kind == "three_real" else _one_real_cases
    _, coeffs = cases(rng, 6)
    coeffs /= np.abs(coeffs[:, 3:])  # unit leading coefficient keeps the FD step meaningful
    x = np.asarray(_roots(jnp.asarray(coeffs))[0])
    batched = lambda cs: _roots(cs)[0]  # noqa: E731
    for ci, xi in zip(coeffs, x, strict=True):
        jf = np.asarray(_one_jacfwd(jnp.asarray(ci)))
        jr = np.asarray(_one_jacrev(jnp.asarray(ci)))
        np.testing.assert_allclose(jf, jr, rtol=1e-10, atol=1e-12)
        fd = _central_difference(batched, ci, 1e-6)
        assert np.max(np.abs(jf - fd)) < 1e-6 * np.max(np.abs(fd))
        np.testing.assert_allclose(
            jf, _implicit_jacobian(ci, xi), rtol=1e-8, atol=1e-10 * np.max(np.abs(jf))
        )


@pytest.mark.parametrize("mode", ["jacfwd", "jacrev"])
def test_root_gradients_under_jit_vmap(mode):
    """The batched derivative (jit of vmap, as in a batched refinement) is the implicit one too."""
    rng = np.random.default_rng(4)
    coeffs = np.concatenate([_three_real_cases(rng, 48)[1], _one_real_cases(rng, 16)[1]])
    coeffs /= np.abs(coeffs[:, 3:])
    jac = jax.jit(jax.vmap(getattr(jax, mode)(_roots_only)))(jnp.asarray(coeffs))
    x = np.asarray(_roots(jnp.asarray(coeffs))[0])
    want = np.stack([_implicit_jacobian(c, xi) for c, xi in zip(coeffs, x, strict=True)])
    err = np.max(np.abs(np.asarray(jac) - want), axis=(-1, -2)) / np.max(
        np.abs(want), axis=(-1, -2)
    )
    bad = np.flatnonzero(err > 1e-7)
    assert bad.size == 0, f"{bad.size}/64 cubics with a wrong {mode}; worst rel err {err.max():.3g}"


@pytest.mark.parametrize(
    "coeffs",
    [
        pytest.param([-2.0, 5.0, -4.0, 1.0], id="double_root"),  # (x − 1)²(x − 2)
        pytest.param([-1.0, 3.0, -3.0, 1.0], id="triple_root_p0"),  # (x − 1)³
        pytest.param([0.0, 0.0, 0.0, 1.0], id="x_cubed"),
        pytest.param([0.0, 0.0, 0.0, -3.0], id="x_cubed_scaled"),
        pytest.param([2.0, -3.0, 0.0, 1.0], id="double_root_depressed"),  # (x − 1)²(x + 2)
        pytest.param([-2.0, -3.0, 0.0, 1.0], id="double_root_negative"),  # (x + 1)²(x − 2)
    ],
)
def test_jit_grad_finite_at_singular_points(coeffs):
    """NaN regression (as jaxlie's test_so3_nan): double and triple roots, p = q = 0."""
    c = jnp.asarray(coeffs)
    roots, _ = _one_roots(c)
    residual = np.polyval(np.asarray(coeffs)[::-1], np.asarray(roots))
    assert np.all(np.abs(residual) < 1e-12)
    for jac in (_one_jacfwd, _one_jacrev):
        g = np.asarray(jac(c))
        assert np.all(np.isfinite(g)), (coeffs, jac, g)


def test_simple_root_gradient_exact_next_to_a_double_root():
    """At (x − 1)²(x − 2) the simple root 2 still has the implicit-function gradient."""
    c = np.array([-2.0, 5.0, -4.0, 1.0])
    roots = np.asarray(_one_roots(jnp.asarray(c))[0])
    # Rounding decides whether the exact double root reads as three real roots or one.
    assert np.all((np.abs(roots - 1) < 1e-7) | (np.abs(roots - 2) < 1e-12))
    simple = np.flatnonzero(np.abs(roots - 2) < 1e-12)
    assert simple.size >= 1
    for jac in (_one_jacfwd, _one_jacrev):
        g = np.asarray(jac(jnp.asarray(c)))[simple]
        np.testing.assert_allclose(
            g, np.broadcast_to(_implicit_jacobian(c, np.array([2.0])), g.shape), rtol=1e-6
        )


def test_grad_finite_along_a_path_through_a_double_root():
    """Roots of (x − 1)(x − 1 − t)(x + 2), differentiated in t at t = 0."""

    def f(t):
        # (x² − (2 + t) x + (1 + t)) (x + 2), lowest degree first
        cub = jnp.stack([2 + 2 * t, -3 - t, -t, jnp.ones_like(t)])
        return cubic_real_roots(cub)[0]

    ts = jnp.asarray([0.0, 1e-9, -1e-9, 1e-4])
    jac = np.asarray(jax.jit(jax.vmap(jax.jacfwd(f)))(ts))
    assert np.all(np.isfinite(jac))
    # the simple root −2 does not move with t
    np.testing.assert_allclose(jac[:, 0], 0.0, atol=1e-9)
    # away from the double root the moving root 1 + t has derivative 1, the fixed one 0
    np.testing.assert_allclose(np.sort(jac[3, 1:]), [0.0, 1.0], atol=1e-6)


# --- pencil cubic, determinant, adjugate, null vector -----------------------------------------


_pencil = jax.jit(jax.vmap(pencil_cubic))


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("symmetric", [False, True])
def test_pencil_cubic_matches_numpy_det(dtype, symmetric):
    rng = np.random.default_rng(4)
    a = rng.normal(size=(32, 3, 3))
    b = rng.normal(size=(32, 3, 3)) * 10.0 ** rng.uniform(-2, 2, (32, 1, 1))
    if symmetric:
        a, b = a + np.swapaxes(a, -1, -2), b + np.swapaxes(b, -1, -2)
    a, b = a.astype(dtype), b.astype(dtype)
    coeffs = np.asarray(_pencil(jnp.asarray(a), jnp.asarray(b)), np.float64)
    assert coeffs.shape == (32, 4)
    a64, b64 = a.astype(np.float64), b.astype(np.float64)
    for lam in [-3.7, -1.0, 0.0, 0.25, 1.0, 2.0, 11.0]:
        want = np.linalg.det(a64 - lam * b64)
        got = coeffs @ (lam ** np.arange(4))
        size = np.linalg.norm(a64, axis=(-1, -2)) + abs(lam) * np.linalg.norm(b64, axis=(-1, -2))
        np.testing.assert_array_less(np.abs(got - want), 30 * EPS[dtype] * size**3)


def test_pencil_cubic_leading_terms():
    """c0 = det a, c3 = −det b, independently of the λ evaluations above."""
    rng = np.random.default_rng(5)
    a, b = rng.normal(size=(2, 8, 3, 3))
    coeffs = np.asarray(_pencil(jnp.asarray(a), jnp.asarray(b)))
    np.testing.assert_allclose(coeffs[:, 0], np.linalg.det(a), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(coeffs[:, 3], -np.linalg.det(b), rtol=1e-12, atol=1e-14)


def _np_cofactor_adjugate(m):
    """Adjugate from 2 × 2 minors by numpy.linalg.det: adj[j, i] = (−1)^(i+j) M_ij."""
    adj = np.zeros_like(m)
    for i in range(3):
        for j in range(3):
            minor = np.delete(np.delete(m, i, axis=-2), j, axis=-1)
            adj[..., j, i] = (-1) ** (i + j) * np.linalg.det(minor)
    return adj


_det3 = jax.jit(det3)
_adj3 = jax.jit(adjugate3)


@pytest.mark.parametrize("dtype", DTYPES)
def test_det3_and_adjugate3_match_numpy(dtype):
    rng = np.random.default_rng(6)
    m = rng.normal(size=(32, 3, 3))
    m[:8, 2] = m[:8, 0] + 2 * m[:8, 1]  # singular ones too
    m = m.astype(dtype)
    m64 = m.astype(np.float64)
    tol = 50 * EPS[dtype]
    d = np.asarray(_det3(jnp.asarray(m)), np.float64)
    np.testing.assert_allclose(d, np.linalg.det(m64), atol=tol * 10)
    adj = np.asarray(_adj3(jnp.asarray(m)), np.float64)
    np.testing.assert_allclose(adj, _np_cofactor_adjugate(m64), atol=tol * 10)
    # adj(m) m = det(m) I, and adj = det · inv for the invertible ones
    np.testing.assert_allclose(
        adj @ m64, np.linalg.det(m64)[:, None, None] * np.eye(3), atol=tol * 30
    )
    inv = np.linalg.inv(m64[8:])
    np.testing.assert_allclose(adj[8:], np.linalg.det(m64[8:])[:, None, None] * inv, atol=tol * 100)


_null = jax.jit(jax.vmap(null_vector3))


def _rank2(rng, n, s3=0.0):
    u, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    v, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    s = np.stack([rng.uniform(1, 3, n), rng.uniform(0.2, 1, n), np.full(n, s3)], -1)
    return u @ (s[..., None] * np.swapaxes(v, -1, -2)), v[..., :, 2]


@pytest.mark.parametrize("dtype", DTYPES)
def test_null_vector3_of_rank2(dtype):
    rng = np.random.default_rng(7)
    m, null = _rank2(rng, 32)
    structured = np.array(
        [
            [[1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [4.0, 5.0, 6.0]],  # a zero row
            [[1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [0.0, 1.0, 1.0]],  # two equal rows
            [[2.0, 0.0, 0.0], [0.0, -3.0, 0.0], [0.0, 0.0, 0.0]],  # real line pair x²·2 − 3y²
            [[0.0, 0.0, 0.0], [0.0, 1.0, 2.0], [0.0, 2.0, 5.0]],  # null vector e_x
        ]
    )
    m = np.concatenate([m, structured]).astype(dtype)
    got = np.asarray(_null(jnp.asarray(m)), np.float64)
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 1.0, atol=10 * EPS[dtype])
    m64 = m.astype(np.float64)
    residual = np.linalg.norm(np.einsum("nij,nj->ni", m64, got), axis=-1)
    np.testing.assert_array_less(residual, 100 * EPS[dtype] * np.linalg.norm(m64, axis=(-1, -2)))
    # against numpy's SVD null vector (up to sign)
    want = np.linalg.svd(m64)[2][:, 2]
    np.testing.assert_allclose(np.abs(np.sum(got * want, -1)), 1.0, atol=100 * EPS[dtype])
    np.testing.assert_allclose(np.abs(np.sum(got[:32] * null, -1)), 1.0, atol=100 * EPS[dtype])


def test_null_vector3_near_rank2_is_smallest_singular_vector():
    """σ₃ small but not zero: the smallest right singular vector, to first order in σ₃/σ₂."""
    rng = np.random.default_rng(8)
    for s3 in [1e-4, 1e-8]:
        m, null = _rank2(rng, 36, s3)  # the batch size of the test above: no recompilation
        got = np.asarray(_null(jnp.asarray(m)))
        err = 1 - np.abs(np.sum(got * null, -1))  # 1 − cos(angle) ≈ angle² / 2
        assert np.all(err < (20 * s3) ** 2 + 1e-15), (s3, err.max())


_eigh3 = jax.jit(jax.vmap(symmetric_eigh3))


def _spectra(rng, n, extreme):
    """Symmetric matrices `Q diag(d) Qᵀ` with generic, repeated, close, zero and mixed-sign
    spectra, at scales from `10^-extreme` to `10^extreme`, and the eigenvalues."""
    kinds = [
        lambda: rng.normal(size=3),
        lambda: np.array([1.0, 1.0, 3.0]),  # a repeated pair above the smallest
        lambda: np.array([0.0, 1.0, 1.0]),  # a repeated pair below the largest
        lambda: np.array([2.0, 2.0, 2.0]),  # a multiple of the identity
        lambda: np.array([0.0, 0.0, 5.0]),  # rank 1 (one vanishing point, twice)
        lambda: np.array([0.0, 1e-9, 1.0]),  # a close pair at zero
        lambda: np.array([1.0, 1.0 + 1e-8, 1.0 + 2e-8]),  # a close triple
        lambda: np.array([-3.0, -3.0, 1.0]),
    ]
    d = np.stack([kinds[i % len(kinds)]() for i in range(n)])
    d *= 10.0 ** rng.choice([-extreme, -3, 0, 3, extreme], n)[:, None]
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    return q @ (d[:, :, None] * np.swapaxes(q, -1, -2)), np.sort(d, axis=-1)


@pytest.mark.parametrize("dtype", DTYPES)
def test_symmetric_eigh3_against_numpy(dtype):
    """Eigenvalues to rounding relative to the largest (LAPACK's accuracy; the trigonometric
    formula alone is off by √eps for a close pair), orthonormal vectors with `A v = λ v`."""
    rng = np.random.default_rng(11)
    a, _ = _spectra(rng, 400, 200 if dtype == np.float64 else 15)
    a = np.concatenate([a, np.zeros((1, 3, 3)), np.diag([3.0, 1.0, 2.0])[None]]).astype(dtype)
    w, v = (np.asarray(x, np.float64) for x in _eigh3(jnp.asarray(a)))
    a64 = a.astype(np.float64)
    size = np.max(np.abs(a64), axis=(-1, -2))
    size = np.where(size > 0, size, 1.0)
    want = np.linalg.eigvalsh(a64)
    tol = 30 * EPS[dtype]
    np.testing.assert_array_less(np.abs(w - want) / size[:, None], tol)
    assert np.all(np.diff(w, axis=-1) >= 0)
    residual = np.abs(a64 @ v - v * w[:, None, :]) / size[:, None, None]
    np.testing.assert_array_less(residual, tol)
    np.testing.assert_allclose(np.swapaxes(v, -1, -2) @ v, np.broadcast_to(np.eye(3), v.shape),
                               atol=tol)  # fmt: skip


def test_symmetric_eigh3_derivative():
    """The derivative of eigenvalues and of a simple eigenvalue's vector, against central
    differences and `jnp.linalg.eigh`'s; finite for the simple vector next to a repeated pair."""
    rng = np.random.default_rng(12)
    x = rng.normal(size=(3, 3))
    a = jnp.asarray(x + x.T)

    def smallest(fn):
        def out(a):
            w, v = fn(a)
            return jnp.concatenate([w, v[:, 0] * jnp.sign(v[0, 0])])

        return out

    ours = jax.jacfwd(smallest(symmetric_eigh3))(a)
    np.testing.assert_allclose(ours, jax.jacfwd(smallest(jnp.linalg.eigh))(a), atol=1e-12)
    np.testing.assert_allclose(jax.jacrev(smallest(symmetric_eigh3))(a), ours, atol=1e-12)
    h = 1e-6
    for i, j in [(0, 0), (0, 1), (2, 1)]:
        e = np.zeros((3, 3))
        e[i, j] = e[j, i] = 1.0  # a symmetric perturbation
        fd = (smallest(symmetric_eigh3)(a + h * e) - smallest(symmetric_eigh3)(a - h * e)) / (2 * h)
        np.testing.assert_allclose(np.tensordot(ours, e, 2), fd, atol=1e-7)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    pair = jnp.asarray(q @ np.diag([0.5, 2.0, 2.0]) @ q.T)
    jac = jax.jacfwd(lambda a: symmetric_eigh3(a)[1][:, 0])(pair)
    assert np.all(np.isfinite(jac))
