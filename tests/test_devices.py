"""The rig axis on every local device: `calibrate_batch` and `calibrate_cameras_batch` on two
host devices (a subprocess with `XLA_FLAGS=--xla_force_host_platform_device_count=2`) give the
one-device results bit for bit, whatever the batch size, with bad rigs inside; many repeated
calls, from one thread and from several at once, neither hang nor change a bit; traced inputs
(`jax.eval_shape`, `jax.jit`) work; and the command line's and the benchmarks' device-count
default."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcal
from jaxcal import _devices, synth

N_RIGS = 67  # odd: padded to 128 on two devices, to 128 (two chunks) on one


def make_rigs(n=N_RIGS):
    """Small rigs (3 views x 3 spheres x 60 points, σ 0.5 px); rig 5 has a NaN among its valid
    points, rig 11 only two sphere images (TOO_FEW_SPHERES)."""
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    rigs = jax.vmap(lambda k: synth.random_rig(k, 3, 3, 60, noise_px=0.5))(keys)
    points = rigs.points.at[5, 1, 2, 7, 0].set(jnp.nan)
    mask = rigs.mask.at[11, 1:].set(False).at[11, 0, 2].set(False)
    return points, mask


def make_camera_rigs(n=5):
    """`n` rigs of 3 cameras, 6 positions of 3 spheres, 40 points, σ 0.5 px: points, mask,
    radii."""
    keys = jax.random.split(jax.random.PRNGKey(5), n)
    rigs = jax.vmap(lambda k: synth.random_camera_rig(k, 3, 6, 3, 40, noise_px=0.5))(keys)
    return rigs.points, rigs.mask, rigs.radii[0]


def flat(cal) -> dict:
    leaves = jax.tree_util.tree_leaves_with_path(cal)
    return {jax.tree_util.keystr(path): np.asarray(x) for path, x in leaves}


SCRIPT = textwrap.dedent(
    """
    import sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    sys.path.insert(0, sys.argv[2])
    import jaxcal
    from test_devices import N_RIGS, flat, make_camera_rigs, make_rigs

    assert len(jax.devices()) == 2, jax.devices()
    points, mask = make_rigs()
    out = {}
    for refine in (False, True):
        cal = jaxcal.calibrate_batch(points, mask, refine=refine)
        assert cal.K.sharding.device_set == set(jax.devices()), cal.K.sharding
        for name, x in flat(cal).items():
            out[f"{refine}{name}"] = x
    # Odd batch sizes: 1 and 3 (one chunk a device, mostly pad), 129 (two chunks a device).
    for n in (1, 3, 129):
        idx = np.arange(n) % N_RIGS
        for name, x in flat(jaxcal.calibrate_batch(points[idx], mask[idx])).items():
            out[f"odd{n}{name}"] = x
    # Several cameras (linear starts, posed).
    pts, msk, radii = make_camera_rigs()
    cams = jaxcal.calibrate_cameras_batch(pts, msk, radii=radii, refine=False)
    for name, x in flat(cams).items():
        out[f"cams{name}"] = x
    np.savez(sys.argv[1], **out)
    """
)


@pytest.fixture(scope="module")
def two_device_env(tmp_path_factory) -> dict:
    """The environment of a two-host-device subprocess. A compilation cache of its own (shared
    by this module's subprocesses): the one-device workers' persistent cache is not shared
    with a process whose programs are compiled for other devices."""
    env = dict(os.environ, XLA_FLAGS=f"{_devices.HOST_DEVICE_FLAG}=2")
    env["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path_factory.mktemp("two_device_cache"))
    return env


@pytest.fixture(scope="module")
def results(tmp_path_factory, two_device_env):
    """The results with two host devices (a subprocess), and here with one (computed while the
    subprocess runs)."""
    path = tmp_path_factory.mktemp("devices") / "out.npz"
    env = two_device_env
    tests = os.path.dirname(__file__)
    proc = subprocess.Popen(
        [sys.executable, "-c", SCRIPT, str(path), tests],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        points, mask = make_rigs()
        here = {r: flat(jaxcal.calibrate_batch(points, mask, refine=r)) for r in (False, True)}
        pts, msk, radii = make_camera_rigs()
        cams = jaxcal.calibrate_cameras_batch(pts, msk, radii=radii, refine=False)
        here["cams"] = flat(cams)
        _, stderr = proc.communicate(timeout=3000)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr[-3000:]
    with np.load(path) as data:
        return dict(data), here


@pytest.mark.parametrize("refine", [False, True])
def test_two_devices_bit_identical_to_one(results, refine):
    """Two devices and this one-device process: the same bits for every field of every rig,
    the bad rigs' statuses included."""
    two, here = results
    for name, x in here[refine].items():
        np.testing.assert_array_equal(two[f"{refine}{name}"], x, err_msg=name)
    status = here[refine][".status"]
    assert status[5] == jaxcal.Status.NON_FINITE_INPUT
    assert status[11] == jaxcal.Status.TOO_FEW_SPHERES
    assert np.mean(status == jaxcal.Status.OK) > 0.9


def test_two_devices_odd_batch_sizes(results):
    """Batches of 1, 3 and 129 rigs on two devices: each rig as in the batch of 67 here."""
    two, here = results
    for n in (1, 3, 129):
        idx = np.arange(n) % N_RIGS
        for name, x in here[False].items():
            np.testing.assert_array_equal(two[f"odd{n}{name}"], x[idx], err_msg=name)


def test_cameras_two_devices_bit_identical_to_one(results):
    """`calibrate_cameras_batch` on two devices and on one: the same bits."""
    two, here = results
    assert here["cams"]
    for name, x in here["cams"].items():
        np.testing.assert_array_equal(two[f"cams{name}"], x, err_msg=name)


REPEATS = textwrap.dedent(
    """
    import sys
    from concurrent.futures import ThreadPoolExecutor
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    sys.path.insert(0, sys.argv[1])
    import jaxcal
    from test_devices import N_RIGS, flat, make_camera_rigs, make_rigs

    assert len(jax.devices()) == 2, jax.devices()
    points, mask = make_rigs()
    pts, msk, radii = make_camera_rigs(8)
    ref = {r: flat(jaxcal.calibrate_batch(points, mask, refine=r)) for r in (False, True)}
    cams = flat(jaxcal.calibrate_cameras_batch(pts, msk, radii=radii, refine=False))
    SIZES = (1, 2, 3, 64, 65, 67, 128, 129, 5, 130)  # 1 to 3 chunks a device, mostly pad or not

    def rigs(i):
        # Batch `i`: a size of SIZES, the rigs of the reference from an offset; one in 7 with
        # the refinement, its rigs where the reference has them within a chunk (the refined
        # covariance depends on a rig's place in its chunk, in the last bit).
        refine = i % 7 == 3
        n = (1, 3, 64, 67)[i % 4] if refine else SIZES[i % len(SIZES)]
        idx = (np.arange(n) + (0 if refine else i)) % N_RIGS
        out = flat(jaxcal.calibrate_batch(points[idx], mask[idx], refine=refine))
        for name, x in ref[refine].items():
            np.testing.assert_array_equal(out[name], x[idx], err_msg=f"batch {i} {name}")
        return n

    def cameras(i):
        n = (1, 5, 8)[i % 3]
        idx = (np.arange(n) + i) % 8
        out = flat(jaxcal.calibrate_cameras_batch(pts[idx], msk[idx], radii=radii, refine=False))
        for name, x in cams.items():
            np.testing.assert_array_equal(out[name], x[idx], err_msg=f"cameras {i} {name}")
        return n

    for i in range(60):  # one after another
        rigs(i)
    for i in range(6):
        cameras(i)
    with ThreadPoolExecutor(4) as pool:  # four calls at a time
        jobs = [pool.submit(rigs, i) for i in range(60, 120)]
        jobs += [pool.submit(cameras, i) for i in range(6)]
        assert all(job.result() for job in jobs)
    # Traced: the shapes, and the same rigs under the caller's jit (another program: rounding).
    shape = jax.eval_shape(lambda p, m: jaxcal.calibrate_batch(p, m), points, mask)
    assert shape.K.shape == (N_RIGS, 3, 3), shape.K
    jitted = flat(jax.jit(lambda p, m: jaxcal.calibrate_batch(p, m))(points[:5], mask[:5]))
    np.testing.assert_array_equal(jitted[".status"], ref[False][".status"][:5])
    np.testing.assert_allclose(jitted[".K"], ref[False][".K"][:5], rtol=1e-9)
    print("done")
    """
)


def test_two_devices_repeated_calls_do_not_hang(two_device_env):
    """Two host devices: 120 calls of `calibrate_batch` (batches of 1 to 130 rigs, some with the
    refinement) and 12 of `calibrate_cameras_batch`, first one after another, then four at a
    time from a thread pool, each rig bit-identical to the first call's; then traced inputs.
    In a subprocess with a timeout: a deadlock fails the test instead of hanging it."""
    _runs_to_the_end(REPEATS, two_device_env, timeout=1800)


def _runs_to_the_end(code: str, env: dict, timeout: float):
    """Run `code` in a subprocess (this directory its argument) and check that it printed
    "done" last; past `timeout` seconds the test fails (a deadlock) instead of hanging."""
    done = subprocess.run(
        [sys.executable, "-c", code, os.path.dirname(__file__)],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.split()[-1] == "done"


LARGE_BATCHES = textwrap.dedent(
    """
    import jax
    jax.config.update("jax_enable_x64", True)
    import jaxcal
    from jaxcal.synth import random_rig

    assert len(jax.devices()) == 2, jax.devices()
    keys = jax.random.split(jax.random.PRNGKey(0), 1024)
    rigs = jax.jit(jax.vmap(lambda k: random_rig(k, 3, 3, 50, noise_px=0.5)))(keys)
    for _ in range(20):
        jax.block_until_ready(jaxcal.calibrate_batch(rigs.points, rigs.mask, chunk=None))
    print("done")
    """
)


def test_two_devices_large_lapack_batches_do_not_hang(two_device_env):
    """Two host devices, one `vmap` of 512 rigs each (`chunk=None`): the linear path's
    symmetric eigenproblems, 4,608 a device, are more than jaxlib's LAPACK kernels split over
    the intra-op thread pool; run as one batched call on each device at once, that hung the
    process on the second call (`geometry.linalg`). 20 calls in a subprocess with a timeout."""
    _runs_to_the_end(LARGE_BATCHES, two_device_env, timeout=600)


def test_devices_argument_and_chunk_none():
    """`devices` names the mesh; `chunk=None` (one vmap a device) agrees to rounding."""
    points, mask = make_rigs(5)
    a = jaxcal.calibrate_batch(points, mask, devices=jax.devices()[:1])
    b = jaxcal.calibrate_batch(points, mask, chunk=None)
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_allclose(a.K, b.K, rtol=1e-9)
    with pytest.raises(ValueError, match="at least one device"):
        jaxcal.calibrate_batch(points, mask, devices=[])


def test_default_host_devices(monkeypatch):
    """Set to the core count only when XLA_FLAGS is unset and JAX has not started."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    jnp.zeros(1).block_until_ready()  # JAX started in this process
    assert not _devices.default_host_devices()
    assert "XLA_FLAGS" not in os.environ
    monkeypatch.setattr(_devices, "_backends_initialised", lambda: False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    assert not _devices.default_host_devices()
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false"
    monkeypatch.delenv("XLA_FLAGS")
    assert _devices.default_host_devices(4)
    assert os.environ["XLA_FLAGS"] == f"{_devices.HOST_DEVICE_FLAG}=4"


def test_cli_sets_host_devices():
    """`python -m jaxcal` (a fresh process without XLA_FLAGS) sees one device a core: importing
    jaxcal does not start JAX's backend, so the command's `main` can still set the flag."""
    code = (
        "import importlib, sys, jax\n"
        "from jax._src import xla_bridge\n"
        "m = importlib.import_module('jaxcal.cli.main')  # the module; jaxcal.cli.main is main\n"
        "assert not xla_bridge.backends_are_initialized(), 'import jaxcal started JAX'\n"
        "m._COMMANDS[sys.argv[1]] = lambda args: print(len(jax.devices())) or 0\n"
        "sys.exit(m.main([sys.argv[1], *sys.argv[2:]]))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    done = subprocess.run(
        [sys.executable, "-c", code, "locate", "x.png", "--camera", "c.yaml", "--radius", "1"],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert int(done.stdout.split()[-1]) == max(os.cpu_count(), 1)


def _stage_one(per_rig, shared, *, power):
    """A rig's first stage: a pytree of several leaves (as `calibrate_cameras_batch`'s is)."""
    x = per_rig["x"]
    return {"sum": jnp.sum(x**power) + shared["offset"], "x": x, "sorted": jnp.sort(x)}


def _stage_two(start, shared, *, scale):
    del shared
    return start["sum"] * scale + start["sorted"][0] - start["x"][-1]


@pytest.mark.parametrize("chunk", [4, None])
def test_map_rigs_then_equals_separate_calls(chunk):
    """`then` runs the later stages chunk by chunk without gathering the first stage's
    results: the same values as two `map_rigs` calls, padded batch and `chunk=None` included."""
    x = jax.random.normal(jax.random.PRNGKey(0), (10, 7))
    per_rig, shared = {"x": x}, {"offset": jnp.asarray(0.5)}
    start = _devices.map_rigs(_stage_one, per_rig, shared, {"power": 3}, chunk=chunk)
    separate = _devices.map_rigs(_stage_two, start, {}, {"scale": 2.0}, chunk=chunk)
    piped = _devices.map_rigs(
        _stage_one, per_rig, shared, {"power": 3}, chunk=chunk, then=[(_stage_two, {"scale": 2.0})]
    )
    expected = 2.0 * (jnp.sum(x**3, axis=1) + 0.5) + jnp.min(x, axis=1) - x[:, -1]
    assert piped.shape == (10,)
    np.testing.assert_array_equal(piped, separate)
    np.testing.assert_allclose(piped, expected, rtol=1e-12)
