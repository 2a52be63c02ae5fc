"""`make tune-compare`: the gradient pipeline vs random search vs CMA-ES, at equal runs.

For each target and seed the gradient pipeline runs first; random search and CMA-ES then get
exactly its number of runs (to within one gain set's runs) and the same final pick and judge.
Each (method, target, seed) result is written as JSON when done (a rerun skips finished ones
made with the same settings by the same code, and the baselines given the pipeline's current
run count; it redoes the others),
then ``docs/tuning_results.md`` (tables: median and range over seeds, runs, wall time) and
``docs/figures/tuning_*.png`` are written from all the results found.
"""

from __future__ import annotations

import json
import os
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ..io import savefig_atomic, write_json_atomic, write_text_atomic
from .pipeline import METHODS, continues_from, in_dependency_order, run_method
from .provenance import provenance
from .report import METHOD_LABELS, plot_judged_vs_runs, sensitivity_markdown
from .run import result_name, reusable
from .targets import target_label

# a compare result depends on the settings but the seed list, and on its own seed only
_PER_SEED = ("targets", "seed")


def run_compare(config, out_dir: str, seeds=(0, 1, 2), *, mesh=None, log=print) -> dict:
    os.makedirs(out_dir, exist_ok=True)
    made_by = provenance()  # the code as it is now, before any work
    for target in in_dependency_order(config, config.targets):
        source = continues_from(config, target)
        for seed in seeds:
            grad = None
            for method in METHODS:
                path = os.path.join(out_dir, result_name(target, method, seed))
                total = None if grad is None else grad["runs"]
                r, why = _stored(config, path, total)
                if why is not None:
                    log(f"== {target} seed {seed}: {METHOD_LABELS[method]}: {why}; redoing")
                if r is None:
                    log(f"== {target} seed {seed}: {METHOD_LABELS[method]}")
                    exact = None
                    if method == "gradient" and source:
                        exact = _stored(
                            config, os.path.join(out_dir, result_name(source, method, seed))
                        )[0]
                    r = run_method(
                        config,
                        target,
                        method,
                        seed=seed,
                        mesh=mesh,
                        log=log,
                        total_runs=total,
                        exact=exact,
                    )
                    r.update(settings=config.to_dict(), provenance=made_by, given_runs=total)
                    write_json_atomic(path, r)
                if method == "gradient":
                    grad = r
    return load_results(out_dir, seeds, config)


def _stored(config, path, given_runs=None):
    """(the result in ``path`` if it was made with these settings by this code and, for a
    baseline (``given_runs``: the gradient pipeline's runs), given that many runs, else None;
    why a result there is not reused, or None)."""
    if not os.path.exists(path):
        return None, None
    with open(path) as f:
        r = json.load(f)
    why = reusable(r, config, ignore=_PER_SEED)
    # a baseline gets the pipeline's runs: it is stale if that count changed
    if why is None and given_runs is not None and r.get("given_runs") != given_runs:
        why = f"given {r.get('given_runs')} runs, the gradient pipeline used {given_runs}"
    return (r, None) if why is None else (None, why)


def load_results(out_dir: str, seeds=None, config=None) -> dict:
    """{target: {method: [result per seed]}} of every finished result file (of ``seeds``
    only, if given; with ``config``, only those made with its settings by this code)."""
    out: dict = {}
    for name in sorted(os.listdir(out_dir)):
        if name.endswith(".json") and "_seed" in name:
            with open(os.path.join(out_dir, name)) as f:
                r = json.load(f)
            if seeds is not None and r["seed"] not in seeds:
                continue
            if config is not None and reusable(r, config, ignore=_PER_SEED) is not None:
                continue
            out.setdefault(r["target"], {}).setdefault(r["method"], []).append(r)
    return out


def _stats(values):
    v = np.asarray(values, float)
    return float(np.median(v)), float(v.min()), float(v.max())


