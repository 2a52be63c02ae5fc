"""`flexarm margins`: linear stability margins of the loop broken at u (docs/margins.md).

Prints one JSON object: ``controller``, ``gains``, ``plant`` (its ``--plant`` name and options:
the article's link or the modal link, docs/modal.md), ``substeps``, ``ts``, ``dtype``,
``margins`` (one entry per mass ratio, the fields of `margins.loop_margins`) and, for SM-ADRC, a
``note``. Bad input: one line naming the option and its range, exit status 2.
"""

from __future__ import annotations

import json

import numpy as np

from .cli_common import (
    CLIError,
    add_plant_options,
    add_repeatable_mass_ratio_options,
    build_plant,
    controller_options,
    gains_dict,
    parse_gains,
    plant_description,
    positive_int,
    repeated_mass_ratios,
)
from .controllers import CONTROLLERS

DESCRIPTION = (
    "Linearise the closed loop at rest (friction off, no voltage limit, ideal sensors, smooth "
    "sign) as one control period, broken at the outer controller's output u: the plant is the "
    "inner loop plus the arm. Reports, per mass ratio, whether the loop is stable and its gain "
    "(upper and lower), phase, delay and symmetric disk margins and the peaks Ms and Mt of the "
    "sensitivities (docs/margins.md). An infinite margin is null. --plant modal: the loop on "
    "the modal link (docs/modal.md), its modal parameters at each mass ratio."
)


def cmd_margins(args):
    import jax

    from .controllers import make_controller
    from .io import json_safe
    from .margins import SM_NOTE, loop_margins, loop_models

    for option in ("bode", "nyquist"):
        path = getattr(args, option)
        if path is not None and not path.endswith(".png"):
            raise CLIError(f"--{option} must end in .png; got {path!r}")
    ratios = repeated_mass_ratios(args)
    controller = make_controller(args.controller, **controller_options(args.controller, args))
    gains = controller.make_gains(parse_gains(args.gains))
    plant = build_plant(args)
    models = loop_models(controller, gains, ratios, plant=plant, substeps=args.substeps)
    rows = [loop_margins(m) for m in models]
    out = {
        "controller": args.controller,
        "gains": gains_dict(gains),
        "plant": plant_description(plant),
        "substeps": args.substeps,
        "ts": models[0].ts,
        "dtype": str(jax.dtypes.canonicalize_dtype(np.float64)),
        "margins": rows,
    }
    if controller.has_switching_law:
        out["note"] = SM_NOTE
    if args.bode or args.nyquist:
        from .margins_plots import plot_bode, plot_nyquist

        if args.bode:
            plot_bode(models, rows, args.bode)
        if args.nyquist:
            plot_nyquist(models, rows, args.nyquist)
    print(json.dumps(json_safe(out), allow_nan=False))


def register(sub):
    p = sub.add_parser(
        "margins",
        help="gain, phase, delay and disk margins of the loop broken at u (JSON)",
        description=DESCRIPTION,
    )
    p.add_argument("--controller", choices=tuple(CONTROLLERS), default="sm-adrc")
    p.add_argument("--gains", type=str, default="", help="name=value,... (others: paper gains)")
    p.add_argument(
        "--derivative-filter",
        type=float,
        default=0.0,
        metavar="WD",
        help="PID / PID+DOB: low-pass bandwidth of the derivative, rad/s (0 = raw difference)",
    )
    add_repeatable_mass_ratio_options(p)
    add_plant_options(p)
    p.add_argument(
        "--substeps",
        type=positive_int("--substeps"),
        default=50,
        help="plant substeps S per 1 ms control period in the one-period map (h = Ts / S); "
        "default 50, the judge's model",
    )
    p.add_argument(
        "--x64", action="store_true", help="linearise in float64 (default float32; see docs)"
    )
    p.add_argument("--bode", default=None, metavar="FILE.png", help="Bode plot of L")
    p.add_argument("--nyquist", default=None, metavar="FILE.png", help="Nyquist plot of L")
    p.set_defaults(func=cmd_margins)
