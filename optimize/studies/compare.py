#!/usr/bin/env python
"""`make tune-compare`: the gradient pipeline vs random search vs CMA-ES at equal runs.

Per target and seed the gradient pipeline (docs/tuning.md) runs first (a boundary-layer
target continues its exact-sign target's result of the same seed); random search and CMA-ES
(`baselines`) then get its run count and end with the same final pick and judge
(docs/benchmark.md#the-judge). Each (method, target, seed) result is a JSON file in ``--out``,
reused on a rerun when it was made with the same settings by the same code and, for a
baseline, given the run count of the gradient result it stands beside; the others are redone.
Then the page (``--doc``: median and range over the seeds, runs, wall time, verdicts) and its
figure (judged score vs runs, in ``figures/`` beside the page) are written from the current
results in ``--out`` of the seeds asked for. The method and how to read the page:
docs/tuning.md#baselines-at-equal-runs-make-tune-compare.

The comparison runs at `make tune`'s settings (flexarm_jax/tuning/default.toml) unless
``--config`` changes them; ``--seed S --seeds N`` runs seeds S .. S + N - 1.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import sys
import time

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from baselines import BASELINES

from flexarm_jax.cli_common import CLIError, Parser, add_devices_option, int_at_least
from flexarm_jax.host import use_all_cores
from flexarm_jax.io import savefig_atomic, write_json_atomic, write_text_atomic
from flexarm_jax.provenance import provenance, sources_hash
from flexarm_jax.sharding import resolve_mesh
from flexarm_jax.tune_report import (
    METHOD_LABELS,
    gains_text,
    plot_judged_vs_runs,
)
from flexarm_jax.tune_runner import in_dependency_order, reusable
from flexarm_jax.tuning import ConfigError, config_from_dict, load_config, tune
from flexarm_jax.tuning.evaluate import DIVERGED_PENALTY
from flexarm_jax.tuning.pipeline import continues_from
from flexarm_jax.tuning.targets import target_label, target_names

STUDIES = os.path.dirname(os.path.abspath(__file__))
METHODS = ("gradient", "random", "cma")
PER_SEED = ("targets", "seed")  # settings a compare result does not depend on
RESULT = re.compile(r"^(gradient|random|cma)_(.+)_seed(\d+)\.json$")
SPREAD_GOAL = 0.10  # the verdict on the gradient pipeline's spread over seeds


def result_path(out_dir: str, method: str, target: str, seed: int) -> str:
    return os.path.join(out_dir, f"{method}_{target}_seed{seed}.json")


def study_sources() -> str:
    """Hash of the baselines' code (the tuner's own is in the result's provenance)."""
    return sources_hash(STUDIES, ["baselines.py"])


def stored(config, path: str, given_runs: int | None = None):
    """(the result in ``path`` if made with ``config``'s settings by this code and, for a
    baseline (``given_runs``: the gradient pipeline's runs), given that many runs, else None;
    why a result there is not reused, or None)."""
    if not os.path.exists(path):
        return None, None
    with open(path) as f:
        r = json.load(f)
    why = reusable(r, config, ignore=PER_SEED)
    if why is None and given_runs is not None:
        if r.get("study_sources") != study_sources():
            why = "made by other baseline code"
        elif r.get("given_runs") != given_runs:
            why = f"given {r.get('given_runs')} runs, the gradient pipeline used {given_runs}"
    return (r, None) if why is None else (None, why)


def run_method(config, target, method, seed, *, total_runs=None, source=None, mesh=None, log=print):
    """One method's result on (target, seed): the gradient pipeline (``source``: for a target
    that continues another, that target's result of this seed, or None) or a baseline given
    ``total_runs``."""
    if method == "gradient":
        return tune(config, target, seed=seed, mesh=mesh, log=log, source=source)
    return BASELINES[method](config, target, seed, total_runs, mesh=mesh, log=log)


