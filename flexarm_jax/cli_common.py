"""What the `flexarm` subcommands share: argument types, the model options (controller, plant,
realism) and building a model from them.

Bad input raises `CLIError` (a `ValidationError`), which `cli.main` prints as one line before
exiting with status 2.
"""

from __future__ import annotations

import argparse
import csv
import math

from .controllers import CONTROLLERS
from .errors import ValidationError
from .params import FRICTION_MODES
from .plant import PLANTS
from .realism import (
    EFFECTS,
    MAX_DELAY,
    NEUTRAL_OPTIONS,
    OPTIONS,
    check_realism,
    is_neutral,
    option_name,
    realistic_plant,
)
from .scenarios import SCENARIOS

# Controller fields set from the same-named command-line options (``--gain-law`` ->
# ``gain_law``), per controller; `register_cli_options` adds a controller of your own.
CONTROLLER_OPTIONS: dict[str, tuple[str, ...]] = {
    "pid": ("derivative_filter",),
    "pid-dob": ("derivative_filter",),
    "sm-adrc": ("sign", "eps", "gain_law", "surface"),
}


def register_cli_options(controller: str, fields: tuple[str, ...]) -> None:
    """Let the model options set these fields of a registered controller (by name)."""
    if controller not in CONTROLLERS:
        raise ValidationError(
            f"controller must be one of {', '.join(CONTROLLERS)}; got {controller!r}"
        )
    CONTROLLER_OPTIONS[controller] = tuple(fields)


TRACE_COLUMNS = ("t", "ref", "theta_t", "theta_m", "u", "voltage", "kappa")


class CLIError(ValidationError):
    """A user error: printed as one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are `CLIError`s (one line, exit status 2)."""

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


def int_at_least(name, lowest):
    """argparse type: an integer >= lowest, else an error naming the option and the range."""

    def parse(text):
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < lowest:
            raise argparse.ArgumentTypeError(
                f"{name} must be an integer >= {lowest}; got {text!r}"
            ) from None
        return value

    return parse


def positive_int(name):
    return int_at_least(name, 1)


def number_in(name, lo, hi, *, integer=False, hi_open=False):
    """argparse type: a number (an integer if ``integer``) in [lo, hi] ([lo, hi) with
    ``hi_open``), else an error naming the option and the range."""
    kind = "an integer" if integer else "a number"
    span = f"{lo:g} .. {hi:g}" if not hi_open else f"[{lo:g}, {hi:g})"

    def parse(text):
        try:
            value = int(text) if integer else float(text)
        except ValueError:
            value = None
        ok = value is not None and math.isfinite(value) and lo <= value
        if not (ok and (value < hi if hi_open else value <= hi)):
            raise argparse.ArgumentTypeError(f"{name} must be {kind} in {span}; got {text!r}")
        return value

    return parse


def add_devices_option(p, what: str = "XLA CPU devices"):
    """``--devices N`` (the commands that use every core by default; 1 turns sharding off)."""
    p.add_argument(
        "--devices",
        type=int_at_least("--devices", 1),
        default=None,
        help=f"{what} (default: one per core; 1 turns it off)",
    )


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
            raise CLIError(
                f"--gains: gain {name.strip()} must be a number; got {value!r}"
            ) from None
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
    p.add_argument(
        "--surface", choices=("eta_e1_plus_e2", "e1_plus_eta_e2"), default="eta_e1_plus_e2"
    )
    p.add_argument(
        "--derivative-filter",
        type=float,
        default=0.0,
        metavar="WD",
        help="PID / PID+DOB: low-pass bandwidth of the derivative, rad/s (0 = raw difference)",
    )
    p.add_argument("--friction", choices=FRICTION_MODES, default="exact")
    p.add_argument("--substeps", type=positive_int("--substeps"), default=1)
    add_plant_options(p)
    p.add_argument("--duration", type=positive_float("--duration"), default=15.0, help="s")
    p.add_argument("--gains", type=str, default="", help="name=value,... (others: paper gains)")
    p.add_argument("--x64", action="store_true", help="simulate in float64")
    add_realism_options(p)


def add_plant_options(p: argparse.ArgumentParser):
    """--plant and the plants' options: --gear-ratio, and --beam-mass, --modes and
    --modal-damping of --plant modal (docs/modal.md; None: the plant's default), read by
    `build_plant`."""
    p.add_argument("--gear-ratio", type=positive_float("--gear-ratio"), default=50.0)
    p.add_argument("--plant", choices=tuple(PLANTS), default="flexible-link")
    p.add_argument(
        "--beam-mass", type=positive_float("--beam-mass"), default=None, help="modal: link mass, kg"
    )
    p.add_argument(
        "--modes", type=number_in("--modes", 1, 4, integer=True), default=None, help="modal: 1-4"
    )
    p.add_argument(
        "--modal-damping",
        type=number_in("--modal-damping", 0.0, 1.0, hi_open=True),
        default=None,
        help="modal: damping ratio of every mode, 0 <= zeta < 1",
    )


