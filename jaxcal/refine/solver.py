"""The Levenberg–Marquardt solver of the refinements: optimistix, with two pieces of our own.

`ArrowCholesky`, a lineax solver for least-squares problems whose normal equations are
arrow-shaped, and `RoundingAwareTrustRegion`, which accepts steps whose predicted gain is at
rounding level so that the solve terminates instead of rejecting them forever; such a step,
once within the tolerance in the parameters, also ends the solve (`LevenbergMarquardt.step`),
where the Cauchy test on the residuals cannot pass for their rounding noise (float32).

Bundle adjustment's structure: `g` global parameters followed by `M` blocks of `b` parameters,
where each residual depends on the globals and at most one block. Then `JᵀJ` (plus LM's
damping) is `[[U, W], [Wᵀ, V]]` with `V` block diagonal, and the step follows from the
`g × g` Schur complement `U − W V⁻¹ Wᵀ`: O(M) small blocks instead of an `(g + bM)`-square
factorisation. The small factorisations are unrolled elementwise (`jaxcal._small`), which is
what XLA's CPU backend runs fast under `vmap`.
"""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array

from ..geometry.algebra import cho_solve, cholesky_solve_unrolled, cholesky_unrolled


class ArrowCholesky(lx.AbstractLinearSolver):
    """Least-squares solve of `A x ≈ v` through arrow-shaped normal equations.

    **Arguments:**

    - `n_global`: number of leading global parameters `g`.
    - `block`: size `b` of each per-block parameter group that follows.

    The operator's input must be one flat vector of `g + bM` parameters. Only the blocks of
    `AᵀA` that the structure allows to be non-zero are used.
    """

    n_global: int = eqx.field(static=True)
    block: int = eqx.field(static=True, default=3)
    row_blocks: tuple[int, ...] | None = eqx.field(static=True, default=None)
    """The block each residual row depends on (−1: the globals only), where known: then the
    Jacobian comes from `g + b` products of the operator with coloured tangents (the globals
    one by one, then parameter k of every block at once) rather than `g + bM` (Curtis, Powell
    and Reid's column grouping). A damping block appended by Levenberg–Marquardt (one row per
    parameter) is recognised. None: the operator is materialised whole."""

    def init(self, operator, options):
        del options
        in_struct = operator.in_structure()
        if not (isinstance(in_struct, jax.ShapeDtypeStruct) and len(in_struct.shape) == 1):
            raise ValueError("ArrowCholesky needs a flat vector of parameters")
        g, b = self.n_global, self.block
        m_blocks = (in_struct.shape[0] - g) // b
        if self.row_blocks is None:
            matrix = operator.as_matrix()
            a_g = matrix[:, :g]
            a_s = matrix[:, g:].reshape(matrix.shape[0], m_blocks, b)
            members = None
            v = jnp.einsum("rma,rmb->mab", a_s, a_s)
            w = jnp.einsum("rg,rmb->mgb", a_g, a_s)
        else:
            a_g, a_s, members = self._coloured(operator, m_blocks)
            # Every row holds one block's columns: the blocks' sums by a 0/1 matrix product.
            v = (members @ (a_s[:, :, None] * a_s[:, None, :]).reshape(-1, b * b))
            v = v.reshape(m_blocks, b, b)
            outer_gs = (a_g[:, :, None] * a_s[:, None, :]).reshape(a_g.shape[0], g * b)
            w = (members @ outer_gs).reshape(m_blocks, g, b)
        u = a_g.T @ a_g
        v_chol = jax.vmap(cholesky_unrolled)(v)
        # V⁻¹ Wᵀ for every block, then the Schur complement.
        # (M, g, b): row k of block m is V_m⁻¹ applied to column k of W_mᵀ, i.e. (W V⁻¹)_m.
        v_inv_wt = jax.vmap(lambda lo, wm: jax.vmap(lambda c: cho_solve(lo, c))(wm))(v_chol, w)
        schur = u - jnp.einsum("mgb,mhb->gh", w, v_inv_wt)
        return (a_g, a_s, members), w, v_chol, v_inv_wt, schur

    def _coloured(self, operator, m_blocks):
        """`(A_g (R, g), A_s, members)` from `g + b` products: with `row_blocks`, `A_s (R, b)`
        holds each row's own block's columns and `members (M, R)` says which rows are whose."""
        g, b = self.n_global, self.block
        n = g + b * m_blocks
        dtype = operator.in_structure().dtype
        # The operator is linear: its JVP at zero is itself, and unlike a vmapped call this
        # leaves the (closure-converted) function's own argument unbatched (as `refine.joint`).
        zero = jnp.zeros(n, dtype)
        products = jax.vmap(lambda t: jax.jvp(operator.mv, (zero,), (t,))[1])(
            jnp.asarray(coloured_tangents(g, b, m_blocks), dtype)
        )
        columns = jnp.concatenate(
            [leaf.reshape(g + b, -1) for leaf in jax.tree_util.tree_leaves(products)], axis=1
        ).T  # (R, g + b)
        rows = np.asarray(self.row_blocks)
        if columns.shape[0] == rows.size + n:  # Levenberg–Marquardt's damping rows √λ I
            rows = np.concatenate([rows, -np.ones(g, int), np.repeat(np.arange(m_blocks), b)])
        members = jnp.asarray(block_members(rows, m_blocks, columns.shape[0]), dtype)
        return columns[:, :g], columns[:, g:], members

    def compute(self, state, vector, options: dict[str, Any]):
        del options
        (a_g, a_s, members), w, v_chol, v_inv_wt, schur = state
        flat = jnp.concatenate([leaf.reshape(-1) for leaf in jax.tree_util.tree_leaves(vector)])
        g, b = self.n_global, self.block
        rhs_g = a_g.T @ flat
        if members is None:
            rhs_s = jnp.einsum("rmb,r->mb", a_s, flat)
        else:
            rhs_s = members @ (a_s * flat[:, None])
        v_inv_rhs = jax.vmap(cho_solve)(v_chol, rhs_s)
        x_g = self.schur_solve(schur, rhs_g - jnp.einsum("mgb,mb->g", w, v_inv_rhs))
        x_s = v_inv_rhs - jnp.einsum("mgb,g->mb", v_inv_wt, x_g)
        solution = jnp.concatenate([x_g, x_s.reshape(-1)])
        return solution, lx.RESULTS.successful, {}

    def schur_solve(self, schur, rhs):
        """Solve with the Schur complement (g × g): an unrolled Cholesky, for small g."""
        return cholesky_solve_unrolled(schur, rhs)

    def transpose(self, state, options):
        raise NotImplementedError("ArrowCholesky solves Levenberg–Marquardt steps only")

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True


