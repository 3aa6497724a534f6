"""Duplicated input: the same outline or photo given twice is found, warned about and used
once (`Status.DUPLICATE`), and the result is that without the repeat."""

import inspect
import warnings

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal import baselines, synth
from jaxcal._prepare import prepare_sphere_images
from jaxcal._status import SPHERE_FAULTS
from jaxcal.synth.camera_rigs import random_camera_rig

DUP = jaxcal.Status.DUPLICATE


@pytest.fixture(scope="module")
def rig():
    rig = jax.jit(synth.random_rig, static_argnums=(1, 2, 3))(
        jax.random.PRNGKey(4), 3, 3, 100, noise_px=0.3
    )
    return np.asarray(rig.points), np.asarray(rig.mask), np.asarray(rig.K)


def _calibrate(points, mask, **options):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cal = jaxcal.calibrate(points, mask, **options)
    return cal, [str(w.message) for w in caught]


def test_status_is_documented_and_no_fault():
    assert int(DUP) == 11 and DUP.name == "DUPLICATE"
    assert DUP not in SPHERE_FAULTS
    source = inspect.getsource(jaxcal._status)
    documented = source.split("DUPLICATE = 11", 1)[1].split('"""')[1]
    assert "left out" in documented and "Not a fault" in documented


def test_repeated_view_is_used_once(rig):
    """The same photo's outlines twice: σ is that of the photo once (not √2 too small), and K
    the same to rounding."""
    points, mask, _ = rig
    twice = np.concatenate([points, points[1:2]]), np.concatenate([mask, mask[1:2]])
    once, said = _calibrate(points, mask, refine=True)
    assert not said
    cal, said = _calibrate(*twice, refine=True)
    status = np.asarray(cal.sphere_status)
    assert np.all(status[:3] == jaxcal.Status.OK) and np.all(status[3] == DUP)
    assert cal.status == once.status == jaxcal.Status.OK
    (message,) = [m for m in said if m.startswith("DUPLICATE")]
    for s in range(3):
        assert f"sphere image {s} of view 3" in message
    np.testing.assert_allclose(cal.K, once.K, rtol=1e-9, atol=1e-9)
    for name in once.std:
        np.testing.assert_allclose(cal.std[name], once.std[name], rtol=1e-7)
    np.testing.assert_allclose(cal.rms_px, once.rms_px, rtol=1e-9)
    np.testing.assert_allclose(cal.centres[:3], once.centres, rtol=1e-9, atol=1e-9)
    assert np.all(np.asarray(cal.centres[3]) == 0) and np.all(np.asarray(cal.fit_excess[3]) == 0)


def test_duplicate_in_batch(rig):
    """An exact copy of a sphere image in the same view, in a batch: DUPLICATE in
    `sphere_status`, the rig OK, and K that of the rig without the copy."""
    points, mask, K_true = rig
    copy = points.copy()
    copy[1, 2] = copy[1, 0]
    without = mask.copy()
    without[1, 2] = False
    batch = jaxcal.calibrate_batch(np.stack([copy, copy, points]), np.stack([mask, without, mask]))
    status = np.asarray(batch.sphere_status)
    assert status[0, 1, 2] == DUP and np.sum(status[0] == DUP) == 1
    assert status[1, 1, 2] == jaxcal.Status.ABSENT and not np.any(status[1:] == DUP)
    assert list(np.asarray(batch.status)) == [0, 0, 0]
    np.testing.assert_allclose(batch.K[0], batch.K[1], rtol=1e-9, atol=1e-9)
    assert abs(float(batch.K[0, 0, 0]) / K_true[0, 0] - 1) < 0.01


def test_near_duplicates(rig):
    """Reordered points, other padding and a relative change of 1e-9 are still the same
    outline; a shift by 0.05 px (1e-3 of the radius), or an independent noisy contour of the same
    sphere, are not."""
    points, mask, _ = rig
    n = points.shape[2]
    grown = np.zeros((3, 3, n + 20, 2))
    grown[:, :, :n] = points
    grown_mask = np.zeros(grown.shape[:3], bool)
    grown_mask[:, :, :n] = mask
    variants = {
        "reordered": (points[0, 0][::-1], mask[0, 0][::-1], True),
        "nudged": (points[0, 0] * (1 + 1e-9), mask[0, 0], True),
        "moved": (points[0, 0] + 0.05, mask[0, 0], False),
    }
    for name, (p, m, same) in variants.items():
        pts, msk = grown.copy(), grown_mask.copy()
        pts[2, 1, :n], msk[2, 1, :n] = p, m
        status = np.asarray(prepare_sphere_images(jnp.asarray(pts), jnp.asarray(msk)).status)
        assert (status[2, 1] == DUP) == same, name
        assert np.sum(status == DUP) == int(same), name
    noisy = points.copy()
    rng = np.random.default_rng(0)
    noisy[2, 1] = points[0, 0] + rng.normal(0, 0.3, points[0, 0].shape)
    status = np.asarray(prepare_sphere_images(jnp.asarray(noisy), jnp.asarray(mask)).status)
    assert not np.any(status == DUP)


