"""Several cameras: accuracy of each camera alone (then posed) against the joint refinement,
and the throughput of `calibrate_cameras_batch`.

    python benchmarks/cameras.py [--rigs 128] [--repeats 3] [--sigma 0.5] [--distortion]

Rigs (`jaxcal.synth.camera_rigs.random_camera_rig`, the benchmark layout): 5 cameras (640 × 480)
around a 0.5 m workspace, 1–2 m away; 3 spheres of radius 50 mm at 10 positions; 200 contour
points per sphere image; Gaussian pixel noise; float64. Printed, as medians over the rigs and
cameras 1…C−1 (camera 0 is the world frame): rotation error (degrees, the paper's
2·arccos|⟨q0, q⟩|), translation error (% of the camera's distance to the workspace and % of
its baseline to camera 0), |Δfx| / fx (%, every camera), and the reported 1-σ values, for

- linear:  each camera's linear (ICP) calibration, its focal lengths made consistent with the
           other cameras' (the joint refinement's start), posed by a rigid fit of its centres;
- single:  each camera refined alone (`calibrate(refine=True)`), posed the same way;
- joint:   `calibrate_cameras` (the joint refinement of every K, pose and world centre).

Then rigs/s of `calibrate_cameras_batch` (linear starts + joint refinement; jitted, compile
excluded, median of the repeats; the default 128 rigs are 8 chunks of 8 rigs on each of two
host devices, a batch large enough that a chunk whose slowest rig needs many steps does not
set the rate alone), in the same run as two baselines: each camera refined alone
then posed by the rigid fit (`calibrate_cameras_batch(refine=False, refine_single=True)`), and
SciPy's `least_squares` (trust-region reflective, dense Jacobian from `jax.jacfwd`, both
jitted) on the same joint problem from the same start as the first stage (the ellipse
statistics; `--scipy-rigs` rigs one at a time), with its final cost against ours.

`--distortion`: every camera with its own k1 ∈ [−0.25, −0.1], k2 ∈ [−0.02, 0.05]; the joint
refinement with `distortion=True` (staged start, per-point residuals), and "single" is each
camera refined alone with distortion (`calibrate(refine=True, distortion=True)`, whose focal
length is UNDETERMINED: the share of such cameras is printed). Also printed: |Δk1| and the RMS
of the normalised errors (estimate − truth) / σ of fx and k1.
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

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal.synth import random_camera_rig  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from _timing import median_seconds  # noqa: E402


def figures(R, t, K, rigs):
    rot = np.degrees(np.asarray(jaxcal.rotation_error(jnp.asarray(R), rigs.R)))[:, 1:]
    dt = np.asarray(jaxcal.translation_error(jnp.asarray(t), rigs.t))[:, 1:]
    dist = 100 * dt / np.asarray(rigs.distance)[:, 1:]
    base = 100 * dt / np.linalg.norm(np.asarray(rigs.t)[:, 1:], axis=-1)
    fx = 100 * np.abs(np.asarray(K)[..., 0, 0] / np.asarray(rigs.K)[..., 0, 0] - 1)
    return rot, dist, base, fx


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rigs", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--sigma", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--distortion", action="store_true", help="k1 = -0.25 ... -0.1 rigs")
    parser.add_argument("--scipy-rigs", type=int, default=4, help="rigs for the SciPy baseline")
    args = parser.parse_args(argv)

    def rig(key):
        if not args.distortion:
            return random_camera_rig(key, noise_px=args.sigma)
        k_rig, k1, k2 = jax.random.split(key, 3)
        dist = jnp.stack(
            [
                jax.random.uniform(k1, (5,), minval=-0.25, maxval=-0.1),
                jax.random.uniform(k2, (5,), minval=-0.02, maxval=0.05),
            ],
            -1,
        )
        return random_camera_rig(k_rig, noise_px=args.sigma, dist=dist)

    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.rigs)
    rigs = jax.block_until_ready(jax.jit(jax.vmap(rig))(keys))
    radii = rigs.radii[0]
    dist = args.distortion

    def run():
        return jax.block_until_ready(
            jaxcal.calibrate_cameras_batch(rigs.points, rigs.mask, radii=radii, distortion=dist)
        )

    start = time.perf_counter()
    joint = run()
    compile_s = time.perf_counter() - start
    cpu_start = time.process_time()
    seconds = median_seconds(run, args.repeats)
    # CPU seconds of this process per batch: on a shared machine the wall time also counts
    # the other processes' share of the cores.
    cpu_seconds = (time.process_time() - cpu_start) / args.repeats

    def run_alone():
        return jax.block_until_ready(
            jaxcal.calibrate_cameras_batch(
                rigs.points, rigs.mask, radii=radii, refine=False, refine_single=True,
                distortion=dist,
            )
        )  # fmt: skip

    start = time.perf_counter()
    alone = run_alone()
    compile_alone_s = time.perf_counter() - start
    seconds_alone = median_seconds(run_alone, args.repeats)
    scipy_s, scipy_cost = scipy_joint(rigs, radii, min(args.scipy_rigs, args.rigs))

    ok = np.asarray(rigs.ok)
    status_ok = np.all(np.asarray(joint.status) == 0, axis=1)
    rows = {
        "linear, consistent f + rigid": figures(
            joint.R_single, joint.t_single, joint.single.K, rigs
        ),
        "single refined + rigid fit": figures(alone.R, alone.t, alone.single.K, rigs),
        "joint refinement": figures(joint.R, joint.t, joint.K, rigs),
    }
    print(
        f"{args.rigs} rigs of 5 cameras x 10 positions x 3 spheres x 200 points, "
        f"sigma {args.sigma} px, float64, {jax.devices()[0].platform}"
        f"{', distortion k1 -0.25..-0.1' if dist else ''}; "
        f"layout ok {ok.mean():.2f}, joint status OK {status_ok.mean():.2f}"
    )
    print("medians over rigs and cameras 1..4 (fx over every camera):")
    print(f"{'':28s} {'rot (deg)':>10s} {'t (% dist)':>11s} {'t (% base)':>11s} {'fx (%)':>8s}")
    for name, (rot, t_dist, base, fx) in rows.items():
        sel = ok[:, None]
        print(
            f"{name:28s} {np.median(rot[np.broadcast_to(sel, rot.shape)]):10.3f} "
            f"{np.median(t_dist[np.broadcast_to(sel, t_dist.shape)]):11.3f} "
            f"{np.median(base[np.broadcast_to(sel, base.shape)]):11.3f} "
            f"{np.median(fx[np.broadcast_to(sel, fx.shape)]):8.3f}"
        )
    std_fx_single = 100 * np.asarray(alone.single.std["fx"] / alone.single.K[..., 0, 0])
    std_fx_joint = 100 * np.asarray(joint.std["fx"] / joint.K[..., 0, 0])
    std_rot = np.degrees(
        np.sqrt(sum(np.asarray(joint.std[n])[:, 1:] ** 2 for n in ("rx", "ry", "rz")))
    )
    std_t = np.sqrt(sum(np.asarray(joint.std[n])[:, 1:] ** 2 for n in ("tx", "ty", "tz")))
    std_t = 100 * std_t / np.asarray(rigs.distance)[:, 1:]
    print(
        f"reported 1-sigma (median): single fx {np.median(std_fx_single):.2f} % "
        f"(range {np.min(std_fx_single):.2f}-{np.max(std_fx_single):.2f} %); joint fx "
        f"{np.median(std_fx_joint):.2f} %, rotation {np.median(std_rot):.3f} deg (norm), "
        f"translation {np.median(std_t):.3f} % of distance (norm)"
    )
    if dist:
        undetermined = np.mean(np.asarray(alone.single.status) == int(jaxcal.Status.UNDETERMINED))
        for name, out in (("single", alone.single), ("joint", joint)):
            dk1 = np.asarray(out.dist[..., 0] - rigs.dist[..., 0])
            z_fx = np.asarray((out.K[..., 0, 0] - rigs.K[..., 0, 0]) / out.std["fx"])
            z_k1 = dk1 / np.asarray(out.std["k1"])
            print(
                f"{name}: median |dk1| {np.median(np.abs(dk1)):.4f}, RMS z fx "
                f"{np.sqrt(np.mean(z_fx**2)):.2f}, k1 {np.sqrt(np.mean(z_k1**2)):.2f}"
            )
        print(
            f"single cameras UNDETERMINED: {100 * undetermined:.0f} %; joint converged "
            f"{100 * np.mean(np.asarray(joint.converged)):.0f} %"
        )
    print(f"joint LM steps: median {np.median(np.asarray(joint.steps)):.0f}")
    print(
        f"calibrate_cameras_batch: {args.rigs / seconds:.2f} rigs/s "
        f"({seconds:.2f} s per batch of {args.rigs}, {cpu_seconds:.2f} CPU s; "
        f"first call with compile {compile_s:.0f} s; "
        f"single-refined variant compile + run {compile_alone_s:.0f} s)"
    )
    print(
        f"  per camera refined then posed: {args.rigs / seconds_alone:.2f} rigs/s "
        f"(joint {seconds_alone / seconds:.2f}x faster)"
    )
    print(
        f"  SciPy least_squares on the joint problem (statistics stage only, start excluded): "
        f"{1 / scipy_s:.2f} rigs/s (the whole joint pipeline "
        f"{args.rigs * scipy_s / seconds:.2f}x faster); "
        f"final cost SciPy / ours: median {np.median(scipy_cost):.6f}"
    )


def scipy_joint(rigs, radii, n_rigs):
    """Median seconds per rig of SciPy's `least_squares` on the joint problem (first stage:
    ellipse statistics, no distortion) from `_rig_start`'s start, and its final cost over the
    cost of jaxcal's first stage, per rig."""
    import scipy.optimize

    from jaxcal._cameras import _rig_start, _start_options
    from jaxcal.refine.joint import joint_residuals
    from jaxcal.refine.refine import Layout

    layout = Layout.make((), False, False, False)
    options = _start_options("icp", False, True, False, 100)
    start_fn = jax.jit(lambda p, m: _rig_start(p, m, radii, **options))
    fn = jax.jit(lambda y, data: joint_residuals(y, data, layout))
    jac = jax.jit(jax.jacfwd(lambda y, data: joint_residuals(y, data, layout)))
    times, costs = [], []
    for i in range(n_rigs):
        start = jax.block_until_ready(start_fn(rigs.points[i], rigs.mask[i]))
        data = start.data
        y0 = np.zeros(start.first.y.shape)
        f = lambda y, data=data: np.asarray(fn(jnp.asarray(y), data))  # noqa: E731
        J = lambda y, data=data: np.asarray(jac(jnp.asarray(y), data))  # noqa: E731
        f(y0), J(y0)  # compile
        t0 = time.perf_counter()
        sol = scipy.optimize.least_squares(f, y0, jac=J, method="trf")
        times.append(time.perf_counter() - t0)
        ours = np.asarray(fn(start.first.y, data))
        costs.append(float(sol.cost / (0.5 * ours @ ours)))
    return float(np.median(times)), np.array(costs)


if __name__ == "__main__":
    main()
