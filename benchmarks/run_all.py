"""Run every benchmark and write benchmarks/RESULTS.md (one command, one Markdown report).

    python benchmarks/run_all.py [--quick] [--out benchmarks/RESULTS.md] [--only linear.py ...]

Each benchmark script (`linear.py`, `refine.py`, `cameras.py`, …: every `benchmarks/*.py`
with a `main`, except this one and the helpers) runs in its own process and its printed table
is copied into the report; the baselines' throughput (`jaxcal.baselines`, CPP and dual conic)
is measured here against `jaxcal.calibrate_batch` on the same rigs in the same run. The paper's
Table 2 runtimes (MATLAB) are quoted as context and marked as not measured here. `--quick`
passes small rig counts (a smoke run; its figures are noisy).
"""

import argparse
import datetime
import os
import pathlib
import platform
import re
import subprocess
import sys
import time

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
SKIP = {"run_all.py", "_timing.py", "numpy_reference.py"}
QUICK_ARGS = {
    "linear.py": ["--rigs", "128", "--loop-rigs", "16", "--repeats", "3"],
    "refine.py": ["--rigs", "32", "--loop-rigs", "8", "--repeats", "2"],
    "cameras.py": ["--rigs", "4", "--repeats", "1"],
}
PAPER_TABLE2 = {"ICP": 0.079, "OVP": 0.104}  # seconds per calibration, MATLAB (paper, Table 2)


NUMBER = re.compile(r"^\d+(\.\d*)?$")
CAMERAS = re.compile(r"^calibrate_cameras_batch: ([\d.]+) rigs/s")


def cpu_name() -> str:
    try:
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def summary_rows(name: str, out: str) -> list[str]:
    """Markdown rows (script, path, rigs/s, reference / jaxcal, jaxcal / reference) parsed from
    a script's printed table; the first row of each table is jaxcal's."""
    rows, ref = [], None
    for line in out.splitlines():
        if m := CAMERAS.match(line):
            rows.append(
                f"| `{name}` | jaxcal.calibrate_cameras_batch | {float(m[1]):,.2f} | — | — |"
            )
            continue
        cols = re.split(r"\s{2,}", line.strip())  # "path   rigs/s   ratio" lines only
        if len(cols) != 3 or not all(NUMBER.match(c) for c in cols[1:]):
            continue
        label, rate = cols[0], float(cols[1])
        if ref is None:
            ref = rate
            rows.append(f"| `{name}` | {label} | {rate:,.1f} | 1.00 | 1.0× |")
        else:
            ratio = float(cols[2])  # the script's own, from unrounded rates
            rows.append(f"| `{name}` | {label} | {rate:,.1f} | {ratio:.3f} | {ref / rate:.1f}× |")
    return rows


def run_script(path: pathlib.Path, quick: bool) -> tuple[str, float, int]:
    args = QUICK_ARGS.get(path.name, []) if quick else []
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    start = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, str(path), *args], capture_output=True, text=True, env=env, cwd=ROOT
    )
    out = proc.stdout + (f"\n[stderr]\n{proc.stderr[-2000:]}" if proc.returncode else "")
    return out.strip(), time.perf_counter() - start, proc.returncode


