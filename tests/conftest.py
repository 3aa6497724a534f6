import gc
import shutil
import tempfile
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

_CACHE = pytest.StashKey[Path]()


def pytest_configure(config):
    """A persistent compilation cache of this process's own (each xdist worker one), shared
    with the notebooks' kernels it runs (tests/test_notebooks.py): the notebooks compile
    many of the tests' programs and each other's (on one run, 550 of the kernels' 1,430 s of
    compilation were programs another kernel had compiled). Only processes that never
    compile at the same time share a cache: a worker waits while its kernel runs a notebook.
    One cache for all workers (and the study tests' Dask workers) crashed workers inside
    JAX's cache code, two processes compiling into it at once."""
    cache = Path(tempfile.mkdtemp(prefix="jaxcal-compilation-cache-"))
    config.stash[_CACHE] = cache
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def pytest_unconfigure(config):
    cache = config.stash.get(_CACHE, None)
    if cache is not None:
        shutil.rmtree(cache, ignore_errors=True)

# The slowest files first, so that the two xdist workers (`--dist loadgroup`, pyproject.toml)
# finish together rather than one running a long file alone at the end. Each file is one xdist
# group (its tests share module fixtures and compiled programs), each notebook one of its own.
SLOWEST_FIRST = (
    "test_notebooks.py",
    "test_cameras.py",
    "test_refine.py",
    "test_sensitivity.py",
    "test_baselines.py",
    "test_hardening.py",
    "test_studies_run.py",
    "test_cli.py",
    "test_calibrate.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
    for item in items:
        group = item.path.name
        if group == "test_notebooks.py" and hasattr(item, "callspec"):
            group = f"{group}::{item.callspec.id}"
        item.add_marker(pytest.mark.xdist_group(group))


# Every program XLA's CPU backend compiles keeps its code in thousands of small memory maps
# (~2,500 for a refinement program), and the kernel refuses a process more than
# `vm.max_map_count` of them (65,530 by default): a worker that compiles the whole suite's
# programs crashes inside XLA past about half of it. The compiled programs are dropped (and
# their maps released) once a worker holds more than `MAX_MAPS`; the tests that follow compile
# what they need again.
MAX_MAPS = 30_000
_MAPS = Path("/proc/self/maps")


def _map_count() -> int | None:
    try:
        with _MAPS.open("rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_teardown(item, nextitem):
    yield
    count = _map_count()
    if count is None:
        # No /proc (not Linux): drop them at the end of every file instead.
        if nextitem is not None and nextitem.path == item.path:
            return
    elif count <= MAX_MAPS:
        return
    jax.clear_caches()
    gc.collect()
