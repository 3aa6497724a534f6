"""The `jaxcal` command line.

    jaxcal calibrate IMAGES... [--radius R] [--method icp|ovp] [--zero-skew] [--unit-aspect]
                     [--principal-point U,V] [--distortion] [--refine | --no-refine]
                     [--out camera.yaml] [--report DIR] [--every N] [--frames A:B]
    jaxcal locate IMAGES... --camera camera.yaml --radius R [--json] [--every N] [--frames A:B]
    jaxcal demo [--out-dir ./jaxcal-demo] [--views 4] [--spheres 3] [--contours] ...
    jaxcal study CONFIG.toml --out study.zarr [--scheduler tcp://HOST:8786] [--quiet]

`calibrate` detects the spheres in photos of one camera and estimates its intrinsics; `locate`
gives the sphere centres in the camera frame from a camera file; `demo` renders photos of
spheres for a known camera and calibrates them (`--contours`: synthetic contours instead of
photos); `study` runs or resumes a Monte-Carlo study into a Zarr store (`jaxcal.studies.run`).
Results go to standard output, progress and messages to standard error. User errors
(unreadable images, no spheres, bad data) exit with status 1 and one line on standard error;
usage errors exit with status 2.

Pixels follow OpenCV (x right, y down, origin at the centre of the top-left pixel); camera
frames x right, y down, z forward.
"""

import json
import sys
import warnings
from pathlib import Path

from .._devices import default_host_devices
from .._parameters import parameter_lines
from .._status import status_name
from .parser import build_parser


def _say(*parts) -> None:
    print(*parts, file=sys.stderr, flush=True)


def _enable_x64() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)


def _print_parameters(cal, distortion: bool) -> None:
    """Each parameter with its 1-σ, the RMS residual and the status, on standard output."""
    for line in parameter_lines(cal.K, cal.dist, cal.std, distortion=distortion):
        print(line)
    print(f"RMS contour residual {float(cal.rms_px):.4f} px")
    print(f"status {status_name(cal.status)}")


def _constraints(args) -> tuple[str, ...]:
    return tuple(
        name
        for name, on in (("zero_skew", args.zero_skew), ("unit_aspect", args.unit_aspect))
        if on
    )


def _detect_options(args) -> dict:
    return {"max_spheres": args.max_spheres, "min_radius": args.min_radius}


def _frame_options(args) -> dict:
    return {"every": args.every, "frames": args.frames}


def _write_outputs(run, names, out, report, metadata) -> None:
    from ..photos.camera_file import Camera, save_camera
    from ..photos.report import write_report

    camera = Camera.from_calibration(run.calibration, run.image_size, metadata=metadata)
    if out is not None:
        path = save_camera(out, camera)
        _say(f"wrote the camera to {path}")
    if report is not None:
        # All detected outlines are drawn: those left out in red.
        write_report(
            report,
            run.calibration,
            images=run.images,
            image_names=[Path(n).name for n in (run.names or names)],
            contours=(run.points, run.mask),
            camera=camera,
            left_out=run.left_out,
        )
        _say(f"wrote the report to {report}")


def _sphere_count_line(run) -> str:
    detected, used = int(run.mask.any(-1).sum()), int(run.used.any(-1).sum())
    w, h = run.image_size
    left_out = f" ({detected - used} left out as poor fits)" if used < detected else ""
    return f"{len(run.images)} image(s), {used} sphere images{left_out}, {w} x {h} px"


def _calibrate(args) -> int:
    from .._images import calibrate_images

    constraints = _constraints(args)
    run = calibrate_images(
        args.images,
        log=_say,
        radius=args.radius,
        method=args.method,
        constraints=constraints,
        principal_point=args.principal_point,
        distortion=args.distortion,
        refine=args.refine,
        detect_options=_detect_options(args),
        drop_poor_fits=args.drop_poor_fits,
        **_frame_options(args),
    )
    print(_sphere_count_line(run))
    _print_parameters(run.calibration, args.distortion)
    metadata = {
        "method": args.method,
        "images": len(run.images),
        "constraints": ",".join(constraints) or "none",
        "radius": float(args.radius),
    }
    _write_outputs(run, args.images, args.out, args.report, metadata)
    return 0


