"""The layout of a study: its rigs, chunks and fields, and the Zarr (v3) store that holds them.

Every per-rig array has the leading dimension `rig` (all grid points one after another, `rigs`
each), chunked by the study chunk, the other dimensions whole, so that one chunk of the study
is one object per array and chunks can be written concurrently without touching each other.
`done` (dimension `chunk`, chunks of 1) marks a chunk complete; it is written after the
chunk's data. The root attributes hold the normalised configuration (`jaxcal_study`).
"""

import dataclasses
import importlib.metadata
import json
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ._config import ConfigError, config_differences, grid_points

EXTRA = 'pip install "jaxcal[studies]"'


def zarr_module():
    """`zarr` (imported here, not with jaxcal: it is in the optional `studies` extra).

    **Raises:**

    `ImportError` naming the extra when zarr is not installed.
    """
    try:
        import zarr
    except ImportError as error:
        raise ImportError(
            f"jaxcal studies need zarr (and xarray, dask to read and distribute them): {EXTRA}"
        ) from error
    return zarr


FORMAT = 1
"""Version of this layout, stored with it."""

GEN_BLOCK = 128
"""Rigs per compiled call of the rig generator (`_compute`; a segment's last block padded). On
a CPU, blocks of 64-256 rigs generate 1.6x faster than 512 and 3x faster than 4096. The block
size sets the last bits of the generated rigs, so it is stored with the study and checked on
resume."""


