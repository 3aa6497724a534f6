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
# # 01 · Quick start: calibrate a camera from images of spheres
#
# Two runs of the same pipeline against a known camera:
#
# 1. **Synthetic contours**: `jaxcal.synth.random_rig` draws a camera, 3 views of 3 spheres and
#    200 noisy contour points per sphere image (σ = 0.5 px); `jaxcal.calibrate` estimates K
#    linearly (imaged circular points), then with `refine=True` (Levenberg–Marquardt on the
#    pixel residual), which also reports the 1σ uncertainty `cal.std` of every parameter.
# 2. **Rendered photos**: `jaxcal.synth.render_set` ray-traces shaded spheres in front of a
#    brick wall with cast shadows (the photo set of `jaxcal demo`, true K =
#    `jaxcal.synth.DEMO_K`); `jaxcal.detect_spheres` finds the sub-pixel outlines, which
#    `jaxcal.photos.stack_contours` pads to one array with a mask for `calibrate`.

# %%
import time
import warnings

import jax
import matplotlib.pyplot as plt
import nbhelpers as nh
import numpy as np

import jaxcal
from jaxcal import synth
from jaxcal.photos import stack_contours

t_start = nh.setup()
NAMES = nh.NAMES


def table(K_true, rows):
    """Print the truth, then each (name, Calibration) row with its error; ± 1σ where refined."""
    true = nh.k_values(K_true)
    print(f"{'':16s}" + "".join(f"{n:>20s}" for n in NAMES))
    print(f"{'truth':16s}" + "".join(f"{v:20.2f}" for v in true))
    for name, cal in rows:
        est = nh.k_values(cal.K)
        std = [float(cal.std[n]) if n in cal.std else np.nan for n in NAMES]
        print(
            f"{name:16s}" + "".join(f"{e:11.2f} ± {s:6.2f}" for e, s in zip(est, std, strict=False))
        )
        print(
            f"{'  error':16s}" + "".join(f"{e - t:+20.2f}" for e, t in zip(est, true, strict=False))
        )
    print("(± is the reported 1σ of the refinement; nan: the linear methods report none)")


# %% [markdown]
# ## 1 · Synthetic contours

# %%
N_VIEWS, N_SPHERES, N_POINTS = 3, 3, 200
rig = synth.random_rig(jax.random.PRNGKey(0), N_VIEWS, N_SPHERES, N_POINTS, noise_px=0.5)
assert bool(rig.ok)
t0 = time.time()
linear = jaxcal.calibrate(rig.points, rig.mask)  # ICP, every support plane
refined = jaxcal.calibrate(rig.points, rig.mask, refine=True)
print(f"linear and refined calibration in {time.time() - t0:.1f} s (compilation included)")
print("status:", refined.status.name, f"| residual {float(refined.rms_px):.3f} px RMS\n")
table(rig.K, [("linear (ICP)", linear), ("refined", refined)])
z_synth = (nh.k_values(refined.K) - nh.k_values(rig.K)) / np.array(
    [float(refined.std[n]) for n in NAMES]
)
print("\nrefined error / reported σ:", dict(zip(NAMES, np.round(z_synth, 2), strict=False)))
assert refined.status == jaxcal.Status.OK
assert np.all(np.abs(z_synth[[0, 1, 3, 4]]) < 5)

# %% [markdown]
# ## 2 · Rendered photos
#
# Random placements of 3 unit spheres per photo (sphere images 40–75 px in radius, inside the
# 640 × 480 image and apart), rendered with anti-aliased edges, highlights and shadows. Each
# detected outline (a few hundred sub-pixel points) is thinned to at most 200 evenly spaced
# points and padded with a mask, which gives the same array shapes as above.

# %%
N_PHOTOS = nh.pick(3, 6)
DEMO_K = np.asarray(synth.DEMO_K)
t0 = time.time()
layout = synth.sphere_layout(DEMO_K, N_PHOTOS, N_SPHERES, seed=0)
photos, true_conics = synth.render_set(DEMO_K, layout, supersample=4)  # BGR uint8 images
t_render = time.time() - t0
found = [jaxcal.detect_spheres(photo) for photo in photos]
print(
    f"rendered {N_PHOTOS} photos in {t_render:.1f} s, detected in "
    f"{time.time() - t0 - t_render:.1f} s"
)
print("outline points per sphere image:", [[len(p) for p in f] for f in found])
assert [len(f) for f in found] == [N_SPHERES] * N_PHOTOS


def thin(p, n=N_POINTS):
    return p[np.linspace(0, len(p), min(n, len(p)), endpoint=False).astype(int)]


points, mask = stack_contours([[thin(p) for p in f] for f in found])
points, mask = points[:, :, :N_POINTS], mask[:, :, :N_POINTS]  # the padding is a power of two
print("padded points", points.shape, "mask", mask.shape)

# %%
fig, ax = plt.subplots(figsize=(8, 6))
ax.imshow(photos[0][..., ::-1], extent=(-0.5, 639.5, 479.5, -0.5))
for p in found[0]:
    ax.plot(p[:, 0], p[:, 1], ".", ms=1.5, color="cyan")
ax.set(xlabel="u (px)", ylabel="v (px)", title="Rendered photo 1 with the detected outline points")
ax.grid(False)
plt.show()

# %%
t0 = time.time()
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    linear_p = jaxcal.calibrate(points, mask)
    refined_p = jaxcal.calibrate(points, mask, refine=True)
for w in caught:
    print("warning:", str(w.message)[:200], "…")
