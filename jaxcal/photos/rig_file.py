"""Rig files: several cameras' intrinsics and poses as anipose TOML, OpenCV YAML, JSON or COLMAP.

A `Rig` is a tuple of `RigCamera`s (intrinsics, OpenCV distortion and a camera-from-world pose
each), optionally the world points (sphere centres) they saw and free-form metadata. Frames
and units:

- poses are camera-from-world, `x_cam = R x_world + t`; jaxcal puts the world frame at camera 0
  (`R = I`, `t = 0`), which loading does not require;
- translations and points are in the rig's length unit, written and read as they are, without
  conversion (jaxcal: the unit of the sphere radii; anipose: that of the board's square, often
  mm; Pose2Sim: metres). A `metadata["units"]` string is a good place to say which;
- pixels follow OpenCV (x right, y down, origin at the centre of the top-left pixel) everywhere
  but in COLMAP files, whose origin is the top-left corner of the top-left pixel: they hold
  `cx = u0 + 0.5`, `cy = v0 + 0.5` (`COLMAP_PIXEL_OFFSET`), and reading subtracts it again;
- distortion is OpenCV's 5-vector `[k1, k2, p1, p2, k3]` (`cv2.projectPoints`'s model).

**Formats** (chosen by the path, or by `format=`):

- `"toml"` (`.toml`): the calibration file of anipose (`aniposelib.cameras.CameraGroup.dump` /
  `.load`) and Pose2Sim. One table per camera, `[cam_0]`, `[cam_1]`, ... (zero-padded,
  `[cam_00]` ..., from 11 cameras on, because `CameraGroup.load` orders the tables by sorted
  name), each with `name` (string), `size` (`[width, height]`, integers), `matrix` (3 × 3
  nested list), `distortions` (`[k1, k2, p1, p2, k3]`), `rotation` (the Rodrigues vector of
  `R`, radians, `cv2.Rodrigues`) and `translation` (`t`); then, when known, `std` (an inline
  table of 1-σ values), `rms_px` and `status`, which aniposelib ignores. Last a `[metadata]`
  table: the rig's metadata, with anipose's `adjusted = false` and `error = 0.0` unless the
  metadata sets them, and `points` (the world points, a list of `[x, y, z]`) when the rig has
  them. Reading takes the tables other than `metadata` in file order, accepts Pose2Sim's
  variants (float sizes, four distortion coefficients, `fisheye = false`) and uses the table's
  name when `name` is missing. Floats are written with `repr`, so they read back exactly.
- `"yaml"` (`.yaml`, `.yml`): one OpenCV `FileStorage` YAML file, written by `cv2.FileStorage`
  and read back with it: `nCameras` (int), `camera_names` (a sequence of strings), then for
  `i = 0 .. nCameras − 1`: `image_size_i` (`[width, height]`, ints), `K_i` (3 × 3 double),
  `dist_i` (1 × 5 double), `R_i` (3 × 3 double), `T_i` (3 × 1 double), and when known `std_i`
  (a map of reals), `rms_px_i` (real) and `status_i` (string); `points` (N × 3 double) when the
  rig has them; `metadata_json` (a string holding the metadata as JSON; a sequence of strings
  to be joined when it is long) when it has any — JSON because `FileStorage` would read
  booleans back as integers and the strings `"true"`, `"false"` and `"null"` as numbers,
  and refuses long strings. Reading needs only `K_i`, `dist_i` (4, 5 or more values),
  `R_i`, `T_i` and `image_size_i`; without `nCameras` it counts the `K_i`; without
  `camera_names` the cameras are `cam_0`, `cam_1`, ....
- `"json"` (`.json`): `{"cameras": [{"name", "size": [w, h], "K": 3 × 3, "dist": [k1, k2, p1,
  p2, k3], "R": 3 × 3, "t": [3], "std": {...}, "rms_px": number | null, "status": string |
  null}, ...], "points": [[x, y, z], ...] (when the rig has them), "metadata": {...}}`,
  floats written exactly. `std`, `rms_px` and `status` may be absent when reading.
- `"colmap"` (a folder, a path without a suffix, or a path to a model's `cameras.txt`): a
  COLMAP text model. `cameras.txt`: one line `CAMERA_ID OPENCV WIDTH HEIGHT fx fy cx cy k1 k2
  p1 p2` per rig camera (`FULL_OPENCV` with `k3, 0, 0, 0` appended when `k3 ≠ 0`), with the
  +0.5 shift above; COLMAP has no skew. `images.txt`: per camera the line `IMAGE_ID QW QX QY
  QZ TX TY TZ CAMERA_ID NAME` (the world-to-camera rotation as a unit Hamilton quaternion, w
  first and ≥ 0, COLMAP's convention, `doc/format.rst`; `T = t`; `NAME` the camera's name)
  and an empty POINTS2D line, and a comment line `# jaxcal {...}` (JSON: the cameras' `std`,
  `rms_px`, `status`, the points and the metadata) that COLMAP ignores. `points3D.txt` is
  empty. Reading makes one `RigCamera` of every image (in `images.txt` order) with its
  camera's intrinsics, and also accepts the SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL and RADIAL
  models.

Values a file cannot hold raise no error but warn, naming the value: a non-zero skew written
to COLMAP, distortion coefficients beyond `k3` read from a file, metadata values other than
strings, numbers and booleans read from a TOML file; they are dropped. Names and statuses
that COLMAP or FileStorage would not read back as written raise `ValueError` when saving.

This module needs NumPy, OpenCV, equinox and the standard library only (and `tomli` on
Python 3.10 to read TOML).
"""

import json
import math
import os
import re
import sys
import warnings
from pathlib import Path

import equinox as eqx
import numpy as np

from .camera_file import colmap_camera_line, open_storage, read_json_object, warn_dropped

FORMATS = ("toml", "yaml", "json", "colmap")
_SUFFIXES = {".toml": "toml", ".yaml": "yaml", ".yml": "yaml", ".json": "json"}
_COLMAP_FILES = ("cameras.txt", "images.txt", "points3D.txt")

