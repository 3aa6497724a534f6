"""The refinement's solver pieces (`jaxcal.refine.solver`): the arrow-structured least-squares solve,
Levenberg–Marquardt on a small bundle-like problem, and the rounding-aware trust region."""

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest
import scipy.optimize
from optimistix._search import FunctionInfo

from jaxcal.refine.solver import (
    ArrowCholesky,
    LevenbergMarquardt,
    RoundingAwareTrustRegion,
    coloured_jacobian,
)


def arrow_problem(rng, g, b, m, rows_per_block, global_rows=0):
    """A random least-squares matrix whose rows each touch the `g` globals and at most one of
    `m` blocks of `b` parameters (plus `global_rows` rows on the globals only), and a rhs."""
    blocks = []
    for k in range(m):
        a = np.zeros((rows_per_block, g + b * m))
        a[:, :g] = rng.normal(size=(rows_per_block, g))
        scale = rng.uniform(0.1, 10)
        a[:, g + b * k : g + b * (k + 1)] = rng.normal(size=(rows_per_block, b)) * scale
        blocks.append(a)
    if global_rows:
        a = np.zeros((global_rows, g + b * m))
        a[:, :g] = rng.normal(size=(global_rows, g))
        blocks.append(a)
    A = np.concatenate(blocks)
    A = A[rng.permutation(len(A))]  # row order is irrelevant
    return A, rng.normal(size=len(A))


@pytest.mark.parametrize(
    "g, b, m, rows, global_rows",
    [(2, 3, 4, 6, 0), (7, 3, 9, 20, 3), (5, 2, 6, 4, 0), (1, 3, 1, 5, 0)],
)
def test_arrow_cholesky_equals_lstsq(g, b, m, rows, global_rows):
    rng = np.random.default_rng(g * 100 + m)
    for _ in range(3):
        A, y = arrow_problem(rng, g, b, m, rows, global_rows)
        operator = lx.MatrixLinearOperator(jnp.asarray(A))
        sol = lx.linear_solve(operator, jnp.asarray(y), ArrowCholesky(n_global=g, block=b))
        assert sol.result == lx.RESULTS.successful
        expected = np.linalg.lstsq(A, y, rcond=None)[0]
        np.testing.assert_allclose(np.asarray(sol.value), expected, rtol=0,
                                   atol=1e-11 * np.abs(expected).max())


def test_arrow_cholesky_schur_complement_is_inverse_covariance():
    """The state's Schur complement is the inverse of the globals' block of (AᵀA)⁻¹ (what the
    refinement uses as the covariance of the camera with every sphere free)."""
    rng = np.random.default_rng(7)
    A, _ = arrow_problem(rng, 5, 3, 6, 12)
    solver = ArrowCholesky(n_global=5)
    state = solver.init(lx.MatrixLinearOperator(jnp.asarray(A)), {})
    schur = np.asarray(state[-1])
    cov = np.linalg.inv(A.T @ A)[:5, :5]
    np.testing.assert_allclose(np.linalg.inv(schur), cov, rtol=1e-10)


def test_arrow_cholesky_damped_operator():
    """LM's damped system [J; √λ I] keeps the arrow structure; the solve is the damped lstsq."""
    rng = np.random.default_rng(8)
    A, y = arrow_problem(rng, 3, 3, 5, 2)  # 2 rows per 3-block: V singular without damping
    lam = 0.3
    stacked = np.concatenate([A, np.sqrt(lam) * np.eye(A.shape[1])])
    rhs = np.concatenate([y, np.zeros(A.shape[1])])
    sol = lx.linear_solve(lx.MatrixLinearOperator(jnp.asarray(stacked)), jnp.asarray(rhs),
                          ArrowCholesky(n_global=3))
    expected = np.linalg.solve(A.T @ A + lam * np.eye(A.shape[1]), A.T @ y)
    np.testing.assert_allclose(np.asarray(sol.value), expected, rtol=0, atol=1e-12)


def row_blocks_of(A, g, b):
    """The block each row of an `arrow_problem` matrix touches (−1: the globals only)."""
    touched = np.abs(A[:, g:]).reshape(len(A), -1, b).sum(-1) > 0
    return tuple(np.where(touched.any(1), touched.argmax(1), -1).tolist())


