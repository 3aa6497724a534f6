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
# # 04 · Sphere radius and number of images (the paper's Figs. 6–7)
#
# Relative RMSE, RMSE / |truth|, of fx, fy, u0, v0 and the RMSE of s (pixels) against **the
# sphere radius, 5–30 mm**, and against **the number of images, 3–15**, with the Cramér–Rao
# bound.
#
# Set-up (the paper's placement is not given): the paper's camera; several random scenes of
# three spheres per image, placed so that spheres of 30 mm radius have images of 25–70 px
# radius (0.25–0.9 m away); shrinking the radius at the same positions shrinks the images in
# proportion (5 mm: 4–12 px). For the number of images, scenes of 15 images of three 20 mm
# spheres, of which the first n images are used (the rest masked out as absent). σ = 0.5 px,
# 200 points per sphere image, fresh noise in every trial.
#
# **How the estimator is compared with the bound.** Each trial's error is divided by the
# bound of its own scene; the RMS of those normalised errors is RMSE / CRLB, with a 95 % χ²
# interval. The curves of relative errors pool the trials of all scenes, so their bound line is
# the RMS of the scenes' bounds (the pooled RMSE of an efficient estimator). The last section
# shows why an earlier version of this notebook, whose refined curve dipped below the bound,
# was not evidence of an estimator beating it.
#
# Selection: trials whose estimate is returned (OK, UNDETERMINED, POOR_FIT), counted in the
# last panel of each figure.

# %%
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import nbhelpers as nh
import numpy as np

from jaxcal import studies

t_start = nh.setup()
NAMES, TRUE = nh.NAMES, nh.k_values(nh.K_PAPER)
SCALE = np.where(np.arange(5) == 2, 1.0, np.abs(TRUE))  # relative, but s in pixels
SIGMA, N_POINTS = 0.5, 200

# %% [markdown]
# ## Against the sphere radius

# %%
N_SCENES, PER_SCENE = nh.pick((4, 8), (20, 25))  # the batch shape of notebooks 02-03
RADII_MM = np.array(nh.pick([5.0, 30.0], [5.0, 7.5, 10.0, 15.0, 20.0, 25.0, 30.0]))
R_REF = 30.0
scenes_mm = nh.paper_scenes(jax.random.PRNGKey(4), N_SCENES, radii=R_REF, image_radius=(25.0, 70.0))
print(
    "depths (mm):",
    np.round(np.percentile(np.asarray(scenes_mm[..., 2]), [0, 50, 100])),
    "(min, median, max)",
)
scene_of = np.repeat(np.arange(N_SCENES), PER_SCENE)
points_mm = nh.trial_sampler(scenes_mm, PER_SCENE, N_POINTS)

by_radius = {}
t0 = time.time()
for i, r in enumerate(RADII_MM):
    res = studies.estimate_all(points_mm(jax.random.PRNGKey(100 + i), SIGMA, r))
    bound = nh.crlb_std(scenes_mm / r, N_POINTS, SIGMA)  # unit spheres at centre / radius
    by_radius[float(r)] = nh.sweep_point(res, bound, scene_of)
print(f"{len(RADII_MM)} radii x {N_SCENES * PER_SCENE} trials in {time.time() - t0:.1f} s")


def curves(data, xs, methods, xlabel, title):
    """Relative RMSE of the five parameters with the bound, and the share of trials returned,
    in a 2 x 3 grid."""
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5))
    for ax, (i, name) in zip(axes.flat, enumerate(NAMES), strict=False):
        for m in methods:
            ax.plot(
                xs,
                [data[x]["stats"][m]["rmse"][i] / SCALE[i] for x in data],
                lw=1,
                ms=4,
                label=m,
                **nh.STYLE[m],
            )
        ax.plot(
            xs,
            [data[x]["rms_bound"][i] / SCALE[i] for x in data],
            "k--",
            label="CRLB (RMS over scenes)",
        )
        ax.set_yscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("RMSE (px)" if i == 2 else f"RMSE / {name}")
        ax.set_title(name)
    ax = axes.flat[5]
    for m in methods:
        n = [100 * data[x]["stats"][m]["n"] / data[x]["stats"][m]["N"] for x in data]
        ax.plot(xs, n, lw=1, ms=4, label=m, **nh.STYLE[m])
    ax.set_xlabel(xlabel)
    ax.set_ylabel("trials with an estimate (%)")
    ax.set_title("estimates returned")
    axes.flat[0].legend()
    fig.suptitle(title)
    plt.show()