def coloured_tangents(n_global: int, block: int, n_blocks: int) -> np.ndarray:
    """`(g + b, g + bM)` 0/1 tangents: each global parameter alone, then parameter `k` of
    every block at once. Where every residual depends on the globals and one block at most,
    the products with these give every column of the Jacobian."""
    g, b = n_global, block
    tangents = np.zeros((g + b, g + b * n_blocks))
    tangents[:g, :g] = np.eye(g)
    for k in range(b):
        tangents[g + k, g + k :: b] = 1.0
    return tangents


def block_members(row_blocks, n_blocks: int, n_rows: int) -> np.ndarray:
    """`(M, R)` 0/1: which rows depend on which block (`row_blocks`, −1 for none)."""
    rows = np.asarray(row_blocks)
    if rows.size != n_rows:
        raise ValueError(f"row_blocks has {rows.size} rows, the residuals {n_rows}")
    return (rows[None, :] == np.arange(n_blocks)[:, None]).astype(float)


def coloured_jacobian(fn: Callable, y: Array, n_global: int, row_blocks, block: int = 3):
    """The dense Jacobian `(R, n)` of `fn: (n,) → (R,)` at `y` from `g + b` Jacobian–vector
    products (`coloured_tangents`) instead of `n`, for residuals whose rows depend on the
    globals and the block `row_blocks[r]` only; the same values as `jax.jacfwd(fn)(y)`."""
    m_blocks = (y.shape[0] - n_global) // block
    _, linear = jax.linearize(fn, y)
    tangents = jnp.asarray(coloured_tangents(n_global, block, m_blocks), y.dtype)
    columns = jax.vmap(linear)(tangents).T  # (R, g + b)
    members = jnp.asarray(block_members(row_blocks, m_blocks, columns.shape[0]), y.dtype)
    spread = members.T[:, :, None] * columns[:, None, n_global:]  # (R, M, b)
    return jnp.concatenate([columns[:, :n_global], spread.reshape(columns.shape[0], -1)], axis=1)


