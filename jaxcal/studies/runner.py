"""Monte-Carlo studies larger than memory: synthetic rigs generated, calibrated and written to a
Zarr store chunk by chunk; resumable, and distributable over a Dask cluster.

```python
summary = jaxcal.studies.run("study.toml", "study.zarr")                 # this process
summary = jaxcal.studies.run("study.toml", "study.zarr", client=client)  # a dask Client
```

or `jaxcal study study.toml --out study.zarr [--scheduler tcp://HOST:8786]`.

Killed at any point and started again with the same arguments, a study skips its finished
chunks and ends with the same store and summary as an uninterrupted run: a chunk's data are a
function of the configuration and the chunk's index only (`fold_in` keys, and
`calibrate_batch`'s fixed chunks make every rig's result independent of the others), and its
completion marker is written after its data. `xarray.open_zarr(store)` opens the store.

Zarr (and xarray, Dask) are the optional `studies` extra, imported when a study runs.
"""

import hashlib
import json
import logging
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax

from ._compute import calibrate, compute_chunk, generate, make_plan
from ._config import ConfigError, grid_points, load_config
from ._store import Plan, done_chunks, open_store, summary_path, write_chunk, zarr_module
from ._summary import summarise

__all__ = ["run", "load_config", "grid_points", "summary_path", "ConfigError"]

log = logging.getLogger(__name__)


def run(config, store, *, client=None, progress: bool = True) -> dict:
    """Run (or resume) a study.

    **Arguments:**

    - `config`: a dict or the path of a TOML file (`jaxcal.studies.load_config`).
    - `store`: path of the Zarr store (created if absent; with `client`, a path the workers
      can reach).
    - `client`: a `dask.distributed.Client`: one task per chunk, each writing its own region
      of the store; None: this process, generation, calibration and writing overlapped.
    - `progress`: a tqdm progress bar over the chunks.

    **Returns:**

    The summary (also written to `jaxcal.studies.summary_path(store)`): per grid point the
    count of every status and the median, mean and RMS of every estimated parameter's error.

    **Raises:**

    `ConfigError` (a `ValueError`) for an invalid configuration, or a store that holds a study
    with another configuration (the message lists the differing keys); `ImportError` naming
    the `studies` extra when zarr is not installed.
    """
    config = load_config(config)
    if config["study"]["dtype"] == "float64" and not jax.config.jax_enable_x64:
        raise ConfigError(
            "[study] dtype = 'float64' needs JAX's x64 mode: call "
            "jax.config.update('jax_enable_x64', True) first, or set dtype = 'float32'"
        )
    zarr_module()  # a clear error naming the extra before anything is computed
    plan = make_plan(config)
    store = Path(store).absolute()
    open_store(store, plan)
    done = done_chunks(store, plan)
    pending = [c for c in range(plan.n_chunks) if not done[c]]
    if done.any():
        log.info("%s: %d of %d chunks already done", store, int(done.sum()), plan.n_chunks)
    bar = _progress(progress, plan.n_chunks, int(done.sum()))
    try:
        if pending and client is None:
            _run_here(store, plan, pending, bar)
        elif pending:
            _run_dask(client, store, plan, pending, bar)
    finally:
        bar.close()
    missing = [c for c, d in enumerate(done_chunks(store, plan)) if not d]
    if missing:
        raise RuntimeError(f"{store}: chunks {missing[:10]} ... were not completed")
    return summarise(store, plan)


def _progress(enabled: bool, total: int, initial: int):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit="chunk", disable=not enabled, desc="study")


def _generate_ready(plan, c):
    return jax.block_until_ready(generate(plan, *plan.chunk_range(c)))


def _run_here(store, plan, pending, bar) -> None:
    """Chunks in this process: chunk c+1 generated while c is calibrated and c-1 written (JAX
    releases the GIL, so the three use the cores they find)."""
    with ThreadPoolExecutor(1) as generating, ThreadPoolExecutor(1) as writing:
        next_rigs = generating.submit(_generate_ready, plan, pending[0])
        written = None
        for i, c in enumerate(pending):
            segments = next_rigs.result()
            if i + 1 < len(pending):
                next_rigs = generating.submit(_generate_ready, plan, pending[i + 1])
            arrays = calibrate(plan, segments)
            del segments
            if written is not None:
                written.result()
                bar.update()
            written = writing.submit(write_chunk, store, plan, c, arrays)
            del arrays
        written.result()
        bar.update()


def _chunk_task(plan: Plan, store: str, c: int) -> int:
    """One chunk on a Dask worker: skipped if already complete (a retried task whose worker
    died after writing it), else computed and written with its marker."""
    if plan.config["study"]["dtype"] == "float64" and not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
    if done_chunks(store, plan)[c]:
        return c
    write_chunk(store, plan, c, compute_chunk(plan, c))
    return c


def _run_dask(client, store, plan, pending, bar) -> None:
    from dask.distributed import as_completed

    token = hashlib.sha1(
        json.dumps([plan.config, str(store)], sort_keys=True).encode()
    ).hexdigest()[:12]
    futures = [
        client.submit(_chunk_task, plan, str(store), c, key=f"jaxcal-study-{token}-{c}", retries=2)
        for c in pending
    ]
    for future in as_completed(futures):
        future.result()
        bar.update()
