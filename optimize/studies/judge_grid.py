#!/usr/bin/env python
"""`make tune-grid`: full log-gain grids around the lowest judged gain set, and optionally over
the whole box, per target (`grid`); writes docs/tuning_grid.md.

The centre is, per target, the lowest gain set `make tune-optimum` found (``--optimum``,
default results/tune-optimum), else the tuner's pick (``--picks``), else the initial gains.
Every grid point runs at the judge's first substep count (docs/benchmark.md#the-judge); what
the page shows: docs/tuning.md#how-low-can-the-judge-go-make-tune-optimum.
"""

import json
import os
import sys
import time

from flexarm_jax.host import use_all_cores


def _centre(target, args):
    """(gains dict, where it came from) of the grid's centre."""
    path = os.path.join(args.optimum, f"optimum_{target}.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)["best"]["gains"], f"the lowest in {path}"
    path = os.path.join(args.picks, f"tuned_{target}.json")
    if os.path.exists(path):
        with open(path) as f:
            return json.load(f)["gains"], f"the tuner's pick {path}"
    return None, "the initial gains"


def parser():
    from flexarm_jax.cli_common import Parser, add_devices_option, int_at_least, positive_float
    from flexarm_jax.tuning.targets import target_names

    p = Parser(prog="judge_grid.py", description=__doc__.split("\n")[0])
    p.add_argument("--config", default=None, metavar="FILE.toml", help="tuning settings")
    p.add_argument("--target", action="append", default=None, choices=target_names(), help="(pid)")
    p.add_argument(
        "--points", type=int_at_least("--points", 2), default=21, help="per free gain (21)"
    )
    p.add_argument(
        "--half-width",
        type=positive_float("--half-width"),
        default=1.0,
        help="log units either side (1)",
    )
    p.add_argument(
        "--levels", type=int_at_least("--levels", 1), default=2, help="each one step of the last"
    )
    p.add_argument("--optimum", default="results/tune-optimum", help="optimum_<target>.json")
    p.add_argument("--picks", default="results/tune", help="folder of tuned_<target>.json")
    p.add_argument(
        "--box",
        type=int_at_least("--box", 0),
        default=0,
        help="points per gain of a grid over the whole box (0: none)",
    )
    p.add_argument(
        "--basins", type=int_at_least("--basins", 1), default=4, help="box: basins gridded finer"
    )
    p.add_argument(
        "--basin-points",
        type=int_at_least("--basin-points", 2),
        default=11,
        help="per gain in a basin (11)",
    )
    p.add_argument("--below", type=float, default=None, help="box grid: count points <= this")
    p.add_argument(
        "--knife-edge",
        type=int_at_least("--knife-edge", 0),
        default=16,
        help="box grid: the judged points <= below checked (16)",
    )
    add_devices_option(p, "XLA CPU devices")
    p.add_argument("--doc", default="docs/tuning_grid.md")
    return p


def main(argv=None) -> int:
    from flexarm_jax.cli_common import CLIError

    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = parser().parse_args(argv)
    except CLIError as exc:
        print(f"judge_grid.py: error: {exc}", file=sys.stderr)
        return 2
    use_all_cores(args.devices)  # before JAX starts its backend

    from grid import (
        SAMPLES,
        box_bound,
        box_markdown,
        grid_check,
        grid_markdown,
        knife_edge,
        knife_edge_markdown,
    )
    from optimum import write_page

    from flexarm_jax.sharding import resolve_mesh
    from flexarm_jax.tuning import ConfigError, Run, load_config

    try:
        config = load_config(args.config, {"targets": args.target or ["pid"]})
    except ConfigError as exc:
        print(f"judge_grid.py: error: {exc}", file=sys.stderr)
        return 2
    mesh = resolve_mesh("auto")
    t0 = time.perf_counter()
    parts = []
    for target in config.targets:
        run = Run(config, target, 0, mesh=mesh, log=lambda s: None)
        gains, source = _centre(target, args)
        centre = run.space.encode(gains)
        try:
            levels = grid_check(
                run, centre, points=args.points, half_width=args.half_width, levels=args.levels
            )
        except ValueError as exc:
            print(f"judge_grid.py: error: {exc}", file=sys.stderr)
            return 2
        for r in levels:
            print(
                f"[{target}] level {r['level']}: {r['points']} points, lowest at S = "
                f"{r['substeps']} {r['lower_bound']:.6g}, best judged {r['score']:.6g} "
                f"({r['wall_s']:.0f} s)",
                flush=True,
            )
        named = {k: v for k, v in run.space.gains_dict(centre).items() if k in run.space.free}
        parts += [f"Centre: {source}.", "", grid_markdown(target, named, levels), ""]
        if args.box:
            try:
                box = box_bound(
                    run,
                    points=args.box,
                    below=args.below,
                    basins=args.basins,
                    basin_points=args.basin_points,
                    log=lambda s: print(s, flush=True),
                )
            except ValueError as exc:
                print(f"judge_grid.py: error: {exc}", file=sys.stderr)
                return 2
            print(f"[{target}] whole box: lowest {box['lowest']:.6g}", flush=True)
            parts += [box_markdown(target, box), ""]
            sets = box["judged_below_sets"][: args.knife_edge]
            if sets:
                # the tuner's pick as the last row, when there is one: the margin's choice
                pick = os.path.join(args.picks, f"tuned_{target}.json")
                if os.path.exists(pick):
                    with open(pick) as f:
                        tuned = json.load(f)
                    if "judge" in tuned:
                        theta = run.space.encode(tuned["gains"])
                        sets.append({"score": tuned["judge"]["score"], "theta": theta, "pick": 1})
                rows = knife_edge(run, [s["theta"] for s in sets])
                for r, s in zip(rows, sets, strict=True):
                    r["score"], r["label"] = s["score"], "the tuner's pick: " if "pick" in s else ""
                spread = 100 * config.margin.spread
                n = SAMPLES
                parts += [
                    f"How the {len(box['judged_below_sets'][: args.knife_edge])} lowest of them"
                    " fare when the model or the plant moves"
                    " a little (`grid.knife_edge`): the benchmark in float32 at the judge's"
                    " first substep count, in float64 at S = 20 and 10, and as the margin score"
                    f" runs it (float32, S = {config.margin.substeps}); the margin score's"
                    f" jittered plant copies (mass, c, J and Coulomb friction within +-{spread:g}"
                    f" %) of run seeds 0-{rows[0]['copy_seeds'] - 1} at the judge's first count"
                    " in float64; for how many of those seeds the margin score itself passes"
                    " the gain set (no diverged run: the tuner could rank it);"
                    f" and {n} gain sets with every free log-gain off by"
                    f" N(0, {rows[0]['gain_error']:g}^2), judged without the grid."
                    + (
                        f" The last row is the tuner's pick ({pick})." if "pick" in sets[-1] else ""
                    ),
                    "",
                    knife_edge_markdown(run.space, rows),
                    "",
                ]
    body = [
        f"Every point of a grid of {args.points} values per free log-gain, {args.half_width:g}"
        " either side of the centre (clipped to the box), runs the benchmark at the judge's"
        " first substep count in float64 with the exact laws. The judged score is the worse"
        " over the judge's substep counts (and fails on any divergence, the"
        f" {config.judge.grid_points}-ratio grid's"
        " included), so the grid's lowest worst IAE there bounds every grid point's judged"
        " score from below. The best few are then judged in full. Each next level is a grid"
        " one step of the previous wide around its best judged point.",
        "",
        *(
            [
                "With `--box N`, a grid of N points per free log-gain spanning the whole"
                " tuning box follows, searched by branch and bound (`grid.box_bound`):"
                " every point runs the varying-mass run alone (without one: the tracking runs"
                " at the extreme mass ratios) at the judge's first substep count, whose IAE"
                " bounds its worst IAE from below, and the points get the"
                " other runs in increasing order of that bound while it is at most 1.5x the"
                " lowest worst IAE found or at most `--below`. So the lowest, the points"
                " within 1.5x of it and those at most `--below` are the grid's exact ones."
                f" Then the {args.basins} best distinct basins (grid points at least two"
                " steps apart) within 1.5x of that lowest are gridded finer, one box step"
                " either side, and run the same way (to the lowest, and every point at most"
                " `--below`). Counts of points are of distinct points over all the grids."
                " A grid bounds its points only: between them, and outside the basins' grids,"
                " the judged score can be lower.",
                "",
            ]
            if args.box
            else []
        ),
        *parts,
    ]
    title = "A full grid around the lowest judged gains"
    write_page(args.doc, "tune-grid", "optimize/studies/judge_grid.py", argv, t0, title, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