def plant_description(plant) -> dict:
    """{"name": the --plant name, and the values of its command-line fields} (JSON-able)."""
    fields = PLANTS[plant.name].cli_options
    return {
        "name": plant.name,
        **{f: v if isinstance(v := getattr(plant, f), int) else float(v) for f in fields},
    }


def add_mass_ratio_range_option(p: argparse.ArgumentParser):
    """--mass-ratio-range LO HI COUNT (read by `log_spaced_mass_ratios`)."""
    p.add_argument(
        "--mass-ratio-range",
        nargs=3,
        metavar=("LO", "HI", "COUNT"),
        default=None,
        help="COUNT log-spaced mass ratios from LO to HI",
    )


def add_mass_ratio_options(p: argparse.ArgumentParser):
    """--mass-ratio, --mass-ratios or --mass-ratio-range (read by `sweep_mass_ratios`)."""
    p.add_argument(
        "--mass-ratio", type=positive_float("--mass-ratio"), default=None, help="default 1"
    )
    p.add_argument("--mass-ratios", default=None, help="R1,R2,...")
    add_mass_ratio_range_option(p)


def declared_options(fields, args) -> dict:
    """The values in ``args`` of the given fields (a controller's `CONTROLLER_OPTIONS`, a
    plant class's ``cli_options``) that ``args`` has."""
    return {k: getattr(args, k) for k in fields if hasattr(args, k)}


def controller_options(name: str, args) -> dict:
    """The fields of controller ``name`` set from its command-line options."""
    return declared_options(CONTROLLER_OPTIONS.get(name, ()), args)


def build_plant(args):
    """The `Plant` named by ``--plant`` with its declared options (e.g. --gear-ratio), wrapped
    in a `realism.RealisticPlant` when a realism option (docs/benchmark.md#realism-options) is
    not neutral."""
    from .plant import make_plant

    name = getattr(args, "plant", "flexible-link")
    fields = PLANTS[name].cli_options
    # an option of another plant (unset: None) is an error rather than silently ignored
    for other in PLANTS.values():
        for field in other.cli_options:
            if field not in fields and getattr(args, field, None) is not None:
                option = "--" + field.replace("_", "-")
                raise CLIError(f"{option} is an option of --plant {other.name}; got --plant {name}")
    options = {k: v for k, v in declared_options(fields, args).items() if v is not None}
    return wrap_plant(make_plant(name, **options), args)


def build_model(args):
    """(controller, gains, scenario, plant, config) from parsed model options."""
    from .controllers import make_controller
    from .params import SimConfig
    from .scenarios import make_scenario

    controller = make_controller(args.controller, **controller_options(args.controller, args))
    gains = controller.make_gains(parse_gains(args.gains))
    scenario = make_scenario(getattr(args, "scenario", "tracking"), duration=args.duration)
    plant = build_plant(args)
    config = SimConfig(substeps=args.substeps, friction=args.friction, vmax=args.vmax)
    return controller, gains, scenario, plant, config


def gains_dict(gains) -> dict:
    return {k: float(v) for k, v in gains._asdict().items()}


def write_trace_csv(path, trace):
    import numpy as np

    columns = [np.asarray(getattr(trace, c), dtype=float) for c in TRACE_COLUMNS]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TRACE_COLUMNS)
        for row in zip(*columns, strict=True):
            w.writerow([repr(float(x)) for x in row])


def log_spaced_mass_ratios(args):
    """The COUNT log-spaced ratios of ``--mass-ratio-range LO HI COUNT``, checked."""
    import numpy as np

    lo, hi, count = args.mass_ratio_range
    lo, hi = (
        positive_float("--mass-ratio-range LO")(lo),
        positive_float("--mass-ratio-range HI")(hi),
    )
    count = positive_int("--mass-ratio-range COUNT")(count)
    if hi < lo:
        raise CLIError(f"--mass-ratio-range: HI must be >= LO; got {lo:g} > {hi:g}")
    return np.geomspace(lo, hi, count)


