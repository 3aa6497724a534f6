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
# # 05 · Sensitivity: which sphere layouts determine K, by gradients
#
# A differentiable toolkit can ask *where to put the spheres*. The Cramér–Rao bound of the
# intrinsics is a smooth function of the sphere layout (`jaxcal.studies.fisher_crlb`, equal to
# `jaxcal.crlb` without distortion; the project's tests check that, and check every gradient
# used here against finite differences). A layout is summarised by one number, the
# **relative error** of K: the RMS of the 1σ bounds of fx, fy, s, u0, v0 over the focal
# length, at σ = 1 px with 200 points per sphere image (the bound scales with σ / √points).
#
# 1. a map over the image of the error with a third sphere placed at each position beside two
#    fixed ones, and its gradient (arrows: the direction that improves K fastest);
# 2. the bound over random 3-sphere layouts, against how far the images lie from the principal
#    point;
# 3. gradient descent of a 3-sphere layout (one image, full K from three spheres) on the bound,
#    checked by Monte Carlo with the refined estimator.

# %%
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import nbhelpers as nh
import numpy as np
from matplotlib.colors import LogNorm

import jaxcal
from jaxcal import studies

t_start = nh.setup()
NAMES = nh.NAMES
K_TRUE = jnp.asarray(nh.K_PAPER)
crlb_cov = jax.jit(studies.fisher_crlb, static_argnums=(2,))

# %% [markdown]
# ## 1 · A third sphere beside two fixed ones

# %%
W, H = 640.0, 480.0
RHO = 60.0  # sphere-image radius (px)
fixed_uv = jnp.array([[200.0, 180.0], [430.0, 300.0]])
fixed_rho = jnp.array([RHO, RHO])
nx, ny = nh.pick((5, 4), (25, 19))
gx, gy = np.meshgrid(np.linspace(80, W - 80, nx), np.linspace(80, H - 80, ny))
grid = jnp.asarray(np.stack([gx.ravel(), gy.ravel()], axis=1))
t0 = time.time()
values, grads = jax.jit(lambda g: studies.placement_map(K_TRUE, fixed_uv, fixed_rho, g, RHO))(grid)
values, grads = np.asarray(values).reshape(ny, nx), np.asarray(grads).reshape(ny, nx, 2)
print(f"{nx * ny} placements, values and gradients, in {time.time() - t0:.1f} s")

# %%
fig, ax = plt.subplots(figsize=(8.5, 6))
im = ax.pcolormesh(
    gx,
    gy,
    100 * values,
    shading="auto",
    cmap="viridis",
    norm=LogNorm(vmin=100 * values.min(), vmax=100 * values.max()),
)
fig.colorbar(im, ax=ax, label="relative 1σ error of K (%), σ = 1 px (log scale)")
step = -grads / np.linalg.norm(grads, axis=-1, keepdims=True)
ax.quiver(gx, gy, step[..., 0], step[..., 1], color="w", scale=30, width=0.003)
for u, v in np.asarray(fixed_uv):
    ax.add_patch(plt.Circle((u, v), RHO, fill=False, color="r", lw=2))
ax.plot(320, 240, "r+", ms=12, label="principal point")
ax.set_xlim(0, W)
ax.set_ylim(H, 0)
ax.set_aspect("equal")
ax.set_xlabel("u of the third sphere image (px)")
ax.set_ylabel("v (px)")
ax.set_title(
    "Error of K with a third sphere image at (u, v)\n"
    "red: the two fixed sphere images; arrows: −gradient (unit length)"
)
ax.legend(loc="lower right")
plt.show()
best = np.unravel_index(np.argmin(values), values.shape)
worst = np.unravel_index(np.argmax(values), values.shape)
print(
    f"best third position ({gx[best]:.0f}, {gy[best]:.0f}) px: {100 * values[best]:.2f} %; "
    f"worst ({gx[worst]:.0f}, {gy[worst]:.0f}) px: {100 * values[worst]:.2f} % "
    "(on top of a fixed sphere image)"
)

# %% [markdown]
# ## 2 · Random layouts

# %%
n_layouts = nh.pick(64, 2000)
key_uv, key_rho = jax.random.split(jax.random.PRNGKey(0))
rho = jax.random.uniform(key_rho, (n_layouts, 3), minval=40.0, maxval=90.0)
uv = jax.random.uniform(key_uv, (n_layouts, 3, 2)) * jnp.array([W - 200, H - 200]) + 100.0
penalty = jax.vmap(studies.layout_penalty)(uv, rho)
t0 = time.time()
errors = jax.jit(jax.vmap(lambda u, r: studies.layout_error(K_TRUE, u, r)))(uv, rho)
errors, keep = np.asarray(errors), np.asarray(penalty) == 0  # inside the image and apart
print(
    f"{n_layouts} layouts in {time.time() - t0:.1f} s; {keep.sum()} of {n_layouts} valid "
    "(inside the image and apart); the statistics below are over the valid ones"
)
spread = np.asarray(jnp.mean(jnp.linalg.norm(uv - jnp.array([320.0, 240.0]), axis=-1), axis=-1))
fig, ax = plt.subplots(figsize=(7.5, 4.5))
sc = ax.scatter(
    spread[keep], 100 * errors[keep], c=np.asarray(rho.mean(1))[keep], s=8, cmap="plasma"
)
fig.colorbar(sc, ax=ax, label="mean sphere-image radius (px)")
ax.set_yscale("log")
ax.set_xlabel("mean distance of the sphere images from the principal point (px)")
ax.set_ylabel("relative 1σ error of K (%), σ = 1 px")
ax.set_title("Cramér–Rao bound over random 3-sphere layouts (one image)")
plt.show()
x, y = spread[keep], np.log(errors[keep])
corr = np.corrcoef(x, y)[0, 1]
corr_lo, corr_hi = nh.bootstrap_ci(np.stack([x, y], 1), lambda a: np.corrcoef(a.T)[0, 1])
print(
    f"correlation of the spread with log error: {corr:.2f} [{corr_lo:.2f}, {corr_hi:.2f}] "
    f"(95 % bootstrap, {keep.sum()} valid layouts)"
)

