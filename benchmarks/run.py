"""flexarm-jax performance benchmarks (``make bench`` = ``python benchmarks/run.py``).

Measures the shipped engine only (`benchmarks/shipped.py`: `simulate_batch`, its
``constant_model`` option and the sweep's sharded evaluation) on one model: ``tracking``,
SM-ADRC with the exact sign, paper preset (exact friction, no voltage limit, Ts = 1 ms), 15 s,
float32, tip-mass ratios geomspace(0.2, 18, B). Sections, all in one process and one run:

* runs/s vs batch size, against a numba ``prange`` loop and a NumPy loop of the same model;
* runs/s vs plant substeps S;
* the whole-process ``flexarm sweep`` of N runs against the numba loop on the same masses;
* the gradient of the mean IAE: reverse mode, checkpointed reverse mode, forward mode;
* where the time goes (operations and kernels per control period of the compiled program),
  compile times, the recompilation check, and each optimisation's measured effect;
* float64 agreement of the loops with JAX, and python-control on one run.

It writes docs/performance.md (the whole page), its plot docs/figures/performance.png and
results/bench.json. ``--quick`` is a small smoke run (short horizon, small batches) written to
results/ instead.
"""

from __future__ import annotations

import os
import sys

from flexarm_jax import host  # imports JAX; its backend starts later

# One XLA CPU device per core and XLA:CPU's multi-output fusion, set before JAX's backend
# starts (as every `flexarm` command does): the sweep engine splits its batch over the devices;
# `simulate_batch` runs on the first one as usual.
N_CORES = max(1, min(os.cpu_count() or 1, 8))
host.use_all_cores(N_CORES)

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import datetime  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import shlex  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy_loop  # noqa: E402
import report  # noqa: E402
import shipped  # noqa: E402
from measure import (  # noqa: E402
    interleaved,
    log,
    machine_description,
    masses_for,
    profile,
    timed,
    xla_buffers_mib,
)

import flexarm_jax as fj  # noqa: E402
from flexarm_jax.controllers import SMADRC  # noqa: E402
from flexarm_jax.params import PAPER_CONFIG, SimConfig  # noqa: E402
from flexarm_jax.scenarios import make_scenario  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONTROLLER = SMADRC(sign="exact")


def comma_ints(parser, text, default):
    """Comma-separated integers >= 1 from an option (``default`` when not given)."""
    if text is None:
        return default
    try:
        vals = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        vals = []
    if not vals or min(vals) < 1:
        parser.error(f"expected comma-separated integers >= 1; got {text!r}")
    return vals


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    rel = np.abs(a - b) / np.maximum(np.abs(b), 1e-300)
    return {
        "median": float(np.median(rel)),
        "p99": float(np.quantile(rel, 0.99)),
        "max": float(np.max(rel)),
    }


def _runs_per_s(batch, wall):
    return batch / wall if wall > 0 else None


def _ab_row(batch, off, on, off_name, on_name, **extra):
    """The row of an A/B ablation from the (wall s, CPU s) of the variant without (``off``)
    and with (``on``) the optimisation: runs/s of each (``<name>_runs_per_s``), the speed-up
    and the CPU-time ratio of ``on`` over ``off``, then ``extra``."""
    return {
        "batch": batch,
        f"{off_name}_runs_per_s": batch / off[0],
        f"{on_name}_runs_per_s": batch / on[0],
        "speedup": off[0] / on[0],
        "cpu_ratio": off[1] / on[1],
        **extra,
    }


