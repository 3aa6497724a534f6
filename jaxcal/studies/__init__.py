"""Experiments over many rigs: layout sensitivity by the differentiable bound, estimators side
by side, and summaries (`layout`); Monte-Carlo studies larger than memory, resumable, on a Zarr
store and optionally a Dask cluster (`run`; needs the `studies` extra: zarr, xarray, dask)."""

from .layout import ESTIMATORS as ESTIMATORS
from .layout import PARAMETERS as PARAMETERS
from .layout import RETURNED as RETURNED
from .layout import centres_from_image as centres_from_image
from .layout import contour_pixels as contour_pixels
from .layout import estimate_all as estimate_all
from .layout import fisher_crlb as fisher_crlb
from .layout import intrinsics as intrinsics
from .layout import layout_error as layout_error
from .layout import layout_penalty as layout_penalty
from .layout import optimise_layout as optimise_layout
from .layout import parameters as parameters
from .layout import placement_map as placement_map
from .layout import relative_error as relative_error
from .layout import summarise as summarise
from .runner import ConfigError as ConfigError
from .runner import grid_points as grid_points
from .runner import load_config as load_config
from .runner import run as run
from .runner import summary_path as summary_path
