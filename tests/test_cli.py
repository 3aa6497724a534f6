"""The command line: `calibrate` and `locate` on rendered photos, `demo`, errors, `--help`.

Commands run in-process through `main(argv)`; one test runs the installed entry point. The
photo sets share one shape (4 images × 3 spheres, contours padded to 512 points) with the demo,
so the refinement compiles once for the module.
"""

import contextlib
import io
import json
import re
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from jaxcal import Camera, save_camera
from jaxcal.cli import main
from jaxcal.synth.demo import render_set, sphere_layout, write_set

K = np.array([[700.0, 0.0, 318.0], [0.0, 690.0, 245.0], [0.0, 0.0, 1.0]])
SIZE = (640, 480)
SEED = 0  # a layout whose 12 sphere images are all detected well (not every one is)
PARAMETER = re.compile(r"^(fx|fy|skew|u0|v0)\s*=\s*(\S+)", re.M)


def run(argv):
    """`main(argv)` with standard output and error captured: `(status, out, err)`."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as exit_:  # argparse: --help and usage errors
            code = exit_.code
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def photos(tmp_path_factory):
    """Four rendered 640 × 480 photos of three unit spheres each, as PNG, and the truth."""
    directory = tmp_path_factory.mktemp("photos")
    centres = sphere_layout(K, 4, 3, SIZE, seed=SEED)
    images, conics = render_set(K, centres, SIZE, seed=SEED)
    return directory, write_set(directory, images), centres


@pytest.fixture(scope="module")
def calibrated(photos):
    directory, paths, _ = photos
    out, report = directory / "camera.yaml", directory / "report"
    result = run(["calibrate", *paths, "--max-spheres", "3", "--out", out, "--report", report])
    return result, out, report


def _parameters(text):
    return {name: float(value) for name, value in PARAMETER.findall(text)}


def test_calibrate_recovers_the_focal_length(calibrated):
    (code, out, err), _, _ = calibrated
    assert code == 0, err
    values = _parameters(out)
    assert abs(values["fx"] / K[0, 0] - 1) < 0.01, out
    assert abs(values["fy"] / K[1, 1] - 1) < 0.01, out
    assert abs(values["u0"] - K[0, 2]) < 10 and abs(values["v0"] - K[1, 2]) < 10, out
    assert "status OK" in out and "RMS contour residual" in out
    assert re.search(r"^fx\s*=\s*\S+ ± \S+ px", out, re.M), out  # with its 1-sigma
    assert "12 sphere images" in out
    assert "[4/4]" in err or "4/4" in err  # progress over the images, on standard error


def test_calibrate_yaml_reads_back_through_opencv(calibrated):
    (code, out, _), path, _ = calibrated
    assert code == 0
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        K_file = fs.getNode("camera_matrix").mat()
        size = (int(fs.getNode("image_width").real()), int(fs.getNode("image_height").real()))
        dist = fs.getNode("distortion_coefficients").mat().ravel()
    finally:
        fs.release()
    values = _parameters(out)  # printed to 4 decimals
    expected = np.array(
        [
            [values["fx"], values["skew"], values["u0"]],
            [0.0, values["fy"], values["v0"]],
            [0.0, 0.0, 1.0],
        ]
    )
    np.testing.assert_allclose(K_file, expected, atol=1e-4)
    assert size == SIZE
    np.testing.assert_array_equal(dist, np.zeros(5))


def test_calibrate_writes_the_report(calibrated):
    (code, _, _), _, report = calibrated
    assert code == 0
    summary = (report / "summary.txt").read_text()
    assert "Status: OK" in summary and "640 x 480" in summary
    assert len(list(report.glob("*view_*.png"))) == 4


def test_locate_json_matches_the_rendered_centres(photos, tmp_path):
    _, paths, centres = photos
    camera = save_camera(tmp_path / "true.json", Camera(K=K, image_size=SIZE))
    code, out, err = run(
        [
            "locate",
            *paths[:2],
            "--camera",
            camera,
            "--radius",
            "0.3",
            "--json",
            "--max-spheres",
            "3",
        ]
    )
    assert code == 0, err
    result = json.loads(out)  # standard output is nothing but the JSON
    assert [entry["image"] for entry in result] == [str(p) for p in paths[:2]]
    for entry, truth in zip(result, centres[:2], strict=True):
        found = np.array(entry["centres"])
        assert found.shape == (3, 3)
        # spheres are listed left to right: match the truth by image position
        truth = 0.3 * truth[np.argsort(truth[:, 0] / truth[:, 2])]
        error = np.linalg.norm(found - truth, axis=1) / np.linalg.norm(truth, axis=1)
        assert np.all(error < 0.01), (found, truth)


def test_locate_table(photos, tmp_path):
    _, paths, _ = photos
    camera = save_camera(tmp_path / "true.yaml", Camera(K=K, image_size=SIZE))
    code, out, _ = run(["locate", paths[0], "--camera", camera, "--radius", "1"])
    assert code == 0
    rows = [line.split() for line in out.splitlines() if line.startswith(str(paths[0]))]
    assert len(rows) >= 3 and all(float(row[4]) > 0 for row in rows)  # z > 0, in front


def _fails(argv, *needles):
    code, out, err = run(argv)
    assert code not in (0, None), (out, err)
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith("jaxcal")]
    assert lines, err
    for needle in needles:
        assert needle in lines[-1], lines[-1]
    return lines[-1]


def test_unreadable_image(tmp_path):
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"not a png")
    _fails(["calibrate", bad, "--out", tmp_path / "c.yaml"], "broken.png", "cannot read")
    _fails(["calibrate", tmp_path / "missing.png"], "missing.png", "no such")


def test_image_without_a_sphere(photos, tmp_path):
    _, paths, _ = photos
    (wall,), _ = render_set(K, [[80.0, 0.0, 6.0]], SIZE, seed=5)  # the sphere is out of view
    empty = write_set(tmp_path, [wall], prefix="wall")[0]
    _fails(["calibrate", paths[0], empty, "--out", tmp_path / "c.yaml"], "wall_0.png", "no sphere")


def test_too_few_spheres(photos, tmp_path):
    _, paths, _ = photos
    message = _fails(
        ["calibrate", *paths[:2], "--max-spheres", "1", "--out", tmp_path / "c.yaml"], "at least 3"
    )
    assert "only 2 sphere image(s)" in message


def test_images_of_different_sizes(photos, tmp_path):
    _, paths, _ = photos
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.resize(cv2.imread(str(paths[1])), (320, 240)))
    _fails(["calibrate", paths[0], small], "small.png", "320 x 240")


@pytest.mark.parametrize("value", ["abc", "320", "1,2,3", "nan,2"])
def test_bad_principal_point(photos, value):
    _, paths, _ = photos
    code, _, err = run(["calibrate", paths[0], "--principal-point", value])
    assert code == 2 and "--principal-point" in err and "U,V" in err


def test_locate_needs_a_readable_camera_file(photos, tmp_path):
    _, paths, _ = photos
    _fails(["locate", paths[0], "--camera", tmp_path / "none.yaml", "--radius", "1"], "none.yaml")


def test_demo_renders_calibrates_and_writes(tmp_path):
    code, out, err = run(["demo", "--out-dir", tmp_path])
    assert code == 0, err
    errors = {
        line.split()[0]: float(line.split()[3])
        for line in out.splitlines()
        if line.split()[:1] in (["fx"], ["fy"])
    }
    assert abs(errors["fx"]) < 0.01 * 620 and abs(errors["fy"]) < 0.01 * 612, out
    assert "1-sigma" in out and "status OK" in out
    assert (tmp_path / "camera.yaml").is_file()
    assert (tmp_path / "report" / "summary.txt").is_file()
    assert len(list((tmp_path / "images").glob("*.png"))) == 4


def test_demo_contours_prints_the_calibration_against_the_truth():
    code, out, _ = run(["demo", "--contours", "--views", "1", "--noise", "0"])
    assert code == 0
    for name in ("fx", "fy", "skew", "u0", "v0"):
        assert name in out
    # noise-free: every printed error is zero to the printed precision
    errors = [
        float(line.split()[3])
        for line in out.splitlines()
        if line.split()[:1] in (["fx"], ["fy"], ["skew"], ["u0"], ["v0"])
    ]
    assert errors and max(abs(e) for e in errors) < 1e-3
    assert "status OK" in out


@pytest.mark.parametrize("command", [[], ["calibrate"], ["locate"], ["demo"]])
def test_help_on_every_command(command):
    code, out, _ = run([*command, "--help"])
    assert code == 0 and "usage: jaxcal" in out
    if command in (["calibrate"], ["locate"]):
        assert "pixels" in out and "units" in out


def test_entry_point():
    """The installed `jaxcal` script: a user error exits 1 with one line, no traceback."""
    exe = shutil.which("jaxcal")
    command = [exe] if exe else [sys.executable, "-m", "jaxcal.cli"]
    done = subprocess.run(
        [*command, "calibrate", "no-such-image.png"], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 1
    assert done.stderr.strip().splitlines()[-1].startswith("jaxcal: error: no-such-image.png")
    assert "Traceback" not in done.stderr and done.stdout == ""


@pytest.fixture(scope="module")
def video(photos):
    """The four photos as frames of an MJPG video, with a frame without spheres (frame 2) and
    a repeat of frame 1 (frame 5): the photo set's shape, so nothing compiles again."""
    directory, paths, centres = photos
    frames = [cv2.imread(str(p)) for p in paths]
    (wall,), _ = render_set(K, [[80.0, 0.0, 6.0]], SIZE, seed=5)
    frames = [frames[0], frames[1], wall, frames[2], frames[3], frames[1]]
    path = directory / "spheres.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5.0, SIZE)
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 100)
    for frame in frames:
        writer.write(frame)
    writer.release()
    return path, centres