# ------------------------------------------------------------------ sections
def forward_vs_batch(args, scenario, loops=True):
    """Every forward variant (+ numba, NumPy with ``loops``) on each batch size; float32,
    S = 1."""
    n_steps = scenario.n_steps(PAPER_CONFIG.ts)
    rows = []
    if loops:
        import numba_loop

        prob = numpy_loop.prepare(CONTROLLER, None, scenario, config=PAPER_CONFIG, dtype=np.float32)
        numba_loop.set_threads(args.threads)
        numba_loop.simulate_numba(prob, [1.0])  # compile the kernel
    chunk = getattr(args, "chunk_size", None)
    for b in args.batches:
        m = masses_for(b, np.float32)
        calls = {
            v: shipped.forward_call(v, CONTROLLER, scenario, PAPER_CONFIG, m, chunk)
            for v in shipped.FORWARD_VARIANTS
        }
        if loops and b <= args.numba_max:
            calls["numba"] = functools.partial(numba_loop.simulate_numba, prob, m)
        # at least 2 interleaved repeats, so that every row is a minimum (this VM is shared)
        reps = 3 if b * n_steps <= 2e7 else 2
        for name, call in calls.items():  # compile (numba already is): not timed
            if name != "numba":
                jax.block_until_ready(call())
        best = interleaved(calls, reps, warm=False)
        if loops and b <= args.numpy_max:
            w, cpu, out = timed(numpy_loop.simulate_numpy, prob, m, repeats=1, warm=False)
            best["numpy"] = (w, cpu, out)
        row = {"batch": b, "steps": n_steps}
        ref = shipped.iae_of(best["simulate_batch"][2])
        for impl, (wall, cpu, out) in best.items():
            iae = np.asarray(out["iae"]) if isinstance(out, dict) else shipped.iae_of(out)
            row[impl] = {
                "wall_s": wall,
                "cpu_s": cpu,
                "runs_per_s": _runs_per_s(b, wall),
                "iae_vs_simulate_batch": _rel(iae, ref),
            }
        rows.append(row)
        log(f"forward B={b}: " + ", ".join(f"{k} {v[0]:.3g} s" for k, v in best.items()))
    return rows


def ablation(args, scenario):
    """Each engine option added in turn (`shipped.ABLATION_VARIANTS`), one batch, S = 1."""
    m = masses_for(args.ablation_batch, np.float32)
    calls = {
        v: shipped.forward_call(v, CONTROLLER, scenario, PAPER_CONFIG, m)
        for v in shipped.ABLATION_VARIANTS
    }
    best = interleaved(calls, 3 if len(m) * scenario.n_steps(PAPER_CONFIG.ts) <= 1e8 else 1)
    rows = [
        {"variant": v, "batch": len(m), "wall_s": w, "cpu_s": c, "runs_per_s": len(m) / w}
        for v, (w, c, _) in best.items()
    ]
    log(f"ablation B={len(m)}: " + ", ".join(f"{r['variant']} {r['wall_s']:.3g} s" for r in rows))
    return rows


_FLAG_PROGRAM = """
import json, sys, time
sys.path.insert(0, {bench!r})
import jax, numpy as np
import shipped
from flexarm_jax import host
from flexarm_jax.controllers import SMADRC
from flexarm_jax.params import SimConfig
from flexarm_jax.scenarios import make_scenario
from measure import masses_for, timed
m = masses_for({batch}, np.float32)
call = shipped.forward_call("sweep engine", SMADRC(sign="exact"), make_scenario("tracking",
    {duration}), SimConfig(substeps={substeps}), m)
wall, cpu, out = timed(call, repeats=3)
print("RESULT " + json.dumps({{"wall_s": wall, "cpu_s": cpu, "fusion": host.multi_output_fusion(),
    "devices": jax.device_count(), "iae": np.asarray(out["iae"], float).tolist()}}))
"""


# the XLA flags of each process of `flag_ablation`: O9 adds the multi-output fusion to the
# engine's own regions (O3), O16 the copy analysis to the fusion (what every command sets)
FLAG_SETS = {
    "regions": [],
    "fusion": [host.FUSION_FLAG],
    "fusion + copy analysis": [host.FUSION_FLAG, host.COPY_ANALYSIS_FLAG],
}


