"""Code shared by the experiment notebooks: settings, plotting style, statistics with
confidence intervals, scenes of the paper's simulation, and printed tables.

Importing it switches JAX to float64. Settings: `JAXCAL_NOTEBOOK_QUICK=1` (what
`tests/test_notebooks.py` runs) selects the reduced settings, anything else the full ones;
`pick(quick, full)` returns the one in force.

Statistics: every summary names its selection (which trials count, "n of N") and carries a
95 % confidence interval: a percentile bootstrap for means and biases (resampling whole scenes
when the trials come from several scenes, so that the interval includes the scene-to-scene
spread), and the χ² interval for an RMS of normalised errors (an RMSE over the Cramér–Rao
bound).
"""

import os
import time

import jax
import numpy as np

# Float64 before anything creates an array: import this module before jaxcal.
jax.config.update("jax_enable_x64", True)

QUICK = os.environ.get("JAXCAL_NOTEBOOK_QUICK") == "1"
NAMES = ("fx", "fy", "skew", "u0", "v0")
"""The five intrinsics, in the order of `k_values`."""
K_PAPER = np.array([[680.0, 0.7, 320.0], [0.0, 650.0, 240.0], [0.0, 0.0, 1.0]])
"""The camera of the paper's simulation (pixels, 640 × 480 images)."""
RETURNED = (0, 8, 10)
"""Statuses whose values count: OK, UNDETERMINED (the refinement's flag for a relative σ of f
above 5 %) and POOR_FIT (the quality check's flag that a contour does not fit the calibrated
sphere image). All three return their estimate; leaving the flagged ones out would keep the
lucky trials. The failures (e.g. NOT_POSITIVE_DEFINITE, whose K is the identity) are left out."""
LEVEL = 0.95

# One colour and marker per estimator, the same in every notebook.
STYLE = {
    "ICP (paper)": dict(color="C0", marker="o"),
    "OVP (paper)": dict(color="C1", marker="s"),
    "ICP": dict(color="C2", marker="^"),
    "OVP": dict(color="C3", marker="v"),
    "CPP": dict(color="C4", marker="D"),
    "dual": dict(color="C5", marker="P"),
    "refined": dict(color="C6", marker="*"),
}


def pick(quick, full):
    """`quick` under the reduced settings, `full` otherwise."""
    return quick if QUICK else full


def setup():
    """The plotting style, and the settings line (which the tests look for).

    **Returns:** the start time (`time.time()`), for `footer`.
    """
    import matplotlib.pyplot as plt

    plt.rcParams.update(
        {
            "figure.dpi": 90,
            "axes.grid": True,
            "grid.alpha": 0.3,
            "axes.titlesize": 10,
            "legend.fontsize": 8,
            "figure.constrained_layout.use": True,
        }
    )
    print("quick settings" if QUICK else "full settings", "| jax", jax.__version__)
    return time.time()


def footer(t_start):
    """Print the notebook's run time."""
    settings = "quick" if QUICK else "full"
    print(f"notebook ran in {time.time() - t_start:.0f} s ({settings} settings)")


def k_values(K):
    """`(fx, fy, skew, u0, v0)` of `K` `(..., 3, 3)`; **returns** `(..., 5)`."""
    K = np.asarray(K)
    return np.stack([K[..., 0, 0], K[..., 1, 1], K[..., 0, 1], K[..., 0, 2], K[..., 1, 2]], -1)


# --- scenes of the paper's simulation --------------------------------------------------------


def paper_scenes(key, n_scenes, n_views=3, n_spheres=3, **placement):
    """`n_scenes` random sphere layouts for the paper's camera (`jaxcal.synth.random_spheres`:
    sphere images 40–90 px in radius by default, inside the 640 × 480 image and apart).

    **Returns:** `(n_scenes, V, S, 3)` unit-sphere centres (camera frame), as a JAX array.
    """
    import jax.numpy as jnp

    import jaxcal

    K = jnp.asarray(K_PAPER)
    keys = jax.random.split(key, 4 * n_scenes)
    draw = jax.vmap(lambda k: jaxcal.synth.random_spheres(k, K, n_views, n_spheres, **placement))
    centres, placed = draw(keys)
    centres = centres[np.asarray(placed)][:n_scenes]
    assert centres.shape[0] == n_scenes, "too few layouts placed"
    return centres


def crlb_std(centres, n_points=200, sigma=1.0, weight=None):
    """1σ Cramér–Rao bounds of `(fx, fy, skew, u0, v0)` (pixels) for the paper's camera, one
    row per scene: `centres` `(n_scenes, V, S, 3)` unit spheres, `weight` `(n_scenes, V·S)` or
    None (`jaxcal.studies.fisher_crlb`, the bound of `jaxcal.crlb` without distortion).

    **Returns:** `(n_scenes, 5)` NumPy array.
    """
    import jax.numpy as jnp

    import jaxcal

    K = jnp.asarray(K_PAPER)
    flat = centres.reshape(centres.shape[0], -1, 3)
    w = jnp.ones(flat.shape[:2]) if weight is None else jnp.asarray(weight, float)
    one = lambda c, wi: jaxcal.studies.fisher_crlb(K, c, n_points, sigma, wi)  # noqa: E731
    cov = jax.jit(jax.vmap(one))(flat, w)
    return np.sqrt(np.diagonal(np.asarray(cov), axis1=-2, axis2=-1))