@pytest.mark.parametrize("damping", [0.0, 0.3])
def test_arrow_cholesky_from_coloured_products(damping):
    """Told which block each row touches, the solver takes the Jacobian from g + b products of
    a matrix-free operator (LM's damped [J; √λ I] included) and solves as the dense lstsq."""
    rng = np.random.default_rng(11)
    g, b, m = 4, 3, 7
    A, y = arrow_problem(rng, g, b, m, 5, global_rows=3)
    a = jnp.asarray(A)
    n = A.shape[1]
    struct = jax.ShapeDtypeStruct((n,), a.dtype)
    solver = ArrowCholesky(n_global=g, block=b, row_blocks=row_blocks_of(A, g, b))
    if damping:
        operator = lx.FunctionLinearOperator(lambda x: (a @ x, np.sqrt(damping) * x), struct)
        vector = (jnp.asarray(y), jnp.zeros(n))
        expected = np.linalg.solve(A.T @ A + damping * np.eye(n), A.T @ y)
    else:
        operator = lx.FunctionLinearOperator(lambda x: a @ x, struct)
        vector = jnp.asarray(y)
        expected = np.linalg.lstsq(A, y, rcond=None)[0]
    sol = lx.linear_solve(operator, vector, solver)
    np.testing.assert_allclose(np.asarray(sol.value), expected, rtol=0,
                               atol=1e-11 * np.abs(expected).max())  # fmt: skip
    with pytest.raises(ValueError, match="row_blocks has 3 rows"):
        ArrowCholesky(n_global=g, block=b, row_blocks=(0, 1, 2)).init(operator, {})


# --- a small bundle-like problem ---------------------------------------------------------
# Two global rates (a, b) shared by M = 5 blocks of 3 linear amplitudes each:
# y_mj = p_m + q_m exp(−a t_j) + r_m sin(b t_j). Every residual touches the globals and one block.

T = jnp.linspace(0.0, 3.0, 12)
TRUTH = jnp.array([0.7, 1.3, 1.0, 2.0, 0.5, -1.0, 0.3, 1.5, 0.2, 1.0, -0.7, 0.4, -0.5, 0.8,
                   2.0, 0.1, -1.2])
N_GLOBAL = 2


def model(y):
    a, b = y[0], y[1]
    blocks = y[N_GLOBAL:].reshape(-1, 3)
    basis = jnp.stack([jnp.ones_like(T), jnp.exp(-a * T), jnp.sin(b * T)])  # (3, J)
    return (blocks @ basis).reshape(-1)


def residual_fn(y, obs):
    return model(y) - obs


def _solve(solver, y0, obs, max_steps=100):
    sol = optx.least_squares(residual_fn, solver, y0, args=obs, max_steps=max_steps, throw=False)
    return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]


def test_levenberg_marquardt_zero_residual():
    solver = LevenbergMarquardt(rtol=1e-10, atol=1e-12, n_global=N_GLOBAL)
    start = TRUTH + jnp.asarray(np.random.default_rng(0).uniform(-0.15, 0.15, TRUTH.shape))
    y, ok, steps = jax.jit(lambda y0, obs: _solve(solver, y0, obs))(start, model(TRUTH))
    assert bool(ok)
    assert int(steps) <= 20
    np.testing.assert_allclose(np.asarray(y), np.asarray(TRUTH), rtol=0, atol=1e-10)


def test_levenberg_marquardt_matches_scipy_on_noisy_data():
    obs = np.asarray(model(TRUTH)) + 0.02 * np.random.default_rng(1).normal(size=60)
    solver = LevenbergMarquardt(rtol=1e-10, atol=1e-12, n_global=N_GLOBAL)
    y, ok, steps = jax.jit(lambda y0, o: _solve(solver, y0, o))(TRUTH + 0.1, jnp.asarray(obs))
    assert bool(ok)
    assert int(steps) <= 25
    fn = jax.jit(lambda y: residual_fn(y, jnp.asarray(obs)))
    jac = jax.jit(jax.jacfwd(lambda y: residual_fn(y, jnp.asarray(obs))))
    ref = scipy.optimize.least_squares(
        lambda y: np.asarray(fn(jnp.asarray(y))), np.asarray(TRUTH + 0.1),
        jac=lambda y: np.asarray(jac(jnp.asarray(y))), method="lm", xtol=1e-15, ftol=1e-15,
        gtol=1e-15,
    )
    # SciPy's MINPACK stops earlier (its gradient is ~1e-9 here): agree to its accuracy, and be
    # at least as good a minimum, with a vanishing gradient.
    np.testing.assert_allclose(np.asarray(y), ref.x, rtol=0, atol=1e-6)
    cost = float(0.5 * jnp.sum(fn(y) ** 2))
    assert cost <= 0.5 * np.sum(ref.fun**2) * (1 + 1e-12)
    assert float(jnp.max(jnp.abs(jac(y).T @ fn(y)))) < 1e-11