COLMAP_PIXEL_OFFSET = 0.5
"""COLMAP's principal point minus OpenCV's (pixels): `cx = u0 + 0.5`, `cy = v0 + 0.5`."""

ROTATION_TOLERANCE = 1e-6
"""Largest `|RᵀR − I|` entry and `|det R − 1|` accepted for a rotation."""

STD_NAMES = (
    "fx", "fy", "skew", "u0", "v0", "k1", "k2", "p1", "p2", "k3",
    "rx", "ry", "rz", "tx", "ty", "tz",
)  # fmt: skip
"""Names `RigCamera.std` accepts, in the order files list them: intrinsics in pixels,
distortion (dimensionless), the pose's rotation vector (degrees) and translation (rig units)."""

_DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tx", "ty")
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
_FS_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*$")


class _FieldError(ValueError):
    """A `RigCamera` field that failed validation; loaders name the file's key for `field`."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


# Validation, shared by the constructors and the loaders.


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _floats(who: str, field: str, value, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise _FieldError(field, f"{who}: {field} must be numbers, got {value!r}") from None
    if a.shape != shape:
        if a.size == math.prod(shape) and a.squeeze().shape == tuple(d for d in shape if d != 1):
            a = a.reshape(shape)  # a 1 × 3 or 3 × 1 translation is a 3-vector
        else:
            raise _FieldError(field, f"{who}: {field} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise _FieldError(field, f"{who}: {field} must be finite, got {a.tolist()}")
    return a


def _intrinsics(who: str, value) -> np.ndarray:
    K = _floats(who, "K", value, (3, 3))
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise _FieldError(
            "K", f"{who}: K must be [[fx, s, u0], [0, fy, v0], [0, 0, 1]], got {K.tolist()}"
        )
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise _FieldError("K", f"{who}: K's fx, fy must be positive, got {K[0, 0]}, {K[1, 1]}")
    return K


def _distortion(who: str, value) -> np.ndarray:
    try:
        d = np.array(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise _FieldError("dist", f"{who}: dist must be numbers, got {value!r}") from None
    if d.size not in (2, 4, 5):
        raise _FieldError(
            "dist",
            f"{who}: dist must be [k1, k2, p1, p2, k3] (or its first 2 or 4 values), "
            f"got {d.size} values",
        )
    if not np.all(np.isfinite(d)):
        raise _FieldError("dist", f"{who}: dist must be finite, got {d.tolist()}")
    return np.concatenate([d, np.zeros(5 - d.size)])


def _rotation(who: str, value) -> np.ndarray:
    R = _floats(who, "R", value, (3, 3))
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    det = float(np.linalg.det(R))
    if err > ROTATION_TOLERANCE or abs(det - 1) > ROTATION_TOLERANCE:
        raise _FieldError(
            "R",
            f"{who}: R must be a rotation (orthonormal with det +1 within "
            f"{ROTATION_TOLERANCE:g}), got max |RᵀR − I| = {err:.3g}, det R = {det:.6g}",
        )
    return R


def _image_size(who: str, value) -> tuple[int, int]:
    try:
        items = list(np.asarray(value, dtype=object).ravel())
        size = [float(x) for x in items if not isinstance(x, (bool, str))]
    except (TypeError, ValueError):
        items, size = [], []
    if (
        len(size) != 2
        or len(items) != 2
        or any(not math.isfinite(x) or x != int(x) or x <= 0 for x in size)
    ):
        raise _FieldError(
            "size", f"{who}: size must be two positive integers (width, height), got {value!r}"
        )
    return int(size[0]), int(size[1])


def _std(who: str, value) -> dict[str, float]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _FieldError("std", f"{who}: std must be a dict of name: 1-σ value, got {value!r}")
    unknown = sorted(str(k) for k in value if k not in STD_NAMES)
    if unknown:
        raise _FieldError("std", f"{who}: std names must be among {STD_NAMES}, got {unknown}")
    std = {}
    for k in STD_NAMES:
        if k in value:
            v = value[k]
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)):
                raise _FieldError("std", f"{who}: std[{k!r}] must be a number, got {v!r}")
            if not math.isfinite(v) or v < 0:
                raise _FieldError("std", f"{who}: std[{k!r}] must be finite and ≥ 0, got {v}")
            std[k] = float(v)
    return std


def _rms(who: str, value) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise _FieldError("rms_px", f"{who}: rms_px must be a number or None, got {value!r}")
    if not math.isfinite(value) or value < 0:
        raise _FieldError("rms_px", f"{who}: rms_px must be finite and ≥ 0, got {value}")
    return float(value)


def _status(who: str, value) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str) or not value:
        raise _FieldError("status", f"{who}: status must be a non-empty string or None")
    return value


def _points(value) -> np.ndarray | None:
    if value is None:
        return None
    try:
        P = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"points must be an (N, 3) array of numbers, got {value!r}") from None
    if P.size == 0:
        P = P.reshape(0, 3)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {P.shape}")
    bad = np.flatnonzero(~np.all(np.isfinite(P), axis=1))
    if bad.size:
        raise ValueError(f"points must be finite; point {int(bad[0])} is {P[bad[0]].tolist()}")
    return _readonly(P)


def _metadata(value) -> dict[str, str | int | float | bool]:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ValueError(f"metadata must be a dict, got {type(value).__name__}")
    meta = {}
    for k, v in value.items():
        if not isinstance(k, str) or not k:
            raise ValueError(f"metadata key {k!r} must be a non-empty string")
        if isinstance(v, (np.generic,)):
            v = v.item()
        if not isinstance(v, (str, int, float, bool)):
            raise ValueError(
                f"metadata[{k!r}] must be a str, int, float or bool, got {type(v).__name__}"
            )
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"metadata[{k!r}] must be finite, got {v}")
        meta[k] = v
    return meta


class RigCamera(eqx.Module):
    """One camera of a rig: intrinsics, OpenCV distortion and camera-from-world pose (NumPy
    float64, read-only, not traced). `x_cam = R x_world + t`; pixels follow OpenCV."""

    name: str
    """The camera's name, unique in its rig."""
    size: tuple[int, int]
    """`(width, height)` of its images in pixels."""
    K: np.ndarray
    """`(3, 3)` intrinsics `[[fx, s, u0], [0, fy, v0], [0, 0, 1]]` in pixels."""
    dist: np.ndarray
    """`(5,)` distortion `[k1, k2, p1, p2, k3]`, OpenCV's order, dimensionless."""
    R: np.ndarray
    """`(3, 3)` camera-from-world rotation."""
    t: np.ndarray
    """`(3,)` camera-from-world translation in the rig's length unit."""
    std: dict[str, float]
    """1-σ standard deviations of estimated parameters keyed by `STD_NAMES`: fx, fy, skew, u0,
    v0 (pixels), k1, k2, p1, p2, k3, rx, ry, rz (degrees), tx, ty, tz (rig units); empty when
    unknown."""
    rms_px: float | None
    """RMS residual of the calibration in pixels, when known."""
    status: str | None
    """The calibration's outcome (a `Status` name such as `"OK"`), when known."""

    def __init__(
        self,
        name: str,
        size,
        K,
        dist=(0.0, 0.0, 0.0, 0.0, 0.0),
        R=None,
        t=(0.0, 0.0, 0.0),
        std: dict[str, float] | None = None,
        rms_px: float | None = None,
        status: str | None = None,
    ):
        """**Arguments:**

        - `name`: a non-empty string.
        - `size`: `(width, height)`, positive integers (integral floats are accepted).
        - `K`: `(3, 3)` intrinsics in pixels, `K[2] = [0, 0, 1]`, positive `fx`, `fy`.
        - `dist`: `[k1, k2, p1, p2, k3]`; 2 or 4 values are padded with zeros.
        - `R`: `(3, 3)` camera-from-world rotation (orthonormal, det +1 within 1e-6); None
          for the identity.
        - `t`: `(3,)` camera-from-world translation.
        - `std`, `rms_px`, `status`: see the fields.

        **Raises:** `ValueError` naming the camera and the field.
        """
        if not isinstance(name, str) or not name:
            raise _FieldError("name", f"camera name must be a non-empty string, got {name!r}")
        who = f"camera {name!r}"
        self.name = name
        self.size = _image_size(who, size)
        self.K = _readonly(_intrinsics(who, K))
        self.dist = _readonly(_distortion(who, dist))
        self.R = _readonly(_rotation(who, np.eye(3) if R is None else R))
        self.t = _readonly(_floats(who, "t", t, (3,)))
        self.std = _std(who, std)
        self.rms_px = _rms(who, rms_px)
        self.status = _status(who, status)

    @property
    def rvec(self) -> np.ndarray:
        """`(3,)` Rodrigues vector of `R` (radians), as `cv2.Rodrigues` gives it."""
        import cv2

        return cv2.Rodrigues(np.ascontiguousarray(self.R))[0].ravel()

    @property
    def centre(self) -> np.ndarray:
        """`(3,)` the camera centre `−Rᵀ t` in the world frame."""
        return -self.R.T @ self.t


