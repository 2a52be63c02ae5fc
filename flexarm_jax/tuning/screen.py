"""Global stage: scrambled Sobol candidates in the log-gain box, scored on the exact law.

Round 1 scores every candidate on the hardest benchmark runs (``first_round = "hard"``: the
extreme mass ratios and the varying mass; ``"varying-mass"``: that run alone, which sweeps the
mass range in one run); round 2 scores the best ``second_round`` fraction on every benchmark
run. The worst IAE over a subset of runs is a lower bound of the worst over all of them, so
round 1 only discards candidates that are already worse than the survivors.
"""

from __future__ import annotations

import numpy as np

from .evaluate import SCORE_METRICS, Budget, Model, distinct_best, evaluate, worst_score
from .targets import GainSpace


def sobol_candidates(space: GainSpace, n: int, seed: int) -> np.ndarray:
    """theta (n, dim): the initial gains, then n - 1 scrambled Sobol points (log-uniform)."""
    from scipy.stats import qmc  # scipy.stats takes ~1 s to import: only when screening

    sampler = qmc.Sobol(space.dim, scramble=True, seed=seed)
    m = int(np.ceil(np.log2(max(n - 1, 1))))
    points = sampler.random_base2(m)[: n - 1] if n > 1 else np.zeros((0, space.dim))
    return np.concatenate([space.encode()[None], space.from_unit(points)])


def hard_cases(cases, first_round: str = "hard"):
    """The runs that fail first: tracking at the smallest and largest ratio, varying mass;
    with ``first_round = "varying-mass"`` the varying-mass run alone (where the benchmark has
    one)."""
    if first_round == "varying-mass":
        varying = [c for c in cases if c.scenario == "varying-mass"]
        if varying:
            return tuple(varying[:1])
    tracking = [c for c in cases if c.scenario == "tracking"]
    chosen = []
    if tracking:
        chosen += [min(tracking, key=lambda c: c.mass_ratio)]
        chosen += [max(tracking, key=lambda c: c.mass_ratio)]
    chosen += [c for c in cases if c.scenario != "tracking"]
    return tuple(dict.fromkeys(chosen))


def screen(
    space: GainSpace,
    thetas,
    cases,
    cfg,
    *,
    vmax: float,
    duration: float,
    mesh,
    budget: Budget,
    log=print,
    stage: str = "screen",
):
    """(kept thetas (k, dim), their worst-case scores on all ``cases``) of the screened set."""
    model = Model(substeps=cfg.substeps, vmax=vmax)
    first = hard_cases(cases, cfg.first_round)
    rest = tuple(c for c in cases if c not in first)
    n = thetas.shape[0]

    def progress(done, total):
        if done == total or done % (8 * 4096) < 4096:
            log(f"  {stage}: {done}/{total} runs")

    m1 = evaluate(
        space,
        thetas,
        first,
        model,
        duration=duration,
        mesh=mesh,
        budget=budget,
        stage=stage,
        metrics=SCORE_METRICS,
        progress=progress,
    )
    s1 = worst_score(m1)
    n2 = min(n, max(cfg.keep, int(np.ceil(cfg.second_round * n))))
    top = np.argsort(s1, kind="stable")[:n2]
    scores = s1[top]
    if rest:
        m2 = evaluate(
            space,
            thetas[top],
            rest,
            model,
            duration=duration,
            mesh=mesh,
            budget=budget,
            stage=stage,
            metrics=SCORE_METRICS,
        )
        scores = np.maximum(scores, worst_score(m2))
    keep = distinct_best(thetas[top], scores, cfg.keep)
    return thetas[top][keep], scores[keep]


def screen_runs(n_candidates: int, cfg, n_cases: int, n_hard: int) -> int:
    """Runs `screen` simulates for ``n_candidates`` (for equal-run budgets)."""
    n2 = min(n_candidates, max(cfg.keep, int(np.ceil(cfg.second_round * n_candidates))))
    return n_candidates * n_hard + n2 * (n_cases - n_hard)
