"""`flexarm reproduce`: run everything, write results.json, the report and the figures."""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence

import jax
import numpy as np

from ..errors import ValidationError
from .claims import DEFAULT_CRITERIA, Criteria
from .figures import make_figures
from .report import analyse, render_report
from .runs import (
    CASES,
    PRESET_NAMES,
    SIGN_LAWS,
    VARIANT_NAMES,
    VARIANTS,
    Variant,
    make_jobs,
    run_all,
)


# ----------------------------------------------------------------------------------- CLI
def _version() -> str:
    try:
        from .. import __version__

        return __version__
    except ImportError:  # pragma: no cover
        return "unknown"


def report_file_name(out_dir: str, report_name: str | None = None) -> str:
    """The report's file name: ``report_name``, else reproduction.md in a folder named docs
    (``make reproduce`` writes docs/reproduction.md), else report.md."""
    if report_name:
        if os.path.basename(report_name) != report_name or not report_name.endswith(".md"):
            raise ValidationError(
                f"--report-name must be a file name ending in .md; got {report_name!r}"
            )
        return report_name
    docs = os.path.basename(os.path.normpath(out_dir)) == "docs"
    return "reproduction.md" if docs else "report.md"


def reproduce(
    out_dir: str,
    presets: Sequence[str] = PRESET_NAMES,
    variants: Sequence[Variant] = VARIANTS,
    duration: float = 15.0,
    eps: float = 0.01,
    report_name: str | None = None,
    criteria: Criteria = DEFAULT_CRITERIA,
    command: str = "flexarm reproduce",
    log=None,
    mesh=None,
) -> dict:
    """Run everything, write results.json, the report and the figures; return a summary.

    ``mesh``: None (one device), "auto" (every visible device), a device count or a `Mesh`
    (`flexarm_jax.sharding.resolve_mesh`); each batch of runs is split over its devices.
    """
    from .. import sharding
    from ..io import write_json_atomic

    mesh = sharding.resolve_mesh(mesh)

    t0 = time.perf_counter()
    if variants[0].name != "baseline":
        raise ValidationError("variants must start with the baseline")
    report_name = report_file_name(out_dir, report_name)
    os.makedirs(out_dir, exist_ok=True)
    figdir = os.path.join(out_dir, "figures")
    runs, traces = run_all(presets, variants, duration, eps, log=log, mesh=mesh)
    analysis = analyse(runs, presets, variants, criteria)
    if log:
        log(f"simulations done in {time.perf_counter() - t0:.1f} s; drawing figures")
    figures = []
    for p in presets:
        figures += make_figures(traces, p, figdir, duration)
    results = {
        "meta": {
            "command": command,
            "version": _version(),
            "jax": jax.__version__,
            "dtype": str(np.dtype(jax.dtypes.canonicalize_dtype(np.float64))),
            "presets": list(presets),
            "sign_laws": list(SIGN_LAWS),
            "duration": duration,
            "eps": eps,
            "cases": [{"scenario": s, "mass_ratio": r} for s, r in CASES],
            "n_runs": len(make_jobs(presets, variants)),
            "devices": sharding.describe(mesh),
            "results_file": "results.json",
            "keys": "runs[preset][scenario][mass_ratio][controller][sign_law]; sign_law 'none' "
            "for controllers without one",
        },
        "criteria": criteria._asdict(),
        "runs": runs["baseline"],
        "table3": analysis["table3"],
        "claims": analysis["claims"],
        "verdicts": analysis["verdicts"],
        "checks": analysis["checks"],
        "variants": {
            v.name: {
                "label": v.label,
                "affects": list(v.affects),
                "gear_ratio": v.gear_ratio,
                "surface": v.surface,
                "wq": v.wq,
                "inner_loop": v.inner_loop,
                "substeps": v.substeps,
                "ts": v.ts,
            }
            for v in variants
        },
        "sensitivity_runs": {k: r for k, r in runs.items() if k != "baseline"},
        "figures": figures,
    }
    results["meta"]["wall_s"] = time.perf_counter() - t0
    report = render_report(results)
    results_path = os.path.join(out_dir, "results.json")
    report_path = os.path.join(out_dir, report_name)
    write_json_atomic(results_path, results, indent=2)
    tmp = f"{report_path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(report)
    os.replace(tmp, report_path)
    return {
        "out": out_dir,
        "report": report_path,
        "results": results_path,
        "figures": [os.path.join(figdir, f["file"]) for f in figures],
        "runs": results["meta"]["n_runs"],
        "devices": results["meta"]["devices"],
        "wall_s": round(time.perf_counter() - t0, 2),
        "verdicts": analysis["verdicts"]["baseline"],
    }


