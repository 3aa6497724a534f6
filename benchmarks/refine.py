"""Throughput of the refinement: `calibrate_batch(refine=True)` against a SciPy loop, same run.

    python benchmarks/refine.py [--rigs 256] [--loop-rigs 64] [--repeats 5]

Rigs: 3 views × 3 spheres × 200 contour points, σ = 0.5 px, float64, random cameras and
layouts. Printed: rigs/s of `jaxcal.calibrate_batch(refine=True)` (linear start, ellipse
statistics, optimistix LM with arrow-structured steps; jitted, compile excluded, median of the
repeats), and of `scipy.optimize.least_squares(method="lm")` looped over the same rigs from the
same linear starts, on the full per-point problem (1,800 Sampson residuals, K and 9 sphere
centres) with a jitted JAX residual and Jacobian, with the ratio, and the accuracy of both
against the truth (the data reduction must lose nothing). Then the efficiency over all the
rigs: each OK rig's error of fx, fy, u0, v0 in units of its own Cramér–Rao bound
(`jaxcal.crlb` at the true rig), RMS over the rigs (1 at the bound; sampling error about
1/√(2 n)), against the target.
"""

import argparse
import os
import pathlib
import sys

# Every core a JAX device (the batches spread over them) unless XLA_FLAGS is set: before
# `import jaxcal`, which starts JAX.
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal import synth  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from _timing import median_seconds  # noqa: E402


NOISE_PX = 0.5
TARGET_RIGS_PER_S = 3000
TARGET_EFFICIENCY = 1.1
K_ENTRIES = {"fx": (0, 0), "fy": (1, 1), "u0": (0, 2), "v0": (1, 2)}


def per_point_residuals(y, points, K0, q0):
    """The full problem as a user would write it for SciPy: Sampson distances (pixels) of all
    contour points to the sphere images of K (5 parameters, in focal units around K0) and the
    sphere centres q (radius units, relative to |q0|)."""
    f = jnp.sqrt(K0[0, 0] * K0[1, 1])
    K = K0.at[0, 0].add(f * y[0]).at[1, 1].add(f * y[1]).at[0, 1].add(f * y[2])
    K = K.at[0, 2].add(f * y[3]).at[1, 2].add(f * y[4])
    q = q0 + jnp.linalg.norm(q0, axis=-1, keepdims=True) * y[5:].reshape(-1, 3)
    conics = jax.vmap(jaxcal.sphere_conic, in_axes=(0, None, None))(q, 1.0, K)
    return jax.vmap(jaxcal.sampson_distance)(conics, points).reshape(-1), K


