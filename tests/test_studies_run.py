"""The study runner (`jaxcal.studies.run`, `jaxcal study`): the store against calibrate_batch of
the same keys, resumption after a SIGKILLed command and after an error in the middle of a
chunk's write, refused configurations, xarray, and a Dask cluster that loses a worker."""

import inspect
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import jax
import numpy as np
import pytest

import jaxcal
from jaxcal.studies import (
    ConfigError,
    _compute,
    _config,
    _store,
    grid_points,
    load_config,
    runner,
    summary_path,
)

zarr = pytest.importorskip("zarr")

CONFIG = {
    "study": {"rigs": 360, "seed": 3, "chunk": 96},
    "rig": {"n_points": 60, "noise_px": [0.5, 1.0]},
    "calibrate": {"constraints": ["zero_skew"]},
}
"""2 grid points × 360 rigs in 8 chunks of 96: chunk 3 spans both grid points, chunk 7 is short."""

TOML = """[study]
rigs = 360
seed = 3
chunk = 96
[rig]
n_points = 60
noise_px = [0.5, 1.0]
[calibrate]
constraints = ["zero_skew"]
"""

PLAN = _compute.make_plan(load_config(CONFIG))


def arrays(store) -> dict[str, np.ndarray]:
    root = zarr.open_group(store, mode="r")
    return {name: np.asarray(arr[...]) for name, arr in root.arrays()}


def assert_same_store(a, b):
    xa, xb = arrays(a), arrays(b)
    assert sorted(xa) == sorted(xb)
    for name in xa:
        np.testing.assert_array_equal(xa[name], xb[name], err_msg=name)
    attrs = lambda s: zarr.open_group(s, mode="r").attrs.asdict()  # noqa: E731
    assert attrs(a) == attrs(b)


def chunk_files(store) -> dict[str, int]:
    """Modification times of every data object of the store's arrays."""
    return {
        str(p.relative_to(store)): p.stat().st_mtime_ns
        for p in Path(store).rglob("c/*")
        if p.is_file()
    }


def wait_for_a_chunk(store, alive) -> None:
    """Until the first completion marker's object exists (a cheap poll of the file system)."""
    while not any((Path(store) / "done" / "c").glob("*")):
        assert alive(), "the study ended before it could be interrupted"
        time.sleep(0.005)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    store = tmp_path_factory.mktemp("reference") / "study.zarr"
    summary = jaxcal.studies.run(CONFIG, store, progress=False)
    return store, summary


def test_store_is_calibrate_batch_of_the_keys(reference):
    store, summary = reference
    x = arrays(store)
    n = 2 * 360
    assert x["K"].shape == (n, 3, 3) and x["done"].all() and x["done"].shape == (8,)
    assert np.array_equal(x["grid_index"], np.repeat([0, 1], 360))
    assert np.array_equal(x["rig_index"], np.tile(np.arange(360), 2))
    np.testing.assert_array_equal(x["noise_px"], np.repeat([0.5, 1.0], 360))
    # An independent oracle: rigs of grid point 1 drawn and calibrated directly.
    index = np.arange(0, 360, 7)
    keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(jax.random.PRNGKey(3), index)
    rigs = jax.vmap(lambda k: jaxcal.synth.random_rig(k, n_points=60, noise_px=1.0))(keys)
    cal = jaxcal.calibrate_batch(rigs.points, rigs.mask, constraints=("zero_skew",))
    sel = 360 + index
    np.testing.assert_array_equal(x["key"][sel], np.asarray(keys))
    np.testing.assert_allclose(x["K_true"][sel], rigs.K, rtol=1e-12)
    np.testing.assert_array_equal(x["layout_ok"][sel], np.asarray(rigs.ok))
    ok = np.asarray(cal.status) == 0
    assert (x["status"][sel] == np.asarray(cal.status)).mean() > 0.97
    np.testing.assert_allclose(x["K"][sel][ok], np.asarray(cal.K)[ok], rtol=1e-7, atol=1e-7)
    # Common random numbers: grid point 0 has the same cameras.
    np.testing.assert_array_equal(x["K_true"][:360], x["K_true"][360:])
    # The summary against the arrays.
    point = summary["grid"][1]
    assert point["values"] == {"noise_px": 1.0}
    use = (x["status"][360:] == 0) & x["layout_ok"][360:]
    err = x["K"][360:, 0, 0][use] - x["K_true"][360:, 0, 0][use]
    assert point["errors"]["fx"]["n"] == use.sum() > 300
    np.testing.assert_allclose(point["errors"]["fx"]["rms"], np.sqrt(np.mean(err**2)))
    np.testing.assert_allclose(point["errors"]["fx"]["median"], np.median(err))
    assert sum(point["status"].values()) == 360
    assert json.loads(summary_path(store).read_text()) == summary
    # More noise, larger errors.
    assert summary["grid"][1]["errors"]["fx"]["rms"] > summary["grid"][0]["errors"]["fx"]["rms"]


