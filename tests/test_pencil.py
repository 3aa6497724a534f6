"""Pencils of sphere-image conics and their vanishing points, against the camera-frame truth."""

import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jaxcal import generalized_eigenvalues, vanishing_point
from jaxcal.geometry.pencil import line_pair_score

DTYPES = [np.float32, np.float64]
P = 32  # pairs per batch: every batched call below has this size, so each compiles once

_vp = jax.jit(jax.vmap(vanishing_point))
_geig = jax.jit(jax.vmap(generalized_eigenvalues))
_score = jax.jit(line_pair_score)


def np_sphere_conic(X, r, K):
    """Image conic K⁻ᵀ (q qᵀ − (qᵀq − 1) I) K⁻¹ of a sphere, q = X / r; Frobenius 1, + inside."""
    q = np.asarray(X, np.float64) / r
    Ki = np.linalg.inv(K)
    C = Ki.T @ (np.outer(q, q) - (q @ q - 1) * np.eye(3)) @ Ki
    return C / np.linalg.norm(C)


def true_vanishing_point(Xa, Xb, K):
    v = K @ np.cross(Xa, Xb)
    return v / np.linalg.norm(v)


def crossings(Xa, Xb, K):
    """How many times sphere a's projected contour (cv2.projectPoints) crosses sphere b's image."""
    pa = helpers.project_cv(helpers.contour_circle(Xa, 1.0, 4000), K)
    cb = np_sphere_conic(Xb, 1.0, K)
    m = np.c_[pa, np.ones(len(pa))]
    s = np.sign(np.einsum("ni,ij,nj->n", m, cb, m))
    return int(np.sum(s != np.roll(s, 1)))


def sin_angle(v, w):
    """|sin| of the angle between homogeneous vectors (sign-free)."""
    c = np.cross(v, w)
    return np.linalg.norm(c, axis=-1) / (np.linalg.norm(v, axis=-1) * np.linalg.norm(w, axis=-1))


def _pairs(seed, kind):
    """P sphere-centre pairs (and their K) of one kind: 'apart' (same view), 'overlap' (images
    crossing at two points, as happens across views), 'nested' (one image inside the other)."""
    rng = np.random.default_rng(seed)
    Xa, Xb, Ks = [], [], []
    while len(Xa) < P:
        K = helpers.random_K(rng)
        if kind == "apart":
            c = helpers.random_layout(rng, K, 1, 3)[0]
            cand = [(c[0], c[1]), (c[0], c[2]), (c[1], c[2])]
        elif kind == "overlap":
            # across views: a second sphere placed so that its image overlaps the first one's
            a = helpers.random_layout(rng, K, 1, 1)[0, 0]
            shift = rng.normal(size=3)
            shift -= (shift @ a) / (a @ a) * a  # sideways, about 1.2–1.8 radii
            b = a + shift / np.linalg.norm(shift) * rng.uniform(1.2, 1.8) + rng.normal(size=3) * 0.3
            cand = [(a, b)]
        else:  # nested: a farther sphere seen through a nearer one, off-centre
            a = helpers.random_layout(rng, K, 1, 1)[0, 0]
            dist_b = np.linalg.norm(a) * rng.uniform(1.5, 3.0)
            alpha_a, alpha_b = np.arcsin(1 / np.linalg.norm(a)), np.arcsin(1 / dist_b)
            beta = rng.uniform(0.3, 0.8) * (alpha_a - alpha_b)  # angle between the centres
            side = np.cross(a, rng.normal(size=3))
            side /= np.linalg.norm(side)
            b = dist_b * (np.cos(beta) * a / np.linalg.norm(a) + np.sin(beta) * side)
            cand = [(a, b)]
        for a, b in cand:
            want = {"apart": 0, "overlap": 2, "nested": 0}[kind]
            if crossings(a, b, K) == want and len(Xa) < P:
                Xa.append(a)
                Xb.append(b)
                Ks.append(K)
    Xa, Xb, Ks = np.array(Xa), np.array(Xb), np.array(Ks)
    ca = np.stack([np_sphere_conic(x, 1.0, k) for x, k in zip(Xa, Ks, strict=True)])
    cb = np.stack([np_sphere_conic(x, 1.0, k) for x, k in zip(Xb, Ks, strict=True)])
    return Xa, Xb, Ks, ca, cb


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("kind", ["apart", "overlap", "nested"])
def test_vanishing_point_is_K_times_cross_product(kind, dtype):
    Xa, Xb, Ks, ca, cb = _pairs(0, kind)
    if kind == "nested":  # check the construction: b's image centre inside a's image
        ob = np.einsum("nij,nj->ni", Ks, Xb)
        assert np.all(np.einsum("ni,nij,nj->n", ob, ca, ob) > 0)
    v, valid = _vp(jnp.asarray(ca, dtype), jnp.asarray(cb, dtype))
    assert v.dtype == dtype
    assert np.all(np.asarray(valid))
    v = np.asarray(v, np.float64)
    np.testing.assert_allclose(
        np.linalg.norm(v, axis=-1), 1.0, atol=1e-6 if dtype == np.float32 else 1e-14
    )
    want = np.stack([true_vanishing_point(a, b, k) for a, b, k in zip(Xa, Xb, Ks, strict=True)])
    np.testing.assert_array_less(sin_angle(v, want), 1e-3 if dtype == np.float32 else 1e-9)
    # the wanted root is real in every case; crossing images have only that one
    _, three_real = _geig(jnp.asarray(ca), jnp.asarray(cb))
    assert np.all(np.asarray(three_real) == (kind != "overlap"))


