"""The baselines of `compare`: random search and CMA-ES at the gradient pipeline's runs.

See docs/tuning.md#baselines-at-equal-runs-make-tune-compare.

Both are tuning runs of one (target, seed) made of the tuner's own parts: the same `Run` (the
benchmark runs, the margin score, the devices), the same run accounting and the same ending
(`finish`: the ``[judge] pool`` best distinct gain sets by margin score are judged, the best
judged one is the result), given a total run count (the gradient pipeline's):

* `random_search`: as many scrambled Sobol candidates (stream ``"random"``) as the budget
  allows after the margin stage and the final pick, screened as the pipeline screens, then
  the pipeline's margin stage;
* `cma_baseline`: CMA-ES (pycma, the log-gain box scaled to [0, 1]^d, popsize `POPSIZE`,
  sigma0 `SIGMA0` of the box) from the initial gains on the margin score, one batch per
  generation raced against the best score so far (stream ``"cma"`` seeds it), until the
  budget less the final pick's runs; a last partial generation spends what is left.

Each ends within one gain set's margin-score runs of the total it is given.
"""

from __future__ import annotations

import numpy as np

from flexarm_jax.tuning import Run, TuneState, finish, run_stages
from flexarm_jax.tuning.judge import judge_runs
from flexarm_jax.tuning.margin import MARGIN_TOP
from flexarm_jax.tuning.pipeline import margin_stage
from flexarm_jax.tuning.screen import screen, screen_runs, sobol_candidates
from flexarm_jax.tuning.search import new_cma

METHODS = ("random", "cma")
POPSIZE = 16  # CMA-ES gain sets per generation
SIGMA0 = 0.3  # CMA-ES initial step, as a fraction of the box
MILESTONES = 4  # CMA-ES: the incumbent is judged (not counted) each quarter of its runs


def final_pick_runs(run: Run) -> int:
    """Runs of `finish`'s judge: the ``[judge] pool`` gain sets, benchmark and grid."""
    return judge_runs(run.config.judge.pool, run.config.judge, len(run.cases))


def random_candidates(run: Run, total_runs: int) -> int:
    """The most Sobol candidates whose screen, margin stage (``[screen] keep`` gain sets) and
    final pick fit in ``total_runs``; ValueError if not even one does."""
    cfg = run.config.screen

    def runs(n):
        kept = min(n, cfg.keep)
        return screen_runs(n, cfg, run.cases) + run.objective.stage_runs(kept, MARGIN_TOP)

    fixed = final_pick_runs(run)
    if runs(1) + fixed > total_runs:
        raise ValueError(
            f"random search: {total_runs} runs do not cover one candidate and the final pick "
            f"({runs(1) + fixed} runs)"
        )
    lo, hi = 1, 2
    while runs(hi) + fixed <= total_runs:  # runs(n) grows with n
        lo, hi = hi, 2 * hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if runs(mid) + fixed <= total_runs else (lo, mid)
    return lo


def random_search(config, target, seed, total_runs, *, mesh=None, log=print) -> dict:
    """Random search on ``target`` at ``total_runs`` runs: screened Sobol candidates, the
    margin stage, the final pick; the result of `finish` (method ``"random"``)."""
    run = Run(config, target, seed, mesh=mesh, log=log)
    n = random_candidates(run, total_runs)

    def candidates(run: Run, state: TuneState, rng) -> TuneState:
        thetas = sobol_candidates(run.space, n, rng)
        kept, _ = screen(
            run.space, thetas, run.cases, config.screen, budget=state.budget, log=log, **run.kw
        )
        state.kept = kept.tolist()
        state.done.append("random")
        return state

    log(f"[{target}] random search: {n} candidates for {total_runs} runs")
    state = run_stages(run, (("random", candidates), ("margin", margin_stage)), TuneState())
    return finish(run, state, "random")


def cma_baseline(
    config, target, seed, total_runs, *, popsize=POPSIZE, sigma0=SIGMA0, mesh=None, log=print
) -> dict:
    """CMA-ES on ``target``'s margin score from its initial gains, at ``total_runs`` runs
    with the final pick; the result of `finish` (method ``"cma"``)."""
    run = Run(config, target, seed, mesh=mesh, log=log)
    per_set = run.objective.runs_per_set
    spend = total_runs - final_pick_runs(run)
    if spend < per_set:
        raise ValueError(
            f"CMA-ES: {total_runs} runs do not cover one gain set ({per_set} runs) and the "
            f"final pick ({final_pick_runs(run)} runs)"
        )

    def search(run: Run, state: TuneState, rng) -> TuneState:
        es = new_cma(run.space, run.space.encode(), sigma0, popsize, int(rng.integers(1, 2**31)))
        gen, milestone = 0, 1
        while (left := spend - state.budget.total) >= per_set:
            xs = np.asarray(es.ask())
            if left < len(xs) * per_set:  # the last, partial generation: every run left
                run.score(state, run.space.from_unit(xs[: left // per_set]), "cma")
                break
            best = min((v for v, _ in state.visited), default=np.inf)
            scores = run.score(state, run.space.from_unit(xs), "cma", threshold=best)
            es.tell(list(xs), scores.tolist())
            gen += 1
            if state.budget.total >= milestone * spend / MILESTONES and milestone < MILESTONES:
                run.monitor(state, f"CMA-ES generation {gen}")
                milestone += 1
        run.monitor(state, f"CMA-ES done ({gen} generations)")
        state.done.append("cma")
        return state

    log(f"[{target}] CMA-ES: popsize {popsize}, sigma0 {sigma0:g}, {spend} runs before the pick")
    state = run_stages(run, (("cma", search),), TuneState())
    return finish(run, state, "cma")


BASELINES = {"random": random_search, "cma": cma_baseline}