def flag_ablation(args):
    """O9 and O16: the sweep engine under each of `FLAG_SETS`, each in its own process (XLA
    reads its flags once), alternating, best of 2 each; S = 1 and the largest S of the
    substep section. Returns (O9 rows, O16 rows)."""
    bench = os.path.dirname(os.path.abspath(__file__))
    o9, o16 = [], []
    for substeps in (1, max(args.substeps)):
        best = {}
        for _ in range(2):
            for label, extra in FLAG_SETS.items():
                env = {k: v for k, v in os.environ.items() if k not in ("JAX_ENABLE_X64",)}
                env["XLA_FLAGS"] = " ".join([f"{host.DEVICE_COUNT_FLAG}={N_CORES}", *extra])
                code = _FLAG_PROGRAM.format(
                    bench=bench,
                    batch=args.ablation_batch,
                    duration=args.duration,
                    substeps=substeps,
                )
                proc = subprocess.run(
                    [sys.executable, "-c", code], capture_output=True, text=True, env=env
                )
                if proc.returncode != 0:
                    raise RuntimeError(proc.stderr[-2000:])
                line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT ")][-1]
                r = json.loads(line[len("RESULT ") :])
                assert r["fusion"] == (host.FUSION_FLAG in extra)
                if label not in best or r["wall_s"] < best[label]["wall_s"]:
                    best[label] = r
        for rows, (on, off) in (
            (o9, (best["fusion"], best["regions"])),
            (o16, (best["fusion + copy analysis"], best["fusion"])),
        ):
            diff = np.abs(np.subtract(on["iae"], off["iae"]))
            rows.append(
                _ab_row(
                    args.ablation_batch,
                    (off["wall_s"], off["cpu_s"]),
                    (on["wall_s"], on["cpu_s"]),
                    "off",
                    "on",
                    substeps=substeps,
                    devices=on["devices"],
                    iae_rel_diff=_rel(on["iae"], off["iae"]),
                    iae_max_abs_diff=float(np.max(diff, initial=0.0)),
                )
            )
        speedups = f"O9 {o9[-1]['speedup']:.2f}x, O16 {o16[-1]['speedup']:.2f}x"
        log(f"flag ablation S={substeps}: {speedups}")
    return o9, o16


def forward_vs_substeps(args, scenario):
    """runs/s of simulate_batch and of the sweep engine (all metrics, and the tuner's score
    metrics) for each S, at one batch size."""
    rows = []
    m = masses_for(args.substep_batch, np.float32)
    for s in args.substeps:
        config = SimConfig(substeps=s)
        chunk = getattr(args, "chunk_size", None)
        calls = {
            v: shipped.forward_call(v, CONTROLLER, scenario, config, m, chunk)
            for v in ("simulate_batch", "sweep engine", shipped.SCORED)
        }
        reps = 3 if args.substep_batch * scenario.n_steps(config.ts) * s <= 5e7 else 2
        best = interleaved(calls, reps)
        row = {"substeps": s, "batch": args.substep_batch}
        for impl, (wall, cpu, _) in best.items():
            row[impl] = {"wall_s": wall, "cpu_s": cpu, "runs_per_s": _runs_per_s(len(m), wall)}
        rows.append(row)
        log(f"substeps S={s}: " + ", ".join(f"{k} {v[0]:.3g} s" for k, v in best.items()))
    return rows


def _with_setting(module, name, value, call):
    """``call`` run with ``module.name`` set to ``value`` (restored afterwards)."""

    def run():
        saved = getattr(module, name)
        setattr(module, name, value)
        try:
            return call()
        finally:
            setattr(module, name, saved)

    return run


def unroll_ablation(args, scenario):
    """O13: the sweep engine with its substep loop not unrolled (`sweep.SUBSTEP_UNROLL` = 1,
    shipped) against unrolled by 5 (the `SimConfig` default), at S = 10 and the largest S of
    the substep section, interleaved."""
    from flexarm_jax import sweep

    m = masses_for(args.substep_batch, np.float32)
    rows = []
    for s in sorted({10, max(args.substeps)}):
        base = shipped.forward_call("sweep engine", CONTROLLER, scenario, SimConfig(substeps=s), m)

        calls = {
            "unrolled": _with_setting(sweep, "SUBSTEP_UNROLL", None, base),
            "not unrolled": _with_setting(sweep, "SUBSTEP_UNROLL", 1, base),
        }
        reps = 2 if len(m) * scenario.n_steps(PAPER_CONFIG.ts) * s <= 5e7 else 1
        best = interleaved(calls, reps)
        (w5, c5, r5), (w1, c1, r1) = best["unrolled"], best["not unrolled"]
        rows.append(
            _ab_row(
                len(m),
                (w5, c5),
                (w1, c1),
                "unrolled",
                "not_unrolled",
                substeps=s,
                iae_rel_diff=_rel(shipped.iae_of(r1), shipped.iae_of(r5)),
            )
        )
        log(f"unroll ablation S={s}: {rows[-1]['speedup']:.2f}x")
    return rows


