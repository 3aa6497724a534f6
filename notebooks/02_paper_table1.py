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
# # 02 · The paper's Table 1: accuracy of the linear methods, refinement and the Cramér–Rao bound
#
# Yang, Zhao & Wang (IEEE Access 2020) simulate a camera with
# K = [[680, 0.7, 320], [0, 650, 240], [0, 0, 1]], three images of three spheres with 200
# contour points each, and report in Table 1 the **mean** of fx, fy, s, u0, v0 over 500 trials
# and the percentage error of that mean, |mean − truth| / truth. The paper does not state the
# noise level of the table, nor its sphere layout.
#
# Here, on the same camera and with the same counts:
#
# - **several random scenes** (sphere images 40–90 px in radius, inside the image and apart),
#   fresh pixel noise in every trial, 500 trials in all;
# - rows: **ICP (paper), OVP (paper)**, the paper's algorithm as described (one support plane
#   per image, `planes="first"`), which stands in for the paper's code; **ICP, OVP**, jaxcal's
#   defaults (every support plane); the **CPP** and **dual**-conic baselines
#   (`jaxcal.baselines`); **refined**, `calibrate(refine=True)` from ICP;
# - the paper's metric (mean and |mean − truth| / truth) with a 95 % interval that resamples
#   whole scenes, and the RMSE over the Cramér–Rao bound of each trial's scene
#   (`jaxcal.studies.fisher_crlb`, the bound of `jaxcal.crlb` without distortion) with its χ²
#   interval;
# - a sweep over σ to find the noise at which the paper's algorithm has the paper's bias in fx.
#
# Every statistic names its selection: the trials whose estimate is returned (OK, UNDETERMINED,
# POOR_FIT); failed trials (NOT_POSITIVE_DEFINITE: no camera) are left out and counted.

# %%
import time

import jax
import matplotlib.pyplot as plt
import nbhelpers as nh
import numpy as np

import jaxcal
from jaxcal import studies

t_start = nh.setup()
NAMES, TRUE = nh.NAMES, nh.k_values(nh.K_PAPER)

# %% [markdown]
# ## The paper's printed Table 1
#
# Mean of each parameter over 500 trials and, in parentheses, |mean − truth| / truth in %
# (from the project's design notes). Every method's mean is **below** the truth: fx by
# 1.5–2.2 %, and u0, v0 by 0.4–1.6 %.

# %%
PAPER_TABLE1 = {  # fx, fy, s, u0, v0: mean (percentage error of the mean)
    "ICP": [(668.52, 1.69), (640.67, 1.44), (0.59, 15.71), (316.96, 0.95), (238.03, 0.82)],
    "OVP": [(668.04, 1.76), (640.01, 1.54), (0.58, 17.14), (316.84, 0.99), (237.86, 0.89)],
    "BTL": [(669.64, 1.52), (641.34, 1.33), (0.62, 11.43), (317.65, 0.73), (238.73, 0.53)],
    "SDP": [(665.24, 2.17), (637.54, 1.92), (0.55, 21.43), (315.75, 1.33), (236.91, 1.29)],
    "CPP": [(666.68, 1.96), (638.96, 1.70), (0.57, 18.57), (316.26, 1.17), (237.28, 1.13)],
    "GSI": [(669.21, 1.59), (642.41, 1.32), (0.61, 12.86), (317.84, 0.68), (239.06, 0.39)],
    "HCF": [(664.84, 2.23), (635.22, 2.27), (0.52, 25.71), (315.05, 1.55), (236.10, 1.63)],
}
nh.print_table(
    "The paper's Table 1 (σ not stated): mean (|mean − truth| / truth, %)",
    {"truth": [f"{v:.2f}" for v in TRUE]}
    | {f"{m} (paper)": [f"{v:.2f} ({p:5.2f}%)" for v, p in row] for m, row in PAPER_TABLE1.items()},
)
paper_sign = np.sign(np.array([v for v, _ in PAPER_TABLE1["ICP"]]) - TRUE)
print("sign of the paper's ICP bias (fx, fy, s, u0, v0):", paper_sign.astype(int))

# %% [markdown]
# ## jaxcal on the same simulation (σ = 0.5 px)

