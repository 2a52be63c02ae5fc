"""How low can the judge go on a grid? (``make tune-grid``; `optimum` is the search.)

`grid_check` grids the free log-gains around one gain set, every point run at the judge's
first substep count (float64, exact laws; docs/benchmark.md#the-judge). The judged score is
the worse over the judge's substep counts, so the grid's lowest score at that count bounds
from below every grid point's judged score: nothing on the grid can be judged lower.
`box_bound` grids the whole tuning box by branch and bound (`grid_minimum`), then the best
basins finer; `knife_edge` checks how given gain sets fare when the model or the plant moves
a little. Every function reads a `flexarm_jax.tuning.Run` (the benchmark runs, the settings,
the devices). The page is ``docs/tuning_grid.md`` (`judge_grid.py`); what it shows:
docs/tuning.md#how-low-can-the-judge-go-make-tune-optimum.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from flexarm_jax.tuning import Budget, Model, Run, evaluate, judge, worst_score
from flexarm_jax.tuning.evaluate import (
    DIVERGED_PENALTY,
    SCORE_METRICS,
    distinct_best,
    worst_parts,
)
from flexarm_jax.tuning.screen import first_round_cases
from flexarm_jax.tuning.targets import target_label

MAX_GRID = 10**6  # points of a grid around a gain set at most
MAX_BOX = 10**7  # points of the whole-box grid at most


SAMPLES = 32  # perturbed copies of a gain set per error size (`gain_sensitivity`)


def gain_sensitivity(space, theta, cases, cfg, rng, sizes, *, vmax, duration, mesh, budget=None):
    """`judge` (without the grid) of `SAMPLES` copies of ``theta`` whose free
    log-gains are each off by N(0, size^2), for each of ``sizes`` (0.01: about
    1 % gain error). Per size: the judged worst IAE's quantiles over the passing copies and
    the fraction that failed. The draws come from ``rng``."""
    n = SAMPLES
    if not sizes:
        return []
    no_grid = dataclasses.replace(cfg, grid_points=0)
    kw = {"vmax": vmax, "duration": duration, "mesh": mesh, "stage": "sensitivity"}
    kw |= {"grid_range": (1.0, 1.0)}
    out = []
    for size in sizes:
        errors = size * rng.standard_normal((n, space.dim))  # of the log-gains, not of theta
        thetas = space.clip(np.asarray(theta, float) + space.from_log_gains(errors))
        judged = judge(space, thetas, cases, no_grid, budget=budget or Budget(), **kw)
        ok = np.array([j["worst_iae"] for j in judged if j["passed"]])
        q = np.quantile(ok, [0.1, 0.5, 0.9]).tolist() if ok.size else [None] * 3
        out.append(
            {
                "size": float(size),
                "samples": n,
                "diverged_fraction": 1.0 - ok.size / n,
                "p10": q[0],
                "median": q[1],
                "p90": q[2],
            }
        )
    return out


def grid_check(run: Run, center, *, points: int, half_width: float, levels: int = 2, finalists=5):
    """Grids of ``points`` per free log-gain, ``half_width`` (log units) either side of
    ``center`` (clipped to the box), each next level one step of the previous wide around its
    best judged point. Per level: the grid's lowest worst IAE at the judge's first substep
    count (float64: a lower bound of every grid point's judged score), how many points pass
    the benchmark there, and the ``finalists`` best judged in full (grid included)."""
    if points < 2 or levels < 1 or half_width <= 0:
        raise ValueError(
            f"grid needs points >= 2, levels >= 1 and half_width > 0; "
            f"got {points}, {levels}, {half_width}"
        )
    space, cfg = run.space, run.config.judge
    if points**space.dim > MAX_GRID:
        raise ValueError(
            f"a grid of {points}^{space.dim} = {points**space.dim} points is over {MAX_GRID}; "
            "use fewer points"
        )
    model = Model(substeps=cfg.substeps[0], x64=True, vmax=run.kw["vmax"])
    c, hw, out = space.clip(np.asarray(center, float)), float(half_width), []
    for level in range(levels):
        ax = np.linspace(-hw, hw, points)
        axes = np.meshgrid(*[ax] * space.dim, indexing="ij")
        grid = np.unique(space.clip(c + np.stack(axes, -1).reshape(-1, space.dim)), axis=0)
        budget, t0 = Budget(), time.perf_counter()
        m = evaluate(
            space,
            grid,
            run.cases,
            model,
            duration=run.kw["duration"],
            mesh=run.kw["mesh"],
            budget=budget,
            stage="grid",
            metrics=SCORE_METRICS,
        )
        s = worst_score(m)
        best = np.argsort(s, kind="stable")[:finalists]
        judged = run.judge(grid[best], budget)
        pick = min(judged, key=lambda j: j["score"])
        out.append(
            {
                "level": level + 1,
                "points": len(grid),
                "half_width": hw,
                "step": 2 * hw / (points - 1),
                "substeps": cfg.substeps[0],
                "passing": int(np.sum(s < DIVERGED_PENALTY)),
                "lower_bound": float(s.min()),
                "score": pick["score"],
                "passed": pick["passed"],
                "gains": pick["gains"],
                "runs": budget.total,
                "wall_s": time.perf_counter() - t0,
            }
        )
        c, hw = space.encode(pick["gains"]), 2 * hw / (points - 1)
    return out


def grid_minimum(
    run: Run,
    grid,
    model,
    budget,
    *,
    keep=-np.inf,
    ratio=1.0,
    batch=8192,
    chunk=1024,
    first=None,
    log=None,
):
    """Branch and bound over the gain sets ``grid`` (theta rows): every one first runs the
    varying-mass run alone (without one: the tracking runs at the extreme mass ratios;
    ``first``: other benchmark cases instead), whose worst IAE bounds its worst over all runs
    from below; then, in increasing order of that bound, the
    other benchmark runs, ``chunk`` points per call, while the bound is at most ``ratio``
    times the lowest worst IAE found or at most ``keep``. Returns (lower bound per point,
    worst IAE per point (inf where not run in full), how many were run in full). Every point
    whose worst IAE is at most that threshold was run in full: the minimum is the grid's
    exact one, and so is the set of points at most ``keep`` or ``ratio`` x the minimum."""
    first = tuple(first or first_round_cases(run.cases))
    rest = tuple(c for c in run.cases if c not in first)
    kw = {"duration": run.kw["duration"], "mesh": run.kw["mesh"], "metrics": SCORE_METRICS}
    kw |= {"budget": budget, "stage": "box"}
    t0, w1, d1 = time.perf_counter(), np.empty(len(grid)), np.zeros(len(grid), bool)
    for i in range(0, len(grid), batch):
        m = evaluate(run.space, grid[i : i + batch], first, model, **kw)
        w1[i : i + batch], d1[i : i + batch] = worst_parts(m)
        if log:
            n = min(i + batch, len(grid))
            log(
                f"[{run.target}] box grid: {n}/{len(grid)} points, {time.perf_counter() - t0:.0f} s"
            )
    lower = w1 + DIVERGED_PENALTY * d1
    order = np.argsort(lower, kind="stable")
    worst, best, done = np.full(len(grid), np.inf), np.inf, 0
    while done < len(order) and lower[order[done]] <= max(ratio * best, keep):
        idx = order[done : done + chunk]
        if rest:
            w2, d2 = worst_parts(evaluate(run.space, grid[idx], rest, model, **kw))
            worst[idx] = np.maximum(w1[idx], w2) + DIVERGED_PENALTY * (d1[idx] | d2)
        else:
            worst[idx] = lower[idx]
        best, done = min(best, float(worst[idx].min())), done + len(idx)
    return lower, worst, done


def box_bound(
    run: Run,
    *,
    points: int,
    below=None,
    basins=4,
    basin_ratio=1.5,
    basin_points=11,
    judged=64,
    log=print,
) -> dict:
    """The lowest worst IAE over the whole log-gain box, on grids at the judge's first
    substep count (float64, exact laws; `grid_minimum`, exact on each grid): first
    ``points`` per free gain over the box; then, around each of the ``basins`` best grid
    points at least two steps apart whose worst IAE is within ``basin_ratio`` of the lowest,
    ``basin_points`` per gain one box step either side. Counts the distinct points at most
    ``below`` (exactly: every point of every grid that could be was run in full); judges in
    full (grid included) the lowest point of every grid and the ``judged`` lowest of those
    at most ``below``, and counts how many of those pass the judge."""
    space, cfg = run.space, run.config.judge
    if points < 2 or points**space.dim > MAX_BOX or basin_points < 2:
        raise ValueError(
            f"box grid needs points >= 2 with points^dim <= {MAX_BOX}, and basin points >= 2; "
            f"got {points} and {basin_points}"
        )
    model = Model(substeps=cfg.substeps[0], x64=True, vmax=run.kw["vmax"])
    axes = [
        np.linspace(lo, hi, points) for lo, hi in zip(space.log_lower, space.log_upper, strict=True)
    ]
    step = np.array([a[1] - a[0] for a in axes])
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, space.dim)
    budget, t0 = Budget(), time.perf_counter()
    limit = -np.inf if below is None else below
    kw = {"keep": limit, "ratio": basin_ratio}
    lower, worst, done = grid_minimum(run, grid, model, budget, log=log, **kw)
    box_min = float(worst.min())
    close = np.nonzero(worst <= basin_ratio * box_min)[0]  # all of them were run in full
    centres = close[distinct_best(grid[close] / step, worst[close], basins, 2.0)]
    lowest_of = [(box_min, grid[int(np.argmin(worst))])]
    # every point run in full, once (basin grids share points with the box grid and with
    # each other, up to rounding): its worst IAE by its rounded log-gains
    seen = {}

    def record(thetas, w):
        for t, v in zip(thetas[np.isfinite(w)], w[np.isfinite(w)], strict=True):
            seen.setdefault(tuple(np.round(t, 9)), (float(v), t))

    record(grid, worst)
    basin_rows = []
    for c in centres:
        ax = [np.linspace(-h, h, basin_points) for h in step]
        local = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, space.dim)
        local = np.unique(space.clip(grid[c] + local), axis=0)
        _, w, d = grid_minimum(run, local, model, budget, keep=limit)
        record(local, w)
        k = int(np.argmin(w))
        lowest_of.append((float(w[k]), local[k]))
        basin_rows.append(
            {
                "centre": {k: v for k, v in space.gains_dict(grid[c]).items() if k in space.free},
                "centre_worst": float(worst[c]),
                "points": len(local),
                "fully_run": int(d),
                "lowest": float(w[k]),
            }
        )
        log(f"[{run.target}] basin {len(basin_rows)}: {worst[c]:.5g} -> {w[k]:.5g}")
    under = sorted((v for v in seen.values() if v[0] <= limit), key=lambda v: v[0])
    lowest = min(f[0] for f in lowest_of)
    # each grid's lowest, then the ``judged`` lowest under ``below`` (each gain set once)
    chosen = {}
    for _, t in lowest_of + under[:judged]:
        chosen.setdefault(tuple(np.round(t, 9)), t)
    res = run.judge(np.array(list(chosen.values())), budget)
    pick = min(res, key=lambda j: j["score"])
    good = sorted((j for j in res if j["passed"] and j["score"] <= limit), key=lambda j: j["score"])
    return {
        "points": len(grid),
        "per_gain": points,
        "step": step.tolist(),
        "substeps": cfg.substeps[0],
        "first": [c.label for c in first_round_cases(run.cases)],
        "passing_first": int(np.sum(lower < DIVERGED_PENALTY)),
        "fully_run": int(done),
        "box_lowest": box_min,
        "basins": basin_rows,
        "basin_ratio": basin_ratio,
        "basin_step": (2 * step / (basin_points - 1)).tolist(),
        "lowest": lowest,
        "below": below,
        "n_below": None if below is None else len(under),
        "judged": len(res),
        "judged_max": judged,
        "judged_passed": sum(j["passed"] for j in res),
        "judged_below": None if below is None else len(good),
        "judged_below_sets": [{"score": j["score"], "theta": list(j["theta"])} for j in good],
        "grid_points": cfg.grid_points,
        "score": pick["score"],
        "passed": pick["passed"],
        "gains": pick["gains"],
        "runs": budget.total,
        "wall_s": time.perf_counter() - t0,
    }


def knife_edge(run: Run, thetas, *, copy_seeds: int = 6, gain_error: float = 0.003) -> list[dict]:
    """How gain sets (theta rows) that pass the judge fare when the model or the plant moves a
    little. Per gain set, whether the benchmark diverges: in float32 at the judge's first
    substep count, in float64 at S = 20 and S = 10, and as the margin score runs it (float32
    at ``[margin] substeps``); on how many of ``copy_seeds`` run seeds' jittered plant copies
    (the margin score's copies: mass, c, J, Coulomb friction within +-``[margin] spread``)
    it diverges, at the judge's first count in float64; for how many of those seeds the
    margin score passes it (no diverged run: the tuner could rank it); and
    the fraction of gain sets whose free log-gains are off by N(0, ``gain_error``^2) that fail
    the judge (`gain_sensitivity`, without the grid)."""
    cfg, kw0, space = run.config, run.kw, run.space
    thetas = np.atleast_2d(np.asarray(thetas, float))
    first = cfg.judge.substeps[0]
    kw = {"duration": kw0["duration"], "mesh": kw0["mesh"], "metrics": SCORE_METRICS}
    out = [{"theta": list(map(float, t)), "models": {}} for t in thetas]
    variants = ((first, False), (20, True), (10, True), (cfg.margin.substeps, False))
    for s, x64 in dict.fromkeys(variants):  # each model once
        m = evaluate(space, thetas, run.cases, Model(substeps=s, x64=x64, vmax=kw0["vmax"]), **kw)
        for o, d in zip(out, m.diverged.any(axis=1), strict=True):
            o["models"][f"S = {s}, {'float64' if x64 else 'float32'}"] = bool(d)
    # the margin score of run seed k (its jittered copies follow the benchmark runs)
    objectives = [
        Run(cfg, run.target, k, mesh=kw0["mesh"], log=run.log).objective for k in range(copy_seeds)
    ]
    copies = sum((o.coarse[len(run.cases) :] for o in objectives), ())
    per_seed = np.zeros((len(thetas), copy_seeds), bool)
    if copies:
        model = Model(substeps=first, x64=True, vmax=kw0["vmax"])
        m = evaluate(space, thetas, copies, model, **kw)
        per_seed = m.diverged.reshape(len(thetas), copy_seeds, -1).any(axis=2)
    # the margin score each of those run seeds gives them (the tuner's ranking)
    margin_ok = np.zeros(len(thetas), int)
    for objective in objectives:
        margin_ok += objective(thetas, Budget(), "knife-edge") < DIVERGED_PENALTY
    sens_cfg = cfg.judge
    for i, o in enumerate(out):
        o["copy_seeds"], o["copy_seeds_diverged"] = copy_seeds, int(per_seed[i].sum())
        o["margin_passed_seeds"] = int(margin_ok[i])
        (sens,) = gain_sensitivity(
            space, thetas[i], run.cases, sens_cfg, run.rng("sensitivity"), (gain_error,), **kw0
        )  # the same draws for every gain set
        o["gain_error"], o["gain_error_failed"] = gain_error, sens["diverged_fraction"]
    return out


def knife_edge_markdown(space, rows: list[dict]) -> str:
    """The table of `knife_edge` (scores from ``rows[i]["score"]``)."""
    if not rows:
        return ""
    models = list(rows[0]["models"])
    head = " | ".join(f"diverges at {m}" for m in models)
    r0 = rows[0]
    lines = [
        f"| gains | judged worst IAE | {head} | copy seeds diverging (of {r0['copy_seeds']}) | "
        f"seeds whose margin score passes it | gain errors {100 * r0['gain_error']:g} %: "
        "failing |",
        "|---|---|" + "---|" * len(models) + "---|---|---|",
    ]
    for r in rows:
        g = ", ".join(
            f"{k} = {v:.4g}"
            for k, v in space.gains_dict(np.array(r["theta"])).items()
            if k in space.free
        )
        yes = " | ".join("yes" if r["models"][m] else "no" for m in models)
        lines.append(
            f"| {r.get('label', '')}{g} | {r['score']:.5g} | {yes} | {r['copy_seeds_diverged']} | "
            f"{r['margin_passed_seeds']} | {100 * r['gain_error_failed']:.0f} % |"
        )
    return "\n".join(lines)


def box_markdown(target: str, r: dict) -> str:
    """The table of one target's `box_bound`."""
    step = ", ".join(f"{x:.3g}" for x in r["step"])
    bstep = ", ".join(f"{x:.3g}" for x in r["basin_step"])
    g = ", ".join(f"{k} = {v:.4g}" for k, v in r["gains"].items())
    rows = [
        f"**{target_label(target)}**: {r['per_gain']} points per free gain over the whole box "
        f"(log steps {step}), {r['points']} points; {r['passing_first']} pass the bounding "
        f"run{'s' if len(r['first']) > 1 else ''} ({', '.join(r['first'])}) at S = "
        f"{r['substeps']}, {r['fully_run']} were run in full. Then each basin: log steps {bstep}.",
        "",
        "| grid | centre | its worst IAE | points | run in full | lowest worst IAE (S = "
        f"{r['substeps']}) |",
        "|---|---|---|---|---|---|",
        f"| whole box | - | - | {r['points']} | {r['fully_run']} | {r['box_lowest']:.6g} |",
    ]
    for i, b in enumerate(r["basins"], 1):
        c = ", ".join(f"{k} = {v:.4g}" for k, v in b["centre"].items())
        rows.append(
            f"| basin {i} | {c} | {b['centre_worst']:.6g} | {b['points']} | {b['fully_run']} | "
            f"{b['lowest']:.6g} |"
        )
    below, which = "", "each grid's lowest point"
    if r["below"] is not None:
        below = f" Points with a worst IAE at most {r['below']:g} at S = {r['substeps']}: "
        below += f"**{r['n_below']}**."
        which += f" and the lowest (at most {r['judged_max']}) of those at most {r['below']:g}"
        below_passed = (
            f"; **{r['judged_below']}** of them pass it with a judged worst IAE at most "
            f"{r['below']:g}"
        )
    else:
        below_passed = ""
    rows += [
        "",
        f"Lowest worst IAE on these grids at S = {r['substeps']}: **{r['lowest']:.6g}**.{below} "
        f"Judged in full (the worse of the judge's substep counts and the {r['grid_points']}-ratio "
        "grid): "
        f"{which}, {r['judged']} gain sets, {r['judged_passed']} pass the judge{below_passed}. "
        f"Best judged: **{r['score']:.6g}** ({'passed' if r['passed'] else 'failed'}), {g}. "
        f"{r['runs']} runs, {r['wall_s']:.0f} s.",
    ]
    return "\n".join(rows)


def grid_markdown(target: str, center: dict, levels: list[dict]) -> str:
    """The table of one target's `grid_check`."""
    g0 = ", ".join(f"{k} = {v:.4g}" for k, v in center.items())
    rows = [
        f"**{target_label(target)}**, centre {g0}:",
        "",
        "| level | grid points | half width (log) | step (log) | passing at S | lowest worst IAE "
        "at S (bound) | best judged (grid included) | passed | runs | wall s | its gains |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in levels:
        g = ", ".join(f"{k} = {v:.4g}" for k, v in r["gains"].items())
        rows.append(
            f"| {r['level']} | {r['points']} | {r['half_width']:.3g} | {r['step']:.3g} | "
            f"{r['passing']} (S = {r['substeps']}) | {r['lower_bound']:.6g} | {r['score']:.6g} | "
            f"{'yes' if r['passed'] else '**no**'} | {r['runs']} | {r['wall_s']:.0f} | {g} |"
        )
    return "\n".join(rows)