methods_r = list(by_radius[float(RADII_MM[0])]["stats"])
curves(
    by_radius,
    RADII_MM,
    methods_r,
    "sphere radius (mm)",
    f"Against the sphere radius (σ = {SIGMA} px, {N_SCENES} scenes x {PER_SCENE} trials)",
)

# %% [markdown]
# ## Against the number of images

# %%
V_MAX = nh.pick(6, 15)
N_IMAGES = np.array(nh.pick([3, 6], [3, 4, 5, 7, 9, 11, 13, 15]))
N_SCENES_V, PER_SCENE_V = nh.pick((4, 8), (8, 25))
R_VIEWS = 20.0
# Every estimator compiles anew for this shape: the paper's Figs. 6-7 compare ICP and OVP;
# quick settings run two estimators.
VIEW_ESTIMATORS = nh.pick(
    ("ICP (paper)", "ICP"), ("ICP (paper)", "OVP (paper)", "ICP", "OVP", "refined")
)
scenes_v = nh.paper_scenes(
    jax.random.PRNGKey(5), N_SCENES_V, n_views=V_MAX, radii=R_VIEWS, image_radius=(25.0, 70.0)
)
scene_of_v = np.repeat(np.arange(N_SCENES_V), PER_SCENE_V)
points_v = nh.trial_sampler(scenes_v, PER_SCENE_V, N_POINTS)

by_views = {}
t0 = time.time()
for i, n in enumerate(N_IMAGES):
    pts = points_v(jax.random.PRNGKey(200 + i), SIGMA, R_VIEWS)
    used = jnp.arange(V_MAX) < n
    mask = jnp.broadcast_to(used[None, :, None, None], pts.shape[:-1])
    res = studies.estimate_all(pts, mask, VIEW_ESTIMATORS)
    weight = np.repeat(np.asarray(used, float), 3)[None].repeat(N_SCENES_V, 0)
    bound = nh.crlb_std(scenes_v / R_VIEWS, N_POINTS, SIGMA, weight)
    by_views[int(n)] = nh.sweep_point(res, bound, scene_of_v)
print(
    f"{len(N_IMAGES)} image counts x {N_SCENES_V * PER_SCENE_V} trials in {time.time() - t0:.1f} s"
)
curves(
    by_views,
    N_IMAGES,
    VIEW_ESTIMATORS,
    "number of images (3 spheres each)",
    f"Against the number of images ({R_VIEWS:.0f} mm spheres, σ = {SIGMA} px, "
    f"{N_SCENES_V} scenes x {PER_SCENE_V} trials)",
)

# %% [markdown]
# ## RMSE over the bound, with intervals
#
# The estimator against the bound, trial by trial: the RMS of error / (its scene's bound), with
# its 95 % χ² interval.

# %%
fig, axes = plt.subplots(1, 2, figsize=(13, 4))
for ax, data, xs, xlabel in (
    (axes[0], by_radius, RADII_MM, "sphere radius (mm)"),
    (axes[1], by_views, N_IMAGES, "number of images"),
):
    shown = [m for m in ("ICP", "refined") if m in data[next(iter(data))]["stats"]]
    for j, m in enumerate(shown):
        for i, ls in ((0, "-"), (3, ":")):
            s = [data[x]["stats"][m] for x in data]
            r = np.array([v["ratio"][i] for v in s])
            lo = np.array([v["ratio_lo"][i] for v in s])
            hi = np.array([v["ratio_hi"][i] for v in s])
            shift = (0.01 * (2 * j + (i > 0) - 1.5)) * (xs.max() - xs.min())
            ax.errorbar(
                xs + shift,
                r,
                yerr=[r - lo, hi - r],
                capsize=2,
                ms=4,
                lw=1,
                ls=ls,
                label=f"{m}, {NAMES[i]}",
                **nh.STYLE[m],
            )
    ax.axhline(1, color="k", lw=1, ls="--")
    ax.set(
        xlabel=xlabel,
        ylabel="RMSE / CRLB",
        title="RMS of error / bound per trial, 95 % χ² intervals",
    )
    nh.log_axis(ax, [0.8, 0.9, 1, 1.2, 1.5, 2, 3, 5, 10, 20], axis="y")
    ax.legend()
