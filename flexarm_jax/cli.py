"""`flexarm` command line: simulate, sweep and grad (plus subcommands registered by other modules).

Every command prints JSON on stdout; bad input exits with status 2 and one line on stderr.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import json
import math
import os
import sys

from .controllers import CONTROLLERS
from .params import FRICTION_MODES
from .scenarios import SCENARIOS

# name -> module with `register(subparsers)`; each module adds its own subcommand.
SUBCOMMAND_MODULES = ("flexarm_jax.cli", "flexarm_jax.reproduce")

TRACE_COLUMNS = ("t", "ref", "theta_t", "theta_m", "u", "voltage", "kappa")


class CLIError(ValueError):
    """A user error: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise CLIError(message)


# ------------------------------------------------------------------------------- parsing
def positive_float(name):
    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be a number > 0; got {text!r}") from None
        if not (math.isfinite(value) and value > 0):
            raise argparse.ArgumentTypeError(f"{name} must be finite and > 0; got {text!r}")
        return value

    return parse


def positive_int(name):
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= 1; got {text!r}") from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"{name} must be an integer >= 1; got {text!r}")
        return value

    return parse


def parse_gains(text: str) -> dict:
    """'wc=5,wo=40' -> {'wc': 5.0, 'wo': 40.0}."""
    gains = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise CLIError(f"--gains: expected name=value[,name=value...]; got {item!r}")
        try:
            gains[name.strip()] = float(value)
        except ValueError:
            raise CLIError(f"--gains: gain {name.strip()} must be a number; got {value!r}") from None
        if not math.isfinite(gains[name.strip()]):
            raise CLIError(f"--gains: gain {name.strip()} must be finite; got {value!r}")
    return gains


def add_model_options(p: argparse.ArgumentParser, *, scenario=True):
    """The options shared by every command that simulates."""
    p.add_argument("--controller", choices=tuple(CONTROLLERS), default="sm-adrc")
    if scenario:
        p.add_argument("--scenario", choices=SCENARIOS, default="tracking")
    p.add_argument("--vmax", type=positive_float("--vmax"), default=None, help="voltage limit, V")
    p.add_argument("--sign", choices=("exact", "smooth"), default="exact")
    p.add_argument("--eps", type=positive_float("--eps"), default=0.01, help="tanh width")
    p.add_argument("--gain-law", choices=("eq24", "eq31", "constant"), default="eq24")
    p.add_argument("--surface", choices=("eta_e1_plus_e2", "e1_plus_eta_e2"), default="eta_e1_plus_e2")
    p.add_argument("--friction", choices=FRICTION_MODES, default="exact")
    p.add_argument("--substeps", type=positive_int("--substeps"), default=1)
    p.add_argument("--gear-ratio", type=positive_float("--gear-ratio"), default=50.0)
    p.add_argument("--duration", type=positive_float("--duration"), default=15.0, help="s")
    p.add_argument("--gains", type=str, default="", help="name=value,... (others: paper gains)")
    p.add_argument("--x64", action="store_true", help="simulate in float64")


def build_model(args):
    """(controller, gains, scenario, plant, config) from parsed model options."""
    from .controllers import make_controller
    from .params import PlantParams, SimConfig
    from .scenarios import make_scenario

    options = {}
    if args.controller == "sm-adrc":
        options = {"sign": args.sign, "eps": args.eps, "gain_law": args.gain_law, "surface": args.surface}
    controller = make_controller(args.controller, **options)
    gains = controller.make_gains(parse_gains(args.gains))
    scenario = make_scenario(getattr(args, "scenario", "tracking"), duration=args.duration)
    plant = PlantParams(gear_ratio=args.gear_ratio)
    config = SimConfig(substeps=args.substeps, friction=args.friction, vmax=args.vmax)
    return controller, gains, scenario, plant, config


def gains_dict(gains) -> dict:
    return {k: float(v) for k, v in gains._asdict().items()}