# %% [markdown]
# ## 3 · Gradient descent on the bound

# %%
uv0 = jnp.array([[230.0, 170.0], [420.0, 200.0], [310.0, 330.0]])
rho3 = jnp.full(3, RHO)
steps = nh.pick(20, 300)
t0 = time.time()
path, errs = jax.jit(lambda u: studies.optimise_layout(K_TRUE, u, rho3, steps=steps))(uv0)
path, errs = np.asarray(path), np.asarray(errs)
final_penalty = float(studies.layout_penalty(jnp.asarray(path[-1]), rho3))
print(
    f"{steps} steps in {time.time() - t0:.1f} s: relative error {100 * errs[0]:.2f} % -> "
    f"{100 * errs[-1]:.2f} %; penalty at the end {final_penalty:.3g} px²"
)

fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(14, 4.5))
ax1.plot(100 * errs)
ax1.set_yscale("log")
ax1.set_xlabel("gradient step")
ax1.set_ylabel("relative 1σ error of K (%), σ = 1 px")
ax1.set_title("Descent on the Cramér–Rao bound")
for k in range(3):
    ax2.plot(path[:, k, 0], path[:, k, 1], "-", color=f"C{k}", lw=1)
    ax2.add_patch(plt.Circle(path[0, k], RHO, fill=False, color=f"C{k}", ls="--"))
    ax2.add_patch(plt.Circle(path[-1, k], RHO, fill=False, color=f"C{k}", lw=2))
ax2.plot(320, 240, "k+", ms=12)
ax2.set_xlim(0, W)
ax2.set_ylim(H, 0)
ax2.set_aspect("equal")
ax2.set_xlabel("u (px)")
ax2.set_ylabel("v (px)")
ax2.set_title("Layout: start (dashed), optimised (solid), paths")
plt.show()

# %% [markdown]
# ## Monte-Carlo check of the bound at the start and the optimised layouts
#
# Refined calibrations at σ = 1 px. The one image of three spheres rides in the batch shape of
# notebooks 02–04 (3 images, the other two masked out as absent), so the compiled refinement is
# reused from the cache.

# %%
n_mc = nh.pick(32, 500)
mc = {}
for label, uv_l in (("start", uv0), ("optimised", jnp.asarray(path[-1]))):
    c = studies.centres_from_image(K_TRUE, uv_l, rho3)
    c3 = jnp.stack([c, c + jnp.array([0.0, 0.0, 5.0]), c + jnp.array([0.0, 0.0, 9.0])])
    pts = nh.trial_sampler(c3[None], n_mc, 200)(jax.random.PRNGKey(7), 1.0)
    mask = jnp.broadcast_to((jnp.arange(3) == 0)[None, :, None, None], pts.shape[:-1])
    cal = jaxcal.calibrate_batch(pts, mask, refine=True)
    bound = np.sqrt(np.diag(np.asarray(crlb_cov(K_TRUE, c, 200, 1.0))))
    mc[label] = s = nh.summarise(cal.K, cal.status, np.broadcast_to(bound, (n_mc, 5)))
    nh.print_table(
        f"{label} layout ({s['selection']})",
        {
            "RMSE (px)": [f"{v:.2f}" for v in s["rmse"]],
            "CRLB (px)": [f"{v:.2f}" for v in bound],
            "RMSE / CRLB [95 %]": [
                nh.interval(r, lo, hi)
                for r, lo, hi in zip(s["ratio"], s["ratio_lo"], s["ratio_hi"], strict=False)
            ],
        },
        width=20,
        label=20,
    )
opt = mc["optimised"]
assert opt["n"] > 0.9 * n_mc and np.all(opt["ratio"] < nh.pick(1.5, 1.2))

# %% [markdown]
# ## Conclusions

# %%
nh.conclusions(
    [
        f"Beside two fixed sphere images, the error of K ranges {100 * values.min():.2f} % (third "
        f"image at ({gx[best]:.0f}, {gy[best]:.0f}) px) to {100 * values.max():.1f} % (on a fixed "
        f"image): a factor {values.max() / values.min():.0f}.",
        f"Over {keep.sum()} random valid layouts the correlation of the images' distance from the "
        f"principal point with log error is {corr:.2f} [{corr_lo:.2f}, {corr_hi:.2f}]"
        + (": spread-out layouts determine K better." if corr_hi < 0 else "."),
        f"{steps} gradient steps take a clustered layout from {100 * errs[0]:.2f} % to "
        f"{100 * errs[-1]:.2f} % (a factor {errs[0] / errs[-1]:.1f}).",
        f"Monte Carlo against the bound: refined RMSE / CRLB of fx "
        f"{nh.interval(*(mc['start'][k][0] for k in ('ratio', 'ratio_lo', 'ratio_hi')))} "
        f"at the start, "
        f"{nh.interval(opt['ratio'][0], opt['ratio_lo'][0], opt['ratio_hi'][0])} optimised, "
        f"{nh.against_one(opt['ratio_lo'][0], opt['ratio_hi'][0])} ({opt['selection']}).",
    ]
)
nh.footer(t_start)
