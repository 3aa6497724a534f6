"""Where `calibrate_batch`'s time goes, stage by stage, against a floor from flops and bytes.

    python benchmarks/profile.py [--rigs 1024] [--refine-rigs 256] [--repeats 7]

Rigs: 3 views × 3 spheres × 200 contour points, σ = 0.5 px, float64, one device. Each stage of
`calibrate_rig` is jitted alone (`vmap` over a chunk of rigs, `calibrate_batch`'s default
`CHUNK`), run over the batch chunk by chunk, fed the previous stage's outputs, and timed
(median of the repeats, compile excluded); `calibrate_batch` itself is timed beside them.
For each compiled stage XLA's cost analysis gives its floating-point operations; the floor
of a stage is the larger of

    flops / (the rate of a long fused multiply–add chain over a large array, measured here)
    bytes of its inputs and outputs / (the bandwidth of a large array copy, measured here)

both measured in the same run with the same XLA CPU backend (intermediate values are taken to
stay in the caches). The LM solve is a `while` loop, whose body XLA's analysis counts once:
its flops are that cost times the mean number of steps (a vmapped batch runs until its
slowest rig stops, so the measured time carries the maximum).
"""

import argparse
import os
import pathlib
import sys

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxcal  # noqa: E402
from jaxcal import synth  # noqa: E402
from jaxcal._calibrate import CHUNK, _linear_intrinsics, _rms_px  # noqa: E402
from jaxcal._prepare import prepare_sphere_images  # noqa: E402
from jaxcal._quality import fit_excess, per_image_ellipse_ssr  # noqa: E402
from jaxcal.geometry.sphere import centre_from_conic  # noqa: E402
from jaxcal.refine.refine import Layout, finish, prepare, solve  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from _timing import median_seconds  # noqa: E402

LAYOUT = Layout.make((), False, False, False)


def _cost(fn, *args):
    """(flops, bytes accessed) of the compiled `fn(*args)` by XLA's cost analysis (the bytes
    are every fused kernel's operands and results, most of which stay in the caches)."""
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", 0.0)), float(cost.get("bytes accessed", 0.0))


def machine_rates(repeats):
    """Sustained flop rate of XLA's fused elementwise code and copy bandwidth, here."""
    n, terms = 1 << 20, 64

    def chain(x):
        y = x
        for _ in range(terms):
            y = y * 0.999 + 1e-3  # one multiply and one add a term
        return y

    x = jnp.linspace(0.0, 1.0, n)
    f = jax.jit(chain)
    f(x).block_until_ready()
    t = median_seconds(lambda: f(x).block_until_ready(), repeats)
    flops = _cost(chain, x)[0] or 2.0 * terms * n
    big = jnp.ones(1 << 25)  # 256 MiB
    g = jax.jit(lambda a: a + 1.0)
    g(big).block_until_ready()
    tb = median_seconds(lambda: g(big).block_until_ready(), repeats)
    return flops / t, 2 * big.nbytes / tb


def stage(name, fn, args, repeats, rigs, rates, steps=1.0, floor_note=""):
    """Time `fn` jitted over the batch `args` in chunks of `CHUNK` rigs (as `calibrate_batch`
    runs it); its flops, bytes and floor. Returns (row, outputs of the whole batch)."""
    f = jax.jit(fn)
    chunks = [jax.tree_util.tree_map(lambda x, i=i: x[i : i + CHUNK], args)
              for i in range(0, rigs, CHUNK)]  # fmt: skip

    def run():
        return jax.block_until_ready([f(*c) for c in chunks])

    outs = run()
    t = median_seconds(run, repeats)
    out = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *outs)
    flops = _cost(fn, *chunks[0])[0] * steps * len(chunks)
    nbytes = sum(x.nbytes for x in jax.tree_util.tree_leaves((args, out)))
    floor = max(flops / rates[0], nbytes / rates[1])
    return (name, t / rigs * 1e6, flops / rigs, nbytes / rigs, floor / rigs * 1e6, floor_note), out