def comparison_table(results: dict) -> str:
    rows = [
        "| target | method | seeds | judged worst IAE: median [min, max] (rad s) | "
        "spread (max/min - 1) | passed | runs (median) | wall s (median) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for target, by_method in results.items():
        for method in METHODS:
            rs = by_method.get(method, [])
            if not rs:
                continue
            scores = [r["judge"]["score"] for r in rs]
            med, lo, hi = _stats(scores)
            passed = sum(r["judge"]["passed"] for r in rs)
            spread = f"{hi / lo - 1:.0%}" if passed == len(rs) and lo > 0 else "- (a seed failed)"
            rows.append(
                f"| {target_label(target)} | {METHOD_LABELS[method]} | {len(rs)} | "
                f"{med:.4g} [{lo:.4g}, {hi:.4g}] | {spread} | {passed}/{len(rs)} | "
                f"{int(np.median([r['runs'] for r in rs]))} | "
                f"{np.median([r['wall_s'] for r in rs]):.0f} |"
            )
    return "\n".join(rows)


def verdict_table(results: dict) -> str:
    """Per target: is the gradient pipeline's median at most each baseline's, and is its
    spread over seeds at most 10 %? (Failed seeds count with their penalised score.)"""
    rows = [
        "| target | gradient median <= random search median | <= CMA-ES median | "
        "gradient spread <= 10 % |",
        "|---|---|---|---|",
    ]

    def yes(ok):
        return "yes" if ok else "**no**"

    for target, by_method in results.items():
        med = {
            m: float(np.median([r["judge"]["score"] for r in rs]))
            for m, rs in by_method.items()
            if rs
        }
        if "gradient" not in med:
            continue
        grad = [r["judge"]["score"] for r in by_method["gradient"]]
        cells = [
            yes(med["gradient"] <= med[m]) + f" ({med['gradient']:.4g} vs {med[m]:.4g})"
            if m in med
            else "-"
            for m in ("random", "cma")
        ]
        spread = max(grad) / min(grad) - 1 if min(grad) > 0 else np.inf
        rows.append(
            f"| {target_label(target)} | {cells[0]} | {cells[1]} | "
            f"{yes(spread <= 0.10)} ({spread:.1%}) |"
        )
    return "\n".join(rows)


def gains_table(results: dict) -> str:
    rows = ["| target | seed | judged worst IAE | gains |", "|---|---|---|---|"]
    for target, by_method in results.items():
        for r in sorted(by_method.get("gradient", []), key=lambda r: r["seed"]):
            g = ", ".join(f"{k} = {r['gains'][k]:.4g}" for k in r["free"])
            rows.append(
                f"| {target_label(target)} | {r['seed']} | {r['judge']['score']:.4g} | {g} |"
            )
    return "\n".join(rows)


def sensitivity_compare_table(results: dict) -> str:
    """Per target and method: the picked gains' sensitivity to gain errors, per seed."""
    rows = [
        ([target_label(t), METHOD_LABELS[m], str(r["seed"]), f"{r['judge']['score']:.4g}"], r)
        for t, by_method in results.items()
        for m in METHODS
        for r in sorted(by_method.get(m, []), key=lambda r: r["seed"])
    ]
    return sensitivity_markdown(["target", "method", "seed", "judged worst IAE"], rows)


def write_compare_docs(results: dict, md_path: str, fig_dir: str, command: str) -> list[str]:
    os.makedirs(fig_dir, exist_ok=True)
    targets = list(results)
    fig, axes = plt.subplots(1, len(targets), figsize=(3.2 * len(targets), 3.2), squeeze=False)
    for ax, t in zip(axes[0], targets, strict=True):
        plot_judged_vs_runs(results[t], t, ax)
    axes[0][0].set_ylabel("judged worst IAE of the incumbent (rad s)")
    axes[0][0].legend(fontsize=7)
    fig.suptitle("Best judged IAE vs runs (SPEC 10 judge; failed points omitted)", fontsize=10)
    fig.tight_layout()
    stem = os.path.splitext(os.path.basename(md_path))[0]  # one figure per page
    name = "tuning" if stem == "tuning_results" else stem
    fig_path = os.path.join(fig_dir, f"{name}_judged_vs_runs.png")
    savefig_atomic(fig, fig_path, dpi=100)
    plt.close(fig)
    rel = os.path.relpath(fig_path, os.path.dirname(md_path))
    counts = {t: {m: len(results[t].get(m, [])) for m in METHODS} for t in targets}
    n_max = max(max(c.values()) for c in counts.values())
    partial = [t for t, c in counts.items() if min(c.values()) < n_max]
    status = (
        f"**Incomplete**: targets with fewer finished runs than the others: {', '.join(partial)}."
        if partial
        else "Complete for the targets listed."
    )
    text = [
        "<!-- written by `tune_gains.py --compare` (the command below); do not edit by hand -->",
        "# Gradient pipeline vs random search vs CMA-ES (equal runs, SPEC 10 judge)",
        "",
        f"Command: `{command}`; written {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
        "Each seed: the gradient pipeline first, then random search and CMA-ES with its run",
        "count; all three end with the same final pick (the 8 best distinct gain sets by margin",
        "score, judged) and the same judge. Failed = a judged run diverged (score shown + 100).",
        "",
        status,
        "",
        comparison_table(results),
        "",
        "Against the targets of the tuning issue (median of the seeds):",
        "",
        verdict_table(results),
        "",
        f"![judged IAE vs runs]({rel})",
        "",
        "## Gradient-pipeline gains per seed",
        "",
        gains_table(results),
        "",
    ]
    sens = sensitivity_compare_table(results)
    if sens:
        text += [
            "## How the picked gains fare when they are slightly off",
            "",
            "Every picked gain set again under the judge (benchmark runs, no grid; after the",
            "pick, outside the budget), with every free log-gain off by N(0, size^2), the",
            "same draws for every method of a seed: the fraction of the perturbed copies with",
            "a diverged run, and the median judged worst IAE of the others.",
            "",
            sens,
            "",
        ]
    write_text_atomic(md_path, "\n".join(text))
    return [md_path, fig_path]
