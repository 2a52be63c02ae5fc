#!/usr/bin/env python
"""Robust gain tuning of PID, PID+DOB, ADRC and SM-ADRC (what `make tune` runs).

For each controller: gradient search (multi-start Adam on log-gains through the smoothed
closed loop, all starts and benchmark runs as one vmapped batch), a CMA-ES baseline with the
same number of simulated runs, and an exact float64 re-verification. Writes
``tuned_<controller>.json``, ``report.md`` and figures to ``--out`` (default results/tune).

Ctrl-C (or SIGTERM) finishes the current step, writes ``OUT/checkpoint.pkl`` and exits;
``--resume`` continues to the same result. ``--config FILE.toml`` overrides the defaults (see
optimize/default.toml and docs/tuning.md).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time


def _use_all_cores():
    """One XLA CPU device per core (set before JAX starts): the run batch is split over them."""
    if "jax" in sys.modules:
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        n = max(1, min(os.cpu_count() or 1, 8))
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def parse_args(argv):
    from flexarm_jax.cli import int_at_least
    from flexarm_jax.controllers import CONTROLLERS

    p = argparse.ArgumentParser(prog="tune_gains.py", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="results/tune", help="output folder (default results/tune)")
    p.add_argument("--config", default=None, metavar="FILE.toml", help="settings to override")
    p.add_argument(
        "--controller",
        action="append",
        choices=tuple(CONTROLLERS),
        default=None,
        help="tune only this controller (repeatable; default: all four)",
    )
    p.add_argument(
        "--steps",
        type=int_at_least("--steps", 1),
        default=None,
        help="gradient steps per controller",
    )
    p.add_argument(
        "--starts",
        type=int_at_least("--starts", 1),
        default=None,
        help="parallel starts of the gradient search",
    )
    p.add_argument("--seed", type=int_at_least("--seed", 0), default=None)
    p.add_argument("--duration", type=float, default=None, help="scenario length, s")
    p.add_argument("--no-baseline", action="store_true", help="skip the CMA-ES baseline")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pkl")
    p.add_argument("--x64", action="store_true", help="search in float64 (default float32)")
    return p.parse_args(argv)


def overrides_from_args(args) -> dict:
    over: dict = {}
    if args.controller:
        over["controllers"] = list(dict.fromkeys(args.controller))
    if args.seed is not None:
        over["seed"] = args.seed
    search = {k: v for k, v in (("steps", args.steps), ("starts", args.starts)) if v is not None}
    if search:
        over["search"] = search
    if args.duration is not None:
        over["benchmark"] = {"duration": args.duration}
    if args.no_baseline:
        over["baseline"] = {"enabled": False}
    return over


class StopFlag:
    """First Ctrl-C/SIGTERM: stop after the current step; second Ctrl-C: stop now."""

    def __init__(self):
        self.requested = False

    def __call__(self):
        return self.requested

    def handler(self, signum, frame):
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True
        print(
            f"\n{signal.Signals(signum).name}: finishing the current step, then writing the "
            "checkpoint (Ctrl-C again to abort at once)",
            file=sys.stderr,
            flush=True,
        )


def main(argv=None) -> int:
    _use_all_cores()
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import jax

    if args.x64:
        jax.config.update("jax_enable_x64", True)
    from flexarm_jax.tuning.config import ConfigError, load_config
    from flexarm_jax.tuning.run import TuningInterrupted, run_tuning

    try:
        config = load_config(args.config, overrides_from_args(args))
    except ConfigError as exc:
        print(f"tune_gains.py: error: {exc}", file=sys.stderr)
        return 2
    stop = StopFlag()
    signal.signal(signal.SIGINT, stop.handler)
    signal.signal(signal.SIGTERM, stop.handler)
    t0 = time.perf_counter()
    print(
        f"tuning {', '.join(config.controllers)} on {jax.device_count()} XLA device(s); "
        f"results in {args.out}",
        flush=True,
    )
    try:
        results = run_tuning(
            config,
            args.out,
            resume=args.resume,
            should_stop=stop,
            log=lambda s: print(s, flush=True),
        )
    except TuningInterrupted as exc:
        print(
            f"interrupted: {exc}; continue with: {sys.argv[0]} --resume --out {args.out} "
            "(and the same options)",
            file=sys.stderr,
        )
        return 130
    except ConfigError as exc:
        print(f"tune_gains.py: error: {exc}", file=sys.stderr)
        return 2
    print_summary(results, args.out, time.perf_counter() - t0)
    return 0


def _short(text, width):
    return text if len(text) <= width else text[: width - 3] + "..."


def print_summary(results, out, wall):
    from flexarm_jax.plotting import CONTROLLER_LABELS
    from flexarm_jax.tuning.run import status_text

    print("\nexact worst-case IAE on the benchmark (rad s; float64, exact sign and friction):")
    print(
        f"{'controller':<10} {'paper gains':<28} {'tuned':<28} {'runs':>7}  "
        f"{'CMA-ES':<28} {'runs':>7}"
    )
    for name, r in results.items():
        ver = r["verification"]
        cma = _short(status_text(ver["baseline"]), 28) if "baseline" in ver else "-"
        runs_cma = r["baseline"]["runs"] if r.get("baseline") else "-"
        paper = _short(status_text(ver["paper"]), 28)
        tuned = _short(status_text(ver["tuned"]), 28)
        print(
            f"{CONTROLLER_LABELS[name]:<10} {paper:<28} {tuned:<28} "
            f"{r['search']['runs']:>7}  {cma:<28} {runs_cma:>7}"
        )
    if any(v["failed"] for r in results.values() for v in r["verification"].values()):
        print(
            "(FAIL: a benchmark run diverged; the IAE up to the divergence is shown; see report.md)"
        )
    print(f"\nwrote {out}/report.md, {out}/tuned_<controller>.json and figures ({wall:.0f} s)")


if __name__ == "__main__":
    sys.exit(main())