def parse_variants(text: str) -> tuple[Variant, ...]:
    """'all' | 'none' | comma list of variant names -> variants (baseline always first)."""
    text = text.strip()
    if text == "all":
        return VARIANTS
    if text in ("none", "baseline", ""):
        return VARIANTS[:1]
    names = [x.strip() for x in text.split(",") if x.strip()]
    unknown = [n for n in names if n not in VARIANT_NAMES]
    if unknown:
        raise ValidationError(
            f"--variants: unknown variant {unknown[0]!r}; allowed: all, none or a comma list of "
            + ", ".join(VARIANT_NAMES[1:])
        )
    return VARIANTS[:1] + tuple(v for v in VARIANTS[1:] if v.name in names)


MIN_DURATION = 0.1


def cmd_reproduce(args):
    # one XLA CPU device per core (--devices N: N of them), set before JAX's backend starts;
    # no effect if it already has (e.g. a second call in one process)
    from ..host import use_all_cores

    use_all_cores(args.devices)
    if args.duration < MIN_DURATION:
        raise ValidationError(f"--duration must be >= {MIN_DURATION:g} s; got {args.duration!r}")
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    presets = PRESET_NAMES if args.preset == "both" else (args.preset,)
    variants = parse_variants(args.variants)
    command = (
        "flexarm reproduce " + " ".join(sys.argv[2:])
        if sys.argv[1:2] == ["reproduce"]
        else "flexarm reproduce"
    )

    def log(msg):
        print(f"[reproduce] {msg}", file=sys.stderr, flush=True)

    summary = reproduce(
        args.out,
        presets=presets,
        variants=variants,
        duration=args.duration,
        eps=args.eps,
        report_name=args.report_name,
        command=command.strip(),
        log=log,
        mesh=args.devices if args.devices else "auto",
    )
    log(
        f"wrote {summary['report']}, {summary['results']} and {len(summary['figures'])} figures "
        f"in {summary['wall_s']:.1f} s"
    )
    print(json.dumps(summary))


def register(sub):
    from ..cli_common import add_devices_option, positive_float

    p = sub.add_parser(
        "reproduce",
        help="rerun the article's simulations; write figures, Table 3 and a verdict per claim",
    )
    p.add_argument("--out", default="results/reproduce", help="output folder")
    p.add_argument("--preset", choices=("paper", "realistic", "both"), default="both")
    p.add_argument(
        "--duration",
        type=positive_float("--duration"),
        default=15.0,
        help="horizon, s (the article's: 15)",
    )
    p.add_argument(
        "--variants",
        default="all",
        help="sensitivity variants: all, none, or a comma list of " + ", ".join(VARIANT_NAMES[1:]),
    )
    p.add_argument(
        "--eps", type=positive_float("--eps"), default=0.01, help="tanh width of the smooth sign"
    )
    p.add_argument(
        "--report-name",
        default=None,
        help="report file name (default: reproduction.md when --out is a folder named docs, "
        "else report.md)",
    )
    p.add_argument("--float32", action="store_true", help="simulate in float32 (default float64)")
    add_devices_option(p, "XLA devices to split the runs over")
    p.set_defaults(func=cmd_reproduce)
