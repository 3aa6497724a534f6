"""`jaxcal calibrate-rig`: synchronised photos of a rig of cameras to a calibrated rig.

Rendered photos (320 x 240) of 2 balls at 8 instants seen by 4 cameras of
`synth.random_camera_rig`: cameras cam0..cam2 see the balls at every instant but cam1 at
instant 3 (an empty frame), cam3 at instant 0 only (too few balls shared with cam0 for a pose).
Detections come left to right, so the balls' order differs between cameras and the command
must identify them.
"""

import contextlib
import io
import json
import tempfile
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxcal import synth
from jaxcal._rig_images import _identify
from jaxcal.cli.main import main
from jaxcal.geometry import rotation_error
from jaxcal.photos.rig_file import RigCamera, load_rig, project
from jaxcal.synth.render import render

RADIUS = 0.1
SIZE = (320, 240)
N_INSTANTS = 8
BLANK = {1: {3}, 3: set(range(1, N_INSTANTS))}
"""Per camera the instants at which it sees no ball."""


def _write(path, image):
    import cv2

    cv2.imwrite(str(path), image[..., ::-1])


@pytest.fixture(scope="module")
def scene():
    # Not under pytest's basetemp: a concurrent pytest session may prune it mid-run.
    with tempfile.TemporaryDirectory(prefix="jaxcal-rig-test-") as folder:
        yield _scene(Path(folder))


def _scene(root):
    make = jax.jit(synth.random_camera_rig, static_argnums=(1, 2, 3, 4))
    truth = make(
        jax.random.PRNGKey(3), 4, N_INSTANTS, 2, 16,
        radius=RADIUS, workspace=0.5, image_size=tuple(float(s) for s in SIZE),
    )  # fmt: skip
    assert bool(truth.ok)
    cams = np.asarray(truth.centres_camera)
    K = np.asarray(truth.K)
    folders = []
    for c in range(cams.shape[0]):
        folder = root / f"cam{c}"
        folder.mkdir()
        folders.append(folder)
        for v in range(N_INSTANTS):
            # A ball far outside the view: the wall only.
            centres = np.array([[40.0, 0.0, 8.0]]) if v in BLANK.get(c, ()) else cams[c, v]
            image, _ = render(
                K[c], centres, RADIUS, SIZE, seed=10 * c + v, supersample=4, shadows=False
            )
            _write(folder / f"frame{v:03d}.png", image)
    return truth, root, folders


@pytest.fixture(scope="module")
def calibrated(scene):
    truth, root, folders = scene
    out = root / "rig.json"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(
            ["calibrate-rig", *map(str, folders), "--radius", str(RADIUS), "--out", str(out),
             "--report", str(root / "report"), "--min-radius", "8", "--max-spheres", "2"]
        )  # fmt: skip
    return truth, root, out, code, stdout.getvalue(), stderr.getvalue()


def test_calibrate_rig_recovers_the_rig(calibrated):
    truth, _, out, code, stdout, stderr = calibrated
    assert code == 0, stderr
    data = json.loads(out.read_text())
    names = [c["name"] for c in data["cameras"]]
    assert names == ["cam0", "cam1", "cam2"]
    K_true, R_true = np.asarray(truth.K), np.asarray(truth.R)
    for c, camera in enumerate(data["cameras"]):
        assert camera["size"] == list(SIZE)
        K = np.array(camera["K"])
        # 320 x 240 px and 8 instants keep this test short. A few outlines follow the shaded
        # side's low contrast instead of the edge (4-7 px off, not ellipses): left out, the
        # focal lengths measured within 0.6 % (with them kept 1-20 %).
        assert abs(K[0, 0] / K_true[c, 0, 0] - 1) < 0.01
        assert float(rotation_error(np.array(camera["R"]), R_true[c])) < 0.5
        assert len(camera["dist"]) == 5
    assert np.allclose(data["cameras"][0]["R"], np.eye(3))
    assert np.allclose(data["cameras"][0]["t"], 0)
    for name in names:
        assert f"camera {name}" in stdout
    assert "status OK" in stdout and "deg" in stdout


def test_camera_without_enough_shared_balls_is_reported(calibrated):
    *_, code, stdout, stderr = calibrated
    assert code == 0
    assert "camera cam3 left out" in stderr
    assert "camera cam3 left out" in stdout


def test_empty_frame_is_handled(calibrated):
    """cam1 saw no ball at instant 3: the instant is still used by the others."""
    truth, root, out, *_ = calibrated
    summary = (root / "report" / "summary.txt").read_text()
    assert "instants used (frame indices): 0, 1, 2, 3, 4, 5, 6, 7" in summary
    assert "detections cam1: 8 frame(s); 0 ball(s) in 1" in summary
    for name in ("rig.png", "residuals.png", "contours.npz"):
        assert (root / "report" / name).stat().st_size > 0
    assert len(list((root / "report" / "frames").glob("cam1_*.png"))) >= 2


