"""Throughput of the refinement: `calibrate_batch(refine=True)` against a SciPy loop, same run.

    python benchmarks/refine.py [--rigs 256] [--loop-rigs 64] [--repeats 5]

Rigs: 3 views × 3 spheres × 200 contour points, σ = 0.5 px, float64, random cameras and
layouts. Printed: rigs/s of `jaxcal.calibrate_batch(refine=True)` (linear start, ellipse
statistics, optimistix LM with arrow-structured steps; jitted, compile excluded, median of the
repeats), and of `scipy.optimize.least_squares(method="lm")` looped over the same rigs from the
same linear starts, on the full per-point problem (1,800 Sampson residuals, K and 9 sphere
centres) with a jitted JAX residual and Jacobian, with the ratio, and the accuracy of both
against the truth (the data reduction must lose nothing).
"""

import argparse
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal import _refine, synth  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from _timing import median_seconds  # noqa: E402


def scipy_loop(points, lin):
    """SciPy LM on the per-point problem, one rig at a time, from the linear start."""
    layout = _refine.Layout.make((), False, False, False, per_point=True)
    n_rigs, n_views, n_spheres, n_points = points.shape[:4]
    m = n_views * n_spheres

    def data_for(i):
        pts = points[i].reshape(m, n_points, 2)
        weight = jnp.ones((m, n_points))
        usable = jnp.asarray(lin.sphere_status[i] == 0).reshape(m)
        q0 = lin.centres[i].reshape(m, 3)
        return _refine.prepare(pts, weight, usable, q0, lin.K[i], jnp.zeros(2))

    fun = jax.jit(lambda y, d: _refine.residuals(y, d, layout))
    jac = jax.jit(lambda y, d: jax.jacfwd(_refine.residuals)(y, d, layout))
    datas = [data_for(i) for i in range(n_rigs)]
    y0 = np.zeros(layout.size + 3 * m)
    fun(y0, datas[0]).block_until_ready()  # compile outside the timing
    jac(y0, datas[0]).block_until_ready()

    def run():
        out = []
        for d in datas:
            sol = scipy.optimize.least_squares(
                lambda y, d=d: np.asarray(fun(y, d)),
                y0,
                jac=lambda y, d=d: np.asarray(jac(y, d)),
                method="lm",
            )
            K, _ = _refine.camera_from_params(jnp.asarray(sol.x[: layout.size]), d.K0, d.dist0,
                                              layout)
            out.append(np.asarray(K))
        return np.array(out)

    return run


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rigs", type=int, default=256)
    parser.add_argument("--loop-rigs", type=int, default=64, help="rigs for the SciPy loop")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)

    keys = jax.random.split(jax.random.PRNGKey(0), args.rigs)
    make = jax.jit(jax.vmap(lambda k: synth.random_rig(k, 3, 3, 200, noise_px=0.5)))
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
    print(f"refinement, {args.rigs} rigs of 3 x 3 x 200 points, sigma 0.5 px, float64, "
          f"{jax.devices()[0].platform}")
    print(f"{'path':52s} {'rigs/s':>9s} {'ratio':>7s}")
    print(f"{'jaxcal.calibrate_batch(refine=True), jit + vmap':52s} {rate_jax:9.1f} {1.0:7.2f}")
    print(f"{'scipy least_squares(lm) loop, per-point problem':52s} {rate_scipy:9.1f} "
          f"{rate_scipy / rate_jax:7.3f}")
    print(f"speed-up over the SciPy loop: {rate_jax / rate_scipy:.1f}x")
    print(f"status OK: {float(jnp.mean(cals.status == 0)):.3f}; RMS error over the {n_loop} "
          "loop rigs (px):")
    for name, (i, j) in {"fx": (0, 0), "fy": (1, 1), "u0": (0, 2), "v0": (1, 2)}.items():
        row = "  ".join(f"{k} {np.sqrt(np.mean(e[ok, i, j] ** 2)):6.3f}" for k, e in err.items())
        print(f"  {name}: {row}")
    diff = np.abs(np.asarray(cals.K[:n_loop]) - k_scipy)[ok].max(axis=(1, 2))
    print(f"median max |K_jaxcal - K_scipy|: {np.median(diff):.3e} px")


if __name__ == "__main__":
    main()
