"""The tuning methods as visible sequences of stages, all under one budget and one judge.

* ``gradient`` (the tuner): screen -> margin -> gradient polish -> global search (CMA-ES
  from the best distinct gain sets, the polished best first, until its run budget;
  ``search.order`` can put it before the polish) -> final gradient
  polish (``[refine]``, small steps from the best gain sets so far) -> judge.
  A boundary-layer target (with ``[continuation] eps``) continues its exact-sign target:
  that target's whole pipeline (its runs counted) -> lift (its judged pool x an eps ladder,
  margin-scored) -> ``[refine]`` under the tanh law, eps free -> judge.
* ``random`` (baseline): screen (more candidates, same generator) -> margin -> judge.
* ``cma`` (baseline): CMA-ES (pycma) on the margin score -> judge.

Every method counts its runs in a `Budget`; the baselines are given the gradient pipeline's
total (to within one gain set's runs) and end with the same final pick: the ``pool`` best
distinct gain sets by margin score are judged (SPEC 10) and the best judged one is the result.
Along the way the incumbent (best margin score so far) is judged on the benchmark at run
milestones (``monitor``: not counted in the budget) for the judged-IAE-vs-runs curves.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from .cmaes import cma_search, parallel_cma
from .evaluate import Budget, benchmark_cases, distinct_best, fmt, realism_cases
from .judge import gain_sensitivity, judge, judge_runs
from .margin import MarginObjective
from .polish import PolishState, init_polish, polish_step
from .screen import hard_cases, screen, screen_runs, sobol_candidates
from .targets import EPS, split_target

METHODS = ("gradient", "random", "cma")


class Context:
    """What every stage of one (target, method, seed) run shares."""

    def __init__(self, config, target, seed, mesh, log):
        self.config, self.target, self.seed, self.mesh, self.log = config, target, seed, mesh, log
        self.space = config.gains[target]
        b = config.benchmark
        self.cases = benchmark_cases(b.mass_ratios, b.varying_mass, b.plant)
        self.cases += realism_cases(self.cases, b.realism, b.realism_seeds)
        self.kw = {"vmax": b.vmax, "duration": b.duration, "mesh": mesh}
        self.budget = Budget()
        self.margin = MarginObjective(
            self.space,
            self.cases,
            config.margin,
            judge_substeps=config.judge.substeps,
            seed=seed,
            **self.kw,
        )
        self.visited: list = []  # (margin score, theta) of every margin-scored gain set
        self.curve: list = []  # judged incumbent at run milestones
        self.t0 = time.perf_counter()
        self.wall_before = 0.0  # wall time of work this run continues (s)

    def score(self, thetas, stage, threshold=None, top=None):
        s, complete = self.margin.scores(thetas, self.budget, stage, threshold, top)
        # a gain set whose copies were raced out (its score a lower bound, above the score it
        # had to beat) is no candidate for later stages or the final pick
        self.visited += [
            (float(v), list(map(float, t)))
            for v, t, c in zip(s, thetas, complete, strict=True)
            if c
        ]
        return s

    def incumbent(self):
        return min(self.visited, key=lambda e: e[0])

    def monitor(self, label):
        """Judge the incumbent on the benchmark (no grid; not counted in the budget)."""
        if not self.visited:
            return
        cfg = dataclasses.replace(self.config.judge, grid_points=0)
        best = self.incumbent()
        j = judge(self.space, np.array([best[1]]), self.cases, cfg, budget=Budget(), **self.kw)
        self.curve.append(
            {"runs": self.budget.total, "label": label, "margin": best[0], "judged": j[0]["score"]}
        )
        self.log(
            f"[{self.target}] {label}: runs {self.budget.total}, best margin {fmt(best[0])}, "
            f"judged {fmt(j[0]['score'])}, {time.perf_counter() - self.t0:.0f} s"
        )

    def final_pick(self):
        cfg = self.config.judge
        thetas = np.array([t for _, t in self.visited])
        scores = np.array([v for v, _ in self.visited])
        pool = distinct_best(thetas, scores, cfg.pool)
        judged = judge(self.space, thetas[pool], self.cases, cfg, budget=self.budget, **self.kw)
        best = min(range(len(judged)), key=lambda i: judged[i]["score"])
        return judged, best


def _screen(ctx: Context, n: int, seed_offset: int):
    cfg = ctx.config.screen
    thetas = sobol_candidates(ctx.space, n, ctx.seed * 7919 + seed_offset)
    kept, _ = screen(ctx.space, thetas, ctx.cases, cfg, budget=ctx.budget, log=ctx.log, **ctx.kw)
    return kept


def _global_search(ctx: Context, label: str):
    """CMA-ES for ``search.generations`` from the incumbent (best margin score so far), or,
    with ``search.starts`` > 1, from that many best distinct gain sets (at least
    ``polish.start_spacing`` apart), run side by side: one batch holds a generation of every
    search still running. ``search.generations`` counts generations of one search (popsize
    gain sets each) over all of them; with ``search.halve_every`` = N, every N generations the
    worse half of the searches (by their best score) stop and the rest share what is left."""
    g = ctx.config.search
    if not g.generations:
        return
    thetas = np.array([t for _, t in ctx.visited])
    scores = np.array([v for v, _ in ctx.visited])
    x0s = thetas[distinct_best(thetas, scores, g.starts, ctx.config.polish.start_spacing)]
    gens = parallel_cma(ctx, x0s, g, label)
    ran = [n for n in gens if n]
    runs = " + ".join(map(str, ran)) if len(ran) > 1 else f"{ran[0]}"
    ctx.monitor(f"{label} ({runs} generations)")


def run_gradient(ctx: Context, state: dict, save):
    """The tuner. ``state`` holds the finished stages (JSON-able); ``save()`` checkpoints.

    Stages: screen -> margin -> [global search] -> gradient polish -> [global search]: the
    CMA-ES stage runs before the polish (``search.order = "before-polish"``: the polish
    starts from its best points) or after it (``"after-polish"``: the polish starts from the
    screened candidates, the global search from the polished best)."""
    cfg = ctx.config
    before = cfg.search.order == "before-polish"
    if "kept" not in state:
        kept = _screen(ctx, cfg.screen.candidates, 0)
        ctx.score(kept, "margin", top=cfg.margin.top)
        ctx.monitor("screen + margin")
        if before:
            _global_search(ctx, "global-search")
        thetas = np.array([t for _, t in ctx.visited])
        scores = np.array([v for v, _ in ctx.visited])
        n = cfg.polish.starts + cfg.polish.queue
        starts = distinct_best(thetas, scores, n, cfg.polish.start_spacing)
        state["kept"] = kept.tolist()
        state["polish"] = init_polish(thetas[starts], scores[starts], cfg.polish).to_json()
        state["budget"] = ctx.budget.to_dict()
        state["visited"], state["curve"] = ctx.visited, ctx.curve
        save()
    _polish_steps(ctx, state, save, "polish", cfg.polish, ctx.seed, monitor_every=5)
    if not before and "searched" not in state:
        _global_search(ctx, "global-search")
        state["searched"], state["budget"] = True, ctx.budget.to_dict()
        state["visited"], state["curve"] = ctx.visited, ctx.curve
        save()
    _refine(ctx, state, save)
    if not ctx.curve or ctx.curve[-1]["runs"] != ctx.budget.total:
        ctx.monitor("done")


def continues_from(config, target: str) -> str | None:
    """The exact-sign target whose pipeline a boundary-layer target continues (``[continuation]
    eps`` not empty), or None."""
    name, bl = split_target(target)
    return name if bl and config.continuation.eps else None


def in_dependency_order(config, targets) -> list[str]:
    """``targets`` with each one that `continues_from` another of them moved after the others
    (it reuses their finished results); otherwise in the given order."""
    names = frozenset(targets)
    return sorted(targets, key=lambda t: continues_from(config, t) in names)


_EXACT_KEYS = ("target", "budget", "wall_s", "curve", "pool", "judge")


def run_continuation(ctx: Context, state: dict, save, exact: dict | None = None):
    """A boundary-layer target as a continuation of its exact-sign target: that target's
    gradient pipeline (``exact``, its finished result, or run here with its state in
    ``state["exact"]``; its runs and wall time count), then the lift: each of its
    ``continuation.starts`` best judged gain sets with every eps of the ladder, margin-scored
    under the tanh law; then ``[refine]`` from the best of them, eps free, and the final pick
    (of the boundary-layer gain sets only)."""
    cfg = ctx.config.continuation
    exact_target = continues_from(ctx.config, ctx.target)
    if "lifted" not in state:
        exact = exact or state.get("exact_result")
        if exact is None:
            ctx.log(f"[{ctx.target}] first the {exact_target} pipeline (its runs count here)")
            exact = run_method(
                ctx.config,
                exact_target,
                "gradient",
                seed=ctx.seed,
                mesh=ctx.mesh,
                log=ctx.log,
                state=state.setdefault("exact", {}),
                save=save,
            )
        ctx.t0 = time.perf_counter()  # this run's own wall time from here (plus the exact's)
        state.pop("exact", None)
        state["exact_result"] = {k: exact[k] for k in _EXACT_KEYS}
        b = exact["budget"]
        ctx.budget = Budget(
            {f"{exact_target} {k}": v for k, v in b["runs"].items()},
            {f"{exact_target} {k}": v for k, v in b["wall_s"].items()},
        )
        ctx.curve = [dict(c, label=f"{exact_target}: {c['label']}") for c in exact["curve"]]
        pool = sorted(exact["pool"], key=lambda j: j["score"])[: cfg.starts]
        thetas = np.array([ctx.space.encode({**j["gains"], EPS: e}) for j in pool for e in cfg.eps])
        ctx.log(
            f"[{ctx.target}] from {exact_target} (judged {fmt(exact['judge']['score'])}, "
            f"{exact['budget']['total_runs']} runs): {len(pool)} gain sets x {len(cfg.eps)} eps"
        )
        ctx.score(thetas, "lift")
        ctx.monitor("lift")
        state["lifted"], state["budget"] = True, ctx.budget.to_dict()
        state["visited"], state["curve"] = ctx.visited, ctx.curve
        save()
    ctx.wall_before = state["exact_result"]["wall_s"]
    _refine(ctx, state, save)
    if not ctx.curve or ctx.curve[-1]["runs"] != ctx.budget.total:
        ctx.monitor("done")


def _polish_steps(ctx: Context, state: dict, save, key, cfg, seed, monitor_every=0) -> int:
    """Run the `polish_step`s of ``state[key]`` (a `PolishState`) until ``cfg.steps`` or
    every candidate has converged, checkpointing after each; the runs are counted as
    ``{key}-gradient`` / ``{key}-line-search``. Returns the steps taken in all."""
    polish = PolishState.from_json(state[key])
    while polish.step < cfg.steps and np.any(polish.radius >= cfg.min_radius):
        polish_step(
            polish,
            ctx.space,
            ctx.margin.coarse,
            cfg,
            ctx.score,
            seed=seed,
            budget=ctx.budget,
            weights=ctx.margin.weights,
            stage=key,
            **ctx.kw,
        )
        if monitor_every and (polish.step % monitor_every == 0 or polish.step == cfg.steps):
            ctx.monitor(f"{key} step {polish.step}")
        state[key], state["budget"] = polish.to_json(), ctx.budget.to_dict()
        state["visited"], state["curve"] = ctx.visited, ctx.curve
        save()
    return polish.step


def _refine_config(cfg):
    """The [polish] settings of the final polish: small steps, fixed temperature, no halving."""
    r, p = cfg.refine, cfg.polish
    return dataclasses.replace(
        p,
        starts=r.starts,
        queue=0,
        halve_every=0,
        steps=r.steps,
        radius=r.radius,
        sigma=r.sigma,
        min_radius=min(p.min_radius, r.radius / 8),
        temperature_start=p.temperature_end,
    )


def _refine(ctx: Context, state: dict, save):
    """``[refine]``: a final gradient polish of the best distinct gain sets so far (at least
    ``refine.radius`` apart), after the global search; checkpointed after every step."""
    cfg = ctx.config
    if not cfg.refine.steps:
        return
    pcfg = _refine_config(cfg)
    if "refine" not in state:
        thetas = np.array([t for _, t in ctx.visited])
        scores = np.array([v for v, _ in ctx.visited])
        starts = distinct_best(thetas, scores, pcfg.starts, cfg.refine.radius)
        state["refine"] = init_polish(thetas[starts], scores[starts], pcfg).to_json()
    # seed: other copies than the polish's steps of the same index
    steps = _polish_steps(ctx, state, save, "refine", pcfg, ctx.seed + 7919)
    ctx.monitor(f"refine ({steps} steps)")


def run_random(ctx: Context, total_runs: int):
    """Random search at ``total_runs``: as many screened candidates as the budget allows."""
    cfg = ctx.config
    n_cases, n_hard = len(ctx.cases), len(hard_cases(ctx.cases, cfg.screen.first_round))
    fixed = ctx.margin.stage_runs(cfg.screen.keep, cfg.margin.top) + judge_runs(
        cfg.judge.pool, cfg.judge, n_cases
    )
    lo, hi = 1, 1
    while screen_runs(hi, cfg.screen, n_cases, n_hard) + fixed <= total_runs:
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        ok = screen_runs(mid, cfg.screen, n_cases, n_hard) + fixed <= total_runs
        lo, hi = (mid, hi) if ok else (lo, mid)
    kept = _screen(ctx, lo, 1)
    ctx.score(kept, "margin", top=cfg.margin.top)
    ctx.monitor("screen + margin")


def run_cma(ctx: Context, total_runs: int):
    """CMA-ES from the initial (paper) gains, until the budget (less the final pick)."""
    cfg = ctx.config
    reserve = judge_runs(cfg.judge.pool, cfg.judge, len(ctx.cases))
    gen = cma_search(
        ctx,
        ctx.space.encode(),
        cfg.baseline.sigma0,
        cfg.baseline.popsize,
        ctx.seed,
        total_runs - reserve - ctx.budget.total,
        "cma",
    )
    ctx.monitor(f"CMA-ES done ({gen} generations)")


def run_method(
    config,
    target,
    method,
    *,
    seed,
    mesh=None,
    log=print,
    total_runs=None,
    state=None,
    save=lambda: None,
    exact=None,
) -> dict:
    """Run one method on one target; returns the result (JSON-able). ``exact``: for a
    boundary-layer target that `continues_from` its exact-sign target, that target's finished
    gradient result of the same settings and seed (None: it is run first)."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    if method != "gradient" and total_runs is None:
        raise ValueError(f"method {method!r} needs total_runs (the gradient pipeline's runs)")
    ctx = Context(config, target, seed, mesh, log)
    state = {} if state is None else state
    if method == "gradient":
        if "budget" in state:  # resume
            ctx.budget = Budget(state["budget"]["runs"], state["budget"]["wall_s"])
            ctx.visited = [tuple(v) for v in state["visited"]]
            ctx.curve = list(state["curve"])
        if continues_from(config, target):
            run_continuation(ctx, state, save, exact)
        else:
            run_gradient(ctx, state, save)
    elif method == "random":
        run_random(ctx, total_runs)
    else:
        run_cma(ctx, total_runs)
    judged, best = ctx.final_pick()
    pick = judged[best]
    ctx.curve.append(
        {"runs": ctx.budget.total, "label": "final pick", "judged": pick["score"], "margin": None}
    )
    wall = time.perf_counter() - ctx.t0 + ctx.wall_before
    log(
        f"[{target}] {method}: judged worst IAE {fmt(pick['score'])} "
        f"({'passed' if pick['passed'] else 'FAILED'}), {ctx.budget.total} runs, {wall:.0f} s"
    )
    # after the pick, outside the method's budget: how the picked gains fare when off by ~1 %
    extra = Budget()
    sens = gain_sensitivity(
        ctx.space, pick["theta"], ctx.cases, config.judge, seed=seed, budget=extra, **ctx.kw
    )
    if sens:
        log(
            f"[{target}] gain errors: "
            + ", ".join(
                f"{100 * e['size']:g} %: {100 * e['diverged_fraction']:.0f} % diverge, "
                f"median {fmt(e['median']) if e['median'] is not None else '-'}"
                for e in sens
            )
        )
    return {
        "target": target,
        "method": method,
        "seed": seed,
        "gains": pick["gains"],
        "free": list(ctx.space.free),
        "judge": pick,
        "pool": judged,
        "budget": ctx.budget.to_dict(),
        "runs": ctx.budget.total,
        "wall_s": wall,
        "sensitivity": sens,
        "sensitivity_runs": extra.total,
        "curve": ctx.curve,
        "polish_history": (state.get("polish") or {}).get("history", []),
        "refine_history": (state.get("refine") or {}).get("history", []),
        "continued_from": state.get("exact_result", {}).get("target"),
    }
