"""The calibration report: files written, summary values, drawn ellipses, left-out images."""

import re
import sys

import cv2
import equinox as eqx
import helpers
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

import jaxcal
from jaxcal import synth

NAMES = ["a.png", "b.jpg", "c d.png"]


@pytest.fixture(scope="module")
def setup():
    """A rig, its mask (one outline partly occluded) and its refined calibration."""
    rig = jax.jit(synth.random_rig, static_argnums=(1, 2, 3))(
        jax.random.PRNGKey(3), 3, 3, 100, noise_px=0.3
    )
    mask = np.array(rig.mask)
    mask[0, 0, :40] = False
    return rig, mask, jaxcal.calibrate(rig.points, mask, refine=True)


def _images(n=3):
    return [np.full((480, 640), 90, np.uint8) for _ in range(n)]


@pytest.fixture(scope="module")
def report(setup, tmp_path_factory):
    rig, mask, cal = setup
    directory = tmp_path_factory.mktemp("report")
    camera = jaxcal.Camera.from_calibration(cal, (640, 480))
    paths = jaxcal.write_report(
        directory,
        cal,
        images=_images(),
        image_names=NAMES,
        contours=(rig.points, mask),
        camera=camera,
    )
    return directory, paths, (directory / "summary.txt").read_text()


def test_files(report):
    directory, paths, _ = report
    expected = ["summary.txt", "000_a.png", "001_b.png", "002_c_d.png", "residuals.png"]
    assert [p.name for p in paths] == expected
    for name in expected[1:]:
        image = cv2.imread(str(directory / name))
        assert image is not None, name
    assert cv2.imread(str(directory / "000_a.png")).shape == (480, 640, 3)
    assert cv2.imread(str(directory / "residuals.png")).shape[1] > 600


def _parameter(summary, name):
    match = re.search(rf"^  {name}\s+=\s+(\S+) ± (\S+)", summary, re.MULTILINE)
    assert match, name
    return float(match.group(1)), float(match.group(2))


def test_summary_parameters(report, setup):
    _, _, summary = report
    _, _, cal = setup
    K = np.asarray(cal.K)
    for name, (i, j) in {
        "fx": (0, 0),
        "fy": (1, 1),
        "skew": (0, 1),
        "u0": (0, 2),
        "v0": (1, 2),
    }.items():
        value, sigma = _parameter(summary, name)
        assert value == pytest.approx(K[i, j], abs=1e-4), name
        assert sigma == pytest.approx(float(cal.std[name]), abs=1e-4), name
    assert re.search(r"^  k1\s+=\s+0 \(not estimated\)", summary, re.MULTILINE)
    assert "Status: OK" in summary
    rms = float(re.search(r"RMS contour residual: (\S+) px", summary).group(1))
    assert rms == pytest.approx(float(cal.rms_px), abs=1e-4)
    assert "Image size: 640 x 480 px" in summary
    assert "Images: 3 of 3 used; sphere images: 9 of 9 used" in summary
    assert "Residual plot: residuals.png" in summary


def test_summary_fit_residuals(report):
    """Each sphere image's ellipse-fit RMS is near the 0.3 px noise of the rig, and the
    occluded outline counts its 60 valid points."""
    _, _, summary = report
    rows = re.findall(r"sphere (\d): OK, (\d+) points, ellipse-fit rms (\S+) px", summary)
    assert len(rows) == 9
    assert [int(n) for _, n, _ in rows] == [60] + [100] * 8
    rms = np.array([float(r) for _, _, r in rows])
    assert np.all((rms > 0.2) & (rms < 0.4)), rms


def test_drawn_ellipses_on_true_conics(setup, tmp_path):
    """Without contours only the fitted ellipses are drawn: every drawn pixel lies on the true
    outline (the true contour circles projected by cv2.projectPoints), and all of it is drawn."""
    rig, mask, cal = setup
    black = [np.zeros((480, 640, 3), np.uint8)]
    single = eqx.tree_at(
        lambda c: (c.conics, c.sphere_status), cal, (cal.conics[:1], cal.sphere_status[:1])
    )
    jaxcal.write_report(tmp_path, single, images=black)
    image = cv2.imread(str(tmp_path / "image_000.png"))
    drawn = (image[..., 1] > 100) & (image[..., 2] > 100) & (image[..., 0] < 60)  # yellow
    ys, xs = np.nonzero(drawn)
    pixels = np.stack([xs, ys], axis=-1).astype(np.float64)
    K, centres = np.asarray(rig.K), np.asarray(rig.centres)
    truth = np.concatenate(
        [helpers.project_cv(helpers.contour_circle(centres[0, s], 1.0, 2000), K) for s in range(3)]
    )
    distance = cKDTree(truth).query(pixels)[0]
    text = distance > 3  # the sphere numbers
    assert np.mean(text) < 0.2
    assert np.median(distance[~text]) < 0.6 and np.percentile(distance[~text], 95) < 1.2
    nearest = np.round(truth).astype(int)
    assert np.mean(drawn[nearest[:, 1], nearest[:, 0]]) > 0.9


