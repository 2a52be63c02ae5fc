"""report.md and figures of a tuning run (from the per-controller result dicts)."""

from __future__ import annotations

import math
import os

import numpy as np

from ..plotting import CONTROLLER_COLORS, CONTROLLER_LABELS
from .run import status_text, verify_settings
from .verify import worst_case_traces

FIGURES = ("convergence.png", "iae_vs_mass.png", "worst_case.png")


def _label(name):
    return CONTROLLER_LABELS.get(name, name)


def _atomic_savefig(fig, path):
    base, ext = os.path.splitext(path)
    tmp = f"{base}.tmp{os.getpid()}{ext}"
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


def _accepted_curve(history):
    """Best smoothed objective of the starts' accepted points, per step (NaN if none)."""
    return np.asarray(history["step"]) + 1, _finite(history.get("accepted", []))


def plot_convergence(results: dict, path: str):
    import matplotlib.pyplot as plt

    names = list(results)
    fig, axes = plt.subplots(2, len(names), figsize=(4.2 * len(names), 6.6), squeeze=False)
    for j, name in enumerate(names):
        r = results[name]
        h = r["history"]
        color = CONTROLLER_COLORS.get(name, "k")
        ax = axes[0, j]
        steps, smooth = _accepted_curve(h)
        ax.plot(steps, smooth, color=color, lw=1.2, label="smoothed objective (best start)")
        ev_steps = np.maximum(np.asarray(h["eval_step"], dtype=float), 0)
        ax.step(
            ev_steps,
            _finite(h["best"]),
            where="post",
            color="k",
            lw=1.2,
            label="best exact objective",
        )
        _log_scale(ax)
        ax.set_xlabel("gradient step")
        ax.set_ylabel("objective (rad s)")
        ax.set_title(f"{_label(name)}: gradient search")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        ax = axes[1, j]
        ax.step(
            h["eval_runs"],
            _finite(h["best"]),
            where="post",
            color=color,
            lw=1.5,
            label="gradient (best exact)",
        )
        if r.get("baseline"):
            b = r["baseline"]["history"]
            ax.step(
                b["runs"],
                _finite(b["best"]),
                where="post",
                color="0.4",
                lw=1.5,
                ls="--",
                label="CMA-ES (best exact)",
            )
        _log_scale(ax)
        ax.set_xlabel("simulated closed-loop runs")
        ax.set_ylabel("best exact objective (rad s)")
        ax.set_title(f"{_label(name)}: gradient vs gradient-free")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)


def _log_scale(ax):
    """Log y-axis when every plotted value is positive (short runs can have IAE 0)."""
    ys = np.concatenate(
        [np.asarray(line.get_ydata(), dtype=float) for line in ax.get_lines()] or [np.array([])]
    )
    ys = ys[np.isfinite(ys)]
    if ys.size and np.all(ys > 0):
        ax.set_yscale("log")


def _finite(values):
    return np.array([np.nan if v is None or not math.isfinite(v) else v for v in values])


def plot_iae_vs_mass(results: dict, path: str):
    import matplotlib.pyplot as plt

    names = list(results)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.8), squeeze=False)
    styles = {
        "paper": ("paper gains", ":", 0.55),
        "tuned": ("tuned (gradient)", "-", 1.0),
        "baseline": ("CMA-ES", "--", 0.8),
    }
    for j, name in enumerate(names):
        ax = axes[0, j]
        color = CONTROLLER_COLORS.get(name, "k")
        for key, (lab, ls, alpha) in styles.items():
            v = results[name]["verification"].get(key)
            if v is None:
                continue
            m = np.asarray(v["grid"]["mass_ratios"])
            iae = np.asarray(v["grid"]["iae"])
            div = np.asarray(v["grid"]["diverged"], dtype=bool)
            c = color if key != "baseline" else "0.35"
            stable_iae = np.where(div, np.nan, iae)
            ax.plot(m, stable_iae, ls=ls, color=c, alpha=alpha, lw=1.5, label=lab)
            if div.any():
                ax.plot(
                    m[div],
                    iae[div],
                    "x",
                    color=c,
                    alpha=alpha,
                    ms=5,
                    label=f"{lab}: diverged ({div.sum()})",
                )
        ax.set_xscale("log")
        _log_scale(ax)
        ax.set_xlabel("tip mass ratio m / m0")
        ax.set_ylabel("exact IAE, tracking (rad s)")
        ax.set_title(f"{_label(name)}: exact IAE vs mass")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)


