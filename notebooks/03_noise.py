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
# # 03 · Accuracy against noise (the paper's Fig. 5)
#
# Mean and standard deviation of the estimates of fx, fy, s, u0, v0 against the pixel noise
# σ = 0 … 3 px, and their RMSE against the Cramér–Rao bound, for the paper's algorithm (ICP/OVP
# with one support plane per image, `planes="first"`), jaxcal's ICP/OVP, the CPP and dual-conic
# baselines and the refined estimate. The simulation of notebook 02: the paper's camera, 3
# images × 3 spheres × 200 contour points, several random scenes with fresh noise in every
# trial.
#
# Selection: the trials whose estimate is returned (OK, UNDETERMINED, POOR_FIT); the last panel
# of the first figure shows that fraction. The RMSE is compared with the bound trial by trial
# (each error over its own scene's bound), with a 95 % χ² interval. σ = 0 (exact data) is shown
# apart: there every method is exact to rounding, which a logarithmic noise axis cannot show.

# %%
import time

import jax
import matplotlib.pyplot as plt
import nbhelpers as nh
import numpy as np

from jaxcal import studies

t_start = nh.setup()
NAMES, TRUE = nh.NAMES, nh.k_values(nh.K_PAPER)

# %%
N_SCENES, PER_SCENE = nh.pick((4, 8), (20, 25))  # the scenes and batch shape of notebook 02
N_TRIALS, N_POINTS = N_SCENES * PER_SCENE, 200
SIGMAS = np.array(nh.pick([0.0, 0.5, 2.0], [0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 2.5, 3.0]))
scenes = nh.paper_scenes(jax.random.PRNGKey(2020), N_SCENES)
scene_of = np.repeat(np.arange(N_SCENES), PER_SCENE)
noisy_points = nh.trial_sampler(scenes, PER_SCENE, N_POINTS)
bound_1px = nh.crlb_std(scenes, N_POINTS, 1.0)  # (scenes, 5); the bound scales with σ
# The bound that a pooled RMSE over these scenes is compared with: the RMS over the scenes.
rms_bound_1px = np.sqrt(np.mean(bound_1px**2, axis=0))
print(
    "RMS over the scenes of the CRLB at σ = 1 px:",
    dict(zip(NAMES, np.round(rms_bound_1px, 3), strict=False)),
)

table = {}
t0 = time.time()
for i, sigma in enumerate(SIGMAS):
    res = studies.estimate_all(noisy_points(jax.random.PRNGKey(10 + i), sigma))
    b = sigma * bound_1px[scene_of] if sigma > 0 else None  # no ratio to a zero bound
    table[float(sigma)] = {m: nh.summarise(K, st, b, scene_of) for m, (K, st) in res.items()}
methods = list(table[0.0])
print(
    f"{len(SIGMAS)} noise levels x {len(methods)} estimators x {N_TRIALS} trials "
    f"({N_SCENES} scenes) in {time.time() - t0:.1f} s"
)

# %% [markdown]
# ## Exact data (σ = 0)

# %%
exact = {m: float(np.max(np.abs(table[0.0][m]["mean"] - TRUE))) for m in methods}
for m in methods:
    print(
        f"{m:12s} largest |mean − truth| at σ = 0: {exact[m]:.1e} px ({table[0.0][m]['selection']})"
    )
assert all(v < 1e-6 for v in exact.values())

# %% [markdown]
# ## Mean ± standard deviation against σ
#
# Three estimators, offset sideways so that their bars do not overlap (the others are in the
# RMSE figure below); the grey band is the truth ± the bound (RMS over the scenes).

# %%
SHOWN = ("ICP (paper)", "ICP", "refined")
pos = SIGMAS > 0
fig, axes = plt.subplots(2, 3, figsize=(14, 8))
for ax, (i, name) in zip(axes.flat, enumerate(NAMES), strict=False):
    for j, m in enumerate(SHOWN):
        mean = np.array([table[s][m]["mean"][i] for s in SIGMAS[pos]])
        std = np.array([table[s][m]["std"][i] for s in SIGMAS[pos]])
        ax.errorbar(
            SIGMAS[pos] + 0.06 * (j - 1),
            mean,
            yerr=std,
            capsize=2,
            ms=4,
            lw=1,
            label=m,
            **nh.STYLE[m],
        )
    grid = np.linspace(0, SIGMAS.max(), 50)
    ax.fill_between(
        grid,
        TRUE[i] - grid * rms_bound_1px[i],
        TRUE[i] + grid * rms_bound_1px[i],
        color="k",
        alpha=0.15,
        label="truth ± CRLB",
    )
    ax.axhline(TRUE[i], color="k", lw=0.8)
    ax.set_xlabel("noise σ (px)")
    ax.set_ylabel(f"{name} (px): mean ± std")
    ax.set_title(name)
    half = 5 * SIGMAS.max() * rms_bound_1px[i]
    ax.set_ylim(TRUE[i] - half, TRUE[i] + half)