# %%
N_SCENES, PER_SCENE = nh.pick((4, 8), (20, 25))
N_TRIALS = N_SCENES * PER_SCENE  # 500 at full settings: the batch shape of notebooks 03-04
SIGMA, N_POINTS = 0.5, 200
scenes = nh.paper_scenes(jax.random.PRNGKey(2020), N_SCENES)
scene_of = np.repeat(np.arange(N_SCENES), PER_SCENE)  # the scene of every trial
noisy_points = nh.trial_sampler(scenes, PER_SCENE, N_POINTS)
bound_1px = nh.crlb_std(scenes, N_POINTS, 1.0)  # (scenes, 5); the bound scales with σ
print(
    f"{N_SCENES} scenes x {PER_SCENE} trials; CRLB of fx at σ = 1 px over the scenes: "
    f"{bound_1px[:, 0].min():.1f} … {bound_1px[:, 0].max():.1f} px"
)

t0 = time.time()
results = studies.estimate_all(noisy_points(jax.random.PRNGKey(1), SIGMA))
print(
    f"{len(results)} estimators x {N_TRIALS} trials in {time.time() - t0:.1f} s "
    "(compilation included)"
)
bound = SIGMA * bound_1px[scene_of]  # (trials, 5)
stats = {m: nh.summarise(K, st, bound, scene_of) for m, (K, st) in results.items()}

# %%
rows = {"truth": [f"{v:.2f}" for v in TRUE]}
for m, s in stats.items():
    rows[m] = [f"{v:.2f} ({abs(p):5.2f}%)" for v, p in zip(s["mean"], s["bias"], strict=False)]
nh.print_table(f"jaxcal, σ = {SIGMA} px: mean (|mean − truth| / truth, %)", rows)
for m, s in stats.items():
    print(f"  {m:12s} {s['selection']}")
print()
nh.print_intervals(
    "Signed bias of the mean, 100 (mean − truth) / truth in %, [95 % interval, scenes resampled]",
    stats,
    "bias",
)
nh.print_intervals(
    "RMSE / CRLB (each trial's error over its scene's bound) [95 % χ² interval]", stats, "ratio"
)

# %% [markdown]
# The paper's algorithm is heavy-tailed on random scenes: many of its trials come back
# POOR_FIT (counted below: the quality check finds that some contours do not fit the sphere
# images of the calibrated camera), from the scenes whose single support plane per image is badly
# conditioned. Its mean then depends on the selection; the medians show the bulk.

# %%
K_paper, st_paper = results["ICP (paper)"]
ok_only = nh.summarise(K_paper, st_paper, bound, scene_of, statuses=(0,))
counts = {
    jaxcal.Status(v).name: int(c)
    for v, c in zip(*np.unique(st_paper, return_counts=True), strict=False)
}
print("ICP (paper) statuses:", counts)
ok_by_scene = [int(np.sum(st_paper[scene_of == k] == 0)) for k in range(N_SCENES)]
print("OK trials per scene:", ok_by_scene)
med = np.median(nh.k_values(K_paper)[np.isin(st_paper, nh.RETURNED)], axis=0)
print(
    "bias of the mean, %:   returned",
    np.round(stats["ICP (paper)"]["bias"], 2),
    f"({stats['ICP (paper)']['selection']})",
)
print("                       OK only ", np.round(ok_only["bias"], 2), f"({ok_only['selection']})")
print("bias of the median, %: returned", np.round(100 * (med - TRUE) / np.abs(TRUE), 2))

# %% [markdown]
# ## The noise at which the paper's algorithm has the paper's bias
#
# The bias of the linear methods grows with σ (roughly as σ²). A sweep over σ, for the two
# linear estimators (cheap), finds where the paper's algorithm's mean fx is 1.69 % off the
# truth (Table 1's ICP), for both selections.

# %%
SWEEP = np.array(nh.pick([0.5, 1.5, 2.5], [0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0]))
LINEAR = ("ICP (paper)", "OVP (paper)", "ICP", "OVP")
sweep = {}
t0 = time.time()
for i, sigma in enumerate(SWEEP):
    res = studies.estimate_all(noisy_points(jax.random.PRNGKey(50 + i), sigma), None, LINEAR)
    b = sigma * bound_1px[scene_of]
    for m, (K, st) in res.items():
        sweep[m, sigma] = nh.summarise(K, st, b, scene_of)
        sweep[m + ", OK only", sigma] = nh.summarise(K, st, b, scene_of, statuses=(0,))
print(f"{len(SWEEP)} noise levels in {time.time() - t0:.1f} s")


def crossing(sigmas, values, target):
    """The first σ at which `values` (rising) reaches `target`, linearly interpolated."""
    above = np.flatnonzero(values >= target)
    if len(above) == 0 or above[0] == 0:
        return np.nan
    j = above[0]
    return float(np.interp(target, values[j - 1 : j + 1], sigmas[j - 1 : j + 1]))


