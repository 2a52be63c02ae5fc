"""A margin, not a knife edge: the robustness score every search stage ranks by.

The score of a gain set is the worst of: its IAE on the benchmark and, weighted by
``copy_weight`` (0.5), on ``copies`` jittered copies of it (mass ratio, link stiffness, motor
inertia and Coulomb friction each within +-``spread``), at S = ``substeps`` (10, float32); and
its IAE on the benchmark as the judge simulates it (float64 at each of the judge's substep
counts, 50 and 100); all with the exact laws, plus `DIVERGED_PENALTY` if any of those runs
diverged. The copies are a constraint (no divergence; IAE at most 1 / copy_weight times the
score) rather than what is minimised: the judged IAE is. A gain set's margin score is
therefore never below its judged benchmark score: a candidate that only passes in float32 or
at S = 50 is not an incumbent.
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
    jittered_cases,
    worst_parts,
    worst_score,
)


class MarginObjective:
    """Callable thetas (P, dim) -> margin scores (P,), counting runs in ``budget``."""

    def __init__(self, space, cases, cfg, *, judge_substeps, vmax, duration, mesh, seed: int):
        self.space, self.mesh, self.duration = space, mesh, duration
        self.coarse = tuple(cases) + jittered_cases(
            cases,
            cfg.copies,
            cfg.spread,
            seed if cfg.seed < 0 else cfg.seed,
            cfg.gain_spread,
            space.dim,
        )
        self.fine = tuple(cases)
        self.race_copies = cfg.race_copies
        # weight of each coarse run in the score (and in the polish's minimax direction)
        self.weights = np.array(
            [1.0] * len(cases) + [cfg.copy_weight] * (len(self.coarse) - len(cases))
        )
        self.models = [(self.coarse, Model(substeps=cfg.substeps, vmax=vmax), self.weights)]
        self.models += [
            (self.fine, Model(substeps=s, x64=True, vmax=vmax), None) for s in judge_substeps
        ]

    @property
    def runs_per_set(self) -> int:
        return sum(len(c) for c, _, _ in self.models)

    def stage_runs(self, n_sets: int, top: int) -> int:
        """Runs of scoring ``n_sets`` gain sets with ``top`` (no threshold)."""
        fine = sum(len(c) for c, _, _ in self.models[1:])
        return n_sets * len(self.coarse) + min(top, n_sets) * fine

    def __call__(self, thetas, budget: Budget, stage: str, threshold=None, top=None) -> np.ndarray:
        """Margin scores (P,); see `scores`."""
        return self.scores(thetas, budget, stage, threshold, top)[0]

    def scores(self, thetas, budget: Budget, stage: str, threshold=None, top=None):
        """Margin scores (P,) and whether each gain set's copies were simulated (P,).

        With ``threshold`` (scalar or (P,)), the float64 judge runs are simulated only for gain
        sets whose coarse score is below it (racing): the others get their coarse score, a
        lower bound of their margin score that is already >= threshold, so they rank correctly
        against it; with ``race_copies``, so are the copies (the others get their benchmark
        score at S = 10, and False; run alone, the benchmark may compile the nominal plant as
        a constant, so the scores equal the unraced ones to float32 rounding). With ``top``,
        only the ``top`` best by coarse score get the float64 runs (the others keep their
        lower bound)."""
        thetas = np.atleast_2d(thetas)
        kw = {"duration": self.duration, "mesh": self.mesh, "budget": budget, "stage": stage}
        kw |= {"metrics": SCORE_METRICS}
        (cases, model, w), *fine = self.models
        # the coarse runs: the benchmark, then the copies; raced, the copies run only for the
        # gain sets whose benchmark score (a lower bound) is below the threshold
        n = len(self.fine) if threshold is not None and self.race_copies else len(cases)
        worst, div = worst_parts(evaluate(self.space, thetas, cases[:n], model, **kw), w[:n])
        complete = np.ones(len(worst), bool)
        if n < len(cases):
            lower = worst + DIVERGED_PENALTY * div
            todo = np.nonzero(lower < np.broadcast_to(threshold, lower.shape))[0]
            complete[:] = False
            complete[todo] = True
            if todo.size:
                m = evaluate(self.space, thetas[todo], cases[n:], model, **kw)
                w_c, d_c = worst_parts(m, w[n:])
                worst[todo], div[todo] = np.maximum(worst[todo], w_c), div[todo] | d_c
        score = worst + DIVERGED_PENALTY * div
        todo = np.arange(len(score))
        if threshold is not None:
            todo = np.nonzero(score < np.broadcast_to(threshold, score.shape))[0]
        if top is not None:
            todo = todo[np.argsort(score[todo], kind="stable")[:top]]
        if todo.size and fine:  # the judge's substep counts side by side (`evaluate_models`)
            models = [model for _, model, _ in fine]
            for m in evaluate_models(self.space, thetas[todo], self.fine, models, **kw):
                score[todo] = np.maximum(score[todo], worst_score(m))
        return score, complete