ax = axes.flat[5]
for m in methods:
    ax.plot(
        SIGMAS,
        [100 * table[s][m]["n"] / N_TRIALS for s in SIGMAS],
        lw=1,
        ms=4,
        label=m,
        **nh.STYLE[m],
    )
ax.set_xlabel("noise σ (px)")
ax.set_ylabel("trials with an estimate (%)")
ax.set_title("estimates returned (OK, UNDETERMINED, POOR_FIT)")
ax.legend(ncol=2)
axes.flat[0].legend()
fig.suptitle(
    f"Estimates against noise, {N_TRIALS} trials per level (y range ±5 CRLB at "
    f"{SIGMAS.max():g} px; bars outside it are cut)"
)
plt.show()

# %% [markdown]
# ## RMSE against the bound (σ > 0, logarithmic axes)

# %%
TICKS = [t for t in (0.25, 0.5, 1, 2, 3) if SIGMAS[pos].min() <= t <= SIGMAS[pos].max()]
fig, axes = plt.subplots(2, 3, figsize=(14, 7.5), sharex=True)
for col, (i, name) in enumerate([(0, "fx"), (2, "skew"), (3, "u0")]):
    ax = axes[0, col]
    for m in methods:
        ax.plot(
            SIGMAS[pos],
            [table[s][m]["rmse"][i] for s in SIGMAS[pos]],
            lw=1,
            ms=4,
            label=m,
            **nh.STYLE[m],
        )
    ax.plot(SIGMAS[pos], SIGMAS[pos] * rms_bound_1px[i], "k--", label="CRLB (RMS over scenes)")
    ax.set(yscale="log", ylabel=f"RMSE of {name} (px)", title=f"{name}: RMSE")
    nh.log_axis(ax, TICKS)
    ax = axes[1, col]
    for j, m in enumerate(methods):
        r = np.array([table[s][m]["ratio"][i] for s in SIGMAS[pos]])
        lo = np.array([table[s][m]["ratio_lo"][i] for s in SIGMAS[pos]])
        hi = np.array([table[s][m]["ratio_hi"][i] for s in SIGMAS[pos]])
        ax.errorbar(
            SIGMAS[pos] * (1 + 0.025 * (j - 3)),
            r,
            yerr=[r - lo, hi - r],
            capsize=2,
            ms=4,
            lw=1,
            label=m,
            **nh.STYLE[m],
        )
    ax.axhline(1, color="k", ls="--", lw=1)
    nh.log_axis(ax, TICKS)
    ax.set(
        yscale="log",
        xlabel="noise σ (px)",
        ylabel=f"RMSE / CRLB of {name}",
        title=f"{name}: RMSE / CRLB, 95 % χ² intervals",
    )
axes[0, 0].legend()
plt.show()

# %% [markdown]
# ## Conclusions

# %%
s_max = float(SIGMAS.max())
s_mid = float(SIGMAS[pos][np.argmin(np.abs(SIGMAS[pos] - 1.0))])
ref = table[s_max]["refined"]
icp_mid, paper_mid = table[s_mid]["ICP"], table[s_mid]["ICP (paper)"]
nh.conclusions(
    [
        f"At σ = 0 every estimator is exact: the largest |mean − truth| is "
        f"{max(exact.values()):.1e} px.",
        f"At σ = {s_max:g} px the refined RMSE / CRLB of fx is "
        f"{nh.interval(ref['ratio'][0], ref['ratio_lo'][0], ref['ratio_hi'][0])}, "
        f"{nh.against_one(ref['ratio_lo'][0], ref['ratio_hi'][0])} ({ref['selection']}).",
        f"At σ = {s_mid:g} px jaxcal's ICP has RMSE / CRLB {icp_mid['ratio'][0]:.2f} in fx, the "
        f"paper's algorithm {paper_mid['ratio'][0]:.2f} "
        f"[{paper_mid['ratio_lo'][0]:.2f}, {paper_mid['ratio_hi'][0]:.2f}] "
        f"({paper_mid['selection']}).",
        f"The paper's algorithm returns an estimate in "
        f"{100 * table[s_max]['ICP (paper)']['n'] / N_TRIALS:.0f} % "
        f"of the trials at σ = {s_max:g} px, jaxcal's ICP in "
        f"{100 * table[s_max]['ICP']['n'] / N_TRIALS:.0f} %.",
    ]
)
nh.footer(t_start)