def test_float32_jit_vmap(rig):
    points, mask, _ = rig
    copy = points.astype(np.float32)
    copy[2, 0] = copy[0, 1]
    prepare = jax.jit(jax.vmap(lambda p, m: prepare_sphere_images(p, m).status))
    status = np.asarray(
        prepare(jnp.stack([copy, points.astype(np.float32)]), jnp.stack([mask] * 2))
    )
    assert status[0, 2, 0] == DUP and np.sum(status == DUP) == 1


def test_left_out_images_are_not_faults(rig):
    """DUPLICATE neither fails a rig nor counts as usable: the baselines and the eager error
    for too few sphere images see the images that remain."""
    points, mask, _ = rig
    copy = points.copy()
    copy[1, 2] = copy[1, 0]
    cal = baselines.calibrate(copy, mask)
    assert cal.status == jaxcal.Status.OK and np.asarray(cal.sphere_status)[1, 2] == DUP
    # Three copies of one outline are one sphere image: too few.
    same = np.repeat(points[:1, :1], 3, axis=1)
    with pytest.raises(ValueError, match="TOO_FEW_SPHERES: only 1 usable sphere image"):
        _calibrate(same, mask[:1])


def test_calibrate_cameras_with_a_repeated_instant():
    """Several cameras: an instant given twice is left out in every camera, and the joint
    result is that without it."""
    rig = jax.jit(lambda k: random_camera_rig(k, 3, 6, 1, 64, noise_px=0.2))(jax.random.PRNGKey(1))
    points, mask = np.asarray(rig.points), np.asarray(rig.mask)
    twice = np.concatenate([points, points[:, 2:3]], 1), np.concatenate([mask, mask[:, 2:3]], 1)
    radii = np.full(1, 0.05)
    options = dict(radii=radii, refine=False)
    once = jaxcal.calibrate_cameras(points, mask, **options)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cal = jaxcal.calibrate_cameras(*twice, **options)
    status = np.asarray(cal.single.sphere_status)
    assert np.all(status[:, 6] == DUP) and not np.any(status[:, :6] == DUP)
    assert list(np.asarray(cal.status)) == list(np.asarray(once.status))
    np.testing.assert_allclose(cal.K, once.K, rtol=1e-8, atol=1e-8)


def test_same_photo_twice(tmp_path):
    """The same photo given twice (two paths, same pixels) is warned about and used once: the
    calibration is that of the photos once."""
    size = (640, 480)
    centres = synth.sphere_layout(synth.DEMO_K, 3, 3, size, seed=2)
    images, _ = synth.render_set(synth.DEMO_K, centres, size, seed=2, supersample=2)
    paths = synth.write_set(tmp_path, images)
    copy = tmp_path / "copy_of_view_1.png"
    copy.write_bytes(paths[1].read_bytes())
    options = dict(refine=True, detect_options={"max_spheres": 3})
    once = jaxcal.calibrate_images(paths, **options)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        twice = jaxcal.calibrate_images([*paths, copy], **options)
    said = [str(w.message) for w in caught]
    assert any(f"{copy} is the same image as {paths[1]}: used once" in m for m in said), said
    assert twice.names == [str(p) for p in paths]
    np.testing.assert_allclose(twice.calibration.K, once.calibration.K, rtol=1e-12)
    for name in once.calibration.std:
        np.testing.assert_allclose(twice.calibration.std[name], once.calibration.std[name])
    # Decoded pixels equal under another file format are the same image too.
    again = tmp_path / "again.bmp"
    cv2.imwrite(str(again), cv2.imread(str(paths[0])))
    found = jaxcal.photos.detect_frames([paths[0], again], drop_duplicates=False)
    assert found.duplicates == [(str(again), str(paths[0]))] and len(found.names) == 2
