"""Throughput and peak memory of a large sweep (mass ratios x a 2-D gain grid).

    .venv/bin/python benchmarks/sweep_throughput.py --runs 100000 --doc docs/sweeps.md
    .venv/bin/python benchmarks/sweep_throughput.py --runs 1000000 --doc docs/sweeps.md

Reports (JSON on stdout): runs/s over the whole process (interpreter start, imports, compile,
all chunks, result assembly) and in steady state (chunks after each case's first one, i.e.
without compilation), the compile-including first chunk, and the peak resident memory
(getrusage ru_maxrss), and the machine's load average (other processes share the CPUs and
slow the runs down). The grid is 1000 log-spaced mass ratios in [0.05, 25] times a wc x wo
grid sized to give --runs points; every run is a full --duration s closed-loop simulation.
Like every `flexarm` command it sets one XLA CPU device per core and multi-output fusion
before JAX starts (`flexarm_jax.host`; ``--devices N`` asks for N). ``--doc FILE`` keeps this
run's row (by run count) in ``docs/sweeps/throughput.json`` and rewrites the table between
the markers in FILE from it.
"""

import time

T_START = time.perf_counter()  # before importing JAX: the whole-process clock

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import os  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402


def _factor(n):
    """(a, b) with a * b = n and a the largest divisor <= sqrt(n)."""
    a = math.isqrt(n)
    while n % a:
        a -= 1
    return a, n // a


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=100_000, help="multiple of --n-mass")
    p.add_argument("--n-mass", type=int, default=1000)
    p.add_argument("--controller", default="sm-adrc")
    p.add_argument("--sign", default="exact")
    p.add_argument("--preset", default="paper", choices=("paper", "realistic"))
    p.add_argument("--duration", type=float, default=15.0, help="s per run")
    p.add_argument("--chunk-size", type=int, default=None, help="default: sweep.DEFAULT_CHUNK")
    p.add_argument("--devices", type=int, default=None, help="default: one per core")
    p.add_argument("--x64", action="store_true")
    p.add_argument("--out", default=None, help="also write the result JSON here")
    p.add_argument("--save", default=None, help="write the sweep itself (.npz)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--doc", default=None, help="rewrite the throughput table in this page")
    args = p.parse_args(argv)
    if args.runs % args.n_mass:
        p.error(f"--runs must be a multiple of --n-mass ({args.n_mass}); got {args.runs}")
    if args.devices is not None and args.devices < 1:
        p.error(f"--devices must be >= 1; got {args.devices}")
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from flexarm_jax.host import use_all_cores

    use_all_cores(args.devices)
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    from flexarm_jax.sweep import DEFAULT_CHUNK, make_cases, run_sweep

    args.chunk_size = args.chunk_size or DEFAULT_CHUNK

    a, b = _factor(args.runs // args.n_mass)
    grid = [f"mass_ratio=0.05:25:{args.n_mass}:log", f"wc=1:20:{a}:log", f"wo=10:200:{b}:log"]
    cases = make_cases(
        (args.controller,),
        signs=(args.sign,),
        presets=(args.preset,),
        duration=args.duration,
    )
    load_before = os.getloadavg()
    t_sweep = time.perf_counter()
    res = run_sweep(
        cases,
        None,
        grid,
        chunk_size=args.chunk_size,
        mesh="auto",
        progress=not args.no_progress,
    )
    sweep_s = time.perf_counter() - t_sweep
    if args.save:
        res.save(args.save)
    total_s = time.perf_counter() - T_START
    info = res.info
    out = {
        "runs": info["runs"],
        "grid": grid,
        "case": res.cases[0]["label"],
        "duration_s_per_run": args.duration,
        "steps_per_run": round(args.duration / 1e-3),
        "chunk_size": args.chunk_size,
        "chunks": info["chunks"],
        "dtype": info["dtype"],
        "devices": info["devices"],
        "process_wall_s": total_s,
        "sweep_wall_s": sweep_s,
        "first_chunk_s": info["first_chunk_s"][0],
        "runs_per_s_whole_process": info["runs"] / total_s,
        "runs_per_s_sweep": info["runs"] / sweep_s,
        "runs_per_s_steady": info["steady_runs_per_s"],
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "diverged": int(res.metrics["diverged"].sum()),
        "cpu_count": os.cpu_count(),
        "load_avg_1min_before_after": [load_before[0], os.getloadavg()[0]],
        "jax": jax.__version__,
        "date": time.strftime("%Y-%m-%d"),
        "command": "python benchmarks/sweep_throughput.py " + " ".join(argv or sys.argv[1:]),
    }
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    if args.doc:
        write_doc(args.doc, out)
    return 0


BEGIN, END = "<!-- sweep_throughput table: begin -->", "<!-- sweep_throughput table: end -->"


def table(rows) -> str:
    """The markdown table of the kept rows (one per run count)."""
    lines = [
        "| command | runs | devices | wall, whole process | runs/s whole process | "
        "runs/s steady | first chunk (compile + chunk) | peak RSS | diverged | load avg "
        "before, after | date |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|",
    ]
    for r in sorted(rows, key=lambda r: r["runs"]):
        lines.append(
            f"| `{r['command']}` | {r['runs']} | {r['devices']['n_devices']} | "
            f"{r['process_wall_s']:.1f} s | {r['runs_per_s_whole_process']:.0f} | "
            f"{r['runs_per_s_steady']:.0f} | {r['first_chunk_s']:.1f} s | "
            f"{r['peak_rss_mib']:.0f} MiB | {r['diverged']} | "
            f"{r['load_avg_1min_before_after'][0]:.1f}, {r['load_avg_1min_before_after'][1]:.1f}"
            f" | {r['date']} |"
        )
    return "\n".join(lines)


def write_doc(path: str, row: dict):
    """Keep ``row`` in docs/sweeps/throughput.json (replacing the row of the same run count)
    and rewrite the table between `BEGIN` and `END` in ``path``."""
    store = os.path.join(os.path.dirname(os.path.abspath(path)), "sweeps", "throughput.json")
    rows = []
    if os.path.exists(store):
        with open(store) as f:
            rows = [r for r in json.load(f) if r["runs"] != row["runs"]]
    rows.append(row)
    os.makedirs(os.path.dirname(store), exist_ok=True)
    with open(store, "w") as f:
        json.dump(rows, f, indent=1)
        f.write("\n")
    with open(path) as f:
        text = f.read()
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{path}: no {BEGIN} ... {END} markers")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    with open(path, "w") as f:
        f.write(head + BEGIN + "\n" + table(rows) + "\n" + END + tail)


if __name__ == "__main__":
    sys.exit(main())
