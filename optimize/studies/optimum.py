"""How low can the judge go? CMA-ES directly on the judge's score, as a reference.

Not a tuning method: every evaluation is the judge's own float64 runs (the benchmark at each
of its substep counts, exact laws; docs/benchmark.md#the-judge), far dearer than the margin
score the tuner ranks by, and it has no margin (it ends on the knife edge the margin keeps
away from). What it tells is how far a tuner's pick is from the best judged score that a long
search on the judge itself finds, and whether an absolute target is reachable at all under
this judge (docs/tuning.md#how-low-can-the-judge-go-make-tune-optimum).

Per target, ``starts`` CMA-ES runs (pycma, unit log-box coordinates, like the tuner's):
start 0 from a given gain set (the tuner's pick, when there is one; else the controller's
initial gains), the others from uniform random points of the box. Each ends with its start
and the best distinct gain sets it visited judged in full (the mass-ratio grid included), so
its result is never judged above its start. `optimum_markdown` writes the table of
``docs/tuning_optimum.md`` (``make tune-optimum``: `judge_optimum.py`).

The exhaustive counterparts (grids around a gain set and over the whole box, and the
knife-edge checks: ``make tune-grid``) are in `grid`.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from flexarm_jax.tuning import Budget, Run
from flexarm_jax.tuning.evaluate import distinct_best
from flexarm_jax.tuning.judge import judge_runs
from flexarm_jax.tuning.search import new_cma
from flexarm_jax.tuning.targets import target_label


@dataclasses.dataclass(frozen=True)
class OptimumSettings:
    """starts: CMA-ES runs per target; generations each; popsize; sigma0 (fraction of the
    box) of the random starts, local_sigma0 of a given start; finalists: gain sets judged
    with the grid at the end of a start (the start and the best distinct visited ones); seed:
    of the random starts and of CMA-ES."""

    starts: int = 3
    generations: int = 120
    popsize: int = 24
    sigma0: float = 0.3
    local_sigma0: float = 0.02
    finalists: int = 4
    seed: int = 0

    def __post_init__(self):
        for name in ("starts", "generations", "popsize", "finalists"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"optimum {name} must be an integer >= 1; got {v!r}")
        for name in ("sigma0", "local_sigma0"):
            v = getattr(self, name)
            if not 0.0 < v <= 1.0:
                raise ValueError(f"optimum {name} must be in (0, 1]; got {v!r}")


def cma_on_judge(run: Run, x0, sigma0, settings: OptimumSettings, seed, label, log=print) -> dict:
    """One CMA-ES run on the judge score (no grid) from theta ``x0`` (evaluated in the first
    generation); then ``x0`` and the best distinct visited gain sets, ``settings.finalists``
    in all, are judged in full and the best of them is returned (passing ones first: a
    failed score carries the penalty), with the run's evaluations, runs and wall time."""
    space = run.space
    x0 = space.clip(np.asarray(x0, float))
    es = new_cma(space, x0, sigma0, settings.popsize, seed + 1)
    es.inject([es.mean])  # x0 itself is in the first generation
    budget, t0 = Budget(), time.perf_counter()
    thetas, scores = [], []
    for gen in range(settings.generations):
        xs = np.asarray(es.ask())
        batch = space.from_unit(xs)
        f = [j["score"] for j in run.judge(batch, budget, grid=False)]
        es.tell(list(xs), f)
        thetas += list(batch)
        scores += f
        if gen % 10 == 9 or gen == settings.generations - 1:
            log(
                f"[{run.target}] {label}: generation {gen + 1}, best judged (no grid) "
                f"{min(scores):.5g}, {time.perf_counter() - t0:.0f} s"
            )
    # the start first (a score below every judged one, which are >= 0), then the best
    # distinct visited ones
    thetas = np.concatenate([x0[None], np.array(thetas)])
    pool = distinct_best(thetas, np.array([-1.0, *scores]), settings.finalists)
    final = run.judge(thetas[pool], budget)
    best = min(final, key=lambda j: j["score"])
    return {
        "start": label,
        "score": best["score"],
        "passed": best["passed"],
        "gains": best["gains"],
        "start_score": final[0]["score"],
        "evaluations": len(scores),
        "runs": budget.total,
        "wall_s": time.perf_counter() - t0,
    }