class Rig(eqx.Module):
    """Several cameras in one world frame, with optionally the world points they saw."""

    cameras: tuple[RigCamera, ...]
    """The cameras; jaxcal's camera 0 is at the origin (`R = I`, `t = 0`)."""
    points: np.ndarray | None
    """`(N, 3)` world points (sphere centres) in the rig's length unit, or None."""
    metadata: dict[str, str | int | float | bool]
    """Free-form notes: non-empty string keys; str, int, finite float or bool values."""

    def __init__(self, cameras, points=None, metadata: dict | None = None):
        """**Arguments:**

        - `cameras`: a non-empty sequence of `RigCamera`s with distinct names.
        - `points`: `(N, 3)` world points, or None.
        - `metadata`: a dict, or None.

        **Raises:** `ValueError` naming the offending camera, point or key.
        """
        cameras = tuple(cameras)
        if not cameras:
            raise ValueError("a rig needs at least one camera")
        for i, camera in enumerate(cameras):
            if not isinstance(camera, RigCamera):
                raise ValueError(f"cameras[{i}] must be a RigCamera, got {type(camera).__name__}")
        names = [c.name for c in cameras]
        for i, name in enumerate(names):
            if name in names[:i]:
                raise ValueError(
                    f"camera names must be distinct: cameras[{names.index(name)}] and "
                    f"cameras[{i}] are both {name!r}"
                )
        self.cameras = cameras
        self.points = _points(points)
        self.metadata = _metadata(metadata)

    @property
    def names(self) -> tuple[str, ...]:
        """The cameras' names, in order."""
        return tuple(c.name for c in self.cameras)


def project(camera: RigCamera, X_world) -> np.ndarray:
    """Pixels of world points in `camera`, by `cv2.projectPoints` (OpenCV's distortion model).

    **Arguments:**

    - `camera`: a `RigCamera`.
    - `X_world`: `(N, 3)` or `(3,)` world points in the rig's length unit.

    **Returns:** `(N, 2)` pixels (OpenCV convention). The skew `K[0, 1]`, which
    `cv2.projectPoints` ignores, is applied: `u += s · y_d` with `y_d` the distorted normalised
    ordinate. Points behind the camera are projected all the same.
    """
    import cv2

    X = np.asarray(X_world, dtype=np.float64).reshape(-1, 3)
    K = np.array(camera.K)
    skew, K[0, 1] = K[0, 1], 0.0
    uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), camera.rvec, camera.t, K, camera.dist)
    uv = uv.reshape(-1, 2)
    if skew != 0:
        uv[:, 0] += skew * (uv[:, 1] - K[1, 2]) / K[1, 1]
    return uv


