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
# # 07 · Several cameras: poses, the joint refinement, and distortion
#
# The paper's Section III.F: spheres in the common field of view of several cameras calibrate
# them all at once. Each camera's sphere images give its intrinsics and the metric sphere
# centres in its frame (distance `r / sin α`); rigid fits of those centres to camera 0's give
# the relative poses; one joint Levenberg–Marquardt refinement of every K (and k1, k2), every
# pose and every world sphere centre on the pixel residual makes the estimate efficient.
#
# Layout (`jaxcal.synth.random_camera_rig`): 5 cameras (640 × 480) around a 0.5 m workspace,
# 1–2 m away; 3 spheres of radius 50 mm moved through 10 positions; 200 contour points per
# sphere image; σ = 0.5 px. Errors: rotation angular distance 2·arccos|⟨q₀, q⟩| (degrees),
# translation distance (% of the camera's distance to the workspace), |Δfx| / fx (%); medians
# over rigs and cameras 1…4 (camera 0 is the world frame) with 95 % bootstrap intervals that
# resample whole rigs. Selection: every camera of every rig (the statuses are printed).
#
# - **per camera**: each camera's linear (ICP) calibration, its centres posed by the rigid fit;
# - **per camera, refined**: each camera refined alone (`refine_single=True`) then posed;
# - **joint**: `jaxcal.calibrate_cameras_batch`.
#
# The reduced settings (CI) skip the per-camera refinements, each a long compilation.

# %%
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import nbhelpers as nh
import numpy as np

import jaxcal
from jaxcal import synth

t_start = nh.setup()
SIGMA = 0.5
N_RIGS = nh.pick(2, 8)

# %%
keys = jax.random.split(jax.random.PRNGKey(2024), N_RIGS)
rigs = jax.jit(jax.vmap(lambda k: synth.random_camera_rig(k, noise_px=SIGMA)))(keys)
assert bool(jnp.all(rigs.ok))
t0 = time.time()
joint = jaxcal.calibrate_cameras_batch(rigs.points, rigs.mask, radii=rigs.radii[0])
jax.block_until_ready(joint)
statuses = {
    jaxcal.Status(v).name: int(c)
    for v, c in zip(*np.unique(np.asarray(joint.status), return_counts=True), strict=False)
}
print(
    f"{N_RIGS} rigs calibrated jointly in {time.time() - t0:.0f} s (compilation included); "
    f"camera statuses {statuses}"
)
PER_CAMERA = not nh.QUICK
if PER_CAMERA:
    t0 = time.time()
    alone = jaxcal.calibrate_cameras_batch(
        rigs.points, rigs.mask, radii=rigs.radii[0], refine=False, refine_single=True
    )
    jax.block_until_ready(alone)
    print(f"per-camera refinements in {time.time() - t0:.0f} s")


def figures(R, t, K, rigs):
    """Per rig and camera: rotation error (deg), translation error (% distance), fx error (%)."""
    rot = np.degrees(np.asarray(jaxcal.rotation_error(jnp.asarray(R), rigs.R)))
    dt = np.asarray(jaxcal.translation_error(jnp.asarray(t), rigs.t))
    tr = 100 * dt / np.asarray(rigs.distance)
    fx = 100 * np.abs(np.asarray(K)[..., 0, 0] / np.asarray(rigs.K)[..., 0, 0] - 1)
    return rot, tr, fx


def median_ci(values):
    """Median over rigs and cameras with a 95 % bootstrap interval resampling whole rigs."""
    groups = np.repeat(np.arange(values.shape[0]), values.shape[1])
    flat = values.reshape(-1)
    lo, hi = nh.bootstrap_ci(flat, np.median, groups=groups)
    return np.median(flat), lo, hi


def print_rows(rows, extra=None):
    print(f"{'':36s}{'rotation (deg)':>24s}{'translation (%)':>24s}{'fx (%)':>24s}")
    for name, (rot, tr, fx) in rows.items():
        cells = [
            nh.interval(*median_ci(rot[:, 1:]), digits=3),
            nh.interval(*median_ci(tr[:, 1:]), digits=3),
            nh.interval(*median_ci(fx), digits=3),
        ]
        print(f"{name:36s}" + "".join(f"{c:>24s}" for c in cells))


