"""Gradient stage: polish the best candidates with smoothed, minimax-aware, line-searched steps.

Per step and candidate: the bounded IAE of every run and its gradient (forward mode, one
`jax.jvp` of the batch per free gain; switching law as tanh(s / eps)), averaged over
``copies`` perturbed copies (randomized smoothing). Trials at ``trials`` lengths rho = radius
x 2^(1-j) (max norm): the LP step minimising the linearised worst run max_r L_r + g_r . step in
the trust region, and Adam's direction (`optax.adam`, one state per candidate) for the
gradient of T log sum exp(L_r / T) (T = tau mean(L), tau annealed from ``temperature_start``
to ``temperature_end``: early steps lower every bad run, late steps the worst one). All trials
are scored as one batch on the exact objective (raced); the best is taken if it beats the
candidate (radius x1.5), else the radius shrinks; a converged candidate (radius under
``min_radius``) makes room for the next start of the queue, and every ``halve_every`` steps the
worse half stops. The state (`PolishState`) is plain JSON-able NumPy.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..sharding import batch_jit, mesh_size, round_up
from ..simulate import run_closed_loop
from .evaluate import Budget, Model, as_float, bucket, case_arrays, gain_offsets
from .targets import GainSpace, build_controller


class PolishSettings(NamedTuple):
    """Everything one polish step reads (the pipeline builds it from ``[polish]`` or
    ``[refine]``)."""

    starts: int  # candidates polished at a time
    queue: int  # further starts that replace a converged candidate
    steps: int
    copies: int  # perturbed copies per gradient (randomized smoothing)
    sigma: float  # log-gain jitter of the copies
    eps: float  # tanh width of the gradient model's switching law, rad/s
    radius: float  # initial trust radius, log units
    substeps: int  # plant substeps of the gradient model
    halve_every: int = 2  # every this many steps the worse half stops (0: never)
    min_radius: float = 0.005  # a candidate whose radius falls below this has converged
    shrink: float = 0.5  # radius factor after a step that found nothing better
    trials: int = 2  # step lengths (an LP step and an LSE step each)
    temperature_start: float = 0.1  # log-sum-exp temperature / mean loss, annealed ...
    temperature_end: float = 0.02  # ... geometrically to this


@functools.lru_cache(maxsize=16)
def loss_and_grad_fn(space: GainSpace, model: Model, mesh):
    """Jitted (eps, (theta (N, d), scen, ratio, plant)) -> (loss (N,), dloss/dtheta (N, d)).

    One `jax.jvp` of the whole batch per free gain (tangent k = gain k of every run; run n
    depends on its own theta only, so its output tangent is dloss_n/dtheta_nk), the d tangents
    batched gain-major, (d, N): XLA:CPU vectorises over the runs."""
    config = model.sim_config()

    def run_loss(th, sc, m, pl, eps):
        ctrl, gains = build_controller(space.target, space.full_vector(th), model.law, eps)
        return run_closed_loop(ctrl, gains, sc, m, pl, config, False).metrics.iae_bounded

    def flat(shared, batched):
        (eps,) = shared
        theta, scen, ratio, plant = batched

        def batch_loss(th):
            return jax.vmap(run_loss, in_axes=(0, 0, 0, 0, None))(th, scen, ratio, plant, eps)

        d = theta.shape[1]
        basis = jnp.broadcast_to(jnp.eye(d, dtype=theta.dtype)[:, None, :], (d, *theta.shape))
        value, cols = jax.vmap(
            lambda tangent: jax.jvp(batch_loss, (theta,), (tangent,)), out_axes=(None, 0)
        )(basis)
        return value, cols.T

    return batch_jit(flat, mesh)


def smoothed_gradients(space, thetas, cases, cfg, rng, *, vmax, duration, mesh, budget, stage):
    """Per candidate and run: mean loss L (K, R) and mean gradient G (K, R, d) over the copies
    (the first copy is the candidate itself)."""
    k, c, r = thetas.shape[0], cfg.copies, len(cases)
    jitter = rng.standard_normal((k, c, space.dim)) * cfg.sigma
    jitter[:, 0] = 0.0
    theta = space.clip(thetas[:, None, :] + jitter).reshape(k * c, space.dim)
    theta = np.repeat(theta, r, axis=0) + np.tile(
        space.from_log_gains(gain_offsets(cases, space.dim)), (k * c, 1)
    )
    scen, ratios, plant = case_arrays(list(cases) * (k * c), duration)
    model = Model(law="smooth", substeps=cfg.substeps, vmax=vmax)
    fn = loss_and_grad_fn(space, model, mesh)
    n = theta.shape[0]
    size = round_up(bucket(n), mesh_size(mesh))
    pad = np.concatenate([np.arange(n), np.full(size - n, n - 1)])
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64)
    batched = jax.tree.map(
        lambda x: as_float(np.asarray(x)[pad], dtype), (theta, scen, ratios, plant)
    )
    t0 = time.perf_counter()
    loss, grad = fn((jnp.asarray(cfg.eps, dtype),), batched)
    loss = np.asarray(loss, float)[:n].reshape(k, c, r)
    grad = np.asarray(grad, float)[:n].reshape(k, c, r, space.dim)
    budget.add(stage, n, time.perf_counter() - t0)
    finite = np.isfinite(loss) & np.all(np.isfinite(grad), axis=-1)
    w = finite / np.maximum(finite.sum(axis=1, keepdims=True), 1)
    mean_loss = np.sum(np.where(finite, loss, 0.0) * w, axis=1)
    mean_grad = np.sum(np.where(finite[..., None], grad, 0.0) * w[..., None], axis=1)
    return mean_loss, mean_grad


def minimax_direction(losses, grads, tau):
    """Unit descent direction (K, d) of T logsumexp(L/T) with T = tau mean(L), and weights."""
    t = tau * np.maximum(np.mean(losses, axis=-1, keepdims=True), 1e-12)
    z = (losses - losses.max(axis=-1, keepdims=True)) / t
    w = np.exp(z)
    w /= w.sum(axis=-1, keepdims=True)
    g = np.einsum("kr,krd->kd", w, grads)
    norm = np.linalg.norm(g, axis=-1, keepdims=True)
    return -g / np.where(norm > 0, norm, 1.0), w


def minimax_lp_step(losses, grads, theta, radius, lower, upper):
    """Steps (K, d) minimising the linearised worst case max_r L_r + g_r . step over the
    trust region |step_i| <= radius_k (and the box): a small LP per candidate (HiGHS)."""
    from scipy.optimize import linprog

    k_sets, _, dim = grads.shape
    steps = np.zeros((k_sets, dim))
    for k in range(k_sets):
        lo = np.maximum(-radius[k], lower - theta[k])
        hi = np.minimum(radius[k], upper - theta[k])
        res = linprog(
            np.r_[np.zeros(dim), 1.0],
            A_ub=np.c_[grads[k], -np.ones(grads.shape[1])],
            b_ub=-losses[k],
            bounds=[*zip(lo, hi, strict=True), (None, None)],
            method="highs",
        )
        if res.status == 0:
            steps[k] = res.x[:dim]
    return steps


# The direction of the gradient trials: Adam's update of the log-sum-exp gradient (its size
# is the trust radius's, so the learning rate only scales what is normalised away).
ADAM = optax.adam(1.0)


def adam_init(theta) -> dict:
    """A fresh Adam state (JSON-able) for each row of ``theta`` (K, d)."""
    st = jax.vmap(ADAM.init)(jnp.asarray(np.asarray(theta, float)))
    return {k: np.asarray(v).tolist() for k, v in st[0]._asdict().items()}


def adam_directions(adam: dict, rows, grads):
    """Adam's update for the candidates ``rows`` given their gradients (n, d), scaled to
    max norm 1; updates their rows of ``adam`` in place."""
    state = optax.ScaleByAdamState(
        *(jnp.asarray(np.asarray(adam[k])[rows]) for k in ("count", "mu", "nu"))
    )
    updates, new = jax.vmap(lambda g, s: ADAM.update(g, (s, optax.EmptyState())))(
        jnp.asarray(grads), state
    )
    for k, v in new[0]._asdict().items():
        arr = np.asarray(adam[k])
        arr[rows] = np.asarray(v)
        adam[k] = arr.tolist()
    u = np.asarray(updates, float)
    norm = np.max(np.abs(u), axis=-1, keepdims=True)
    return u / np.where(norm > 0, norm, 1.0)


@dataclasses.dataclass
class PolishState:
    """Candidates being polished: theta (K, d), margin score (K,), step radius (K,), and the
    queue of further starts (score, theta) that replace a candidate once it has converged."""

    theta: np.ndarray
    score: np.ndarray
    radius: np.ndarray
    step: int = 0
    history: list = dataclasses.field(default_factory=list)  # per step: best score, runs
    queue: list = dataclasses.field(default_factory=list)
    converged: list = dataclasses.field(default_factory=list)  # (score, theta) of finished ones
    adam: dict = dataclasses.field(default_factory=dict)  # per candidate: count, mu, nu

    def __post_init__(self):
        if not self.adam:
            self.adam = adam_init(self.theta)

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        return {k: v.tolist() if isinstance(v, np.ndarray) else v for k, v in out.items()}

    @classmethod
    def from_json(cls, d: dict) -> PolishState:
        arrays = {k: np.asarray(d[k], float) for k in ("theta", "score", "radius")}
        return cls(
            **arrays,
            step=int(d["step"]),
            history=list(d["history"]),
            queue=[list(q) for q in d["queue"]],
            converged=[list(c) for c in d["converged"]],
            adam=dict(d["adam"]),
        )

    def active(self, cfg: PolishSettings) -> bool:
        """Whether another step is due: steps left and a candidate not converged."""
        return self.step < cfg.steps and bool(np.any(self.radius >= cfg.min_radius))


def init_polish(thetas, scores, cfg: PolishSettings) -> PolishState:
    """The first ``cfg.starts`` (theta, score) pairs are polished; the rest wait in the queue."""
    thetas, scores = np.asarray(thetas, float), np.asarray(scores, float)
    k = cfg.starts
    queue = [[float(v), t.tolist()] for v, t in zip(scores[k:], thetas[k:], strict=True)]
    return PolishState(
        thetas[:k].copy(),
        scores[:k].copy(),
        np.full(min(k, len(scores)), cfg.radius),
        queue=queue,
    )


def halve(state: PolishState, cfg: PolishSettings):
    """Successive halving: after every ``halve_every`` steps the worse half of the candidates
    still being polished (by margin score) stops (radius -1: recorded, not restarted)."""
    if not cfg.halve_every or state.step % cfg.halve_every:
        return
    active = np.nonzero(state.radius >= cfg.min_radius)[0]
    worse = active[np.argsort(state.score[active], kind="stable")][(active.size + 1) // 2 :]
    for k in worse:
        state.converged.append([float(state.score[k]), state.theta[k].tolist()])
        state.radius[k] = -1.0


def restart_converged(state: PolishState, cfg: PolishSettings):
    """A candidate whose radius fell under ``min_radius`` is recorded and replaced by the next
    start in the queue (radius reset), so the budget keeps improving new basins."""
    for k in np.nonzero((state.radius >= 0.0) & (state.radius < cfg.min_radius))[0]:
        if not state.queue:
            break
        state.converged.append([float(state.score[k]), state.theta[k].tolist()])
        score, theta = state.queue.pop(0)
        state.theta[k], state.score[k], state.radius[k] = theta, score, cfg.radius
        fresh = adam_init(np.zeros((1, state.theta.shape[1])))
        for key, value in fresh.items():  # a new start: a new Adam state
            rows = list(state.adam[key])
            rows[k] = value[0]
            state.adam[key] = rows


def polish_step(
    state: PolishState,
    space,
    cases,
    cfg: PolishSettings,
    objective,
    rng: np.random.Generator,
    *,
    vmax,
    duration,
    mesh,
    budget: Budget,
    weights=None,
    stage="polish",
) -> PolishState:
    """One step for every candidate that has not converged (in place); returns the state.

    ``objective(thetas, stage, threshold, groups)`` scores trials (raced against
    ``threshold``; ``groups``: each trial's candidate);
    ``weights`` (one per case) scale each run's loss and gradient, as in the margin score; the
    runs are counted as ``{stage}-gradient`` and ``{stage}-line-search``."""
    active = np.nonzero(state.radius >= cfg.min_radius)[0]
    if active.size == 0:
        state.step += 1
        return state
    frac = state.step / max(cfg.steps - 1, 1)
    tau = cfg.temperature_start * (cfg.temperature_end / cfg.temperature_start) ** frac
    losses, grads = smoothed_gradients(
        space,
        state.theta[active],
        cases,
        cfg,
        rng,
        vmax=vmax,
        duration=duration,
        mesh=mesh,
        budget=budget,
        stage=f"{stage}-gradient",
    )
    if weights is not None:
        losses, grads = losses * weights, grads * np.asarray(weights)[:, None]
    # per step length rho: the LP step in the trust region |step| <= rho, and rho along the
    # log-sum-exp direction at the annealed temperature
    lengths = state.radius[active, None] * 2.0 ** (1 - np.arange(cfg.trials))[None, :]
    theta = state.theta[active]
    _, w = minimax_direction(losses, grads, tau)
    lse = adam_directions(state.adam, active, np.einsum("kr,krd->kd", w, grads))
    steps = [
        minimax_lp_step(losses, grads, theta, lengths[:, j], space.log_lower, space.log_upper)
        for j in range(cfg.trials)
    ]
    steps += [lengths[:, j, None] * lse for j in range(cfg.trials)]
    trials = theta[:, None, :] + np.stack(steps, axis=1)  # (active, 2 x trials, d)
    n_trials = trials.shape[1]
    trials = space.clip(trials.reshape(-1, space.dim))
    current = np.repeat(state.score[active], n_trials)
    groups = np.repeat(active, n_trials)
    scores = objective(trials, f"{stage}-line-search", threshold=current, groups=groups)
    scores = scores.reshape(active.size, n_trials)
    for i, k in enumerate(active):
        j = int(np.argmin(scores[i]))
        if scores[i, j] < state.score[k]:
            state.theta[k] = trials[i * n_trials + j]
            state.score[k] = scores[i, j]
            state.radius[k] = min(lengths[i, j % cfg.trials] * 1.5, 4.0 * cfg.radius)
        else:
            state.radius[k] *= cfg.shrink
    restart_converged(state, cfg)
    state.step += 1
    halve(state, cfg)
    best = min([*state.score, *(c[0] for c in state.converged)])
    state.history.append(
        {
            "step": state.step,
            "best": float(best),
            "runs": budget.total,
            "active": int(active.size),
            "tau": float(tau),
        }
    )
    return state