def test_toml_loads_in_aniposelib_and_projects_alike(calibrated, tmp_path):
    cameras = pytest.importorskip("aniposelib.cameras")
    from jaxcal.photos.rig_file import save_rig

    _, _, out, *_ = calibrated
    rig = load_rig(out)
    path = save_rig(tmp_path / "rig.toml", rig)
    group = cameras.CameraGroup.load(str(path))
    assert [c.get_name() for c in group.cameras] == list(rig.names)
    X = np.asarray(rig.points)
    assert len(X) >= 10
    theirs = group.project(X)
    for c, camera in enumerate(rig.cameras):
        # aniposelib ignores the skew K[0, 1]; jaxcal's projection applies it.
        K = np.array(camera.K)
        K[0, 1] = 0.0
        plain = RigCamera(camera.name, camera.size, K, camera.dist, camera.R, camera.t)
        assert np.allclose(theirs[c], project(plain, X), atol=1e-6)


def test_ball_identity_from_permuted_centres():
    """Balls listed in a different order per camera and instant are identified by 3-D
    consistency; a false detection seen by one camera only is left out."""
    rng = np.random.default_rng(1)
    world = rng.uniform(-0.3, 0.3, (10, 3, 3)) + [0, 0, 1.5]
    poses = [(np.eye(3), np.zeros(3))]
    for angle in (0.8, -1.1):
        c, s = np.cos(angle), np.sin(angle)
        poses.append((np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), np.array([0.4, 0.0, 0.3])))
    centres, orders = [], []
    for c, (R, t) in enumerate(poses):
        per, order = {}, {}
        for v in range(len(world)):
            p = rng.permutation(3)
            X = world[v][p] @ R.T + t + rng.normal(0, 0.005, (3, 3))
            if c == 2 and v == 4:
                X = np.concatenate([X, [[5.0, 5.0, 9.0]]])  # a false detection
            per[v], order[v] = X, p
        centres.append(per)
        orders.append(order)
    slots, unposed = _identify(centres, 0.1, np.random.default_rng(0))
    assert unposed == []
    for c in range(3):
        for v in range(len(world)):
            for i, j in slots[c][v].items():
                # ball i of camera c is world ball orders[c][v][i]; its slot is camera 0's
                # index of that ball
                assert orders[0][v][j] == orders[c][v][i]
            assert len(slots[c][v]) == 3
    assert 3 not in slots[2][4]


def test_known_camera_and_principal_point_are_held(scene, tmp_path):
    """`--camera` for cam1 (its true K in a camera file) and `--principal-point` for cam0: the
    rig file carries cam1's K bit-exact and cam0's principal point exactly; cam0's focal
    length and cam1's rotation are still estimated (every other frame: 4 instants)."""
    from jaxcal.photos.camera_file import Camera, save_camera

    truth, _, folders = scene
    K_true = np.asarray(truth.K)
    camera = save_camera(tmp_path / "cam1.yaml", Camera(K=K_true[1], image_size=SIZE))
    u0, v0 = (float(x) for x in K_true[0, :2, 2])
    out = tmp_path / "rig.json"
    stderr = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(stderr):
        code = main(
            ["calibrate-rig", str(folders[0]), str(folders[1]), "--radius", str(RADIUS),
             "--out", str(out), "--min-radius", "8", "--max-spheres", "2", "--every", "2",
             "--camera", "none", "--camera", str(camera),
             "--principal-point", f"{u0!r},{v0!r}", "--principal-point", "none"]
        )  # fmt: skip
    assert code == 0, stderr.getvalue()
    cameras = json.loads(out.read_text())["cameras"]
    K0, K1 = np.array(cameras[0]["K"]), np.array(cameras[1]["K"])
    assert np.array_equal(K1, np.asarray(load_camera_K(camera)))
    assert (K0[0, 2], K0[1, 2]) == (u0, v0)
    assert abs(K0[0, 0] / K_true[0, 0, 0] - 1) < 0.02
    assert float(rotation_error(np.array(cameras[1]["R"]), np.asarray(truth.R)[1])) < 0.5


def load_camera_K(path):
    from jaxcal.photos.camera_file import load_camera

    return load_camera(path).K


def test_per_camera_options_must_match_the_cameras_in_one_line(capsys):
    argv = ["calibrate-rig", "a", "b", "--radius", "1", "--camera", "none"]
    code = main(argv)
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "1 camera file(s) for 2 camera(s)" in err[0]
