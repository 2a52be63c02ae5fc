"""A margin, not a knife edge: the robustness score every search stage ranks by.

The score of a gain set is its worst IAE over the benchmark at S = ``substeps`` (10), the
benchmark again at S = ``fine_substeps`` (50), and ``copies`` jittered copies of the benchmark
(mass ratio, link stiffness, motor inertia and Coulomb friction each within +-``spread``) at
S = 10, all with the exact laws, plus `DIVERGED_PENALTY` if any of those runs diverged.
"""

from __future__ import annotations

import numpy as np

from .evaluate import Budget, Model, evaluate, jittered_cases, worst_score


class MarginObjective:
    """Callable thetas (P, dim) -> margin scores (P,), counting runs in ``budget``."""

    def __init__(self, space, cases, cfg, *, vmax, duration, mesh, seed: int):
        self.space, self.mesh, self.duration = space, mesh, duration
        self.coarse = tuple(cases) + jittered_cases(cases, cfg.copies, cfg.spread, seed)
        self.fine = tuple(cases)
        self.coarse_model = Model(substeps=cfg.substeps, vmax=vmax)
        self.fine_model = Model(substeps=cfg.fine_substeps, vmax=vmax)

    @property
    def runs_per_set(self) -> int:
        return len(self.coarse) + len(self.fine)

    def __call__(self, thetas, budget: Budget, stage: str) -> np.ndarray:
        thetas = np.atleast_2d(thetas)
        kw = {"duration": self.duration, "mesh": self.mesh, "budget": budget, "stage": stage}
        coarse = evaluate(self.space, thetas, self.coarse, self.coarse_model, **kw)
        fine = evaluate(self.space, thetas, self.fine, self.fine_model, **kw)
        return np.maximum(worst_score(coarse), worst_score(fine))