plt.show()

# %% [markdown]
# ## Why the refined curve once fell below the bound
#
# An earlier version of this notebook drew **one** scene per experiment, 200 (views) or 500
# (radius) trials per point, and plotted the **mean |error|** against **√(2/π) × CRLB** without
# intervals; its refined curve lay a few to 10 % below that line from 7 images on and at some
# radii. The estimator is not at fault (the last line of the cell below counts the intervals
# that hold 1). The cell measures the three things that made the dips:
#
# 1. **Sampling error of one point.** The mean |error| of n Gaussian errors has a relative
#    standard error √(π/2 − 1)/√n: 5.3 % at n = 200, so its 95 % range is ±10 %; drawn without
#    intervals, 13 counts × 5 parameters give dips of that size by chance.
# 2. **The metric.** mean |error| / √(2/π) equals the RMSE only for Gaussian errors; with heavier
#    tails (kurtosis above 3) it comes out lower than the RMSE.
# 3. **Which bound.** Errors pooled over scenes must be compared with the RMS of the scenes'
#    bounds (or each error with its own scene's bound, as here); a bound averaged linearly
#    over the scenes, or one scene's bound set against errors on other scenes, moves the line.

# %%
if "refined" in VIEW_ESTIMATORS:
    data, n_last = by_views, int(N_IMAGES[-1])
else:
    data, n_last = by_radius, float(RADII_MM[-1])
m = "refined"
K, st = data[n_last]["raw"][m]
groups = scene_of_v if data is by_views else scene_of
scene_bound = data[n_last]["scene_bound"]
err = nh.k_values(K) - TRUE
keep = np.isin(st, nh.RETURNED)
z = err / scene_bound[groups]
kurt = np.mean(z[keep] ** 4, 0) / np.mean(z[keep] ** 2, 0) ** 2
per_scene = np.array(
    [np.sqrt(np.mean(z[(groups == g) & keep] ** 2, 0)) for g in range(scene_bound.shape[0])]
)
n_per = int(np.sum((groups == 0) & keep))
pooled_rmse = np.sqrt(np.mean(err[keep] ** 2, 0))
variants = {
    "RMS of error / own scene's bound": np.sqrt(np.mean(z[keep] ** 2, 0)),
    "pooled RMSE / RMS of the bounds": pooled_rmse / np.sqrt(np.mean(scene_bound**2, 0)),
    "pooled RMSE / mean of the bounds": pooled_rmse / np.mean(scene_bound, 0),
    "pooled RMSE / scene 0's bound": pooled_rmse / scene_bound[0],
    "mean of the per-scene ratios": per_scene.mean(0),
    "mean |error| / (√(2/π) own bound)": np.abs(z[keep]).mean(0) / np.sqrt(2 / np.pi),
}
where = f"{n_last:g} images" if data is by_views else f"{n_last:g} mm"
nh.print_table(
    f"Refined, {where}: the same errors against the bound, six ways "
    f"({data[n_last]['stats'][m]['selection']})",
    {k: [f"{v:.3f}" for v in val] for k, val in variants.items()},
    width=12,
    label=36,
)
print("kurtosis of the normalised errors (3 for Gaussian):", np.round(kurt, 2))
print(
    f"one scene, {n_per} trials: RMSE / CRLB of fx ranges {per_scene[:, 0].min():.2f} … "
    f"{per_scene[:, 0].max():.2f} over the {scene_bound.shape[0]} scenes "
    f"(95 % range for {n_per} trials of an estimator at the bound: "
    f"{nh.rms_range(n_per)[0]:.2f} … {nh.rms_range(n_per)[1]:.2f})"
)
se_mae = np.sqrt(np.pi / 2 - 1)
print(
    "relative standard error of a mean |error| of n Gaussian errors: "
    f"{100 * se_mae / np.sqrt(200):.1f} % "
    f"at n = 200, {100 * se_mae / np.sqrt(500):.1f} % at n = 500"
)