def window_ablation(args, scenario):
    """O14: the sweep engine (all metrics, S = 1) with its periods as three scans split at the
    6-7 s window of iae_6_7 (`sweep.WINDOW_SCANS`, shipped) against one scan, interleaved."""
    from flexarm_jax import sweep

    m = masses_for(args.ablation_batch, np.float32)
    base = shipped.forward_call("sweep engine", CONTROLLER, scenario, PAPER_CONFIG, m)

    calls = {
        "one scan": _with_setting(sweep, "WINDOW_SCANS", False, base),
        "three scans": _with_setting(sweep, "WINDOW_SCANS", True, base),
    }
    best = interleaved(calls, 3 if len(m) * scenario.n_steps(PAPER_CONFIG.ts) <= 1e8 else 1)
    (w1, c1, r1), (w3, c3, r3) = best["one scan"], best["three scans"]
    row = _ab_row(
        len(m),
        (w1, c1),
        (w3, c3),
        "one_scan",
        "three_scans",
        substeps=1,
        iae_6_7_max_abs_diff=float(np.max(np.abs(r1["iae_6_7"] - r3["iae_6_7"]))),
    )
    log(f"window ablation: {row['speedup']:.2f}x")
    return [row]


def check_ablation(args, scenario):
    """O15: the sweep engine (all metrics and score metrics, S = 1) with its divergence test
    on the outputs (`SimConfig.divergence_check = "auto"`, shipped: forward-only runs) against
    the test of every leaf of the loop state as well ("state"), interleaved; the metrics of
    both are compared: the IAE of the runs stable in both (median, 99th percentile and max of
    the relative difference: rounding, which the exact sign law amplifies near the stability
    edge) and the divergence flags. Mass ratios geomspace(0.1, 18, B): the smallest diverge
    (default gains)."""
    m = np.geomspace(0.1, 18.0, args.ablation_batch).astype(np.float32)
    rows = []
    for variant in ("sweep engine", shipped.SCORED):
        calls = {
            c: shipped.forward_call(variant, CONTROLLER, scenario, SimConfig(divergence_check=c), m)
            for c in ("state", "auto")
        }
        best = interleaved(calls, 3 if len(m) * scenario.n_steps(PAPER_CONFIG.ts) <= 1e8 else 1)
        (ws, cs, rs), (wo, co, ro) = best["state"], best["auto"]
        div_s, div_o = np.asarray(rs["diverged"]), np.asarray(ro["diverged"])
        stable = ~div_s & ~div_o
        rel = _rel(np.asarray(ro["iae"])[stable], np.asarray(rs["iae"])[stable])
        rows.append(
            _ab_row(
                len(m),
                (ws, cs),
                (wo, co),
                "state",
                "outputs",
                variant=variant,
                substeps=1,
                stable_iae_rel_diff=rel,
                diverged=int(np.sum(div_o)),
                diverged_flags_differ=int(np.sum(div_s != div_o)),
            )
        )
        log(f"divergence-check ablation ({variant}): {rows[-1]['speedup']:.2f}x")
    return rows


def profile_and_compile(scenario, batch):
    """Compile times and ops/kernels per period of the shipped batch program (traced and
    constant model), float32."""
    out = []
    m = jnp.asarray(masses_for(batch, np.float32))
    for constant in (False, True):
        t0 = time.perf_counter()
        low = shipped.compiled_forward(CONTROLLER, scenario, PAPER_CONFIG, m, constant)
        t1 = time.perf_counter()
        prof, _ = profile(low)
        t2 = time.perf_counter()
        row = {"variant": "constant model" if constant else "simulate_batch", "batch": batch}
        row.update(prof, trace_lower_s=t1 - t0, compile_s=t2 - t1)
        out.append(row)
        log(f"profile {row}")
    return out


def gradients(args, scenario):
    """Forward and the three gradient variants of the mean IAE over the batch, float32."""
    rows = []
    for b in args.grad_batches:
        m = jnp.asarray(masses_for(b, np.float32))
        gains = jax.tree.map(lambda x: jnp.float32(x), CONTROLLER.default_gains())
        fns, compile_s = {}, {}
        for v in shipped.GRADIENT_VARIANTS:
            f, loss = shipped.gradient_function(v, CONTROLLER, scenario, PAPER_CONFIG, m)
            t0 = time.perf_counter()
            fns[v] = f.lower(gains).compile()
            compile_s[v] = time.perf_counter() - t0
        fwd = jax.jit(loss).lower(gains).compile()
        calls = {"forward": functools.partial(fwd, gains)}
        calls.update({v: functools.partial(fns[v], gains) for v in fns})
        best = interleaved(calls, 5)  # ~1 s calls: 5 interleaved rounds ride out a busy moment
        tf = best["forward"][0]
        for v in fns:
            value, grad = best[v][2]
            g = np.array([float(x) for x in jax.tree.leaves(grad)])
            rows.append(
                {
                    "batch": b,
                    "variant": v,
                    "forward_s": tf,
                    "grad_s": best[v][0],
                    "ratio": best[v][0] / tf,
                    "compile_s": compile_s[v],
                    "xla_buffers_mib": xla_buffers_mib(fns[v]),
                    "loss": float(value),
                    "grad_max_abs": float(np.max(np.abs(g))) if np.all(np.isfinite(g)) else None,
                    "n_gains": len(g),
                }
            )
            log(f"gradient B={b} {v}: {best[v][0]:.3g} s = {best[v][0] / tf:.2f}x forward")
    return rows