NEGLIGIBLE_GAIN = 1e-10
"""A step whose predicted reduction of the loss is at most this fraction of the loss (or 64 eps,
whichever is larger) is at rounding level. The loss's rounding is not eps: its residuals are
small differences of quantities hundreds of pixels large, each rounded to eps of those, so the
loss carries a relative rounding noise of about eps · |x| / |r| (measured at joint minima in
float64: 1e-12, a hundred times 64 eps). A reduction of 1e-10 of the loss moves the parameters
by ~1e-5 of their standard deviations."""


MIN_FINAL_STEP_SIZE = 1.0
"""The refinements' `final_step_size`: LM's damping `1 / step_size` at most 1 is negligible
against their `JᵀJ` (residuals in pixels, parameters in focal and radius units: diagonal
entries of 10⁵ and more), so a step proposed with it is nearly the Gauss–Newton step."""


class RoundingAwareTrustRegion(optx.ClassicalTrustRegion):
    """optimistix's classical trust region, except that a step whose predicted reduction is at
    rounding level is accepted (and the step size kept).

    At a minimum the true reduction of such a step is rounding noise, so the classical ratio
    test rejects it, shrinks the step and repeats until `max_steps`: the termination test only
    runs on accepted steps. Under `vmap` a batch then runs until its unluckiest rig stops.
    """

    def init(self, y, f_info_struct):
        # optimistix starts from a default-dtype step size, which under x64 promotes a float32
        # problem's damping rows to float64; start in the parameters' dtype instead.
        state = super().init(y, f_info_struct)
        dtype = jnp.result_type(*jax.tree_util.tree_leaves(y))
        return _RoundingState(step_size=state.step_size.astype(dtype), at_rounding=jnp.array(False))

    def step(self, first_step, y, y_eval, f_info, f_eval_info, state):
        step_size, accept, result, _ = super().step(
            first_step, y, y_eval, f_info, f_eval_info, state
        )
        y_diff = jax.tree_util.tree_map(lambda a, b: a - b, y_eval, y)
        predicted = self.predict_reduction(y_diff, f_info)
        f_min = f_info.as_min()
        eps = jnp.finfo(jnp.result_type(f_min)).eps
        negligible = jnp.abs(predicted) <= max(64 * eps, NEGLIGIBLE_GAIN) * jnp.abs(f_min)
        kept = jnp.where(negligible, state.step_size, step_size).astype(state.step_size.dtype)
        keep = _RoundingState(step_size=kept, at_rounding=negligible & ~first_step)
        return keep.step_size, accept | negligible, result, keep


class _RoundingState(eqx.Module):
    step_size: Array
    at_rounding: Array = eqx.field(default_factory=lambda: jnp.array(False))
    """Whether the step just taken was accepted for a predicted gain at rounding level: the
    loss cannot tell the step from no step in this dtype (`LevenbergMarquardt.step` uses it
    in place of the Cauchy test on the residuals)."""


def _quiet(**kwargs):
    del kwargs