def test_levenberg_marquardt_vmaps():
    """Batched over problems (as the refinement is over rigs): every one converges, in no more
    steps than optimistix's own LM (dense QR) needs for the same problems."""
    noise = 0.01 * jax.random.normal(jax.random.PRNGKey(0), (16, 60))
    obs = model(TRUTH)[None] + noise
    solver = LevenbergMarquardt(rtol=1e-8, atol=1e-10, n_global=N_GLOBAL)
    y, ok, steps = jax.jit(jax.vmap(lambda o: _solve(solver, TRUTH + 0.05, o)))(obs)
    assert bool(jnp.all(ok))
    assert int(jnp.max(steps)) <= 40
    plain = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-10)
    run_plain = jax.jit(jax.vmap(lambda o: _solve(plain, TRUTH + 0.05, o)))
    y_plain, ok_plain, steps_plain = run_plain(obs)
    assert bool(jnp.all(ok_plain))
    assert int(jnp.sum(steps)) <= int(jnp.sum(steps_plain))
    np.testing.assert_allclose(np.asarray(y), np.asarray(y_plain), rtol=0, atol=1e-7)


MODEL_ROWS = tuple(np.repeat(np.arange(5), T.size).tolist())  # row m·J + j: block m


def test_coloured_jacobian_is_jacfwd():
    y = TRUTH + 0.1
    obs = model(TRUTH)
    fn = lambda y: residual_fn(y, obs)  # noqa: E731
    np.testing.assert_array_equal(
        np.asarray(coloured_jacobian(fn, y, N_GLOBAL, MODEL_ROWS)), np.asarray(jax.jacfwd(fn)(y))
    )


def test_levenberg_marquardt_with_coloured_jacobian_takes_the_same_steps():
    """With `row_blocks` (the Jacobian from 2 + 3 products instead of 17) LM takes the same
    steps to the same solution."""
    obs = model(TRUTH)[None] + 0.01 * jax.random.normal(jax.random.PRNGKey(2), (8, 60))
    runs = []
    for rows in (None, MODEL_ROWS):
        solver = LevenbergMarquardt(rtol=1e-8, atol=1e-10, n_global=N_GLOBAL, row_blocks=rows)
        runs.append(jax.jit(jax.vmap(lambda o, s=solver: _solve(s, TRUTH + 0.05, o)))(obs))
    (y, ok, steps), (y_c, ok_c, steps_c) = runs
    assert bool(jnp.all(ok)) and bool(jnp.all(ok_c))
    np.testing.assert_array_equal(np.asarray(steps_c), np.asarray(steps))
    np.testing.assert_allclose(np.asarray(y_c), np.asarray(y), rtol=0, atol=1e-12)


def test_converged_step_ends_the_solve():
    """A nearly undamped step proposed within the tolerance ends the solve, taken without
    evaluating the residuals there: the same minimum (Gauss–Newton's error after the step is
    far below the tolerance), never more steps and one fewer for most problems (measured: 15
    of 16; the other ends on the Cauchy test at the same step)."""
    obs = model(TRUTH)[None] + 0.01 * jax.random.normal(jax.random.PRNGKey(3), (16, 60))
    # This problem's JᵀJ has diagonal entries of ~10 (20 rows of unit scale a block): damping
    # under 1e-3 of that.
    solver = LevenbergMarquardt(rtol=1e-8, atol=1e-10, n_global=N_GLOBAL, final_step_size=1e2)
    plain = LevenbergMarquardt(rtol=1e-8, atol=1e-10, n_global=N_GLOBAL)
    y, ok, steps = jax.jit(jax.vmap(lambda o: _solve(solver, TRUTH + 0.05, o)))(obs)
    y_off, ok_off, steps_off = jax.jit(jax.vmap(lambda o: _solve(plain, TRUTH + 0.05, o)))(obs)
    assert bool(jnp.all(ok)) and bool(jnp.all(ok_off))
    steps, steps_off = np.asarray(steps), np.asarray(steps_off)
    assert np.all(steps <= steps_off) and np.sum(steps < steps_off) >= 12, (steps, steps_off)
    np.testing.assert_allclose(np.asarray(y), np.asarray(y_off), rtol=0, atol=1e-11)
    # Zero residual: the step taken unevaluated lands on the truth (1e-12 measured; the
    # tolerance is 1e-8).
    y0 = TRUTH + jnp.asarray(np.random.default_rng(4).uniform(-0.05, 0.05, TRUTH.shape))
    y_exact, ok_exact, _ = jax.jit(lambda a, o: _solve(solver, a, o))(y0, model(TRUTH))
    assert bool(ok_exact)
    np.testing.assert_allclose(np.asarray(y_exact), np.asarray(TRUTH), rtol=0, atol=1e-11)