def baseline_rates(n_rigs: int, repeats: int) -> list[tuple[str, float]]:
    """rigs/s of ICP (jaxcal's default), CPP and dual on the same 3 × 3 × 200 rigs."""
    sys.path.insert(0, str(ROOT))
    sys.path.insert(0, str(HERE))
    import jax

    jax.config.update("jax_enable_x64", True)
    from _timing import median_seconds

    import jaxcal
    from jaxcal import baselines, synth

    keys = jax.random.split(jax.random.PRNGKey(0), n_rigs)
    rigs = jax.block_until_ready(
        jax.jit(jax.vmap(lambda k: synth.random_rig(k, 3, 3, 200, noise_px=0.5)))(keys)
    )
    calls = {
        "jaxcal.calibrate_batch (ICP, all planes)": lambda: jaxcal.calibrate_batch(
            rigs.points, rigs.mask
        ),
        "baselines.calibrate_batch (CPP)": lambda: baselines.calibrate_batch(
            rigs.points, rigs.mask, method="cpp"
        ),
        "baselines.calibrate_batch (dual)": lambda: baselines.calibrate_batch(
            rigs.points, rigs.mask, method="dual"
        ),
    }
    rates = []
    for name, call in calls.items():
        fn = lambda call=call: jax.block_until_ready(call().K)  # noqa: E731
        fn()  # compile
        rates.append((name, n_rigs / median_seconds(fn, repeats)))
    return rates


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small rig counts (smoke run)")
    parser.add_argument("--out", type=pathlib.Path, default=HERE / "RESULTS.md")
    parser.add_argument("--only", nargs="+", metavar="SCRIPT", default=None,
                        help="run only these scripts (e.g. linear.py refine.py); the report "
                        "names the ones left out")  # fmt: skip
    args = parser.parse_args(argv)
    # Every core a JAX device, here and (inherited) in every benchmark's process, unless
    # XLA_FLAGS is set: the batches spread over the devices.
    os.environ.setdefault("XLA_FLAGS", f"--xla_force_host_platform_device_count={os.cpu_count()}")

    t_start = time.perf_counter()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    scripts = sorted(p for p in HERE.glob("*.py") if p.name not in SKIP)
    left_out = []
    if args.only is not None:
        unknown = set(args.only) - {p.name for p in scripts}
        if unknown:
            parser.error(f"no such benchmark script: {', '.join(sorted(unknown))}")
        left_out = [p.name for p in scripts if p.name not in args.only]
        scripts = [p for p in scripts if p.name in args.only]
    sections, summary = [], []
    for path in scripts:
        print(f"running {path.name} ...", flush=True)
        out, seconds, rc = run_script(path, args.quick)
        status = "" if rc == 0 else f" — **failed (exit {rc})**"
        summary += summary_rows(path.name, out)
        settings = " ".join(QUICK_ARGS.get(path.name, [])) if args.quick else "defaults"
        sections.append(
            f"### `benchmarks/{path.name}`{status}\n\n(settings: {settings}; {seconds:.0f} s wall "
            f"including compilation)\n\n```\n{out}\n```\n"
        )

    print("measuring the baselines ...", flush=True)
    n = 128 if args.quick else 1024
    rates = baseline_rates(n, 3 if args.quick else 7)
    ref = rates[0][1]
    lines = [
        "| path | rigs/s | ratio to ICP |",
        "|---|---|---|",
        *(f"| {name} | {rate:,.0f} | {rate / ref:.2f} |" for name, rate in rates),
    ]
    for name, seconds in PAPER_TABLE2.items():
        lines.append(
            f"| paper, {name} in MATLAB, {seconds} s per calibration (Table 2; **not measured "
            f"here**) | {1 / seconds:.1f} | "
            f"{1 / seconds / ref:.4f} |"
        )

    import jax

    platforms = sorted({d.platform for d in jax.devices()})
    accel = "no GPU" if platforms == ["cpu"] else "devices: " + ", ".join(platforms)
    header = (
        "# Benchmark results\n\n"
        f"Written by `python benchmarks/run_all.py{' --quick' if args.quick else ''}` on "
        f"{stamp}: {cpu_name()}, {os.cpu_count()} CPU cores, {accel}, Python "
        f"{platform.python_version()}, JAX {jax.__version__} ({jax.devices()[0].platform}); "
        f"whole run {time.perf_counter() - t_start:.0f} s; 1-min load average {load:.1f} at the "
        f"start and {os.getloadavg()[0]:.1f} at the end (other jobs share the cores). Settings: "
        f"{'--quick (small rig counts, noisy figures)' if args.quick else 'the scripts defaults'}"
        ", listed per script below. Throughputs are medians over repeated timed calls, compile "
        "excluded. Every ratio compares figures measured in the same run, except the paper's, "
        "quoted for context only. Figures on a shared machine vary by tens of per cent between "
        "runs."
        + (
            f" Not run this time (`--only`): {', '.join(f'`{n}`' for n in left_out)}."
            if left_out
            else ""
        )  # fmt: skip
        + "\n"
    )
    summary_table = (
        "## Summary\n\njaxcal against the NumPy, SciPy and OpenCV references, measured side by "
        "side in the same run (rows from the script outputs below; each script's first row is "
        "jaxcal's).\n\n"
        "| script | path | rigs/s | ratio (path / jaxcal) | jaxcal speed-up |\n"
        "|---|---|---|---|---|\n" + "\n".join(summary) + "\n"
    )
    baselines = (
        f"## Linear methods and baselines\n\n{n} rigs of 3 views × 3 spheres × 200 contour points, "
        "σ = 0.5 px, float64, jitted and vmapped, compile excluded (median of repeats). The "
        "paper's rows are its Table 2 MATLAB times for one calibration at a time, on the "
        "authors' machine, converted to calibrations/s: context only, not measured here and "
        "not a like-for-like comparison.\n\n" + "\n".join(lines) + "\n"
    )
    report = (
        header
        + "\n"
        + summary_table
        + "\n"
        + baselines
        + "\n## Benchmark scripts\n\n"
        + "\n".join(sections)
    )
    args.out.write_text(report)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
