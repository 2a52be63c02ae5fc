#!/usr/bin/env python
"""`make tune-optimum`: CMA-ES directly on the judge, per target, as a reference for how low
the judge can go (`optimum`); writes docs/tuning_optimum.md.

Start 0 polishes the tuner's pick (``--picks``, default results/tune from ``make tune``) under
the judge (docs/benchmark.md#the-judge); the other starts come from random points of the box.
Each finished target is saved in ``--out`` (a rerun reuses it if it was made with the same
settings, given gains and code; delete the folder to start over). What the page shows:
docs/tuning.md#how-low-can-the-judge-go-make-tune-optimum.
"""

import dataclasses
import json
import os
import sys
import time

from flexarm_jax.host import use_all_cores

STUDIES = os.path.dirname(os.path.abspath(__file__))


def parser():
    from flexarm_jax.cli_common import Parser, add_devices_option, int_at_least, positive_float
    from flexarm_jax.tuning.targets import target_names

    p = Parser(prog="judge_optimum.py", description=__doc__.split("\n")[0])
    p.add_argument("--config", default=None, metavar="FILE.toml", help="tuning settings")
    p.add_argument(
        "--target", action="append", default=None, choices=target_names(), help="only this one"
    )
    p.add_argument(
        "--starts", type=int_at_least("--starts", 1), default=None, help="per target (3)"
    )
    p.add_argument(
        "--generations", type=int_at_least("--generations", 1), default=None, help="(120)"
    )
    p.add_argument("--popsize", type=int_at_least("--popsize", 2), default=None, help="(24)")
    p.add_argument(
        "--duration", type=positive_float("--duration"), default=None, help="scenario length, s"
    )
    p.add_argument("--picks", default="results/tune", help="folder of tuned_<target>.json")
    p.add_argument("--out", default="results/tune-optimum")
    p.add_argument("--doc", default="docs/tuning_optimum.md")
    add_devices_option(p, "XLA CPU devices")
    return p


def main(argv=None) -> int:
    from flexarm_jax.cli_common import CLIError

    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = parser().parse_args(argv)
    except CLIError as exc:
        print(f"judge_optimum.py: error: {exc}", file=sys.stderr)
        return 2
    use_all_cores(args.devices)  # before JAX starts its backend

    from optimum import OptimumSettings, judge_optimum, optimum_markdown, write_page

    from flexarm_jax.io import write_json_atomic
    from flexarm_jax.provenance import provenance, sources_hash
    from flexarm_jax.sharding import resolve_mesh
    from flexarm_jax.tuning import ConfigError, load_config

    over = {"targets": list(dict.fromkeys(args.target))} if args.target else {}
    if args.duration is not None:
        over["benchmark"] = {"duration": args.duration}
    try:
        config = load_config(args.config, over)
        chosen = {"starts": args.starts, "generations": args.generations, "popsize": args.popsize}
        settings = OptimumSettings(**{k: v for k, v in chosen.items() if v is not None})
    except (ConfigError, ValueError) as exc:
        print(f"judge_optimum.py: error: {exc}", file=sys.stderr)
        return 2
    mesh = resolve_mesh("auto")
    os.makedirs(args.out, exist_ok=True)
    t0 = time.perf_counter()
    results = []
    for target in config.targets:
        pick_path = os.path.join(args.picks, f"tuned_{target}.json")
        x0 = None
        if os.path.exists(pick_path):
            with open(pick_path) as f:
                pick = json.load(f)
            x0 = config.gains[target].encode(pick["gains"])
        path = os.path.join(args.out, f"optimum_{target}.json")
        # what the result depends on: reused only if all of it is the same (as JSON reads back)
        made_with = {
            "settings": {k: v for k, v in config.to_dict().items() if k not in ("targets", "seed")},
            "optimum": dataclasses.asdict(settings),
            "given": None if x0 is None else [float(v) for v in x0],
            "provenance": provenance(),
            "study_sources": sources_hash(STUDIES, ["optimum.py"]),
        }
        made_with = json.loads(json.dumps(made_with))
        res = None
        if os.path.exists(path):
            with open(path) as f:
                res = json.load(f)
            if res.get("made_with") == made_with:
                print(f"[{target}] done (from {path})", flush=True)
            else:
                print(
                    f"[{target}] {path} was made with other settings, given gains or code: "
                    "running it again",
                    flush=True,
                )
                res = None
        if res is None:
            res = judge_optimum(
                config, target, settings, x0=x0, mesh=mesh, log=lambda s: print(s, flush=True)
            )
            res["made_with"] = made_with
            write_json_atomic(path, res)
        results.append(res)
    substeps = " and S = ".join(map(str, config.judge.substeps))
    body = [
        f"CMA-ES (popsize {settings.popsize}, {settings.generations} generations per start)"
        " run directly on the judge's score (float64, exact laws, the worse of"
        f" S = {substeps} on the benchmark runs); each start's own start and its best"
        f" distinct visited gain sets, {settings.finalists} in all, are then judged with the"
        f" {config.judge.grid_points}-ratio grid, and its result is the best judged of"
        " them (never above its start). Start *given gains* polishes the tuner's pick"
        f" (`{args.picks}`) with a small step; the *random* starts begin anywhere in the box."
        " This is a reference, not a tuning method: it has no margin (its results sit on the"
        " knife edge the margin score keeps the tuner away from) and its evaluations are the"
        " judge's own float64 runs, which the tuner's budget cannot afford. Lower is better;"
        " *pick / lowest* is how far the tuner's judged pick (judged again here) is from the"
        " lowest score found here.",
        "",
        optimum_markdown(results),
        "",
    ]
    title = "How low can the judge go?"
    write_page(args.doc, "tune-optimum", "optimize/studies/judge_optimum.py", argv, t0, title, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
