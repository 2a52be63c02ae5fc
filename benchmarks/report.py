"""docs/performance.md and its plot, written from one run of benchmarks/run.py (no number on the
page is typed by hand). `benchmarks/gpu.py` writes the same tables for its device."""

from __future__ import annotations

import itertools
import json
import os

SCORED = "sweep engine, score metrics"
NO_O11 = "reverse, checkpointed, gains shared (without O11)"  # shipped.py's ablation variant
IMPLS = ("simulate_batch", "constant model", "sweep engine", SCORED, "numba", "numpy")
LABELS = {
    "constant model, forward only": "constant model + SimConfig(forward_only=True)",
    "simulate_batch": "simulate_batch",
    "constant model": "simulate_batch(constant_model=True)",
    "sweep engine, gains traced": "sweep engine without O12 (gains traced per run)",
    "sweep engine": "sweep engine (constant model and gains, forward only, all devices)",
    SCORED: "sweep engine, only iae and diverged (the metrics the tuner reads)",
    "numba": "numba prange loop",
    "numpy": "NumPy loop",
}


def fmt(x, digits=3):
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if x == 0:
        return "0"
    if abs(x) >= 1e5 or abs(x) < 1e-3:
        return f"{x:.2e}"
    return f"{x:.{digits}g}"


def forward_table(rows):
    impls = [i for i in IMPLS if any(r.get(i) for r in rows)]
    head = "| B | " + " | ".join(f"{LABELS[i]} runs/s" for i in impls) + " | "
    head += "sweep engine / numba | IAE rel. diff. vs simulate_batch, median / max |"
    lines = [head, "|---:|" + "---:|" * len(impls) + "---:|---|"]
    for r in rows:
        cells = [fmt(r[i]["runs_per_s"]) if r.get(i) else "not run" for i in impls]
        nb, sw = r.get("numba"), r.get("sweep engine")
        ratio = fmt(nb["wall_s"] / sw["wall_s"]) if nb and sw else "-"
        diffs = ", ".join(
            f"{i}: {fmt(r[i]['iae_vs_simulate_batch']['median'])} / "
            f"{fmt(r[i]['iae_vs_simulate_batch']['max'])}"
            for i in ("constant model", "sweep engine", SCORED)
            if r.get(i)
        )
        lines.append(f"| {r['batch']} | " + " | ".join(cells) + f" | {ratio} | {diffs} |")
    return "\n".join(lines)


def substeps_table(rows):
    lines = [
        "| S | B | simulate_batch runs/s | sweep engine runs/s | cost of S vs S = 1 (sweep) "
        "| sweep engine, only iae and diverged, runs/s |",
        "|---:|---:|---:|---:|---:|---:|",
    ]
    base = next((r for r in rows if r["substeps"] == 1), None)
    for r in rows:
        rel = r["sweep engine"]["wall_s"] / base["sweep engine"]["wall_s"] if base else None
        lines.append(
            f"| {r['substeps']} | {r['batch']} | {fmt(r['simulate_batch']['runs_per_s'])} | "
            f"{fmt(r['sweep engine']['runs_per_s'])} | {fmt(rel)} | "
            f"{fmt(r[SCORED]['runs_per_s']) if r.get(SCORED) else '-'} |"
        )
    return "\n".join(lines)


TUNER_MODE_TIE = 0.05
TUNER_MODE_TARGET = (
    "the tuner's gradient uses the fastest mode, within 5 % (polish batch, S = 10, every target)"
)


def tuner_gradient_table(rows):
    if not rows:
        return "(not measured)"
    out = [
        "| target | free gains | mode | runs | S | wall s | runs/s | mean loss | default |",
        "|---|---:|---|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['target']} | {r['gains']} | {r['mode']} | {r['runs']} | {r['substeps']} | "
            f"{fmt(r['wall_s'])} | {fmt(r['runs_per_s'])} | {fmt(r['mean_loss'])} | "
            f"{'yes' if r['default'] else ''} |"
        )
    return "\n".join(out)