def _locate(args) -> int:
    from .._images import locate_images
    from ..photos.camera_file import load_camera

    camera = load_camera(args.camera)
    try:
        results = locate_images(
            args.images,
            camera,
            args.radius,
            detect_options=_detect_options(args),
            log=_say,
            **_frame_options(args),
        )
    except ValueError as error:
        raise ValueError(str(error).replace("the camera", f"the camera {args.camera}")) from None
    if args.json:
        json.dump(results, sys.stdout, indent=2)
        print()
        return 0
    print(
        f"sphere centres in the camera frame (x right, y down, z forward), units of the radius "
        f"{args.radius:g}"
    )
    print(f"{'image':30s} {'sphere':>6s} {'x':>12s} {'y':>12s} {'z':>12s}")
    for entry in results:
        for s, (x, y, z) in enumerate(entry["centres"]):
            print(f"{entry['image']:30s} {s:6d} {x:12.4f} {y:12.4f} {z:12.4f}")
        if not entry["centres"]:
            print(f"{entry['image']:30s} {'-':>6s}")
    return 0


def _print_against_truth(K_true, cal, dist_true=None) -> None:
    import numpy as np

    truth, est = np.asarray(K_true), np.asarray(cal.K)
    names = [("fx", 0, 0), ("fy", 1, 1), ("skew", 0, 1), ("u0", 0, 2), ("v0", 1, 2)]
    header = f"{'':6s}{'true':>12s}{'estimated':>12s}{'error':>10s}"
    print(header + (f"{'1-sigma':>10s}" if cal.std else ""))
    for name, i, j in names:
        row = f"{name:6s}{truth[i, j]:12.3f}{est[i, j]:12.3f}{est[i, j] - truth[i, j]:10.3f}"
        if name in cal.std:
            row += f"{float(cal.std[name]):10.3f}"
        print(row)
    if dist_true is not None:
        for i, name in enumerate(("k1", "k2")):
            t, e = float(dist_true[i]), float(np.asarray(cal.dist)[i])
            row = f"{name:6s}{t:12.4f}{e:12.4f}{e - t:10.4f}"
            if name in cal.std:
                row += f"{float(cal.std[name]):10.4f}"
            print(row)
    print(f"status {cal.status.name}, RMS contour residual {float(cal.rms_px):.3f} px")


def _demo_contours(args) -> int:
    import jax

    import jaxcal
    from jaxcal import synth

    key = jax.random.PRNGKey(args.seed)
    views = 3 if args.views is None else args.views
    make = jax.jit(synth.random_rig, static_argnums=(1, 2, 3))
    rig = make(key, views, args.spheres, args.points, noise_px=args.noise)
    if not bool(rig.ok):
        raise ValueError("could not place the spheres; try another --seed")
    _say(
        f"synthetic rig: {views} view(s) x {args.spheres} sphere(s) x {args.points} points, "
        f"noise {args.noise} px, method {args.method}"
    )
    cal = jaxcal.calibrate(
        rig.points,
        rig.mask,
        method=args.method,
        constraints=args.constraint,
        refine=bool(args.refine),
    )
    _print_against_truth(rig.K, cal)
    return 0


