"""Global stage: scrambled Sobol candidates in the log-gain box, scored on the exact law.

Round 1 scores every candidate on the varying-mass run, which sweeps the whole mass range in
one run (on a benchmark without it: the tracking runs at the smallest and largest ratio);
round 2 scores the best ``second_round`` fraction on every benchmark run. The worst IAE over a
subset of runs is a lower bound of the worst over all of them, so round 1 only discards
candidates that are already worse than the survivors.
"""

from __future__ import annotations

import jax
import numpy as np

from .evaluate import (
    DIVERGED_PENALTY,
    SCORE_METRICS,
    Budget,
    Model,
    distinct_best,
    evaluate,
    worst_score,
)
from .targets import GainSpace


def sobol_candidates(space: GainSpace, n: int, rng: np.random.Generator) -> np.ndarray:
    """theta (n, dim): the initial gains, then n - 1 scrambled Sobol points (log-uniform)."""
    from scipy.stats import qmc  # scipy.stats takes ~1 s to import: only when screening

    sampler = qmc.Sobol(space.dim, scramble=True, seed=rng)
    m = int(np.ceil(np.log2(max(n - 1, 1))))
    points = sampler.random_base2(m)[: n - 1] if n > 1 else np.zeros((0, space.dim))
    return np.concatenate([space.encode()[None], space.from_unit(points)])


def first_round_cases(cases) -> tuple:
    """The varying-mass run, or without one the tracking runs at the extreme mass ratios."""
    varying = [c for c in cases if c.scenario == "varying-mass"]
    if varying:
        return tuple(varying[:1])
    tracking = [c for c in cases if c.scenario == "tracking"]
    ends = [min(tracking, key=lambda c: c.mass_ratio), max(tracking, key=lambda c: c.mass_ratio)]
    return tuple(dict.fromkeys(ends)) if tracking else tuple(cases[:1])


def screen(
    space: GainSpace,
    thetas,
    cases,
    cfg,
    *,
    vmax,
    duration,
    mesh,
    budget: Budget,
    log,
    objective=None,
):
    """(kept thetas (k, dim), their worst-case scores on all ``cases``) of the screened set.

    With a `RequirementObjective`, round 1 also drops the candidates that some requirement
    case makes diverge on the first-round runs, and round 2's candidates are ranked by their
    constrained score (every case raced), all in the screen's model."""
    model = Model(substeps=cfg.substeps, vmax=vmax)
    first = first_round_cases(cases)
    rest = tuple(c for c in cases if c not in first)
    kw = {"duration": duration, "mesh": mesh, "budget": budget, "stage": "screen"}
    constrained = hasattr(objective, "constrain")
    kw |= {"metrics": ("iae", "diverged", "rms_voltage") if constrained else SCORE_METRICS}

    def progress(done, total):
        if done == total or done % (8 * 4096) < 4096:
            log(f"  screen: {done}/{total} runs")

    m1 = evaluate(space, thetas, first, model, progress=progress, **kw)
    s1 = worst_score(m1)
    if constrained:  # only the ones that may hold every case go on
        alive = np.nonzero(s1 < DIVERGED_PENALTY)[0]
        s1[alive[objective.diverging(thetas[alive], first, model, budget, "screen")]] = np.inf
    n2 = min(len(thetas), max(cfg.keep, int(np.ceil(cfg.second_round * len(thetas)))))
    top = np.argsort(s1, kind="stable")[:n2]
    m = jax.tree.map(lambda x: x[top], m1)
    if rest:
        m2 = evaluate(space, thetas[top], rest, model, **kw)
        m = jax.tree.map(lambda a, b: np.concatenate([a, b], axis=1), m, m2)
    if constrained:
        scores, _ = objective.constrain(thetas[top], m, model, budget, "screen")
    else:
        scores = worst_score(m)
    keep = distinct_best(thetas[top], scores, cfg.keep)
    return thetas[top][keep], scores[keep]


def screen_runs(n_candidates: int, cfg, cases) -> int:
    """Runs `screen` simulates for ``n_candidates`` (for equal-run budgets)."""
    n_first = len(first_round_cases(cases))
    n2 = min(n_candidates, max(cfg.keep, int(np.ceil(cfg.second_round * n_candidates))))
    return n_candidates * n_first + n2 * (len(cases) - n_first)