def alternative_gradient_fn(space, model, mesh, mode: str):
    """The per-run gradients of the polish's batch computed the two other ways (for the
    comparison only): ``jax.jacfwd`` inside the per-run vmap (tangents run-major,
    "forward-per-run") or checkpointed reverse mode ("reverse")."""
    from flexarm_jax.sharding import batch_jit
    from flexarm_jax.simulate import run_closed_loop
    from flexarm_jax.tuning.targets import build_controller

    config = model.sim_config()
    if mode == "reverse":
        config = dataclasses.replace(config, checkpoint=True)

    def run_loss(th, sc, m, pl, eps):
        ctrl, gains = build_controller(space.target, space.full_vector(th), model.law, eps)
        return run_closed_loop(ctrl, gains, sc, m, pl, config, False).metrics.iae_bounded

    def flat(shared, batched):
        (eps,) = shared

        def one(th, sc, m, pl):
            def loss(t):
                value = run_loss(t, sc, m, pl, eps)
                return value, value

            if mode == "reverse":
                (value, _), grad = jax.value_and_grad(loss, has_aux=True)(th)
                return value, grad
            jac, value = jax.jacfwd(loss, has_aux=True)(th)
            return value, jac

        return jax.vmap(one)(*batched)

    return batch_jit(flat, mesh)


def tuner_gradients(args):
    """The polish stage's per-run gradients on one step's batch (the default `[polish]`
    settings: 16 candidates x 2 smoothing copies x the margin's coarse runs, S = 10, exact
    friction, tanh sign, float32, every device) in forward mode as the tuner computes them
    (`polish.loss_and_grad_fn`: one jvp of the batch per free gain), and the two other ways:
    which mode the tuner should use. Interleaved, best of 3."""
    from flexarm_jax import sharding
    from flexarm_jax.tuning import Run
    from flexarm_jax.tuning.config import NO_REQUIREMENTS, load_config
    from flexarm_jax.tuning.evaluate import Model, as_float, bucket, case_arrays
    from flexarm_jax.tuning.pipeline import polish_settings
    from flexarm_jax.tuning.polish import loss_and_grad_fn

    over = {"benchmark": {"duration": args.duration}, "requirements": NO_REQUIREMENTS}
    cfg = load_config(overrides=over)
    settings = polish_settings(cfg)
    mesh = sharding.resolve_mesh("auto")
    rows = []
    for target in ("pid", "pid-dob", "adrc", "sm-adrc", "sm-adrc-bl"):
        run = Run(cfg, target, 0, mesh=mesh, log=lambda m: None)
        rng = np.random.default_rng(0)
        lo, hi = run.space.log_lower, run.space.log_upper
        k = 2 if args.quick else settings.starts
        cases = run.objective.coarse
        thetas = lo + (hi - lo) * rng.uniform(0.3, 0.7, (k * settings.copies, run.space.dim))
        theta = np.repeat(thetas, len(cases), axis=0)
        scen, ratios, plant = case_arrays(list(cases) * len(thetas), args.duration)
        n = theta.shape[0]
        size = sharding.round_up(bucket(n), sharding.mesh_size(mesh))
        pad = np.concatenate([np.arange(n), np.full(size - n, n - 1)])
        batch = jax.tree.map(
            lambda x, p=pad: as_float(np.asarray(x)[p], jnp.float32), (theta, scen, ratios, plant)
        )
        model = Model(law="smooth", substeps=settings.substeps, vmax=cfg.benchmark.vmax)
        fns = {"forward": loss_and_grad_fn(run.space, model, mesh)}
        for mode in ("forward-per-run", "reverse"):
            fns[mode] = alternative_gradient_fn(run.space, model, mesh, mode)
        eps = (jnp.asarray(settings.eps, jnp.float32),)
        calls = {
            mode: functools.partial(lambda f, a, b: jax.block_until_ready(f(a, b)), f, eps, batch)
            for mode, f in fns.items()
        }
        best = interleaved(calls, 3)
        for mode in calls:
            loss = np.asarray(best[mode][2][0])[:n]
            rows.append(
                {
                    "target": target,
                    "mode": mode,
                    "gains": run.space.dim,
                    "runs": n,
                    "substeps": settings.substeps,
                    "wall_s": best[mode][0],
                    "runs_per_s": n / best[mode][0],
                    "mean_loss": float(np.mean(loss)),
                    "default": mode == "forward",
                }
            )
            log(f"tuner gradient {target} {mode}: {best[mode][0]:.3g} s for {n} runs")
    return rows