TARGET = PAPER_TABLE1["ICP"][0][1]  # 1.69 % in fx
sigma_star = {}
print(f"\nbias of fx (%) against σ [95 % interval]; σ* where it reaches {TARGET} %")
for m in ("ICP (paper)", "ICP (paper), OK only", "OVP (paper)", "ICP"):
    bias = np.array([sweep[m, s]["bias"][0] for s in SWEEP])
    lo = np.array([sweep[m, s]["bias_lo"][0] for s in SWEEP])
    hi = np.array([sweep[m, s]["bias_hi"][0] for s in SWEEP])
    # The interval of σ*: where the upper and the lower end of the bias interval reach it.
    sigma_star[m] = (
        crossing(SWEEP, bias, TARGET),
        crossing(SWEEP, hi, TARGET),
        crossing(SWEEP, lo, TARGET),
    )
    cells = "  ".join(
        f"{s:.2f}: {b:+.2f} [{a:+.2f}, {c:+.2f}]"
        for s, b, a, c in zip(SWEEP, bias, lo, hi, strict=False)
    )
    print(
        f"{m:22s} σ* = {sigma_star[m][0]:.2f} px [{sigma_star[m][1]:.2f}, "
        f"{sigma_star[m][2]:.2f}]\n    {cells}"
    )


def signs(m, param=0):
    """The noise levels at which the bias interval of `m` excludes 0, with the sign."""
    out = []
    for s in SWEEP:
        lo, hi = sweep[m, s]["bias_lo"][param], sweep[m, s]["bias_hi"][param]
        if lo > 0 or hi < 0:
            out.append(f"{s:g} px: {'+' if lo > 0 else '−'}")
    return ", ".join(out) or "none"


print("\nσ at which the fx bias interval excludes 0, and its sign:")
for m in ("ICP (paper)", "ICP (paper), OK only", "ICP"):
    print(f"  {m:22s} {signs(m)}")

# %%
TICKS = [t for t in (0.25, 0.5, 1, 2, 3) if SWEEP.min() <= t <= SWEEP.max()]
fig, axes = plt.subplots(1, 2, figsize=(12, 4))
for ax, param in zip(axes, (0, 3), strict=False):
    for j, m in enumerate(("ICP (paper)", "ICP (paper), OK only", "OVP (paper)", "ICP", "OVP")):
        base = m.split(",")[0]
        b = np.array([sweep[m, s]["bias"][param] for s in SWEEP])
        err = np.abs(
            np.array(
                [[sweep[m, s]["bias_lo"][param], sweep[m, s]["bias_hi"][param]] for s in SWEEP]
            ).T
            - b
        )
        ax.errorbar(
            SWEEP * (1 + 0.015 * (j - 2)),
            b,
            yerr=err,
            capsize=2,
            ms=4,
            lw=1,
            ls="--" if "OK only" in m else "-",
            label=m,
            **nh.STYLE[base] | ({"color": "C7"} if "OK only" in m else {}),
        )
    paper = 100 * (PAPER_TABLE1["ICP"][param][0] - TRUE[param]) / TRUE[param]
    ax.axhline(paper, color="k", lw=1, ls=":", label=f"paper's ICP ({paper:+.2f} %)")
    ax.axhline(-paper, color="k", lw=0.6, ls=":")
    ax.axhline(0, color="k", lw=0.5)
    nh.log_axis(ax, TICKS)
    ax.set_xlabel("noise σ (px)")
    ax.set_ylabel(f"bias of the mean of {NAMES[param]} (%)")
    ax.set_title(f"{NAMES[param]}: 100 (mean − truth) / truth, 95 % intervals (scenes resampled)")
axes[0].legend(ncol=2)
fig.suptitle(f"Bias against noise, {N_SCENES} scenes x {PER_SCENE} trials per level")
plt.show()

# %% [markdown]
# At σ* the paper's algorithm has the paper's **magnitude** of bias in fx, but with the
# opposite sign, and its biases in the other parameters do not follow the paper's pattern:

# %%
s_star = sigma_star["ICP (paper)"][0]
if np.isfinite(s_star):
    res = studies.estimate_all(noisy_points(jax.random.PRNGKey(99), s_star), None, LINEAR[:1])
    at_star = nh.summarise(*res["ICP (paper)"], s_star * bound_1px[scene_of], scene_of)
    paper_bias = np.array(
        [100 * (v - t) / t for (v, _), t in zip(PAPER_TABLE1["ICP"], TRUE, strict=False)]
    )
    nh.print_table(
        f"Signed bias of the mean (%) at σ* = {s_star:.2f} px [95 % interval]",
        {
            "paper's ICP": [f"{b:+.2f}" for b in paper_bias],
            "ICP (paper) here": [
                nh.interval(b, lo, hi)
                for b, lo, hi in zip(
                    at_star["bias"], at_star["bias_lo"], at_star["bias_hi"], strict=False
                )
            ],
        },
        width=28,
    )
    print("  selection:", at_star["selection"])

