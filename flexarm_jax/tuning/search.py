"""Global search: CMA-ES (pycma) searches side by side, in the log-gain box scaled to [0, 1]^d.

Each search starts from one of the best distinct gain sets so far; one batch holds a
generation of every search still running (scored on the margin score, raced against the best
score so far); every `HALVE_EVERY` rounds the worse half of the searches stop; the search
ends after the round whose runs reach the run budget (a run budget, not a generation count:
a generation's cost depends on how many of its members are raced to the float64 runs).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .targets import GainSpace

HALVE_EVERY = 8  # rounds between halvings of the searches still running
MAX_GENERATIONS = 200  # in all, over every search (a bound the run budget normally reaches first)


def new_cma(space: GainSpace, x0, sigma0: float, popsize: int, seed: int):
    """A pycma CMA-ES in the unit box (log-gains scaled to [0, 1]) from ``x0`` (theta)."""
    import cma

    options = {"bounds": [0.0, 1.0], "popsize": popsize, "seed": seed, "verbose": -9}
    options |= {"tolx": 0.0, "tolfun": 0.0, "tolstagnation": 10**9}
    return cma.CMAEvolutionStrategy(space.to_unit(x0), sigma0, options)


def global_search(
    space: GainSpace,
    x0s,
    cfg,
    score: Callable,
    best_so_far: Callable[[], float],
    runs_so_far: Callable[[], int],
    rng: np.random.Generator,
) -> list[int]:
    """CMA-ES searches from ``x0s`` side by side until ``cfg.runs`` more runs (``runs_so_far``
    counts them) or `MAX_GENERATIONS`. ``score(thetas, threshold)`` scores a batch; a last
    round with fewer generations left than searches runs the best ones so far. Returns each
    search's generations."""
    seeds = rng.integers(1, 2**31 - 1, size=len(x0s))
    es = [
        new_cma(space, x0, cfg.sigma0, cfg.popsize, int(s))
        for x0, s in zip(x0s, seeds, strict=True)
    ]
    gens, best = [0] * len(es), [np.inf] * len(es)
    active, left, rounds, start = list(range(len(es))), MAX_GENERATIONS, 0, runs_so_far()
    while left > 0 and active and runs_so_far() - start < cfg.runs:
        if len(active) > left:
            active = sorted(active, key=lambda i: best[i])[:left]
        xs = {i: es[i].ask() for i in active}
        batch = np.concatenate([np.asarray(xs[i]) for i in active])
        s = score(space.from_unit(batch), best_so_far())
        offsets = np.cumsum([0] + [len(xs[i]) for i in active])
        for k, i in enumerate(active):
            part = s[offsets[k] : offsets[k + 1]]
            es[i].tell(xs[i], part.tolist())
            gens[i] += 1
            best[i] = min(best[i], float(part.min()))
        left -= len(active)
        rounds += 1
        if rounds % HALVE_EVERY == 0 and len(active) > 1:
            active = sorted(active, key=lambda i: best[i])[: (len(active) + 1) // 2]
    return gens
