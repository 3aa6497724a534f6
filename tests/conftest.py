import gc
from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
# No persistent compilation cache: with several processes compiling at once (the xdist
# workers, the notebooks' kernels, study subprocesses) reading and writing it crashed workers
# inside JAX's cache code. Every process compiles for itself (XLA's compilation is
# deterministic, so the programs are the same).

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