def test_vanishing_point_does_not_depend_on_conic_scale_or_sign():
    Xa, Xb, Ks, ca, cb = _pairs(1, "apart")
    rng = np.random.default_rng(2)
    sa = (10.0 ** rng.uniform(-6, 6, P) * rng.choice([-1.0, 1.0], P))[:, None, None]
    sb = (10.0 ** rng.uniform(-6, 6, P) * rng.choice([-1.0, 1.0], P))[:, None, None]
    v0, _ = _vp(jnp.asarray(ca), jnp.asarray(cb))
    v1, valid = _vp(jnp.asarray(sa * ca), jnp.asarray(sb * cb))
    assert np.all(np.asarray(valid))
    np.testing.assert_array_less(sin_angle(np.asarray(v0), np.asarray(v1)), 1e-9)
    # and the pair order does not matter either
    v2, valid = _vp(jnp.asarray(cb), jnp.asarray(ca))
    assert np.all(np.asarray(valid))
    np.testing.assert_array_less(sin_angle(np.asarray(v0), np.asarray(v2)), 1e-9)


def _ellipse_conic(cx, cy, a, b, th):
    c, s = np.cos(th), np.sin(th)
    T = np.array([[a * c, -b * s, cx], [a * s, b * c, cy], [0.0, 0.0, 1.0]])
    Ti = np.linalg.inv(T)
    C = Ti.T @ np.diag([-1.0, -1.0, 1.0]) @ Ti
    return C / np.linalg.norm(C)


