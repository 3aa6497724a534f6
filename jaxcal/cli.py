"""The `jaxcal` command line.

    jaxcal demo [--views 3] [--spheres 3] [--points 200] [--noise 0.5] [--seed 0] [--method icp]
                [--refine] [--constraint zero_skew] ...

`demo` makes a synthetic rig with a known camera, calibrates it and prints the result against
the truth. Messages go to standard error, results to standard output.
"""

import argparse
import sys


def _demo(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import jaxcal
    from jaxcal import synth

    key = jax.random.PRNGKey(args.seed)
    make = jax.jit(synth.random_rig, static_argnums=(1, 2, 3))
    rig = make(key, args.views, args.spheres, args.points, noise_px=args.noise)
    if not bool(rig.ok):
        print("could not place the spheres; try another --seed", file=sys.stderr)
        return 1
    print(
        f"synthetic rig: {args.views} view(s) x {args.spheres} sphere(s) x {args.points} points, "
        f"noise {args.noise} px, method {args.method}",
        file=sys.stderr,
    )
    cal = jaxcal.calibrate(
        rig.points, rig.mask, method=args.method, constraints=args.constraint, refine=args.refine
    )
    truth, est = np.asarray(rig.K), np.asarray(cal.K)
    names = [("fx", 0, 0), ("fy", 1, 1), ("skew", 0, 1), ("u0", 0, 2), ("v0", 1, 2)]
    header = f"{'':6s}{'true':>12s}{'estimated':>12s}{'error':>10s}"
    print(header + (f"{'1-sigma':>10s}" if cal.std else ""))
    for name, i, j in names:
        row = f"{name:6s}{truth[i, j]:12.3f}{est[i, j]:12.3f}{est[i, j] - truth[i, j]:10.3f}"
        if name in cal.std:
            row += f"{float(cal.std[name]):10.3f}"
        print(row)
    print(f"status {cal.status.name}, RMS contour residual {float(cal.rms_px):.3f} px")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="jaxcal", description="Camera calibration from images of spheres."
    )
    commands = parser.add_subparsers(dest="command", required=True)
    demo = commands.add_parser(
        "demo", help="calibrate a synthetic rig with a known camera and compare"
    )
    demo.add_argument("--views", type=int, default=3, help="views (default 3)")
    demo.add_argument("--spheres", type=int, default=3, help="spheres per view (default 3)")
    demo.add_argument("--points", type=int, default=200, help="contour points per sphere image")
    demo.add_argument("--noise", type=float, default=0.5, help="pixel noise sigma (default 0.5)")
    demo.add_argument("--seed", type=int, default=0, help="random seed")
    demo.add_argument("--method", choices=["icp", "ovp"], default="icp")
    demo.add_argument(
        "--refine", action="store_true", help="refine by Levenberg-Marquardt, with 1-sigma values"
    )
    demo.add_argument(
        "--constraint",
        action="append",
        default=[],
        choices=["zero_skew", "unit_aspect"],
        help="add a constraint on K (repeatable)",
    )
    demo.set_defaults(func=_demo)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as error:
        print(f"jaxcal: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
