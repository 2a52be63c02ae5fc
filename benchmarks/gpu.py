"""The benchmark's JAX tables on JAX's default backend (``python benchmarks/gpu.py``): on a GPU
when one is visible, else on the CPU (``--quick`` is a tiny CPU smoke run).

Same model and shipped calls as benchmarks/run.py (`benchmarks/shipped.py`: `simulate_batch`,
its constant model, the sweep engine over every visible device), float32, batches up to 10^6
runs, plant substeps S, and the gradient of the mean IAE (reverse, checkpointed reverse,
forward mode). No numba/NumPy loops. It writes results/gpu.md (the same forward, substep and
gradient tables as docs/performance.md, with the device) and results/gpu.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax
import report
import run as bench
from measure import log, machine_description

from flexarm_jax.scenarios import make_scenario


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="tiny smoke run (any backend)")
    p.add_argument("--duration", type=float, default=None, help="s per run (15)")
    p.add_argument("--batches", default=None, help="default 1,1024,16384,65536,262144,1000000")
    p.add_argument("--substeps", default=None, help="default 1,10,50,100")
    p.add_argument("--substep-batch", type=int, default=None, help="default 65536")
    p.add_argument("--grad-batches", default=None, help="default 1024,16384")
    p.add_argument("--chunk-size", type=int, default=None, help="sweep chunk (default 262144)")
    p.add_argument("--out", default=os.path.join(bench.ROOT, "results", "gpu.md"))
    p.add_argument("--json", default=os.path.join(bench.ROOT, "results", "gpu.json"))
    args = p.parse_args(argv)
    q = args.quick

    def ints(text, default):
        return bench.comma_ints(p, text, default)

    args.duration = args.duration or (0.2 if q else 15.0)
    args.batches = ints(args.batches, [1, 16] if q else [1, 1024, 16384, 65536, 262144, 10**6])
    args.substeps = ints(args.substeps, [1, 2] if q else [1, 10, 50, 100])
    args.substep_batch = args.substep_batch or (16 if q else 65536)
    args.grad_batches = ints(args.grad_batches, [8] if q else [1024, 16384])
    args.chunk_size = args.chunk_size or (16 if q else 262144)
    return args


def main(argv=None):
    args = parse_args(argv)
    t0 = time.perf_counter()
    jax.config.update("jax_enable_x64", False)
    device = jax.devices()[0]
    res = {
        "command": "python benchmarks/gpu.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "machine": machine_description(),
        "backend": jax.default_backend(),
        "device": f"{device.platform}: {device.device_kind} x {jax.device_count()}",
        "duration": args.duration,
    }
    log(f"backend {res['backend']}, {res['device']}")
    sc = make_scenario("tracking", args.duration)
    res["forward"] = bench.forward_vs_batch(args, sc, loops=False)
    res["substeps"] = bench.forward_vs_substeps(args, sc)
    res["gradients"] = bench.gradients(args, sc)
    res["total_s"] = time.perf_counter() - t0
    text = "\n".join(
        [
            "# Benchmark tables on JAX's default backend",
            "",
            "<!-- written by benchmarks/gpu.py: do not edit by hand -->",
            "",
            f"`{res['command']}` on {res['device']} (JAX {jax.__version__}), {res['date']}, "
            f"{res['total_s']:.0f} s. Model as in docs/performance.md, {args.duration:g} s "
            "runs, float32; runs/s after compilation.",
            "",
            "## Throughput vs batch size (S = 1)",
            "",
            report.forward_table(res["forward"]),
            "",
            "## Throughput vs plant substeps S",
            "",
            report.substeps_table(res["substeps"]),
            "",
            "## Gradients of the mean IAE",
            "",
            report.gradient_table(res["gradients"]),
            "",
        ]
    )
    for path in (args.out, args.json):
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(text)
    with open(args.json, "w") as f:
        json.dump(res, f, indent=1, default=str)
    print(text)
    log(f"wrote {args.out} and {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