def sweep_vs_numba(args):
    """Whole-process `flexarm sweep` of N runs vs the numba loop on the same masses (median
    of repeats, the two alternating so that both see the same background load); both
    float32, the sweep with its default devices (one per core). The sweep's compile cache
    (`host.use_compile_cache`) starts empty: one cold run (compiles and writes the cache),
    then the timed warm runs, which read it, as every sweep after a user's first does (the
    numba loop is compiled beforehand, too)."""
    import numba_loop

    n = args.sweep_runs
    cmd = [sys.executable, "-m", "flexarm_jax.cli", "sweep", "--controller", "sm-adrc"]
    cmd += ["--scenario", "tracking", "--mass-ratio-range", "0.1", "18", str(n)]
    cmd += ["--duration", str(args.duration), "--no-progress"]
    drop = ("XLA_FLAGS", "JAX_ENABLE_X64", "JAX_COMPILATION_CACHE_DIR", "FLEXARM_COMPILE_CACHE")
    env = {k: v for k, v in os.environ.items() if k not in drop}
    scenario = make_scenario("tracking", args.duration)
    prob = numpy_loop.prepare(CONTROLLER, None, scenario, config=PAPER_CONFIG, dtype=np.float32)
    numba_loop.set_threads(args.threads)
    m = np.geomspace(0.1, 18.0, n).astype(np.float32)
    numba_loop.simulate_numba(prob, m[:2])  # compiled beforehand
    sweep_s, numba_s, summary = [], [], None
    with tempfile.TemporaryDirectory() as tmp:
        env["XDG_CACHE_HOME"] = os.path.join(tmp, "cache")  # an empty compile cache

        def sweep_once():
            t0 = time.perf_counter()
            proc = subprocess.run(
                [*cmd, "--out", os.path.join(tmp, "s.npz")],
                capture_output=True,
                text=True,
                env=env,
                check=True,
            )
            return time.perf_counter() - t0, json.loads(proc.stdout)

        cold_s, _ = sweep_once()
        cold_numba_s = timed(numba_loop.simulate_numba, prob, m, repeats=1, warm=False)[0]
        for _ in range(args.sweep_repeats):
            wall, summary = sweep_once()
            sweep_s.append(wall)
            numba_s.append(timed(numba_loop.simulate_numba, prob, m, repeats=1, warm=False)[0])
    # start-up alone: the interpreter importing the CLI and starting JAX's backend
    start = [sys.executable, "-c"]
    start += ["from flexarm_jax import cli, host; host.use_all_cores(); import jax; jax.devices()"]
    startup_s = []
    for _ in range(args.sweep_repeats):
        t0 = time.perf_counter()
        subprocess.run(start, env={**env, "FLEXARM_COMPILE_CACHE": "0"}, check=True)
        startup_s.append(time.perf_counter() - t0)
    import ml_dtypes

    out = {
        "runs": n,
        "command": "flexarm " + " ".join(cmd[3:]) + " --out OUT.npz",
        "startup_s": startup_s,
        "ml_dtypes": ml_dtypes.__version__,
        "sweep_process_s": sweep_s,
        "numba_s": numba_s,
        "sweep_cold_s": cold_s,
        "numba_after_cold_s": cold_numba_s,
        "ratio_cold": cold_numba_s / cold_s,
        "numba_threads": args.threads,
        "sweep_devices": summary["devices"]["n_devices"],
        "sweep_steady_runs_per_s": summary["steady_runs_per_s"],
        "ratio": float(np.median(numba_s) / np.median(sweep_s)),
    }
    log(f"sweep vs numba: {out}")
    return out