# %% [markdown]
# **Sign.** The paper's means are all low (fx, fy, s, u0 and v0), by amounts that are nearly one
# common factor (0.983–0.992 for f, u0, v0). Here, wherever the bias of the algorithm described
# in the paper is distinguishable from zero over all returned trials, f is overestimated (the
# signs printed after the sweep), and u0, v0 carry no such common factor (table above). A
# noise level can match the size of the paper's fx bias but not its sign: Table 1 was not made
# by this algorithm on isotropic Gaussian contour noise alone. Something else in the paper's
# simulation (its ellipse fitting, noise model or scene, or a scale in its processing) biases
# every parameter low; its percentage errors are therefore not evidence of the methods'
# accuracy under pixel noise, and are compared here only as printed numbers.

# %% [markdown]
# ## The errors

# %%
fig, axes = plt.subplots(1, 5, figsize=(16, 3.6))
names = list(stats)
for i, (ax, n) in enumerate(zip(axes, NAMES, strict=False)):
    vals = []
    for m in names:
        K, st = results[m]
        keep = np.isin(st, nh.RETURNED)
        vals.append((nh.k_values(K)[keep, i] - TRUE[i]) / bound[keep, i])
    ax.boxplot(vals, showfliers=False)
    ax.axhspan(-1, 1, color="C2", alpha=0.2, label="±1 CRLB")
    ax.set_xticks(range(1, len(names) + 1), names, rotation=60)
    ax.set_ylabel(f"error of {n} / CRLB")
    ax.set_title(n)
axes[0].legend()
fig.suptitle(
    f"Errors over the bound of each trial's scene, σ = {SIGMA} px, returned trials "
    f"(boxes: quartiles, whiskers 1.5 IQR, outliers not drawn)"
)
plt.show()

# %% [markdown]
# ## Checks

# %%
paper_ratio = stats["ICP (paper)"]["ratio"]
for m in ("ICP", "OVP", "refined"):
    assert np.all(stats[m]["ratio"] < paper_ratio), m
    assert stats[m]["n"] == N_TRIALS, m
ratio = stats["refined"]["ratio"]
if not nh.QUICK:
    assert np.all(np.abs(ratio - 1) < 0.15), ratio

# %% [markdown]
# ## Conclusions

# %%
s_ok = sigma_star["ICP (paper), OK only"]
ref_lo, ref_hi = stats["refined"]["ratio_lo"][0], stats["refined"]["ratio_hi"][0]
nh.conclusions(
    [
        f"jaxcal's ICP has |mean − truth| / truth of {abs(stats['ICP']['bias'][0]):.2f} % in fx "
        f"and the refined estimate {abs(stats['refined']['bias'][0]):.2f} % at σ = {SIGMA} px "
        f"(paper's ICP: {TARGET} %); {stats['refined']['selection']}.",
        f"Refined RMSE / CRLB is "
        f"{nh.interval(ratio[0], ref_lo, ref_hi)} for fx, {nh.against_one(ref_lo, ref_hi)} "
        f"(range over the five parameters {ratio.min():.2f}–{ratio.max():.2f}); "
        f"jaxcal's ICP {stats['ICP']['ratio'][0]:.2f}, the paper's algorithm "
        f"{paper_ratio[0]:.2f} ({stats['ICP (paper)']['selection']}).",
        f"The paper's algorithm reaches the paper's fx bias magnitude ({TARGET} %) at "
        f"σ* = {sigma_star['ICP (paper)'][0]:.2f} px [{sigma_star['ICP (paper)'][1]:.2f}, "
        f"{sigma_star['ICP (paper)'][2]:.2f}] over all returned trials, and at "
        f"{s_ok[0]:.2f} px [{s_ok[1]:.2f}, {s_ok[2]:.2f}] over OK trials only.",
        f"Noise levels at which its fx bias is distinguishable from 0 (returned trials), with the "
        f"sign: {signs('ICP (paper)')}; the paper's is negative ({PAPER_TABLE1['ICP'][0][0]} px): "
        "a noise level reproduces the size of Table 1's fx error, not its sign.",
    ]
)
nh.footer(t_start)