def test_calibrate_a_video(video, tmp_path):
    path, _ = video
    report = tmp_path / "report"
    code, out, err = run(
        ["calibrate", path, "--max-spheres", "3", "--out", tmp_path / "c.yaml", "--report", report]
        + ["--every", "1", "--frames", "0:6"]
    )
    assert code == 0, err
    values = _parameters(out)
    # JPEG frames: looser than the PNGs' 1 % (measured 1.4 %, two outlines left out).
    assert abs(values["fx"] / K[0, 0] - 1) < 0.03, out
    assert abs(values["fy"] / K[1, 1] - 1) < 0.03, out
    assert "4 image(s), " in out
    assert f"{path}: 1 frame(s) with no sphere skipped" in err
    assert f"{path}: 1 frame(s) identical to an earlier image left out" in err
    summary = (report / "summary.txt").read_text()
    for k in (0, 1, 3, 4):
        assert f"spheres.avi#{k}: used" in summary
    assert len(list(report.glob("*spheres.avi_*.png"))) == 4


def test_locate_video_frames(video, tmp_path):
    path, centres = video
    camera = save_camera(tmp_path / "true.json", Camera(K=K, image_size=SIZE))
    argv = ["locate", path, "--camera", camera, "--radius", "1", "--json", "--max-spheres", "3"]
    code, out, err = run([*argv, "--every", "2", "--frames", "1:6"])
    assert code == 0, err
    result = json.loads(out)
    # frames 1, 3, 5: photos 1, 2 and 1 again (locate keeps repeats)
    assert [entry["image"] for entry in result] == [f"{path}#{k}" for k in (1, 3, 5)]
    for entry, v in zip(result, (1, 2, 1), strict=True):
        truth = centres[v][np.argsort(centres[v][:, 0] / centres[v][:, 2])]
        error = np.linalg.norm(np.array(entry["centres"]) - truth, axis=1)
        assert np.all(error < 0.01 * np.linalg.norm(truth, axis=1)), entry


@pytest.mark.parametrize(
    "flags, needle",
    [(["--frames", "5:3"], "bad frame range"), (["--every", "0"], "at least 1")],
)
def test_bad_frame_options(photos, flags, needle):
    _, paths, _ = photos
    code, _, err = run(["calibrate", paths[0], *flags])
    assert code == 2 and needle in err and "Traceback" not in err


def test_video_that_cannot_be_opened(tmp_path):
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"not a video" * 20)
    _fails(["calibrate", broken, "--out", tmp_path / "c.yaml"], "broken.mp4")