rows = {
    "per camera (linear + rigid fit)": figures(joint.R_single, joint.t_single, joint.single.K, rigs)
}
if PER_CAMERA:
    rows["per camera, refined alone"] = figures(alone.R, alone.t, alone.single.K, rigs)
rows["joint refinement"] = figures(joint.R, joint.t, joint.K, rigs)
print("\nmedians [95 % interval]")
print_rows(rows)
rot_j, tr_j, fx_j = rows["joint refinement"]
rot_s, tr_s, fx_s = rows["per camera (linear + rigid fit)"]
assert np.median(rot_j[:, 1:]) <= 0.35 and np.median(tr_j[:, 1:]) <= 1.0
assert np.median(rot_j[:, 1:]) < 0.5 * np.median(rot_s[:, 1:])
assert np.median(fx_j) < 0.5 * np.median(fx_s)

# %% [markdown]
# The rig in 3-D (rig 0, camera 0's frame): camera centres with their viewing directions
# (0.3 m) and the sphere positions, truth in grey.


# %%
def draw_rig(ax, rig, est, i):
    """Camera centres and viewing directions, sphere centres: truth (grey) and estimate."""
    centres = np.asarray(rig.camera_centres[i])
    centres_est = np.asarray(est.camera_centres[i])
    axis = np.asarray(rig.R[i])[:, 2, :]  # the optical axis (camera z) in the world frame
    axis_est = np.asarray(est.R[i])[:, 2, :]
    for c in range(centres.shape[0]):
        ax.plot(*np.stack([centres[c], centres[c] + 0.3 * axis[c]]).T, color="0.6", lw=3)
        ax.plot(*np.stack([centres_est[c], centres_est[c] + 0.3 * axis_est[c]]).T, color=f"C{c}")
        ax.text(*centres_est[c], f" {c}", color=f"C{c}")
    ax.scatter(*centres.T, color="0.6", s=60, label="cameras (truth)")
    ax.scatter(
        *centres_est.T,
        c=[f"C{c}" for c in range(centres.shape[0])],
        s=15,
        marker="x",
        label="cameras (estimate)",
    )
    X = np.asarray(rig.centres[i]).reshape(-1, 3)
    X_est = np.asarray(est.centres[i]).reshape(-1, 3)
    ax.scatter(*X.T, color="0.6", s=25, alpha=0.6, label="spheres (truth)")
    ax.scatter(*X_est.T, color="k", s=6, label="spheres (estimate)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=-60, azim=-90)  # camera 0's frame: y points down; look from above
    ax.set_box_aspect(None, zoom=0.8)  # leaves room above the box for the title


class PerCameraPoses:
    """The per-camera estimate in the shape `draw_rig` reads: the rigid-fit poses, and world
    centres as the mean over the cameras of their own centres mapped into camera 0's frame."""

    def __init__(self, out):
        self.R, self.t = out.R_single, out.t_single
        self.camera_centres = out.camera_centres_single
        own = np.asarray(out.single.centres)  # (B, C, V, S, 3) in each camera's frame
        shifted = own - np.asarray(self.t)[:, :, None, None]
        world = np.einsum("bcji,bcvsj->bcvsi", np.asarray(self.R), shifted)
        ok = (np.asarray(out.single.sphere_status) == 0)[..., None]
        self.centres = np.sum(np.where(ok, world, 0), 1) / np.maximum(np.sum(ok, 1), 1)


i = 0
fig = plt.figure(figsize=(13, 6.5), layout="none")
for k, (est, label) in enumerate(
    ((PerCameraPoses(joint), "per camera (linear + rigid fit)"), (joint, "joint refinement"))
):
    ax = fig.add_subplot(1, 2, k + 1, projection="3d")
    rot, tr, _ = figures(
        est.R[i][None],
        est.t[i][None],
        joint.K[i][None],
        jax.tree_util.tree_map(lambda a: a[i : i + 1], rigs),
    )
    draw_rig(ax, rigs, est, i)
    fig.text(
        0.27 + 0.5 * k,
        0.93,
        f"{label}\nrotation error max {rot[0, 1:].max():.2f} deg, "
        f"translation max {tr[0, 1:].max():.2f} %",
        ha="center",
        va="bottom",
        fontsize=10,
    )
ax.legend(loc="upper left", fontsize=8)
fig.subplots_adjust(left=0.02, right=0.98, bottom=0.03, top=0.9, wspace=0.05)
plt.show()

rot, tr, fx = rows["joint refinement"]
std_fx = 100 * np.asarray(joint.std["fx"][i] / joint.K[i, :, 0, 0])
print("rig 0, joint: camera  rotation (deg)  translation (% distance)  fx (%)  fx 1σ (%)")
for c in range(rot.shape[1]):
    print(
        f"              {c:6d}  {rot[i, c]:14.3f}  {tr[i, c]:24.3f}  {fx[i, c]:6.3f}  "
        f"{std_fx[c]:9.3f}"
    )

# %% [markdown]
# ## With radial distortion
#
# Each camera has its own k1 ∈ [−0.25, −0.1] and k2 ∈ [−0.02, 0.05]. One camera alone can
# barely separate its focal length from k1, k2 (the sphere images' radial elongation, the
# only cue to f, is what distortion changes). Two estimates that both model distortion:
#
# - **per camera, with distortion**: each camera calibrated alone with `distortion=True` (its
#   linear K and the cone-angle k1, k2 from its own sphere images), then posed by the rigid fit
#   (`distortion=True, refine=False`); each camera's own refinement with distortion is left out
#   here, its compilation alone takes longer than this notebook;
# - **joint with distortion**: `distortion=True`, staged: the joint problem without distortion
#   first (it fixes every f to within the distortion's bias), then each camera's cone-angle
#   k1, k2 at that K, then the per-point joint refinement with k1, k2 free.
#
# The normalised errors `(fx − fx_true) / σ_fx` check the reported 1σ values.


# %%
def distorted_rig(key):
    k_rig, k1, k2 = jax.random.split(key, 3)
    d = jnp.stack(
        [
            jax.random.uniform(k1, (5,), minval=-0.25, maxval=-0.1),
            jax.random.uniform(k2, (5,), minval=-0.02, maxval=0.05),
        ],
        -1,
    )
    return synth.random_camera_rig(k_rig, noise_px=SIGMA, dist=d)


drigs = jax.jit(jax.vmap(distorted_rig))(jax.random.split(jax.random.PRNGKey(7), N_RIGS))
assert bool(jnp.all(drigs.ok))
t0 = time.time()
djoint = jaxcal.calibrate_cameras_batch(
    drigs.points, drigs.mask, radii=drigs.radii[0], distortion=True
)
jax.block_until_ready(djoint)
print(
    f"{N_RIGS} distorted rigs jointly in {time.time() - t0:.0f} s (compilation included); "
    f"status OK {np.mean(np.asarray(djoint.status) == 0):.2f}, converged "
    f"{np.mean(np.asarray(djoint.converged)):.2f}, LM steps median "
    f"{np.median(np.asarray(djoint.steps)):.0f}"
)
drows, dk1 = {}, {}
if PER_CAMERA:
    t0 = time.time()
    dalone = jaxcal.calibrate_cameras_batch(
        drigs.points, drigs.mask, radii=drigs.radii[0], distortion=True, refine=False
    )
    jax.block_until_ready(dalone)
    counts = zip(*np.unique(np.asarray(dalone.single.status), return_counts=True), strict=False)
    single_status = {jaxcal.Status(v).name: int(c) for v, c in counts}
    print(
        f"per-camera distorted calibrations in {time.time() - t0:.0f} s (compilation "
        f"included); statuses {single_status}"
    )
    drows["per camera, with distortion"] = figures(dalone.R, dalone.t, dalone.single.K, drigs)
    dk1["per camera, with distortion"] = np.abs(
        np.asarray(dalone.single.dist[..., 0] - drigs.dist[..., 0])
    )
drows["joint with distortion"] = figures(djoint.R, djoint.t, djoint.K, drigs)
dk1["joint with distortion"] = np.abs(np.asarray(djoint.dist[..., 0] - drigs.dist[..., 0]))
print("\nmedians [95 % interval]")
print_rows(drows)
for name, v in dk1.items():
    print(f"{name:36s} |k1 error| median {nh.interval(*median_ci(v), digits=4)}")
z_fx = np.asarray((djoint.K[..., 0, 0] - drigs.K[..., 0, 0]) / djoint.std["fx"])
z_k1 = np.asarray((djoint.dist[..., 0] - drigs.dist[..., 0]) / djoint.std["k1"])
rms_zfx = nh.rms_ci(z_fx.reshape(-1, 1))
print(
    f"\njoint: normalised fx errors RMS {nh.interval(*(v[0] for v in rms_zfx))} (95 % χ², "
    f"{z_fx.size} cameras), max {np.abs(z_fx).max():.2f}; k1 RMS "
    f"{np.sqrt(np.mean(z_k1**2)):.2f}; reported fx 1σ median "
    f"{100 * np.median(np.asarray(djoint.std['fx'] / djoint.K[..., 0, 0])):.2f} %"
)
rot_d, tr_d, fx_d = drows["joint with distortion"]
assert np.all(np.asarray(djoint.status) == 0) and np.all(np.asarray(djoint.converged))
assert np.median(rot_d[:, 1:]) <= 0.35 and np.median(tr_d[:, 1:]) <= 1.0
assert np.abs(z_fx).max() < 4 and np.median(fx_d) < 1.0

# %%
fig, axes = plt.subplots(1, 3, figsize=(15, 4))
true_k1 = np.asarray(drigs.dist[..., 0]).ravel()
if PER_CAMERA:
    axes[0].plot(
        true_k1,
        np.asarray(dalone.single.dist[..., 0]).ravel(),
        "s",
        ms=4,
        color="C1",
        label="per camera, with distortion",
    )
axes[0].errorbar(
    true_k1,
    np.asarray(djoint.dist[..., 0]).ravel(),
    yerr=np.asarray(djoint.std["k1"]).ravel(),
    fmt="o",
    ms=3,
    color="C0",
    label="joint (± 1σ)",
)
axes[0].plot([-0.26, -0.09], [-0.26, -0.09], "k--", lw=1)
axes[0].set(xlabel="true k1", ylabel="estimated k1", title="k1 of every camera")
axes[0].legend()
for name, (_, _, fx) in drows.items():
    axes[1].hist(fx.ravel(), bins=np.geomspace(1e-3, 100, 31), alpha=0.6, label=name)
axes[1].set(
    xscale="log",
    xlabel="|fx error| (%)",
    ylabel="cameras",
    title="focal length errors, every camera",
)
axes[1].legend()
axes[2].hist(
    z_fx.ravel(), bins=15, range=(-4, 4), density=True, alpha=0.7, label="joint: (fx − true) / σ"
)
g = np.linspace(-4, 4, 200)
axes[2].plot(g, np.exp(-(g**2) / 2) / np.sqrt(2 * np.pi), "k", lw=1, label="N(0, 1)")
axes[2].set(title="normalised fx errors, joint with distortion", xlabel="z")
axes[2].legend()
plt.show()

# %% [markdown]
# ## Conclusions

# %%
med = {
    k: [median_ci(v[0][:, 1:]), median_ci(v[1][:, 1:]), median_ci(v[2])]
    for k, v in (rows | drows).items()
}
alone_key = "per camera, refined alone" if PER_CAMERA else "per camera (linear + rigid fit)"
jr, pr = med["joint refinement"], med[alone_key]
jd = med["joint with distortion"]
lines = [
    f"Without distortion the joint refinement has median rotation error {jr[0][0]:.3f} deg "
    f"and translation error {jr[1][0]:.2f} % of the distance, against {pr[0][0]:.3f} deg and "
    f"{pr[1][0]:.2f} % for {alone_key}.",
    f"Median fx error: joint {jr[2][0]:.3f} %, {alone_key} {pr[2][0]:.2f} %.",
    f"With distortion, joint: fx {nh.interval(*jd[2], digits=3)} %, "
    f"|k1 error| median {np.median(dk1['joint with distortion']):.4f}.",
]
if PER_CAMERA:
    pd = med["per camera, with distortion"]
    lines.append(
        f"Each camera calibrated alone with its own distortion: fx {nh.interval(*pd[2])} %, "
        f"|k1 error| median {np.median(dk1['per camera, with distortion']):.4f}, rotation "
        f"{pd[0][0]:.2f} deg: the joint fit is {pd[2][0] / jd[2][0]:.0f} times more accurate "
        "in fx."
    )
lines.append(
    f"The joint fit's reported σ: RMS of (fx − true) / σ is "
    f"{nh.interval(*(v[0] for v in rms_zfx))} over {z_fx.size} cameras."
)
nh.conclusions(lines)
nh.footer(t_start)
