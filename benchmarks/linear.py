"""Throughput of the linear calibration: `calibrate_batch` against references in the same run.

    python benchmarks/linear.py [--rigs 1024] [--loop-rigs 128] [--repeats 7]

Rigs: 3 views × 3 spheres × 200 contour points, σ = 0.5 px, float64, random cameras. Printed:
rigs/s of `jaxcal.calibrate_batch` (jitted, compile excluded, median of the repeats), of a plain
NumPy per-rig loop of the same algorithm (`numpy_reference.calibrate_numpy`), and of the bare
`cv2.fitEllipseDirect` loop over the 9 sphere images of each rig (the conic fits alone), with
the ratios, and how far the two implementations' K agree.
"""

import argparse
import pathlib
import sys

import jax

jax.config.update("jax_enable_x64", True)

import cv2  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal import synth  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from _timing import median_seconds  # noqa: E402
from numpy_reference import calibrate_numpy  # noqa: E402


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rigs", type=int, default=1024)
    parser.add_argument("--loop-rigs", type=int, default=128, help="rigs for the Python loops")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--method", default="icp", choices=["icp", "ovp"])
    args = parser.parse_args(argv)

    keys = jax.random.split(jax.random.PRNGKey(0), args.rigs)
    make = jax.jit(jax.vmap(lambda k: synth.random_rig(k, 3, 3, 200, noise_px=0.5)))
    rigs = jax.block_until_ready(make(keys))
    points, mask = rigs.points, rigs.mask

    def run_jax():
        return jax.block_until_ready(jaxcal.calibrate_batch(points, mask, method=args.method))

    cals = run_jax()  # compile
    t_jax = median_seconds(run_jax, args.repeats)

    n_loop = min(args.loop_rigs, args.rigs)
    points_np = np.asarray(points[:n_loop])
    points_f32 = points_np.astype(np.float32)

    def run_numpy():
        return [calibrate_numpy(p, method=args.method) for p in points_np]

    def run_cv2():
        for rig in points_f32:
            for view in rig:
                for contour in view:
                    cv2.fitEllipseDirect(contour)

    k_numpy = np.array(run_numpy())
    t_numpy = median_seconds(run_numpy, max(1, args.repeats // 2))
    t_cv2 = median_seconds(run_cv2, max(1, args.repeats // 2))

    rate_jax = args.rigs / t_jax
    rate_numpy = n_loop / t_numpy
    rate_cv2 = n_loop / t_cv2
    ok = np.asarray(cals.status[:n_loop]) == 0
    k_jax = np.asarray(cals.K[:n_loop])
    agree = np.abs(k_jax - k_numpy)[ok].max(axis=(1, 2)) if ok.any() else np.array([np.nan])
    fx_err = np.abs(np.asarray(cals.K[:, 0, 0] - rigs.K[:, 0, 0]))

    print(
        f"linear calibration ({args.method}, planes='all'), {args.rigs} rigs of 3 x 3 x 200 "
        f"points, sigma 0.5 px, float64, {jax.devices()[0].platform}"
    )
    print(f"{'path':44s} {'rigs/s':>10s} {'ratio':>8s}")
    print(f"{'jaxcal.calibrate_batch (jit, vmap)':44s} {rate_jax:10.0f} {1.0:8.2f}")
    print(
        f"{'NumPy per-rig loop, same algorithm':44s} {rate_numpy:10.0f} "
        f"{rate_numpy / rate_jax:8.3f}"
    )
    print(
        f"{'cv2.fitEllipseDirect loop, 9 fits per rig':44s} {rate_cv2:10.0f} "
        f"{rate_cv2 / rate_jax:8.3f}"
    )
    print(f"speed-up over the NumPy loop: {rate_jax / rate_numpy:.1f}x")
    print(
        f"status OK: {float(jnp.mean(cals.status == 0)):.3f} of rigs; median |fx error| "
        f"{np.median(fx_err):.2f} px"
    )
    print(f"max |K_jax - K_numpy| over the {n_loop} loop rigs: median {np.median(agree):.2e} px")


if __name__ == "__main__":
    main()