def sweep_mass_ratios(args):
    import numpy as np

    if args.mass_ratios and args.mass_ratio_range:
        raise CLIError("give either --mass-ratios or --mass-ratio-range, not both")
    if args.mass_ratio_range:
        return log_spaced_mass_ratios(args)
    if args.mass_ratios:
        parse = positive_float("--mass-ratios")
        return np.array([parse(x) for x in args.mass_ratios.split(",") if x.strip()])
    return np.array([1.0 if args.mass_ratio is None else args.mass_ratio])


def add_repeatable_mass_ratio_options(p: argparse.ArgumentParser):
    """--mass-ratio (repeatable) or --mass-ratio-range (read by `repeated_mass_ratios`)."""
    p.add_argument(
        "--mass-ratio",
        type=positive_float("--mass-ratio"),
        action="append",
        default=None,
        help="tip mass / m0 (repeatable; default 1)",
    )
    add_mass_ratio_range_option(p)


def repeated_mass_ratios(args):
    """The --mass-ratio values (repeatable) or the log-spaced --mass-ratio-range; default 1."""
    import numpy as np

    if args.mass_ratio and args.mass_ratio_range:
        raise CLIError("give either --mass-ratio (repeatable) or --mass-ratio-range, not both")
    if args.mass_ratio_range:
        return log_spaced_mass_ratios(args)
    return np.array(args.mass_ratio or [1.0], float)


SEED_HELP = "noise seed (0 .. 2**32 - 1); equal seeds give equal noise"


def parse_number(field: str, integer: bool):
    """argparse type of a realism option: a number (an integer if ``integer``) in its range."""

    option = option_name(field)

    def parse(text):
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{option} must be a number; got {text!r}") from None
        if integer:
            if not (math.isfinite(value) and value == int(value)):
                raise argparse.ArgumentTypeError(f"{option} must be an integer; got {text!r}")
            value = int(value)
        try:
            check_realism(**{field: value})
        except ValidationError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return value

    return parse


def add_realism_options(p: argparse.ArgumentParser):
    """--encoder-counts, --gauge-noise, --delay-samples, --stiffness-scale, --inertia-scale,
    --friction-scale, --loop-gain, --loop-delay and --seed (all neutral by default: the
    article's model; docs/benchmark.md#realism-options, and
    docs/benchmark.md#deployability-requirements for the loop gain and delay at u)."""
    g = p.add_argument_group(
        "realism (docs/benchmark.md#realism-options; defaults: the article's ideal model)"
    )
    g.add_argument(
        "--encoder-counts",
        type=parse_number("encoder_counts", True),
        default=0,
        help="motor encoder counts per motor revolution (0 = ideal)",
    )
    g.add_argument(
        "--gauge-noise",
        type=parse_number("gauge_noise", False),
        default=0.0,
        help="strain-gauge noise standard deviation, N m (white, per sample)",
    )
    g.add_argument(
        "--delay-samples",
        type=parse_number("delay_samples", True),
        default=0,
        help=f"computation delay, control samples (0 .. {MAX_DELAY})",
    )
    for field in ("stiffness_scale", "inertia_scale", "friction_scale"):
        e = EFFECTS[field]
        g.add_argument(
            e.option,
            type=parse_number(field, False),
            default=1.0,
            help=f"true / nominal ({e.label}); the controllers keep the nominal value",
        )
    g.add_argument(
        "--loop-gain",
        type=parse_number("loop_gain", False),
        default=1.0,
        metavar="K",
        help="the inner loop receives K u (> 0); the controller keeps its own u",
    )
    g.add_argument(
        "--loop-delay",
        type=parse_number("loop_delay", True),
        default=0,
        metavar="D",
        help=f"the inner loop receives K u from D control periods earlier (0 .. {MAX_DELAY})",
    )
    g.add_argument("--seed", type=parse_number("seed", True), default=0, help=SEED_HELP)


def realism_options(args) -> dict:
    """The realism options given on the command line (every field, neutral when absent)."""
    return {f: getattr(args, f, v) for f, v in NEUTRAL_OPTIONS.items()}


def wrap_plant(plant, args):
    """``plant`` itself when every realism option is neutral (ideal sensors, no delay, the
    nominal plant), else a `RealisticPlant` around it (the article's plant or the modal link:
    any plant `realism.check_base` accepts)."""
    from .realism import check_base

    options = realism_options(args)
    if is_neutral(**options):
        return plant
    try:
        check_base(plant)
    except ValidationError as exc:
        raise CLIError(
            f"the realism options ({', '.join(option_name(f) for f in OPTIONS)}) cannot wrap "
            f"--plant {plant.name}: {exc}"
        ) from None
    return realistic_plant(plant, seed=getattr(args, "seed", 0), **options)
