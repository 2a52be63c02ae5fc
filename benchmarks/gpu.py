"""Optional: the benchmark's JAX batches on a GPU (``python benchmarks/gpu.py``).

Needs a CUDA/ROCm jaxlib and a visible GPU; the project never requires one. It measures the
same model and scenario as benchmarks/run.py (tracking, SM-ADRC, exact sign, paper preset,
geomspace(0.2, 18, B) mass ratios) on the first GPU: the shipped `simulate_batch` and the
optimised variant (`run.simulate_fast`; off the CPU its materialised regions are
optimization barriers), batches 1..65536, and `value_and_grad` of the mean IAE over 64 and
1024 masses (plain scan and nested checkpointing), in float32 and optionally float64.
Results: results/gpu.json and a markdown table on stdout (paste it into docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax
import jax.numpy as jnp
import numpy as np
import run as bench

from flexarm_jax.controllers import SMADRC
from flexarm_jax.params import PAPER_CONFIG, PAPER_PLANT
from flexarm_jax.scenarios import make_scenario


def gpu_device():
    """The first GPU, or None."""
    try:
        devices = jax.devices("gpu")
    except RuntimeError:
        return None
    return devices[0] if devices else None


def measure(dtype, batches, grad_batches, duration, log=print):
    controller, config, plant = SMADRC(sign="exact"), PAPER_CONFIG, PAPER_PLANT
    scenario = make_scenario("tracking", duration)
    n_steps = scenario.n_steps(config.ts)
    gains = jax.tree.map(lambda x: jnp.asarray(x, dtype), controller.default_gains())
    rows = []
    for b in batches:
        m = jnp.asarray(bench.masses_for(b, dtype))
        reps = 3 if b * n_steps <= 1e8 else 1
        comp = bench.core._batch_mass.lower(
            controller, gains, scenario, m, plant, config, False
        ).compile()
        t0 = time.perf_counter()
        jax.block_until_ready(comp(controller, gains, scenario, m, plant))
        first = time.perf_counter() - t0
        core_s, _, _ = bench.timed(comp, controller, gains, scenario, m, plant, repeats=reps)
        f = bench.fast_batch(controller, config, bench.FAST)
        call, _, _ = bench.compiled_call(f, bench.FAST, gains, scenario, m, plant)
        fast_s, _, _ = bench.timed(call, repeats=reps)
        row = {
            "batch": b,
            "core_s": core_s,
            "core_first_call_s": first,
            "fast_s": fast_s,
            "core_steps_per_s": b * n_steps / core_s,
            "fast_steps_per_s": b * n_steps / fast_s,
        }
        rows.append(row)
        log(f"{np.dtype(dtype).name} B={b}: core {core_s:.3f} s, optimised {fast_s:.3f} s")
    grads = []
    args = argparse.Namespace(duration=duration)
    helper = bench.Bench(args)
    for b in grad_batches:
        for name, loss in helper.grad_variants():
            vg, g, m, t_compile = helper.compile_grad(loss, dtype, b)
            fwd = jax.jit(loss).lower(g, m).compile()
            tf, _, _ = bench.timed(fwd, g, m, repeats=2)
            tg, _, _ = bench.timed(vg, g, m, repeats=2)
            mem = vg.memory_analysis()
            mib = None
            if mem is not None:
                mib = (
                    mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes
                ) / 2**20
            grads.append(
                {
                    "batch": b,
                    "variant": name,
                    "forward_s": tf,
                    "value_and_grad_s": tg,
                    "ratio": tg / tf,
                    "compile_s": t_compile,
                    "xla_buffers_mib": mib,
                }
            )
            log(f"grad B={b} {name}: fwd {tf:.3f} s, vg {tg:.3f} s, {mib} MiB")
    return {"forward": rows, "gradients": grads, "n_steps": n_steps}


def markdown(res):
    lines = [
        f"GPU: {res['device']} (jax {res['jax']}), command `{res['command']}`",
        "",
        "| dtype | B | core s | optimised s | core steps/s | optimised steps/s |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for dtype, sec in res["sections"].items():
        for r in sec["forward"]:
            lines.append(
                f"| {dtype} | {r['batch']} | {r['core_s']:.3g} | {r['fast_s']:.3g} | "
                f"{r['core_steps_per_s']:.3g} | {r['fast_steps_per_s']:.3g} |"
            )
    lines += [
        "",
        "| dtype | B | variant | forward s | value_and_grad s | ratio | XLA MiB |",
        "|---|---:|---|---:|---:|---:|---:|",
    ]
    for dtype, sec in res["sections"].items():
        for r in sec["gradients"]:
            lines.append(
                f"| {dtype} | {r['batch']} | {r['variant']} | {r['forward_s']:.3g} | "
                f"{r['value_and_grad_s']:.3g} | {r['ratio']:.3g} | "
                f"{r['xla_buffers_mib'] or 0:.3g} |"
            )
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description="flexarm-jax benchmark batches on a GPU (optional)")
    p.add_argument("--batches", default="1,64,1024,16384,65536")
    p.add_argument("--grad-batches", default="64,1024")
    p.add_argument("--duration", type=float, default=15.0)
    p.add_argument("--float64", action="store_true", help="also measure float64")
    p.add_argument("--json", default=os.path.join(bench.ROOT, "results", "gpu.json"))
    args = p.parse_args(argv)
    try:
        batches = [int(x) for x in args.batches.split(",")]
        grad_batches = [int(x) for x in args.grad_batches.split(",") if x]
    except ValueError:
        p.error("--batches and --grad-batches must be comma-separated integers")
    if min(batches) < 1 or (grad_batches and min(grad_batches) < 1):
        p.error("batch sizes must be >= 1")
    device = gpu_device()
    if device is None:
        print(
            "no GPU visible to JAX (jax.devices('gpu') is empty): nothing measured", file=sys.stderr
        )
        return 2
    jax.config.update("jax_default_device", device)
    res = {
        "device": str(device),
        "jax": jax.__version__,
        "host": platform.node(),
        "command": "python benchmarks/gpu.py " + " ".join(argv or sys.argv[1:]),
        "sections": {},
    }
    for dtype in (np.float32, np.float64) if args.float64 else (np.float32,):
        jax.config.update("jax_enable_x64", dtype is np.float64)
        res["sections"][np.dtype(dtype).name] = measure(
            dtype, batches, grad_batches, args.duration, log=bench.log
        )
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(res, f, indent=1)
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
