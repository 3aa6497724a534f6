"""The camera parameters by name: their order, units and a table of values with 1-σ.

One place for what the solver estimates, the file formats store and the command line and
report print, so that none of them depends on another.
"""

import numpy as np

PARAMETER_NAMES = ("fx", "fy", "skew", "u0", "v0", "k1", "k2")
"""Intrinsics `K = [[fx, skew, u0], [0, fy, v0], [0, 0, 1]]` (pixels) and OpenCV's radial
distortion `k1, k2` (dimensionless), in the order of every covariance matrix."""
POSE_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")
"""Pose parameters in `RigCalibration.std` / `cov`: a rotation vector (radians, the left
increment `R = exp([ω]×) R̂` in the camera's frame) and the translation (world units)."""

UNITS = {"fx": "px", "fy": "px", "skew": "px", "u0": "px", "v0": "px", "k1": "", "k2": ""}
"""Unit of each parameter in `PARAMETER_NAMES`."""


def parameter_values(K, dist) -> dict[str, float]:
    """`fx, fy, skew, u0, v0` of a 3 × 3 `K` (pixels) and `k1, k2` of `dist`, by name."""
    K, dist = np.asarray(K, np.float64), np.asarray(dist, np.float64).ravel()
    d = np.zeros(2) if dist.size == 0 else dist[:2]
    values = (K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2], d[0], d[1])
    return {name: float(v) for name, v in zip(PARAMETER_NAMES, values, strict=True)}


def parameter_lines(K, dist, std, *, distortion: bool | None = None, indent: str = "") -> list[str]:
    """One line per parameter: its value, its 1-σ where `std` has one, and why not otherwise.

    **Arguments:**
    - `K`: 3 × 3 intrinsics (pixels); `dist`: `(k1, k2)`.
    - `std`: 1-σ by parameter name; empty when the result was not refined.
    - `distortion`: False leaves `k1, k2` out; otherwise they are printed, "(not estimated)"
      when they are zero without a σ.
    - `indent`: prefix of every line.
    """
    values = parameter_values(K, dist)
    std = {k: float(np.asarray(v)) for k, v in std.items()}
    estimated = bool(values["k1"] or values["k2"] or "k1" in std)
    lines = []
    for name in PARAMETER_NAMES:
        if name in ("k1", "k2") and distortion is False:
            continue
        if name in ("k1", "k2") and not estimated:
            lines.append(f"{indent}{name:5s} = {values[name]:14.6g} (not estimated)")
            continue
        value, unit = values[name], UNITS[name]
        number = f"{value:14.4f}" if unit else f"{value:14.6g}"
        if name in std:
            sigma = f"{std[name]:.4f}" if unit else f"{std[name]:.4g}"
            note = f"± {sigma} {unit}".rstrip()
            if name in ("fx", "fy") and value != 0:
                note += f"  ({100 * std[name] / abs(value):.2g} %)"
        elif not std:
            note = f"{unit}  (no 1-sigma: not refined)".strip()
        else:
            note = f"{unit}  (fixed)".strip()
        lines.append(f"{indent}{name:5s} = {number} {note}")
    return lines
