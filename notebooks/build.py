"""Build the experiment notebooks from their sources: `NN_name.py` (jupytext percent format)
-> `NN_name.ipynb`, executed with its outputs.

    python notebooks/build.py                    # every notebook, full settings
    python notebooks/build.py 02 04              # some of them (by number or file name)
    JAXCAL_NOTEBOOK_QUICK=1 python notebooks/build.py    # reduced settings (what CI runs)
    python notebooks/build.py --no-execute       # convert only (no outputs)

The `.py` files are the single source of truth; the `.ipynb` files are generated and carry
the outputs of the last run. The kernels share one persistent JAX compilation cache
(`JAX_COMPILATION_CACHE_DIR`, a temporary folder unless set), so a notebook reuses the
programs that an earlier one compiled for the same batch shapes.
"""

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def sources(names=()):
    """The notebook sources, all or those whose file name starts with one of `names`."""
    found = sorted(HERE.glob("0[0-9]_*.py"))
    if names:
        found = [p for p in found if any(p.name.startswith(n) for n in names)]
    return found


def convert(path):
    """The notebook of a percent-format source, without outputs."""
    import jupytext

    nb = jupytext.read(path)
    nb.metadata["kernelspec"] = {
        "display_name": "Python 3",
        "language": "python",
        "name": "python3",
    }
    nb.metadata["language_info"] = {"name": "python"}
    nb.metadata.pop("jupytext", None)  # the .ipynb is an output, not a paired file
    return nb


def execute(nb, timeout=1800):
    """Run `nb` in place in a fresh kernel whose working directory is `notebooks/`."""
    from nbclient import NotebookClient

    client = NotebookClient(
        nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(HERE)}}
    )
    client.execute()
    return nb


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="notebook numbers or names (default: all)")
    parser.add_argument("--no-execute", action="store_true", help="convert without running")
    args = parser.parse_args(argv)

    import nbformat

    os.environ.setdefault(
        "JAX_COMPILATION_CACHE_DIR", str(Path(tempfile.gettempdir()) / "jaxcal-notebook-cache")
    )
    # The kernels draw with the inline backend (figures as outputs), whatever the shell set.
    os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
    root = str(HERE.parent)  # this checkout's jaxcal first
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")]))
    total = time.time()
    for path in sources(args.names):
        t0 = time.time()
        nb = convert(path)
        if not args.no_execute:
            execute(nb)
        nbformat.write(nb, path.with_suffix(".ipynb"))
        print(f"{path.with_suffix('.ipynb').name}: {time.time() - t0:.0f} s", flush=True)
    print(f"total {time.time() - total:.0f} s")


if __name__ == "__main__":
    sys.exit(main())