def trial_sampler(scene_centres, per_scene, n_points=200, K=K_PAPER):
    """A jitted `(key, sigma, radius=1.0) -> points` drawing `per_scene` noisy trials of every
    scene.

    **Arguments:** `scene_centres` `(n_scenes, V, S, 3)` sphere centres (camera frame, in the
    units of the spheres' `radius`); `n_points` contour points per sphere image; `K` the true
    intrinsics.

    **Returns:** the function, whose points are `(n_scenes · per_scene, V, S, n_points, 2)`
    pixels, scene-major (trial `i` belongs to scene `i // per_scene`), with isotropic Gaussian
    noise of `sigma` pixels.
    """
    import jax.numpy as jnp

    import jaxcal

    K = jnp.asarray(K)
    centres = jnp.repeat(jnp.asarray(scene_centres), per_scene, axis=0)

    @jax.jit
    def draw(key, sigma, radius=1.0):
        keys = jax.random.split(key, centres.shape[0])

        def one(k, c):
            return jaxcal.synth.make_rig(k, K, c, radius, n_points, noise_px=sigma).points

        return jax.vmap(one)(keys, centres)

    return draw


# --- statistics with confidence intervals ----------------------------------------------------


def bootstrap_ci(values, statistic=lambda x: x.mean(0), groups=None, n_boot=1000, seed=0):
    """95 % percentile-bootstrap interval of `statistic(values)`.

    **Arguments:**

    - `values`: `(n, ...)` samples (one row per trial).
    - `statistic`: maps an `(m, ...)` resample to an array.
    - `groups`: `(n,)` scene index of every row, or None. Given, whole scenes are resampled
      (a cluster bootstrap): the interval then includes the spread between scenes.

    **Returns:** `(lo, hi)`, each shaped like `statistic(values)`.
    """
    values = np.asarray(values)
    rng = np.random.default_rng(seed)
    if groups is None:
        n = len(values)
        draws = [statistic(values[rng.integers(0, n, n)]) for _ in range(n_boot)]
    else:
        groups = np.asarray(groups)
        members = [np.flatnonzero(groups == g) for g in np.unique(groups)]
        draws = []
        for _ in range(n_boot):
            chosen = rng.integers(0, len(members), len(members))
            draws.append(statistic(values[np.concatenate([members[c] for c in chosen])]))
    alpha = (1 - LEVEL) / 2
    lo, hi = np.quantile(np.stack(draws), [alpha, 1 - alpha], axis=0)
    return lo, hi


def rms_ci(z):
    """RMS of normalised errors `z` `(n, ...)` (error / bound) with its 95 % χ² interval:
    for `n` independent zero-mean Gaussian errors of standard deviation `s`,
    `n · RMS² / s² ~ χ²(n)`, so `s / bound` lies in `RMS · √(n / χ²_{n, 1−α/2 … α/2})`.

    **Returns:** `(rms, lo, hi)`, each of shape `z.shape[1:]`.
    """
    from scipy.stats import chi2

    z = np.asarray(z)
    n = z.shape[0]
    rms = np.sqrt(np.mean(z**2, axis=0))
    alpha = (1 - LEVEL) / 2
    lo = rms * np.sqrt(n / chi2.ppf(1 - alpha, n))
    hi = rms * np.sqrt(n / chi2.ppf(alpha, n))
    return rms, lo, hi


def selection_text(n, total, statuses=RETURNED):
    """ "n of N trials (OK, UNDETERMINED, POOR_FIT)": which trials a statistic counts."""
    import jaxcal

    names = ", ".join(jaxcal.Status(s).name for s in statuses)
    return f"{n} of {total} trials ({names})"


