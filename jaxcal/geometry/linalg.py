"""LAPACK's dense linear algebra, one matrix at a time under `vmap`.

jaxlib 0.10's LAPACK kernels split a batch of matrices over XLA's intra-op thread pool once the
batch holds more than 2e5 flops (by their estimate: 1,500 symmetric 3 × 3 eigenproblems, eight
49 × 49 Cholesky factorisations), and block until the pieces are done, on a thread of that same
pool. When every thread of the pool does so at once, none is left to do the pieces and the
process hangs for good. With one host device per core (`--xla_force_host_platform_device_count`,
which the command line and the benchmarks set) the devices' programs run on that pool at once,
so it happens (measured on 2 cores: `calibrate_batch` of 1,024 rigs with `chunk=None` hung on
its second call, `calibrate_cameras_batch` with `chunk=8` on its second). Under `vmap` the
functions here call LAPACK on one matrix after the other (`jax.custom_batching.sequential_vmap`),
which never splits: the same routine on the same matrix, so the same values as `jnp.linalg`'s.

Derivatives: `eigh`, `eigvalsh` and `inv` have JAX's own rules (written out: a sequential map has
none); `cholesky` and `cho_solve` have none (`refine.joint` differentiates its solves through
`lax.custom_linear_solve`).
"""

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jaxtyping import Array, Float


def _one_at_a_time(fn):
    """`fn` of one matrix `(n, n)`, applied to `(*batch, n, n)` (leading axes and `vmap`
    axes alike) one matrix after the other."""

    @jax.custom_batching.sequential_vmap
    def each(a):
        if a.ndim == 2:
            return fn(a)
        flat = a.reshape((-1,) + a.shape[-2:])
        out = jax.lax.map(fn, flat)
        return jax.tree_util.tree_map(lambda x: x.reshape(a.shape[:-2] + x.shape[1:]), out)

    return each


_eigh = _one_at_a_time(jnp.linalg.eigh)
_inv = _one_at_a_time(jnp.linalg.inv)


def _mT(x):
    return jnp.swapaxes(x, -1, -2)


@jax.custom_jvp
def eigh(a: Float[Array, "*B n n"]) -> tuple[Float[Array, "*B n"], Float[Array, "*B n n"]]:
    """`jnp.linalg.eigh(a)` of symmetric matrices (the input symmetrised): eigenvalues
    ascending and eigenvectors as columns."""
    return _eigh(a)


@eigh.defjvp
def _eigh_jvp(primals, tangents):
    (a,), (a_dot,) = primals, tangents
    w, v = eigh(a)
    a_dot = 0.5 * (a_dot + _mT(a_dot))
    projected = _mT(v) @ a_dot @ v
    eye = jnp.broadcast_to(jnp.eye(a.shape[-1], dtype=a.dtype), a.shape)
    gaps = 1.0 / (eye + w[..., None, :] - w[..., :, None]) - eye  # 1 / (w_j − w_i), 0 diagonal
    return (w, v), (jnp.diagonal(projected, axis1=-2, axis2=-1), v @ (gaps * projected))


def eigvalsh(a: Float[Array, "*B n n"]) -> Float[Array, "*B n"]:
    """`jnp.linalg.eigvalsh(a)`: the eigenvalues of symmetric matrices, ascending."""
    return eigh(a)[0]


@jax.custom_jvp
def inv(a: Float[Array, "*B n n"]) -> Float[Array, "*B n n"]:
    """`jnp.linalg.inv(a)`."""
    return _inv(a)


@inv.defjvp
def _inv_jvp(primals, tangents):
    (a,), (a_dot,) = primals, tangents
    a_inv = inv(a)
    return a_inv, -a_inv @ a_dot @ a_inv


@jax.custom_batching.sequential_vmap
def cholesky(a: Float[Array, "n n"]) -> Float[Array, "n n"]:
    """`jnp.linalg.cholesky(a)`: the lower factor (NaN where not positive definite). Not
    differentiable."""
    return jnp.linalg.cholesky(a)


@jax.custom_batching.sequential_vmap
def cho_solve(lower: Float[Array, "n n"], b: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
    """`jax.scipy.linalg.cho_solve((lower, True), b)`: `L Lᵀ x = b` for one or several
    right-hand sides. Not differentiable."""
    return jsl.cho_solve((lower, True), b)
