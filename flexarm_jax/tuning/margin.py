"""A margin, not a knife edge: the robustness score every search stage ranks by.

The score of a gain set is the worst of: its IAE on the benchmark and, weighted by
`COPY_WEIGHT` (0.5), on ``copies`` jittered copies of it (mass ratio, link stiffness, motor
inertia and Coulomb friction each within +-``spread``), at S = ``substeps`` (10, float32); and
its IAE on the benchmark as the judge simulates it (float64 at each of the judge's substep
counts, 50 and 100); all with the exact laws, plus `DIVERGED_PENALTY` if any of those runs
diverged. The copies are a constraint (no divergence; IAE at most 1 / COPY_WEIGHT times the
score) rather than what is minimised: the judged IAE is. A gain set's margin score is
therefore never below its judged benchmark score: a candidate that only passes in float32 or
at S = 50 is not an incumbent.
"""

from __future__ import annotations

import numpy as np

from .evaluate import (
    SCORE_METRICS,
    Budget,
    Model,
    evaluate,
    evaluate_models,
    jittered_cases,
    worst_score,
)

# The margin stage gives the judge's runs to this many best gain sets by coarse score.
MARGIN_TOP = 32
COPY_WEIGHT = 0.5  # weight of the jittered copies' IAE in the score


class MarginObjective:
    """Callable thetas (P, dim) -> margin scores (P,), counting runs in ``budget``."""

    def __init__(self, space, cases, cfg, *, judge_substeps, vmax, duration, mesh, rng):
        self.space, self.mesh, self.duration = space, mesh, duration
        self.coarse = tuple(cases) + jittered_cases(cases, cfg.copies, cfg.spread, rng)
        self.fine = tuple(cases)
        # weight of each coarse run in the score (and in the polish's minimax direction)
        self.weights = np.array(
            [1.0] * len(cases) + [COPY_WEIGHT] * (len(self.coarse) - len(cases))
        )
        self.coarse_model = Model(substeps=cfg.substeps, vmax=vmax)
        self.fine_models = [Model(substeps=s, x64=True, vmax=vmax) for s in judge_substeps]

    @property
    def runs_per_set(self) -> int:
        return len(self.coarse) + len(self.fine) * len(self.fine_models)

    def stage_runs(self, n_sets: int, top: int = MARGIN_TOP) -> int:
        """Runs of scoring ``n_sets`` gain sets with ``top`` (no threshold)."""
        return n_sets * len(self.coarse) + min(top, n_sets) * len(self.fine) * len(self.fine_models)

    def __call__(self, thetas, budget: Budget, stage: str, threshold=None, top=None, groups=None):
        """Margin scores (P,). With ``threshold`` (scalar or (P,)), the float64 judge runs are
        simulated only for gain sets whose coarse score is below it (racing): the others keep
        their coarse score, a lower bound of their margin score that is already >= threshold,
        so they rank correctly against it. With ``top``, only the ``top`` best by coarse score
        get the float64 runs (the others keep their lower bound). ``groups``: not used (the
        requirement objective's)."""
        thetas = np.atleast_2d(thetas)
        kw = {"duration": self.duration, "mesh": self.mesh, "budget": budget, "stage": stage}
        kw |= {"metrics": SCORE_METRICS}
        m = evaluate(self.space, thetas, self.coarse, self.coarse_model, **kw)
        score = worst_score(m, self.weights)
        todo = np.arange(len(score))
        if threshold is not None:
            todo = np.nonzero(score < np.broadcast_to(threshold, score.shape))[0]
        if top is not None:
            todo = todo[np.argsort(score[todo], kind="stable")[:top]]
        if todo.size and self.fine_models:  # the judge's substep counts side by side
            for m in evaluate_models(self.space, thetas[todo], self.fine, self.fine_models, **kw):
                score[todo] = np.maximum(score[todo], worst_score(m))
        return score
