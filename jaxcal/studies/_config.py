"""Study configuration: a TOML file or dict with `[study]`, `[rig]` and `[calibrate]` tables.

```toml
[study]
rigs = 100_000        # rigs per grid point
seed = 0
chunk = 4096          # rigs per chunk (a task, a Zarr chunk, a completion marker)
dtype = "float64"     # or "float32"

[rig]                 # keyword arguments of jaxcal.synth.random_rig
n_points = 200
noise_px = [0.25, 0.5, 1.0]   # a list makes a grid axis

[calibrate]           # keyword arguments of jaxcal.calibrate_batch
method = "icp"
constraints = ["zero_skew"]
```

A list value in `[rig]` is a grid axis for the scalar parameters (`n_views`, `n_spheres`,
`n_points`, `noise_px`); for the array parameters (`K`, `dist`, `image_size`, `image_radius`,
`radii`) a grid is a list of such values (`dist = [[0, 0], [-0.2, 0.05]]`); `radii = [1, 2, 1]`
is one value, per sphere. The grid is the Cartesian product of the axes in the order written;
the study runs `rigs` rigs at every grid point. `[calibrate]` takes single values only.
"""

import itertools
import math
from pathlib import Path
from typing import Any

STUDY_DEFAULTS = {"rigs": None, "seed": 0, "chunk": 4096, "dtype": "float64"}

# [rig] parameters, the keyword arguments of `jaxcal.synth.random_rig` but `key` and `dtype`
# (the tests check them against its signature): (kind, shape) where kind "int" / "float" is a
# scalar and shape is the nesting of an array value (None: scalar; "S": a scalar or a
# per-sphere list).
RIG_SPECS = {
    "n_views": ("int", None),
    "n_spheres": ("int", None),
    "n_points": ("int", None),
    "noise_px": ("float", None),
    "K": ("float", (3, 3)),
    "dist": ("float", (2,)),
    "radii": ("float", "S"),
    "image_size": ("float", (2,)),
    "image_radius": ("float", (2,)),
}
ARRAY_RIG_PARAMS = ("K", "dist", "radii", "image_size", "image_radius")

# [calibrate] parameters, the keyword arguments of `jaxcal.calibrate_batch` (the tests check
# them against its signature) but `devices`: calibrate_batch spreads every chunk of the study
# over the local devices (results bit-identical to one device).
CALIBRATE_SPECS = {
    "method": str,
    "planes": str,
    "refine": bool,
    "distortion": bool,
    "constraints": "str_list",
    "radii": "float_list",
    "principal_point": (2,),
    "K": (3, 3),
    "chunk": int,
}


class ConfigError(ValueError):
    """A study configuration that cannot be run; the message names the key."""


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _check_array(value, shape, where: str):
    """A nested list of numbers of `shape`, as nested lists of floats."""
    if not shape:
        if not _is_number(value):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if not isinstance(value, list | tuple) or len(value) != shape[0]:
        raise ConfigError(f"{where} must be a list of shape {shape}, got {value!r}")
    return [_check_array(v, shape[1:], where) for v in value]


def _rig_value(name: str, value, where: str):
    kind, shape = RIG_SPECS[name]
    if shape is None:
        if kind == "int":
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"{where} must be a positive integer, got {value!r}")
            return value
        if not _is_number(value) or value < 0 or not math.isfinite(value):
            raise ConfigError(f"{where} must be a non-negative number, got {value!r}")
        return float(value)
    if shape == "S":
        if _is_number(value):
            return float(value)
        if isinstance(value, list) and value and all(_is_number(v) for v in value):
            return [float(v) for v in value]
        raise ConfigError(f"{where} must be a number or a list of numbers, got {value!r}")
    return _check_array(value, shape, where)


def _is_grid(name: str, value) -> bool:
    """Whether a `[rig]` value is a list of values (a grid axis) rather than one value."""
    if not isinstance(value, list):
        return False
    if name not in ARRAY_RIG_PARAMS:
        return True
    # An array value is a list; a grid of them is a list of lists (of lists, for K).
    depth = {"K": 3, "dist": 2, "image_size": 2, "image_radius": 2, "radii": 2}[name]
    inner = value
    for _ in range(depth - 1):
        if not inner or not isinstance(inner[0], list):
            return False
        inner = inner[0]
    return True if name != "radii" else any(isinstance(v, list) for v in value)


def _rig_table(table: dict) -> tuple[dict, dict]:
    """Split `[rig]` into fixed values and grid axes (name -> list of values)."""
    fixed, axes = {}, {}
    for name, value in table.items():
        if name not in RIG_SPECS:
            raise ConfigError(
                f"[rig] {name}: not a keyword argument of jaxcal.synth.random_rig "
                f"(one of {', '.join(RIG_SPECS)})"
            )
        if _is_grid(name, value):
            if not value:
                raise ConfigError(f"[rig] {name}: a grid axis needs at least one value")
            axes[name] = [_rig_value(name, v, f"[rig] {name}[{i}]") for i, v in enumerate(value)]
        else:
            fixed[name] = _rig_value(name, value, f"[rig] {name}")
    return fixed, axes


