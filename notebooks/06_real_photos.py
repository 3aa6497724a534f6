# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 06 · Real photos: detection, sphere centres against LiDAR, and what the data can calibrate
#
# Eight 1280 × 1024 photos of one exercise ball (radius ≈ 0.30 m, 5–7 m away) from
# SphereCalib's example 3 (MIT licence, Tekla Tóth), read from `../shared/data/spherecalib`
# (relative to the project root; see its README.md), with reference intrinsics
# (`camera_C1.json`) and sphere centres fitted to LiDAR scans (`lidar_spheres.csv`, ≈ 1 cm fit
# residual). Where the folder is absent the notebook says so and skips its cells.
#
# 1. **Detection** (`jaxcal.detect_spheres`), drawn on crops around the ball.
# 2. **Calibration from the outlines alone**: a 16° field of view and nearly circular sphere
#    images carry almost no information on the focal length. The free camera and even a
#    camera with only f unknown are refused; the Cramér–Rao bound says why.
# 3. **What the data support**: the reference K held fixed and only the 8 sphere centres
#    estimated (`calibrate(K=..., refine=True)`), compared with the LiDAR centres with one rigid
#    motion per camera pose and one common scale; the outline residuals about the sphere model.

# %%
import json
import time
import warnings
from pathlib import Path

import cv2
import jax.numpy as jnp
import matplotlib.pyplot as plt
import nbhelpers as nh
import numpy as np

import jaxcal
from jaxcal.photos import stack_contours

t_start = nh.setup()
DATA = Path.cwd().parent / ".." / "shared" / "data" / "spherecalib"  # notebooks/ is the cwd
HAVE_DATA = DATA.is_dir()
if not HAVE_DATA:
    print(f"The photos are not here ({DATA.resolve()}): the cells below are skipped.")

# %%
if HAVE_DATA:
    cam = json.loads((DATA / "camera_C1.json").read_text())
    K_REF = np.array([[cam["fx"], cam["skew"], cam["u0"]], [0, cam["fy"], cam["v0"]], [0, 0, 1]])
    lidar = np.loadtxt(DATA / "lidar_spheres.csv", delimiter=",", skiprows=1)[:, 1:4]
    photos = [cv2.imread(str(DATA / f"C1_S{i}.png")) for i in range(1, 9)]
    t0 = time.time()
    found = [jaxcal.detect_spheres(photo, max_spheres=1) for photo in photos]
    print(f"detection: {(time.time() - t0) / len(photos):.2f} s per photo")
    print("balls found per photo:", [len(f) for f in found])
    print("outline points:", [len(f[0]) for f in found])
    assert [len(f) for f in found] == [1] * 8
    outlines = [f[0] for f in found]

# %%
if HAVE_DATA:
    fig, axes = plt.subplots(2, 4, figsize=(13, 7))
    for i, (ax, photo, p) in enumerate(zip(axes.flat, photos, outlines, strict=False)):
        cx, cy = p.mean(0)
        half = 0.75 * np.ptp(p, axis=0).max()
        ax.imshow(photo[..., ::-1], extent=(-0.5, photo.shape[1] - 0.5, photo.shape[0] - 0.5, -0.5))
        ax.plot(p[:, 0], p[:, 1], ".", ms=1, color="cyan")
        ax.set(
            xlim=(cx - half, cx + half),
            ylim=(cy + half, cy - half),
            title=f"C1_S{i + 1}: {len(p)} points",
            xlabel="u (px)",
            ylabel="v (px)",
        )
        ax.grid(False)
    fig.suptitle("Detected outline points (cyan); the chair and the shadow hide the lower outline")
    plt.show()

# %% [markdown]
# ## Calibration from the outlines alone
#
# One ball per photo gives 8 sphere images, `(8, 1, N, 2)` with a mask. We try the free camera
# and the most constrained camera that still has a focal length to estimate: the principal
# point known at the image centre and square pixels (`constraints=("zero_skew",
# "unit_aspect")`), one unknown.