def test_left_out_images(setup, tmp_path):
    rig, mask, cal = setup
    status = np.array(cal.sphere_status)
    status[2] = [jaxcal.Status.ABSENT, jaxcal.Status.NOT_AN_ELLIPSE, jaxcal.Status.ABSENT]
    left = eqx.tree_at(lambda c: c.sphere_status, cal, jnp.asarray(status))
    jaxcal.write_report(
        tmp_path, left, images=_images(), image_names=NAMES, contours=(rig.points, mask)
    )
    summary = (tmp_path / "summary.txt").read_text()
    assert "Images: 2 of 3 used; sphere images: 6 of 7 used" in summary
    assert "[2] c d.png: LEFT OUT" in summary and "sphere 1: NOT_AN_ELLIPSE" in summary
    image = cv2.imread(str(tmp_path / "002_c_d.png")).astype(int)
    red = (image[..., 2] > 200) & (image[..., 1] < 60) & (image[..., 0] < 60)
    yellow = (image[..., 2] > 200) & (image[..., 1] > 200) & (image[..., 0] < 60)
    assert red.sum() > 100 and yellow.sum() == 0
    first = cv2.imread(str(tmp_path / "000_a.png")).astype(int)
    assert ((first[..., 2] > 200) & (first[..., 1] > 200) & (first[..., 0] < 60)).sum() > 100


def test_without_matplotlib(setup, tmp_path, monkeypatch):
    rig, mask, cal = setup
    for name in ("matplotlib", "matplotlib.figure", "matplotlib.backends.backend_agg"):
        monkeypatch.setitem(sys.modules, name, None)
    paths = jaxcal.write_report(tmp_path, cal, contours=rig.points)
    assert [p.name for p in paths] == ["summary.txt"]
    summary = paths[0].read_text()
    assert "Residual plot: skipped (matplotlib is not installed" in summary
    assert "sphere 0: OK, 100 points" in summary  # points alone: every point valid


def test_minimal_and_errors(setup, tmp_path):
    rig, mask, cal = setup
    paths = jaxcal.write_report(tmp_path, cal)
    assert [p.name for p in paths] == ["summary.txt"]
    assert "Residual plot: skipped (no contours given)" in paths[0].read_text()
    with pytest.raises(ValueError, match="images: expected 3"):
        jaxcal.write_report(tmp_path, cal, images=_images(2))
    with pytest.raises(ValueError, match="image_names: expected 3"):
        jaxcal.write_report(tmp_path, cal, image_names=["a"])
    with pytest.raises(ValueError, match=r"points must have shape \(3, 3, N, 2\)"):
        jaxcal.write_report(tmp_path, cal, contours=rig.points[:2])
    with pytest.raises(ValueError, match="mask must have shape"):
        jaxcal.write_report(tmp_path, cal, contours=(rig.points, mask[..., :5]))


def test_left_out_outlines_say_why(setup, tmp_path, monkeypatch):
    """Outlines left out are drawn red and labelled with the reason (a status of the
    calibration, or the caller's reason for one it masked out), in the images and the summary;
    an outline masked out without a reason is not called ABSENT."""
    rig, mask, cal = setup
    status = np.array(cal.sphere_status)
    status[1, 2] = jaxcal.Status.DUPLICATE
    status[2, 0] = jaxcal.Status.ABSENT  # left out by the caller, with a reason
    status[2, 1] = jaxcal.Status.ABSENT  # left out by the caller, no reason given
    left = eqx.tree_at(lambda c: c.sphere_status, cal, jnp.asarray(status))
    texts = []
    put_text = cv2.putText

    def recording(image, text, *args, **kwargs):
        texts.append(text)
        return put_text(image, text, *args, **kwargs)

    monkeypatch.setattr(cv2, "putText", recording)
    jaxcal.write_report(
        tmp_path,
        left,
        images=_images(),
        image_names=NAMES,
        contours=(rig.points, mask),
        left_out={(2, 0): "POOR_FIT (excess 72)"},
    )
    summary = (tmp_path / "summary.txt").read_text()
    assert "sphere 2: DUPLICATE, left out: the same outline as an earlier sphere image" in summary
    assert "sphere 0: LEFT OUT: POOR_FIT (excess 72)" in summary
    assert "sphere 1: LEFT OUT (masked out before the calibration)" in summary
    assert "ABSENT" not in summary
    counts = "sphere images: 6 of 7 used; outlines left out: 1 DUPLICATE, 1 POOR_FIT, 1 masked"
    assert counts in summary
    assert "2 left out: DUPLICATE" in texts and "0 left out: POOR_FIT (excess 72)" in texts
    assert "1 left out" in texts and not any("ABSENT" in t for t in texts)
    image = cv2.imread(str(tmp_path / "001_b.png")).astype(int)
    xy = np.round(np.asarray(rig.points)[1, 2]).astype(int)
    on = image[xy[:, 1], xy[:, 0]]
    red = (on[:, 2] > 200) & (on[:, 1] < 60) & (on[:, 0] < 60)
    assert np.mean(red) > 0.8  # the duplicate's points, in red