def _calibrate_table(table: dict) -> dict:
    out = {}
    for name, value in table.items():
        if name not in CALIBRATE_SPECS:
            raise ConfigError(
                f"[calibrate] {name}: not a keyword argument of jaxcal.calibrate_batch "
                f"(one of {', '.join(CALIBRATE_SPECS)})"
            )
        spec, where = CALIBRATE_SPECS[name], f"[calibrate] {name}"
        if spec is bool and not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        if spec is str and not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        if spec is int and (not isinstance(value, int) or isinstance(value, bool) or value < 1):
            raise ConfigError(f"{where} must be a positive integer, got {value!r}")
        if spec == "str_list":
            value = [value] if isinstance(value, str) else value
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise ConfigError(f"{where} must be a list of strings, got {value!r}")
            value = sorted(set(value))
        if spec == "float_list":
            if not isinstance(value, list) or not all(_is_number(v) for v in value):
                raise ConfigError(f"{where} must be a list of numbers, got {value!r}")
            value = [float(v) for v in value]
        if isinstance(spec, tuple):
            value = _check_array(value, spec, where)
        out[name] = value
    return out


def load_config(config: dict | str | Path) -> dict:
    """Validate a study configuration and fill in defaults.

    **Arguments:**

    - `config`: a dict with the tables `study`, `rig`, `calibrate`, or the path of a TOML file.

    **Returns:**

    The normalised configuration: a JSON-able dict `{"study": ..., "rig": ..., "calibrate":
    ...}` with every default filled in, equal for equal studies (it is stored with the results
    and compared on resume).

    **Raises:**

    `ConfigError` (a `ValueError`) naming the table and key.
    """
    if isinstance(config, str | Path):
        path = Path(config)
        try:
            import tomllib
        except ModuleNotFoundError:  # Python < 3.11
            import tomli as tomllib
        try:
            with open(path, "rb") as f:
                config = tomllib.load(f)
        except tomllib.TOMLDecodeError as error:
            raise ConfigError(f"{path}: not valid TOML: {error}") from error
    if not isinstance(config, dict):
        raise ConfigError(f"a study configuration is a dict or a TOML path, got {config!r}")
    unknown = set(config) - {"study", "rig", "calibrate"}
    if unknown:
        raise ConfigError(f"unknown table(s) {sorted(unknown)}: use [study], [rig], [calibrate]")
    for table in ("study", "rig", "calibrate"):
        if not isinstance(config.get(table, {}), dict):
            raise ConfigError(f"[{table}] must be a table")

    rig = config.get("rig", {})
    if set(rig) == {"fixed", "grid"} and all(isinstance(rig[k], dict) for k in rig):
        # Already normalised (load_config is idempotent): back to one [rig] table.
        config = {**config, "rig": {**rig["fixed"], **rig["grid"]}}

    study_in = dict(config.get("study", {}))
    unknown = set(study_in) - set(STUDY_DEFAULTS)
    if unknown:
        raise ConfigError(
            f"[study] {sorted(unknown)[0]}: unknown key (one of {', '.join(STUDY_DEFAULTS)})"
        )
    study = {**STUDY_DEFAULTS, **study_in}
    for key in ("rigs", "chunk"):
        v = study[key]
        if v is None:
            raise ConfigError(f"[study] {key} is required (rigs per grid point)")
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ConfigError(f"[study] {key} must be a positive integer, got {v!r}")
    if not isinstance(study["seed"], int) or isinstance(study["seed"], bool):
        raise ConfigError(f"[study] seed must be an integer, got {study['seed']!r}")
    if not 0 <= study["seed"] < 2**32:
        raise ConfigError(f"[study] seed must be in [0, 2**32), got {study['seed']!r}")
    if study["dtype"] not in ("float32", "float64"):
        raise ConfigError(f"[study] dtype must be 'float32' or 'float64', got {study['dtype']!r}")

    fixed, axes = _rig_table(config.get("rig", {}))
    calibrate = _calibrate_table(config.get("calibrate", {}))
    normalised = {
        "study": study,
        "rig": {"fixed": fixed, "grid": axes},
        "calibrate": calibrate,
    }
    for point in grid_points(normalised):
        radii = point.get("radii")
        if isinstance(radii, list) and len(radii) not in (1, point.get("n_spheres", 3)):
            raise ConfigError(
                f"[rig] radii: {len(radii)} radii for {point.get('n_spheres', 3)} spheres"
            )
    return normalised


def grid_points(config: dict) -> list[dict[str, Any]]:
    """The `random_rig` keyword arguments of every grid point, in order (the last axis
    fastest); one point when there is no grid."""
    fixed, axes = config["rig"]["fixed"], config["rig"]["grid"]
    names = list(axes)
    return [
        {**fixed, **dict(zip(names, values, strict=True))}
        for values in itertools.product(*(axes[n] for n in names))
    ]


def config_differences(stored: dict, given: dict, prefix: str = "") -> list[str]:
    """Human-readable differences between two normalised configurations."""
    out = []
    for key in sorted(set(stored) | set(given)):
        a, b = stored.get(key, "<absent>"), given.get(key, "<absent>")
        where = f"{prefix}.{key}" if prefix else key
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, where)
        elif a != b:
            out.append(f"{where}: stored {a!r}, given {b!r}")
    return out
