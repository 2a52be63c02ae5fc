#!/usr/bin/env python
"""`make tune-pareto`: the price of robustness, each controller tuned at every level of the
requirement ladder (docs/benchmark.md#deployability-requirements).

At level l the requirements are `tuning.config.requirements_at_level(l)` (loop gain
x[1/(1+l), 1+l], loop delay ceil(2 l) samples, stiffness +-10 l %, one sample of voltage
delay and 1 % gain errors for l > 0; l = 0: the ideal model). Each level is one
`flexarm tune` of every target (``results/pareto/level_<l>``, finished results reused), then
the page (``--doc``, default docs/pareto.md) with its figure: the judged nominal worst IAE vs
level, one curve per controller, and per level which controller wins and what binds it.
"""

from __future__ import annotations

import os
import shlex
import sys
import time

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from flexarm_jax.cli_common import CLIError, Parser, add_devices_option
from flexarm_jax.host import use_all_cores
from flexarm_jax.io import savefig_atomic, write_text_atomic
from flexarm_jax.sharding import resolve_mesh
from flexarm_jax.style import controller_color
from flexarm_jax.tune_runner import run_tuning
from flexarm_jax.tuning import ConfigError, load_config
from flexarm_jax.tuning.config import requirements_at_level
from flexarm_jax.tuning.requirements import IAE_RATIO, RMS_RATIO
from flexarm_jax.tuning.targets import split_target, target_label

LEVELS = (0.0, 0.25, 0.5, 1.0, 1.5)


def level_dir(out: str, level: float) -> str:
    return os.path.join(out, f"level_{level:g}")


def run_levels(config_path, levels, out, *, targets=None, mesh=None, log=print) -> dict:
    """{level: {target: result}}: every level tuned (finished results in its folder kept)."""
    results = {}
    for level in levels:
        over = {"requirements": requirements_at_level(level)}
        if targets:
            over["targets"] = list(targets)
        config = load_config(config_path, over)
        log(f"== level {level:g}: {', '.join(config.targets)}")
        results[level] = run_tuning(
            config, level_dir(out, level), resume=True, log=log, mesh=mesh, jobs=len(config.targets)
        )
    return results


def binding(result) -> str:
    """The requirement case closest to its limit (by the larger of its two ratios over their
    limits), as "case (IAE xa / RMS xb)"; "-" without requirement cases."""
    q = result.get("requirements")
    if q is None:
        return "no deployable pick"
    if not q["cases"]:
        return "-"

    def load(c):
        if c["diverged"]:
            return np.inf
        return max(c["iae_ratio"] / IAE_RATIO, c["rms_ratio"] / RMS_RATIO)

    c = max(q["cases"], key=load)
    return f"{c['requirement']} (IAE x{c['iae_ratio']:.2f}, RMS x{c['rms_ratio']:.2f})"


def deployable(result, level) -> bool:
    """Whether a pick counts at its level: passed, and deployable above level 0."""
    ok = level == 0 or (result.get("requirements") or {}).get("deployable")
    return bool(result["judge"]["passed"] and ok)


def score_cell(result, level) -> str:
    j = result["judge"]
    if not j["passed"]:
        return "FAIL"
    return f"{j['score']:.4g}" + ("" if deployable(result, level) else " (not deployable)")


