"""Rig files: round trips in TOML, YAML, JSON and COLMAP; aniposelib, OpenCV and SciPy read them
as we mean them; errors name the path and the key."""

import json
import math
import re
import warnings

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxcal.photos.rig_file import (
    COLMAP_PIXEL_OFFSET,
    Rig,
    RigCamera,
    load_rig,
    project,
    quaternion_to_rotation,
    rotation_to_quaternion,
    save_rig,
)

FORMATS = {"toml": "rig.toml", "yaml": "rig.yaml", "json": "rig.json", "colmap": "model"}


def random_rig(seed: int = 0, n: int = 4, *, skew: bool = False) -> Rig:
    """`n` cameras around the origin looking at it, distortion with every coefficient non-zero,
    awkward floats (many digits, 1e-5 scales), std / rms / status on all but the last."""
    rng = np.random.default_rng(seed)
    cameras = []
    for i in range(n):
        if i == 0:
            R, t = np.eye(3), np.zeros(3)
        else:
            R = Rotation.from_rotvec(rng.normal(size=3) * 0.6).as_matrix()
            t = rng.normal(size=3) * np.array([300.0, 200.0, 50.0])
        fx = 1000 + rng.normal() * 50
        K = np.array(
            [
                [fx, rng.normal() * 0.3 if skew else 0.0, 640 + rng.normal() * 5],
                [0.0, fx * (1 + 1e-3 * rng.normal()), 480 + rng.normal() * 5],
                [0.0, 0.0, 1.0],
            ]
        )
        dist = np.array([-0.2, 0.05, 1e-4, -2e-4, 0.01]) * (1 + 0.1 * rng.normal(size=5))
        extra = {}
        if i < n - 1:
            extra = dict(
                std={"fx": 0.1 * rng.random(), "u0": 0.05, "k1": 1e-5, "rx": 0.01, "tz": 0.3},
                rms_px=0.1 + rng.random(),
                status="OK",
            )
        cameras.append(RigCamera(f"cam{i}", (1280, 960), K, dist, R, t, **extra))
    points = rng.normal(size=(7, 3)) * 100 + np.array([0.0, 0.0, 1500.0])
    return Rig(cameras, points, {"units": "mm", "n_views": 12, "sigma": 1 / 3, "note": "a: b #c"})


def assert_same(a: Rig, b: Rig, atol: float = 1e-12):
    assert a.names == b.names
    for ca, cb in zip(a.cameras, b.cameras, strict=True):
        assert ca.size == cb.size
        for f in ("K", "dist", "R", "t"):
            np.testing.assert_allclose(getattr(ca, f), getattr(cb, f), rtol=0, atol=atol, err_msg=f)
        assert ca.std == pytest.approx(cb.std, abs=atol)
        assert ca.rms_px == cb.rms_px and ca.status == cb.status
    if a.points is None:
        assert b.points is None
    else:
        np.testing.assert_allclose(a.points, b.points, rtol=0, atol=atol)


def world_points(rng, n=50):
    """Points in front of every camera of `random_rig` (around z = 1500)."""
    return rng.normal(size=(n, 3)) * np.array([200.0, 200.0, 100.0]) + np.array([0, 0, 1500.0])


def cv2_project(camera: RigCamera, X: np.ndarray) -> np.ndarray:
    """The oracle: OpenCV with the camera's K, dist and (R, t) as they are stored."""
    rvec = cv2.Rodrigues(np.array(camera.R))[0]
    uv, _ = cv2.projectPoints(X[:, None], rvec, np.array(camera.t), np.array(camera.K),
                              np.array(camera.dist))  # fmt: skip
    return uv.reshape(-1, 2)


# Round trips.


@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip(tmp_path, fmt):
    rig = random_rig(1)
    path = save_rig(tmp_path / FORMATS[fmt], rig)
    back = load_rig(path)
    # R goes through a Rodrigues vector (TOML) or a quaternion (COLMAP): a rounding, not exact.
    exact = fmt in ("json", "yaml")
    assert_same(rig, back, atol=0 if exact else 1e-12)
    expected_meta = dict(rig.metadata)
    if fmt == "toml":  # anipose's keys are kept
        expected_meta = {"adjusted": False, "error": 0.0, **expected_meta}
    assert back.metadata == expected_meta
    # Saving what was read: the same file where floats are stored as they are, the same rig
    # within rounding where R is converted.
    again = save_rig(tmp_path / ("2" + FORMATS[fmt]), back)
    if exact:
        assert again.read_text() == path.read_text()
    else:
        assert_same(back, load_rig(again), atol=1e-12)


