"""The summary of a finished study: error statistics per parameter and grid point, and the
count of every status, read from the store one grid point at a time."""

import json
from pathlib import Path

import numpy as np

from .._status import Status
from ._store import Plan, summary_path, zarr_module

# Parameter -> (field, index into the field after the rig axis).
PARAMETERS = {
    "fx": ("K", (0, 0)),
    "fy": ("K", (1, 1)),
    "skew": ("K", (0, 1)),
    "u0": ("K", (0, 2)),
    "v0": ("K", (1, 2)),
    "k1": ("dist", (0,)),
    "k2": ("dist", (1,)),
}


SLAB_CHUNKS = 16
"""Chunks read at a time."""


def _stats(errors: np.ndarray) -> dict:
    if errors.size == 0:
        return {"n": 0, "median": None, "mean": None, "rms": None, "median_abs": None}
    return {
        "n": int(errors.size),
        "median": float(np.median(errors)),
        "mean": float(np.mean(errors)),
        "rms": float(np.sqrt(np.mean(errors**2))),
        "median_abs": float(np.median(np.abs(errors))),
    }


def summarise(store: str | Path, plan: Plan) -> dict:
    """Error statistics of the study in `store`, per grid point, written to
    `summary_path(store)` and returned.

    **Returns:**

    `{"n_rigs", "grid": [{"index", "values", "status": {name: count}, "errors": {parameter:
    {"n", "median", "mean", "rms", "median_abs"}}, "rms_px": {...}, "std_mean": {...}}]}`:
    errors are estimate − truth in pixels (k1, k2 dimensionless) over the rigs whose status is
    OK and whose layout sampler placed every sphere; `std_mean` is the mean reported 1-σ (with
    refinement), to compare with `rms`.
    """
    store = Path(store)
    root = zarr_module().open_group(store, mode="r")
    rigs = plan.config["study"]["rigs"]
    estimated = [p for p in PARAMETERS if PARAMETERS[p][0] == "K"]
    if plan.config["calibrate"].get("distortion", False):
        estimated += ["k1", "k2"]
    points = []
    for g, values in enumerate(plan.grid):
        status, rms_px, layout_failed = [], [], 0
        errors = {name: [] for name in estimated}
        stds = {name: [] for name in plan.std_names}
        # In slabs of whole chunks: memory bounded whatever the study's size.
        slab = plan.chunk * SLAB_CHUNKS
        for lo in range(g * rigs, (g + 1) * rigs, slab):
            region = slice(lo, min(lo + slab, (g + 1) * rigs))
            s_ = root["status"][region]
            ok = root["layout_ok"][region]
            layout_failed += int(np.sum(~ok))
            u = (s_ == Status.OK) & ok
            status.append(s_)
            for field in ("K", "dist"):
                est, true = root[field][region][u], root[f"{field}_true"][region][u]
                for name in estimated:
                    if PARAMETERS[name][0] == field:
                        i = (slice(None), *PARAMETERS[name][1])
                        errors[name].append(est[i] - true[i])
            for name in plan.std_names:
                stds[name].append(root[f"std_{name}"][region][u])
            rms_px.append(root["rms_px"][region][u])
        status = np.concatenate(status)
        rms_px = np.concatenate(rms_px)
        counts = {s.name: int(np.sum(status == s)) for s in Status if np.any(status == s)}
        errors = {name: _stats(np.concatenate(e)) for name, e in errors.items()}
        std_mean = {}
        for name, s_ in stds.items():
            s_ = np.concatenate(s_)
            std_mean[name] = float(np.mean(s_)) if s_.size else None
        point = {
            "index": g,
            "values": {k: values[k] for k in plan.grid_axes},
            "n_rigs": rigs,
            "layout_failed": layout_failed,
            "status": counts,
            "errors": errors,
            "rms_px": {"median": float(np.median(rms_px)) if rms_px.size else None},
        }
        if std_mean:
            point["std_mean"] = std_mean
        points.append(point)
    summary = {
        "n_rigs": plan.n_rigs,
        "rigs_per_grid_point": rigs,
        "grid_axes": list(plan.grid_axes),
        "grid": points,
    }
    path = summary_path(store)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(summary, indent=1, sort_keys=True) + "\n")
    tmp.replace(path)
    return summary