# Paths and formats.


def _format(path: Path, format: str | None) -> str:
    if format is not None:
        if format not in FORMATS:
            raise ValueError(f"format must be one of {FORMATS}, got {format!r}")
        return format
    if path.suffix.lower() in _SUFFIXES:
        return _SUFFIXES[path.suffix.lower()]
    if path.name in _COLMAP_FILES or path.is_dir() or not path.suffix:
        return "colmap"
    raise ValueError(
        f"{path}: cannot tell the rig file format from the name; use .toml, .yaml/.yml, .json, "
        f"or a COLMAP model folder (or its cameras.txt), or pass format= one of {FORMATS}"
    )


def _colmap_dir(path: Path) -> Path:
    return path.parent if path.name in _COLMAP_FILES else path


def save_rig(path: str | os.PathLike, rig: Rig, *, format: str | None = None) -> Path:
    """Write `rig` to `path` as anipose TOML, OpenCV YAML, JSON or a COLMAP text model (module
    docstring).

    **Arguments:**

    - `path`: the file (overwritten) or, for COLMAP, the model's folder (created if its parent
      exists) or its `cameras.txt`; the name chooses the format unless `format`.
    - `rig`: a `Rig`.
    - `format`: `"toml"`, `"yaml"`, `"json"` or `"colmap"`, or None for the path's.

    **Returns:** the path written (for COLMAP, the folder).

    **Raises:** `ValueError` for a rig the format cannot hold (a metadata key `points` in TOML,
    a name with white space in COLMAP, ...), naming the camera and the value.

    **Warns:** `UserWarning` naming a non-zero skew written to COLMAP (dropped).
    """
    path = Path(path)
    fmt = _format(path, format)
    if not isinstance(rig, Rig):
        raise ValueError(f"rig must be a Rig, got {type(rig).__name__}")
    if fmt == "colmap":
        folder = _colmap_dir(path)
        if not folder.parent.is_dir():
            raise ValueError(f"{folder}: the folder {folder.parent} does not exist")
        folder.mkdir(exist_ok=True)
        _write_colmap(folder, rig)
        return folder
    if not path.parent.is_dir():
        raise ValueError(f"{path}: the folder {path.parent} does not exist")
    {"toml": _write_toml, "yaml": _write_yaml, "json": _write_json}[fmt](path, rig)
    return path


def load_rig(path: str | os.PathLike, *, format: str | None = None) -> Rig:
    """Read a rig file written by `save_rig` (or by anipose, Pose2Sim, OpenCV or COLMAP).

    **Arguments:**

    - `path`: the file, or for COLMAP the model's folder or its `cameras.txt`; the name
      chooses the format unless `format`.
    - `format`: `"toml"`, `"yaml"`, `"json"` or `"colmap"`, or None for the path's.

    **Returns:** a `Rig`, in OpenCV's pixel convention whatever the format.

    **Raises:** `FileNotFoundError` when the file (or a COLMAP model's `cameras.txt` or
    `images.txt`) does not exist; `ValueError` naming the path and the key (or line) for a
    malformed file, a missing key, a wrong shape or a matrix that is not a rotation.

    **Warns:** `UserWarning` naming values the rig cannot hold (dropped): distortion
    coefficients beyond `k3`, TOML metadata that are not strings, numbers or booleans.
    """
    path = Path(path)
    fmt = _format(path, format)
    if fmt == "colmap":
        return _read_colmap(_colmap_dir(path))
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such rig file")
    return {"toml": _read_toml, "yaml": _read_yaml, "json": _read_json}[fmt](path)


def _camera(path, where: str, keys: dict[str, str], **fields) -> RigCamera:
    """`RigCamera(**fields)`, its errors prefixed by the path and the file's key: `where` names
    the camera's place in the file, `keys` the file key of each field."""
    try:
        return RigCamera(**fields)
    except _FieldError as error:
        raise ValueError(f"{path}: {where}{keys.get(error.field, error.field)}: {error}") from None