def write_page(results: dict, md_path: str, command: str) -> list[str]:
    levels = sorted(results)
    targets = list(dict.fromkeys(t for r in results.values() for t in r))
    fig_dir = os.path.join(os.path.dirname(md_path) or ".", "figures")
    os.makedirs(fig_dir, exist_ok=True)
    fig_path = os.path.join(fig_dir, "pareto.png")
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for t in targets:  # deployable picks joined; a pick that is not, an open marker
        picks = [lv for lv in levels if t in results[lv] and results[lv][t]["judge"]["passed"]]
        ok = [lv for lv in picks if deployable(results[lv][t], lv)]
        color, style = controller_color(split_target(t)[0]), "--" if split_target(t)[1] else "-"
        ys = [results[lv][t]["judge"]["score"] for lv in ok]
        ax.plot(ok, ys, "o" + style, color=color, label=target_label(t))
        bad = [lv for lv in picks if lv not in ok]
        ys = [results[lv][t]["judge"]["score"] for lv in bad]
        ax.plot(bad, ys, "o", mfc="none", color=color)
    ax.set_yscale("log")
    ax.set_xlabel("requirement level l (1: the default requirements)")
    ax.set_ylabel("judged nominal worst IAE (rad s)")
    ax.set_title("The price of robustness (open marker: the pick is not deployable)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    savefig_atomic(fig, fig_path, dpi=100)
    plt.close(fig)

    head = ["level", *(target_label(t) for t in targets), "lowest"]
    table = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    wins = []
    for lv in levels:
        cells = [score_cell(results[lv][t], lv) if t in results[lv] else "-" for t in targets]
        ok = {t: r["judge"]["score"] for t, r in results[lv].items() if deployable(r, lv)}
        best = min(ok, key=ok.get) if ok else None
        table.append(
            f"| {lv:g} | " + " | ".join(cells) + f" | {target_label(best) if best else '-'} |"
        )
        if best and lv > 0:
            others = ", ".join(
                f"{target_label(t)}: {binding(results[lv][t])}" for t in results[lv] if t != best
            )
            wins.append(
                f"- **Level {lv:g}**: {target_label(best)} ({ok[best]:.4g} rad s), bound by "
                f"{binding(results[lv][best])}; the others' closest cases: {others}."
            )
        elif best:
            wins.append(
                f"- **Level 0** (the ideal model): {target_label(best)} ({ok[best]:.4g} rad s)."
            )
    first = next(iter(results[levels[0]].values()))
    text = [
        "# The price of robustness: tuned IAE vs requirement level",
        "",
        f"Generated by `{command}` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
        f"{jax.device_count()} XLA CPU device(s)); do not edit by hand.",
        "",
        "Each controller tuned by `make tune`'s pipeline ([tuning.md](tuning.md)) at each level",
        "l of the requirement ladder ([benchmark.md](benchmark.md#deployability-requirements)):",
        "loop gain x[1/(1+l), 1+l] and a loop delay of ceil(2 l) samples at u, stiffness",
        "+-10 l %, one sample of computation delay and 1 % gain errors at every l > 0; l = 1 is",
        "the default set, l = 0 the ideal model. Every score is the judge's nominal worst IAE",
        "over the benchmark's six runs; above l = 0 only deployable gain sets count (every case",
        "checked in the judge's model); a pick marked not deployable is the best judged gain",
        "set of a run that found none that is (an open marker in the figure).",
        "",
        "![judged IAE vs level](figures/pareto.png)",
        "",
        "\n".join(table),
        "",
        "## Which controller wins, and what binds it",
        "",
        *wins,
        "",
        "What binds is a requirement case close to its limit (IAE at most x3, RMS voltage at most",
        "x2 the nominal, no divergence). A stiffness error makes the strain-gauge",
        "reconstruction y = thm/n - coup/c leak part of the hub angle into the measured tip angle",
        "([benchmark.md](benchmark.md#realism-options)), and each sample of loop delay makes the",
        "undamped link mode ring more: only slower loops hold both, and the faster the ideal",
        "loop, the higher its price.",
        "",
        "Settings: `flexarm_jax/tuning/default.toml`, overridden by the command's `--config` "
        f"and, per level, `[requirements]`; seed {first['seed']}; runs per target and level: "
        + ", ".join(
            f"{lv:g}: {int(np.median([r['runs'] for r in results[lv].values()]))}" for lv in levels
        )
        + " (median over the targets).",
        "",
    ]
    write_text_atomic(md_path, "\n".join(text))
    return [md_path, fig_path]


def parser():
    p = Parser(prog="pareto.py", description=__doc__.splitlines()[0])
    p.add_argument("--config", default=None, metavar="FILE.toml", help="settings to override")
    p.add_argument("--target", action="append", default=None, help="only these targets")
    p.add_argument(
        "--levels",
        default=",".join(f"{lv:g}" for lv in LEVELS),
        help="requirement levels, comma-separated (default 0,0.25,0.5,1,1.5)",
    )
    p.add_argument("--out", default="results/pareto", help="folder of the result folders")
    p.add_argument("--doc", default="docs/pareto.md", help="the page (markdown)")
    add_devices_option(p, "XLA CPU devices")
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = parser().parse_args(argv)
        levels = [float(x) for x in args.levels.split(",") if x.strip()]
        if not levels or any(not np.isfinite(x) or x < 0 for x in levels):
            raise CLIError(f"--levels must be numbers >= 0; got {args.levels!r}")
    except (CLIError, ValueError) as exc:
        print(f"pareto.py: error: {exc}", file=sys.stderr)
        return 2
    use_all_cores(args.devices)
    t0 = time.perf_counter()
    try:
        results = run_levels(
            args.config, levels, args.out, targets=args.target, mesh=resolve_mesh("auto")
        )
    except ConfigError as exc:
        print(f"pareto.py: error: {exc}", file=sys.stderr)
        return 2
    files = write_page(
        results, args.doc, shlex.join(["python", "optimize/studies/pareto.py", *argv])
    )
    print(f"wrote {', '.join(files)} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
