"""The baselines of the comparison (optimize/studies/baselines.py): random search and CMA-ES
at the gradient pipeline's runs, their run accounting, streams and final pick."""

import baselines
import numpy as np
import pytest
from conftest import PER_SET, quiet, tiny

from flexarm_jax.tuning import Budget, Run, stream, tune
from flexarm_jax.tuning.screen import screen, screen_runs, sobol_candidates

CONFIG = tiny(targets=["pid"])
BARE = tiny(targets=["pid"])
JUDGE_RUNS = 2 * (3 * 2 + 3)  # pool x (benchmark runs x the judge's S counts + grid points)


@pytest.fixture(scope="module")
def methods():
    """pid's tiny gradient pipeline and both baselines at its run count (seed 0)."""
    grad = tune(CONFIG, "pid", seed=0, log=quiet)
    runs = grad["runs"]
    return grad, {m: f(CONFIG, "pid", 0, runs, log=quiet) for m, f in baselines.BASELINES.items()}


def test_the_baselines_spend_the_pipeline_s_runs_to_within_one_gain_set(methods):
    grad, others = methods
    for r in (grad, *others.values()):
        assert r["budget"]["total_runs"] == sum(r["budget"]["runs"].values()) == r["runs"]
        assert r["budget"]["runs"]["judge"] == JUDGE_RUNS
    for method, r in others.items():
        assert r["method"] == method and r["target"] == "pid" and r["seed"] == 0
        assert grad["runs"] - PER_SET < r["runs"] <= grad["runs"]
        assert r["judge"]["score"] == min(j["score"] for j in r["pool"])  # the best judged
        assert len(r["pool"]) == CONFIG.judge.pool
        assert r["curve"][-1]["label"] == "final pick" and r["curve"][-1]["runs"] == r["runs"]
        assert "requirements" in r  # its deployability, checked after the pick
    assert set(others["random"]["budget"]["runs"]) == {"screen", "margin", "judge"}
    assert set(others["cma"]["budget"]["runs"]) == {"cma", "judge"}


def test_random_search_screens_as_many_candidates_as_the_budget_allows(methods):
    """The most candidates whose screen, margin stage (6 kept: their coarse runs and, as
    the top 32 by coarse score, their float64 runs) and final pick fit; drawn from stream
    "random", screened as the pipeline screens; the pick comes from the screened set."""
    grad, others = methods
    r, total = others["random"], grad["runs"]
    run = Run(CONFIG, "pid", 0, log=quiet)
    n = baselines.random_candidates(run, total)
    margin = 6 * 6 + 6 * 6

    def spent(k):
        return screen_runs(k, CONFIG.screen, run.cases) + margin + JUDGE_RUNS

    assert spent(n) <= total < spent(n + 1)
    assert r["budget"]["runs"]["screen"] == screen_runs(n, CONFIG.screen, run.cases)
    assert r["budget"]["runs"]["margin"] == margin
    thetas = sobol_candidates(run.space, n, stream(0, "random", 0))
    kept, _ = screen(
        run.space, thetas, run.cases, CONFIG.screen, budget=Budget(), log=quiet, **run.kw
    )
    for j in r["pool"]:
        assert np.min(np.max(np.abs(kept - np.array(j["theta"])), axis=1)) == 0.0


def test_cma_es_races_each_generation_and_ends_with_a_partial_one_that_spends_what_is_left(
    monkeypatch,
):
    """Popsize 4 from the initial gains, every generation raced against the best margin score
    so far (the first against nothing: all 4 x 12 runs); the last, partial generation (no
    racing: its cost is known) spends what is left before the pick, less than one gain
    set's runs."""
    calls = []

    class Recording(Run):
        def score(self, state, thetas, stage, threshold=None, top=None):
            best = min((v for v, _ in state.visited), default=np.inf)
            calls.append((len(thetas), threshold, best, state.budget.total))
            return super().score(state, thetas, stage, threshold, top)

    monkeypatch.setattr(baselines, "Run", Recording)
    total = JUDGE_RUNS + 3 * 4 * PER_SET + 5
    r = baselines.cma_baseline(BARE, "pid", 0, total, popsize=4, log=quiet)
    spend = total - JUDGE_RUNS
    assert calls[0] == (4, np.inf, np.inf, 0)
    assert all(n == 4 and t == best for n, t, best, _ in calls[1:-1])
    n_last, t_last, _, before = calls[-1]
    assert t_last is None and n_last == (spend - before) // PER_SET < 4
    assert r["budget"]["runs"]["cma"] == before + n_last * PER_SET > spend - PER_SET
    assert r["runs"] == r["budget"]["runs"]["cma"] + JUDGE_RUNS
    assert len(calls) > 3  # racing made the generations cheaper than 4 x 12 runs
    labels = [c["label"] for c in r["curve"]]
    assert labels[-2:] == [f"CMA-ES done ({len(calls) - 1} generations)", "final pick"]
    again = baselines.cma_baseline(BARE, "pid", 0, total, popsize=4, log=quiet)
    assert again["gains"] == r["gains"]  # the same seed, the same stream
    other = baselines.cma_baseline(BARE, "pid", 1, total, popsize=4, log=quiet)
    assert other["gains"] != r["gains"]


@pytest.mark.parametrize("method", ["random", "cma"])
def test_a_budget_that_does_not_cover_a_gain_set_and_the_pick_is_an_error(method):
    with pytest.raises(ValueError, match="do not cover"):
        baselines.BASELINES[method](CONFIG, "pid", 0, JUDGE_RUNS + 1, log=quiet)