def _rig(path, cameras, points, metadata, points_key: str = "points") -> Rig:
    try:
        points = _points(points)
    except ValueError as error:
        raise ValueError(f"{path}: {points_key}: {error}") from None
    try:
        return Rig(cameras, points, metadata)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def _coefficients(path, key: str, value, stacklevel: int) -> np.ndarray:
    """`[k1, k2, p1, p2, k3]` of an OpenCV distortion vector of any length, warning about the
    non-zero coefficients beyond `k3` (dropped)."""
    try:
        d = np.array(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {key} must be a list of numbers, got {value!r}") from None
    if d.size not in (4, 5, 8, 12, 14):
        raise ValueError(
            f"{path}: {key} must have 4, 5, 8, 12 or 14 values (OpenCV's [k1, k2, p1, p2, k3, "
            f"...]), got {d.size}"
        )
    warn_dropped(f"{path}: {key}", d, 5, "a rig camera holds k1, k2, p1, p2, k3", stacklevel)
    return d[:5]


def _need(path, table: dict, key: str, where: str = ""):
    if key not in table or table[key] is None:
        raise ValueError(f"{path}: {where}missing key {key!r}")
    return table[key]


# TOML (anipose, Pose2Sim).

_TOML_KEYS = {
    "name": "name",
    "size": "size",
    "K": "matrix",
    "dist": "distortions",
    "R": "rotation",
    "t": "translation",
    "std": "std",
    "rms_px": "rms_px",
    "status": "status",
}
_TOML_DEFAULTS = {"adjusted": False, "error": 0.0}


def _toml_string(s: str) -> str:
    out = ['"']
    for ch in s:
        if ch == '"' or ch == "\\":
            out.append("\\" + ch)
        elif ch in "\b\t\n\f\r":
            out.append({"\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return "".join(out) + '"'


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else _toml_string(k)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)  # shortest exact repr; always has "." or "e", so TOML reads a float
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, np.ndarray):
        v = v.tolist()
    # aniposelib reads TOML with the `toml` package, which rejects arrays mixing ints and
    # floats: every array written is all floats (matrices) or all ints (sizes).
    return "[" + ", ".join(_toml_value(x) for x in v) + "]"


def _write_toml(path: Path, rig: Rig) -> None:
    if "points" in rig.metadata:
        raise ValueError(
            f"{path}: metadata key 'points' is where TOML keeps the rig's points; rename it"
        )
    n = len(rig.cameras)
    width = len(str(n - 1)) if n > 10 else 1
    lines = [
        "# Camera rig written by jaxcal (anipose / Pose2Sim calibration format). Poses are",
        "# camera-from-world: x_cam = R(rotation) x_world + translation, rotation a Rodrigues",
        "# vector in radians; pixels as OpenCV; distortions k1 k2 p1 p2 k3.",
    ]
    for i, c in enumerate(rig.cameras):
        lines += [
            "",
            f"[cam_{i:0{width}d}]",
            f"name = {_toml_string(c.name)}",
            f"size = {_toml_value(list(c.size))}",
            f"matrix = {_toml_value(c.K)}",
            f"distortions = {_toml_value(c.dist)}",
            f"rotation = {_toml_value(c.rvec)}",
            f"translation = {_toml_value(c.t)}",
        ]
        if c.std:
            lines.append(f"std = {_toml_value(c.std)}")
        if c.rms_px is not None:
            lines.append(f"rms_px = {_toml_value(c.rms_px)}")
        if c.status is not None:
            lines.append(f"status = {_toml_string(c.status)}")
    meta = {**_TOML_DEFAULTS, **rig.metadata}
    lines += ["", "[metadata]"] + [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in meta.items()]
    if rig.points is not None:
        rows = "".join(f"  {_toml_value(p)},\n" for p in rig.points)
        lines.append(f"points = [\n{rows}]" if rows else "points = []")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _toml_loads(text: str) -> dict:
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    return tomllib.loads(text)


def _read_toml(path: Path) -> Rig:
    import cv2

    try:
        data = _toml_loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as error:
        raise ValueError(f"{path}: not a TOML rig file: {error}") from None
    except ValueError as error:  # tomllib.TOMLDecodeError is a ValueError
        raise ValueError(f"{path}: not a TOML rig file: {error}") from None
    cameras = []
    for section, table in data.items():
        if section == "metadata":
            continue
        where = f"[{section}]."
        if not isinstance(table, dict):
            raise ValueError(
                f"{path}: {section!r} is not a camera table ([{section}] with matrix, "
                "distortions, rotation, translation, size); only [metadata] may hold other keys"
            )
        if table.get("fisheye", False):
            raise ValueError(
                f"{path}: {where}fisheye = true: OpenCV's fisheye model is not supported"
            )
        keys = ("matrix", "distortions", "rotation", "translation", "size")
        K, dist, rvec, tvec, size = (_need(path, table, k, f"[{section}] ") for k in keys)
        rvec = _floats_at(path, where + "rotation", rvec, 3)
        cameras.append(
            _camera(
                path,
                where,
                _TOML_KEYS,
                name=table.get("name", section),
                size=size,
                K=_matrix_at(path, where + "matrix", K),
                dist=_coefficients(path, where + "distortions", dist, stacklevel=4),
                R=cv2.Rodrigues(rvec)[0],
                t=tvec,
                std=table.get("std"),
                rms_px=table.get("rms_px"),
                status=table.get("status"),
            )
        )
    if not cameras:
        raise ValueError(f"{path}: no camera table ([cam_0] with matrix, distortions, ...)")
    meta = data.get("metadata", {})
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: metadata must be a table")
    meta = dict(meta)
    points = meta.pop("points", None)
    for k in list(meta):
        v = meta[k]
        if not isinstance(v, (str, int, float, bool)):
            warnings.warn(
                f"{path}: [metadata].{k} is a {type(v).__name__}, which a rig's metadata "
                "cannot hold (str, int, float or bool); it is dropped",
                stacklevel=3,
            )
            del meta[k]
    return _rig(path, cameras, points, meta, "[metadata].points")


def _floats_at(path, key: str, value, n: int) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        a = None
    if a is None or a.size != n or not np.all(np.isfinite(a)):
        raise ValueError(f"{path}: {key} must be {n} finite numbers, got {value!r}")
    return a


def _matrix_at(path, key: str, value) -> np.ndarray:
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: {key} must be a 3 x 3 matrix of numbers") from None
    if a.shape != (3, 3):
        raise ValueError(f"{path}: {key} must be 3 x 3, got shape {a.shape}")
    return a


# OpenCV FileStorage YAML.

_YAML_KEYS = {"K": "K_{}", "dist": "dist_{}", "R": "R_{}", "t": "T_{}", "size": "image_size_{}",
              "std": "std_{}", "rms_px": "rms_px_{}", "status": "status_{}",
              "name": "camera_names[{}]"}  # fmt: skip


_FS_CHUNK = 1000
"""Longest string written to FileStorage in one piece (it refuses a few thousand characters,
counting its escapes)."""


def _fs_string_ok(s: str) -> bool:
    """Whether `cv2.FileStorage` YAML reads `s` back as the same string (it reads `true`,
    `false` and `null` as numbers, strips outer white space and surrounding quotes, and
    refuses long strings)."""
    return (
        0 < len(s) <= _FS_CHUNK
        and s == s.strip()
        and s not in ("true", "false", "null")
        and not (len(s) >= 2 and s[0] == s[-1] and s[0] in "'\"")
        and "\n" not in s
    )


def _write_yaml(path: Path, rig: Rig) -> None:
    import cv2

    for i, c in enumerate(rig.cameras):
        for field, value in (("name", c.name), ("status", c.status)):
            if value is not None and not _fs_string_ok(value):
                raise ValueError(
                    f"camera {i} ({c.name!r}): OpenCV FileStorage cannot store the {field} "
                    f"{value!r} as written (true, false, null, outer white space, quotes, "
                    "line breaks or over 1000 characters); rename it"
                )
    fs = open_storage(path, write=True)
    try:
        fs.writeComment("Camera rig written by jaxcal. Poses camera-from-world: x_cam = R_i")
        fs.writeComment("x_world + T_i; pixels as OpenCV; dist_i: k1 k2 p1 p2 k3; std_i: 1-sigma")
        fs.writeComment("values (rx, ry, rz in degrees); rms_px_i in pixels.")
        fs.write("nCameras", len(rig.cameras))
        fs.startWriteStruct("camera_names", cv2.FileNode_SEQ)
        for c in rig.cameras:
            fs.write("", c.name)
        fs.endWriteStruct()
        for i, c in enumerate(rig.cameras):
            fs.startWriteStruct(f"image_size_{i}", cv2.FileNode_SEQ | cv2.FileNode_FLOW)
            fs.write("", int(c.size[0]))
            fs.write("", int(c.size[1]))
            fs.endWriteStruct()
            fs.write(f"K_{i}", np.ascontiguousarray(c.K))
            fs.write(f"dist_{i}", np.ascontiguousarray(c.dist[None]))
            fs.write(f"R_{i}", np.ascontiguousarray(c.R))
            fs.write(f"T_{i}", np.ascontiguousarray(c.t[:, None]))
            if c.std:
                fs.startWriteStruct(f"std_{i}", cv2.FileNode_MAP)
                for k, v in c.std.items():
                    fs.write(k, float(v))
                fs.endWriteStruct()
            if c.rms_px is not None:
                fs.write(f"rms_px_{i}", float(c.rms_px))
            if c.status is not None:
                fs.write(f"status_{i}", c.status)
        if rig.points is not None:
            fs.write("points", np.ascontiguousarray(rig.points))
        if rig.metadata:
            text = json.dumps(rig.metadata)
            if len(text) <= _FS_CHUNK:
                fs.write("metadata_json", text)
            else:  # FileStorage refuses long strings: a sequence of pieces, to be joined
                fs.startWriteStruct("metadata_json", cv2.FileNode_SEQ)
                for k in range(0, len(text), _FS_CHUNK):
                    fs.write("", text[k : k + _FS_CHUNK])
                fs.endWriteStruct()
    finally:
        fs.release()


def _read_yaml(path: Path) -> Rig:
    fs = open_storage(path)
    try:
        if not fs.root().isMap():
            raise ValueError(f"{path}: not an OpenCV FileStorage map of keys")
        return _yaml_rig(path, fs)
    finally:
        fs.release()


def _yaml_rig(path: Path, fs) -> Rig:
    def node(key):
        n = fs.getNode(key)
        return None if n.empty() or n.isNone() else n

    def need(key):
        n = node(key)
        if n is None:
            raise ValueError(f"{path}: missing key {key!r}")
        return n

    def matrix(key, empty_ok=False):
        n = need(key)
        try:
            value = n.mat() if n.isMap() else None
        except Exception:  # cv2.error for a map that is not a matrix
            value = None
        if value is None and empty_ok and n.isMap() and n.getNode("rows").real() == 0:
            return np.zeros((0, int(n.getNode("cols").real())))
        if value is None:
            raise ValueError(f"{path}: {key} must be an !!opencv-matrix")
        return np.asarray(value, dtype=np.float64)

    def real(key):
        n = node(key)
        if n is None:
            return None
        if not (n.isReal() or n.isInt()):
            raise ValueError(f"{path}: {key} must be a number")
        return float(n.real())

    def string(key):
        n = node(key)
        if n is None:
            return None
        if not n.isString():
            raise ValueError(f"{path}: {key} must be a string")
        return n.string()

    count = node("nCameras")
    if count is not None:
        if not count.isInt() or count.real() < 1:
            raise ValueError(f"{path}: nCameras must be a positive integer")
        n = int(count.real())
    else:
        n = 0
        while node(f"K_{n}") is not None:
            n += 1
        if n == 0:
            raise ValueError(f"{path}: missing key 'K_0' (and no nCameras)")
    names = [f"cam_{i}" for i in range(n)]
    seq = node("camera_names")
    if seq is not None:
        if not seq.isSeq() or seq.size() != n:
            raise ValueError(f"{path}: camera_names must be a sequence of {n} strings")
        for i in range(n):
            if not seq.at(i).isString():
                raise ValueError(f"{path}: camera_names[{i}] must be a string")
            names[i] = seq.at(i).string()
    cameras = []
    for i in range(n):
        size_node = need(f"image_size_{i}")
        if (
            not size_node.isSeq()
            or size_node.size() != 2
            or not all(size_node.at(j).isInt() for j in range(2))
        ):
            raise ValueError(f"{path}: image_size_{i} must be a sequence [width, height] of ints")
        size = (int(size_node.at(0).real()), int(size_node.at(1).real()))
        std = None
        std_node = node(f"std_{i}")
        if std_node is not None:
            if not std_node.isMap():
                raise ValueError(f"{path}: std_{i} must be a map of name: 1-sigma value")
            std = {}
            for k in std_node.keys():
                child = std_node.getNode(k)
                if not (child.isReal() or child.isInt()):
                    raise ValueError(f"{path}: std_{i}.{k} must be a number")
                std[k] = float(child.real())
        keys = {f: k.format(i) for f, k in _YAML_KEYS.items()}
        cameras.append(
            _camera(
                path,
                "",
                keys,
                name=names[i],
                size=size,
                K=_matrix_at(path, f"K_{i}", matrix(f"K_{i}")),
                dist=_coefficients(path, f"dist_{i}", matrix(f"dist_{i}"), stacklevel=5),
                R=_matrix_at(path, f"R_{i}", matrix(f"R_{i}")),
                t=_floats_at(path, f"T_{i}", matrix(f"T_{i}"), 3),
                std=std,
                rms_px=real(f"rms_px_{i}"),
                status=string(f"status_{i}"),
            )
        )
    points = matrix("points", empty_ok=True) if node("points") is not None else None
    metadata = {}
    text = node("metadata_json")
    if text is not None:
        pieces = [text.at(k) for k in range(text.size())] if text.isSeq() else [text]
        if not all(piece.isString() for piece in pieces):
            raise ValueError(f"{path}: metadata_json must be a string (or a sequence of them)")
        text = "".join(piece.string() for piece in pieces)
        try:
            metadata = json.loads(text)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path}: metadata_json is not JSON: {error}") from None
        if not isinstance(metadata, dict):
            raise ValueError(f"{path}: metadata_json must hold a JSON object")
    return _rig(path, cameras, points, metadata)