print(
    f"calibrated in {time.time() - t0:.1f} s | status {refined_p.status.name}, residual "
    f"{float(refined_p.rms_px):.3f} px RMS\n"
)
table(DEMO_K, [("linear (ICP)", linear_p), ("refined", refined_p)])
focal = DEMO_K[[0, 1], [0, 1]]
rel_linear = 100 * np.abs(nh.k_values(linear_p.K) - nh.k_values(DEMO_K))[:2] / focal
rel = 100 * np.abs(nh.k_values(refined_p.K) - nh.k_values(DEMO_K))[:2] / focal
print(
    f"\nfocal length errors: linear fx {rel_linear[0]:.1f} %, fy {rel_linear[1]:.1f} %; "
    f"refined fx {rel[0]:.2f} %, fy {rel[1]:.2f} %"
)
assert np.all(rel < 3)

# %% [markdown]
# ### Why the linear start is far off, and what POOR_FIT means here
#
# Each detected outline is compared with the exact sphere image that the renderer returns
# (`true_conics`): its mean signed distance (positive: inside), its RMS about that, and the
# quality statistic of the refined fit (`fit_excess`: the outline's residual about its
# calibrated sphere image in excess of its own ellipse fit, ≈ χ²(2) for a true sphere image,
# POOR_FIT above 60). The table lists the outlines that the check flags.


# %%
def conic_centre(C):
    return np.linalg.solve(C[:2, :2], -C[:2, 2])


excess = np.asarray(refined_p.fit_excess)  # (photos, spheres)
rows = []
for v, f in enumerate(found):
    centres_true = np.array([conic_centre(np.asarray(C)) for C in true_conics[v]])
    for s_, p in enumerate(f):
        k = int(np.argmin(np.linalg.norm(centres_true - p.mean(0), axis=1)))
        d = np.asarray(jaxcal.sampson_distance(np.asarray(true_conics[v, k]), p))
        rows.append((v, s_, len(p), d.mean(), np.sqrt(np.mean((d - d.mean()) ** 2)), excess[v, s_]))
rows = np.array(rows)
offsets, excess_all = rows[:, 3], rows[:, 5]
flagged = rows[excess_all > 60]
print(
    f"{len(rows)} outlines: offset from the exact sphere image median "
    f"{np.median(offsets):+.3f} px, "
    f"RMS about it median {np.median(rows[:, 4]):.3f} px; quality statistic median "
    f"{np.median(excess_all):.0f}; flagged (above 60): {len(flagged)} of {len(rows)}"
)
header = ("photo", 6), ("sphere", 8), ("points", 8), ("offset (px)", 13), ("RMS (px)", 10)
print("\n" + "".join(f"{h:>{w}s}" for h, w in header) + f"{'statistic':>11s}")
for v, s_, n, off, rms, ex in flagged:
    print(f"{int(v) + 1:6d}{int(s_) + 1:8d}{int(n):8d}{off:+13.3f}{rms:10.3f}{ex:11.0f}")

# %% [markdown]
# **Leave one photo out**, for the linear start and the refinement: which photo throws the
# linear start off, and whether the refined camera depends on any one photo. Each photo in
# turn is masked out (absent) and the rest calibrated.


# %%
def fx_or_refusal(points, mask, **options):
    """fx and status of a calibration, or NaN and the reason where `calibrate` refuses."""
    try:
        cal = jaxcal.calibrate(points, mask, **options)
        return float(cal.K[0, 0]), cal.status.name
    except ValueError as error:
        return np.nan, str(error).split(":")[0]


loo = []
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    for v in range(N_PHOTOS):
        m = mask.copy()
        m[v] = False
        (fx_lin, st_lin), (fx_ref, st_ref) = (
            fx_or_refusal(points, m),
            fx_or_refusal(points, m, refine=True),
        )
        loo.append((fx_lin, fx_ref))
        print(
            f"without photo {v + 1}: linear fx {fx_lin:7.2f} ({st_lin}) | refined fx "
            f"{fx_ref:7.2f} ({st_ref})"
        )
loo = 100 * np.abs(np.array(loo) - DEMO_K[0, 0]) / DEMO_K[0, 0]  # (photos, [linear, refined])
culprit = int(np.nanargmin(loo[:, 0])) if np.any(np.isfinite(loo[:, 0])) else 0
print(
    f"fx error, leave-one-out: linear {np.nanmin(loo[:, 0]):.1f} … {np.nanmax(loo[:, 0]):.1f} % "
    f"(smallest without photo {culprit + 1}), refined {np.nanmin(loo[:, 1]):.2f} … "
    f"{np.nanmax(loo[:, 1]):.2f} % (nan: refused)"
)

# %% [markdown]
# ## Conclusions

# %%
nh.conclusions(
    [
        f"Synthetic contours: the refined K is within {np.abs(z_synth[[0, 1, 3, 4]]).max():.1f} "
        f"reported σ of the truth in fx, fy, u0, v0 (status {refined.status.name}).",
        f"Rendered photos: the linear start is {rel_linear[0]:.0f} % off in fx; the refinement "
        f"brings fx to {rel[0]:.2f} % and fy to {rel[1]:.2f} % of the truth.",
        f"The status is {refined_p.status.name}: {len(flagged)} of {len(rows)} outlines fail the "
        f"quality check (statistic up to {excess_all.max():.0f}, threshold 60; median "
        f"{np.median(excess_all):.0f}); the others sit on the exact sphere images (median offset "
        f"{np.median(offsets):+.3f} px).",
        f"Leaving out photo {culprit + 1} brings the linear fx error to "
        f"{loo[culprit, 0]:.1f} %; the "
        f"refined fx stays within {np.nanmax(loo[:, 1]):.2f} % whichever photo is left out.",
    ]
)
nh.footer(t_start)