# %%
if HAVE_DATA:
    points, mask = stack_contours([[p] for p in outlines])
    print("points", points.shape, "mask", mask.shape)
    width, height = cam["image_size"]
    CENTRE = ((width - 1) / 2, (height - 1) / 2)
    OPTIONS = {
        "free K": {},
        "centre, square pixels": {
            "principal_point": CENTRE,
            "constraints": ("zero_skew", "unit_aspect"),
        },
    }
    attempts = {}
    t0 = time.time()
    for label, options in OPTIONS.items():
        try:
            attempts[label] = jaxcal.calibrate(points, mask, refine=True, **options)
            print(f"{label:24s} status {attempts[label].status.name}")
        except ValueError as error:
            attempts[label] = None
            print(f"{label:24s} refused: {str(error)[:150]}")
    print(f"({time.time() - t0:.1f} s)")

# %% [markdown]
# `calibrate` refuses rather than return a number it cannot support: the least-squares image of
# the absolute conic from these outlines is not positive definite, so there is no camera to
# start the refinement from.
#
# How well could any estimator do? The Cramér–Rao bound (`jaxcal.crlb`) at the reference K and
# the centres estimated below, with the outline residual as the noise level and evenly spaced
# points around full outlines (optimistic: the real outlines miss their lower part). The bound
# with a known principal point and/or square pixels is the free bound's Fisher information
# restricted to the remaining parameters.

# %% [markdown]
# ## What the data support: the reference K fixed, the centres estimated

# %%
R_BALL = 0.30
POSES = ([1, 5, 7, 8], [2, 3, 4, 6])  # photos taken from one camera pose (the data's README)
if HAVE_DATA:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fixed = jaxcal.calibrate(points, mask, refine=True, K=jnp.asarray(K_REF), radii=[R_BALL])
    for w in caught:
        print("warning:", str(w.message)[:160], "…")
    centres = np.asarray(fixed.centres)[:, 0]  # (8, 3), metres, camera frame
    noise = float(fixed.rms_px)
    excess = np.asarray(fixed.fit_excess)[:, 0]
    print(
        f"status {fixed.status.name}: outline residual {noise:.2f} px RMS about the sphere "
        "images of the reference K"
    )
    print(
        "quality statistic per photo (≈ χ²(2) for exact sphere images, POOR_FIT above 60):",
        np.round(excess),
    )
    print("distance of the ball from the camera (m):", np.round(centres[:, 2], 2))


def pose_fit(a, b, groups, scale=True):
    """One rigid motion per group and one common scale taking points `a` onto `b`
    (Umeyama with a shared scale). **Returns:** (per-point distances, scale)."""
    parts, num, den = [], 0.0, 0.0
    for g in groups:
        a0, b0 = a[g] - a[g].mean(0), b[g] - b[g].mean(0)
        u, sv, vt = np.linalg.svd(a0.T @ b0)
        d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
        parts.append((g, a0, b0, (u @ d @ vt).T))
        num, den = num + (sv * np.diag(d)).sum(), den + (a0**2).sum()
    s = num / den if scale else 1.0
    dist = np.zeros(len(a))
    for g, a0, b0, rot in parts:
        dist[g] = np.linalg.norm(s * a0 @ rot.T - b0, axis=1)
    return dist, s


if HAVE_DATA:
    groups = [[i - 1 for i in g] for g in POSES]
    fits = {
        "one rigid motion, all 8": pose_fit(centres, lidar, [list(range(8))], scale=False),
        "one similarity, all 8": pose_fit(centres, lidar, [list(range(8))]),
        "rigid per pose": pose_fit(centres, lidar, groups, scale=False),
        "rigid per pose, common scale": pose_fit(centres, lidar, groups),
    }
    print(f"\n{'centres (reference K, r = 0.30 m) vs LiDAR':44s}{'RMS (cm)':>10s}{'scale':>8s}")
    for label, (dist, s) in fits.items():
        print(f"{label:44s}{100 * np.sqrt(np.mean(dist**2)):10.2f}{s:8.3f}")
    dist_pose, scale_pose = fits["rigid per pose, common scale"]
    rms_pose = 100 * np.sqrt(np.mean(dist_pose**2))
    lo, hi = nh.bootstrap_ci(dist_pose, lambda d: 100 * np.sqrt(np.mean(d**2)))
    print(
        f"\nper pose with a common scale: {rms_pose:.2f} cm RMS [{lo:.2f}, {hi:.2f}] "
        f"(95 % bootstrap over the 8 photos), scale {scale_pose:.3f}: a ball of radius "
        f"{R_BALL * scale_pose:.3f} m, or the reference K off"
    )

