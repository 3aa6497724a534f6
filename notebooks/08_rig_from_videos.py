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
# # 08 · Wave a ball, get a calibrated rig: `jaxcal calibrate-rig` on videos
#
# Four synchronised cameras film one ball moved through their common field of view. Each
# camera's video is one source of `jaxcal calibrate-rig`, which detects the ball in every
# frame, calibrates every camera alone to identify the balls across cameras, and refines all
# intrinsics, poses and ball centres jointly (`jaxcal.calibrate_cameras`). We compare the rig
# file it writes with the truth, and with every camera calibrated alone from the same outlines
# (`jaxcal.calibrate_batch`, the cameras as a batch) and posed by the rigid fit of its ball
# centres to camera 0's (`jaxcal.rigid_fit`).
#
# Layout: `jaxcal.synth.random_camera_rig` (4 cameras around a 0.5 m workspace, 1–2 m away,
# 320 × 240 px), a ball of radius 0.1 m at V positions, rendered by `jaxcal.synth.render` (no
# shadows) and written as MJPG `.avi` videos (`cv2.VideoWriter`: JPEG artefacts included).
# Errors of cameras 1…3 relative to camera 0 (the world frame): rotation angular distance
# (degrees), translation distance (% of the camera's distance to the workspace), and for every
# camera |Δfx| / fx (%). The reduced settings (CI) use fewer positions and calibrate each camera
# alone linearly (no refinement, a long compilation).

# %%
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import jax
import matplotlib.pyplot as plt
import nbhelpers as nh
import numpy as np

import jaxcal
from jaxcal import synth

t_start = nh.setup()
N_CAMERAS, RADIUS, SIZE = 4, 0.1, (320, 240)
N_POSITIONS = nh.pick(8, 30)
REFINE_ALONE = nh.pick(False, True)

# %% [markdown]
# ## Rendering the videos

# %%
truth = synth.random_camera_rig(
    jax.random.PRNGKey(8), N_CAMERAS, N_POSITIONS, 1, 16,
    radius=RADIUS, workspace=0.5, image_size=tuple(float(s) for s in SIZE),
)  # fmt: skip
assert bool(truth.ok)
cams, K_true = np.asarray(truth.centres_camera), np.asarray(truth.K)
R_true, t_true = np.asarray(truth.R), np.asarray(truth.t)
work = Path(tempfile.mkdtemp(prefix="jaxcal-rig-"))
t0 = time.time()
videos = []
for c in range(N_CAMERAS):
    video = work / f"cam{c}.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, SIZE)
    for v in range(N_POSITIONS):
        image, _ = synth.render(K_true[c], cams[c, v], RADIUS, SIZE, seed=10 * c + v,
                                supersample=4, shadows=False)  # fmt: skip
        writer.write(np.ascontiguousarray(image[..., ::-1]))
    writer.release()
    videos.append(video)
print(f"rendered {N_CAMERAS} videos of {N_POSITIONS} frames in {time.time() - t0:.0f} s")

# %% [markdown]
# ## The command
#
# `--report` writes `summary.txt`, the rig in 3-D, the residuals, frames with the outlines, and
# `contours.npz` (the matched outlines), which the comparison below reuses.

# %%
out, report = work / "rig.json", work / "report"
command = [sys.executable, "-m", "jaxcal.cli", "calibrate-rig", *map(str, videos),
           "--radius", str(RADIUS), "--out", str(out), "--report", str(report),
           "--min-radius", "8", "--max-spheres", "1"]  # fmt: skip
print("jaxcal " + " ".join(command[3:]).replace(str(work) + "/", ""))
t0 = time.time()
done = subprocess.run(command, capture_output=True, text=True)
t_rig = time.time() - t0
assert done.returncode == 0, done.stderr[-2000:]
print(done.stdout)
print(f"calibrate-rig ran in {t_rig:.0f} s (detection and compilation included)")
rig = jaxcal.load_rig(out)
contours = np.load(report / "contours.npz")
assert list(contours["names"]) == list(rig.names)

# %% [markdown]
# ## Every camera alone
#
# The same matched outlines, every camera calibrated on its own (`calibrate_batch`: one
# compilation for all cameras), its ball centres posed by the rigid fit to camera 0's.

# %%
t0 = time.time()
points, mask = contours["points"], contours["mask"]
radii = np.full(points.shape[2], RADIUS)  # one slot per ball identity (a false ball: another)
alone = jaxcal.calibrate_batch(points, mask, radii=radii, refine=REFINE_ALONE)
t_alone = time.time() - t0
centres_alone = np.asarray(alone.centres).reshape(len(rig.names), -1, 3)
seen = mask.any(-1).reshape(len(rig.names), -1)
poses_alone = []
for c in range(len(rig.names)):
    both = seen[0] & seen[c] & np.all(np.isfinite(centres_alone[c]), -1)
    R, t, status = jaxcal.rigid_fit(centres_alone[0], centres_alone[c], both)
    poses_alone.append((np.asarray(R), np.asarray(t)))
statuses = [jaxcal.Status(int(s)).name for s in np.asarray(alone.status)]
print(f"{len(rig.names)} cameras alone ({'refined' if REFINE_ALONE else 'linear'}) in "
      f"{t_alone:.0f} s; statuses {statuses}")  # fmt: skip

# %% [markdown]
# ## Against the truth