def test_four_crossings_are_flagged_invalid_without_spoiling_the_batch():
    Xa, Xb, Ks, ca, cb = _pairs(3, "apart")
    rng = np.random.default_rng(4)
    bad = []
    for _ in range(8):  # congruent ellipses, perpendicular major axes, same centre: 4 crossings
        cx, cy, th = rng.uniform(100, 500), rng.uniform(100, 400), rng.uniform(0, np.pi)
        a, b = rng.uniform(60, 100), rng.uniform(20, 50)
        bad.append((_ellipse_conic(cx, cy, a, b, th), _ellipse_conic(cx, cy, a, b, th + np.pi / 2)))
    idx = np.arange(0, P, 4)  # every fourth pair of the batch replaced
    ca, cb = ca.copy(), cb.copy()
    ca[idx] = [p[0] for p in bad]
    cb[idx] = [p[1] for p in bad]
    v, valid = _vp(jnp.asarray(ca), jnp.asarray(cb))
    valid, v = np.asarray(valid), np.asarray(v)
    assert not np.any(valid[idx])
    good = np.setdiff1d(np.arange(P), idx)
    assert np.all(valid[good])
    assert np.all(np.isfinite(v))
    want = np.stack([true_vanishing_point(a, b, k) for a, b, k in zip(Xa, Xb, Ks, strict=True)])
    np.testing.assert_array_less(sin_angle(v[good], want[good]), 1e-9)
    # the pencil has three real roots, each member a real line pair
    lam, three_real = _geig(jnp.asarray(ca), jnp.asarray(cb))
    assert np.all(np.asarray(three_real)[idx])


def test_non_finite_pair_is_invalid():
    _, _, _, ca, cb = _pairs(5, "apart")
    ca = ca.copy()
    ca[0] = np.nan
    ca[1, 0, 0] = np.inf
    cb = cb.copy()
    cb[2] = 0.0  # no conic at all
    v, valid = _vp(jnp.asarray(ca), jnp.asarray(cb))
    valid = np.asarray(valid)
    assert not np.any(valid[:3])
    assert np.all(valid[3:])


@pytest.mark.parametrize("dtype", DTYPES)
def test_generalized_eigenvalues_match_scipy(dtype):
    apart = _pairs(6, "apart")[3:]
    overlap = _pairs(7, "overlap")[3:]
    rng = np.random.default_rng(8)
    ra = rng.normal(size=(P, 3, 3))
    rb = rng.normal(size=(P, 3, 3))
    ra, rb = ra + np.swapaxes(ra, -1, -2), rb + np.swapaxes(rb, -1, -2)  # random symmetric
    for ca, cb in [apart, overlap, (ra, rb)]:
        ca, cb = ca.astype(dtype), cb.astype(dtype)
        lam, three_real = _geig(jnp.asarray(ca), jnp.asarray(cb))
        lam, three_real = np.asarray(lam, np.float64), np.asarray(three_real)
        for l, t, a, b in zip(
            lam, three_real, ca.astype(np.float64), cb.astype(np.float64), strict=True
        ):
            an = a / np.cbrt(np.linalg.det(a))
            bn = b / np.cbrt(np.linalg.det(b))
            w = scipy.linalg.eigvals(an, bn)
            real = np.sort(w[np.abs(w.imag) < 1e-6 * np.abs(w)].real)
            tol = (2e-3 if dtype == np.float32 else 1e-8) * max(1.0, np.max(np.abs(w)))
            assert t == (len(real) == 3)
            if t:
                np.testing.assert_allclose(l, real, atol=tol)
            else:
                assert len(real) == 1
                np.testing.assert_allclose(l, real[0], atol=tol)


@pytest.mark.parametrize("dtype", DTYPES)
def test_line_pair_score_sign(dtype):
    rng = np.random.default_rng(9)
    l, m = rng.normal(size=(2, 16, 3))
    real = np.einsum("ni,nj->nij", l, m)
    real = real + np.swapaxes(real, -1, -2)  # the two real lines l and m
    complex_ = np.einsum("ni,nj->nij", l, l) + np.einsum("ni,nj->nij", m, m)  # (l ± i m)
    scale = (10.0 ** rng.uniform(-4, 4, 16) * rng.choice([-1.0, 1.0], 16))[:, None, None]
    for members, sign in [
        (real, 1.0),
        (scale * real, 1.0),
        (complex_, -1.0),
        (scale * complex_, -1.0),
    ]:
        s = np.asarray(_score(jnp.asarray(members, dtype)), np.float64)
        assert np.all(np.sign(s) == sign)
        # the oracle: minus the product of the two non-zero eigenvalues, scale-free
        ev = np.linalg.eigvalsh(members.astype(np.float64))
        ev = np.take_along_axis(ev, np.argsort(np.abs(ev), axis=-1), axis=-1)
        want = -ev[:, 1] * ev[:, 2] / np.sum(ev**2, axis=-1)
        np.testing.assert_allclose(s, want, rtol=1e-4 if dtype == np.float32 else 1e-10)