# %% [markdown]
# The scale is one global number that sphere images cannot separate from the ball's radius.
# With the principal point and square pixels known, a focal length f' = φ f moves every centre
# along its ray (depth ∝ φ, the lateral position unchanged), so the LiDAR centres can test f:
# the residual of the per-pose fit against φ, with the radius known (scale 1) and with a free
# common scale.

# %%
if HAVE_DATA:
    PHI = np.linspace(0.85, 1.2, nh.pick(8, 15))
    profile = []
    for phi in PHI:
        K_phi = K_REF * np.array([[phi, 1, 1], [1, phi, 1], [1, 1, 1]])
        c_phi = np.array(
            [jaxcal.sphere_centre(jnp.asarray(p), jnp.asarray(K_phi), R_BALL) for p in outlines]
        )
        d_fixed, _ = pose_fit(c_phi, lidar, groups, scale=False)
        d_free, s_free = pose_fit(c_phi, lidar, groups)
        profile.append((np.sqrt(np.mean(d_fixed**2)), np.sqrt(np.mean(d_free**2)), s_free))
    profile = 100 * np.array(profile)
    best_fixed, best_free = PHI[np.argmin(profile[:, 0])], PHI[np.argmin(profile[:, 1])]
    print(
        f"radius 0.30 m known: best φ = {best_fixed:.3f} "
        f"(f = {best_fixed * K_REF[0, 0]:.0f} px), "
        f"{profile[:, 0].min():.2f} cm RMS"
    )
    print(
        f"common scale free:   best φ = {best_free:.3f}, {profile[:, 1].min():.2f} cm RMS "
        f"(φ = 1: {np.interp(1.0, PHI, profile[:, 1]):.2f} cm), scale "
        f"{profile[np.argmin(profile[:, 1]), 2] / 100:.3f}"
    )

# %% [markdown]
# ## Residuals

# %%
if HAVE_DATA:
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.2))
    ax = axes[0]
    rms_sphere, rms_free = [], []
    for i, p in enumerate(outlines):
        conic = jaxcal.sphere_conic(jnp.asarray(centres[i]), R_BALL, jnp.asarray(K_REF))
        r_sphere = np.asarray(jaxcal.sampson_distance(conic, jnp.asarray(p)))
        r_free = np.asarray(
            jaxcal.sampson_distance(jnp.asarray(np.asarray(fixed.conics)[i, 0]), jnp.asarray(p))
        )
        rms_sphere.append(np.sqrt(np.mean(r_sphere**2)))
        rms_free.append(np.sqrt(np.mean(r_free**2)))
        centre = p.mean(0)
        angle = np.degrees(np.arctan2(p[:, 1] - centre[1], p[:, 0] - centre[0]))
        order = np.argsort(angle)
        ax.plot(angle[order], r_sphere[order], ".", ms=1.5, color=f"C{i}", label=f"S{i + 1}")
        if i == 0:
            axes[1].plot(
                angle[order], r_free[order], ".", ms=1.5, color="k", label="S1, own ellipse"
            )
            axes[1].plot(
                angle[order],
                r_sphere[order],
                ".",
                ms=1.5,
                color="C0",
                label="S1, sphere image of K_ref",
            )
    ax.set(
        xlabel="angle around the outline (deg; 90 = down in the image)",
        ylabel="signed distance to the sphere image (px)",
        title="Outline residuals, reference K, estimated centres",
    )
    ax.legend(ncol=4, markerscale=6)
    axes[1].set(
        xlabel="angle around the outline (deg)",
        ylabel="signed distance (px)",
        title="Photo 1: sphere image of K_ref vs its own ellipse fit",
    )
    axes[1].legend(markerscale=6)
    print(
        "RMS residual per photo (px): about the sphere image of K_ref",
        np.round(rms_sphere, 2),
        "| about its own ellipse",
        np.round(rms_free, 2),
    )
    ax = axes[2]
    ax.bar(
        np.arange(1, 9),
        100 * dist_pose,
        color=["C0" if i + 1 in POSES[0] else "C1" for i in range(8)],
    )
    ax.set(
        xlabel="photo",
        ylabel="distance to the LiDAR centre (cm)",
        title=f"Centres after the per-pose fit, common scale {scale_pose:.3f}\n"
        f"(blue: pose {POSES[0]}, orange: pose {POSES[1]})",
    )
    plt.show()

