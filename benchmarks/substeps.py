"""Runs/s of the shipped batch path vs plant substeps S, per-substep signal evaluation vs the
per-period recurrences (`SimConfig.signals`), and the agreement of the two.

    .venv/bin/python benchmarks/substeps.py            # writes docs/substeps.md

The batch is the tuner's: 256 SM-ADRC gain sets (paper gains jittered) x the six runs of the
robust benchmark (docs/benchmark.md#the-robust-benchmark: 10 V, exact sign and friction, 15 s),
float32, sharded over one XLA CPU device per core, as `flexarm_jax.tuning.evaluate` runs it.
Each timing is the best of 2 calls after a compiling one.
"""

import os
import sys

if "jax" not in sys.modules:
    os.environ.setdefault(
        "XLA_FLAGS", f"--xla_force_host_platform_device_count={min(os.cpu_count() or 1, 8)}"
    )

import argparse
import time

import numpy as np


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sets", type=int, default=256)
    p.add_argument("--substeps", type=int, nargs="+", default=[1, 10, 50, 100])
    p.add_argument("--out", default="docs/substeps.md")
    args = p.parse_args(argv)

    import jax

    from flexarm_jax.io import write_text_atomic
    from flexarm_jax.sharding import resolve_mesh
    from flexarm_jax.tuning.evaluate import Model, benchmark_cases, evaluate
    from flexarm_jax.tuning.targets import GainSpace

    mesh = resolve_mesh("auto")
    space = GainSpace.default("sm-adrc", ratios={})  # log-gains, as measured
    rng = np.random.default_rng(0)
    thetas = space.encode()[None] + 0.05 * rng.standard_normal((args.sets, space.dim))
    cases = benchmark_cases()
    rows = []
    for s in args.substeps:
        out = {}
        for mode in ("exact", "recurrence"):
            m = Model(substeps=s, signals=mode)
            evaluate(space, thetas, cases, m, mesh=mesh)
            best, metrics = np.inf, None
            for _ in range(2):
                t0 = time.perf_counter()
                metrics = evaluate(space, thetas, cases, m, mesh=mesh)
                best = min(best, time.perf_counter() - t0)
            out[mode] = (best, metrics)
        n = args.sets * len(cases)
        (te, me), (tr, mr) = out["exact"], out["recurrence"]
        same = np.isclose(me.iae, mr.iae, rtol=1e-4) & (me.diverged == mr.diverged)
        rows.append(f"| {s} | {n / te:.0f} | {n / tr:.0f} | {te / tr:.1f}x | {np.mean(same):.1%} |")
        print(rows[-1], flush=True)
    text = "\n".join(
        [
            "<!-- written by `python benchmarks/substeps.py`; do not edit by hand -->",
            "# Plant substeps: per-substep signals vs per-period recurrences",
            "",
            f"{args.sets} SM-ADRC gain sets x the 6 runs of the "
            "[robust benchmark](benchmark.md#the-robust-benchmark) (15 s, 10 V, exact sign and "
            f"friction, float32) on {jax.device_count()} XLA {jax.devices()[0].platform} device(s);"
            f" {time.strftime('%Y-%m-%d')}. Runs/s after compilation (best of 2).",
            "The last column: runs whose IAE agrees to 1e-4 and whose divergence flag agrees "
            "(float32 rounding differs between the two; the exact sign is chaotic).",
            "",
            "| S | runs/s, signals = exact | runs/s, signals = recurrence | speed-up | same IAE |",
            "|---|---|---|---|---|",
            *rows,
            "",
        ]
    )
    write_text_atomic(args.out, text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