# --- derivatives -----------------------------------------------------------------------------

_IU = np.triu_indices(3)


def _sym(theta):
    m = jnp.zeros((3, 3), theta.dtype).at[_IU].set(theta)
    return m + m.T - jnp.diag(jnp.diag(m))


def _vp_of_entries(theta):
    """Vanishing point as a function of the 6 + 6 upper-triangular conic entries."""
    return vanishing_point(_sym(theta[:6]), _sym(theta[6:]))[0]


_vp_entries_batch = jax.jit(jax.vmap(_vp_of_entries))
_vp_jacfwd = jax.jit(jax.jacfwd(_vp_of_entries))
_vp_jacrev = jax.jit(jax.jacrev(_vp_of_entries))


@pytest.mark.parametrize("kind", ["apart", "overlap"])
def test_vanishing_point_gradient(kind):
    """jacfwd = jacrev = central differences w.r.t. the conic entries; and the chain through the
    sphere centres matches the derivative of the truth K (X_a × X_b) / |·|."""
    Xa, Xb, Ks, ca, cb = _pairs(10, kind)
    for n in range(3):
        theta = np.concatenate([ca[n][_IU], cb[n][_IU]])
        jf = np.asarray(_vp_jacfwd(jnp.asarray(theta)))
        jr = np.asarray(_vp_jacrev(jnp.asarray(theta)))
        assert np.all(np.isfinite(jf))
        np.testing.assert_allclose(jf, jr, rtol=1e-8, atol=1e-10 * np.abs(jf).max())
        # central differences with a step relative to each entry (they span ~6 decades)
        h = 1e-6 * np.abs(theta)
        steps = np.diag(h)
        fp = np.asarray(
            _vp_entries_batch(jnp.asarray(np.pad(theta + steps, ((0, P - 12), (0, 0)))))
        )[:12]
        fm = np.asarray(
            _vp_entries_batch(jnp.asarray(np.pad(theta - steps, ((0, P - 12), (0, 0)))))
        )[:12]
        fd = (fp - fm).T / 2  # columns: derivative times h
        scaled = jf * h
        err = np.linalg.norm(scaled - fd) / np.linalg.norm(fd)
        assert err < 1e-4, err
        # through the geometry: d v / d X_a from the conic-entry Jacobian and numpy's dθ/dX_a
        v = np.asarray(_vp_entries_batch(jnp.asarray(np.pad(theta[None], ((0, P - 1), (0, 0))))))[0]
        want = true_vanishing_point(Xa[n], Xb[n], Ks[n])
        sign = np.sign(v @ want)
        eps = 1e-6
        for k in range(3):
            dX = np.zeros(3)
            dX[k] = eps

            def th(x, n=n):
                c = np_sphere_conic(x, 1.0, Ks[n])
                return c[_IU] * np.sign(np.sum(c * ca[n]))

            dtheta = (th(Xa[n] + dX) - th(Xa[n] - dX)) / (2 * eps)
            dv = jf[:, :6] @ dtheta
            dv_true = (
                true_vanishing_point(Xa[n] + dX, Xb[n], Ks[n])
                - true_vanishing_point(Xa[n] - dX, Xb[n], Ks[n])
            ) / (2 * eps)
            np.testing.assert_allclose(
                sign * dv, dv_true, atol=1e-6 * np.linalg.norm(dv_true) + 1e-12
            )
