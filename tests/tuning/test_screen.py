"""The screen (`tuning.screen`): Sobol candidates and two rounds of exact-law runs."""

import dataclasses

import numpy as np
from conftest import CASES, SHORT

from flexarm_jax.tuning import Budget, Case, GainSpace, Model, config_from_dict, evaluate
from flexarm_jax.tuning.evaluate import worst_score
from flexarm_jax.tuning.screen import first_round_cases, screen, screen_runs, sobol_candidates


def test_sobol_candidates_fill_the_box_and_start_with_the_initial_gains():
    space = GainSpace.default("adrc")
    th = sobol_candidates(space, 1000, np.random.default_rng(3))
    assert th.shape == (1000, 3)
    np.testing.assert_allclose(th[0], space.encode())
    assert np.all(th >= space.log_lower - 1e-12) and np.all(th <= space.log_upper + 1e-12)
    # quasi-random: every one of 10 bins of every coordinate holds ~100 points
    u = (th[1:] - space.log_lower) / (space.log_upper - space.log_lower)
    counts = np.stack([np.histogram(u[:, i], bins=10, range=(0, 1))[0] for i in range(3)])
    assert counts.min() >= 90 and counts.max() <= 110
    other = sobol_candidates(space, 100, np.random.default_rng(4))
    assert not np.allclose(other[1:], th[1:100])


def test_screen_counts_its_runs_and_scores_the_kept_on_every_run():
    """Round 1 on the varying-mass run, round 2 on the rest: the budget is `screen_runs`
    and every kept candidate's score is its worst IAE over all runs, as `evaluate` gives it."""
    space = GainSpace.default("adrc")
    cases = (Case("tracking", 0.5), Case("tracking", 1.0), Case("tracking", 4.0), *CASES[2:])
    assert first_round_cases(cases) == CASES[2:]
    assert first_round_cases(cases[:3]) == (cases[0], cases[2])  # no varying mass: the ends
    cfg = dataclasses.replace(config_from_dict({}).screen, second_round=0.5, keep=3, substeps=1)
    thetas = sobol_candidates(space, 12, np.random.default_rng(5))
    budget = Budget()
    kept, scores = screen(
        space,
        thetas,
        cases,
        cfg,
        vmax=10.0,
        duration=SHORT,
        mesh=None,
        budget=budget,
        log=lambda s: None,
    )
    assert budget.total == screen_runs(12, cfg, cases) == 12 * 1 + 6 * 3
    assert len(kept) == 3 and np.all(np.diff(scores) >= 0)
    direct = worst_score(evaluate(space, kept, cases, Model(substeps=1, vmax=10.0), duration=SHORT))
    np.testing.assert_allclose(scores, direct, rtol=1e-5)
    # the kept come from round 2: the best half by the varying-mass run alone
    first = worst_score(evaluate(space, thetas, cases[3:], Model(substeps=1), duration=SHORT))
    best_half = thetas[np.argsort(first, kind="stable")[:6]]
    assert all(any(np.array_equal(k, t) for t in best_half) for k in kept)