def write_json_atomic(path, obj):
    """Write JSON to ``path`` via a temporary file and rename (never half-written)."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def write_trace_csv(path, trace):
    import numpy as np

    columns = [np.asarray(getattr(trace, c), dtype=float) for c in TRACE_COLUMNS]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TRACE_COLUMNS)
        for row in zip(*columns, strict=True):
            w.writerow([repr(float(x)) for x in row])


# ------------------------------------------------------------------------------ commands
def cmd_simulate(args):
    from .simulate import metrics_to_dict, simulate

    controller, gains, scenario, plant, config = build_model(args)
    res = simulate(
        controller, gains, scenario, args.mass_ratio, plant=plant, config=config, trace=bool(args.trace)
    )
    if args.trace:
        write_trace_csv(args.trace, res.trace)
    out = {
        "controller": args.controller,
        "scenario": args.scenario,
        "mass_ratio": args.mass_ratio,
        "gains": gains_dict(gains),
        **metrics_to_dict(res.metrics),
    }
    print(json.dumps(out))


def sweep_mass_ratios(args):
    import numpy as np

    if args.mass_ratios and args.mass_ratio_range:
        raise CLIError("give either --mass-ratios or --mass-ratio-range, not both")
    if args.mass_ratio_range:
        lo, hi, count = args.mass_ratio_range
        lo, hi = positive_float("--mass-ratio-range LO")(lo), positive_float("--mass-ratio-range HI")(hi)
        count = positive_int("--mass-ratio-range COUNT")(count)
        if hi < lo:
            raise CLIError(f"--mass-ratio-range: HI must be >= LO; got {lo:g} > {hi:g}")
        return np.geomspace(lo, hi, count)
    if args.mass_ratios:
        parse = positive_float("--mass-ratios")
        return np.array([parse(x) for x in args.mass_ratios.split(",") if x.strip()])
    return np.array([args.mass_ratio])


def cmd_sweep(args):
    from .sweep import sweep_rows

    controller, gains, scenario, plant, config = build_model(args)
    ratios = sweep_mass_ratios(args)
    rows = sweep_rows(
        controller, gains, scenario, ratios, plant=plant, config=config, chunk_size=args.chunk_size
    )
    if args.out:
        write_rows(args.out, rows)
        print(json.dumps({"out": args.out, "runs": len(rows), "diverged": sum(r["diverged"] for r in rows)}))
    else:
        print(json.dumps(rows))


def write_rows(path, rows):
    if path.endswith(".json"):
        write_json_atomic(path, rows)
        return
    if not path.endswith(".csv"):
        raise CLIError(f"--out must end in .csv or .json; got {path!r}")
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def cmd_grad(args):
    import jax

    from .simulate import simulate

    controller, gains, scenario, plant, config = build_model(args)

    def iae(g):
        return simulate(controller, g, scenario, args.mass_ratio, plant=plant, config=config).metrics.iae

    value, grad = jax.value_and_grad(iae)(gains)
    out = {
        "controller": args.controller,
        "scenario": args.scenario,
        "mass_ratio": args.mass_ratio,
        "gains": gains_dict(gains),
        "iae": float(value),
        "grad": gains_dict(grad),
    }
    print(json.dumps(out))


def register(sub):
    p = sub.add_parser("simulate", help="one closed-loop run; prints its metrics as JSON")
    add_model_options(p)
    p.add_argument("--mass-ratio", type=positive_float("--mass-ratio"), default=1.0)
    p.add_argument("--trace", metavar="FILE.csv", default=None)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("sweep", help="one vmapped batch over tip-mass ratios")
    add_model_options(p)
    p.add_argument("--mass-ratio", type=positive_float("--mass-ratio"), default=1.0)
    p.add_argument("--mass-ratios", default=None, help="R1,R2,...")
    p.add_argument("--mass-ratio-range", nargs=3, metavar=("LO", "HI", "COUNT"), default=None)
    p.add_argument("--chunk-size", type=positive_int("--chunk-size"), default=4096)
    p.add_argument("--out", default=None, help="FILE.csv or FILE.json (default: JSON on stdout)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("grad", help="IAE and its gradient with respect to every gain")
    add_model_options(p)
    p.add_argument("--mass-ratio", type=positive_float("--mass-ratio"), default=1.0)
    p.set_defaults(func=cmd_grad)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="flexarm", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = build_parser().parse_args(argv)
        if getattr(args, "x64", False):
            import jax

            jax.config.update("jax_enable_x64", True)
        args.func(args)
    except (CLIError, ValueError, argparse.ArgumentTypeError) as exc:
        print(f"flexarm: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