# %%
index = [int(name[3:]) for name in rig.names]
missing = [f"cam{c}" for c in range(N_CAMERAS) if f"cam{c}" not in rig.names]
print("cameras left out by calibrate-rig:", missing or "none")
distance = np.asarray(truth.distance)
errors = {"calibrate-rig (joint)": [], "each camera alone": []}
for a, c in enumerate(index):
    cam = rig.cameras[a]
    for key, (K, R, t) in (
        ("calibrate-rig (joint)", (np.asarray(cam.K), np.asarray(cam.R), np.asarray(cam.t))),
        ("each camera alone", (np.asarray(alone.K[a]), *poses_alone[a])),
    ):
        errors[key].append([
            float(jaxcal.rotation_error(R, R_true[c])),
            100 * np.linalg.norm(t - t_true[c]) / distance[c],
            100 * abs(K[0, 0] / K_true[c, 0, 0] - 1),
        ])  # fmt: skip
errors = {k: np.array(v) for k, v in errors.items()}
print(f"{'':24s}{'camera':>8s}{'rotation (deg)':>16s}{'translation (%)':>17s}{'fx (%)':>9s}")
for key, values in errors.items():
    for a, c in enumerate(index):
        rot, trans, fx = values[a]
        pose = f"{rot:16.3f}{trans:17.2f}" if a else f"{'(world)':>16s}{'':17s}"
        print(f"{key if a == 0 else '':24s}{f'cam{c}':>8s}{pose}{fx:9.2f}")
summary = {k: (v[1:, 0].max(), v[1:, 1].max(), v[:, 2].max()) for k, v in errors.items()}

# %% [markdown]
# ## Figures
#
# Left: the rig seen from above the workspace, the true cameras (circles, with their optical
# axes) and the estimates (crosses), with the ball's true positions. Right: the errors of every
# camera, joint against alone (log scale).

# %%
fig = plt.figure(figsize=(11, 4.4))
ax = fig.add_subplot(1, 2, 1, projection="3d")
X_true = np.asarray(truth.centres)[:, 0]
ax.scatter(*X_true.T, s=8, color="0.5", label="ball (truth)")
poses_joint = [(np.asarray(cam.R), np.asarray(cam.t)) for cam in rig.cameras]
for key, poses, style in (
    ("truth", list(zip(R_true[index], t_true[index], strict=True)), dict(marker="o", color="k")),
    ("calibrate-rig", poses_joint, dict(marker="x", color="C2")),
    ("alone", poses_alone, dict(marker="+", color="C3")),
):
    for a, (R, t) in enumerate(poses):
        centre = -np.asarray(R).T @ np.asarray(t)
        axis = np.asarray(R)[2] * 0.25
        ax.scatter(*centre, s=40, label=key if a == 0 else None, **style)
        ax.plot(*np.stack([centre, centre + axis]).T, color=style["color"], lw=1)
ax.set_xlabel("x (m)")
ax.set_ylabel("y (m)")
ax.set_zlabel("z (m)")
ax.set_title("the rig in camera 0's frame")
ax.legend(fontsize=7, loc="upper left")
ax2 = fig.add_subplot(1, 2, 2)
width = 0.35
labels = [f"cam{c}" for c in index]
for i, (key, values) in enumerate(errors.items()):
    x = np.arange(len(index)) + (i - 0.5) * width
    ax2.bar(x, values[:, 2], width, label=f"fx (%), {key}", color=f"C{2 + i}")
    ax2.scatter(x[1:], values[1:, 0], color="k", marker="_" if i else "x", s=60, zorder=3,
                label=f"rotation (deg), {key}")  # fmt: skip
ax2.set_xticks(np.arange(len(index)), labels)
ax2.set_yscale("log")
ax2.set_title("errors against the truth")
ax2.legend(fontsize=7)
plt.tight_layout()
plt.show()

# %% [markdown]
# ## Conclusions

# %%
joint, single = summary["calibrate-rig (joint)"], summary["each camera alone"]
# One ball at 8 positions (reduced settings) leaves 8 images per camera: fx to a few per cent.
FX_BOUND = nh.pick(5.0, 2.0)
assert not missing and joint[0] < 0.5 and joint[2] < FX_BOUND, (missing, joint)
assert joint[2] < single[2] and joint[0] < single[0], (joint, single)
n_images = int(mask.any(-1).sum())
nh.conclusions(
    [
        f"From {N_CAMERAS} MJPG videos of one ball at {N_POSITIONS} positions ({n_images} ball "
        f"images used), calibrate-rig's largest rotation error relative to camera 0 is "
        f"{joint[0]:.3f} deg, its largest translation error {joint[1]:.2f} % of the camera's "
        f"distance, its largest fx error {joint[2]:.2f} % (every camera).",
        f"Each camera alone ({'refined' if REFINE_ALONE else 'linear'}) on the same outlines and "
        f"posed by the rigid fit: {single[0]:.3f} deg, {single[1]:.2f} %, fx {single[2]:.2f} %: "
        f"the joint problem is {single[2] / max(joint[2], 1e-9):.0f} times better on fx, "
        f"{single[0] / max(joint[0], 1e-9):.0f} times on rotation, since one camera alone "
        "determines its focal length poorly (the ball's depth absorbs it).",
        f"Run time: calibrate-rig {t_rig:.0f} s (detection, compilation, the joint refinement), "
        f"the cameras alone {t_alone:.0f} s.",
    ]
)
nh.footer(t_start)