@pytest.mark.parametrize("fmt", FORMATS)
def test_round_trip_without_extras(tmp_path, fmt):
    """No std, rms, status, points or metadata: they stay absent."""
    rig = random_rig(2, n=2)
    rig = Rig([RigCamera(c.name, c.size, c.K, c.dist, c.R, c.t) for c in rig.cameras])
    back = load_rig(save_rig(tmp_path / FORMATS[fmt], rig))
    assert_same(rig, back)
    assert back.points is None
    assert back.metadata == ({"adjusted": False, "error": 0.0} if fmt == "toml" else {})


@pytest.mark.parametrize("fmt", ["toml", "yaml", "json"])
def test_format_argument_and_empty_points(tmp_path, fmt):
    rig = random_rig(3, n=2)
    rig = Rig(rig.cameras, np.zeros((0, 3)), rig.metadata)
    back = load_rig(save_rig(tmp_path / "rig.txt", rig, format=fmt), format=fmt)
    assert back.points.shape == (0, 3)


def test_toml_is_exact_with_many_cameras(tmp_path):
    """11 cameras: tables cam_00 .. cam_10, so that sorted names (aniposelib) keep the order."""
    from aniposelib.cameras import CameraGroup

    rig = random_rig(4, n=11)
    path = save_rig(tmp_path / "rig.toml", rig)
    assert "[cam_00]" in path.read_text() and "[cam_10]" in path.read_text()
    assert load_rig(path).names == rig.names
    assert CameraGroup.load(str(path)).get_names() == list(rig.names)


def test_project_matches_opencv_and_skew():
    rng = np.random.default_rng(5)
    X = world_points(rng)
    for camera in random_rig(5).cameras:
        np.testing.assert_allclose(project(camera, X), cv2_project(camera, X), atol=1e-9)
    # With skew: u = fx x_d + s y_d + u0, y_d from OpenCV's distorted point without skew.
    camera = random_rig(5, skew=True).cameras[1]
    s = camera.K[0, 1]
    assert s != 0
    K0 = np.array(camera.K)
    K0[0, 1] = 0
    plain = RigCamera("c", camera.size, K0, camera.dist, camera.R, camera.t)
    uv0 = cv2_project(plain, X)
    y_d = (uv0[:, 1] - K0[1, 2]) / K0[1, 1]
    np.testing.assert_allclose(project(camera, X), uv0 + np.c_[s * y_d, 0 * y_d], atol=1e-9)
    assert project(camera, X[0]).shape == (1, 2)


# Other readers read what we mean.


