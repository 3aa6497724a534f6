"""The σ of a calibration from photos covers its error (benchmarks/photo_sigma.py, fast).

Rendered photo sets of `jaxcal demo` (4 photos of 3 spheres, 640 × 480, known K), detected with
`detect_spheres` and calibrated by `calibrate_images`. The outlines of shaded, anti-aliased
spheres on a textured wall carry errors shared by the points of one outline, which σ̂² (JᵀJ)⁻¹
alone does not include (measured: errors up to 4 σ on these sets); the reported σ must cover
them.
"""

import numpy as np
import pytest

from jaxcal import calibrate_images
from jaxcal.synth import DEMO_K, render_set, sphere_layout, write_set

SEEDS = (0, 12, 24)
SIZE = (640, 480)
ENTRY = {"fx": (0, 0), "fy": (1, 1), "u0": (0, 2), "v0": (1, 2)}


@pytest.fixture(scope="module")
def z_scores(tmp_path_factory):
    """`(sets, 4)` errors of fx, fy, u0, v0 over their reported σ."""
    rows = []
    for seed in SEEDS:
        centres = sphere_layout(DEMO_K, 4, 3, SIZE, seed=seed)
        images, _ = render_set(DEMO_K, centres, SIZE, seed=seed, supersample=4)
        paths = write_set(tmp_path_factory.mktemp(f"set{seed}"), images)
        cal = calibrate_images(paths, detect_options={"max_spheres": 3}).calibration
        K = np.asarray(cal.K)
        rows.append([(K[ENTRY[p]] - DEMO_K[ENTRY[p]]) / float(cal.std[p]) for p in ENTRY])
    return np.array(rows)


def test_photo_sigma_covers_the_error(z_scores):
    """RMS of error / σ at most 1.5 and every error within 3 σ."""
    rms = float(np.sqrt(np.mean(z_scores**2)))
    assert rms <= 1.5, (rms, z_scores.round(2).tolist())
    assert np.all(np.abs(z_scores) < 3.0), z_scores.round(2).tolist()