def gradient_table(rows):
    lines = [
        "| B | variant | forward s | gradient s | gradient / forward | compile s | "
        "XLA buffers MiB | loss | max abs gradient |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        g = "non-finite" if r["grad_max_abs"] is None else fmt(r["grad_max_abs"])
        lines.append(
            f"| {r['batch']} | {r['variant']} | {fmt(r['forward_s'])} | {fmt(r['grad_s'])} | "
            f"{fmt(r['ratio'])} | {fmt(r['compile_s'])} | {fmt(r['xla_buffers_mib'])} | "
            f"{r['loss']:.6g} | {g} |"
        )
    return "\n".join(lines)


def profile_table(rows):
    lines = [
        "| program | B | ops/period before XLA's passes | ops/period after fusion | "
        "duplication | kernels/period | trace + lower s | compile s |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {LABELS[r['variant']]} | {r['batch']} | {fmt(r['ops_unoptimised'])} | "
            f"{fmt(r['ops_fused'])} | {fmt(r['duplication'])} | {fmt(r['kernels'])} | "
            f"{fmt(r['trace_lower_s'])} | {fmt(r['compile_s'])} |"
        )
    return "\n".join(lines)


def effects(res):
    """(optimisation, where, measured effect) from the rows of this run."""
    out = []
    abl = res.get("ablation", [])
    names = {
        "constant model": "O4 constant model: plant and scenario compiled in (1 device)",
        "constant model, forward only": "O8 forward only: no state freeze after a divergence",
        "sweep engine, gains traced": f"O5 split over {res['devices']} devices",
        "sweep engine": "O12 unswept gains compiled in as constants (= the sweep engine)",
    }
    for prev, row in itertools.pairwise(abl):
        out.append(
            (
                names.get(row["variant"], row["variant"]),
                f"B = {row['batch']}, on top of the row above",
                f"speed-up {prev['wall_s'] / row['wall_s']:.2f}x (CPU time "
                f"{prev['cpu_s'] / row['cpu_s']:.2f}x)",
            )
        )
    if len(abl) > 1:
        out.append(
            (
                "all of them: sweep engine vs simulate_batch",
                f"B = {abl[0]['batch']}",
                f"speed-up {abl[0]['wall_s'] / abl[-1]['wall_s']:.2f}x",
            )
        )
    for row in res.get("fusion", []):
        out.append(
            (
                "O9 XLA:CPU multi-output fusion instead of the engine's regions (O3)",
                f"sweep engine, B = {row['batch']}, S = {row['substeps']}, "
                f"{row['devices']} devices, own processes",
                f"speed-up {row['speedup']:.2f}x (CPU time {row['cpu_ratio']:.2f}x; "
                f"{fmt(row['off_runs_per_s'])} -> {fmt(row['on_runs_per_s'])} runs/s; "
                f"IAE rel. diff. median {row['iae_rel_diff']['median']:.2g})",
            )
        )
    for row in res.get("copy_analysis", []):
        out.append(
            (
                "O16 XLA's copy insertion with region analysis, on top of the fusion (O9)",
                f"sweep engine, B = {row['batch']}, S = {row['substeps']}, "
                f"{row['devices']} devices, own processes",
                f"speed-up {row['speedup']:.2f}x (CPU time {row['cpu_ratio']:.2f}x; "
                f"{fmt(row['off_runs_per_s'])} -> {fmt(row['on_runs_per_s'])} runs/s; "
                f"IAE max. abs. diff. {row['iae_max_abs_diff']:.2g} rad s)",
            )
        )
    for row in res.get("unroll", []):
        out.append(
            (
                "O13 substep loop not unrolled (plant and scenario compiled in) instead of "
                "unrolled by 5 substeps",
                f"sweep engine, B = {row['batch']}, S = {row['substeps']}",
                f"speed-up {row['speedup']:.2f}x (CPU time {row['cpu_ratio']:.2f}x; "
                f"{fmt(row['unrolled_runs_per_s'])} -> {fmt(row['not_unrolled_runs_per_s'])} "
                f"runs/s; IAE rel. diff. median {row['iae_rel_diff']['median']:.2g})",
            )
        )
    for row in res.get("window", []):
        out.append(
            (
                "O14 the periods as three scans split at the 6-7 s window of iae_6_7 "
                "instead of one",
                f"sweep engine, all metrics, B = {row['batch']}, S = {row['substeps']}",
                f"speed-up {row['speedup']:.2f}x (CPU time {row['cpu_ratio']:.2f}x; "
                f"{fmt(row['one_scan_runs_per_s'])} -> {fmt(row['three_scans_runs_per_s'])} "
                f"runs/s; iae_6_7 max. abs. diff. {row['iae_6_7_max_abs_diff']:.2g} rad s)",
            )
        )
    for row in res.get("check", []):
        d = row["stable_iae_rel_diff"]
        out.append(
            (
                "O15 the divergence test on the outputs (e, u, V, kappa) instead of also every "
                "leaf of the loop state (forward-only runs)",
                f"{row['variant']}, B = {row['batch']}, S = {row['substeps']}",
                f"speed-up {row['speedup']:.2f}x (CPU time {row['cpu_ratio']:.2f}x; "
                f"{fmt(row['state_runs_per_s'])} -> {fmt(row['outputs_runs_per_s'])} runs/s; "
                f"IAE rel. diff. of the stable runs median {d['median']:.2g}, 99 % "
                f"{d['p99']:.2g}, max {d['max']:.2g}; {row['diverged']} runs diverged, "
                f"{row['diverged_flags_differ']} divergence flags differ)",
            )
        )
    f64 = res.get("float64")
    row32 = next(
        (r for r in res.get("forward", []) if r["batch"] == (f64 or {}).get("batch")), None
    )
    if f64 and row32:
        out.append(
            (
                "float32 instead of float64 (simulate_batch)",
                f"B = {f64['batch']}",
                f"speed-up {f64['wall_s'] / row32['simulate_batch']['wall_s']:.2f}x",
            )
        )
    grads = {g["variant"]: g for g in res.get("gradients", [])}
    if NO_O11 in grads and "reverse, checkpointed" in grads:
        g, base = grads.pop("reverse, checkpointed"), grads.pop(NO_O11)
        out.append(
            (
                "O11 reverse mode, checkpointed: a copy of the shared gains per run (their "
                "cotangents summed over the batch after the loop, not every period)",
                f"B = {g['batch']}",
                f"speed-up {base['grad_s'] / g['grad_s']:.2f}x (gradient / forward "
                f"{base['ratio']:.2f}x -> {g['ratio']:.2f}x)",
            )
        )
        grads["reverse, checkpointed"] = g
    if "reverse" in grads:
        base = grads["reverse"]
        for name, g in grads.items():
            if name == "reverse":
                continue
            mem = (
                f", memory {fmt(g['xla_buffers_mib'])} vs {fmt(base['xla_buffers_mib'])} MiB"
                if g["xla_buffers_mib"] and base["xla_buffers_mib"]
                else ""
            )
            out.append(
                (
                    f"gradient: {name} instead of plain reverse mode"
                    + (" (O10)" if name == "reverse, checkpointed" else ""),
                    f"B = {g['batch']}",
                    f"speed-up {base['grad_s'] / g['grad_s']:.2f}x{mem}",
                )
            )
    return out


def targets(res):
    """The page's performance targets evaluated on this run: (target, measured, met). The
    targets are for 15 s runs: a shorter horizon (``--quick``) is marked and counts as not met."""
    out = []
    full = res["duration"] == 15.0
    fw = [r for r in res.get("forward", []) if r.get("sweep engine")]
    if fw:
        best = max(r["sweep engine"]["runs_per_s"] for r in fw)
        out.append(("steady forward, S = 1, all cores: >= 30 000 runs/s", fmt(best), best >= 3e4))
    fw = [r for r in fw if r.get(SCORED)]
    if fw:
        best = max(r[SCORED]["runs_per_s"] for r in fw)
        out.append(
            (
                "the same, only iae and diverged (the metrics the tuner reads; the tuner's own "
                "batches trace their gains and test the state for divergence, so O12 and O15 "
                "are not theirs): >= 30 000 runs/s",
                fmt(best),
                best >= 3e4,
            )
        )
    for r in res.get("substeps", []):
        if r["substeps"] == 50:
            v = r["sweep engine"]["runs_per_s"]
            out.append(("steady forward, S = 50, all cores: >= 3 000 runs/s", fmt(v), v >= 3e3))
    sw = res.get("sweep")
    if sw:
        out.append(
            (
                f"whole-process flexarm sweep of {sw['runs']} runs >= 6x numba "
                f"({sw['numba_threads']} threads), median of {len(sw['sweep_process_s'])}"
                + (" (compile cache warm)" if "sweep_cold_s" in sw else ""),
                f"{sw['ratio']:.2f}x",
                sw["ratio"] >= 6,
            )
        )
    grads = [g for g in res.get("gradients", []) if g["variant"] != NO_O11]
    if grads:
        best = min(grads, key=lambda g: g["ratio"])
        out.append(
            (
                f"gradient of the mean IAE over {best['batch']} runs <= 4x forward (fastest: "
                f"{best['variant']})",
                f"{best['ratio']:.2f}x",
                best["ratio"] <= 4,
            )
        )
        mem = best["xla_buffers_mib"]
        out.append(
            (
                f"its memory <= 1 GiB ({best['variant']})",
                f"{fmt(mem)} MiB",
                bool(mem and mem <= 1024),
            )
        )
    tuner = res.get("tuner_gradients", [])
    if tuner:
        by = {}
        for r in tuner:
            by.setdefault(r["target"], []).append(r)
        # two modes of the same arithmetic can tie: the default counts as fastest within 5 %
        ok = all(
            min(r["wall_s"] for r in rs if r["default"])
            <= (1 + TUNER_MODE_TIE) * min(r["wall_s"] for r in rs)
            for rs in by.values()
        )
        speed = ", ".join(
            f"{t}: " + " / ".join(f"{r['mode']} {fmt(r['wall_s'])} s" for r in rs)
            for t, rs in by.items()
        )
        out.append((TUNER_MODE_TARGET, speed, ok))
    if not full:
        note = f" [{res['duration']:g} s runs, not the 15 s of the target]"
        out = [(name + note, value, False) for name, value, _ in out]
    rc = res.get("recompile")
    if rc:
        ok = rc["simulate_new_entries"] == 1 and rc["batch_new_entries"] == 1
        out.append(("no recompilation when only gains or masses change", json.dumps(rc), ok))
    return out


def plot(res, path):
    """runs/s vs batch size (left) and vs S (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    rows = res.get("forward", [])
    for impl in IMPLS:
        pts = [(r["batch"], r[impl]["runs_per_s"]) for r in rows if r.get(impl)]
        if pts:
            a.loglog(*zip(*pts, strict=True), "o-", label=LABELS[impl])
    a.set_xlabel("batch size B (runs)")
    a.set_ylabel(
        "runs/s (15 s runs)" if res["duration"] == 15.0 else f"runs/s ({res['duration']} s runs)"
    )
    a.set_title("S = 1, float32")
    a.grid(True, which="both", alpha=0.3)
    a.legend(fontsize=7)
    sub = res.get("substeps", [])
    for impl in ("simulate_batch", "sweep engine", SCORED):
        pts = [(r["substeps"], r[impl]["runs_per_s"]) for r in sub if r.get(impl)]
        if pts:
            b.loglog(*zip(*pts, strict=True), "o-", label=LABELS[impl])
    if sub:
        b.set_title(f"B = {sub[0]['batch']}, float32")
    b.set_xlabel("plant substeps S per period")
    b.set_ylabel("runs/s")
    b.grid(True, which="both", alpha=0.3)
    b.legend(fontsize=7)
    fig.suptitle(
        f"{res['machine']['cpu']}, {res['machine']['cores']} cores ({res['date']})", fontsize=8
    )
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _table(rows, head):
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def write_page(res, path, figure):
    """The whole performance page: fixed explanations around this run's tables."""
    m = res["machine"]
    rel_fig = os.path.relpath(figure, os.path.dirname(os.path.abspath(path)))
    sw = res.get("sweep")
    parts = [
        "# Performance",
        "",
        "<!-- written by benchmarks/run.py (make bench): do not edit by hand -->",
        "",
        "How fast the shipped simulator is (`flexarm_jax.simulate_batch`, its `constant_model`",
        "option and the sweep engine behind `flexarm sweep`), against what a user would otherwise",
        "write (a numba `prange` loop, a NumPy loop vectorised over the batch, python-control),",
        "what its gradients cost, and where the time goes. Every number on this page comes from",
        f"one run of `{res['command']}` ({res['total_s']:.0f} s); `make bench` regenerates the",
        "page, its plot and `results/bench.json`. Ratios are from the same run; the machine may be",
        "shared, so compare ratios, not absolute times, between runs (load average below).",
        "",
        "Model: `tracking`, SM-ADRC with the exact sign, paper preset (exact Coulomb friction, no",
        f"voltage limit, Ts = 1 ms), {res['duration']:g} s = {res['n_steps']} control periods per",
        "run, float32, tip-mass ratios geomspace(0.2, 18, B) (all stable). Times are wall-clock",
        "minima over interleaved repeats after compilation (the first call is not timed).",
        "",
        "## Targets",
        "",
        _table(
            [(n, v, "yes" if ok else "**no**") for n, v, ok in targets(res)],
            ("target", "measured", "met"),
        ),
        "",
        "## Machine",
        "",
        f"- date: {res['date']}; CPU: {m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB",
        f"- {m['os']}; " + ", ".join(f"{k} {v}" for k, v in m["versions"].items()),
        f"- JAX devices: {', '.join(m['jax_devices'])}; numba threads: {res['threads']}",
        f"- load average at start / end: {m['load_average_start']} / {res.get('load_end')}",
        "",
        "## Throughput vs batch size (S = 1)",
        "",
        f"![runs/s vs batch size and vs substeps]({rel_fig})",
        "",
        forward_table(res.get("forward", [])),
        "",
        "The IAE differences between the variants are rounding (constant folding, vectorised",
        "remainder loops) amplified by the exact sign and stick-slip friction over the horizon;",
        "`tests/test_simulate.py` checks the constant model against the traced one in float64.",
        "",
        "## Throughput vs plant substeps S",
        "",
        substeps_table(res.get("substeps", [])),
        "",
        "## Whole-process `flexarm sweep` vs numba",
        "",
    ]
    if sw:
        parts += [
            f"`{sw['command']}` (interpreter start, imports, compilation, all chunks, output) on "
            f"{sw['sweep_devices']} device(s)"
            + (
                f", with an empty compile cache (the first sweep: compiles, writes the cache): "
                f"{sw['sweep_cold_s']:.2f} s against {sw['numba_after_cold_s']:.2f} s for the "
                f"numba loop right after it ({sw['ratio_cold']:.2f}x); then with the cache warm "
                "(every later sweep of the same model, batch and flags)"
                if "sweep_cold_s" in sw
                else ""
            )
            + ": "
            + ", ".join(f"{x:.2f}" for x in sw["sweep_process_s"])
            + f" s; the numba loop on the same {sw['runs']} masses, {sw['numba_threads']} "
            "threads, compiled beforehand, each run right after one of the sweeps: "
            + ", ".join(f"{x:.2f}" for x in sw["numba_s"])
            + f" s. Median ratio numba / sweep: **{sw['ratio']:.2f}x**; the sweep's own steady "
            f"rate {fmt(sw['sweep_steady_runs_per_s'])} runs/s."
            + (
                " Start-up alone (interpreter, `import flexarm_jax.cli`, the host flags, JAX's "
                "backend): "
                + ", ".join(f"{x:.2f}" for x in sw["startup_s"])
                + f" s, with ml_dtypes {sw['ml_dtypes']} (capped below 0.7 in pyproject.toml, "
                "whose comment says why)."
                if sw.get("startup_s")
                else ""
            ),
            "",
        ]
    parts += [
        "## Gradients of the mean IAE with respect to every gain",
        "",
        gradient_table(res.get("gradients", [])),
        "",
        "*reverse*: `jax.value_and_grad` through the scan (stores every period's intermediates);",
        "*reverse, checkpointed*: `SimConfig(checkpoint=True)`, `jax.checkpoint` on chunks of 100",
        "periods (stores the carry once per chunk; the backward pass recomputes one chunk at a",
        "time, whose intermediates then stay in cache, O10), and `simulate_batch` gives each run",
        "its own copy of the shared gains, so that the backward pass sums their cotangents over",
        "the batch once after the loop instead of every period (O11; the row *without O11*",
        "calls the batch program for shared gains directly: the ablation); *forward mode*:",
        "`jax.jacfwd` over the gains, one tangent per gain carried alongside the forward pass",
        "(no stored trajectory: memory independent of the horizon). XLA buffers = argument +",
        "output + temporary buffers of the compiled executable. With the exact sign the gradient",
        "values of a 15 s IAE are not useful (chattering dynamics, see the max-abs column); the",
        "tuner uses smoothed laws; the timings are what this table is for.",
        "",
        "### The tuner's gradient model",
        "",
        tuner_gradient_table(res.get("tuner_gradients", [])),
        "",
        "One polish step's batch (the default `[polish]` settings: 16 candidates x 2 smoothing",
        "copies x the 18 coarse runs of the ideal model's margin score, S = 10, exact friction,",
        "tanh sign, float32, every device): per-run gradients over the free gains in forward",
        "mode as the tuner computes them, one `jax.jvp` of the whole batch per free gain with",
        "the tangents laid out gain-major (*forward*, `polish.loss_and_grad_fn`, *default*), and",
        "two other ways written for this comparison: `jax.jacfwd` inside the per-run `vmap`,",
        "tangents (runs, gains) (*forward-per-run*), and checkpointed reverse mode (`vmap` of",
        "`value_and_grad`). The three give the same values to rounding.",
        "",
        "## Where the time goes",
        "",
        profile_table(res.get("profile", [])),
        "",
        "Counted from the HLO of the compiled program: elementwise operations executed per scan",
        "iteration (one control period) and the kernels (fusions) they run in. The engine",
        "carries the step index in the loop state (O1: an index array would push",
        "XLA:CPU's while loop off its fast path). By default XLA:CPU fuses each output of the",
        "loop body into its own kernel and recomputes what the outputs share in each of them",
        "(duplication > 1 above); every `flexarm` command and `make tune` therefore turn on its",
        "multi-output fusion (O9, `flexarm_jax.host`: sibling outputs in one kernel, nothing",
        "duplicated). Without that flag the engine materialises the period update and the",
        "divergence check as two regions itself (O3: always-taken `lax.cond`s). The constant",
        "model (O4) lets XLA fold the loop-invariant arithmetic on the plant's parameters;",
        "`forward_only` (O8)",
        "drops the 13 per-period `where(good, new, old)` kernels that freeze the state after a",
        "divergence (needed only for traces and gradients); sharding (O5) runs one XLA device",
        "per core. When no grid axis sweeps a gain, the sweep compiles the gains in as well",
        "(O12: wc^2, wo^3, 1 / b_hat ... folded once; one program per gain set). The tuner,",
        "whose gains differ from run to run, keeps them traced.",
        "",
        "## Each optimisation's measured effect (this run)",
        "",
        _table(effects(res), ("optimisation", "where", "effect")),
        "",
        "Rows of the ablation (one engine option added per row, same batch):",
        "",
        _table(
            [
                (LABELS.get(r["variant"], r["variant"]), r["batch"], fmt(r["runs_per_s"]))
                for r in res.get("ablation", [])
            ],
            ("variant", "B", "runs/s"),
        ),
        "",
        "How the rows above read, and what this program does not time:",
        "",
        "- The substep loop (O13): each new state feeds both the rest of its substep and the",
        "  next substep, so XLA:CPU does not fuse a substep into one kernel. The sweep engine,",
        "  whose plant and scenario are compiled in, runs the loop not unrolled (the O13 rows);",
        "  the traced batches of `simulate_batch` and the tuner keep 5 substeps per iteration",
        "  (`SimConfig.substep_unroll`; `benchmarks/substeps.py` times the tuner's batch,",
        "  docs/substeps.md).",
        "- The finiteness test (O14, not switched off by this program): the divergence check",
        "  tests the loop state's finiteness as one NaN-propagating sum of x * 0 over its leaves",
        "  (`simulate.all_finite`) instead of an isfinite and an AND per leaf.",
        "- The divergence test on the outputs (O15): a run diverges when |e| exceeds the",
        "  threshold or a sample is not finite. A forward-only run never reads its state after",
        "  a divergence, so by default its test reads only what the metrics read (e, u, V,",
        "  kappa); traces and gradients also test every leaf of the loop state, so that a frozen",
        "  state stays finite (`SimConfig.divergence_check`). The O15 rows measure it on mass",
        "  ratios 0.1-18, whose smallest diverge. XLA may fuse the two versions differently:",
        "  the same runs diverge, but the IAE can differ at float32 rounding, which the exact",
        "  sign law amplifies near the stability edge (the max column of the O15 rows). The",
        "  tuner's searches amplify such rounding into other basins (docs/tuning.md), so the",
        "  tuner's batches keep the state test (`tuning.evaluate.Model`); only the sweeps use",
        "  O15.",
        "- XLA's copy insertion with region analysis (O16,",
        "  `--xla_cpu_copy_insertion_use_region_analysis`, set by `host.use_all_cores` next to",
        "  the fusion) leaves fewer copies of the loop state in the loop body and changes no",
        "  arithmetic (`tests/test_host.py` checks both).",
        "- XLA:CPU's fast math is not used: under it XLA folds x * 0 to 0, so the",
        "  NaN-propagating finiteness tests (O14, O15) would pass an inf or a NaN.",
        "- The sweep's chunk (`sweep.DEFAULT_CHUNK`, 16384 runs over all devices) sits where",
        "  the throughput against batch size above levels off.",
        "",
        "## Agreement of the NumPy and numba loops with JAX (float64)",
        "",
        _table(
            [
                (a["case"], a["batch"], fmt(a["numba_max_dev"]), fmt(a["numpy_max_dev"]))
                for a in res.get("agreement", [])
            ],
            ("case", "B", "numba vs JAX", "NumPy vs JAX"),
        ),
        "",
        "max over runs and metrics of |a - b| / max(|b|, 1). Over 15 s with exact friction and",
        "the exact sign no two implementations agree to 1e-9 (XLA contracts a * b + c into",
        "fused multiply-adds, the loops do not; the switching laws amplify the difference).",
        "",
    ]
    b = res.get("baseline")
    if b:
        parts += [
            "## python-control",
            "",
            f"`input_output_response` of the same discrete closed loop, one run, float64: "
            f"{b['wall_s']:.2f} s vs {b['jax_single_s']:.3g} s for `simulate` "
            f"({b['wall_s'] / b['jax_single_s']:.0f}x); IAE rel. diff. {fmt(b['rel_diff_iae'])}.",
            "",
        ]
    text = "\n".join(parts)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)