def test_terminates_at_the_optimum():
    """Started exactly at a minimum, LM stops within a few steps instead of running to
    max_steps: exactly zero residual, and non-zero residuals (scaled ×1000) at a minimum found
    beforehand, where the true reductions of the (tiny) steps are rounding noise. Plain
    optimistix LM is run alongside for comparison only."""
    ours = LevenbergMarquardt(rtol=1e-12, atol=1e-12, n_global=N_GLOBAL)
    plain = optx.LevenbergMarquardt(rtol=1e-12, atol=1e-12)
    y, ok, steps = jax.jit(lambda y0, o: _solve(ours, y0, o, 200))(TRUTH, model(TRUTH))
    assert bool(ok) and int(steps) <= 3
    np.testing.assert_array_equal(np.asarray(y), np.asarray(TRUTH))

    def at_minimum(obs, solver):
        scaled = lambda y, o: 1e3 * residual_fn(y, o)  # noqa: E731
        first = optx.least_squares(scaled, ours, TRUTH, args=obs, max_steps=200, throw=False)
        again = optx.least_squares(scaled, solver, first.value, args=obs, max_steps=200,
                                   throw=False)
        return (again.result == optx.RESULTS.successful, again.stats["num_steps"],
                jnp.max(jnp.abs(again.value - first.value)))

    obs = model(TRUTH)[None] + 0.01 * jax.random.normal(jax.random.PRNGKey(1), (8, 60))
    ok, steps, moved = jax.jit(jax.vmap(lambda o: at_minimum(o, ours)))(obs)
    assert bool(jnp.all(ok))
    assert int(jnp.max(steps)) <= 3, steps
    assert float(jnp.max(moved)) < 1e-12
    _, plain_steps, _ = jax.jit(jax.vmap(lambda o: at_minimum(o, plain)))(obs)
    assert int(jnp.sum(steps)) <= int(jnp.sum(plain_steps))


def _infos(r, r_eval, J):
    op = lx.MatrixLinearOperator(jnp.asarray(J))
    info = FunctionInfo.ResidualJac
    return info(jnp.asarray(r), op), info(jnp.asarray(r_eval), op)


def test_rounding_level_step_accepted():
    """At a minimum (Jᵀr = 0) a tiny step whose true 'reduction' is a rounding-level increase:
    the classical ratio test rejects it and shrinks the step; the rounding-aware one accepts
    it and keeps the step size. A step that really increases the loss is still rejected."""
    rng = np.random.default_rng(4)
    J = rng.normal(size=(20, 4))
    r = rng.normal(size=20)
    r = r - J @ np.linalg.lstsq(J, r, rcond=None)[0]  # Jᵀ r = 0
    y = jnp.asarray(rng.normal(size=4))
    y_diff = 1e-12 * rng.normal(size=4)
    y_eval = y + jnp.asarray(y_diff)
    r_eval = r * (1 + 4e-16)  # the loss rises by rounding noise
    f_info, f_eval_info = _infos(r, r_eval, J)
    state = RoundingAwareTrustRegion().init(y, f_info)
    state = type(state)(step_size=jnp.array(2.0))
    no = jnp.array(False)

    size, accept, _, _ = optx.ClassicalTrustRegion().step(no, y, y_eval, f_info, f_eval_info, state)
    assert not bool(accept) and float(size) < 2.0
    size, accept, _, new_state = RoundingAwareTrustRegion().step(
        no, y, y_eval, f_info, f_eval_info, state
    )
    assert bool(accept) and float(size) == 2.0 and float(new_state.step_size) == 2.0

    # A real descent step (predicted reduction ½|J d|², far above rounding) that makes the
    # loss worse (the model was wrong): rejected by both.
    big = 0.1 * rng.normal(size=4)
    start = r - J @ big  # the linear model predicts reaching r, the minimum
    worse = start + 3 * rng.normal(size=20)
    f_info, f_eval_info = _infos(start, worse, J)
    for search in (optx.ClassicalTrustRegion(), RoundingAwareTrustRegion()):
        size, accept, _, _ = search.step(no, y, y + jnp.asarray(big), f_info, f_eval_info, state)
        assert not bool(accept) and float(size) < 2.0
    # The same step when it does what the model predicts: accepted by both.
    f_info, f_eval_info = _infos(start, r, J)
    for search in (optx.ClassicalTrustRegion(), RoundingAwareTrustRegion()):
        _, accept, _, _ = search.step(no, y, y + jnp.asarray(big), f_info, f_eval_info, state)
        assert bool(accept)
