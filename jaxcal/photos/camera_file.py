"""Camera files: one camera's intrinsics as OpenCV YAML, JSON or a COLMAP `cameras.txt`.

Pixels follow OpenCV and jaxcal (x right, y down, origin at the centre of the top-left pixel)
in `Camera` and in the YAML and JSON files. COLMAP puts the origin at the top-left corner of
the top-left pixel, whose centre is at (0.5, 0.5) ("COLMAP uses the convention that the upper
left image corner has coordinate (0, 0) and the center of the upper left most pixel has
coordinate (0.5, 0.5)", colmap/doc/database.rst), so a COLMAP file holds `cx = u0 + 0.5`,
`cy = v0 + 0.5`, and reading one subtracts the 0.5 again.

**Formats** (chosen by the extension, or by `format=`):

- `"yaml"` (`.yaml`, `.yml`): OpenCV `FileStorage` YAML, written by `cv2.FileStorage` itself
  and read back by `cv2.FileStorage(path, cv2.FILE_STORAGE_READ)`. Keys: `image_width`,
  `image_height` (int, pixels), `camera_matrix` (3 × 3, double, with the skew in `[0, 1]`),
  `distortion_coefficients` (1 × 5, double: `k1 k2 0 0 0`, OpenCV's order `k1 k2 p1 p2 k3`),
  then, when known, one `std_<name>` real per estimated parameter (`std_fx`, `std_fy`,
  `std_skew`, `std_u0`, `std_v0` in pixels, `std_k1`, `std_k2` dimensionless: 1-σ values),
  `rms_px` (real, the RMS contour residual in pixels) and a `metadata` map. OpenCV's own
  functions (`projectPoints`, `undistortPoints`) ignore `camera_matrix[0, 1]`.
- `"json"` (`.json`): the same keys and values in one JSON object (`camera_matrix` as a list
  of 3 rows, `distortion_coefficients` as a list of 5), indented, floats written exactly.
- `"colmap"` (`.txt`): COLMAP's `cameras.txt`: comment lines, then `1 OPENCV WIDTH HEIGHT fx fy
  cx cy k1 k2 p1 p2` with `p1 = p2 = 0` and the +0.5 shift above. COLMAP has no skew. The 1-σ
  values, `rms_px` and the metadata go in a comment line `# jaxcal {...}` (JSON) that COLMAP
  ignores and `load_camera` reads. Reading also accepts the SIMPLE_PINHOLE, PINHOLE,
  SIMPLE_RADIAL and RADIAL models, and takes the first camera line of the file.

Values the file or the model cannot hold raise no error but warn, naming the value: a non-zero
skew written to COLMAP, and tangential or higher-order coefficients read from a file (jaxcal's
model is radial `k1, k2` only); they are dropped.
"""

import json
import math
import os
import re
import warnings
from pathlib import Path

import equinox as eqx
import numpy as np

from .._parameters import PARAMETER_NAMES
from .._status import status_name

FORMATS = ("yaml", "json", "colmap")
_EXTENSIONS = {".yaml": "yaml", ".yml": "yaml", ".json": "json", ".txt": "colmap"}
_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_-]*$")
_DIST_NAMES = ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6", "s1", "s2", "s3", "s4", "tx", "ty")