def run_compare(config, out_dir: str, seeds, *, mesh=None, log=print) -> dict:
    """Every (target, seed, method) of ``config.targets`` x ``seeds`` not already in
    ``out_dir``; returns the current results there (`load_results`)."""
    os.makedirs(out_dir, exist_ok=True)
    made_by, study = provenance(), study_sources()  # the code as it is now, before any work
    grads: dict = {}
    for target in in_dependency_order(config.targets):
        source = continues_from(target)
        for seed in seeds:
            grad = None
            for method in METHODS:
                path = result_path(out_dir, method, target, seed)
                total = None if grad is None else grad["runs"]
                r, why = stored(config, path, total)
                label = f"== {target} seed {seed}: {METHOD_LABELS[method]}"
                if why is not None:
                    log(f"{label}: {why}; redoing")
                if r is None:
                    log(label)
                    given = None
                    if method == "gradient" and source:
                        given = grads.get((source, seed))
                        if given is None:
                            given = stored(config, result_path(out_dir, method, source, seed))[0]
                    r = run_method(
                        config,
                        target,
                        method,
                        seed,
                        total_runs=total,
                        source=given,
                        mesh=mesh,
                        log=log,
                    )
                    r.update(settings=config.to_dict(), provenance=made_by, given_runs=total)
                    if method != "gradient":
                        r["study_sources"] = study
                    write_json_atomic(path, r)
                if method == "gradient":
                    grad = grads[(target, seed)] = r
    return load_results(config, out_dir, seeds)


def load_results(config, out_dir: str, seeds) -> dict:
    """{target: {method: [result per seed]}} of the current results in ``out_dir`` of
    ``seeds`` (every target found; made with ``config``'s settings by this code, a baseline
    beside the gradient result whose run count it was given)."""
    found = set()
    for name in os.listdir(out_dir) if os.path.isdir(out_dir) else ():
        m = RESULT.match(name)
        if m and int(m.group(3)) in seeds:
            found.add((m.group(2), int(m.group(3))))
    order = {t: i for i, t in enumerate(target_names())}
    out: dict = {}
    for target, seed in sorted(found, key=lambda k: (order.get(k[0], len(order)), k[0], k[1])):
        grad = stored(config, result_path(out_dir, "gradient", target, seed))[0]
        if grad is None:
            continue
        by_method = out.setdefault(target, {m: [] for m in METHODS})
        by_method["gradient"].append(grad)
        for method in METHODS[1:]:
            r = stored(config, result_path(out_dir, method, target, seed), grad["runs"])[0]
            if r is not None:
                by_method[method].append(r)
    return out


# ------------------------------------------------------------------------------ the page
def deployed(r) -> bool:
    """Whether a result counts: its pick passed the judge and, tuned under requirements, is
    deployable (its ``"requirements"`` record says so)."""
    under = config_from_dict({"requirements": r["settings"]["requirements"]}).requirements.any
    return bool(r["judge"]["passed"] and (not under or (r["requirements"] or {}).get("deployable")))


def _scores(rs) -> list[float]:
    """The judged scores, + `DIVERGED_PENALTY` for a pick that passed the judge but is not
    deployable (a failed judge's score has that penalty already)."""
    out = []
    for r in rs:
        score = r["judge"]["score"]
        out.append(score + DIVERGED_PENALTY if r["judge"]["passed"] and not deployed(r) else score)
    return out


def _median(values) -> float:
    return float(np.median(np.asarray(values, float)))