def test_xarray_opens_the_store(reference):
    xr = pytest.importorskip("xarray")
    store, _ = reference
    ds = xr.open_zarr(store)
    assert ds.sizes["rig"] == 720 and ds.sizes["chunk"] == 8 and ds.sizes["grid"] == 2
    assert ds["K"].dims == ("rig", "row", "col")
    assert ds["K"].chunks[0][0] == 96
    np.testing.assert_array_equal(ds["grid_noise_px"].values, [0.5, 1.0])
    np.testing.assert_array_equal(ds["K"].values, arrays(store)["K"])
    fx_err = (ds.K - ds.K_true).isel(row=0, col=0).where(ds.status == 0)
    by_noise = fx_err.groupby(ds.noise_px.compute()).map(lambda e: np.sqrt((e**2).mean()))
    assert by_noise.sizes["noise_px"] == 2


def test_resume_after_sigkill(reference, tmp_path):
    """`jaxcal study` killed after its first chunk, then run again: the store of an
    uninterrupted run, and the finished chunks are not written again."""
    ref_store, ref_summary = reference
    store, config = tmp_path / "study.zarr", tmp_path / "study.toml"
    config.write_text(TOML)
    cmd = [sys.executable, "-m", "jaxcal.cli", "study", str(config), "--out", str(store)]
    proc = subprocess.Popen([*cmd, "--quiet"], stdout=subprocess.DEVNULL)
    try:
        wait_for_a_chunk(store, lambda: proc.poll() is None)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        proc.kill()
    done = _store.done_chunks(store, PLAN)
    assert 1 <= done.sum() < PLAN.n_chunks, done
    finished = {str(c) for c in np.flatnonzero(done)}
    before = chunk_files(store)
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "noise_px = 0.5:" in res.stdout and "noise_px = 1.0:" in res.stdout
    after = chunk_files(store)
    untouched = [k for k in before if k.split("/c/")[-1].split("/")[0] in finished]
    assert untouched and all(after[k] == before[k] for k in untouched)
    assert_same_store(store, ref_store)
    assert json.loads(summary_path(store).read_text()) == ref_summary


def test_resume_after_error_mid_write(reference, tmp_path, monkeypatch):
    ref_store, ref_summary = reference
    store = tmp_path / "study.zarr"
    write_chunk = _store.write_chunk

    def torn(store_, plan, c, data):
        if c == 3:  # half of the fields, then the process "dies"
            start, stop = plan.chunk_range(c)
            for name in list(plan.fields)[: len(plan.fields) // 2]:
                zarr.open_array(Path(store_) / name, mode="r+")[start:stop] = data[name]
            raise KeyboardInterrupt
        write_chunk(store_, plan, c, data)

    monkeypatch.setattr(runner, "write_chunk", torn)
    with pytest.raises(KeyboardInterrupt):
        jaxcal.studies.run(CONFIG, store, progress=False)
    monkeypatch.setattr(runner, "write_chunk", write_chunk)
    done = _store.done_chunks(store, PLAN)
    assert done[:3].all() and not done[3]
    assert jaxcal.studies.run(CONFIG, store, progress=False) == ref_summary
    assert_same_store(store, ref_store)


def test_other_config_refused(reference, tmp_path):
    ref_store, _ = reference
    other = {**CONFIG, "study": {**CONFIG["study"], "rigs": 300}}
    with pytest.raises(ConfigError, match=r"study\.rigs: stored 360, given 300"):
        jaxcal.studies.run(other, ref_store, progress=False)
    noisier = {**CONFIG, "rig": {**CONFIG["rig"], "noise_px": [0.5, 2.0]}}
    with pytest.raises(ConfigError, match=r"rig\.grid\.noise_px: stored \[0\.5, 1\.0\]"):
        jaxcal.studies.run(noisier, ref_store, progress=False)
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "file").write_text("")
    with pytest.raises(ConfigError, match="not a jaxcal study"):
        jaxcal.studies.run(CONFIG, tmp_path / "x", progress=False)