def print_table(title, rows, total_us, batch_us):
    print(f"\n{title}")
    print(f"{'stage':50s} {'µs/rig':>8s} {'share':>6s} {'kflop':>8s} {'kB':>8s} "
          f"{'floor µs':>9s} {'× floor':>8s}")  # fmt: skip
    for name, us, flops, nbytes, floor, note in rows:
        ratio = us / max(floor, 1e-12)
        print(f"{name:50s} {us:8.2f} {us / total_us:6.1%} {flops / 1e3:8.1f} {nbytes / 1e3:8.1f} "
              f"{floor:9.3f} {ratio:8.1f}{'  ' + note if note else ''}")  # fmt: skip
    floor = sum(r[4] for r in rows)
    print(f"{'sum of the stages':50s} {total_us:8.2f} {1:6.1%} {'':8s} {'':8s} {floor:9.3f} "
          f"{total_us / floor:8.1f}")  # fmt: skip
    print(f"{'calibrate_batch, one device':50s} {batch_us:8.2f}   ({1e6 / batch_us:,.0f} rigs/s)")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rigs", type=int, default=1024, help="rigs of the linear path")
    parser.add_argument("--refine-rigs", type=int, default=256, help="rigs of refine=True")
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    if args.rigs % CHUNK or args.refine_rigs % CHUNK:
        parser.error(f"--rigs and --refine-rigs must be multiples of {CHUNK}")

    rates = machine_rates(args.repeats)
    print(f"one {jax.devices()[0].platform} device; fused multiply-add chain {rates[0] / 1e9:.2f} "
          f"GFLOP/s, array copy {rates[1] / 1e9:.2f} GB/s (measured now)")  # fmt: skip
    make = jax.jit(jax.vmap(lambda k: synth.random_rig(k, 3, 3, 200, noise_px=0.5)))
    for refine, n in ((False, args.rigs), (True, args.refine_rigs)):
        rigs = jax.block_until_ready(make(jax.random.split(jax.random.PRNGKey(0), n)))
        profile_path(rigs, refine, args.repeats, rates)


def profile_path(rigs, refine, repeats, rates):
    """Time and print the stages of `calibrate_batch(refine=refine)` on `rigs`."""
    n = rigs.points.shape[0]
    rows = []

    def run(name, fn, *a, **kw):
        row, o = stage(name, fn, a, repeats, n, rates, **kw)
        rows.append(row)
        return o

    v = jax.vmap
    images = run("sphere images: moments, direct conic fits",
                 v(prepare_sphere_images), rigs.points, rigs.mask)  # fmt: skip
    pts, use, status, moments, conics = images
    usable = v(lambda i: i.usable)(images)

    def linear(moments, conics, usable):
        return _linear_intrinsics(moments, conics, usable, None, "icp", "all", ())

    def centres(conics, K):
        return v(v(centre_from_conic, in_axes=(0, None)), in_axes=(0, None))(conics, K)

    def lm(d):
        sol = solve(d, LAYOUT, max_steps=100, rtol=1e-6, atol=1e-7)
        return sol.value, sol.result, sol.stats["num_steps"]

    def rms(q, p, c, K):
        return _rms_px(q, p, c, K, jnp.zeros(2, p.dtype), False)

    K, _ = run("linear ICP: constraints, ω, Cholesky", v(linear), moments, conics, usable)
    q = run("sphere centres from the conics", v(centres), conics, K)
    m = pts.shape[1] * pts.shape[2]
    flat = pts.reshape(n, m, *pts.shape[3:])
    weight = use.reshape(n, m, -1).astype(pts.dtype)
    good = usable.reshape(n, m)
    check = use & usable[..., None]
    if refine:
        flat_moments = jax.tree.map(lambda x: x.reshape(n, m, *x.shape[3:]), moments)
        data = run("ellipse statistics (3 GN steps from the direct fits)", v(prepare),
                   flat, weight, good, q.reshape(n, m, 3), K, jnp.zeros((n, 2)),
                   flat_moments, conics.reshape(n, m, 3, 3))  # fmt: skip
        steps = np.asarray(jax.jit(v(lm))(data)[2])
        note = f"steps: mean {steps.mean():.2f}, max {steps.max()}"
        sol = run("Levenberg–Marquardt solve", v(lm), data,
                  steps=float(steps.mean()), floor_note=note)  # fmt: skip
        fin = v(lambda y, r, s, d: finish(y, r, s, d, LAYOUT))
        result = run("covariance and outline errors", fin, *sol, data)
        K, q = result.K, result.q.reshape(q.shape)
        _, ssr_model = run("residuals under the calibration (Sampson)", v(rms), q, pts, check, K)
        ssr = data.fits.ssr_px.reshape(ssr_model.shape)  # the refinement's fits, reused
    else:
        _, ssr_model = run("residuals under the calibration (Sampson)", v(rms), q, pts, check, K)
        ssr = run("quality reference: 1 GN step from the direct fits",
                  v(per_image_ellipse_ssr), pts, check, moments, conics)  # fmt: skip
    count = jnp.sum(check, axis=-1).astype(pts.dtype)
    run("quality excess", v(fit_excess), ssr_model, ssr, count)

    dev = jax.devices()[:1]

    def calibrate():
        return jax.block_until_ready(
            jaxcal.calibrate_batch(rigs.points, rigs.mask, refine=refine, devices=dev)
        )

    calibrate()
    batch_us = median_seconds(calibrate, repeats) / n * 1e6
    title = (f"calibrate_batch(refine={refine}): {n} rigs of 3 x 3 x 200 points, sigma 0.5 px, "
             f"float64; each stage jitted alone, chunks of {CHUNK}")  # fmt: skip
    print_table(title, rows, sum(r[1] for r in rows), batch_us)


if __name__ == "__main__":
    main()