def recompile_check():
    core = __import__("flexarm_jax.simulate", fromlist=["_simulate_jit"])
    batch = __import__("flexarm_jax.batch", fromlist=["_batch_mass"])
    s = make_scenario("tracking", 0.05)
    before = (core._simulate_jit._cache_size(), batch._batch_mass._cache_size())
    for gains, mass in (({"wc": 5.0}, 1.0), ({"wc": 6.0, "eta": 4.0}, 0.5), (None, 3.0)):
        fj.simulate(CONTROLLER, gains, s, mass)
        fj.simulate_batch(CONTROLLER, gains, s, [mass, 2.0 * mass])
    after = (core._simulate_jit._cache_size(), batch._batch_mass._cache_size())
    out = {"simulate_new_entries": after[0] - before[0], "batch_new_entries": after[1] - before[1]}
    log(f"recompilation check: {out}")
    return out


def agreement(args):
    """float64: NumPy and numba against JAX (max |a - b| / max(|b|, 1) over metrics and runs)."""
    import numba_loop

    m = masses_for(args.agree_batch, np.float64)
    rows = []
    short = min(3.0, args.duration)
    cases = [
        (f"{short:g} s, exact friction, exact sign", short, SimConfig()),
        (
            f"{args.duration:g} s, friction off, exact sign",
            args.duration,
            SimConfig(friction="off"),
        ),
    ]
    for name, dur, cfg in cases:
        sc = make_scenario("tracking", dur)
        prob = numpy_loop.prepare(CONTROLLER, None, sc, config=cfg, dtype=np.float64)
        jx = fj.simulate_batch(CONTROLLER, None, sc, m, config=cfg).metrics
        row = {"case": name, "batch": len(m)}
        for label, other in (
            ("numba", numba_loop.simulate_numba(prob, m)),
            ("numpy", numpy_loop.simulate_numpy(prob, m)),
        ):
            dev = max(
                float(
                    np.max(
                        np.abs(np.asarray(other[k], float) - np.asarray(getattr(jx, k), float))
                        / np.maximum(np.abs(np.asarray(getattr(jx, k), float)), 1.0)
                    )
                )
                for k in numpy_loop.METRICS
            )
            row[f"{label}_max_dev"] = dev
        rows.append(row)
        log(f"agreement {row}")
    return rows


def baseline():
    import baseline_control

    if not baseline_control.available():
        log("python-control not installed: baseline skipped")
        return None
    sc = make_scenario("tracking")
    prob = numpy_loop.prepare(CONTROLLER, None, sc, config=PAPER_CONFIG, dtype=np.float64)
    w, _, out = timed(lambda: baseline_control.simulate_control(prob, 1.0), repeats=1, warm=False)
    ref = float(fj.simulate(CONTROLLER, None, sc, 1.0).metrics.iae)
    jax_s = timed(lambda: fj.simulate(CONTROLLER, None, sc, 1.0).metrics.iae, repeats=3)[0]
    res = {"wall_s": w, "jax_single_s": jax_s, "rel_diff_iae": abs(out["iae"] - ref) / ref}
    log(f"python-control: {res}")
    return res


