"""The jackknife σ of a rig calibrated from photos: the spread of the joint calibration when
the ball images of one instant are left out in turn.

σ̂² (JᵀJ)⁻¹ of the joint problem counts every contour point as independent. Photos also carry
errors shared by the points of one outline (an edge displaced by shading or blur, a highlight),
which that covariance does not see: on rendered rigs the errors of K were about twice the σ it
reports. The jackknife over the instants measures the spread that such errors cause, whatever
their form, so a rig's σ from photos is widened to at least it (`widen_rig`).
"""

import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._parameters import POSE_NAMES
from ._status import Status
from .geometry.pose import quaternion_from_matrix

RIG_JACKKNIFE_GROUPS = 16
"""At most this many leave-out groups (instants dealt round-robin): each is one joint
calibration."""

_RETURNED = (int(Status.OK), int(Status.UNDETERMINED), int(Status.POOR_FIT))
_INTRINSIC = {"fx": (0, 0), "fy": (1, 1), "skew": (0, 1), "u0": (0, 2), "v0": (1, 2)}


def rig_jackknife_std(calibration, mask, calibrate, *, groups: int = RIG_JACKKNIFE_GROUPS):
    """Per camera, the jackknife standard deviation of every parameter of
    `calibration.parameter_names` over the instants.

    Each instant that has a ball image (or, beyond `groups` of them, each group of instants
    dealt round-robin) is left out in turn and the rig recalibrated (`calibrate(mask)`, e.g.
    `calibrate_cameras` on the same points: the same shapes, one compilation);
    `σ = √((G − 1)/G · Σ (θ_g − θ̄)²)` over the G leave-outs in which the camera returns a
    result. Intrinsics and distortion as estimated;
    the pose as the rotation increment `ω` of `R_g = rot(ω) R` (radians, the joint problem's
    chart) and the translation difference, both against `calibration`.

    **Arguments:**

    - `calibration`: the `RigCalibration` of the rig with `mask`.
    - `mask`: the `(C, V, S, N)` mask of the contour points it used.
    - `calibrate`: the rig's `RigCalibration` from a mask of that shape (may raise
      `ValueError`: that leave-out is skipped).

    **Returns:** `(C, n)` in `parameter_names` order (NaN for a camera with fewer than 3
    leave-outs that return it); None with fewer than 4 instants.
    """
    mask = np.asarray(mask, bool)
    instants = np.flatnonzero(mask.any(axis=(0, 2, 3)))
    if len(instants) < 4:
        return None
    n_groups = min(len(instants), int(groups))
    names = calibration.parameter_names
    values = []
    for g in range(n_groups):
        trial = mask.copy()
        trial[:, instants[g::n_groups]] = False
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                cal = calibrate(trial)
        except ValueError:
            continue  # without these instants a camera cannot be posed
        ok = np.isin(np.asarray(cal.status), _RETURNED)
        row = _parameters(cal, calibration, names)
        values.append(np.where(ok[:, None], row, np.nan))
    if not values:
        return np.full((len(calibration.status), len(names)), np.nan)
    values = np.stack(values)  # (G, C, n)
    count = np.sum(np.isfinite(values[..., 0]), axis=0)  # (C,)
    mean = np.nanmean(values, axis=0)
    spread = np.sqrt(
        (count - 1)[:, None] / np.maximum(count, 1)[:, None]
        * np.nansum((values - mean[None]) ** 2, axis=0)
    )  # fmt: skip
    return np.where((count >= 3)[:, None], spread, np.nan)


def _parameters(cal, reference, names) -> np.ndarray:
    """`(C, n)` the values of `names` of `cal`, the pose as increments from `reference`."""
    K, dist = np.asarray(cal.K, float), np.asarray(cal.dist, float)
    R, t = np.asarray(cal.R, float), np.asarray(cal.t, float)
    R0, t0 = np.asarray(reference.R, float), np.asarray(reference.t, float)
    omega = np.stack([_rotation_vector(R[c] @ R0[c].T) for c in range(len(R))])
    columns = []
    for name in names:
        if name in _INTRINSIC:
            columns.append(K[(slice(None), *_INTRINSIC[name])])
        elif name in ("k1", "k2"):
            columns.append(dist[:, 0 if name == "k1" else 1])
        elif name in POSE_NAMES[:3]:
            columns.append(omega[:, POSE_NAMES.index(name)])
        else:
            axis = POSE_NAMES.index(name) - 3
            columns.append(t[:, axis] - t0[:, axis])
    return np.stack(columns, axis=-1)


def _rotation_vector(R) -> np.ndarray:
    """`ω` of `R = rotation_from_vector(ω)` (the quaternion `(1, ω/2)` normalised)."""
    q = np.asarray(quaternion_from_matrix(jnp.asarray(R)), float)
    return 2.0 * q[1:] / q[0]


def widen_rig(calibration, spread):
    """`calibration` with each camera's σ of each parameter at least `spread[c, i]` (NaN: kept);
    every camera's covariance scaled by the same factors on both sides (correlations kept)."""
    names = calibration.parameter_names
    std = np.stack([np.asarray(calibration.std[n], float) for n in names], axis=-1)  # (C, n)
    spread = np.where(np.isfinite(spread), spread, 0.0)
    factor = np.where(std > 0, np.maximum(1.0, spread / np.where(std > 0, std, 1.0)), 1.0)
    dtype = calibration.cov.dtype
    cov = np.asarray(calibration.cov, float) * factor[:, :, None] * factor[:, None, :]
    widened = {n: jnp.asarray(std[:, i] * factor[:, i], dtype) for i, n in enumerate(names)}
    return eqx.tree_at(lambda c: (c.std, c.cov), calibration, (widened, jnp.asarray(cov, dtype)))