def test_cli_refuses_another_config(reference, tmp_path):
    ref_store, _ = reference
    config = tmp_path / "other.toml"
    config.write_text(TOML.replace("seed = 3", "seed = 4"))
    from jaxcal.cli.main import main

    assert main(["study", str(config), "--out", str(ref_store), "--quiet"]) == 1


@pytest.mark.parametrize(
    "config, match",
    [
        ({"study": {}}, r"\[study\] rigs is required"),
        ({"study": {"rigs": 0}}, r"\[study\] rigs must be a positive integer"),
        ({"study": {"rigs": 5, "chunks": 2}}, r"\[study\] chunks: unknown key"),
        ({"study": {"rigs": 5}, "rig": {"noise": 1.0}}, r"\[rig\] noise: not a keyword"),
        ({"study": {"rigs": 5}, "rig": {"noise_px": [0.5, "a"]}}, r"\[rig\] noise_px\[1\]"),
        ({"study": {"rigs": 5}, "rig": {"dist": [0.1]}}, r"\[rig\] dist must be a list"),
        ({"study": {"rigs": 5}, "calibrate": {"refine": 1}}, r"\[calibrate\] refine must be"),
        ({"study": {"rigs": 5}, "calibrate": {"method": "x"}}, r"\[calibrate\]: method must"),
        ({"study": {"rigs": 5}, "calibrate": {"points": 1}}, r"\[calibrate\] points: not a"),
        ({"study": {"rigs": 5}, "calibrate": {"constraints": ["x"]}}, r"\[calibrate\]: .*x"),
        ({"study": {"rigs": 5}, "grid": {}}, r"unknown table"),
    ],
)
def test_invalid_config_names_the_key(config, match, tmp_path):
    with pytest.raises(ConfigError, match=match):
        jaxcal.studies.run(config, tmp_path / "s.zarr", progress=False)
    assert not (tmp_path / "s.zarr").exists()


def test_config_keys_are_the_functions_keywords():
    rig = set(inspect.signature(jaxcal.synth.random_rig).parameters) - {"key", "dtype"}
    assert set(_config.RIG_SPECS) == rig
    # `devices` is not a study's: calibrate_batch uses every local device.
    calibrate = set(list(inspect.signature(jaxcal.calibrate_batch).parameters)[2:]) - {"devices"}
    assert set(_config.CALIBRATE_SPECS) == calibrate


def test_grid_of_arrays_and_the_example():
    config = load_config(
        {
            "study": {"rigs": 2},
            "rig": {
                "dist": [[0, 0], [-0.2, 0.05]],
                "radii": [1, 2, 1],
                "image_size": [640, 480],
                "n_views": [2, 3],
            },
        }
    )
    points = grid_points(config)
    assert config["rig"]["fixed"] == {"radii": [1.0, 2.0, 1.0], "image_size": [640.0, 480.0]}
    assert list(config["rig"]["grid"]) == ["dist", "n_views"]
    assert len(points) == 4 and points[1] == {
        "radii": [1.0, 2.0, 1.0],
        "image_size": [640.0, 480.0],
        "dist": [0.0, 0.0],
        "n_views": 3,
    }
    assert load_config(config) == config
    example = load_config(Path(__file__).parents[1] / "benchmarks" / "study.toml")
    assert len(grid_points(example)) == 3 and example["study"]["rigs"] >= 100_000


def test_missing_extra_is_named(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "zarr", None)
    with pytest.raises(ImportError, match=r"jaxcal\[studies\]"):
        jaxcal.studies.run(CONFIG, tmp_path / "s.zarr", progress=False)


def test_dask_cluster_losing_a_worker(reference, tmp_path, monkeypatch):
    distributed = pytest.importorskip("dask.distributed")
    ref_store, ref_summary = reference
    store = tmp_path / "study.zarr"
    with (
        distributed.LocalCluster(
            n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        pids = client.run(os.getpid)
        result = {}

        def study():
            try:
                result["summary"] = jaxcal.studies.run(CONFIG, store, client=client, progress=False)
            except BaseException as error:  # noqa: BLE001
                result["error"] = error

        thread = threading.Thread(target=study)
        thread.start()
        wait_for_a_chunk(store, thread.is_alive)
        killed_with = _store.done_chunks(store, PLAN).sum()
        victim = sorted(pids.values())[0]
        os.kill(victim, signal.SIGKILL)
        thread.join(timeout=600)
        assert not thread.is_alive()
        assert "error" not in result, result
        assert victim not in client.run(os.getpid).values()
    assert killed_with < PLAN.n_chunks
    assert result["summary"] == ref_summary
    assert_same_store(store, ref_store)