# ------------------------------------------------------------------ main
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small smoke run (written to results/)")
    p.add_argument("--duration", type=float, default=None, help="scenario length, s (15)")
    p.add_argument("--batches", default=None, help="comma-separated batch sizes")
    p.add_argument("--substeps", default=None, help="comma-separated S values (1,10,50,100)")
    p.add_argument("--substep-batch", type=int, default=None, help="batch of the S section")
    p.add_argument("--grad-batches", default=None, help="gradient batch sizes (1024)")
    p.add_argument("--ablation-batch", type=int, default=None, help="batch of the ablation")
    p.add_argument("--sweep-runs", type=int, default=None, help="runs of the sweep (65536)")
    p.add_argument("--sweep-repeats", type=int, default=None, help="repeats, median (3)")
    p.add_argument("--numpy-max", type=int, default=None, help="largest batch for NumPy")
    p.add_argument("--numba-max", type=int, default=None, help="largest batch for numba")
    p.add_argument("--threads", type=int, default=N_CORES, help="numba threads")
    p.add_argument("--agree-batch", type=int, default=None, help="batch of the agreement checks")
    p.add_argument("--doc", default=None, help="markdown page to write")
    p.add_argument("--json", default=None, help="JSON results path")
    p.add_argument(
        "--page-only",
        action="store_true",
        help="measure nothing: rewrite the page and plot from the JSON results of a run",
    )
    args = p.parse_args(argv)
    q = args.quick

    def ints(text, default):
        return comma_ints(p, text, default)

    args.duration = args.duration or (1.5 if q else 15.0)
    if not (math.isfinite(args.duration) and args.duration > 0):
        p.error(f"--duration must be a time in s, > 0; got {args.duration}")
    args.batches = ints(args.batches, [1, 64] if q else [1, 64, 1024, 4096, 16384, 65536])
    args.substeps = ints(args.substeps, [1, 10] if q else [1, 10, 50, 100])
    args.substep_batch = args.substep_batch or (64 if q else 4096)
    args.grad_batches = ints(args.grad_batches, [32] if q else [1024])
    args.ablation_batch = args.ablation_batch or (64 if q else 4096)
    args.sweep_runs = args.sweep_runs or (256 if q else 65536)
    args.sweep_repeats = args.sweep_repeats or (1 if q else 3)
    args.numpy_max = args.numpy_max or (64 if q else 4096)
    args.numba_max = args.numba_max or (256 if q else 65536)
    args.agree_batch = args.agree_batch or (16 if q else 1024)
    args.doc = args.doc or os.path.join(ROOT, "results" if q else "docs", "performance.md")
    args.json = args.json or os.path.join(
        ROOT, "results", "bench_quick.json" if q else "bench.json"
    )
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.page_only:
        with open(args.json) as f:
            res = json.load(f)
        figure = os.path.join(
            os.path.dirname(os.path.abspath(args.doc)), "figures", "performance.png"
        )
        report.plot(res, figure)
        report.write_page(res, args.doc, figure)
        log(f"rewrote {args.doc} and {figure} from {args.json} (measured {res['date']})")
        return
    t_start = time.perf_counter()
    argv = sys.argv[1:] if argv is None else argv
    res = {
        "command": " ".join(["python benchmarks/run.py", *(shlex.quote(a) for a in argv)]),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": machine_description(),
        "duration": args.duration,
        "threads": args.threads,
        "devices": jax.device_count(),
        "n_steps": round(args.duration / PAPER_CONFIG.ts),
    }
    log(f"machine: {res['machine']}")
    jax.config.update("jax_enable_x64", False)
    sc = make_scenario("tracking", args.duration)
    res["recompile"] = recompile_check()
    res["profile"] = profile_and_compile(sc, 1024 if not args.quick else 64)
    res["forward"] = forward_vs_batch(args, sc)
    res["ablation"] = ablation(args, sc)
    res["fusion"], res["copy_analysis"] = flag_ablation(args)
    res["substeps"] = forward_vs_substeps(args, sc)
    res["unroll"] = unroll_ablation(args, sc)
    res["window"] = window_ablation(args, sc)
    res["check"] = check_ablation(args, sc)
    res["gradients"] = gradients(args, sc)
    res["tuner_gradients"] = tuner_gradients(args)
    res["sweep"] = sweep_vs_numba(args)
    jax.config.update("jax_enable_x64", True)
    b64 = 1024 if not args.quick else 64
    m64 = masses_for(b64, np.float64)
    call = shipped.forward_call("simulate_batch", CONTROLLER, sc, PAPER_CONFIG, m64)
    res["float64"] = {"batch": b64, "wall_s": timed(call, repeats=2)[0]}
    res["agreement"] = agreement(args)
    res["baseline"] = baseline()
    jax.config.update("jax_enable_x64", False)
    res["load_end"] = [round(x, 2) for x in os.getloadavg()]
    res["total_s"] = time.perf_counter() - t_start
    figure = os.path.join(os.path.dirname(os.path.abspath(args.doc)), "figures", "performance.png")
    report.plot(res, figure)
    report.write_page(res, args.doc, figure)
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(res, f, indent=1, default=str)
    for name, val, ok in report.targets(res):
        log(f"target {'met' if ok else 'NOT met'}: {name}: {val}")
    log(f"wrote {args.doc}, {figure} and {args.json} in {res['total_s']:.0f} s")


if __name__ == "__main__":
    main()