# %% [markdown]
# ## The Cramér–Rao bound of f from these outlines

# %%
if HAVE_DATA:
    n_mean = int(np.mean([len(p) for p in outlines]))
    bound = jaxcal.crlb(
        jnp.asarray(K_REF), jnp.asarray(centres[:, None] / R_BALL), 1.0, n_mean, noise
    )
    names = list(bound.names)
    info = np.linalg.inv(np.asarray(bound.cov))  # Fisher information of the parameters
    eye = np.eye(len(names))[:, [names.index(n) for n in nh.NAMES]]  # fx, fy, skew, u0, v0
    square = np.stack([eye[:, 0] + eye[:, 1], eye[:, 3], eye[:, 4]], axis=1)  # f, u0, v0
    cases = {
        "free K": eye,
        "principal point known": eye[:, :3],
        "square pixels": square,
        "both": square[:, :1],
    }
    bound_fx = {}
    print(
        f"Cramér–Rao bound of fx at the reference K ({K_REF[0, 0]:.0f} px), {n_mean} points "
        f"per outline, σ = {noise:.2f} px:"
    )
    for label, jac in cases.items():
        bound_fx[label] = float(np.sqrt(np.linalg.inv(jac.T @ info @ jac)[0, 0]))
        print(
            f"  {label:24s} σ(fx) ≥ {bound_fx[label]:6.0f} px "
            f"({100 * bound_fx[label] / K_REF[0, 0]:4.1f} %)"
        )
    assert bound_fx["free K"] > 0.05 * K_REF[0, 0]

# %% [markdown]
# ## Conclusions

# %%
if HAVE_DATA:
    refused = [k for k, v in attempts.items() if v is None]
    nh.conclusions(
        [
            f"Detection finds the ball in all 8 photos ({min(len(p) for p in outlines)}–"
            f"{max(len(p) for p in outlines)} outline points each).",
            "From the outlines alone no camera is returned "
            f"({', '.join(refused) or 'none'} refused): "
            f"even an ideal estimator has σ(fx) ≥ {100 * bound_fx['free K'] / K_REF[0, 0]:.1f} % "
            f"free, {100 * bound_fx['both'] / K_REF[0, 0]:.1f} % with the principal point and "
            "square pixels known.",
            f"With the reference K fixed, the estimated centres match the LiDAR's to "
            f"{rms_pose:.2f} cm RMS [{lo:.2f}, {hi:.2f}] with one rigid motion per camera pose and "
            f"a common scale {scale_pose:.3f}; one rigid motion for all 8 gives "
            f"{100 * np.sqrt(np.mean(fits['one rigid motion, all 8'][0] ** 2)):.1f} cm.",
            f"The outlines are ellipses ({np.median(rms_free):.2f} px RMS, median over the "
            f"photos, about their own ellipse fits) but not the sphere images of the reference "
            f"K ({np.median(rms_sphere):.2f} px RMS, a two-lobed pattern around the outline; "
            f"quality statistic {excess.min():.0f}–{excess.max():.0f}, POOR_FIT above 60): "
            "the reference K (or the lens, distortion not being modelled) predicts a different "
            "elongation of the sphere images.",
            f"The LiDAR cannot settle f either: with the radius free the best focal factor is "
            f"φ = {best_free:.2f} at {profile[:, 1].min():.2f} cm vs "
            f"{np.interp(1.0, PHI, profile[:, 1]):.2f} cm "
            f"at φ = 1; with r = 0.30 m known, φ = {best_fixed:.2f}.",
        ]
    )
nh.footer(t_start)
