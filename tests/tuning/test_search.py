"""The global search (`tuning.search`): CMA-ES searches side by side, halving, run budget."""

import numpy as np

from flexarm_jax.tuning import GainSpace, config_from_dict
from flexarm_jax.tuning.search import HALVE_EVERY, global_search

OPTIMUM = np.array([1.0, 0.5, -1.0])
X0S = OPTIMUM + np.array([[0.05, 0, 0], [2.0, 2, 2], [0, 0.1, 0], [3.0, -3, 3]])


class Quadratic:
    """A score: squared distance to `OPTIMUM` (theta coordinates), counting runs."""

    def __init__(self):
        self.runs, self.batches, self.visited = 0, [], []

    def __call__(self, thetas, threshold):
        self.batches.append(len(thetas))
        self.runs += len(thetas)
        s = np.sum((thetas - OPTIMUM) ** 2, axis=1)
        self.visited += list(s)
        return s


def search(runs, starts=4, popsize=6, seed=0):
    cfg = config_from_dict({"search": {"runs": runs, "starts": starts, "popsize": popsize}})
    q = Quadratic()
    gens = global_search(
        GainSpace.default("pid"),
        X0S[:starts],
        cfg.search,
        q,
        lambda: min(q.visited, default=np.inf),
        lambda: q.runs,
        np.random.default_rng(seed),
    )
    return q, gens


def test_searches_run_side_by_side_until_the_round_that_reaches_the_run_budget():
    q, gens = search(runs=50)
    assert q.batches == [24, 24, 24] and gens == [3, 3, 3, 3]  # 72 >= 50 after round 3
    q, gens = search(runs=24 * HALVE_EVERY + 1)  # the worse half stops after round 8
    assert q.batches == [24] * HALVE_EVERY + [12] and sorted(gens) == [8, 8, 9, 9]
    assert gens[0] == gens[2] == HALVE_EVERY + 1  # the starts nearest the optimum go on
    q, _ = search(runs=0)
    assert q.batches == []


def test_cma_moves_towards_the_optimum_and_its_stream_fixes_its_samples():
    q, gens = search(runs=6 * 12, starts=1)
    assert gens == [12] and q.batches == [6] * 12
    assert min(q.visited[-6:]) < 0.5 * min(q.visited[:6])
    again, _ = search(runs=6 * 12, starts=1)
    other, _ = search(runs=6 * 12, starts=1, seed=1)
    assert again.visited == q.visited and other.visited != q.visited