def _demo_photos(args) -> int:
    import time

    from .._images import calibrate_images
    from ..synth.demo import DEMO_K, render_set, sphere_layout, write_set

    start = time.perf_counter()
    size = (640, 480)
    views = 4 if args.views is None else args.views
    dist = None if args.distortion is None else (args.distortion, 0.0)
    out_dir = Path(args.out_dir)
    centres = sphere_layout(DEMO_K, views, args.spheres, size, seed=args.seed, dist=dist)
    _say(
        f"rendering {views} photo(s) of {args.spheres} sphere(s), {size[0]} x {size[1]} px"
        + (f", k1 = {args.distortion:g}" if dist else "")
        + f", into {out_dir / 'images'}"
    )
    images, _ = render_set(DEMO_K, centres, size, dist=dist, seed=args.seed)
    paths = write_set(out_dir / "images", images)
    refine = True if args.refine is None else args.refine
    run = calibrate_images(
        paths,
        log=_say,
        method=args.method,
        constraints=args.constraint,
        distortion=dist is not None,
        refine=refine,
        detect_options={"max_spheres": args.spheres},
    )
    _say(_sphere_count_line(run))
    _print_against_truth(DEMO_K, run.calibration, dist)
    metadata = {"method": args.method, "images": len(paths), "demo": 1}
    _write_outputs(run, paths, out_dir / "camera.yaml", out_dir / "report", metadata)
    _say(f"demo done in {time.perf_counter() - start:.1f} s")
    return 0


def _demo(args) -> int:
    if args.contours:
        return _demo_contours(args)
    return _demo_photos(args)


def _study(args) -> int:
    from ..studies.runner import run, summary_path

    client = None
    try:
        if args.scheduler:
            from dask.distributed import Client

            client = Client(args.scheduler)
        summary = run(args.config, args.out, client=client, progress=not args.quiet)
    except ImportError as error:
        _say(f"jaxcal: error: {error}")
        return 1
    finally:
        if client is not None:
            client.close()
    for point in summary["grid"]:
        values = ", ".join(f"{k} = {v}" for k, v in point["values"].items()) or "all rigs"
        ok = point["status"].get("OK", 0)
        rms = ", ".join(
            f"{name} {e['rms']:.4g}" for name, e in point["errors"].items() if e["rms"] is not None
        )
        print(f"{values}: {ok} of {point['n_rigs']} OK; RMS error {rms or '-'}")
    _say(f"{summary['n_rigs']} rigs in {args.out}; summary in {summary_path(args.out)}")
    return 0


def _calibrate_rig(args) -> int:
    from .._rig_images import calibrate_rig_images
    from ..photos.rig_file import save_rig
    from ..photos.rig_report import rig_lines, write_rig_report

    run = calibrate_rig_images(
        args.sources,
        radius=args.radius,
        names=args.names,
        distortion=args.distortion,
        principal_point=args.principal_point,
        cameras=args.camera,
        every=args.every,
        method=args.method,
        detect_options=_detect_options(args),
        log=_say,
    )
    for line in rig_lines(run):
        print(line)
    path = save_rig(args.out, run.rig, format=args.format)
    _say(f"wrote the rig to {path}")
    if args.report is not None:
        write_rig_report(args.report, run)
        _say(f"wrote the report to {args.report}")
    return 0


_COMMANDS = {
    "calibrate": _calibrate,
    "locate": _locate,
    "demo": _demo,
    "study": _study,
    "calibrate-rig": _calibrate_rig,
}


def main(argv=None) -> int:
    """Run the `jaxcal` command with `argv` (default `sys.argv[1:]`); returns the exit status:
    0 on success, 1 for a user error (one line on standard error), 2 for a usage error."""
    args = build_parser().parse_args(argv)
    # Every CPU core a JAX device (batches spread over them), unless XLA_FLAGS is set or JAX
    # has started already (then it cannot change).
    default_host_devices()
    _enable_x64()
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                return _COMMANDS[args.command](args)
            finally:
                said = set()
                for w in caught:
                    message = " ".join(str(w.message).split())
                    shown = issubclass(w.category, UserWarning)  # not NumPy's RuntimeWarnings
                    if shown and message not in said:
                        said.add(message)
                        _say(f"jaxcal: warning: {message}")
    except (ValueError, OSError) as error:
        _say(f"jaxcal: error: {' '.join(str(error).split())}")
        return 1
    except KeyboardInterrupt:
        _say("jaxcal: interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())
