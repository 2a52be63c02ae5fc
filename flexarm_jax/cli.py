"""`flexarm` command line: simulate, sweep and grad (plus subcommands registered by other modules).

Every command prints JSON on stdout; bad input exits with status 2 and one line on stderr.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

from .cli_common import (
    CONTROLLER_OPTIONS,
    CLIError,
    Parser,
    add_devices_option,
    add_mass_ratio_options,
    add_model_options,
    build_model,
    build_plant,
    controller_options,
    gains_dict,
    parse_gains,
    positive_float,
    positive_int,
    sweep_mass_ratios,
    write_trace_csv,
)
from .controllers import CONTROLLERS
from .errors import ValidationError
from .plant import PLANTS
from .scenarios import SCENARIOS

# name -> module with `register(subparsers)`; each module adds its own subcommand.
SUBCOMMAND_MODULES = (
    "flexarm_jax.cli",
    "flexarm_jax.reproduce",
    "flexarm_jax.tune_cli",
    "flexarm_jax.stress_cli",
    "flexarm_jax.margins_cli",
    "flexarm_jax.modes_cli",
)


# ------------------------------------------------------------------------------ commands
def cmd_simulate(args):
    from .simulate import metrics_to_dict, simulate

    controller, gains, scenario, plant, config = build_model(args)
    res = simulate(
        controller,
        gains,
        scenario,
        args.mass_ratio,
        plant=plant,
        config=config,
        trace=bool(args.trace),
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


def _split_list(text, option, allowed):
    items = list(dict.fromkeys(x.strip() for x in text.split(",") if x.strip()))
    if not items:
        raise CLIError(f"{option}: expected a comma-separated list of {', '.join(allowed)}")
    for item in items:
        if item not in allowed:
            raise CLIError(f"{option}: {item!r} is not one of {', '.join(allowed)}")
    return items


def sweep_cases(args):
    """SweepCases: the model options, or the product --controllers x --signs x --scenarios x
    --presets (a missing list takes the single-valued option)."""
    import dataclasses

    from .sweep import PRESETS, make_case, make_cases

    controller, gains, scenario, plant, config = build_model(args)
    if not any((args.controllers, args.signs, args.scenarios, args.presets)):
        return [make_case(controller, gains, scenario, plant=plant, config=config)]
    controllers = (
        _split_list(args.controllers, "--controllers", tuple(CONTROLLERS))
        if args.controllers
        else [args.controller]
    )
    signs = _split_list(args.signs, "--signs", ("exact", "smooth")) if args.signs else [args.sign]
    scenarios = (
        _split_list(args.scenarios, "--scenarios", SCENARIOS) if args.scenarios else [args.scenario]
    )
    if args.presets and args.vmax is not None:
        raise CLIError("give either --vmax or --presets (paper: no limit, realistic: 10 V)")
    if args.presets:
        names = _split_list(args.presets, "--presets", tuple(PRESETS))
        presets = {n: dataclasses.replace(config, vmax=PRESETS[n].vmax) for n in names}
    else:
        presets = {make_case(controller, gains, scenario, config=config).preset: config}
    user_gains = parse_gains(args.gains)
    per_controller = {}
    for name in controllers:
        per_controller[name] = CONTROLLERS[name]().make_gains(user_gains) if user_gains else None
    sm_options = {"eps": args.eps, "gain_law": args.gain_law, "surface": args.surface}
    cases = make_cases(
        controllers,
        scenarios,
        signs=signs,
        presets=presets,
        gains={k: v._asdict() for k, v in per_controller.items() if v is not None},
        sm_options=sm_options,
        plant=plant,
        duration=args.duration,
    )
    wd = getattr(args, "derivative_filter", 0.0)
    for i, case in enumerate(cases):  # the PID-family option of the listed controllers
        if wd and "derivative_filter" in CONTROLLER_OPTIONS.get(case.controller.name, ()):
            ctrl = dataclasses.replace(case.controller, derivative_filter=wd)
            cases[i] = dataclasses.replace(case, controller=ctrl)
    return cases


def _plot_sweep(result, path):
    from .sweep_plots import plot_metrics_vs_mass, plot_stability_map

    gains = [a for a in result.axis_names if a != "mass_ratio"]
    if not gains:
        return [plot_metrics_vs_mass(result, path=path)]
    stem = path[: -len(".png")]
    paths = []
    for i, case in enumerate(result.cases):
        one = path if len(result.cases) == 1 else f"{stem}_{i}_{case['controller']}.png"
        paths.append(plot_stability_map(result, gains[0], gains[1], case=i, path=one))
    return paths


def cmd_sweep(args):
    if not (args.distributed or args.coordinator):
        # one XLA CPU device per core (--devices N: N of them), set before JAX's backend
        # starts; no effect if it already has (e.g. a second call in one process)
        from .host import use_all_cores

        use_all_cores(args.devices)
    import jax

    from .sweep import parse_grid, run_sweep

    if args.out and not args.out.endswith((".npz", ".csv", ".json")):
        raise CLIError(f"--out must end in .npz, .csv or .json; got {args.out!r}")
    if args.plot and not args.plot.endswith(".png"):
        raise CLIError(f"--plot must end in .png; got {args.plot!r}")
    grid = [parse_grid(text) for text in args.grid or ()]
    n_gain_axes = sum(a.name != "mass_ratio" for a in grid)
    if args.plot and n_gain_axes not in (0, 2):
        raise CLIError(
            f"--plot needs 0 gain grids (metrics vs mass) or 2 (stability map); got {n_gain_axes}"
        )
    mass_grid = any(a.name == "mass_ratio" for a in grid)
    explicit = args.mass_ratios or args.mass_ratio_range or args.mass_ratio is not None
    if mass_grid and explicit:
        raise CLIError(
            "give the mass ratios either as --grid mass_ratio=... "
            "or as --mass-ratio/--mass-ratios/--mass-ratio-range"
        )
    from .sharding import initialize_distributed, native_stdout_to_stderr

    distributed = bool(
        args.distributed or args.coordinator or args.num_processes or args.process_id is not None
    )
    n_proc = args.num_processes
    if args.process_id is not None and not 0 <= args.process_id < (n_proc or 2**31):
        raise CLIError(f"--process-id must be in 0 .. --num-processes - 1; got {args.process_id}")
    if distributed:
        initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    cases = sweep_cases(args)
    ratios = None if mass_grid else sweep_mass_ratios(args)
    lead = jax.process_index() == 0
    with native_stdout_to_stderr(distributed):  # keep collectives' messages off the JSON
        result = run_sweep(
            cases,
            ratios,
            grid,
            chunk_size=args.chunk_size,
            mesh=args.devices if args.devices else "auto",
            progress=lead and not args.no_progress,
        )
    if not lead:
        return
    if args.plot:
        _plot_sweep(result, args.plot)
    if not args.out:
        print(json.dumps(result.rows()))
        return
    result.save(args.out)
    info = result.info
    summary = {
        "out": args.out,
        "runs": info["runs"],
        "diverged": int(result.metrics["diverged"].sum()),
        "axes": {k: len(v) for k, v in result.axes.items()},
        "cases": [c["label"] for c in result.cases],
        "wall_s": info["wall_s"],
        "runs_per_s": info["runs_per_s"],
        "steady_runs_per_s": info["steady_runs_per_s"],
        "devices": info["devices"],
    }
    print(json.dumps(summary))


def cmd_stability(args):
    import jax

    jax.config.update("jax_enable_x64", True)
    from .controllers import make_controller
    from .params import SimConfig
    from .stability import linear_stability

    if args.plot and not args.plot.endswith(".png"):
        raise CLIError(f"--plot must end in .png; got {args.plot!r}")
    names = list(CONTROLLERS) if args.controller == "all" else [args.controller]
    if args.gains and len(names) > 1:
        raise CLIError("--gains needs a single --controller (not all)")
    ratios = sweep_mass_ratios(args)
    plant = build_plant(args)
    config = SimConfig(substeps=args.substeps)
    rows, results = [], {}
    for name in names:
        # the linearisation smooths any switching law itself (`stability.linearization_model`)
        controller = make_controller(name, **controller_options(name, args))
        gains = controller.make_gains(parse_gains(args.gains))
        res = linear_stability(controller, gains, ratios, plant=plant, config=config)
        results[name] = res
        for m, r, st in zip(res.mass_ratio, res.spectral_radius, res.stable, strict=True):
            row = {"mass_ratio": float(m), "spectral_radius": float(r), "stable": bool(st)}
            rows.append({"controller": name, **row} if len(names) > 1 else row)
    if args.plot:
        from .sweep_plots import plot_spectral_radius

        plot_spectral_radius(results, path=args.plot)
    print(json.dumps(rows))


def cmd_grad(args):
    import jax

    from .simulate import simulate

    controller, gains, scenario, plant, config = build_model(args)

    def iae(g):
        return simulate(
            controller, g, scenario, args.mass_ratio, plant=plant, config=config
        ).metrics.iae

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

    p = sub.add_parser(
        "sweep",
        help="chunked, device-sharded sweep over mass ratios x gain grids x cases",
        description="Evaluate every case (controller x sign x scenario x preset) over the grid "
        "mass ratios x --grid axes, in chunks, sharded over all visible devices. Progress and "
        "ETA go to stderr.",
    )
    add_model_options(p)
    add_mass_ratio_options(p)
    p.add_argument(
        "--grid",
        action="append",
        metavar="NAME=LO:HI:COUNT[:log]",
        help="a gain (or mass_ratio) axis, linear or log-spaced; repeatable",
    )
    p.add_argument("--controllers", default=None, help="C1,C2,...: several controllers")
    p.add_argument("--signs", default=None, help="exact,smooth: SM-ADRC sign laws")
    p.add_argument("--scenarios", default=None, help="S1,S2,...: several scenarios")
    p.add_argument("--presets", default=None, help="paper,realistic (no limit / 10 V)")
    p.add_argument(
        "--chunk-size",
        type=positive_int("--chunk-size"),
        default=16384,
        help="runs per chunk, over all devices (default 16384)",
    )
    add_devices_option(p, "XLA devices to shard over")
    p.add_argument(
        "--distributed", action="store_true", help="jax.distributed.initialize() (auto-detect)"
    )
    p.add_argument("--coordinator", default=None, metavar="HOST:PORT", help="multi-process")
    p.add_argument("--num-processes", type=positive_int("--num-processes"), default=None)
    p.add_argument("--process-id", type=int, default=None, help="0 .. num-processes - 1")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument(
        "--plot", default=None, metavar="FILE.png", help="metrics vs mass or stability map"
    )
    p.add_argument(
        "--out", default=None, help="FILE.npz, FILE.csv or FILE.json (default: JSON on stdout)"
    )
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser(
        "stability",
        help="spectral radius of the linearised closed loop vs mass ratio (JSON rows)",
        description="Jacobian of the one-period map at rest (friction off, smooth sign), by "
        "jax.jacfwd, in float64; stable iff the spectral radius is < 1.",
    )
    p.add_argument("--controller", choices=(*CONTROLLERS, "all"), default="sm-adrc")
    p.add_argument("--gains", type=str, default="", help="name=value,... (others: paper gains)")
    p.add_argument("--eps", type=positive_float("--eps"), default=0.01, help="tanh width")
    p.add_argument("--gain-law", choices=("eq24", "eq31", "constant"), default="eq24")
    p.add_argument(
        "--surface", choices=("eta_e1_plus_e2", "e1_plus_eta_e2"), default="eta_e1_plus_e2"
    )
    p.add_argument("--substeps", type=positive_int("--substeps"), default=1)
    p.add_argument("--gear-ratio", type=positive_float("--gear-ratio"), default=50.0)
    p.add_argument("--plant", choices=tuple(PLANTS), default="flexible-link")
    add_mass_ratio_options(p)
    p.add_argument("--plot", default=None, metavar="FILE.png", help="spectral radius vs mass ratio")
    p.set_defaults(func=cmd_stability)

    p = sub.add_parser("grad", help="IAE and its gradient with respect to every gain")
    add_model_options(p)
    p.add_argument("--mass-ratio", type=positive_float("--mass-ratio"), default=1.0)
    p.set_defaults(func=cmd_grad)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="flexarm", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = build_parser().parse_args(argv)
        args.argv = list(argv)  # the command line as given (for provenance in written docs)
        if getattr(args, "x64", False):
            import jax

            jax.config.update("jax_enable_x64", True)
        args.func(args)
    except (ValidationError, argparse.ArgumentTypeError) as exc:
        # bad input: one line, status 2; any other exception is a bug and keeps its traceback
        print(f"flexarm: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
