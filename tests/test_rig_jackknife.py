"""The jackknife σ of a rig (`jaxcal._rig_jackknife`): the pose chart's inverse, the widening,
and coverage by Monte Carlo on rigs whose outlines carry a shared error per image.

Oracles: `rotation_from_vector` for the chart; the rigs' exact truth for the coverage (RMS of
error / σ near 1 where σ̂² (JᵀJ)⁻¹ alone is far above it).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal import Status, calibrate_cameras
from jaxcal._rig_jackknife import _rotation_vector, rig_jackknife_std, widen_rig
from jaxcal.geometry.pose import rotation_from_vector
from jaxcal.synth.camera_rigs import random_camera_rig

N_CAMERAS, N_INSTANTS, N_SPHERES, N_POINTS = 3, 8, 2, 48
POINT_NOISE, OUTLINE_ERROR = 0.3, 0.1
"""Pixels: independent noise per point, and the σ of each outline's shared offset."""
RETURNED = (Status.OK, Status.UNDETERMINED, Status.POOR_FIT)


def test_rotation_vector_inverts_the_chart():
    omega = np.random.default_rng(0).normal(scale=0.3, size=(20, 3))
    for w in omega:
        R = np.asarray(rotation_from_vector(jnp.asarray(w)))
        np.testing.assert_allclose(_rotation_vector(R), w, rtol=1e-12, atol=1e-14)


@functools.cache
def _rigs(n_rigs):
    """Rigs whose every outline is dilated and shifted by a random offset of its own (σ
    `OUTLINE_ERROR` px per mode) on top of the point noise."""
    make = jax.jit(
        jax.vmap(
            lambda k: random_camera_rig(
                k, N_CAMERAS, N_INSTANTS, N_SPHERES, N_POINTS, noise_px=POINT_NOISE
            )
        )
    )
    rigs = make(jax.random.split(jax.random.PRNGKey(5), n_rigs))
    points = np.asarray(rigs.points)
    rng = np.random.default_rng(5)
    centroid = points.mean(axis=-2, keepdims=True)
    normal = points - centroid
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    dilation = rng.normal(scale=OUTLINE_ERROR, size=points.shape[:-2] + (1, 1))
    shift = rng.normal(scale=OUTLINE_ERROR, size=points.shape[:-2] + (1, 2))
    points = points + dilation * normal + shift
    return rigs, points, np.asarray(rigs.mask)


def _calibrated(rig, points, mask, radii):
    cal = calibrate_cameras(points, mask, radii=radii)
    spread = rig_jackknife_std(cal, mask, lambda m: calibrate_cameras(points, m, radii=radii))
    return cal, spread


def test_widen_keeps_correlations_and_never_narrows():
    rigs, points, mask = _rigs(1)
    radii = np.asarray(rigs.radii[0])
    cal, spread = _calibrated(rigs, points[0], mask[0], radii)
    assert spread is not None and spread.shape == (N_CAMERAS, len(cal.parameter_names))
    wide = widen_rig(cal, spread)
    names = cal.parameter_names
    for c in range(N_CAMERAS):
        before = np.array([float(cal.std[n][c]) for n in names])
        after = np.array([float(wide.std[n][c]) for n in names])
        assert np.all(after >= before)
        np.testing.assert_allclose(after, np.maximum(before, np.where(before > 0, spread[c], 0)))
        np.testing.assert_allclose(np.sqrt(np.diag(np.asarray(wide.cov[c]))), after, rtol=1e-9)
        corr = lambda cov: cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)) + 1e-300)  # noqa: E731
        free = before > 0
        np.testing.assert_allclose(
            corr(np.asarray(wide.cov[c]))[np.ix_(free, free)],
            corr(np.asarray(cal.cov[c]))[np.ix_(free, free)],
            atol=1e-9,
        )
    # Camera 0 is the world frame: its pose σ stays zero.
    for n in ("rx", "ry", "rz", "tx", "ty", "tz"):
        assert float(wide.std[n][0]) == 0.0


@pytest.mark.parametrize("n_rigs", [16])
def test_jackknife_covers_shared_outline_errors(n_rigs):
    """Outlines with a shared offset (0.1 px per mode; the point noise 0.3 px): σ̂² (JᵀJ)⁻¹
    reports far too small a σ; widened by the jackknife over the instants, the errors / σ of
    the intrinsics are near 1."""
    rigs, points, mask = _rigs(n_rigs)
    z_model, z_wide = [], []
    for b in range(n_rigs):
        radii = np.asarray(rigs.radii[b])
        cal, spread = _calibrated(rigs, points[b], mask[b], radii)
        ok = np.isin(np.asarray(cal.status), RETURNED)
        wide = widen_rig(cal, spread)
        K, K_true = np.asarray(cal.K), np.asarray(rigs.K[b])
        for name, index in (("fx", (0, 0)), ("fy", (1, 1)), ("u0", (0, 2)), ("v0", (1, 2))):
            error = (K - K_true)[(slice(None), *index)][ok]
            z_model.append(error / np.asarray(cal.std[name])[ok])
            z_wide.append(error / np.asarray(wide.std[name])[ok])
    z_model, z_wide = np.concatenate(z_model), np.concatenate(z_wide)
    assert z_model.size >= 0.9 * 4 * N_CAMERAS * n_rigs
    rms_model, rms_wide = np.sqrt(np.mean(z_model**2)), np.sqrt(np.mean(z_wide**2))
    assert rms_model > 1.8, rms_model
    assert 0.6 < rms_wide < 1.3, (rms_model, rms_wide)
