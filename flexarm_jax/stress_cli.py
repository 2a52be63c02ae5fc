"""`flexarm stress`: the command line of the stress test (computation in `stress.py`, its
tables, figure and page in `stress_report.py`)."""

from __future__ import annotations

import json
import os
import sys

from .cli_common import SEED_HELP, add_devices_option, int_at_least, parse_number, positive_float
from .errors import ValidationError
from .io import write_json_atomic


def cmd_stress(args):
    from .host import use_all_cores

    use_all_cores(args.devices)
    from . import stress

    if not args.out.endswith(".json"):
        raise ValidationError(f"--out must end in .json; got {args.out!r}")
    if args.plot and not args.plot.endswith(".png"):
        raise ValidationError(f"--plot must end in .png; got {args.plot!r}")
    tuned_dir = None if args.tuned is None else [d for d in args.tuned.split(",") if d]
    if tuned_dir is None and os.path.isdir(stress.DEFAULT_TUNED_DIR):
        tuned_dir = [stress.DEFAULT_TUNED_DIR]
    gain_sets = stress.load_gain_sets(args.controllers.split(","), tuned_dir)
    if args.derivative_filter is not None:
        gain_sets = stress.with_derivative_filter(gain_sets, args.derivative_filter)
    substeps = stress.parse_substeps(args.substeps)
    effects = [e.strip() for e in args.effects.split(",") if e.strip()]
    seeds = list(range(args.seed, args.seed + args.seeds))
    log = (lambda msg: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))
    result = stress.run_stress(
        gain_sets,
        effects=effects,
        seeds=seeds,
        substeps=substeps,
        duration=args.duration,
        float64=not args.float32,
        log=log,
        tuned_dir=tuned_dir,
    )
    from . import stress_report

    for path in (args.out, args.plot, args.doc):
        if path:
            os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_json_atomic(args.out, result, indent=2)
    plot = args.plot or os.path.splitext(args.out)[0] + ".png"
    stress_report.plot_stress(result, plot)
    table = stress.stress_table(result)
    print(table)
    print()
    print(stress.survival_text(result))
    if args.doc:
        stress_report.write_doc(
            result,
            args.doc,
            plot,
            command=" ".join(["flexarm", *getattr(args, "argv", sys.argv[1:])]),
        )
    print(json.dumps({"out": args.out, "plot": plot, "doc": args.doc, "wall_s": result["wall_s"]}))


def register(sub):
    from .controllers import CONTROLLERS
    from .stress import (
        DEFAULT_TUNED_DIR,
        MODAL_BEAM_MASSES,
        MODAL_MODES,
        STRESS_CONTROLLERS,
        STRESS_EFFECTS,
    )

    p = sub.add_parser(
        "stress",
        help="worst-case benchmark IAE of paper and tuned gains under each realism effect and "
        "on the modal link",
        description="For the paper gains and the tuned gains (--tuned DIR, default "
        f"{DEFAULT_TUNED_DIR} when present) of each controller: the worst IAE over the robust "
        "benchmark (tracking at 5 mass ratios + varying-mass, 10 V, exact laws, float64; the "
        "worse of S = 50 and S = 100) under each realism effect alone at its stress "
        "levels, under the combined realistic rig and on the modal link (beam masses "
        f"{', '.join(f'{b:g}' for b in MODAL_BEAM_MASSES)} kg, {MODAL_MODES} modes, no "
        "damping). Prints a table, writes JSON and a figure.",
    )
    p.add_argument("--out", required=True, metavar="FILE.json")
    p.add_argument(
        "--tuned",
        default=None,
        metavar="DIR[,DIR...]",
        help="folders of tuned_<controller>.json files (several: e.g. nominal- and "
        "realism-tuned; the first is labelled 'tuned', the others 'tuned (<folder>)')",
    )
    p.add_argument(
        "--controllers",
        default=",".join(STRESS_CONTROLLERS),
        help=f"comma-separated, of {', '.join(CONTROLLERS)}",
    )
    p.add_argument(
        "--effects",
        default=",".join(STRESS_EFFECTS),
        help="comma-separated, of " + ", ".join(STRESS_EFFECTS) + " (modal: the modal link's "
        "column, docs/modal.md); default: all",
    )
    p.add_argument(
        "--substeps",
        default="50,100",
        help="plant substeps per 1 ms (comma-separated; the worst counts). Default: the "
        "judge's 50,100; a smaller value is a cheaper, non-judge setting",
    )
    p.add_argument(
        "--derivative-filter",
        type=positive_float("--derivative-filter"),
        default=None,
        metavar="WD",
        help="also run every PID / PID+DOB gain set with its derivative low-pass filtered at "
        "WD rad/s (the remedy; label +DfWD)",
    )
    p.add_argument("--seed", type=parse_number("seed", True), default=0, help=SEED_HELP)
    p.add_argument(
        "--seeds",
        type=int_at_least("--seeds", 1),
        default=1,
        help="noise seeds per run (seed .. seed + SEEDS - 1); the worst counts",
    )
    p.add_argument(
        "--duration", type=positive_float("--duration"), default=15.0, help="scenario length, s"
    )
    p.add_argument("--float32", action="store_true", help="cheaper, non-judge precision")
    add_devices_option(p, "XLA CPU devices")
    p.add_argument("--plot", default=None, metavar="FILE.png", help="default: OUT with .png")
    p.add_argument("--doc", default=None, metavar="FILE.md", help="also write this markdown page")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=cmd_stress)
