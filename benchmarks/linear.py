"""Throughput of the linear calibration: `calibrate_batch` against references in the same run.

    python benchmarks/linear.py [--rigs 1024] [--loop-rigs 128] [--repeats 7]

Rigs: 3 views × 3 spheres × 200 contour points, σ = 0.5 px, float64, random cameras. Printed:
rigs/s of `jaxcal.calibrate_batch` (jitted, compile excluded, median of the repeats), of a plain
NumPy per-rig loop of the same algorithm (`numpy_reference.calibrate_numpy`), and of the bare
`cv2.fitEllipseDirect` loop over the 9 sphere images of each rig (the conic fits alone), with
the ratios, and how far the two implementations' K agree.
"""

import argparse
import os
import pathlib
import sys
import time

# Every core a JAX device (the batches spread over them) unless XLA_FLAGS is set: before
# `import jaxcal`, which starts JAX.
os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

import jax  # noqa: E402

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
        f"points, sigma 0.5 px, float64, {len(jax.devices())} {jax.devices()[0].platform} "
        "device(s)"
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
    devices_side_by_side(points, mask, args.method, args.repeats)


def devices_side_by_side(points, mask, method, repeats):
    """`calibrate_batch` on one device and on every device, interleaved; medians, the ratio,
    CPU time over wall time (≈ the cores it got) and the load average."""
    devices = jax.devices()
    cases = {1: devices[:1], len(devices): devices}
    if len(cases) == 1:
        print(f"one device ({devices[0].platform}): set {os.environ.get('XLA_FLAGS')!r}")
        return
    out = {
        n: jaxcal.calibrate_batch(points, mask, method=method, devices=d) for n, d in cases.items()
    }
    same = all(
        np.array_equal(np.asarray(a), np.asarray(b))
        for a, b in zip(jax.tree.leaves(out[1]), jax.tree.leaves(out[len(devices)]), strict=True)
    )
    wall, cpu = {n: [] for n in cases}, {n: [] for n in cases}
    load = os.getloadavg()[0]
    for _ in range(repeats):
        for n, d in cases.items():
            t, c = time.perf_counter(), time.process_time()
            jax.block_until_ready(jaxcal.calibrate_batch(points, mask, method=method, devices=d))
            wall[n].append(time.perf_counter() - t)
            cpu[n].append((time.process_time() - c) / wall[n][-1])
    n_rigs = points.shape[0]
    for n in cases:
        print(
            f"{n} device(s): {n_rigs / np.median(wall[n]):8.0f} rigs/s (median of {repeats}, "
            f"interleaved), CPU/wall {np.median(cpu[n]):.2f}"
        )
    ratio = np.median(wall[1]) / np.median(wall[len(devices)])
    print(
        f"{len(devices)} devices / 1 device: {ratio:.2f}x; bit-identical: {same}; load average "
        f"{load:.1f} before, {os.getloadavg()[0]:.1f} after, on {os.cpu_count()} cores"
    )


if __name__ == "__main__":
    main()