# Every point of the refined curves against the bound: how many intervals hold 1, apart for
# the smallest spheres (under 10 mm: sphere images of a few pixels, where the refinement is
# far from linear and not efficient).
R_SMALL = 10.0
points_all = [
    (float(x), d is by_radius, d[x]["stats"]["refined"])
    for d in (by_radius, by_views)
    for x in d
    if "refined" in d[x]["stats"]
]
regular = [s_ for x, is_r, s_ in points_all if not (is_r and x < R_SMALL)]
small = [(x, s_) for x, is_r, s_ in points_all if is_r and x < R_SMALL]
lows = np.concatenate([s_["ratio_lo"] for s_ in regular])
highs = np.concatenate([s_["ratio_hi"] for s_ in regular])
values = np.concatenate([s_["ratio"] for s_ in regular])
holds = int(np.sum((lows <= 1) & (highs >= 1)))
below = int(np.sum(highs < 1))
print(
    f"\nrefined RMSE / CRLB, radii from {R_SMALL:g} mm and every image count, five parameters: "
    f"{values.min():.2f} … {values.max():.2f}; the 95 % interval holds 1 in {holds} of "
    f"{len(values)} (about {0.95 * len(values):.0f} expected), lies below 1 in {below}"
)
for x, s_ in small:
    print(
        f"  {x:g} mm: refined RMSE / CRLB of fx "
        f"{nh.interval(s_['ratio'][0], s_['ratio_lo'][0], s_['ratio_hi'][0])} ({s_['selection']})"
    )

# %% [markdown]
# ## Conclusions

# %%
first, last = int(N_IMAGES[0]), int(N_IMAGES[-1])
icp_v = {n: by_views[n]["stats"]["ICP"] for n in (first, last)}
r_small, r_big = float(RADII_MM[0]), float(RADII_MM[-1])
assert icp_v[last]["rmse"][0] < icp_v[first]["rmse"][0]
assert by_radius[r_big]["stats"]["ICP"]["rmse"][0] < by_radius[r_small]["stats"]["ICP"]["rmse"][0]
ref_big = by_radius[r_big]["stats"]["refined"]
fx_measures = [v[0] for v in variants.values()]
nh.conclusions(
    [
        "Relative RMSE of fx for jaxcal's ICP: "
        f"{100 * icp_v[first]['rmse'][0] / TRUE[0]:.2f} % with "
        f"{first} images, {100 * icp_v[last]['rmse'][0] / TRUE[0]:.2f} % with {last} "
        f"({icp_v[last]['selection']}).",
        f"From {r_small:g} to {r_big:g} mm spheres the refined relative RMSE of fx falls from "
        f"{100 * by_radius[r_small]['stats']['refined']['rmse'][0] / TRUE[0]:.1f} % to "
        f"{100 * ref_big['rmse'][0] / TRUE[0]:.2f} %; RMSE / CRLB at {r_big:g} mm "
        f"{nh.interval(ref_big['ratio'][0], ref_big['ratio_lo'][0], ref_big['ratio_hi'][0])}.",
        f"From {R_SMALL:g} mm on, refined RMSE / CRLB ranges {values.min():.2f} … "
        f"{values.max():.2f}, with 1 inside the 95 % interval in {holds} of {len(values)} "
        f"(about {0.95 * len(values):.0f} expected at the bound) and below it in {below}: "
        + (
            "consistent with the bound, not below it."
            if holds >= 0.85 * len(values)
            else "more misses than chance."
        )
        + (
            f" Below {R_SMALL:g} mm it is above the bound (fx: "
            + ", ".join(f"{s_['ratio'][0]:.1f} at {x:g} mm" for x, s_ in small)
            + ")."
            if small
            else ""
        ),
        f"The measures of the same errors against the bound differ by up to "
        f"{100 * (max(fx_measures) / min(fx_measures) - 1):.0f} % "
        f"in fx ({where}, table above), and a mean |error| over 200 trials is uncertain by "
        f"±{200 * se_mae / np.sqrt(200):.0f} % (95 %): dips of the earlier one-scene curves of "
        "that size are the measure and the sampling error, not the estimator.",
    ]
)
nh.footer(t_start)