def test_aniposelib_reads_our_toml(tmp_path):
    from aniposelib.cameras import CameraGroup

    rig = random_rig(6, n=4)
    path = save_rig(tmp_path / "rig.toml", rig)
    group = CameraGroup.load(str(path))
    assert group.get_names() == list(rig.names)
    assert group.metadata["adjusted"] is False and group.metadata["error"] == 0.0
    X = world_points(np.random.default_rng(6))
    uv = group.project(X)  # (C, N, 2)
    for c, (camera, cam) in enumerate(zip(rig.cameras, group.cameras, strict=True)):
        oracle = cv2_project(camera, X)
        np.testing.assert_allclose(uv[c], oracle, rtol=0, atol=1e-9)
        np.testing.assert_allclose(cam.project(X).reshape(-1, 2), oracle, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(cam.get_camera_matrix(), camera.K)
        np.testing.assert_array_equal(cam.get_distortions(), camera.dist)
        np.testing.assert_array_equal(cam.get_translation(), camera.t)
        assert list(cam.get_size()) == list(camera.size)


def test_we_read_aniposelib_toml(tmp_path):
    """A file written by aniposelib's own dump (the `toml` package's float format)."""
    from aniposelib.cameras import Camera, CameraGroup

    rng = np.random.default_rng(7)
    cams = [
        Camera(
            matrix=[[1200.5, 0, 640.25], [0, 1201.0, 479.75], [0, 0, 1]],
            dist=[-0.21, 0.04, 1e-5, -3e-4, 0.0],
            size=[1280, 960],
            rvec=rng.normal(size=3) * 0.5,
            tvec=rng.normal(size=3) * 100,
            name=name,
        )
        for name in ("A", "B", "C")
    ]
    path = tmp_path / "calibration.toml"
    CameraGroup(cams, {"adjusted": True, "error": 0.42}).dump(str(path))
    rig = load_rig(path)
    assert rig.names == ("A", "B", "C")
    assert rig.metadata == {"adjusted": True, "error": 0.42}
    X = world_points(rng) * 0.01 + np.array([0, 0, 500.0])
    for camera, cam in zip(rig.cameras, cams, strict=True):
        np.testing.assert_allclose(camera.rvec, cam.get_rotation(), atol=1e-15)
        np.testing.assert_allclose(project(camera, X), cam.project(X).reshape(-1, 2), atol=1e-9)


def test_we_read_pose2sim_toml(tmp_path):
    """Pose2Sim's variant: float sizes, four distortion coefficients, fisheye = false."""
    path = tmp_path / "Calib.toml"
    path.write_text(
        '[cam_01]\nname = "M11139"\nsize = [ 1920.0, 1080.0]\n'
        "matrix = [ [ 1237.03, 0.0, 951.80], [ 0.0, 1239.26, 528.53], [ 0.0, 0.0, 1.0]]\n"
        "distortions = [ -0.1306, 0.1340, 0.00019, -0.00102]\n"
        "rotation = [ 0.9618, 1.5294, 0.5242]\ntranslation = [ -0.627, -0.486, 1.665]\n"
        "fisheye = false\n\n[metadata]\nadjusted = false\nerror = 0.0\n"
    )
    (camera,) = load_rig(path).cameras
    assert camera.name == "M11139" and camera.size == (1920, 1080)
    np.testing.assert_array_equal(camera.dist, [-0.1306, 0.1340, 0.00019, -0.00102, 0.0])
    np.testing.assert_allclose(camera.R, Rotation.from_rotvec([0.9618, 1.5294, 0.5242]).as_matrix(),
                               atol=1e-15)  # fmt: skip


def test_opencv_reads_our_yaml(tmp_path):
    rig = random_rig(8)
    path = save_rig(tmp_path / "rig.yaml", rig)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        assert int(fs.getNode("nCameras").real()) == len(rig.cameras)
        names = fs.getNode("camera_names")
        assert [names.at(i).string() for i in range(names.size())] == list(rig.names)
        for i, camera in enumerate(rig.cameras):
            np.testing.assert_array_equal(fs.getNode(f"K_{i}").mat(), camera.K)
            dist = fs.getNode(f"dist_{i}").mat()
            assert dist.shape == (1, 5)
            np.testing.assert_array_equal(dist[0], camera.dist)
            np.testing.assert_array_equal(fs.getNode(f"R_{i}").mat(), camera.R)
            T = fs.getNode(f"T_{i}").mat()
            assert T.shape == (3, 1)
            np.testing.assert_array_equal(T[:, 0], camera.t)
            size = fs.getNode(f"image_size_{i}")
            assert [int(size.at(j).real()) for j in range(2)] == list(camera.size)
        np.testing.assert_array_equal(fs.getNode("points").mat(), rig.points)
        assert json.loads(fs.getNode("metadata_json").string()) == rig.metadata
    finally:
        fs.release()


def test_yaml_metadata_types_survive(tmp_path):
    """FileStorage alone would read `false` and the string "true" back as integers, and
    refuse a long string."""
    meta = {"adjusted": False, "error": 0.0, "word": "true", "big": 1e16, "n": 3}
    meta["long"] = 'a "quoted" \\ line\n' * 500  # longer than FileStorage writes in one string
    rig = Rig(random_rig(9, n=1).cameras, metadata=meta)
    back = load_rig(save_rig(tmp_path / "rig.yml", rig))
    assert back.metadata == meta
    assert type(back.metadata["adjusted"]) is bool and type(back.metadata["big"]) is float


def test_colmap_quaternion_convention(tmp_path):
    """images.txt holds COLMAP's world-to-camera quaternion: Hamilton, w first, w >= 0, with
    R(q) x_world + T = x_cam. Checked against SciPy (x, y, z, w order) and a known rotation."""
    rig = random_rig(10)
    folder = save_rig(tmp_path / "model", rig)
    lines = [
        line
        for line in (folder / "images.txt").read_text().splitlines()
        if line and not line.startswith("#")
    ]
    assert len(lines) == len(rig.cameras)  # the empty POINTS2D lines are there, as empty lines
    assert (folder / "images.txt").read_text().count("\n\n") >= len(rig.cameras) - 1
    for i, (line, camera) in enumerate(zip(lines, rig.cameras, strict=True)):
        fields = line.split()
        assert int(fields[0]) == i + 1 and int(fields[8]) == i + 1 and fields[9] == camera.name
        qw, qx, qy, qz, tx, ty, tz = map(float, fields[1:8])
        assert qw >= 0 and math.isclose(qw * qw + qx * qx + qy * qy + qz * qz, 1, abs_tol=1e-15)
        R_scipy = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()  # SciPy: scalar last
        np.testing.assert_allclose(R_scipy, camera.R, atol=1e-14)
        np.testing.assert_array_equal([tx, ty, tz], camera.t)
    # 90 degrees about z: the Hamilton quaternion (cos 45, 0, 0, sin 45) maps x to y.
    q = np.array([math.sqrt(0.5), 0, 0, math.sqrt(0.5)])
    np.testing.assert_allclose(quaternion_to_rotation(q) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(rotation_to_quaternion([[0, -1, 0], [1, 0, 0], [0, 0, 1]]), q,
                               atol=1e-15)  # fmt: skip


def test_quaternion_conversions_against_scipy():
    """Every branch of Shepperd's method (rotations near 0 and near pi about each axis)."""
    rng = np.random.default_rng(11)
    rotvecs = [rng.normal(size=3) for _ in range(50)]
    rotvecs += [np.eye(3)[k] * (math.pi - 1e-3) for k in range(3)]
    rotvecs += [np.array([1e-9, 0, 0]), np.zeros(3), np.array([math.pi, 0, 0])]
    for v in rotvecs:
        R = Rotation.from_rotvec(v).as_matrix()
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        expected = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
        q = rotation_to_quaternion(R)
        if abs(q[0]) < 1e-12:  # w = 0: q and -q are both "w >= 0"
            expected *= np.sign(expected @ q)
        np.testing.assert_allclose(q, expected, atol=1e-12)
        np.testing.assert_allclose(quaternion_to_rotation(q), R, atol=1e-14)


def test_colmap_intrinsics_and_pixel_offset(tmp_path):
    rig = random_rig(12, n=2)
    folder = save_rig(tmp_path / "model", rig)
    lines = [
        line.split()
        for line in (folder / "cameras.txt").read_text().splitlines()
        if line and not line.startswith("#")
    ]
    for fields, camera in zip(lines, rig.cameras, strict=True):
        assert fields[1] == "FULL_OPENCV"  # k3 != 0
        fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6 = map(float, fields[4:])
        K = camera.K
        assert (fx, fy) == (K[0, 0], K[1, 1])
        assert cx == K[0, 2] + COLMAP_PIXEL_OFFSET and cy == K[1, 2] + COLMAP_PIXEL_OFFSET
        assert [k1, k2, p1, p2, k3] == camera.dist.tolist() and (k4, k5, k6) == (0, 0, 0)
    # k3 = 0: the OPENCV model; a path to cameras.txt names the model too.
    cams = [RigCamera(c.name, c.size, c.K, [*c.dist[:4], 0.0], c.R, c.t) for c in rig.cameras]
    (tmp_path / "m2").mkdir()
    assert save_rig(tmp_path / "m2" / "cameras.txt", Rig(cams)) == tmp_path / "m2"
    text = (tmp_path / "m2" / "cameras.txt").read_text()
    assert " OPENCV " in text and "FULL_OPENCV" not in text
    assert_same(load_rig(tmp_path / "m2" / "cameras.txt"), Rig(cams))
    assert (tmp_path / "m2" / "points3D.txt").is_file()


def test_colmap_reads_other_models(tmp_path):
    folder = tmp_path / "model"
    folder.mkdir()
    (folder / "cameras.txt").write_text(
        "# comment\n1 SIMPLE_RADIAL 640 480 500.0 320.5 240.5 -0.1\n2 PINHOLE 640 480 1 2 3 4\n"
    )
    (folder / "images.txt").write_text(
        "# comment\n7 1 0 0 0 1 2 3 2 b.jpg\n10.0 20.0 -1 30.0 40.0 5\n3 0 0 0 2 0 0 0 1 a.jpg\n\n"
    )
    rig = load_rig(folder)
    assert rig.names == ("b.jpg", "a.jpg")
    b, a = rig.cameras
    np.testing.assert_array_equal(b.K, [[1, 0, 2.5], [0, 2, 3.5], [0, 0, 1]])
    np.testing.assert_array_equal(b.t, [1, 2, 3])
    np.testing.assert_array_equal(a.dist, [-0.1, 0, 0, 0, 0])
    np.testing.assert_array_equal(a.K[:2, 2], [320.0, 240.0])
    np.testing.assert_allclose(a.R, np.diag([-1.0, -1.0, 1.0]), atol=1e-15)  # q = (0, 0, 0, 2)


# Validation and errors.


def test_camera_validation_names_camera_and_field():
    K = np.array([[1000.0, 0, 320], [0, 1000, 240], [0, 0, 1]])
    R_bad = np.eye(3) * (1 + 1e-5)
    with pytest.raises(ValueError, match=r"camera 'left': R must be a rotation.*det"):
        RigCamera("left", (640, 480), K, R=R_bad)
    with pytest.raises(ValueError, match=r"camera 'left': R must be a rotation"):
        RigCamera("left", (640, 480), K, R=np.diag([1.0, 1.0, -1.0]))  # a reflection
    RigCamera("left", (640, 480), K, R=Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix())
    with pytest.raises(ValueError, match=r"camera 'left': K must have shape \(3, 3\)"):
        RigCamera("left", (640, 480), K[:2])
    with pytest.raises(ValueError, match=r"camera 'left': K must be finite"):
        RigCamera("left", (640, 480), K * np.array([[1, 1, np.nan], [1, 1, 1], [1, 1, 1]]))
    with pytest.raises(ValueError, match=r"camera 'left': dist must be \[k1, k2, p1, p2, k3\]"):
        RigCamera("left", (640, 480), K, dist=[0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match=r"camera 'left': t must have shape \(3,\)"):
        RigCamera("left", (640, 480), K, t=[1.0, 2.0])
    with pytest.raises(ValueError, match=r"camera 'left': size must be two positive integers"):
        RigCamera("left", (640.5, 480), K)
    with pytest.raises(ValueError, match=r"camera 'left': std names must be among"):
        RigCamera("left", (640, 480), K, std={"focal": 1.0})
    with pytest.raises(ValueError, match=r"camera 'left': rms_px must be finite"):
        RigCamera("left", (640, 480), K, rms_px=float("inf"))
    camera = RigCamera("left", (640, 480), K, dist=[0.1, 0.2])
    np.testing.assert_array_equal(camera.dist, [0.1, 0.2, 0, 0, 0])
    assert not camera.K.flags.writeable
    with pytest.raises(ValueError, match=r"distinct: cameras\[0\] and cameras\[1\] are both"):
        Rig([camera, camera])
    with pytest.raises(ValueError, match=r"points must have shape \(N, 3\)"):
        Rig([camera], points=np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"metadata\['x'\] must be a str, int, float or bool"):
        Rig([camera], metadata={"x": [1, 2]})


def test_format_errors(tmp_path):
    rig = random_rig(13, n=1)
    with pytest.raises(ValueError, match=r"rig.xyz: cannot tell the rig file format"):
        save_rig(tmp_path / "rig.xyz", rig)
    with pytest.raises(ValueError, match="format must be one of"):
        save_rig(tmp_path / "rig.toml", rig, format="npz")
    with pytest.raises(ValueError, match="does not exist"):
        save_rig(tmp_path / "no" / "rig.toml", rig)
    with pytest.raises(FileNotFoundError, match="no such rig file"):
        load_rig(tmp_path / "absent.json")
    with pytest.raises(FileNotFoundError, match=r"cameras.txt: no such COLMAP file"):
        load_rig(tmp_path)
    named = Rig([RigCamera("left cam", (640, 480), rig.cameras[0].K)])
    with pytest.raises(ValueError, match="white space"):
        save_rig(tmp_path / "model", named)
    for bad in ("true", " x", "'q'"):
        with pytest.raises(ValueError, match="FileStorage cannot store the name"):
            save_rig(tmp_path / "rig.yaml", Rig([RigCamera(bad, (640, 480), rig.cameras[0].K)]))
    with pytest.raises(ValueError, match="metadata key 'points'"):
        save_rig(tmp_path / "rig.toml", Rig(rig.cameras, np.zeros((1, 3)), {"points": "x"}))


def _edit_toml(path, old, new):
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


def test_bad_toml(tmp_path):
    path = save_rig(tmp_path / "rig.toml", random_rig(14, n=2))
    good = path.read_text()
    cases = [
        ("translation = ", "translation_ = ", r"rig.toml: \[cam_0\] missing key 'translation'"),
        (
            "matrix = [[",
            "matrix = [[1.0, 2.0, 3.0], [",
            r"\[cam_0\].matrix must be 3 x 3, got shape \(4, 3\)",
        ),
        ("rotation = [", "rotation = [1.0, ", r"rig.toml: \[cam_0\].rotation must be 3 finite"),
        ("distortions = [", "distortions = [1.0, ", r"\[cam_0\].distortions must have 4, 5, 8"),
        ("size = [1280, 960]", "size = [1280, -960]", r"rig.toml: \[cam_0\].size: camera 'cam0'"),
        ("points = [\n", "points = [[1.0, 2.0]]\nold = [\n", r"\[metadata\].points: points must"),
        ("[cam_1]", "[cam_1]\nfisheye = true", r"\[cam_1\].fisheye = true"),
        ("[cam_0]", "oops = 3\n[cam_0]", r"rig.toml: 'oops' is not a camera table"),
        ("[cam_0]", "[cam_0\n", r"rig.toml: not a TOML rig file"),
    ]
    for old, new, message in cases:
        path.write_text(good)
        _edit_toml(path, old, new)
        with pytest.raises(ValueError, match=message), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            load_rig(path)
    path.write_text(good.replace("[metadata]", "[metadata]\nwhen = 1979-05-27"))
    with pytest.warns(UserWarning, match=r"\[metadata\].when is a date.*dropped") as record:
        assert "when" not in load_rig(path).metadata
    assert record[0].filename == __file__  # the warning points at the caller
    path.write_text(re.sub(r"(distortions = \[[^\]]*)\]", r"\1, 0.0, 0.0, 0.5]", good, count=1))
    with pytest.warns(UserWarning, match=r"\[cam_0\].distortions: .* k6 = 0.5") as record:
        load_rig(path)
    assert record[0].filename == __file__


def test_bad_yaml(tmp_path):
    rig = random_rig(15, n=2)
    path = save_rig(tmp_path / "rig.yaml", rig)
    good = path.read_text()

    def broken(old, new):
        assert old in good
        path.write_text(good.replace(old, new, 1))

    broken("T_1:", "T1:")
    with pytest.raises(ValueError, match=r"rig.yaml: missing key 'T_1'"):
        load_rig(path)
    broken("R_0: !!opencv-matrix\n   rows: 3", "R_0: !!opencv-matrix\n   rows: 1")
    with pytest.raises(ValueError, match=r"rig.yaml: R_0"):
        load_rig(path)
    broken("image_size_0: [ 1280, 960 ]", "image_size_0: 1280")
    with pytest.raises(ValueError, match=r"rig.yaml: image_size_0 must be a sequence"):
        load_rig(path)
    R = np.array(rig.cameras[1].R)
    R[0] *= 1.01
    # A file with the matrices only (as other OpenCV tools write them), one not a rotation.
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
    for i, c in enumerate(rig.cameras):
        fs.write(f"K_{i}", np.array(c.K))
        fs.write(f"dist_{i}", np.array(c.dist[:4])[None])
        fs.write(f"R_{i}", R if i == 1 else np.array(c.R))
        fs.write(f"T_{i}", np.array(c.t)[:, None])
        fs.startWriteStruct(f"image_size_{i}", cv2.FileNode_SEQ | cv2.FileNode_FLOW)
        fs.write("", c.size[0])
        fs.write("", c.size[1])
        fs.endWriteStruct()
    fs.release()
    with pytest.raises(ValueError, match=r"rig.yaml: R_1: camera 'cam_1': R must be a rotation"):
        load_rig(path)
    path.write_text("not: [yaml")
    with pytest.raises(ValueError, match=r"rig.yaml: not an OpenCV FileStorage file"):
        load_rig(path)


def test_bad_json(tmp_path):
    path = save_rig(tmp_path / "rig.json", random_rig(16, n=2))
    good = json.loads(path.read_text())

    def load_with(edit):
        data = json.loads(json.dumps(good))
        edit(data)
        path.write_text(json.dumps(data))
        return load_rig(path)

    with pytest.raises(ValueError, match=r"rig.json: cameras\[1\] missing key 't'"):
        load_with(lambda d: d["cameras"][1].pop("t"))
    with pytest.raises(ValueError, match=r"rig.json: cameras\[0\].R must be 3 x 3"):
        load_with(lambda d: d["cameras"][0].__setitem__("R", [[1, 0, 0], [0, 1, 0]]))
    with pytest.raises(ValueError, match=r"rig.json: cameras\[1\].R: camera 'cam1': R must be a"):
        load_with(lambda d: d["cameras"][1].__setitem__("R", np.diag([1, 1, -1.0]).tolist()))
    with pytest.raises(ValueError, match=r"rig.json: cameras\[0\].dist: camera 'cam0'"):
        load_with(lambda d: d["cameras"][0].__setitem__("dist", [1.0] * 3))
    with pytest.raises(ValueError, match=r"rig.json: missing key 'cameras'"):
        load_with(lambda d: d.pop("cameras"))
    path.write_text("{")
    with pytest.raises(ValueError, match=r"rig.json: not a JSON rig file"):
        load_rig(path)


def test_bad_colmap(tmp_path):
    folder = save_rig(tmp_path / "model", random_rig(17, n=2))
    images = (folder / "images.txt").read_text()
    (folder / "images.txt").write_text(images.replace(" 2 cam1", " 9 cam1"))
    with pytest.raises(ValueError, match=r"images.txt, line \d+: CAMERA_ID 9 is not in"):
        load_rig(folder)
    lines = images.splitlines()
    k = next(i for i, line in enumerate(lines) if line.startswith("1 "))
    lines[k] = "1 0 0 0 0 " + " ".join(lines[k].split()[5:])
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"images.txt, line \d+: QW QX QY QZ: quaternion must"):
        load_rig(folder)
    (folder / "images.txt").write_text(images)
    cameras = (folder / "cameras.txt").read_text()
    (folder / "cameras.txt").write_text(cameras.replace("FULL_OPENCV", "FISHEYE", 1))
    with pytest.raises(ValueError, match=r"cameras.txt, line 5: camera model 'FISHEYE'"):
        load_rig(folder)
    (folder / "cameras.txt").write_text(cameras.replace(" 0.0 0.0 0.0\n", " 0.0 0.0 0.25\n", 1))
    with pytest.warns(UserWarning, match="k6 = 0.25 cannot be represented") as record:
        load_rig(folder)
    assert record[0].filename == __file__
    skewed = random_rig(17, n=2, skew=True)
    with pytest.warns(UserWarning, match="skew"):
        save_rig(tmp_path / "skewed", skewed)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_rig(tmp_path / "skewed")
