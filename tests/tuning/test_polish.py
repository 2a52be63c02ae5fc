"""The gradient stage (`tuning.polish`): forward-mode gradients, minimax steps, halving."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import CASES, SHORT

from flexarm_jax.tuning import Budget, GainSpace, Model, evaluate
from flexarm_jax.tuning.config import config_from_dict
from flexarm_jax.tuning.evaluate import as_float, case_arrays
from flexarm_jax.tuning.pipeline import polish_settings
from flexarm_jax.tuning.polish import (
    PolishState,
    halve,
    loss_and_grad_fn,
    minimax_direction,
    minimax_lp_step,
    polish_step,
    restart_converged,
    smoothed_gradients,
)

KW = {"vmax": 10.0, "duration": SHORT, "mesh": None}


def settings(**over):
    return polish_settings(config_from_dict({"margin": {"substeps": 2}}))._replace(**over)


@pytest.mark.parametrize("target", ["pid", "pid-df"])
def test_forward_mode_gradient_matches_central_differences(target):
    """One jvp of the batch per free gain gives each run its own row's derivatives, also for
    an option target (``pid-df``: PID's derivative filter, rad/s)."""
    space = GainSpace.default(
        target, initial={"derivative_filter": 100.0} if "df" in target else None
    )
    model = Model(law="smooth", friction="smooth", substeps=2)
    theta = np.stack(
        [space.encode(), space.clip(space.encode() + 0.1 * (-1.0) ** np.arange(space.dim))]
    )
    rows = np.repeat(theta, len(CASES), axis=0)
    scen, ratios, plant = case_arrays(list(CASES) * 2, SHORT)
    args = jax.tree.map(lambda x: as_float(x, jnp.float64), (rows, scen, ratios, plant))
    loss, grad = loss_and_grad_fn(space, model, None)((jnp.asarray(0.01),), args)
    grad = np.asarray(grad).reshape(2, len(CASES), space.dim)
    assert np.all(np.abs(grad[0] - grad[1]) > 1e-6 * np.abs(grad[0]))
    h = 1e-5
    for i in range(space.dim):
        e = np.zeros(space.dim)
        e[i] = h
        plus = evaluate(space, theta + e, CASES, model, duration=SHORT).iae_bounded
        minus = evaluate(space, theta - e, CASES, model, duration=SHORT).iae_bounded
        np.testing.assert_allclose(grad[..., i], (plus - minus) / (2 * h), rtol=2e-4, atol=1e-9)
    np.testing.assert_allclose(
        np.asarray(loss).reshape(2, -1),
        evaluate(space, theta, CASES, model, duration=SHORT).iae_bounded,
        rtol=1e-12,
    )


def test_minimax_direction_weights_the_worst_run_and_the_lp_step_lowers_it():
    losses = np.array([[1.0, 2.0, 10.0]])
    grads = np.array([[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]])
    d, w = minimax_direction(losses, grads, tau=0.05)
    assert w[0, 2] > 0.999
    np.testing.assert_allclose(d[0], -np.array([1.0, 1.0]) / np.sqrt(2), atol=1e-6)
    _, w_hot = minimax_direction(losses, grads, tau=100.0)
    assert np.ptp(w_hot) < 0.01  # high temperature: about the mean
    # the LP step minimises max_r L_r + g_r . step in the box |step| <= 0.5: the worst run
    # (10 + s1 + s2) falls by 1 at the corner (-0.5, -0.5)
    step = minimax_lp_step(losses, grads, np.zeros((1, 2)), [0.5], -np.ones(2), np.ones(2))
    np.testing.assert_allclose(step[0], [-0.5, -0.5], atol=1e-9)


def test_successive_halving_keeps_the_better_half_and_never_restarts_it():
    cfg = settings(halve_every=2)
    scores = np.array([5.0, 1.0, 7.0, 3.0, 2.0, 8.0, 4.0, 6.0])
    state = PolishState(
        np.arange(8.0)[:, None] * np.ones((1, 3)),
        scores.copy(),
        np.full(8, cfg.radius),
        step=1,
        queue=[[0.5, [9.0, 9.0, 9.0]]],
    )
    halve(state, cfg)  # step 1: not a halving step
    assert np.all(state.radius == cfg.radius)
    state.step = 2
    halve(state, cfg)
    active = np.nonzero(state.radius >= cfg.min_radius)[0]
    assert sorted(active) == [1, 3, 4, 6]  # scores 1, 3, 2, 4
    assert sorted(c[0] for c in state.converged) == [5.0, 6.0, 7.0, 8.0]
    restart_converged(state, cfg)  # the stopped ones are not converged: no restart
    assert len(state.queue) == 1 and state.radius[0] < 0
    state.radius[1] = cfg.min_radius / 2  # a survivor that converged is restarted
    restart_converged(state, cfg)
    assert not state.queue and state.score[1] == 0.5 and state.radius[1] == cfg.radius
    state.step = 4
    halve(state, cfg)  # 4 active -> 2; odd counts keep the larger half
    assert np.count_nonzero(state.radius >= cfg.min_radius) == 2
    assert PolishState.from_json(state.to_json()).to_json() == state.to_json()


def test_a_step_moves_only_to_a_better_score_and_counts_its_runs():
    """On a quadratic objective the accepted trial lowers the score, a failed step shrinks the
    radius; the gradient and line-search runs are counted by stage."""
    space = GainSpace.default("adrc")
    cfg = settings(copies=2, steps=3, starts=2, queue=0)
    theta = np.stack([space.encode({"wc": 3.0, "wo": 30.0, "bhat": 40.0}), space.encode()])
    target = theta[0] + 0.05

    def objective(thetas, stage, threshold, groups):
        assert groups.tolist() == [0] * 2 * cfg.trials + [1] * 2 * cfg.trials
        budget.add(stage, len(thetas))
        s = np.sum((thetas - target) ** 2, axis=1)
        s[1::4] = np.inf  # some trials never win
        return s

    budget = Budget()
    start = np.sum((theta - target) ** 2, axis=1)
    state = PolishState(theta.copy(), start.copy(), np.full(2, cfg.radius))
    state = polish_step(
        state, space, CASES, cfg, objective, np.random.default_rng(1), budget=budget, **KW
    )
    assert np.all(state.score <= start) and state.step == 1
    assert budget.runs["polish-gradient"] == 2 * cfg.copies * len(CASES)
    assert budget.runs["polish-line-search"] == 2 * 2 * cfg.trials
    moved = state.score < start
    assert np.all(state.radius[~moved] == cfg.radius * cfg.shrink)
    assert state.history[-1]["best"] == pytest.approx(state.score.min())


def test_smoothed_gradients_average_the_copies_the_first_being_the_candidate():
    space = GainSpace.default("adrc")
    theta = space.encode({"wc": 3.0, "wo": 30.0, "bhat": 40.0})[None]
    one = settings(copies=1)
    loss1, _ = smoothed_gradients(
        space, theta, CASES, one, np.random.default_rng(0), budget=Budget(), stage="g", **KW
    )
    model = Model(law="smooth", substeps=2, vmax=10.0)
    np.testing.assert_allclose(
        loss1[0], evaluate(space, theta, CASES, model, duration=SHORT).iae_bounded[0], rtol=1e-9
    )
    a = smoothed_gradients(
        space,
        theta,
        CASES,
        settings(copies=3),
        np.random.default_rng(5),
        budget=Budget(),
        stage="g",
        **KW,
    )
    b = smoothed_gradients(
        space,
        theta,
        CASES,
        settings(copies=3),
        np.random.default_rng(5),
        budget=Budget(),
        stage="g",
        **KW,
    )
    np.testing.assert_array_equal(a[1], b[1])  # the same stream: the same copies
    assert not np.allclose(a[0], loss1, rtol=1e-9)  # the jittered copies move the mean