def _matrix(value) -> np.ndarray:
    K = np.array(value, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must have shape (3, 3), got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise ValueError(f"K must be finite, got {K.tolist()}")
    if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise ValueError(f"K must be [[fx, s, u0], [0, fy, v0], [0, 0, 1]], got {K.tolist()}")
    return K


def _dist(value) -> np.ndarray:
    d = np.array(value, dtype=np.float64)
    if d.shape != (2,) or not np.all(np.isfinite(d)):
        raise ValueError(f"dist must be two finite numbers (k1, k2), got {d.tolist()}")
    return d


def _size(value) -> tuple[int, int]:
    size = tuple(np.asarray(value).tolist()) if not isinstance(value, tuple) else value
    if len(size) != 2 or any(float(x) != int(x) or int(x) <= 0 for x in size):
        raise ValueError(f"image_size must be two positive integers (width, height), got {value}")
    return int(size[0]), int(size[1])


def _std(value) -> dict[str, float]:
    std = {str(k): float(v) for k, v in dict(value).items()}
    unknown = sorted(set(std) - set(PARAMETER_NAMES))
    if unknown:
        raise ValueError(f"std names must be among {PARAMETER_NAMES}, got {unknown}")
    return {k: std[k] for k in PARAMETER_NAMES if k in std}


def _metadata(value) -> dict[str, str | int | float]:
    meta = dict(value)
    for k, v in meta.items():
        if not isinstance(k, str) or not _KEY.match(k):
            raise ValueError(
                f"metadata key {k!r} must be letters, digits, '_' or '-' (starting with a "
                "letter or '_'), as OpenCV FileStorage requires"
            )
        if isinstance(v, bool) or not isinstance(v, (str, int, float)):
            raise ValueError(f"metadata[{k!r}] must be a str, int or float, got {type(v).__name__}")
    return meta


def _rms(value) -> float | None:
    return None if value is None else float(value)


class Camera(eqx.Module):
    """One camera's intrinsics as stored in a camera file (NumPy float64, not traced).

    Pixels follow OpenCV (x right, y down, origin at the centre of the top-left pixel).
    """

    K: np.ndarray = eqx.field(converter=_matrix)
    """`(3, 3)` intrinsics `[[fx, s, u0], [0, fy, v0], [0, 0, 1]]` in pixels."""
    image_size: tuple[int, int] = eqx.field(converter=_size)
    """`(width, height)` of the images in pixels."""
    dist: np.ndarray = eqx.field(converter=_dist, default=(0.0, 0.0))
    """`(2,)` radial distortion `(k1, k2)`, OpenCV's model, dimensionless."""
    std: dict[str, float] = eqx.field(converter=_std, default_factory=dict)
    """1-σ standard deviations of the estimated parameters, keyed by "fx", "fy", "skew", "u0",
    "v0" (pixels), "k1", "k2"; empty when unknown."""
    rms_px: float | None = eqx.field(converter=_rms, default=None)
    """RMS contour residual of the calibration in pixels, when known."""
    metadata: dict[str, str | int | float] = eqx.field(converter=_metadata, default_factory=dict)
    """Free-form notes: keys of letters, digits, `_`, `-`; values str, int or float."""

    @classmethod
    def from_calibration(cls, calibration, image_size, *, metadata=None) -> "Camera":
        """The camera of a `Calibration` (from `calibrate`: one rig, no batch axis).

        **Arguments:**

        - `calibration`: a `jaxcal.Calibration`.
        - `image_size`: `(width, height)` in pixels.
        - `metadata`: extra notes; `status` (the status name) is added unless given.
        """
        K = np.asarray(calibration.K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(
                f"calibration must be of one rig (K of shape (3, 3)), got K of shape {K.shape}; "
                "index a calibrate_batch result first"
            )
        status = calibration.status
        name = getattr(status, "name", None) or status_name(int(np.asarray(status)))
        meta = {"status": name, **(metadata or {})}
        return cls(
            K=K,
            image_size=image_size,
            dist=np.asarray(calibration.dist, dtype=np.float64),
            std={k: float(np.asarray(v)) for k, v in calibration.std.items()},
            rms_px=float(np.asarray(calibration.rms_px)),
            metadata=meta,
        )

    @property
    def parameters(self) -> dict[str, float]:
        """`fx, fy, skew, u0, v0` (pixels) and `k1, k2`, by name."""
        K, d = self.K, self.dist
        values = (K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2], d[0], d[1])
        return {n: float(v) for n, v in zip(PARAMETER_NAMES, values, strict=True)}


def _format(path: Path, format: str | None) -> str:
    if format is not None:
        if format not in FORMATS:
            raise ValueError(f"format must be one of {FORMATS}, got {format!r}")
        return format
    try:
        return _EXTENSIONS[path.suffix.lower()]
    except KeyError:
        raise ValueError(
            f"{path}: cannot tell the camera file format from the extension {path.suffix!r}; "
            f"use .yaml/.yml, .json or .txt (COLMAP), or pass format= one of {FORMATS}"
        ) from None


def save_camera(path: str | os.PathLike, camera: Camera, *, format: str | None = None) -> Path:
    """Write `camera` to `path` as OpenCV YAML, JSON or COLMAP `cameras.txt` (module docstring).

    **Arguments:**

    - `path`: the file to write (overwritten); its extension chooses the format unless `format`.
    - `camera`: a `Camera`.
    - `format`: `"yaml"`, `"json"` or `"colmap"`, or None for the extension's.

    **Returns:** the path written.

    **Warns:** `UserWarning` naming the skew when it is non-zero and the format is COLMAP.
    """
    path = Path(path)
    fmt = _format(path, format)
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a jaxcal Camera, got {type(camera).__name__}")
    if not path.parent.is_dir():
        raise ValueError(f"{path}: the folder {path.parent} does not exist")
    {"yaml": _write_yaml, "json": _write_json, "colmap": _write_colmap}[fmt](path, camera)
    return path


def load_camera(path: str | os.PathLike, *, format: str | None = None) -> Camera:
    """Read a camera file written by `save_camera` (or by OpenCV or COLMAP).

    **Arguments:**

    - `path`: the file; its extension chooses the format unless `format`.
    - `format`: `"yaml"`, `"json"` or `"colmap"`, or None for the extension's.

    **Returns:** a `Camera`, in OpenCV's pixel convention whatever the format.

    **Raises:** `FileNotFoundError` when `path` does not exist; `ValueError` naming the path and
    the key (or line) for a malformed file or a missing key.

    **Warns:** `UserWarning` naming any non-zero distortion coefficient other than `k1, k2`.
    """
    path = Path(path)
    fmt = _format(path, format)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such camera file")
    return {"yaml": _read_yaml, "json": _read_json, "colmap": _read_colmap}[fmt](path)


# The fields of YAML and JSON, in order: one mapping, two encodings.


def _fields(camera: Camera) -> dict:
    w, h = camera.image_size
    fields = {
        "image_width": w,
        "image_height": h,
        "camera_matrix": camera.K,
        "distortion_coefficients": np.concatenate([camera.dist, np.zeros(3)])[None],
    }
    fields.update({f"std_{k}": v for k, v in camera.std.items()})
    if camera.rms_px is not None:
        fields["rms_px"] = camera.rms_px
    if camera.metadata:
        fields["metadata"] = dict(camera.metadata)
    return fields


def _camera(path: Path, get) -> Camera:
    """A `Camera` from a file's fields; `get(key, kind)` returns the value or None if absent,
    kind among "int", "real", "matrix", "map"; it raises ValueError for a value of another
    kind."""

    def need(key, kind):
        value = get(key, kind)
        if value is None:
            raise ValueError(f"{path}: missing key {key!r}")
        return value

    K = np.asarray(need("camera_matrix", "matrix"), dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{path}: camera_matrix must be 3 x 3, got shape {K.shape}")
    coeffs = np.asarray(need("distortion_coefficients", "matrix"), dtype=np.float64).ravel()
    if coeffs.size not in (4, 5, 8, 12, 14):
        raise ValueError(
            f"{path}: distortion_coefficients must have 4, 5, 8, 12 or 14 values (OpenCV), "
            f"got {coeffs.size}"
        )
    size = (need("image_width", "int"), need("image_height", "int"))
    std = {}
    for name in PARAMETER_NAMES:
        value = get(f"std_{name}", "real")
        if value is not None:
            std[name] = value
    metadata = get("metadata", "map") or {}
    try:
        return Camera(
            K=K,
            image_size=size,
            dist=_radial(path, coeffs, stacklevel=5),
            std=std,
            rms_px=get("rms_px", "real"),
            metadata=metadata,
        )
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from None


def _radial(path: Path, coeffs: np.ndarray, stacklevel: int) -> np.ndarray:
    """k1, k2 of OpenCV's distortion vector, warning about any other non-zero coefficient
    (`stacklevel` points the warning at the caller of `load_camera`)."""
    warn_dropped(f"{path}", coeffs, 2, "jaxcal's model is radial k1, k2 only", stacklevel)
    return coeffs[:2]


def warn_dropped(where: str, coeffs: np.ndarray, kept: int, model: str, stacklevel: int) -> None:
    """Warn about every non-zero one of OpenCV's distortion coefficients `coeffs` past the
    first `kept`, which `model` cannot represent (`stacklevel` as `warnings.warn`'s, counted
    from the caller of this function)."""
    for name, value in zip(_DIST_NAMES[kept:], coeffs[kept:], strict=False):
        if value != 0:
            warnings.warn(
                f"{where}: distortion coefficient {name} = {value:g} cannot be represented "
                f"({model}); it is dropped",
                stacklevel=stacklevel + 1,
            )


def _write_yaml(path: Path, camera: Camera) -> None:
    import cv2

    fs = open_storage(path, write=True)
    try:
        fs.writeComment("Camera intrinsics written by jaxcal; pixels as OpenCV (origin at the")
        fs.writeComment("centre of the top-left pixel). std_*: 1-sigma values; rms_px: RMS")
        fs.writeComment("contour residual in pixels. distortion: k1 k2 p1 p2 k3.")
        for key, value in _fields(camera).items():
            if key == "metadata":
                fs.startWriteStruct("metadata", cv2.FileNode_MAP)
                for k, v in value.items():
                    fs.write(k, v)
                fs.endWriteStruct()
            else:
                fs.write(key, value)
    finally:
        fs.release()


def open_storage(path: Path, *, write: bool = False):
    """`cv2.FileStorage` of `path` for reading (or writing YAML); `ValueError` naming the path
    when OpenCV cannot open it."""
    import cv2

    if write:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
        if not fs.isOpened():
            raise ValueError(f"{path}: cannot open for writing")
        return fs
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as error:
        cause = getattr(error, "__cause__", None) or error
        message = str(cause).strip().splitlines()[-1] if str(cause).strip() else repr(cause)
        raise ValueError(f"{path}: not an OpenCV FileStorage file: {message}") from None
    if not fs.isOpened():
        raise ValueError(f"{path}: not an OpenCV FileStorage file")
    return fs


def _read_yaml(path: Path) -> Camera:
    fs = open_storage(path)
    try:
        root = fs.root()
        if not root.isMap():
            raise ValueError(f"{path}: not an OpenCV FileStorage map of keys")

        def get(key, kind):
            node = fs.getNode(key)
            if node.empty() or node.isNone():
                return None
            return _node_value(path, key, node, kind)

        return _camera(path, get)
    finally:
        fs.release()


def _node_value(path: Path, key: str, node, kind: str):
    import cv2

    if kind == "int":
        if not node.isInt():
            raise ValueError(f"{path}: {key} must be an integer")
        return int(node.real())
    if kind == "real":
        if not (node.isReal() or node.isInt()):
            raise ValueError(f"{path}: {key} must be a number")
        return float(node.real())
    if kind == "matrix":
        try:
            value = node.mat() if node.isMap() else None
        except cv2.error:
            value = None
        if value is None:
            raise ValueError(f"{path}: {key} must be an !!opencv-matrix")
        return value
    if not node.isMap():
        raise ValueError(f"{path}: {key} must be a map")
    meta = {}
    for k in node.keys():
        child = node.getNode(k)
        if child.isString():
            meta[k] = child.string()
        elif child.isInt():
            meta[k] = int(child.real())
        elif child.isReal():
            meta[k] = float(child.real())
        else:
            raise ValueError(f"{path}: {key}.{k} must be a string or a number")
    return meta


def _write_json(path: Path, camera: Camera) -> None:
    fields = _fields(camera)
    fields["camera_matrix"] = fields["camera_matrix"].tolist()
    fields["distortion_coefficients"] = fields["distortion_coefficients"][0].tolist()
    # One matrix row a line: json.dumps(indent=...) would put every number on its own line.
    items = []
    for key, value in fields.items():
        if key == "camera_matrix":
            rows = ",\n    ".join(json.dumps(row) for row in value)
            text = f"[\n    {rows}\n  ]"
        elif key == "metadata":
            text = json.dumps(value, indent=2).replace("\n", "\n  ")
        else:
            text = json.dumps(value)
        items.append(f"  {json.dumps(key)}: {text}")
    path.write_text("{\n" + ",\n".join(items) + "\n}\n", encoding="utf-8")


def read_json_object(path: Path, what: str) -> dict:
    """The JSON object in `path`; `ValueError` naming the path and `what` the file should be
    (e.g. "camera file") when it is not JSON or not an object."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: not a JSON {what}: {error}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: not a JSON {what}: the top level must be an object")
    return data


def _read_json(path: Path) -> Camera:
    data = read_json_object(path, "camera file")

    def get(key, kind):
        value = data.get(key)
        if value is None:
            return None
        if kind == "int":
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif kind == "real":
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        elif kind == "map":
            ok = isinstance(value, dict)
        else:
            try:
                value = np.array(value, dtype=np.float64)
                ok = value.ndim in (1, 2)
            except (TypeError, ValueError):
                ok = False
        if not ok:
            want = {"int": "an integer", "real": "a number", "map": "an object"}
            raise ValueError(f"{path}: {key} must be {want.get(kind, 'a list of numbers')}")
        return value

    return _camera(path, get)


# COLMAP


_COLMAP_MODELS = {
    # name: (number of parameters, its fx, fy, cx, cy, k1, k2 from the parameters)
    "SIMPLE_PINHOLE": (3, lambda p: (p[0], p[0], p[1], p[2], 0.0, 0.0)),
    "PINHOLE": (4, lambda p: (p[0], p[1], p[2], p[3], 0.0, 0.0)),
    "SIMPLE_RADIAL": (4, lambda p: (p[0], p[0], p[1], p[2], p[3], 0.0)),
    "RADIAL": (5, lambda p: (p[0], p[0], p[1], p[2], p[3], p[4])),
    "OPENCV": (8, lambda p: (p[0], p[1], p[2], p[3], p[4], p[5])),
}
COLMAP_PIXEL_OFFSET = 0.5
"""COLMAP's principal point minus OpenCV's (pixels): `cx = u0 + 0.5`, `cy = v0 + 0.5`."""


def _write_colmap(path: Path, camera: Camera) -> None:
    K, (k1, k2) = camera.K, camera.dist
    if K[0, 1] != 0:
        warnings.warn(
            f"skew = {K[0, 1]:g} px cannot be represented in COLMAP's OPENCV model (no skew); "
            f"{path} is written without it",
            stacklevel=3,
        )
    w, h = camera.image_size
    cx, cy = K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET
    params = [K[0, 0], K[1, 1], cx, cy, k1, k2, 0.0, 0.0]
    std = {k: v for k, v in camera.std.items() if k != "skew"}
    extra = {"std": std, "rms_px": camera.rms_px, "metadata": camera.metadata}
    lines = [
        "# Camera list with one line of data per camera:",
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
        "# Number of cameras: 1",
        "# Written by jaxcal: COLMAP pixels (cx, cy = OpenCV u0, v0 + 0.5); no skew.",
        "# jaxcal " + json.dumps(extra, separators=(",", ":")),
        f"1 OPENCV {w} {h} " + " ".join(repr(float(p)) for p in params),
    ]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def colmap_camera_line(where: str, line: str, models: dict):
    """The fields of one line of COLMAP's `cameras.txt`, `CAMERA_ID MODEL WIDTH HEIGHT
    PARAMS...`, for the camera models `models` (name → `(number of params, unpack)`).

    **Returns:** `(camera_id, model, width, height, params, unpack)`.

    **Raises:** `ValueError` naming `where` for a malformed line or an unsupported model.
    """
    fields = line.replace(",", " ").split()
    if len(fields) < 4:
        raise ValueError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {line!r}")
    model = fields[1]
    if model not in models:
        raise ValueError(f"{where}: camera model {model!r} not supported; one of {list(models)}")
    n_params, unpack = models[model]
    try:
        camera_id, w, h = int(fields[0]), int(fields[2]), int(fields[3])
        params = [float(p) for p in fields[4:]]
    except ValueError:
        raise ValueError(
            f"{where}: CAMERA_ID, WIDTH, HEIGHT must be integers and PARAMS numbers"
        ) from None
    if len(params) != n_params or not all(math.isfinite(p) for p in params):
        raise ValueError(f"{where}: {model} needs {n_params} finite parameters, got {len(params)}")
    return camera_id, model, w, h, params, unpack


def _read_colmap(path: Path) -> Camera:
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise ValueError(f"{path}: not a COLMAP cameras.txt: {error}") from None
    extra, cameras = {}, []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if line.startswith("# jaxcal "):
            try:
                extra = json.loads(line[len("# jaxcal ") :])
            except json.JSONDecodeError as error:
                raise ValueError(f"{path}, line {number}: bad jaxcal comment: {error}") from None
        elif line and not line.startswith("#"):
            cameras.append((number, line))
    if not cameras:
        raise ValueError(f"{path}: no camera line (CAMERA_ID MODEL WIDTH HEIGHT PARAMS...)")
    if len(cameras) > 1:
        warnings.warn(
            f"{path}: {len(cameras)} cameras; the first (line {cameras[0][0]}) is read",
            stacklevel=3,
        )
    number, line = cameras[0]
    where = f"{path}, line {number}"
    _, model, w, h, params, unpack = colmap_camera_line(where, line, _COLMAP_MODELS)
    if model == "OPENCV":
        _radial(path, np.array([0.0, 0.0, *params[6:8]]), stacklevel=4)
    fx, fy, cx, cy, k1, k2 = unpack(params)
    K = np.array(
        [
            [fx, 0.0, cx - COLMAP_PIXEL_OFFSET],
            [0.0, fy, cy - COLMAP_PIXEL_OFFSET],
            [0.0, 0.0, 1.0],
        ]
    )
    if not isinstance(extra, dict):
        extra = {}
    try:
        return Camera(
            K=K,
            image_size=(w, h),
            dist=(k1, k2),
            std=extra.get("std") or {},
            rms_px=extra.get("rms_px"),
            metadata=extra.get("metadata") or {},
        )
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None