def judge_optimum(config, target, settings: OptimumSettings, *, x0=None, mesh=None, log=print):
    """``settings.starts`` CMA-ES runs on the judge for ``target`` (start 0 from theta ``x0``,
    default the initial gains, with ``local_sigma0``; the others from random points with
    ``sigma0``). Returns {"target", "starts": [per-start result], "best": the lowest,
    "given": ``x0`` judged in full (None without ``x0``)}."""
    run = Run(config, target, settings.seed, mesh=mesh, log=log)
    rng = np.random.default_rng([settings.seed, 4242])
    space = run.space
    out = []
    for i in range(settings.starts):
        if i == 0 and x0 is not None:
            start, label, sigma = space.clip(x0), "given gains", settings.local_sigma0
        elif i == 0:
            start, label, sigma = space.encode(), "initial gains", settings.sigma0
        else:
            start, label = space.from_unit(rng.random(space.dim)), f"random {i}"
            sigma = settings.sigma0
        out.append(cma_on_judge(run, start, sigma, settings, settings.seed + 100 * i, label, log))
    best = min(out, key=lambda r: r["score"])
    res = {"target": target, "starts": out, "best": best, "given": None}
    if x0 is not None:  # the given gain set itself under the same judge
        (j,) = run.judge(space.clip(x0)[None], Budget())
        res["given"] = {"score": j["score"], "passed": j["passed"], "gains": j["gains"]}
    return res


def evaluations_runs(config, settings: OptimumSettings, n_cases: int) -> int:
    """Runs of one start: generations x popsize judge evaluations without the grid, then
    the finalists with it."""
    no_grid = dataclasses.replace(config.judge, grid_points=0)
    return judge_runs(settings.generations * settings.popsize, no_grid, n_cases) + judge_runs(
        settings.finalists, config.judge, n_cases
    )


def optimum_markdown(results: list[dict]) -> str:
    """Per target: each start's best passing judged score, the lowest, and the given gain
    set (the tuner's pick) judged the same way, against it."""
    rows = [
        "| target | start | judged worst IAE (rad s) | passed | judge evaluations | runs | "
        "wall s | gains |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for res in results:
        for r in res["starts"]:
            g = ", ".join(f"{k} = {v:.4g}" for k, v in r["gains"].items())
            rows.append(
                f"| {target_label(res['target'])} | {r['start']} | {r['score']:.5g} | "
                f"{'yes' if r['passed'] else '**no**'} | {r['evaluations']} | {r['runs']} | "
                f"{r['wall_s']:.0f} | {g} |"
            )
    summary = [
        "| target | lowest judged worst IAE found on the judge | tuner's pick | pick / lowest |",
        "|---|---|---|---|",
    ]
    for res in results:
        t, low = res["target"], res["best"]["score"]
        pick = (res.get("given") or {}).get("score")
        cells = ("-", "-") if pick is None else (f"{pick:.5g}", "-")
        if pick is not None and low > 0:
            cells = (cells[0], f"{pick / low:.3f}")
        summary.append(f"| {target_label(t)} | {low:.5g} | {cells[0]} | {cells[1]} |")
    return "\n".join(summary) + "\n\n" + "\n".join(rows)


def write_page(path, make_target: str, script: str, argv, t0: float, title: str, body: list):
    """Write the Markdown page of ``script`` (run as ``make_target`` with ``argv``, started at
    ``perf_counter`` time ``t0``): its header, ``title`` and the ``body`` lines."""
    from flexarm_jax.io import write_text_atomic

    cmd = f"python {script} " + " ".join(argv)
    text = [
        f"<!-- written by `make {make_target}` ({script}); do not edit by hand -->",
        f"# {title}",
        "",
        f"Command: `{cmd.strip()}`; written {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}"
        f" ({time.perf_counter() - t0:.0f} s for the targets run now).",
        "",
        *body,
    ]
    write_text_atomic(path, "\n".join(text))
    print(f"wrote {path} ({time.perf_counter() - t0:.0f} s)", flush=True)