def plot_worst_case(results: dict, config, path: str):
    import matplotlib.pyplot as plt

    from .run import build_problem

    names = list(results)
    fig, axes = plt.subplots(len(names), 2, figsize=(11, 2.6 * len(names)), squeeze=False)
    for i, name in enumerate(names):
        r = results[name]
        v = r["verification"]["tuned"]
        entry = dict(zip(v["labels"], _entries(config, name), strict=True))[v["worst_entry"]]
        vs = verify_settings(config, build_problem(config, name))
        traces = worst_case_traces(
            name, {"paper": r["paper_gains"], "tuned": r["gains"]}, entry, vs
        )
        color = CONTROLLER_COLORS.get(name, "k")
        ax_a, ax_v = axes[i]
        ref = traces["tuned"]
        ax_a.plot(ref["t"], ref["ref"], color="k", lw=0.8, label="reference")
        for key, ls, alpha in (("paper", ":", 0.7), ("tuned", "-", 1.0)):
            tr = traces[key]
            ok = tr["valid"].astype(bool)
            ax_a.plot(
                tr["t"][ok],
                tr["theta_t"][ok],
                color=color,
                ls=ls,
                alpha=alpha,
                label=f"{key} gains",
            )
            ax_v.plot(
                tr["t"][ok],
                tr["voltage"][ok],
                color=color,
                ls=ls,
                alpha=alpha,
                lw=0.7,
                label=f"{key} gains",
            )
            if not ok.all():
                t_div = tr["t"][~ok][0]
                ax_a.axvline(t_div, color=color, ls=ls, alpha=0.5)
                ax_v.axvline(t_div, color=color, ls=ls, alpha=0.5, label=f"{key}: diverged")
        span = max(np.max(np.abs(ref["ref"])), np.max(np.abs(ref["theta_t"][ref["valid"]])))
        ax_a.set_ylim(-0.6 * span - 0.05, 1.6 * span + 0.05)
        ax_a.set_ylabel("tip angle (rad)")
        ax_a.set_title(f"{_label(name)}: {v['worst_entry']} (tuned worst case)")
        ax_v.set_ylabel("motor voltage (V)")
        ax_v.set_title(f"{_label(name)}: voltage, limit ±{vs.vmax:g} V")
        for ax in (ax_a, ax_v):
            ax.set_xlabel("time (s)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    _atomic_savefig(fig, path)
    plt.close(fig)


def _entries(config, name):
    from .run import build_problem

    return list(build_problem(config, name).entries)


def _gain_table(results):
    lines = [
        "| controller | gain | paper | tuned (gradient) | CMA-ES | free |",
        "|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        cma = (r.get("baseline") or {}).get("gains", {})
        for g, paper in r["paper_gains"].items():
            c = f"{cma[g]:.4g}" if g in cma else "-"
            lines.append(
                f"| {_label(name)} | {g} | {paper:.4g} | {r['gains'][g]:.4g} | {c} | "
                f"{'yes' if g in r['free'] else 'frozen'} |"
            )
    return lines


def _scenario_table(results):
    lines = [
        "| controller | scenario | paper exact IAE | tuned smooth IAE | tuned exact IAE | "
        "gap (smooth - exact) | tuned max abs V | tuned time at limit (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        p, t = r["verification"]["paper"], r["verification"]["tuned"]
        for k, lab in enumerate(t["labels"]):
            pe, ts, te = p["exact"][k], t["smooth"][k], t["exact"][k]

            def cell(m):
                return f"{m['iae']:.4g}" + (" (diverged)" if m["diverged"] else "")

            lines.append(
                f"| {_label(name)} | {lab} | {cell(pe)} | {cell(ts)} | {cell(te)} | "
                f"{t['gap_iae'][k]:+.3g} | {te['max_abs_voltage']:.3g} | "
                f"{te['time_saturated']:.3g} |"
            )
    return lines


def _origin(r):
    """Where the gradient result was found: in the screening or at which gradient step."""
    pick = r["search"].get("final_pick")
    if not pick:
        return "origin unknown"
    tag = pick["found_at"][pick["picked"]]
    if tag == -1:
        return "the gradient result is a screening candidate (no gradient step improved it)"
    return f"the gradient result was found at step {tag}"


def _flips(pick):
    """How many pool candidates looked fine in the search model but failed in float64."""
    if not pick:
        return ""
    pairs = list(zip(pick["search_objective"], pick["float64_objective"], strict=True))
    bad = [a for a, b in pairs if b > 10 * a + 1.0]
    if not bad:
        return ""
    return (
        f"{len(bad)} of its {len(pairs)} best gain sets (search objective "
        f"{min(bad):.3g}-{max(bad):.3g}) diverge when re-scored in float64 with 10 substeps"
    )


def report_markdown(results: dict, config) -> str:
    s = config.search
    b = config.benchmark
    o = config.objective
    entries = ", ".join(e.label for e in _entries(config, next(iter(results))))
    agg = o.aggregation + (f" (T = {o.temperature:g} rad s)" if o.aggregation == "softmax" else "")
    agg += f" (alpha = {o.cvar_alpha:g})" if o.aggregation == "cvar" else ""
    lines = [
        "# Robust gain tuning: report",
        "",
        f"Benchmark: {entries}; {b.duration:g} s each; voltage limit {b.vmax:g} V.",
        f"Objective per gain set: {agg} over the runs of the per-run loss iae_bounded "
        f"(B = {o.error_bound:g} rad)"
        + "".join(
            f" + {w:g} x {n}"
            for n, w in (
                ("rms_voltage", o.rms_voltage),
                ("time_saturated", o.time_saturated),
                ("tv_u", o.tv_u),
            )
            if w
        )
        + ".",
        f"Gradient search: {s.screen} screened candidates, {s.starts} starts x {s.steps} Adam "
        f"steps (lr {s.learning_rate:g} -> {s.final_learning_rate:g}, clip {s.clip_norm:g}), "
        f"SM-ADRC sign '{s.sign}' with eps {s.eps_start:g} -> {s.eps_end:g}, friction "
        f"'{s.friction}' while searching; seed {config.seed}.",
        f"Baseline: CMA-ES (pycma), popsize {config.baseline.popsize}, sigma0 "
        f"{config.baseline.sigma0:g} (log-gain units), on the exact-model objective, same "
        "number of simulated runs."
        if config.baseline.enabled
        else "Baseline: disabled.",
        f"Verification: float64, exact sign and friction, {config.verify.substeps} substeps, on "
        f"the benchmark and {config.verify.grid_points} tracking mass ratios in "
        f"[{config.verify.grid_min:g}, {config.verify.grid_max:g}].",
        "",
        "## Score: exact worst-case IAE on the benchmark (rad s)",
        "",
        "A diverged exact run is a failure (its IAE up to the divergence is shown).",
        "",
        "| controller | paper gains | tuned (gradient) | runs (gradient) | CMA-ES | runs (CMA-ES) "
        "| grid worst IAE tuned (failures) | wall s gradient / CMA-ES |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        ver = r["verification"]
        base = r.get("baseline")
        cma = status_text(ver["baseline"]) if "baseline" in ver else "-"
        runs_cma = str(base["runs"]) if base else "-"
        wall = (
            f"{r['search']['wall_s']:.0f} / {base['wall_s']:.0f}"
            if base
            else f"{r['search']['wall_s']:.0f} / -"
        )
        lines.append(
            f"| {_label(name)} | {status_text(ver['paper'])} | {status_text(ver['tuned'])} | "
            f"{r['search']['runs']} | {cma} | {runs_cma} | {ver['tuned']['grid_worst_iae']:.4g} "
            f"({ver['tuned']['grid_failures']}) | {wall} |"
        )
    lines += ["", "## Gradient vs gradient-free at equal simulations", ""]
    for name, r in results.items():
        ver = r["verification"]
        if "baseline" not in ver:
            continue
        g, c = ver["tuned"], ver["baseline"]
        if g["failed"] and not c["failed"]:
            verdict = "CMA-ES wins (the gradient result fails)"
        elif c["failed"] and not g["failed"]:
            verdict = "gradient wins (the CMA-ES result fails)"
        elif g["worst_iae"] < c["worst_iae"]:
            verdict = f"gradient wins ({c['worst_iae'] / g['worst_iae']:.2f}x lower)"
        else:
            verdict = f"CMA-ES wins ({g['worst_iae'] / c['worst_iae']:.2f}x lower)"
        notes = [
            n
            for n in (
                _flips(r["search"].get("final_pick"))
                and "gradient: " + _flips(r["search"]["final_pick"]),
                _flips(r["baseline"].get("final_pick"))
                and "CMA-ES: " + _flips(r["baseline"]["final_pick"]),
            )
            if n
        ]
        if notes:
            verdict += " (" + "; ".join(notes) + ")"
        lines.append(
            f"- {_label(name)}: {verdict}; {_origin(r)}; exact objective gradient "
            f"{g['exact_objective']:.4g} vs CMA-ES {c['exact_objective']:.4g} rad s."
        )
    lines += ["", "## Gains", "", *_gain_table(results)]
    lines += ["", "## Per scenario: smooth (search model) vs exact (tuned gains)", ""]
    lines += _scenario_table(results)
    lines += [
        "",
        "## Figures",
        "",
        "- `convergence.png`: objective vs step, and best exact objective vs simulated runs "
        "(gradient vs CMA-ES).",
        "- `iae_vs_mass.png`: exact IAE vs tip-mass ratio for paper, tuned and CMA-ES gains.",
        "- `worst_case.png`: trajectories and voltage at the tuned worst-case scenario.",
        "",
    ]
    return "\n".join(lines)


def write_report(out_dir: str, results: dict, config) -> list[str]:
    """Write report.md and the figures; returns the file names."""
    from .run import _atomic_write_bytes

    plot_convergence(results, os.path.join(out_dir, FIGURES[0]))
    plot_iae_vs_mass(results, os.path.join(out_dir, FIGURES[1]))
    plot_worst_case(results, config, os.path.join(out_dir, FIGURES[2]))
    _atomic_write_bytes(
        os.path.join(out_dir, "report.md"), report_markdown(results, config).encode()
    )
    return ["report.md", *FIGURES]