# JSON.


def _json_text(value, indent: str = "") -> str:
    """JSON with lists of numbers (a matrix row, a point) on one line."""
    inner = indent + "  "
    if isinstance(value, dict):
        if not value:
            return "{}"
        items = [f"{inner}{json.dumps(k)}: {_json_text(v, inner)}" for k, v in value.items()]
        return "{\n" + ",\n".join(items) + "\n" + indent + "}"
    if isinstance(value, list):
        if not value:
            return "[]"
        if all(not isinstance(v, (list, dict)) for v in value):
            return json.dumps(value)
        return "[\n" + ",\n".join(inner + _json_text(v, inner) for v in value) + "\n" + indent + "]"
    return json.dumps(value)


def _write_json(path: Path, rig: Rig) -> None:
    cameras = [
        {
            "name": c.name,
            "size": list(c.size),
            "K": c.K.tolist(),
            "dist": c.dist.tolist(),
            "R": c.R.tolist(),
            "t": c.t.tolist(),
            "std": dict(c.std),
            "rms_px": c.rms_px,
            "status": c.status,
        }
        for c in rig.cameras
    ]
    data = {"cameras": cameras}
    if rig.points is not None:
        data["points"] = rig.points.tolist()
    data["metadata"] = dict(rig.metadata)
    path.write_text(_json_text(data) + "\n", encoding="utf-8")