def summarise(K_est, status, bound=None, groups=None, statuses=RETURNED, K_true=K_PAPER):
    """Statistics of a batch of estimates against the truth, over the trials whose status is in
    `statuses`.

    **Arguments:**

    - `K_est`: `(n, 3, 3)` estimates; `status`: `(n,)` statuses.
    - `bound`: `(n, 5)` 1σ Cramér–Rao bound of each trial's scene (pixels), or None.
    - `groups`: `(n,)` scene index of each trial (for the cluster bootstrap), or None.
    - `K_true`: `(3, 3)` truth.

    **Returns:** a dict: `n`, `N`, `selection` (text); per parameter `(5,)`: `mean` and its
    interval `mean_lo`, `mean_hi`; `bias` = 100 (mean − truth) / |truth| (signed %, the paper's
    Table 1 metric without the sign) with `bias_lo`, `bias_hi`; `std`; `mae` (pixels), `rmse`
    (pixels); with `bound`: `ratio` = RMS of error / bound (RMSE over the Cramér–Rao bound,
    per-trial normalised) with its χ² interval `ratio_lo`, `ratio_hi`, and `mae_ratio` =
    mean |error| / (√(2/π) bound) (1 for a Gaussian estimator at the bound).
    """
    ok = np.isin(np.asarray(status), statuses)
    true = k_values(K_true)
    est = k_values(K_est)[ok]
    n, total = int(ok.sum()), int(ok.size)
    out = dict(n=n, N=total, selection=selection_text(n, total, statuses))
    if n < 2:
        nan = np.full(5, np.nan)
        keys = ("mean", "mean_lo", "mean_hi", "bias", "bias_lo", "bias_hi", "std", "mae", "rmse")
        out.update({k: nan for k in keys})
        if bound is not None:
            out.update(ratio=nan, ratio_lo=nan, ratio_hi=nan, mae_ratio=nan)
        return out
    g = None if groups is None else np.asarray(groups)[ok]
    err = est - true
    lo, hi = bootstrap_ci(est, groups=g)
    out.update(
        mean=est.mean(0),
        mean_lo=lo,
        mean_hi=hi,
        bias=100 * (est.mean(0) - true) / np.abs(true),
        bias_lo=100 * (lo - true) / np.abs(true),
        bias_hi=100 * (hi - true) / np.abs(true),
        std=est.std(0),
        mae=np.abs(err).mean(0),
        rmse=np.sqrt((err**2).mean(0)),
    )
    if bound is not None:
        z = err / np.asarray(bound)[ok]
        out["ratio"], out["ratio_lo"], out["ratio_hi"] = rms_ci(z)
        out["mae_ratio"] = np.abs(z).mean(0) / np.sqrt(2 / np.pi)
    return out


# --- printing ---------------------------------------------------------------------------------


def print_table(title, rows, columns=NAMES, width=22, label=16):
    """Print `title`, a header of `columns` and `rows` `{label: [cell text, ...]}`."""
    print(title)
    print(f"{'':{label}s}" + "".join(f"{c:>{width}s}" for c in columns))
    for name, cells in rows.items():
        print(f"{name:{label}s}" + "".join(f"{c:>{width}s}" for c in cells))
    print()


def interval(value, lo, hi, digits=2):
    """`value [lo, hi]` as text."""
    return f"{value:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def print_intervals(title, stats, key, width=24):
    """Print `title` and, per estimator of `stats` (`summarise`'s output by name), the values
    `key` with their intervals `key_lo`, `key_hi`."""
    rows = {
        m: [
            interval(v, lo, hi)
            for v, lo, hi in zip(s[key], s[f"{key}_lo"], s[f"{key}_hi"], strict=True)
        ]
        for m, s in stats.items()
    }
    print_table(title, rows, width=width)


def sweep_point(results, bound, groups):
    """One point of a sweep: `summarise` of every estimator's `(K, status)` in `results` against
    the per-trial bound `bound[groups]` (trials grouped by scene `groups`), the scenes' RMS
    bound, the scenes' bounds and the raw results."""
    b = bound[groups]
    return {
        "stats": {m: summarise(K, st, b, groups) for m, (K, st) in results.items()},
        "rms_bound": np.sqrt(np.mean(bound**2, axis=0)),
        "scene_bound": bound,
        "raw": results,
    }


def conclusions(lines):
    """Print the notebook's conclusions, one numbered line each (the numbers filled in)."""
    print("Conclusions")
    for i, line in enumerate(lines, 1):
        print(f"{i}. {line}")


def against_one(lo, hi):
    """How an interval `[lo, hi]` of RMSE / CRLB lies against 1, in words."""
    if lo > 1:
        return "above the bound"
    if hi < 1:
        return "below the bound"
    return "at the bound (1 inside the interval)"


def rms_range(n):
    """The central 95 % range of the RMS of `n` independent standard normal errors (where the
    RMSE / CRLB of an estimator exactly at the bound falls, from `n` trials)."""
    from scipy.stats import chi2

    alpha = (1 - LEVEL) / 2
    return float(np.sqrt(chi2.ppf(alpha, n) / n)), float(np.sqrt(chi2.ppf(1 - alpha, n) / n))


def log_axis(ax, ticks, axis="x"):
    """A logarithmic axis labelled at `ticks` only, in plain numbers (no crowded minor labels)."""
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator, ScalarFormatter

    target = ax.xaxis if axis == "x" else ax.yaxis
    (ax.set_xscale if axis == "x" else ax.set_yscale)("log")
    target.set_major_locator(FixedLocator(ticks))
    target.set_major_formatter(ScalarFormatter())
    target.set_minor_locator(NullLocator())
    target.set_minor_formatter(NullFormatter())
