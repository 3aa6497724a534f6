"""Do the reported σ of a photo calibration cover its error? Rendered photo sets with a known K.

A set is 4 photos of one camera (a fixed K, 640 × 480, no distortion) from one of two
generators:

- `jaxcal.synth` (`sphere_layout` + `jaxcal.synth.render.render`, 3 spheres per photo), styles
  `demo` (the `jaxcal demo` photos), `side_light` (grazing light, little ambient: a dark limb on
  one side), `glossy` (strong highlights), `noisy` (4 × the pixel noise);
- the independent generator `tests/scenes.py` (`make_scene` with its camera draw replaced by the
  set's fixed K: Oren–Nayar + Cook–Torrance balls, its backgrounds, blur, noise, JPEG), styles
  `plain`, `texture_coarse`, `dark_limb`, `glossy`, `blur_noise`, `jpeg`, `grey_shading`, `mixed`.

Each set is detected with `jaxcal.detect_spheres` and calibrated as `calibrate_images` does
(`calibrate(..., refine=True)`, the worst poor fit left out while the rig is `POOR_FIT`), padded
to one shape so that it compiles once. Printed per style and parameter (fx, fy, u0, v0): the
RMS of error / σ, the median |error| (px), and the fraction within 1σ and 2σ; then the RMS of
error / σ over all sets, the median |fx error| in %, and the outline errors τ that the σ
includes (`Calibration.outline_px`).
For every used sphere image the detected outline is compared with the exact conic: the signed
distance of its points (outward positive) is fitted by a Fourier series in the polar angle,
`a0` being a dilation, the first harmonic a shift (absorbed by the sphere's centre) and the
second an elongation (what K is read from). 60 sets take ≈ 30 min on two busy cores.

    python benchmarks/photo_sigma.py --sets 60 --save photo_sigma.json
    python benchmarks/photo_sigma.py --load photo_sigma.json     # summarise a saved run again
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import pathlib
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))

SIZE = (640, 480)
VIEWS = 4
MAX_SPHERES = 8
POINTS = 1024
K_SYNTH = np.array([[620.0, 0.0, 326.0], [0.0, 612.0, 236.0], [0.0, 0.0, 1.0]])
K_SCENES = np.array([[560.0, 0.0, 322.0], [0.0, 565.0, 243.0], [0.0, 0.0, 1.0]])
SYNTH_STYLES = ("demo", "side_light", "glossy", "noisy")
SCENE_STYLES = (
    "plain",
    "texture_coarse",
    "dark_limb",
    "glossy",
    "blur_noise",
    "jpeg",
    "grey_shading",
    "mixed",
)
STYLES = tuple(f"synth/{s}" for s in SYNTH_STYLES) + tuple(f"scenes/{s}" for s in SCENE_STYLES)
PARAMS = ("fx", "fy", "u0", "v0")
ENTRY = {"fx": (0, 0), "fy": (1, 1), "u0": (0, 2), "v0": (1, 2)}


def render_synth(style, seed):
    """`VIEWS` photos of 3 spheres by jaxcal's renderer; returns (images, exact conics per
    image `(S, 3, 3)`), K is `K_SYNTH`."""
    from jaxcal.synth import sphere_layout
    from jaxcal.synth.render import render

    options = {
        "demo": {},
        "side_light": {"light": (-1.0, -0.3, -0.3), "ambient": 0.15},
        "glossy": {"specular": 1.0, "shininess": 15.0},
        "noisy": {"noise": 4.0},
    }[style]
    centres = sphere_layout(K_SYNTH, VIEWS, 3, SIZE, seed=seed)
    images, conics = [], []
    for v, view in enumerate(centres):
        image, c = render(K_SYNTH, view, 1.0, SIZE, seed=seed + v, supersample=4, **options)
        images.append(np.ascontiguousarray(image[..., ::-1]))
        conics.append(np.asarray(c))
    return images, conics


def render_scenes(style, seed):
    """`VIEWS` photos by tests/scenes.py with its camera fixed at `K_SCENES`."""
    import scenes

    draw = scenes._camera
    scenes._camera = lambda rng, w, h, dist: K_SCENES.copy()
    try:
        made = [scenes.make_scene(1000 * seed + v, style, size=SIZE) for v in range(VIEWS)]
    finally:
        scenes._camera = draw
    images = [s.image for s in made]
    conics = [np.array([b.conic for b in s.balls]).reshape(-1, 3, 3) for s in made]
    return images, conics


def signed_distance(C, pts):
    """First-order signed distance (px, outward positive) of `pts` `(N, 2)` to the conic `C`."""
    C = C / np.linalg.norm(C)
    centre = np.linalg.solve(C[:2, :2], -C[:2, 2])
    h = np.c_[pts, np.ones(len(pts))]
    inside = np.append(centre, 1.0) @ C @ np.append(centre, 1.0)
    f = np.einsum("ni,ij,nj->n", h, C, h) * -np.sign(inside)
    grad = 2 * (h @ C)[:, :2]
    return f / np.linalg.norm(grad, axis=1), centre


def outline_offsets(pts, conics):
    """Fourier description of a detected outline's offset from the nearest exact outline:
    `(a0, |first harmonic|, |second harmonic|, rms of the rest)` in px, or None."""
    best = None
    for C in conics:
        d, centre = signed_distance(C, pts)
        if best is None or np.median(np.abs(d)) < np.median(np.abs(best[0])):
            best = (d, centre)
    if best is None or np.median(np.abs(best[0])) > 3.0:
        return None
    d, centre = best
    t = np.arctan2(pts[:, 1] - centre[1], pts[:, 0] - centre[0])
    A = np.c_[np.ones_like(t), np.cos(t), np.sin(t), np.cos(2 * t), np.sin(2 * t)]
    c, *_ = np.linalg.lstsq(A, d, rcond=None)
    rest = d - A @ c
    return (
        float(c[0]),
        float(np.hypot(c[1], c[2])),
        float(np.hypot(c[3], c[4])),
        float(np.sqrt(np.mean(rest**2))),
    )


def calibrate_set(images, max_spheres):
    """Detect (at most `max_spheres` per photo, as `jaxcal demo` does with the known count) and
    calibrate as `calibrate_images` (poor fits left out, σ at least the jackknife's), on a fixed
    padded shape (one compile)."""
    from jaxcal import Status, calibrate, detect_spheres
    from jaxcal._images import jackknife_std, widen
    from jaxcal.photos.frames import stack_contours

    contours = [
        detect_spheres(im, max_spheres=n) for im, n in zip(images, max_spheres, strict=True)
    ]
    if sum(len(c) for c in contours) < 3 or not all(contours):
        return None, contours, None
    pts, mask = stack_contours(contours)
    v, s, n = mask.shape
    points = np.zeros((VIEWS, MAX_SPHERES, max(POINTS, n), 2))
    used = np.zeros(points.shape[:-1], bool)
    points[:v, :s, :n], used[:v, :s, :n] = pts, mask
    total = int(used.any(-1).sum())
    while True:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            try:
                cal = calibrate(points, used, refine=True)
            except ValueError:
                return None, contours, used
        if int(cal.status) != Status.POOR_FIT:
            break
        remaining = int(used.any(-1).sum()) - 1
        if remaining < max(3, total // 2):
            break
        flagged = np.asarray(cal.sphere_status) == Status.POOR_FIT
        i, j = np.unravel_index(
            np.argmax(np.where(flagged, np.asarray(cal.fit_excess), -np.inf)), flagged.shape
        )
        used[i, j] = False
    if int(cal.status) in (Status.OK, Status.UNDETERMINED, Status.POOR_FIT):
        spread = jackknife_std(points, used, refine=True)
        if spread is not None:
            cal = widen(cal, spread)
    return cal, contours, used


def _outline_px(cal):
    """The median and largest τ (pixels) of the used images' outline errors."""
    tau = np.asarray(getattr(cal, "outline_px", np.zeros(1)), float)
    used = tau[tau > 0]
    return [float(np.median(used)), float(used.max())] if used.size else [0.0, 0.0]


def run_set(style, seed):
    source, name = style.split("/")
    t0 = time.perf_counter()
    images, conics = (render_synth if source == "synth" else render_scenes)(name, seed)
    K = K_SYNTH if source == "synth" else K_SCENES
    cal, contours, used = calibrate_set(images, [min(len(c), MAX_SPHERES) for c in conics])
    row = {"style": style, "seed": seed, "K_true": K.tolist(), "ok": cal is not None}
    if cal is None:
        return row
    Ke = np.asarray(cal.K)
    row.update(
        status=int(cal.status),
        K=Ke.tolist(),
        error={p: float(Ke[ENTRY[p]] - K[ENTRY[p]]) for p in PARAMS},
        std={k: float(v) for k, v in cal.std.items()},
        excess=np.asarray(cal.fit_excess).tolist(),
        sphere_status=np.asarray(cal.sphere_status).tolist(),
        outline_px=_outline_px(cal),
        used=np.asarray(used.any(-1)).tolist(),
        rms_px=float(cal.rms_px),
        n_parameters=len(cal.std),
        seconds=time.perf_counter() - t0,
    )
    offsets = []
    for v, found in enumerate(contours):
        for s, pts in enumerate(found):
            if used[v, s].any():
                offsets.append(outline_offsets(pts, conics[v]))
    row["offsets"] = offsets
    return row


def summarise(rows, scale=None):
    """Print the coverage table; `scale(row) -> factor on σ` to try a σ correction offline."""
    ok = [r for r in rows if r["ok"] and r["status"] in (0,) + tuple(_returned_statuses())]
    print(f"{len(ok)} of {len(rows)} sets calibrated")
    header = f"{'style':22s} {'n':>3s} " + " ".join(
        f"{p + ' rms z':>9s} {'med|e|':>7s} {'<1σ':>4s} {'<2σ':>4s}" for p in PARAMS
    )
    print(header)
    allz = {p: [] for p in PARAMS}
    groups = {s: [r for r in ok if r["style"] == s] for s in STYLES}
    groups = {s: g for s, g in groups.items() if g}
    for style, group in groups.items():
        line = f"{style:22s} {len(group):3d} "
        for p in PARAMS:
            e = np.array([r["error"][p] for r in group])
            sd = np.array([r["std"][p] * (scale(r) if scale else 1.0) for r in group])
            z = e / sd
            allz[p] += list(z)
            line += (
                f"{np.sqrt(np.mean(z**2)):9.2f} {np.median(np.abs(e)):7.2f} "
                f"{np.mean(np.abs(z) < 1):4.2f} {np.mean(np.abs(z) < 2):4.2f} "
            )
        print(line)
    line = f"{'all':22s} {len(ok):3d} "
    for p in PARAMS:
        z = np.array(allz[p])
        e = np.array([r["error"][p] for r in ok])
        line += (
            f"{np.sqrt(np.mean(z**2)):9.2f} {np.median(np.abs(e)):7.2f} "
            f"{np.mean(np.abs(z) < 1):4.2f} {np.mean(np.abs(z) < 2):4.2f} "
        )
    print(line)
    fx = np.array([abs(r["error"]["fx"]) / r["K_true"][0][0] * 100 for r in ok])
    print(f"median |fx error| {np.median(fx):.2f} %, max {fx.max():.2f} %")
    z = np.concatenate([allz[p] for p in PARAMS])
    print(
        f"RMS error/σ over fx, fy, u0, v0: {np.sqrt(np.mean(z**2)):.2f}; "
        f"max |z| {np.abs(z).max():.1f}"
    )
    off = np.array([o for r in ok for o in r.get("offsets", []) if o is not None])
    if len(off):
        a0 = off[:, 0]
        print(
            "outline offsets vs the exact conics (px, per sphere image: median, 90th pct):\n"
            f"  dilation a0 {np.median(a0):+.3f} (|a0| p90 {np.percentile(abs(a0), 90):.3f}),"
            f" shift {np.median(off[:, 1]):.3f} ({np.percentile(off[:, 1], 90):.3f}),"
            f" elongation {np.median(off[:, 2]):.3f} ({np.percentile(off[:, 2], 90):.3f}),"
            f" rest rms {np.median(off[:, 3]):.3f} ({np.percentile(off[:, 3], 90):.3f})"
        )
    return allz


def _returned_statuses():
    from jaxcal import Status

    return (int(Status.POOR_FIT), int(Status.UNDETERMINED))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=56, help="photo sets (spread over styles)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--styles", nargs="*", default=None, help="subset of STYLES")
    parser.add_argument("--save", help="write the per-set results as JSON")
    parser.add_argument("--load", help="summarise a saved JSON instead of running")
    args = parser.parse_args(argv)
    if args.load:
        report(json.loads(pathlib.Path(args.load).read_text()))
        return 0
    import jax

    jax.config.update("jax_enable_x64", True)
    styles = args.styles or STYLES
    rows = []
    for i in range(args.sets):
        style = styles[i % len(styles)]
        row = run_set(style, args.seed + i)
        rows.append(row)
        if row["ok"]:
            z = {p: row["error"][p] / row["std"][p] for p in PARAMS}
            print(
                f"[{i + 1}/{args.sets}] {style} seed {row['seed']}: "
                + " ".join(f"{p} {row['error'][p]:+.2f} ({z[p]:+.1f}σ)" for p in PARAMS)
                + f"  rms {row['rms_px']:.3f} px, {row['seconds']:.0f} s",
                flush=True,
            )
        else:
            print(f"[{i + 1}/{args.sets}] {style} seed {row['seed']}: not calibrated", flush=True)
        if args.save:
            pathlib.Path(args.save).write_text(json.dumps(rows))
    report(rows)
    return 0


def report(rows):
    """The coverage of the reported σ, and the size of the outline errors it includes."""
    print("\n== σ as reported ==")
    summarise(rows)
    tau = np.array([r["outline_px"] for r in rows if r["ok"] and "outline_px" in r])
    if tau.size:
        print(
            f"outline error τ per set (px): median of the sets' medians {np.median(tau[:, 0]):.3f}"
            f", largest {tau[:, 1].max():.3f}"
        )


if __name__ == "__main__":
    sys.exit(main())
