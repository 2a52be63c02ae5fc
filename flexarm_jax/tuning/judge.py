"""The judge (docs/benchmark.md#the-judge): what every reported score comes from.

float64, exact sign (or the boundary-layer target's own tanh law) and exact stick/slip
friction; the score of a gain set is the worse of its worst benchmark IAE at S = 50 and at
S = 100 substeps; it passes only if no benchmark run diverges at either and no `tracking` run
on the 64-ratio grid in [0.1, 18] diverges at S = 50.

`gain_sensitivity` reports (it selects nothing) how the judged score of a picked gain set
moves when its gains are off by a small relative error, as an implemented controller's are.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .evaluate import (
    DIVERGED_PENALTY,
    SCORE_METRICS,
    Budget,
    Model,
    evaluate,
    evaluate_models,
    grid_cases,
)

SENSITIVITY_SAMPLES = 32  # perturbed copies of the picked gains per error size


def judge(
    space, thetas, cases, cfg, *, grid_range, vmax, duration, mesh, budget: Budget, stage="judge"
):
    """Per gain set a dict: worst IAE per substep count, per-run IAE and divergence, grid
    divergence (``cfg.grid_points`` log-spaced ratios over ``grid_range`` at the first substep
    count), ``passed`` and ``score`` (worst IAE; + DIVERGED_PENALTY when failed)."""
    thetas = np.atleast_2d(thetas)
    kw = {"duration": duration, "mesh": mesh, "budget": budget, "stage": stage}
    kw |= {"metrics": SCORE_METRICS}
    models = [Model(substeps=s, x64=True, vmax=vmax) for s in cfg.substeps]
    per_s = dict(
        zip(cfg.substeps, evaluate_models(space, thetas, cases, models, **kw), strict=True)
    )
    grid = ()
    if cfg.grid_points:  # on the benchmark's plant
        grid = grid_cases(*grid_range, cfg.grid_points, cases[0].plant)
    g = None
    if grid:
        g = evaluate(
            space, thetas, grid, Model(substeps=cfg.substeps[0], x64=True, vmax=vmax), **kw
        )
    out = []
    for i in range(thetas.shape[0]):
        worst = {s: float(np.max(m.iae[i])) for s, m in per_s.items()}
        bench_div = [
            f"{c.label} (S={s})"
            for s, m in per_s.items()
            for j, c in enumerate(cases)
            if m.diverged[i, j]
        ]
        grid_div = [float(c.mass_ratio) for j, c in enumerate(grid) if g.diverged[i, j]]
        ok = not bench_div and not grid_div
        score = max(worst.values())
        out.append(
            {
                "gains": space.gains_dict(thetas[i]),
                "theta": thetas[i].tolist(),
                "worst_iae": score,
                "worst_iae_per_substeps": {str(s): v for s, v in worst.items()},
                "iae": {
                    str(s): {c.label: float(m.iae[i, j]) for j, c in enumerate(cases)}
                    for s, m in per_s.items()
                },
                "diverged": bench_div,
                "grid_diverged": grid_div,
                "grid_iae": [float(v) for v in g.iae[i]] if g is not None else [],
                "grid_mass_ratios": [float(c.mass_ratio) for c in grid],
                "passed": ok,
                "score": score if ok else score + DIVERGED_PENALTY,
            }
        )
    return out


def judge_runs(n_sets: int, cfg, n_cases: int) -> int:
    """Runs `judge` simulates for ``n_sets`` gain sets on ``n_cases`` benchmark runs."""
    return n_sets * (n_cases * len(cfg.substeps) + cfg.grid_points)


def gain_sensitivity(space, theta, cases, cfg, rng, *, vmax, duration, mesh, budget=None):
    """`judge` (without the grid) of `SENSITIVITY_SAMPLES` copies of ``theta`` whose free
    log-gains are each off by N(0, size^2), for each size in ``cfg.sensitivity`` (0.01: about
    1 % gain error). Per size: the judged worst IAE's quantiles over the passing copies and
    the fraction that failed. The draws come from ``rng``."""
    n = SENSITIVITY_SAMPLES
    if not cfg.sensitivity:
        return []
    no_grid = dataclasses.replace(cfg, grid_points=0)
    kw = {"vmax": vmax, "duration": duration, "mesh": mesh, "stage": "sensitivity"}
    kw |= {"grid_range": (1.0, 1.0)}
    out = []
    for size in cfg.sensitivity:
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