def scipy_loop(points, lin):
    """SciPy LM on the per-point problem, one rig at a time, from the linear start."""
    n_rigs, n_views, n_spheres, n_points = points.shape[:4]
    m = n_views * n_spheres
    fun = jax.jit(lambda y, p, K0, q0: per_point_residuals(y, p, K0, q0)[0])
    jac = jax.jit(jax.jacfwd(lambda y, p, K0, q0: per_point_residuals(y, p, K0, q0)[0]))
    rigs = [
        (points[i].reshape(m, n_points, 2), lin.K[i], lin.centres[i].reshape(m, 3))
        for i in range(n_rigs)
    ]
    y0 = np.zeros(5 + 3 * m)
    fun(y0, *rigs[0]).block_until_ready()  # compile outside the timing
    jac(y0, *rigs[0]).block_until_ready()

    def run():
        out = []
        for rig in rigs:
            sol = scipy.optimize.least_squares(
                lambda y, r=rig: np.asarray(fun(y, *r)),
                y0,
                jac=lambda y, r=rig: np.asarray(jac(y, *r)),
                method="lm",
            )
            out.append(np.asarray(per_point_residuals(jnp.asarray(sol.x), *rig)[1]))
        return np.array(out)

    return run


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rigs", type=int, default=256)
    parser.add_argument("--loop-rigs", type=int, default=64, help="rigs for the SciPy loop")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)

    keys = jax.random.split(jax.random.PRNGKey(0), args.rigs)
    make = jax.jit(jax.vmap(lambda k: synth.random_rig(k, 3, 3, 200, noise_px=NOISE_PX)))
    rigs = jax.block_until_ready(make(keys))

    def run_jax():
        return jax.block_until_ready(jaxcal.calibrate_batch(rigs.points, rigs.mask, refine=True))

    cals = run_jax()  # compile
    t_jax = median_seconds(run_jax, args.repeats)

    n_loop = min(args.loop_rigs, args.rigs)
    lin = jaxcal.calibrate_batch(rigs.points[:n_loop], rigs.mask[:n_loop])
    run_scipy = scipy_loop(rigs.points[:n_loop], lin)
    k_scipy = run_scipy()
    t_scipy = median_seconds(run_scipy, max(1, args.repeats // 2))

    rate_jax, rate_scipy = args.rigs / t_jax, n_loop / t_scipy
    truth = np.asarray(rigs.K[:n_loop])
    ok = np.asarray(cals.status[:n_loop]) == 0
    err = {
        "linear": np.asarray(lin.K) - truth,
        "jaxcal": np.asarray(cals.K[:n_loop]) - truth,
        "scipy": k_scipy - truth,
    }
    print(
        f"refinement, {args.rigs} rigs of 3 x 3 x 200 points, sigma 0.5 px, float64, "
        f"{jax.devices()[0].platform}"
    )
    print(f"{'path':52s} {'rigs/s':>9s} {'ratio':>7s}")
    print(f"{'jaxcal.calibrate_batch(refine=True), jit + vmap':52s} {rate_jax:9.1f} {1.0:7.2f}")
    print(
        f"{'scipy least_squares(lm) loop, per-point problem':52s} {rate_scipy:9.1f} "
        f"{rate_scipy / rate_jax:7.3f}"
    )
    print(f"speed-up over the SciPy loop: {rate_jax / rate_scipy:.1f}x")
    print(
        f"status OK: {float(jnp.mean(cals.status == 0)):.3f}; RMS error over the {n_loop} "
        "loop rigs (px):"
    )
    for name, (i, j) in K_ENTRIES.items():
        row = "  ".join(f"{k} {np.sqrt(np.mean(e[ok, i, j] ** 2)):6.3f}" for k, e in err.items())
        print(f"  {name}: {row}")
    diff = np.abs(np.asarray(cals.K[:n_loop]) - k_scipy)[ok].max(axis=(1, 2))
    print(f"median max |K_jaxcal - K_scipy|: {np.median(diff):.3e} px")

    bound = jax.jit(jax.vmap(lambda K, c: jaxcal.crlb(K, c, noise_px=NOISE_PX).std))
    std = bound(rigs.K, rigs.centres)
    ok_all = np.asarray(cals.status) == 0
    err_all = np.asarray(cals.K) - np.asarray(rigs.K)
    ratios = {}
    for name, (i, j) in K_ENTRIES.items():
        z = err_all[ok_all, i, j] / np.asarray(std[name])[ok_all]
        ratios[name] = float(np.sqrt(np.mean(z**2)))
    row = "  ".join(f"{k} {v:.3f}" for k, v in ratios.items())
    print(f"RMSE / CRLB over the {int(ok_all.sum())} OK rigs: {row}")
    worst = max(ratios.values())
    print(
        f"targets: >= {TARGET_RIGS_PER_S:,} rigs/s: {rate_jax:,.0f} "
        f"({'met' if rate_jax >= TARGET_RIGS_PER_S else 'not met'}); RMSE/CRLB <= "
        f"{TARGET_EFFICIENCY}: {worst:.3f} ({'met' if worst <= TARGET_EFFICIENCY else 'not met'})"
    )


if __name__ == "__main__":
    main()
