"""Multi-start gradient tuning: Adam on log-gains through the whole smoothed closed loop.

The starts are a batch axis: one jitted function (split over the devices with `shard_map`)
computes, for all starts at once, the smoothed objective of every benchmark run, its gradient
(reverse mode through every 1 ms period) and the update. Per start:

* the candidate is accepted if its loss is finite and at most ``1 + reject_tol`` times the
  loss of the start's last accepted point (the *anchor*) (and, with ``reject_divergence``, no
  more of its runs diverge); otherwise it is rejected: the start goes back to its anchor and
  the step factor is halved (after an accepted step it grows x1.25 up to ``max_step_scale``);
* the update is Adam (cosine-decayed step, in log-gain units) on the clipped gradient at the
  anchor, projected onto the gain box. Non-finite losses or gradients are skipped the same way.

``eps`` (the SM-ADRC tanh width) is an argument, so annealing it never recompiles. The starts
are picked by screening ``screen`` candidates on the exact model; every ``eval_every`` steps
all starts are scored on the exact model (exact sign and friction) and the best distinct
exactly-scored gain sets are kept in a pool (the final pick re-scores them in float64).

The state is plain NumPy (`SearchState`), so a run can be checkpointed after any step and
resumed to the same result.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .config import SearchConfig
from .problem import Problem, ScenarioSet, exact_fn, over_devices, update_pool


class Anchor(NamedTuple):
    """The last accepted point of every start: the next update is taken from here."""

    theta: Any  # (S, dim)
    loss: Any  # (S,) smoothed objective there (inf: none yet)
    n_diverged: Any  # (S,) how many of its runs diverged
    grad: Any  # (S, dim) its gradient
    opt_state: Any  # optimiser state before the update from this point


@dataclasses.dataclass
class SearchState:
    """Everything needed to continue a search (NumPy arrays and plain Python values)."""

    step: int
    theta: np.ndarray  # (S, dim) log-gains of every start, to be evaluated at this step
    opt_state: Any  # optax state after the update that produced theta (leading start axis)
    anchor: Anchor
    scale: np.ndarray  # (S,) step-size factor (halved on a rejected step)
    best_theta: np.ndarray  # (dim,)
    best_value: float  # exact objective of best_theta (inf before the first evaluation)
    pool: list  # the best distinct exactly-scored (value, theta) pairs, for the final pick
    runs: int  # simulated closed-loop runs so far (screening + gradient runs + exact scoring)
    skipped: np.ndarray  # (S,) steps with a non-finite loss or gradient (rejected, not applied)
    rejected: np.ndarray  # (S,) steps rejected because the loss rose by more than reject_tol
    history: dict  # lists, see `new_history`
    elapsed: float  # s of search wall time so far (informative only)


def new_history() -> dict:
    return {
        "step": [],  # steps at which the smoothed objective was recorded
        "eps": [],
        "loss": [],  # (S,) smoothed objective of every start's candidate at this step
        "accepted": [],  # best smoothed objective over the starts' accepted points
        "runs": [],  # runs simulated after this step
        "eval_step": [],  # steps at which all starts were scored exactly
        "eval_runs": [],
        "eval_loss": [],  # (S,) exact objective
        "best": [],  # best exact objective so far (after this evaluation)
    }


def eps_schedule(config: SearchConfig, step: int) -> float:
    """Geometric annealing of the tanh width from eps_start to eps_end in ``eps_stages``
    equal stages (constant within a stage, so that losses within a stage are comparable)."""
    stages = min(config.eps_stages, config.steps)
    if stages <= 1:
        return float(config.eps_end)
    stage = min(step * stages // config.steps, stages - 1)
    return float(config.eps_start * (config.eps_end / config.eps_start) ** (stage / (stages - 1)))


def make_optimizer(config: SearchConfig) -> optax.GradientTransformation:
    """Clip (global norm, per start) then Adam with a cosine-decayed step (log-gain units)."""
    schedule = optax.cosine_decay_schedule(
        config.learning_rate,
        max(config.steps, 1),
        alpha=config.final_learning_rate / config.learning_rate,
    )
    return optax.chain(optax.clip_by_global_norm(config.clip_norm), optax.adam(schedule))


def candidate_thetas(problem: Problem, config: SearchConfig, seed: int) -> np.ndarray:
    """The initial candidates, shape (max(starts, screen), dim).

    Candidate 0 is the initial (paper) gains; of the others, the first half are log-normal
    around it (std ``init_spread``) and the rest log-uniform in the gain box.
    """
    space = problem.space
    base = space.encode()
    count = max(config.starts, config.screen)
    rng = np.random.default_rng(seed)
    n_normal = (count - 1) // 2 if config.screen else count - 1
    normal = base[None, :] + rng.standard_normal((n_normal, base.size)) * config.init_spread
    uniform = rng.uniform(space.log_lower, space.log_upper, (count - 1 - n_normal, base.size))
    return space.project_np(np.concatenate([base[None, :], normal, uniform]))


def _select(mask, new, old):
    def pick(a, b):
        m = mask.reshape(mask.shape + (1,) * (jnp.ndim(a) - mask.ndim))
        return jnp.where(m, a, b)

    return jax.tree.map(pick, new, old)


GROW, SHRINK = 1.25, 0.5  # step-size factor after an accepted / a rejected step


@functools.lru_cache(maxsize=32)
def _compiled(problem: Problem, config: SearchConfig, mesh):
    """The jitted step and exact evaluation for one problem (cached: one compile each)."""
    optimizer = make_optimizer(config)
    tol = config.reject_tol
    max_scale = config.max_step_scale
    guard_divergence = config.reject_divergence

    def total_loss(theta, eps, scenarios):
        losses, metrics = problem.smooth_losses(theta, eps, scenarios)
        return jnp.sum(losses), (losses, jnp.sum(metrics.diverged, axis=-1, dtype=jnp.int32))

    def step(theta, opt_state, anchor: Anchor, scale, eps, scenarios):
        vg = jax.value_and_grad(total_loss, has_aux=True)
        (_, (losses, n_div)), grads = vg(theta, eps, scenarios)
        finite = jnp.isfinite(losses) & jnp.all(jnp.isfinite(grads), axis=-1)
        ok = finite & (losses <= anchor.loss * (1.0 + tol))
        if guard_divergence:
            ok = ok & (n_div <= anchor.n_diverged)
        grads = jnp.where(finite[:, None], grads, 0.0)
        acc = _select(ok, Anchor(theta, losses, n_div, grads, opt_state), anchor)
        scale = jnp.where(ok, jnp.minimum(max_scale, scale * GROW), scale * SHRINK)
        updates, new_opt = jax.vmap(optimizer.update)(acc.grad, acc.opt_state, acc.theta)
        new_theta = problem.space.project(acc.theta + scale[:, None] * updates)
        return new_theta, new_opt, acc, scale, losses, ok, finite, jnp.linalg.norm(grads, axis=-1)

    exact = exact_fn(problem, mesh)
    init = jax.jit(jax.vmap(optimizer.init))
    return over_devices(step, mesh, 4), exact, init


def init_search(
    problem: Problem,
    config: SearchConfig,
    seed: int,
    mesh=None,
    scenarios: ScenarioSet | None = None,
) -> SearchState:
    """A fresh search state.

    Without screening the starts are the first ``starts`` candidates. With ``screen`` > 0 all
    candidates are scored on the exact model (in batches of ``starts``, reusing the compiled
    evaluation; the runs are counted) and the best ``starts`` of them become the starts.
    """
    cands = candidate_thetas(problem, config, seed)
    _, exact, init = _compiled(problem, config, mesh)
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64)
    history = new_history()
    runs, best_value, best_theta = 0, math.inf, cands[0].copy()
    if config.screen:
        scenarios = problem.scenario_set() if scenarios is None else scenarios
        n = config.starts
        padded = np.concatenate([cands, cands[: (-len(cands)) % n]])
        scores = np.concatenate(
            [
                np.asarray(exact(jnp.asarray(padded[i : i + n], dtype), scenarios))
                for i in range(0, len(padded), n)
            ]
        )[: len(cands)].astype(float)
        runs = len(padded) * scenarios.size
        scores = np.where(np.isfinite(scores), scores, np.inf)
        order = np.argsort(scores, kind="stable")
        best_value, best_theta = float(scores[order[0]]), cands[order[0]].copy()
        history["screen_loss"] = scores.tolist()
        history["eval_step"].append(-1)
        history["eval_runs"].append(runs)
        history["eval_loss"].append(scores.tolist())
        history["best"].append(best_value)
        pool = update_pool([], cands, scores, config.pool, tag=-1)
        theta = cands[np.sort(order[:n])]
    else:
        pool = []
        theta = cands[: config.starts]
    opt_state = jax.tree.map(np.asarray, init(jnp.asarray(theta, dtype)))
    n = config.starts
    anchor = Anchor(
        theta.copy(),
        np.full(n, np.inf),
        np.full(n, 10**6, dtype=np.int32),
        np.zeros_like(theta),
        opt_state,
    )
    return SearchState(
        step=0,
        theta=theta,
        opt_state=opt_state,
        anchor=anchor,
        scale=np.ones(n),
        best_theta=best_theta,
        best_value=best_value,
        pool=pool,
        runs=runs,
        skipped=np.zeros(n, dtype=int),
        rejected=np.zeros(n, dtype=int),
        history=history,
        elapsed=0.0,
    )


def _evaluate(state: SearchState, exact, scenarios, n_runs, dtype, pool_size):
    losses = np.asarray(exact(jnp.asarray(state.theta, dtype), scenarios), dtype=float)
    state.runs += state.theta.shape[0] * n_runs
    _record_scores(state, state.theta, losses, pool_size)


def _record_scores(state: SearchState, theta, losses, pool_size):
    """Keep the best exactly-scored gain sets; log the scores of this evaluation."""
    state.pool = update_pool(state.pool, theta, losses, pool_size, tag=state.step)
    finite = np.where(np.isfinite(losses), losses, np.inf)
    i = int(np.argmin(finite))
    if finite[i] < state.best_value:
        state.best_value = float(finite[i])
        state.best_theta = np.asarray(theta[i], dtype=float).copy()
    h = state.history
    h["eval_step"].append(state.step)
    h["eval_runs"].append(state.runs)
    h["eval_loss"].append(losses.tolist())
    h["best"].append(state.best_value)


def run_search(
    problem: Problem,
    config: SearchConfig,
    state: SearchState,
    *,
    scenarios: ScenarioSet | None = None,
    mesh=None,
    progress: Callable[[SearchState, dict], None] | None = None,
    checkpoint: Callable[[SearchState], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    stop_after: int | None = None,
) -> SearchState:
    """Advance ``state`` (in place) to ``config.steps`` steps; returns it.

    Each step: (every ``eval_every`` steps) score all starts exactly, then one jitted
    gradient step of all starts. After the last step all starts are scored once more. After
    every step ``checkpoint(state)`` and ``progress(state, info)`` are called; the loop stops
    early (state consistent, resumable) when ``should_stop()`` is true or after ``stop_after``
    steps in total.
    """
    step_fn, exact, _ = _compiled(problem, config, mesh)
    scenarios = problem.scenario_set() if scenarios is None else scenarios
    n_runs = scenarios.size
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64)
    end = config.steps if stop_after is None else min(config.steps, stop_after)
    h = state.history
    free_scores = problem.search_is_exact  # the step's own losses are exact scores
    uses_eps = problem.controller == "sm-adrc" and problem.sign == "smooth"
    while state.step < end and not (should_stop is not None and should_stop()):
        t0 = time.perf_counter()
        if state.step % config.eval_every == 0 and not free_scores:
            _evaluate(state, exact, scenarios, n_runs, dtype, config.pool)
        if free_scores:
            scored_theta = state.theta.copy()
        eps = eps_schedule(config, state.step)
        if uses_eps and state.step and eps != eps_schedule(config, state.step - 1):
            # a new stage changes the objective: the anchors' losses are no longer comparable
            state.anchor = state.anchor._replace(
                loss=np.full_like(state.anchor.loss, np.inf),
                n_diverged=np.full_like(state.anchor.n_diverged, 10**6),
            )
        theta, opt_state, anchor, scale, losses, ok, finite, gnorm = step_fn(
            jnp.asarray(state.theta, dtype),
            jax.tree.map(jnp.asarray, state.opt_state),
            jax.tree.map(jnp.asarray, state.anchor),
            jnp.asarray(state.scale, dtype),
            jnp.asarray(eps, dtype),
            scenarios,
        )
        losses, ok, finite = np.asarray(losses, dtype=float), np.asarray(ok), np.asarray(finite)
        state.theta = np.asarray(theta, dtype=float)
        state.opt_state = jax.tree.map(np.asarray, opt_state)
        state.anchor = Anchor(*jax.tree.map(np.asarray, tuple(anchor)))
        state.scale = np.asarray(scale, dtype=float)
        state.runs += state.theta.shape[0] * n_runs
        state.skipped = state.skipped + ~finite
        state.rejected = state.rejected + (finite & ~ok)
        h["step"].append(state.step)
        h["eps"].append(eps)
        h["loss"].append(losses.tolist())
        acc_loss = state.anchor.loss[np.isfinite(state.anchor.loss)]
        h["accepted"].append(float(acc_loss.min()) if acc_loss.size else math.inf)
        h["runs"].append(state.runs)
        if free_scores:
            _record_scores(state, scored_theta, losses, config.pool)
        state.step += 1
        if state.step == config.steps:
            _evaluate(state, exact, scenarios, n_runs, dtype, config.pool)
        state.elapsed += time.perf_counter() - t0
        if checkpoint is not None:
            checkpoint(state)
        if progress is not None:
            progress(state, {"eps": eps, "loss": losses, "grad_norm": np.asarray(gnorm)})
    return state
