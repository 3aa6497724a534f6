"""The experiment notebooks: the committed `.ipynb` match their `.py` sources, and every
source runs top to bottom at reduced settings (JAXCAL_NOTEBOOK_QUICK=1) and draws its figures.

The notebooks assert their own claims (e.g. jaxcal's rows beat the paper's algorithm,
exactness at σ = 0), so a notebook whose result went wrong fails here. A persistent
compilation cache shared by the notebooks' kernels lets later notebooks reuse earlier
compilations (the estimators run on the same batch shapes). Each notebook is its own xdist
group (tests/conftest.py).
"""

import os
from pathlib import Path

import jax
import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
jupytext = pytest.importorskip("jupytext")
pytest.importorskip("matplotlib")
pytest.importorskip("ipykernel")

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
SOURCES = sorted(p.stem for p in NOTEBOOKS.glob("0[0-9]_*.py"))
DATA = ROOT.parent / "shared" / "data" / "spherecalib"


def code_cells(nb):
    return [c.source.strip() for c in nb.cells if c.cell_type == "code"]


def test_notebooks_found():
    assert {
        "01_quickstart",
        "02_paper_table1",
        "03_noise",
        "04_radius_and_views",
        "05_sensitivity",
        "06_real_photos",
        "07_cameras",
    } <= set(SOURCES)
    assert {p.stem for p in NOTEBOOKS.glob("0[0-9]_*.ipynb")} == set(SOURCES)


@pytest.mark.parametrize("name", SOURCES)
def test_notebook_matches_source(name):
    """The committed notebook is the build of its source (`python notebooks/build.py`)."""
    source = jupytext.read(NOTEBOOKS / f"{name}.py")
    built = nbformat.read(NOTEBOOKS / f"{name}.ipynb", as_version=4)
    assert code_cells(built) == code_cells(source), (
        f"{name}.ipynb differs from {name}.py: run `python notebooks/build.py {name[:2]}`"
    )


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    """Environment for the kernels: quick settings, this checkout first on the path, one
    device for the kernels and the commands they run."""
    saved = dict(os.environ)
    os.environ["JAXCAL_NOTEBOOK_QUICK"] = "1"
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT), *filter(None, [saved.get("PYTHONPATH")])]
    )
    # This worker's persistent compilation cache (tests/conftest.py): the worker waits while
    # a kernel runs, and a kernel while a command it started runs.
    if jax.config.jax_compilation_cache_dir:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir
        os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(
            jax.config.jax_persistent_cache_min_compile_time_secs
        )
    # One device for the kernels and the commands they run (`jaxcal` would make one a core),
    # as for the workers whose cache they share.
    os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")
    # The inline backend, so that the figures are outputs (Agg would draw nothing).
    os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
    yield
    os.environ.clear()
    os.environ.update(saved)


@pytest.mark.parametrize("name", SOURCES)
def test_notebook_runs(name, kernel_env):
    nb = jupytext.read(NOTEBOOKS / f"{name}.py")
    client = nbclient.NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}
    )
    client.execute()  # raises CellExecutionError with the failing cell's traceback
    outputs = [out for cell in nb.cells if cell.cell_type == "code" for out in cell.outputs]
    text = "".join(out.get("text", "") for out in outputs)
    assert "quick settings" in text
    figures = sum("image/png" in out.get("data", {}) for out in outputs)
    if name.startswith("06") and not DATA.is_dir():
        assert "the cells below are skipped" in text
    else:
        assert figures > 0, f"{name} drew no figure"
        assert "Conclusions" in text