class LevenbergMarquardt(optx.AbstractGaussNewton):
    """Levenberg–Marquardt as `optimistix.LevenbergMarquardt` (damped Newton descent, classical
    trust region), with the arrow-structured step solve and the rounding-aware trust region.

    **Arguments:**

    - `rtol`, `atol`: Cauchy termination tolerances.
    - `n_global`: the number of leading global parameters (the rest are blocks of 3).
    - `row_blocks`: the block of each residual (`ArrowCholesky.row_blocks`), where known.
    - `final_step_size`: where given, a step proposed from an accepted point with at least
      this trust-region step size (damping `1 / step_size`, to be negligible against `JᵀJ`)
      and within the tolerance ends the solve, taken without evaluating the residuals there
      (`step`); after rejected steps the damping is larger, and a small step says nothing
      about convergence. None: optimistix's termination alone.
    """

    rtol: float
    atol: float
    norm: Callable[[Array], Array]
    descent: optx.DampedNewtonDescent
    search: RoundingAwareTrustRegion
    verbose: Callable[..., None]
    final_step_size: float | None = eqx.field(static=True)

    def __init__(
        self,
        rtol: float,
        atol: float,
        n_global: int,
        row_blocks: tuple[int, ...] | None = None,
        final_step_size: float | None = None,
    ):
        self.rtol = rtol
        self.atol = atol
        self.final_step_size = final_step_size
        self.norm = optx.max_norm
        self.descent = optx.DampedNewtonDescent(
            linear_solver=ArrowCholesky(n_global=n_global, row_blocks=row_blocks)
        )
        self.search = RoundingAwareTrustRegion()
        self.verbose = _quiet

    def step(self, fn, y, args, options, state, tags):
        """optimistix's Gauss–Newton step, with a rounding-aware termination test.

        optimistix stops (on an accepted step) when both the step and the change of every
        residual are within `atol + rtol × |·|` (Cauchy). The residuals' part cannot pass when
        their rounding noise exceeds that tolerance (float32: residuals computed from pixel
        coordinates of hundreds of pixels), and LM would run to its step limit at the minimum.
        Here a step that is within the tolerance in the parameters and whose predicted gain is
        at the rounding level of the loss (accepted for that by `RoundingAwareTrustRegion`)
        also ends the solve: the loss cannot tell it from no step. Either test stops; the
        first step (no previous point) never does. Where the Cauchy test passes first (float64,
        as a rule) nothing changes.
        """
        new_y, new_state, aux = super().step(fn, y, args, options, state, tags)
        small = self._within_tolerance(new_y, y)
        done = new_state.terminate | (new_state.search_state.at_rounding & small)
        if self.final_step_size is None:
            return new_y, eqx.tree_at(lambda s: s.terminate, new_state, done), aux
        # The step just proposed from an accepted point, nearly undamped and within the
        # tolerance: the solve has converged, and the step is taken without evaluating the
        # function there (it changes the parameters by less than the tolerance, and Gauss–
        # Newton's error after it is of its square: zero-residual problems end exact).
        proposed = new_state.y_eval
        accepted = new_state.num_steps_since_acceptance == 0
        undamped = new_state.search_state.step_size >= self.final_step_size
        final = ~done & accepted & undamped & self._within_tolerance(proposed, new_y)
        new_y = jax.tree_util.tree_map(lambda a, b: jnp.where(final, a, b), proposed, new_y)
        new_state = eqx.tree_at(lambda s: s.terminate, new_state, done | final)
        return new_y, new_state, aux

    def _within_tolerance(self, new_y, y):
        """Whether `new_y − y` is within `atol + rtol × |new_y|` (max norm)."""
        y_diff = jax.tree_util.tree_map(lambda a, b: a - b, new_y, y)
        scale = jax.tree_util.tree_map(lambda a: self.atol + self.rtol * jnp.abs(a), new_y)
        ratio = jax.tree_util.tree_map(lambda d, s: jnp.abs(d) / s, y_diff, scale)
        return self.norm(ratio) < 1
