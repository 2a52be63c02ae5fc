"""Markdown tables and figures of tuning results (every number from the result dicts)."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .io import savefig_atomic, write_text_atomic
from .tuning.evaluate import DIVERGED_PENALTY
from .tuning.targets import target_label

METHOD_LABELS = {"gradient": "gradient pipeline", "random": "random search", "cma": "CMA-ES"}
METHOD_COLORS = {"gradient": "#d62728", "random": "#7f7f7f", "cma": "#1f77b4"}


def _cell(j: dict) -> str:
    if j["passed"]:
        return f"{j['worst_iae']:.4g}"
    return f"FAIL ({j['worst_iae']:.3g}; {len(j['diverged']) + len(j['grid_diverged'])} diverged)"


def gains_text(gains: dict, free) -> str:
    return ", ".join(f"{k} = {gains[k]:.4g}" for k in free)


def tune_table(results: dict) -> str:
    """The judged table: per target its score, per substep count, the grid, runs, gains."""
    first = next(iter(results.values()))["judge"]
    subs = list(first["worst_iae_per_substeps"])
    rows = [
        "| target | judged worst IAE (rad s) | "
        + " | ".join(f"S = {s}" for s in subs)
        + f" | grid ({len(first['grid_mass_ratios'])} ratios) | runs | wall (s) | tuned gains |",
        "|---|---|" + "---|" * len(subs) + "---|---|---|---|",
    ]
    for t, r in results.items():
        j = r["judge"]
        per = j["worst_iae_per_substeps"]
        grid = "no divergence" if not j["grid_diverged"] else f"{len(j['grid_diverged'])} diverged"
        rows.append(
            f"| {target_label(t)} | {_cell(j)} | "
            + " | ".join(f"{per.get(s, float('nan')):.4g}" for s in subs)
            + f" | {grid} | {r['runs']} | {r['wall_s']:.0f} | {gains_text(r['gains'], r['free'])} |"
        )
    return "\n".join(rows)


def plot_iae_vs_mass(results: dict, path: str):
    fig, ax = plt.subplots(figsize=(7, 4))
    for t, r in results.items():
        j = r["judge"]
        if not j["grid_iae"]:
            continue
        m, iae = np.asarray(j["grid_mass_ratios"]), np.asarray(j["grid_iae"])
        ax.plot(m, iae, label=target_label(t))
        bad = np.isin(m, j["grid_diverged"])
        ax.plot(m[bad], iae[bad], "kx")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("tip-mass ratio m / m0")
    ax.set_ylabel("IAE, tracking (rad s)")
    ax.set_title("Tuned gains on 64 mass ratios (float64, exact laws, S = 50; x: diverged)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=100)
    plt.close(fig)


def plot_judged_vs_runs(runs_by_method: dict, target: str, ax):
    """Best judged IAE of the incumbent vs runs, one line per (method, seed)."""
    for method, results in runs_by_method.items():
        for i, r in enumerate(results):
            pts = [(c["runs"], c["judged"]) for c in r["curve"]]
            x = np.array([p[0] for p in pts], float)
            y = np.array([p[1] for p in pts], float)
            y = np.where(y >= DIVERGED_PENALTY, np.nan, y)
            ax.plot(
                x,
                y,
                "o-",
                ms=3,
                color=METHOD_COLORS[method],
                alpha=0.8,
                label=METHOD_LABELS[method] if i == 0 else None,
            )
    ax.set_yscale("log")
    ax.set_title(target_label(target), fontsize=9)
    ax.set_xlabel("runs")
    ax.grid(True, which="both", alpha=0.3)


def _ratio(c) -> str:
    if c["diverged"]:
        return "diverges"
    return f"x{c['iae_ratio']:.2f} / x{c['rms_ratio']:.2f}"


def requirements_table(results: dict) -> str:
    """Per target and requirement case: its worst IAE / RMS voltage over the nominal ones
    (the limits: x3 / x2), whether it holds, the gain errors, and whether the set is
    deployable (docs/benchmark.md#deployability-requirements)."""
    checked = {t: r.get("requirements") for t, r in results.items()}
    first = next((q for q in checked.values() if q), None)
    if first is None:
        return ""
    labels = [c["requirement"] for c in first["cases"]]
    head = ["target", "deployable", *labels, "gain errors (diverged / patterns)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t, q in checked.items():
        if q is None:
            lines.append(
                f"| {target_label(t)} | no gain set of the pool is |" + " |" * (len(head) - 2)
            )
            continue
        by = {c["requirement"]: c for c in q["cases"]}
        cells = [
            (_ratio(by[lb]) + ("" if by[lb]["holds"] else " **breaks**")) if lb in by else "-"
            for lb in labels
        ]
        errs = ", ".join(
            f"{100 * g['size']:.3g} %: {g['diverged']} / {g['patterns']}"
            for g in q.get("gain_errors", [])
        )
        dep = "**yes**" if q["deployable"] else "no"
        lines.append(f"| {target_label(t)} | {dep} | " + " | ".join(cells) + f" | {errs or '-'} |")
    return "\n".join(lines)


def price_table(results: dict, ideal: dict) -> str:
    """Per target in both: the ideal model's judged optimum (``--requirements none``) beside
    the deployable one: the price of robustness."""
    rows = [
        "| target | ideal model: judged worst IAE (rad s) | deployable? | deployable gains: "
        "judged worst IAE (rad s) | price (x) |",
        "|---|---|---|---|---|",
    ]
    for t, r in results.items():
        if t not in ideal:
            continue
        i = ideal[t]
        q = i.get("requirements") or {}
        broken = [c["requirement"] for c in q.get("cases", []) if not c["holds"]]
        errs = [g for g in q.get("gain_errors", []) if g["diverged"]]
        why = ", ".join(broken + [f"{100 * g['size']:.3g} % gain errors" for g in errs[:1]])
        verdict = "yes" if q.get("deployable") else f"no ({why or 'fails the judge'})"
        price = r["judge"]["score"] / i["judge"]["score"] if i["judge"]["passed"] else float("nan")
        rows.append(
            f"| {target_label(t)} | {_cell(i['judge'])} | {verdict} | {_cell(r['judge'])} | "
            f"{price:.3g} |"
        )
    return "\n".join(rows) if len(rows) > 2 else ""


def write_tune_report(out_dir: str, results: dict, ideal: dict | None = None) -> list[str]:
    """``report.md`` and its figure; with ``ideal`` ({target: result} of ``--requirements
    none``), the price of robustness beside the tuned gains."""
    plot_iae_vs_mass(results, os.path.join(out_dir, "iae_vs_mass.png"))
    text = [
        "# Tuning report (`make tune`: gradient pipeline, one seed)",
        "",
        "Every score is the judge's (docs/benchmark.md#the-judge): float64, exact sign",
        "(boundary-layer targets: their own tanh law with the tuned eps) and exact friction;",
        "the worse of its substep counts on the benchmark runs; FAIL if any benchmark run",
        "diverges or any tracking run of its mass-ratio grid diverges.",
        "",
        tune_table(results),
        "",
        "![IAE vs mass ratio](iae_vs_mass.png)",
        "",
    ]
    req = requirements_table(results)
    if req:
        text += [
            "## Requirements (docs/benchmark.md#deployability-requirements)",
            "",
            "Each case's worst IAE and worst RMS voltage over the nominal ones (a case holds at",
            "x3 / x2 at most, without a diverged run), in the judge's model; gain errors: every",
            "free gain x (1 +- size), every sign pattern.",
            "",
            req,
            "",
        ]
    price = price_table(results, ideal or {})
    if price:
        text += [
            "## The price of robustness",
            "",
            "The ideal model's optimum (`--requirements none`) beside the deployable gains, and",
            "which requirements the ideal optimum breaks.",
            "",
            price,
            "",
        ]
    write_text_atomic(os.path.join(out_dir, "report.md"), "\n".join(text))
    return ["report.md", "iae_vs_mass.png"]