class Field(NamedTuple):
    """One per-rig array: its shape after the rig axis, dtype and dimension names."""

    shape: tuple[int, ...]
    dtype: str
    dims: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Plan:
    """What a study computes, derived from its normalised configuration. Picklable (it is sent
    to Dask workers)."""

    config: dict
    grid: list
    grid_axes: tuple[str, ...]
    std_names: tuple[str, ...]

    @classmethod
    def make(cls, config: dict, std_names: tuple[str, ...]) -> "Plan":
        """The plan of a normalised configuration (`load_config`); `std_names`: the
        parameters whose standard deviations `calibrate_batch` reports for it."""
        return cls(config, grid_points(config), tuple(config["rig"]["grid"]), tuple(std_names))

    @property
    def chunk(self) -> int:
        return self.config["study"]["chunk"]

    @property
    def n_rigs(self) -> int:
        return self.config["study"]["rigs"] * len(self.grid)

    @property
    def n_chunks(self) -> int:
        return -(-self.n_rigs // self.chunk)

    def chunk_range(self, c: int) -> tuple[int, int]:
        return c * self.chunk, min((c + 1) * self.chunk, self.n_rigs)

    def calibrate_kwargs(self) -> dict:
        kw = dict(self.config["calibrate"])
        if "constraints" in kw:
            kw["constraints"] = tuple(kw["constraints"])
        for name in ("radii", "principal_point", "K"):
            if name in kw:
                kw[name] = np.asarray(kw[name], self.config["study"]["dtype"])
        return kw

    @property
    def fields(self) -> dict[str, Field]:
        f = self.config["study"]["dtype"]
        fields = {
            "key": Field((2,), "uint32", ("rig", "key_word")),
            "grid_index": Field((), "int32", ("rig",)),
            "rig_index": Field((), "int64", ("rig",)),
            "K": Field((3, 3), f, ("rig", "row", "col")),
            "dist": Field((2,), f, ("rig", "k")),
            "status": Field((), "int8", ("rig",)),
            "rms_px": Field((), f, ("rig",)),
            **{f"std_{n}": Field((), f, ("rig",)) for n in self.std_names},
            "K_true": Field((3, 3), f, ("rig", "row", "col")),
            "dist_true": Field((2,), f, ("rig", "k")),
            "layout_ok": Field((), "bool", ("rig",)),
        }
        for name in self.grid_axes:
            shape = np.shape(self.grid[0][name])
            dtype = "int64" if isinstance(self.grid[0][name], int) else f
            fields[name] = Field(shape, dtype, ("rig", *(f"{name}_{i}" for i in range(len(shape)))))
        return fields


def _versions() -> dict:
    out = {}
    for name in ("jax", "jaxcal", "zarr"):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "unknown"
    return out


def summary_path(store: str | Path) -> Path:
    """Where the summary of the study in `store` is written: beside it, `study.zarr` ->
    `study_summary.json` (a file inside the store would not be part of its Zarr hierarchy)."""
    store = Path(store)
    return store.with_name(f"{store.stem}_summary.json")


def _create(store: Path, plan: Plan) -> None:
    zarr = zarr_module()
    root = zarr.open_group(store, mode="w", zarr_format=3)
    root.attrs["jaxcal_study"] = {"state": "initialising"}
    n, chunk = plan.n_rigs, plan.chunk
    for name, field in plan.fields.items():
        root.create_array(
            name,
            shape=(n, *field.shape),
            chunks=(chunk, *field.shape),
            dtype=field.dtype,
            dimension_names=field.dims,
            fill_value=0,
        )
    for name in plan.grid_axes:
        values = np.asarray([p[name] for p in plan.grid], plan.fields[name].dtype)
        dims = ("grid", *plan.fields[name].dims[1:])
        arr = root.create_array(
            f"grid_{name}", shape=values.shape, dtype=values.dtype, dimension_names=dims
        )
        arr[...] = values
    root.create_array(
        "done",
        shape=(plan.n_chunks,),
        chunks=(1,),
        dtype="bool",
        dimension_names=("chunk",),
        fill_value=False,
    )
    # Last: the configuration marks the store as initialised.
    root.attrs["jaxcal_study"] = {
        "state": "ready",
        "format": FORMAT,
        "generator_block": GEN_BLOCK,
        "config": plan.config,
        "n_rigs": plan.n_rigs,
        "n_chunks": plan.n_chunks,
        "versions": _versions(),
    }
    with warnings.catch_warnings():
        # "Consolidated metadata is not part of the Zarr v3 specification": xarray and zarr
        # read it, and it saves a listing of the store on every open.
        warnings.simplefilter("ignore", zarr.errors.ZarrUserWarning)
        zarr.consolidate_metadata(store)


def open_store(store: str | Path, plan: Plan) -> None:
    """Create the study's store, or check that an existing one holds the same study.

    **Raises:**

    `ConfigError` if `store` holds another study (the message lists the differences) or
    something that is not a study.
    """
    zarr = zarr_module()
    store = Path(store)
    if store.exists():
        try:
            root = zarr.open_group(store, mode="r")
            meta = root.attrs.get("jaxcal_study")
        except (FileNotFoundError, ValueError, KeyError, zarr.errors.GroupNotFoundError):
            meta = None
        if meta is None:
            if any(store.iterdir()):
                raise ConfigError(f"{store} exists and is not a jaxcal study store")
        elif meta.get("state") == "ready":
            layout = (meta.get("format"), meta.get("generator_block"))
            if layout != (FORMAT, GEN_BLOCK):
                raise ConfigError(
                    f"{store} was written by another version of the study runner (format, "
                    f"generator block {layout}, this one {(FORMAT, GEN_BLOCK)}): its rigs would "
                    "differ in their last bits; resume it with that version or use a new store"
                )
            stored = meta["config"]
            # JSON round trip: tuples and lists compare equal.
            given = json.loads(json.dumps(plan.config))
            diff = config_differences(stored, given)
            if diff:
                raise ConfigError(
                    f"{store} holds a study with another configuration; use a new store or "
                    "the stored configuration. Differences: " + "; ".join(diff)
                )
            return
        # An interrupted creation (no chunk was computed before it finished): start again.
    _create(store, plan)


def done_chunks(store: str | Path, plan: Plan) -> np.ndarray:
    """`(n_chunks,)` bool: which chunks are complete. A marker that cannot be read (a process
    killed while writing it) counts as not done."""
    done = zarr_module().open_array(Path(store) / "done", mode="r")
    try:
        return np.asarray(done[:], bool)
    except Exception:  # noqa: BLE001 - a torn marker object; read the markers one by one
        out = np.zeros(plan.n_chunks, bool)
        for c in range(plan.n_chunks):
            try:
                out[c] = bool(done[c])
            except Exception:  # noqa: BLE001
                out[c] = False
        return out


def write_chunk(store: str | Path, plan: Plan, c: int, arrays: dict[str, np.ndarray]) -> None:
    """Write chunk `c`'s arrays into their region of the store, then its completion marker."""
    zarr = zarr_module()
    store = Path(store)
    start, stop = plan.chunk_range(c)
    for name in plan.fields:
        arr = zarr.open_array(store / name, mode="r+")
        arr[start:stop] = arrays[name]
    zarr.open_array(store / "done", mode="r+")[c] = True
