"""Command line of the tuner: ``flexarm tune`` and ``optimize/tune_gains.py`` (``make tune``).

The host-device flag (one XLA CPU device per core, so the batch is split over the cores) is
set before JAX starts its backend; ``--devices 1`` turns it off.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from .host import use_all_cores


def add_arguments(p: argparse.ArgumentParser):
    from .cli_common import add_devices_option, int_at_least
    from .tuning.targets import target_names

    p.add_argument("--out", default=None, help="output folder (default results/tune)")
    p.add_argument("--config", default=None, metavar="FILE.toml", help="settings to override")
    p.add_argument(
        "--target",
        "--controller",
        dest="target",
        action="append",
        default=None,
        choices=target_names(),
        help="tune only this target (repeatable)",
    )
    p.add_argument(
        "--steps",
        type=int_at_least("--steps", 0),
        default=None,
        help="gradient polish steps per target",
    )
    p.add_argument(
        "--candidates",
        type=int_at_least("--candidates", 1),
        default=None,
        help="screened candidates per target",
    )
    p.add_argument(
        "--requirements",
        choices=("default", "none"),
        default=None,
        help="default: tune deployable gains (the [requirements] of the settings); none: the "
        "ideal-model optimum, every requirement off",
    )
    p.add_argument(
        "--ideal",
        default=None,
        metavar="DIR",
        help="results of --requirements none to show beside the tuned gains in the report "
        "(the price of robustness; default results/tune-ideal when it exists)",
    )
    p.add_argument("--seed", type=int_at_least("--seed", 0), default=None)
    p.add_argument("--duration", type=float, default=None, help="scenario length, s")
    p.add_argument(
        "--resume",
        action="store_true",
        help="keep finished targets, continue the others from OUT/checkpoint_<target>.json",
    )
    add_devices_option(p, "XLA CPU devices")
    p.add_argument(
        "--jobs",
        type=int_at_least("--jobs", 1),
        default=None,
        help="targets tuned side by side, each in its own process on every device "
        "(default: all of them; 1: one after the other in this process); same results",
    )


def overrides_from_args(args) -> dict:
    from .tuning.config import NO_REQUIREMENTS

    over: dict = {}
    if args.target:
        over["targets"] = list(dict.fromkeys(args.target))
    if args.seed is not None:
        over["seed"] = args.seed
    if args.steps is not None:
        over["polish"] = {"steps": args.steps}
    if args.candidates is not None:
        over["screen"] = {"candidates": args.candidates}
    if args.duration is not None:
        over["benchmark"] = {"duration": args.duration}
    if args.requirements == "none":
        over["requirements"] = dict(NO_REQUIREMENTS)
    return over


def run(args, prog="flexarm tune") -> int:
    use_all_cores(args.devices)
    import jax

    from .sharding import resolve_mesh
    from .tuning.config import ConfigError, load_config

    try:
        config = load_config(args.config, overrides_from_args(args))
        if args.duration is not None and not args.duration > 0:
            raise ConfigError("--duration must be > 0 s")
    except ConfigError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    mesh = resolve_mesh("auto")
    t0 = time.perf_counter()

    def log(s):
        print(s, flush=True)

    from .tune_report import tune_table, write_tune_report
    from .tune_runner import StopFlag, TuningFailed, TuningInterrupted, run_tuning

    out = args.out or "results/tune"
    stop = StopFlag().install()
    log(
        f"tuning {', '.join(config.targets)} on {jax.device_count()} XLA device(s); "
        f"results in {out}"
    )
    try:
        jobs = args.jobs or len(config.targets)
        results = run_tuning(
            config, out, resume=args.resume, log=log, mesh=mesh, should_stop=stop, jobs=jobs
        )
    except TuningInterrupted as exc:
        print(
            f"interrupted: {exc}; continue with: {prog} --resume --out {out} "
            "(and the same options)",
            file=sys.stderr,
        )
        return 130
    except ConfigError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    except TuningFailed as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    files = write_tune_report(out, results, load_ideal(args.ideal, out, results))
    print("\njudged (float64, exact laws, the worse of the judge's substep counts, mass grid):")
    print(tune_table(results))
    written = ", ".join(os.path.join(out, f) for f in files)
    print(f"\nwrote {written}, {out}/tuned_<target>.json ({time.perf_counter() - t0:.0f} s)")
    return 0


def load_ideal(path, out, results) -> dict:
    """{target: result} of the ideal-model results in ``path`` (default results/tune-ideal)
    for the targets of ``results`` (none when it is ``out`` itself or holds none)."""
    import json

    path = path or "results/tune-ideal"
    if not os.path.isdir(path) or os.path.abspath(path) == os.path.abspath(out):
        return {}
    ideal = {}
    for target in results:
        file = os.path.join(path, f"tuned_{target}.json")
        if os.path.exists(file):
            with open(file) as f:
                ideal[target] = json.load(f)
    return ideal


def main(argv=None, prog="tune_gains.py") -> int:
    p = argparse.ArgumentParser(prog=prog, description="Robust gain tuning (docs/tuning.md).")
    add_arguments(p)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    return run(args, prog)


def register(sub):
    """``flexarm tune`` (same options as optimize/tune_gains.py)."""
    p = sub.add_parser("tune", help="robust gain tuning (the gradient pipeline, docs/tuning.md)")
    add_arguments(p)

    def func(args):
        code = run(args)
        if code:
            raise SystemExit(code)

    p.set_defaults(func=func)