def comparison_table(results: dict) -> str:
    rows = [
        "| target | method | seeds | judged worst IAE: median [min, max] (rad s) | "
        "spread (max/min - 1) | deployable | runs (median) | wall s (median) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for target, by_method in results.items():
        for method in METHODS:
            rs = by_method.get(method, [])
            if not rs:
                continue
            s = _scores(rs)
            lo, hi = min(s), max(s)
            passed = sum(deployed(r) for r in rs)
            spread = f"{hi / lo - 1:.0%}" if passed == len(rs) and lo > 0 else "- (a seed failed)"
            rows.append(
                f"| {target_label(target)} | {METHOD_LABELS[method]} | {len(rs)} | "
                f"{_median(s):.4g} [{lo:.4g}, {hi:.4g}] | {spread} | {passed}/{len(rs)} | "
                f"{int(_median([r['runs'] for r in rs]))} | "
                f"{_median([r['wall_s'] for r in rs]):.0f} |"
            )
    return "\n".join(rows)


def verdict_table(results: dict) -> str:
    """Per target: is the gradient pipeline's median judged score at most each baseline's,
    and is its spread over the seeds (max / min - 1) at most `SPREAD_GOAL`? A failed seed
    counts with its penalised score."""
    rows = [
        f"| target | gradient median <= {METHOD_LABELS['random']} median | "
        f"<= {METHOD_LABELS['cma']} median | gradient spread <= {SPREAD_GOAL:.0%} |",
        "|---|---|---|---|",
    ]

    def yes(ok):
        return "yes" if ok else "**no**"

    for target, by_method in results.items():
        med = {m: _median(_scores(rs)) for m, rs in by_method.items() if rs}
        if "gradient" not in med:
            continue
        g = med["gradient"]
        cells = [
            f"{yes(g <= med[m])} ({g:.4g} vs {med[m]:.4g})" if m in med else "-"
            for m in METHODS[1:]
        ]
        grad = _scores(by_method["gradient"])
        spread = max(grad) / min(grad) - 1 if min(grad) > 0 else float("inf")
        rows.append(
            f"| {target_label(target)} | {cells[0]} | {cells[1]} | "
            f"{yes(spread <= SPREAD_GOAL)} ({spread:.1%}) |"
        )
    return "\n".join(rows)


def gains_table(results: dict) -> str:
    rows = ["| target | seed | judged worst IAE | gains |", "|---|---|---|---|"]
    for target, by_method in results.items():
        for r in sorted(by_method.get("gradient", []), key=lambda r: r["seed"]):
            rows.append(
                f"| {target_label(target)} | {r['seed']} | {r['judge']['score']:.4g}"
                f"{'' if deployed(r) else ' (not deployable)'} | "
                f"{gains_text(r['gains'], r['free'])} |"
            )
    return "\n".join(rows)


def figure_path(md_path: str) -> str:
    """The page's figure: ``figures/<stem>_judged_vs_runs.png`` beside it (``tuning`` for
    ``tuning_results.md``)."""
    stem = os.path.splitext(os.path.basename(md_path))[0]
    name = "tuning" if stem == "tuning_results" else stem
    return os.path.join(os.path.dirname(md_path), "figures", f"{name}_judged_vs_runs.png")


def write_compare_docs(results: dict, md_path: str, command: str, config) -> list[str]:
    """The page and its figure from ``results`` (`load_results`); their paths."""
    if not results:
        raise ValueError("no current results to write a page from")
    fig_path = figure_path(md_path)
    os.makedirs(os.path.dirname(fig_path) or ".", exist_ok=True)
    targets = list(results)
    fig, axes = plt.subplots(1, len(targets), figsize=(3.2 * len(targets), 3.2), squeeze=False)
    for ax, t in zip(axes[0], targets, strict=True):
        plot_judged_vs_runs({m: rs for m, rs in results[t].items() if rs}, t, ax)
    axes[0][0].set_ylabel("judged worst IAE of the incumbent (rad s)")
    axes[0][0].legend(fontsize=7)
    fig.suptitle("Best judged IAE vs runs (failed points omitted)", fontsize=10)
    fig.tight_layout()
    savefig_atomic(fig, fig_path, dpi=100)
    plt.close(fig)
    here = os.path.dirname(md_path) or "."
    docs = os.path.normpath(os.path.join(STUDIES, os.pardir, os.pardir, "docs"))
    judge_doc = os.path.relpath(os.path.join(docs, "benchmark.md"), here)
    tuning_doc = os.path.relpath(os.path.join(docs, "tuning.md"), here)
    counts = {t: {m: len(results[t][m]) for m in METHODS} for t in targets}
    n_max = max(max(c.values()) for c in counts.values())
    partial = [t for t, c in counts.items() if min(c.values()) < n_max]
    status = (
        f"**Incomplete**: targets with fewer finished runs than the others: {', '.join(partial)}."
        if partial
        else "Complete for the targets listed."
    )
    text = [
        "<!-- written by optimize/studies/compare.py (the command below); do not edit by hand -->",
        "# Gradient pipeline vs random search vs CMA-ES at equal runs",
        "",
        f"Command: `{command}`; written {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.",
        f"Each seed: the [gradient pipeline]({tuning_doc}) first, then random search and CMA-ES",
        f"([baselines]({tuning_doc}#baselines-at-equal-runs-make-tune-compare)) with its run",
        f"count; all three end with the same final pick (the {config.judge.pool} best distinct",
        f"gain sets by margin score, judged) and the same [judge]({judge_doc}#the-judge).",
        f"Failed = a judged run diverged or, tuned under requirements, no judged gain set"
        f" is deployable (score shown + {DIVERGED_PENALTY:g}).",
        "",
        status,
        "",
        comparison_table(results),
        "",
        "Verdicts (medians over the seeds; a failed seed counts with its penalised score):",
        "",
        verdict_table(results),
        "",
        f"![judged IAE vs runs]({os.path.relpath(fig_path, here)})",
        "",
        "## Gradient-pipeline gains per seed",
        "",
        gains_table(results),
        "",
    ]
    write_text_atomic(md_path, "\n".join(text))
    return [md_path, fig_path]


# --------------------------------------------------------------------------- command line
def parser():
    p = Parser(prog="compare.py", description=__doc__.split("\n")[0])
    p.add_argument("--config", default=None, metavar="FILE.toml", help="settings to override")
    p.add_argument(
        "--target",
        action="append",
        default=None,
        choices=target_names(),
        help="only this target (repeatable; default: the config's targets)",
    )
    p.add_argument(
        "--seed",
        type=int_at_least("--seed", 0),
        default=None,
        help="the first seed (default: the config's seed)",
    )
    p.add_argument("--seeds", type=int_at_least("--seeds", 1), default=3, help="how many (3)")
    p.add_argument("--out", default="results/tune-compare", help="folder of the result files")
    p.add_argument("--doc", default="docs/tuning_results.md", help="the page (markdown)")
    add_devices_option(p, "XLA CPU devices")
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = parser().parse_args(argv)
    except CLIError as exc:
        print(f"compare.py: error: {exc}", file=sys.stderr)
        return 2
    use_all_cores(args.devices)  # before JAX starts its backend (no import above starts it)
    over = {"targets": list(dict.fromkeys(args.target))} if args.target else {}
    try:
        config = load_config(args.config, over)
    except ConfigError as exc:
        print(f"compare.py: error: {exc}", file=sys.stderr)
        return 2
    first = config.seed if args.seed is None else args.seed
    seeds = tuple(range(first, first + args.seeds))
    t0 = time.perf_counter()

    def log(s):
        print(s, flush=True)

    log(
        f"comparing {', '.join(config.targets)} on seeds {seeds[0]}-{seeds[-1]}, "
        f"{jax.device_count()} XLA device(s); results in {args.out}"
    )
    results = run_compare(config, args.out, seeds, mesh=resolve_mesh("auto"), log=log)
    command = shlex.join(["python", "optimize/studies/compare.py", *argv])
    files = write_compare_docs(results, args.doc, command, config)
    log(f"wrote {', '.join(files)} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
