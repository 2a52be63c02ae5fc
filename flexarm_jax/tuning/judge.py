"""The judge (docs/benchmark.md#the-judge): what every reported score comes from.

float64, exact sign (or the boundary-layer target's own tanh law) and exact stick/slip
friction; the score of a gain set is the worse of its worst benchmark IAE at S = 50 and at
S = 100 substeps; it passes only if no benchmark run diverges at either and no `tracking` run
on the 64-ratio grid in [0.1, 18] diverges at S = 50.
"""

from __future__ import annotations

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
    # the grid: on the benchmark's plant, at the first substep count
    grid = grid_cases(*grid_range, cfg.grid_points, cases[0].plant) if cfg.grid_points else ()
    g = evaluate(space, thetas, grid, models[0], **kw) if grid else None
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
