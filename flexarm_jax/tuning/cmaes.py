"""CMA-ES (pycma) on the margin score, in the log-gain box scaled to [0, 1]^d: the gradient
pipeline's global search (`parallel_cma`: searches side by side from the best distinct gain
sets, successive halving, a run budget) and the CMA-ES baseline (`cma_search`). Every scored
gain set goes through ``ctx.score`` (a `pipeline.Context`): the same budget, the same record
of visited gain sets, the same final pick.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .polish import minimax_direction, smoothed_gradients

if TYPE_CHECKING:
    from .pipeline import Context


def parallel_cma(ctx: Context, x0s, g, stage) -> list[int]:
    """CMA-ES searches (pycma, unit box) from ``x0s`` side by side, ``g.generations``
    generations in all (a last round with fewer generations left than searches runs the
    best ones so far), with successive halving every ``g.halve_every`` rounds (0: never);
    with ``g.runs`` > 0 it also stops after the round whose runs reach ``g.runs`` (how many
    runs a generation costs depends on how many of its gain sets pass the coarse runs and
    are raced to the float64 ones). Every scored gain set is recorded in ``ctx.visited``.
    Returns each search's generations."""
    es = [_new_es(ctx, x0, g.sigma0, g.popsize, ctx.seed + 1000 * i) for i, x0 in enumerate(x0s)]
    space = ctx.space
    gens, best = [0] * len(es), [np.inf] * len(es)
    active, left, rounds = list(range(len(es))), g.generations, 0
    start = ctx.budget.total
    while left > 0 and active and not (g.runs and ctx.budget.total - start >= g.runs):
        if len(active) > left:  # the last round: the best searches so far
            active = sorted(active, key=lambda i: best[i])[:left]
        if g.gradient:
            for i in active:
                _inject_gradient(ctx, es[i], gens[i])
        xs = {i: es[i].ask() for i in active}
        batch = np.concatenate([np.asarray(xs[i]) for i in active])
        incumbent = min((v for v, _ in ctx.visited), default=np.inf)
        s = ctx.score(space.from_unit(batch), stage, threshold=incumbent)
        offsets = np.cumsum([0] + [len(xs[i]) for i in active])
        for k, i in enumerate(active):
            part = s[offsets[k] : offsets[k + 1]]
            es[i].tell(xs[i], part.tolist())
            gens[i] += 1
            best[i] = min(best[i], float(part.min()))
        left -= len(active)
        rounds += 1
        if g.halve_every and rounds % g.halve_every == 0 and len(active) > 1:
            active = sorted(active, key=lambda i: best[i])[: (len(active) + 1) // 2]
    return gens


def _new_es(ctx: Context, x0, sigma0, popsize, seed):
    """A pycma CMA-ES in the unit box (log-gains scaled to [0, 1]) from ``x0`` (theta)."""
    import cma

    return cma.CMAEvolutionStrategy(
        ctx.space.to_unit(x0),
        sigma0,
        {
            "bounds": [0.0, 1.0],
            "popsize": popsize,
            "seed": seed + 1,
            "verbose": -9,
            "tolx": 0.0,
            "tolfun": 0.0,
            "tolstagnation": 10**9,
        },
    )


def gradient_direction(ctx: Context, theta, step: int) -> np.ndarray:
    """Descent direction (dim,) in log-gain coordinates at ``theta``: the polish's smoothed,
    weighted log-sum-exp minimax direction at its final temperature (counted in the budget
    as ``global-search-gradient``)."""
    cfg = ctx.config.polish
    losses, grads = smoothed_gradients(
        ctx.space,
        np.asarray(theta, float)[None, :],
        ctx.margin.coarse,
        cfg,
        seed=ctx.seed,
        step=10**6 + step,
        vmax=ctx.kw["vmax"],
        duration=ctx.kw["duration"],
        mesh=ctx.mesh,
        budget=ctx.budget,
        stage="global-search-gradient",
    )
    w = ctx.margin.weights
    direction, _ = minimax_direction(losses * w, grads * w[:, None], cfg.temperature_end)
    return direction[0]


def _inject_gradient(ctx: Context, es, gen: int):
    """Inject the mean moved along -C g (the smoothed minimax gradient at the mean)."""
    width = ctx.space.log_width
    mean = np.clip(es.mean, 0.0, 1.0)
    d = gradient_direction(ctx, ctx.space.from_unit(mean), gen)  # theta coords
    nat = es.C @ (d * width)  # -C g in unit coords, since g_x = width * g_theta
    if np.any(nat):
        es.inject([mean + nat * (10.0 / np.linalg.norm(nat))])


def cma_search(
    ctx: Context,
    x0,
    sigma0,
    popsize,
    seed,
    max_runs,
    stage,
    max_generations=None,
    gradient=False,
):
    """CMA-ES (pycma) in the unit box (log-gains scaled) on the margin score, one batch per
    generation, until ``max_runs`` more runs (exactly: the last generation may be partial) or
    ``max_generations``. Every scored gain set is recorded in ``ctx.visited``.

    With ``gradient``, each generation first takes the smoothed minimax gradient at the
    distribution mean and injects the step along the natural-gradient direction -C g (C the
    covariance, g in unit-box coordinates) as one of the population (`es.inject`, which
    rescales it to the length of a typical sample: Hansen 2011, "Injecting external solutions
    into CMA-ES"); if it is good, CMA-ES moves its mean and covariance towards it."""
    space, per_set = ctx.space, ctx.margin.runs_per_set
    es = _new_es(ctx, x0, sigma0, popsize, seed)
    end = ctx.budget.total + max_runs
    gen, next_milestone = 0, 0.25
    while max_generations is None or gen < max_generations:
        left = end - ctx.budget.total
        if left < per_set:
            break
        if gradient and left >= (popsize + 2 * len(ctx.margin.coarse)) * per_set:
            _inject_gradient(ctx, es, gen)
        xs = es.ask()
        if left < len(xs) * per_set:  # last, partial generation: spend what is left, exactly
            ctx.score(space.from_unit(xs[: left // per_set]), stage)
            break
        best = min((v for v, _ in ctx.visited), default=np.inf)
        scores = ctx.score(space.from_unit(xs), stage, threshold=best)
        es.tell(xs, scores.tolist())
        gen += 1
        if max_generations is None and ctx.budget.total - (end - max_runs) >= (
            next_milestone * max_runs
        ):
            ctx.monitor(f"CMA-ES generation {gen}")
            next_milestone += 0.25
    return gen