def _read_json(path: Path) -> Rig:
    data = read_json_object(path, "rig file")
    entries = _need(path, data, "cameras")
    if not isinstance(entries, list) or not entries:
        raise ValueError(f"{path}: cameras must be a non-empty list of objects")
    cameras = []
    for i, entry in enumerate(entries):
        where = f"cameras[{i}]."
        if not isinstance(entry, dict):
            raise ValueError(f"{path}: cameras[{i}] must be an object")
        fields = {
            k: _need(path, entry, k, f"cameras[{i}] ")
            for k in ("name", "size", "K", "dist", "R", "t")
        }
        fields["K"] = _matrix_at(path, where + "K", fields["K"])
        fields["R"] = _matrix_at(path, where + "R", fields["R"])
        cameras.append(
            _camera(
                path,
                where,
                {},
                **fields,
                std=entry.get("std"),
                rms_px=entry.get("rms_px"),
                status=entry.get("status"),
            )
        )
    metadata = data.get("metadata")
    if metadata is not None and not isinstance(metadata, dict):
        raise ValueError(f"{path}: metadata must be an object")
    return _rig(path, cameras, data.get("points"), metadata)


# COLMAP text model.


def rotation_to_quaternion(R) -> np.ndarray:
    """The unit Hamilton quaternion `(w, x, y, z)`, `w ≥ 0`, of a rotation matrix (Shepperd's
    method: the largest of the four squared components is taken first, for accuracy).

    **Arguments:**

    - `R`: `(3, 3)` rotation.

    **Returns:** `(4,)` quaternion, w first (COLMAP's and Eigen's order).
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.trace(R)
    diag = np.diag(R)
    k = int(np.argmax([t, *diag]))
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + t, 0.0))
        q = np.array(
            [s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
        )
    else:
        i = k - 1
        j, m = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[m, m], 0.0))
        q = np.empty(4)
        q[0] = (R[m, j] - R[j, m]) / s
        q[1 + i] = s / 4
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + m] = (R[m, i] + R[i, m]) / s
    q /= np.linalg.norm(q)
    return -q if q[0] < 0 else q


def quaternion_to_rotation(q) -> np.ndarray:
    """The rotation matrix of a Hamilton quaternion `(w, x, y, z)` (normalised first).

    **Arguments:**

    - `q`: `(4,)` quaternion, w first, not zero.

    **Returns:** `(3, 3)` rotation; for COLMAP's `images.txt`, the world-to-camera `R`.
    """
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n == 0:
        raise ValueError(f"quaternion must be finite and non-zero, got {q.tolist()}")
    w, x, y, z = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


_COLMAP_MODELS = {
    # name: (number of parameters, its fx, fy, cx, cy, [k1, k2, p1, p2, k3, ...])
    "SIMPLE_PINHOLE": (3, lambda p: (p[0], p[0], p[1], p[2], [0.0] * 4)),
    "PINHOLE": (4, lambda p: (p[0], p[1], p[2], p[3], [0.0] * 4)),
    "SIMPLE_RADIAL": (4, lambda p: (p[0], p[0], p[1], p[2], [p[3], 0.0, 0.0, 0.0])),
    "RADIAL": (5, lambda p: (p[0], p[0], p[1], p[2], [p[3], p[4], 0.0, 0.0])),
    "OPENCV": (8, lambda p: (p[0], p[1], p[2], p[3], list(p[4:8]))),
    "FULL_OPENCV": (12, lambda p: (p[0], p[1], p[2], p[3], list(p[4:12]))),
}


def _write_colmap(folder: Path, rig: Rig) -> None:
    for i, c in enumerate(rig.cameras):
        if any(ch.isspace() for ch in c.name):
            raise ValueError(
                f"camera {i} ({c.name!r}): COLMAP's images.txt cannot hold a NAME with white "
                "space; rename it"
            )
    cam_lines, image_lines = [], []
    for i, c in enumerate(rig.cameras, 1):
        K, d = c.K, c.dist
        if K[0, 1] != 0:
            warnings.warn(
                f"camera {c.name!r}: skew = {K[0, 1]:g} px cannot be represented in COLMAP's "
                f"OPENCV model (no skew); {folder} is written without it",
                stacklevel=3,
            )
        cx, cy = K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET
        params = [K[0, 0], K[1, 1], cx, cy, *d[:4]]
        model = "OPENCV"
        if d[4] != 0:
            model, params = "FULL_OPENCV", [*params, d[4], 0.0, 0.0, 0.0]
        w, h = c.size
        cam_lines.append(f"{i} {model} {w} {h} " + " ".join(repr(float(p)) for p in params))
        q = rotation_to_quaternion(c.R)
        pose = " ".join(repr(float(v)) for v in (*q, *c.t))
        image_lines += [f"{i} {pose} {i} {c.name}", ""]
    extra = {
        "cameras": [{"std": c.std, "rms_px": c.rms_px, "status": c.status} for c in rig.cameras],
        "points": None if rig.points is None else rig.points.tolist(),
        "metadata": rig.metadata,
    }
    n = len(rig.cameras)
    (folder / "cameras.txt").write_text(
        "\n".join(
            [
                "# Camera list with one line of data per camera:",
                "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
                f"# Number of cameras: {n}",
                "# Written by jaxcal: COLMAP pixels (cx, cy = OpenCV u0, v0 + 0.5); no skew.",
                *cam_lines,
            ]
        )
        + "\n",
        encoding="utf-8",
    )
    (folder / "images.txt").write_text(
        "\n".join(
            [
                "# Image list with two lines of data per image:",
                "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
                "#   POINTS2D[] as (X, Y, POINT3D_ID)",
                f"# Number of images: {n}, mean observations per image: 0",
                "# Written by jaxcal: one image per rig camera, world-to-camera poses.",
                "# jaxcal " + json.dumps(extra, separators=(",", ":")),
                *image_lines,
            ]
        )
        + "\n",
        encoding="utf-8",
    )
    (folder / "points3D.txt").write_text(
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0, mean track length: 0\n",
        encoding="utf-8",
    )


def _colmap_text(path: Path) -> str:
    if not path.is_file():
        hint = ""
        if path.with_suffix(".bin").is_file():
            hint = " (a binary model: convert it with `colmap model_converter --output_type TXT`)"
        raise FileNotFoundError(f"{path}: no such COLMAP file{hint}")
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise ValueError(f"{path}: not a COLMAP text file: {error}") from None


def _read_colmap(folder: Path) -> Rig:
    cameras_path, images_path = folder / "cameras.txt", folder / "images.txt"
    intrinsics = {}
    for number, line in enumerate(_colmap_text(cameras_path).splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{cameras_path}, line {number}"
        camera_id, model, w, h, params, unpack = colmap_camera_line(where, line, _COLMAP_MODELS)
        fx, fy, cx, cy, coeffs = unpack(params)
        K = [[fx, 0.0, cx - COLMAP_PIXEL_OFFSET], [0.0, fy, cy - COLMAP_PIXEL_OFFSET], [0, 0, 1.0]]
        if model == "FULL_OPENCV":  # k1 k2 p1 p2 k3 k4 k5 k6: OpenCV's order already
            dist = _coefficients(where, "PARAMS", coeffs, stacklevel=4)
        else:
            dist = coeffs
        intrinsics[camera_id] = (where, (w, h), K, dist)

    extra, images, expect_points = {}, [], False
    for number, raw in enumerate(_colmap_text(images_path).splitlines(), 1):
        line = raw.strip()
        if line.startswith("# jaxcal "):
            try:
                extra = json.loads(line[len("# jaxcal ") :])
            except json.JSONDecodeError as error:
                raise ValueError(
                    f"{images_path}, line {number}: bad jaxcal comment: {error}"
                ) from None
            continue
        if line.startswith("#"):
            continue
        if expect_points:  # the POINTS2D line that follows every image line, maybe empty
            expect_points = False
            continue
        if not line:
            continue
        images.append((number, line))
        expect_points = True
    if not images:
        raise ValueError(
            f"{images_path}: no image line (IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME)"
        )
    if not isinstance(extra, dict):
        extra = {}
    extra_cameras = extra.get("cameras") or []
    cameras = []
    for index, (number, line) in enumerate(images):
        where = f"{images_path}, line {number}"
        fields = line.split()
        if len(fields) < 10:
            raise ValueError(
                f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {line!r}"
            )
        try:
            pose = [float(v) for v in fields[1:8]]
            camera_id = int(fields[8])
        except ValueError:
            raise ValueError(
                f"{where}: QW ... TZ must be numbers and CAMERA_ID an integer"
            ) from None
        if not all(math.isfinite(v) for v in pose):
            raise ValueError(f"{where}: QW ... TZ must be finite, got {pose}")
        if camera_id not in intrinsics:
            raise ValueError(f"{where}: CAMERA_ID {camera_id} is not in {cameras_path}")
        try:
            R = quaternion_to_rotation(pose[:4])
        except ValueError as error:
            raise ValueError(f"{where}: QW QX QY QZ: {error}") from None
        cam_where, size, K, dist = intrinsics[camera_id]
        more = extra_cameras[index] if index < len(extra_cameras) else {}
        more = more if isinstance(more, dict) else {}
        name = " ".join(fields[9:])
        try:
            cameras.append(
                RigCamera(
                    name,
                    size,
                    K,
                    dist,
                    R,
                    pose[4:],
                    std=more.get("std") or None,
                    rms_px=more.get("rms_px"),
                    status=more.get("status"),
                )
            )
        except _FieldError as error:
            at = cam_where if error.field in ("size", "K", "dist") else where
            raise ValueError(f"{at}: {error}") from None
    return _rig(images_path, cameras, extra.get("points"), extra.get("metadata") or {})
