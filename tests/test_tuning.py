"""Robust gain tuning (flexarm_jax.tuning, optimize/tune_gains.py, flexarm tune).

Short horizons and small batches keep compile and run times small; the session runs in
float64 (conftest).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import flexarm_jax as fj
from flexarm_jax.params import PlantParams, SimConfig
from flexarm_jax.tuning import cmaes, pipeline
from flexarm_jax.tuning.config import ConfigError, config_from_dict, load_config
from flexarm_jax.tuning.evaluate import (
    DIVERGED_PENALTY,
    Budget,
    Case,
    Model,
    benchmark_cases,
    evaluate,
    jittered_cases,
    realism_cases,
    worst_score,
)
from flexarm_jax.tuning.judge import judge
from flexarm_jax.tuning.margin import MarginObjective
from flexarm_jax.tuning.polish import (
    PolishState,
    _halve,
    _restart_converged,
    minimax_direction,
    smoothed_gradients,
)
from flexarm_jax.tuning.run import (
    TuningFailed,
    TuningInterrupted,
    checkpoint_name,
    finished_result,
    provenance,
    run_tuning,
)
from flexarm_jax.tuning.screen import hard_cases, screen, screen_runs, sobol_candidates
from flexarm_jax.tuning.targets import GainSpace, default_targets, target_names, tuning_spec

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHORT = 2.5  # s: covers the start of the move (1 s) and the first mass change (2 s)
CASES = (Case("tracking", 0.5), Case("tracking", 4.0), Case("varying-mass"))

# A small, fast configuration of the whole pipeline (every stage runs).
TINY = {
    "benchmark": {"duration": SHORT, "mass_ratios": [0.5, 4.0]},
    "screen": {"candidates": 40, "keep": 6, "second_round": 0.5, "substeps": 1},
    "margin": {"copies": 1, "substeps": 2},
    "polish": {"starts": 2, "queue": 2, "steps": 2, "copies": 2, "trials": 2, "substeps": 2},
    "search": {"generations": 2, "popsize": 4, "gradient": True},
    "refine": {"steps": 1, "starts": 2},
    "baseline": {"popsize": 4},
    "judge": {"pool": 2, "substeps": [4, 8], "grid_points": 3, "grid_substeps": 4},
}


def test_targets_include_a_boundary_layer_variant_with_eps_tuned():
    assert default_targets() == ("pid", "pid-dob", "adrc", "sm-adrc", "sm-adrc-bl")
    # option targets (a controller option tuned with the gains) exist but are not defaults
    assert set(target_names()) - set(default_targets()) == {"pid-df", "pid-dob-df"}
    assert config_from_dict({}).targets == default_targets()
    bl = GainSpace.default("sm-adrc-bl")
    assert bl.names[-1] == "eps" and "eps" in bl.free
    assert "eps" not in GainSpace.default("sm-adrc").names


def test_a_ratio_gain_is_tuned_as_the_product_and_decoded_back():
    """``ratios = {lam = "wo"}`` tunes SM-ADRC's lam as lam * wo (`Controller.tuning_ratios`):
    theta holds log(lam wo), the declared box bounds the product, and every decoding (the
    traced `full_vector`, `gains_dict`, `log_gains`) gives lam back; `from_log_gains` is
    `log_gains`' inverse; ``ratios = {}`` gives the log-gains themselves."""
    cfg = config_from_dict({"gains": {"sm-adrc": {"ratios": {"lam": "wo"}}}})
    sp = cfg.gains["sm-adrc"]
    i = sp.free.index("lam")
    assert sp.ratios == (("lam", "wo"),)
    assert (sp.lower[i], sp.upper[i]) == tuning_spec("sm-adrc").ratios["lam"][1]
    g = {"wc": 2.4, "wo": 486.0, "bhat": 2467.0, "eta": 1.22, "lam": 0.006}
    theta = sp.encode(g)
    assert theta[i] == pytest.approx(np.log(0.006 * 486.0), rel=1e-12)
    back = sp.gains_dict(theta)
    assert all(back[k] == pytest.approx(v, rel=1e-12) for k, v in g.items())
    full = np.asarray(sp.full_vector(theta))
    assert full[sp.names.index("lam")] == pytest.approx(0.006, rel=1e-12)
    np.testing.assert_allclose(sp.from_log_gains(sp.log_gains(theta)), theta, atol=1e-12)
    raw = GainSpace.default("sm-adrc", ratios={})  # none: log(lam) itself, in lam's own box
    assert raw.ratios == () and (raw.lower[i], raw.upper[i]) == (1e-5, 1.0)
    np.testing.assert_allclose(sp.log_gains(theta), raw.encode(g), atol=1e-12)
    np.testing.assert_array_equal(raw.log_gains(raw.encode(g)), raw.encode(g))
    assert cfg.to_dict()["gains"]["sm-adrc"]["ratios"] == {"lam": "wo"}
    assert config_from_dict(cfg.to_dict()).gains["sm-adrc"] == sp  # settings round-trip
    # a product the controller declares no box for needs bounds (which then bound it)
    own = GainSpace.default("sm-adrc", ratios={"bhat": "wo"}, bounds={"bhat": (0.1, 100.0)})
    assert own.upper[own.free.index("bhat")] == 100.0


def test_sm_adrc_tunes_lam_times_wo_by_default_and_a_bare_lam_box_is_an_error():
    """`Controller.default_ratios`: with no ``ratios`` given, SM-ADRC (both laws) tunes
    log(lam wo) in the declared box [0.3, 30]; not when lam or wo is frozen. ``bounds.lam``
    without ``ratios`` could mean either box, so it is an error naming both choices."""
    for target in ("sm-adrc", "sm-adrc-bl"):
        sp = config_from_dict({}).gains[target]
        assert sp.ratios == (("lam", "wo"),)
        i = sp.free.index("lam")
        assert (sp.lower[i], sp.upper[i]) == (0.3, 30.0) == tuning_spec("sm-adrc").ratios["lam"][1]
    assert config_from_dict({}).gains["adrc"].ratios == ()
    frozen_wo = {"gains": {"sm-adrc": {"free": ["wc", "bhat", "eta", "lam"]}}}
    sp = config_from_dict(frozen_wo).gains["sm-adrc"]
    assert sp.ratios == () and sp.upper[sp.free.index("lam")] == 1.0
    with pytest.raises(ConfigError, match=r"\[gains.sm-adrc\] bounds.lam: .*ratios = \{\}"):
        config_from_dict({"gains": {"sm-adrc": {"bounds": {"lam": [1e-4, 0.1]}}}})
    own = {"gains": {"sm-adrc": {"bounds": {"lam": [1e-4, 0.1]}, "ratios": {}}}}
    sp = config_from_dict(own).gains["sm-adrc"]
    assert sp.ratios == () and sp.lower[sp.free.index("lam")] == 1e-4


def test_a_gain_offset_is_an_error_of_the_gains_whatever_the_coordinates():
    """A case's ``gain_offset`` is a log-gain error (the margin's `gain_spread` copies): with
    lam tuned as lam * wo, offsetting wo must not move lam. The offset run equals the run of
    the perturbed gains themselves, encoded."""
    sp = config_from_dict({"gains": {"sm-adrc": {"ratios": {"lam": "wo"}}}}).gains["sm-adrc"]
    g = {"wc": 4.0, "wo": 120.0, "lam": 0.01}
    d = np.zeros(sp.dim)
    d[sp.free.index("wo")] = 0.2
    offset = (Case("tracking", 1.0, gain_offset=tuple(d)),)
    moved = {**g, "wo": 120.0 * np.exp(0.2)}
    model = Model(substeps=2)
    a = evaluate(sp, sp.encode(g)[None], offset, model, duration=SHORT)
    b = evaluate(sp, sp.encode(moved)[None], (Case("tracking", 1.0),), model, duration=SHORT)
    np.testing.assert_allclose(a.iae, b.iae, rtol=1e-9)


def test_evaluate_equals_simulate_with_plant_scales_and_boundary_layer_law():
    """The tuner's batch path against the public `simulate` (an independent code path)."""
    space = GainSpace.default("sm-adrc-bl")
    theta = space.encode({"wc": 4.0, "eps": 0.05})
    cases = (Case("tracking", 0.7, stiffness=1.1, inertia=0.9, friction=1.05), Case("varying-mass"))
    m = evaluate(space, theta[None], cases, Model(substeps=3), duration=SHORT)
    base = PlantParams()
    plant = PlantParams(
        link_stiffness=1.1 * base.link_stiffness,
        motor_inertia=0.9 * base.motor_inertia,
        coulomb_friction=1.05 * base.coulomb_friction,
    )
    gains = {k: v for k, v in space.gains_dict(theta).items() if k != "eps"}
    ctrl = fj.SMADRC(sign="smooth", eps=0.05)
    cfg = SimConfig(substeps=3, vmax=10.0)
    ref = [
        fj.simulate(ctrl, gains, fj.Scenario(duration=SHORT), 0.7, plant=plant, config=cfg),
        fj.simulate(ctrl, gains, fj.make_scenario("varying-mass", SHORT), 1.0, config=cfg),
    ]
    np.testing.assert_allclose(m.iae[0], [float(r.metrics.iae) for r in ref], rtol=1e-10)


def test_margin_seed_fixes_the_copies_across_run_seeds():
    """``margin.seed`` = -1 draws the jittered copies from the run's seed; a fixed one gives
    every run seed the same copies (the objective), drawn as `jittered_cases` draws them."""
    space = GainSpace.default("pid")
    kw = {"judge_substeps": (50,), "vmax": 10.0, "duration": SHORT, "mesh": None}

    def coarse(margin_seed, run_seed):
        cfg = load_config(overrides={"margin": {"seed": margin_seed}}).margin
        return MarginObjective(space, CASES, cfg, seed=run_seed, **kw).coarse

    assert coarse(-1, 1) != coarse(-1, 2)
    assert coarse(-1, 1)[len(CASES) :] == jittered_cases(CASES, 2, 0.1, seed=1)
    assert coarse(7, 1) == coarse(7, 2) == coarse(-1, 7)
    with pytest.raises(
        ConfigError, match=r"\[margin\] seed must be an integer in \[-1, 2147483647\]"
    ):
        load_config(overrides={"margin": {"seed": -2}})


def test_raced_copies_run_only_below_the_threshold_and_give_the_same_scores():
    """With ``race_copies`` and a threshold, a gain set whose benchmark score is already above
    it skips its copies (and the float64 runs): its score is that benchmark score, a lower
    bound, flagged incomplete; the others score exactly as without racing."""
    space = GainSpace.default("pid")
    kw = {"judge_substeps": (4,), "vmax": 10.0, "duration": SHORT, "mesh": None, "seed": 0}
    thetas = np.stack(
        [space.encode(), space.encode({"kp": 5.0, "ki": 1.0, "kd": 0.3}), space.encode()]
    )
    cfg = load_config(overrides={"margin": {"substeps": 2}}).margin
    plain = MarginObjective(space, CASES, cfg, **kw)
    full = plain(thetas, Budget(), "x")
    raced = MarginObjective(space, CASES, dataclasses.replace(cfg, race_copies=True), **kw)
    threshold = np.array([np.inf, full[1] / 2, 0.0])  # the first runs all; the others don't
    budget = Budget()
    s, complete = raced.scores(thetas, budget, "x", threshold=threshold)
    assert complete.tolist() == [True, False, False]
    np.testing.assert_allclose(s[0], full[0], rtol=1e-6)  # float32 rounding at most
    bench = evaluate(space, thetas[1:], CASES, Model(substeps=2, vmax=10.0), duration=SHORT)
    np.testing.assert_array_equal(s[1:], worst_score(bench))
    assert np.all(s[1:] <= full[1:]) and np.all(s[1:] >= threshold[1:])
    n = len(CASES)
    assert budget.total == 3 * n + 1 * 2 * n + 1 * n  # benchmark all; copies, float64: one
    unraced = Budget()
    np.testing.assert_array_equal(plain(thetas, unraced, "x", threshold=threshold)[0], s[0])
    assert unraced.total == 3 * 3 * n + n


def test_gain_error_copies_run_the_offset_gains_and_keep_the_plant_jitter():
    """A case's ``gain_offset`` is the same as running theta + offset on the plain case; with
    ``gain_spread`` the margin copies keep the plant jitter drawn without it."""
    space = GainSpace.default("pid")
    theta = space.encode()
    plain = jittered_cases(CASES, 2, 0.1, seed=3)
    jittered = jittered_cases(CASES, 2, 0.1, seed=3, gain_spread=0.01, dim=space.dim)
    assert [c._replace(gain_offset=()) for c in jittered] == list(plain)
    offsets = np.array([c.gain_offset for c in jittered])
    assert offsets.shape == (6, 3) and 0.002 < offsets.std() < 0.03
    assert len({c.gain_offset for c in jittered}) == 6  # every copy its own gain error
    m = evaluate(space, theta[None], jittered[:2], Model(substeps=2), duration=SHORT)
    for i in range(2):
        ref = evaluate(
            space, (theta + offsets[i])[None], plain[i : i + 1], Model(substeps=2), duration=SHORT
        )
        assert m.iae[0, i] == ref.iae[0, 0]
    assert (
        m.iae[0, 0]
        != evaluate(space, theta[None], plain[:1], Model(substeps=2), duration=SHORT).iae[0, 0]
    )
    # the polish's gradient runs see the same offsets (one copy: the candidate itself)
    cfg = load_config(overrides={"polish": {"copies": 1, "substeps": 2}}).polish
    kw = {"seed": 0, "step": 0, "vmax": 10.0, "duration": SHORT, "mesh": None}
    loss, grad = smoothed_gradients(space, theta[None], jittered[:2], cfg, budget=Budget(), **kw)
    for i in range(2):
        ref = smoothed_gradients(
            space, (theta + offsets[i])[None], plain[i : i + 1], cfg, budget=Budget(), **kw
        )
        assert loss[0, i] == ref[0][0, 0]
        np.testing.assert_array_equal(grad[0, i], ref[1][0, 0])


def test_signal_recurrences_equal_exact_evaluation_at_every_substep():
    for name in ("sine", "varying-mass"):
        out = [
            fj.simulate(
                "pid",
                None,
                fj.make_scenario(name, 4.0),
                1.0,
                config=SimConfig(substeps=20, vmax=10.0, signals=mode),
            ).metrics.iae
            for mode in ("recurrence", "exact")
        ]
        np.testing.assert_allclose(float(out[0]), float(out[1]), rtol=1e-12)


def test_sobol_candidates_fill_the_box_and_start_with_the_initial_gains():
    space = GainSpace.default("adrc")
    th = sobol_candidates(space, 1000, seed=3)
    assert th.shape == (1000, 3)
    np.testing.assert_allclose(th[0], space.encode())
    assert np.all(th >= space.log_lower - 1e-12) and np.all(th <= space.log_upper + 1e-12)
    # quasi-random: every one of 10 bins of every coordinate holds ~100 points
    u = (th[1:] - space.log_lower) / (space.log_upper - space.log_lower)
    counts = np.stack([np.histogram(u[:, i], bins=10, range=(0, 1))[0] for i in range(3)])
    assert counts.min() >= 90 and counts.max() <= 110
    assert not np.allclose(sobol_candidates(space, 100, seed=4)[1:], th[1:100])


@pytest.mark.parametrize("first_round", ["hard", "varying-mass"])
def test_screen_counts_its_runs_and_scores_the_kept_on_every_run(first_round):
    """Round 1 on the hard runs (or the varying-mass run alone), round 2 on the rest: the
    budget equals `screen_runs` (the random search sizes itself by it) and every kept
    candidate's score is its worst IAE over all runs, as `evaluate` gives it directly."""
    space = GainSpace.default("adrc")
    cases = (Case("tracking", 0.5), Case("tracking", 1.0), Case("tracking", 4.0), *CASES[2:])
    first = hard_cases(cases, first_round)
    assert len(first) == (1 if first_round == "varying-mass" else 3)
    assert first_round == "hard" or first[0].scenario == "varying-mass"
    cfg = config_from_dict({"screen": {"first_round": first_round}}).screen
    cfg = dataclasses.replace(cfg, second_round=0.5, keep=3, substeps=1)
    thetas = sobol_candidates(space, 12, seed=5)
    budget = Budget()
    kept, scores = screen(
        space, thetas, cases, cfg, vmax=10.0, duration=SHORT, mesh=None, budget=budget
    )
    assert (
        budget.total
        == screen_runs(12, cfg, len(cases), len(first))
        == 12 * len(first) + 6 * (len(cases) - len(first))
    )
    model = Model(substeps=1, vmax=10.0)
    direct = worst_score(evaluate(space, kept, cases, model, duration=SHORT))
    np.testing.assert_allclose(scores, direct, rtol=1e-5)


@pytest.mark.parametrize("target", ["pid", "pid-df"])
def test_forward_mode_gradient_matches_central_differences(target):
    """Also for an option target: ``pid-df`` tunes PID's derivative filter (rad/s) too."""
    space = GainSpace.default(target)
    if target == "pid-df":
        assert space.free[-1] == "derivative_filter"
        space = GainSpace.default(target, initial={"derivative_filter": 100.0})
    cfg = load_config(overrides={"polish": {"copies": 1, "substeps": 2, "friction": "smooth"}})
    cfg = cfg.polish
    theta = space.encode()[None]
    kw = {"seed": 0, "step": 0, "vmax": 10.0, "duration": SHORT, "mesh": None}
    _, grad = smoothed_gradients(space, theta, CASES, cfg, budget=Budget(), **kw)
    model = Model(law="smooth", friction="smooth", substeps=2)
    h = 1e-5
    for i in range(space.dim):
        e = np.zeros(space.dim)
        e[i] = h
        plus = evaluate(space, theta + e, CASES, model, duration=SHORT).iae_bounded[0]
        minus = evaluate(space, theta - e, CASES, model, duration=SHORT).iae_bounded[0]
        np.testing.assert_allclose(grad[0, :, i], (plus - minus) / (2 * h), rtol=2e-4, atol=1e-9)
    # reverse mode (checkpointed per 100 periods: 2.55 s = 25 chunks + 50) gives the same,
    # run by run, for two distinct candidates in one batch (the forward mode's tangents span
    # the whole batch: a run must get its own row's derivatives)
    kw["duration"] = SHORT + 0.05
    theta = np.concatenate([theta, space.clip(theta + 0.1 * (-1.0) ** np.arange(space.dim))])
    loss_f, grad_f = smoothed_gradients(space, theta, CASES, cfg, budget=Budget(), **kw)
    assert np.all(np.abs(grad_f[0] - grad_f[1]) > 1e-6 * np.abs(grad_f[0]))
    rev = dataclasses.replace(cfg, mode="reverse")
    loss_r, grad_r = smoothed_gradients(space, theta, CASES, rev, budget=Budget(), **kw)
    np.testing.assert_allclose(loss_r, loss_f, rtol=1e-12)
    np.testing.assert_allclose(grad_r, grad_f, rtol=1e-9, atol=1e-12)
    # so does jacfwd inside the per-run vmap (tangents run-major instead of gain-major)
    per_run = dataclasses.replace(cfg, mode="forward-per-run")
    loss_p, grad_p = smoothed_gradients(space, theta, CASES, per_run, budget=Budget(), **kw)
    np.testing.assert_allclose(loss_p, loss_f, rtol=1e-12)
    np.testing.assert_allclose(grad_p, grad_f, rtol=1e-9, atol=1e-12)


def test_minimax_direction_weights_the_worst_run():
    losses = np.array([[1.0, 2.0, 10.0]])
    grads = np.array([[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]])
    d, w = minimax_direction(losses, grads, tau=0.05)
    assert w[0, 2] > 0.999
    np.testing.assert_allclose(d[0], -np.array([1.0, 1.0]) / np.sqrt(2), atol=1e-6)
    _, w_hot = minimax_direction(losses, grads, tau=100.0)
    assert np.ptp(w_hot) < 0.01  # high temperature: about the mean


def test_successive_halving_keeps_the_better_half_and_never_restarts_it():
    cfg = load_config(overrides={"polish": {"halve_every": 2}}).polish
    scores = np.array([5.0, 1.0, 7.0, 3.0, 2.0, 8.0, 4.0, 6.0])
    state = PolishState(
        np.arange(8.0)[:, None] * np.ones((1, 3)),
        scores.copy(),
        np.full(8, cfg.radius),
        step=1,
        queue=[[0.5, [9.0, 9.0, 9.0]]],
    )
    _halve(state, cfg)  # step 1: not a halving step
    assert np.all(state.radius == cfg.radius)
    state.step = 2
    _halve(state, cfg)
    active = np.nonzero(state.radius >= cfg.min_radius)[0]
    assert sorted(active) == [1, 3, 4, 6]  # scores 1, 3, 2, 4
    assert sorted(c[0] for c in state.converged) == [5.0, 6.0, 7.0, 8.0]
    _restart_converged(state, cfg)  # the stopped ones are not converged: no restart
    assert len(state.queue) == 1 and state.radius[0] < 0
    state.radius[1] = cfg.min_radius / 2  # a survivor that converged is restarted
    _restart_converged(state, cfg)
    assert not state.queue and state.score[1] == 0.5 and state.radius[1] == cfg.radius
    state.step = 4
    _halve(state, cfg)  # 4 active -> 2; odd counts keep the larger half
    assert np.count_nonzero(state.radius >= cfg.min_radius) == 2


def test_global_search_starts_from_the_best_distinct_gain_sets(monkeypatch):
    calls = []

    def fake_parallel_cma(ctx, x0s, g, stage):
        calls.append((np.asarray(x0s), g.generations))
        return [g.generations // len(x0s)] * len(x0s)

    class Ctx:
        def __init__(self):
            self.config = load_config(overrides={"search": {"starts": 2, "generations": 24}})
            # the two best are within start_spacing (0.2): the second start is the third best
            self.visited = [(0.5, [0, 0]), (0.3, [1.0, 1.0]), (0.31, [1.05, 1.0]), (0.4, [2, 0])]
            self.labels, self.seed = [], 0

        def monitor(self, label):
            self.labels.append(label)

    monkeypatch.setattr(pipeline, "parallel_cma", fake_parallel_cma)
    ctx = Ctx()
    pipeline._global_search(ctx, "global-search")
    assert [(c[0].tolist(), c[1]) for c in calls] == [([[1.0, 1.0], [2.0, 0.0]], 24)]
    assert ctx.labels == ["global-search (12 + 12 generations)"]
    calls.clear()
    ctx.config = load_config()  # default: 4 searches from the best distinct (3 here)
    pipeline._global_search(ctx, "global-search")
    assert [(c[0].tolist(), c[1]) for c in calls] == [([[1.0, 1.0], [2.0, 0.0], [0, 0]], 200)]
    ctx.config = load_config(overrides={"search": {"starts": 1}})  # one, from the incumbent
    calls.clear()
    pipeline._global_search(ctx, "global-search")
    assert [(c[0].tolist(), c[1]) for c in calls] == [([[1.0, 1.0]], 200)]


class _QuadraticCtx:
    """A `pipeline.Context` stand-in whose margin score is the squared distance to
    ``optimum`` (theta coordinates); it records each scored batch's size."""

    def __init__(self, search, optimum):
        self.config = load_config(overrides={"search": search})
        self.space = GainSpace.default("pid")
        self.optimum, self.seed, self.visited, self.batches = np.asarray(optimum), 0, [], []

        self.budget = Budget()
        self.margin = dataclasses.make_dataclass("M", [("runs_per_set", int), ("coarse", tuple)])(
            1, ()
        )

    def score(self, thetas, stage, threshold=None):
        self.batches.append(len(thetas))
        self.budget.add(stage, len(thetas))
        s = np.sum((thetas - self.optimum) ** 2, axis=1)
        self.visited += [(float(v), list(t)) for v, t in zip(s, thetas, strict=True)]
        return s


def test_parallel_cma_runs_side_by_side_and_halves_the_worse_searches():
    optimum = np.array([1.0, 0.5, -1.0])
    ctx = _QuadraticCtx({"starts": 4, "halve_every": 2, "generations": 10, "popsize": 6}, optimum)
    x0s = optimum + np.array([[0.05, 0, 0], [2.0, 2, 2], [0, 0.1, 0], [3.0, -3, 3]])
    gens = cmaes.parallel_cma(ctx, x0s, ctx.config.search, "global-search")
    # rounds of 4, 4, then the 2 best (the starts near the optimum) for the 2 generations left
    assert ctx.batches == [24, 24, 12] and gens == [3, 2, 3, 2]
    assert sum(ctx.batches) == 10 * 6  # generations count one search's generations in all
    one = _QuadraticCtx({"starts": 1, "generations": 12, "popsize": 6}, optimum)
    gens = cmaes.parallel_cma(one, x0s[1:2], one.config.search, "global-search")
    assert gens == [12] and one.batches == [6] * 12
    first, last = min(v for v, _ in one.visited[:6]), min(v for v, _ in one.visited[-6:])
    assert last < 0.5 * first  # CMA-ES moves towards the optimum
    # one start: the same samples as the CMA-ES baseline's `cma_search` from the same seed
    ref = _QuadraticCtx({"starts": 1, "generations": 12, "popsize": 6}, optimum)
    g = ref.config.search
    cmaes.cma_search(ref, x0s[1], g.sigma0, g.popsize, ref.seed, 10**12, "x", 12)
    assert ref.visited == one.visited
    # fewer generations left than searches: the last round runs the best ones so far
    trim = _QuadraticCtx({"starts": 4, "generations": 10, "popsize": 6}, optimum)
    gens = cmaes.parallel_cma(trim, x0s, trim.config.search, "global-search")
    assert trim.batches == [24, 24, 12] and gens == [3, 2, 3, 2]


def test_parallel_cma_stops_after_the_round_that_reaches_its_run_budget():
    optimum = np.array([1.0, 0.5, -1.0])
    x0s = optimum + np.array([[0.05, 0, 0], [2.0, 2, 2], [0, 0.1, 0], [3.0, -3, 3]])
    search = {"starts": 4, "halve_every": 2, "generations": 100, "popsize": 6, "runs": 50}
    ctx = _QuadraticCtx(search, optimum)
    ctx.budget.add("screen", 1000)  # runs of earlier stages do not count against the search
    gens = cmaes.parallel_cma(ctx, x0s, ctx.config.search, "global-search")
    # rounds of 24 runs: 24 < 50, 48 < 50, 72 >= 50 (then 2 searches: halved after round 2)
    assert ctx.batches == [24, 24, 12] and gens == [3, 2, 3, 2]
    assert ctx.budget.runs["global-search"] == 60
    # without a run budget the generations alone bound it
    free = _QuadraticCtx({**search, "runs": 0, "generations": 8}, optimum)
    cmaes.parallel_cma(free, x0s, free.config.search, "global-search")
    assert sum(free.batches) == 8 * 6


def test_gradient_step_lowers_the_smoothed_objective_from_a_fixed_start():
    """A step along the minimax direction lowers T logsumexp(L/T) of the smoothed runs."""
    space = GainSpace.default("adrc")
    cfg = load_config(overrides={"polish": {"copies": 2, "substeps": 2}}).polish
    theta = space.encode({"wc": 3.0, "wo": 30.0, "bhat": 40.0})[None]
    kw = {"seed": 1, "step": 0, "vmax": 10.0, "duration": SHORT, "mesh": None}

    def objective(th):
        loss, grad = smoothed_gradients(space, th, CASES, cfg, budget=Budget(), **kw)
        t = 0.3 * loss.mean()
        return t * np.log(np.mean(np.exp(loss / t))), loss, grad

    f0, loss, grad = objective(theta)
    d, _ = minimax_direction(loss, grad, tau=0.3)
    f1, _, _ = objective(theta + 0.02 * d)
    assert f1 < f0 * 0.999


def test_judge_uses_float64_at_both_substep_counts():
    space = GainSpace.default("pid")
    cfg = load_config(overrides={"judge": {"substeps": [50, 100], "grid_points": 0}}).judge
    cases = (Case("tracking", 1.0),)
    out = judge(
        space, space.encode()[None], cases, cfg, vmax=10.0, duration=1.5, mesh=None, budget=Budget()
    )[0]
    assert set(out["worst_iae_per_substeps"]) == {"50", "100"}
    for s in (50, 100):
        ref = fj.simulate(
            "pid", None, fj.Scenario(duration=1.5), 1.0, config=SimConfig(substeps=s, vmax=10.0)
        )
        np.testing.assert_allclose(
            out["worst_iae_per_substeps"][str(s)], float(ref.metrics.iae), rtol=1e-12
        )
    assert out["worst_iae_per_substeps"]["50"] != out["worst_iae_per_substeps"]["100"]


def test_judge_rejects_a_gain_set_stable_at_10_substeps_but_not_at_50():
    # Found by screening 4096 Sobol PID gain sets at mass ratio 0.1 over 3 s: IAE 0.0034 rad s
    # at S = 10, diverged at t = 2.97 s at S = 50.
    space = GainSpace.default("pid")
    theta = space.encode(
        {"kp": 1.0331557471633117, "ki": 149.15099129884945, "kd": 1.18050612359177}
    )[None]
    cases = (Case("tracking", 0.1),)
    coarse = evaluate(space, theta, cases, Model(substeps=10, x64=True), duration=3.0)
    assert not coarse.diverged[0, 0] and coarse.iae[0, 0] < 0.01
    cfg = load_config(overrides={"judge": {"grid_points": 0}}).judge
    out = judge(space, theta, cases, cfg, vmax=10.0, duration=3.0, mesh=None, budget=Budget())[0]
    assert not out["passed"] and out["score"] >= DIVERGED_PENALTY
    assert any("S=50" in d for d in out["diverged"])


def test_gain_sensitivity_is_the_judge_on_perturbed_copies():
    """The report of the picked gains under gain errors, against `judge` on the same copies."""
    from flexarm_jax.tuning.judge import gain_sensitivity

    space = GainSpace.default("pid")
    theta = space.encode({"kp": 30.07, "ki": 18.34, "kd": 0.2169})
    cases = (Case("tracking", 0.5), Case("tracking", 4.0))
    over = {"substeps": [4, 8], "grid_points": 0, "sensitivity": [1e-9, 0.3]}
    cfg = load_config(overrides={"judge": {**over, "sensitivity_samples": 6}}).judge
    kw = {"vmax": 10.0, "duration": SHORT, "mesh": None}
    tiny, wide = gain_sensitivity(space, theta, cases, cfg, seed=3, **kw)
    ref = judge(space, theta[None], cases, cfg, budget=Budget(), **kw)[0]
    assert tiny["diverged_fraction"] == 0.0 and tiny["samples"] == 6
    np.testing.assert_allclose(tiny["median"], ref["worst_iae"], rtol=1e-6)
    rng = np.random.default_rng([3, 17])
    rng.standard_normal((6, space.dim))  # the first size's draws
    copies = space.clip(theta + 0.3 * rng.standard_normal((6, space.dim)))
    judged = judge(space, copies, cases, cfg, budget=Budget(), **kw)
    ok = [j["worst_iae"] for j in judged if j["passed"]]
    assert wide["diverged_fraction"] == pytest.approx(1.0 - len(ok) / 6)
    np.testing.assert_allclose(wide["median"], np.median(ok), rtol=1e-12)
    assert wide["p10"] < wide["p90"]


def test_diverged_gain_sets_rank_after_every_passing_one_with_finite_scores():
    space = GainSpace.default("pid")
    tuned = space.encode({"kp": 30.07, "ki": 18.34, "kd": 0.2169})
    m = evaluate(
        space,
        np.stack([space.encode(), tuned]),
        (Case("tracking", 18.0),),
        Model(substeps=1),
        duration=15.0,
    )
    s = worst_score(m)
    assert m.diverged[0, 0] and not m.diverged[1, 0]  # the paper PID diverges at 18 m0, 10 V
    assert np.all(np.isfinite(s)) and s[0] > s[1]


@pytest.fixture(scope="module")
def tiny_methods():
    # eps = []: the boundary-layer target runs the pipeline's stages on its own
    config = config_from_dict({**TINY, "targets": ["sm-adrc-bl"], "continuation": {"eps": []}})
    grad = pipeline.run_method(config, "sm-adrc-bl", "gradient", seed=0, log=lambda s: None)
    others = {
        m: pipeline.run_method(
            config, "sm-adrc-bl", m, seed=0, log=lambda s: None, total_runs=grad["runs"]
        )
        for m in ("random", "cma")
    }
    return config, grad, others


def test_equal_run_accounting_across_methods(tiny_methods):
    _, grad, others = tiny_methods
    per_set = 3 * (1 + 1) + 3 * 2  # benchmark + 1 jittered copy at S=2; judge runs S=4, 8
    for r in (grad, *others.values()):
        assert r["budget"]["total_runs"] == sum(r["budget"]["runs"].values()) == r["runs"]
        assert r["budget"]["runs"]["judge"] == 2 * (3 * 2 + 3)  # pool x (runs x S's + grid)
    for r in others.values():
        assert grad["runs"] - per_set < r["runs"] <= grad["runs"]
    stages = grad["budget"]["runs"]
    # round 1: the varying-mass run of all 40; round 2: the other two runs of the best half
    assert stages["screen"] == 40 * 1 + 20 * 2
    # steps x starts x copies x (benchmark + jittered copy) runs
    assert stages["polish-gradient"] == 2 * 2 * 2 * 6
    # steps x starts x (directions x trials) x margin runs; the float64 runs only for the
    # trials whose coarse score beats their candidate (racing)
    assert 2 * 2 * (2 * 2) * 6 <= stages["polish-line-search"] <= 2 * 2 * (2 * 2) * per_set
    assert stages["margin"] == 6 * 6 + 6 * 6  # kept x coarse runs + top (>= kept) x fine runs
    # 2 CMA-ES generations of 4; the float64 runs only for members that beat the best so far
    assert 2 * 4 * 6 <= stages["global-search"] <= 2 * 4 * per_set
    # one smoothed gradient per generation at the mean: copies x (benchmark + jittered copy)
    assert stages["global-search-gradient"] == 2 * 2 * 6
    # the final polish: 1 step of the 2 best distinct gain sets, as the polish's steps
    assert stages["refine-gradient"] == 1 * 2 * 2 * 6
    assert 1 * 2 * (2 * 2) * 6 <= stages["refine-line-search"] <= 1 * 2 * (2 * 2) * per_set
    assert grad["curve"][-2]["label"] == "refine (1 steps)"
    assert set(grad["gains"]) == {"wc", "wo", "bhat", "eta", "lam", "lam2", "kappa0", "eps"}


def test_global_search_injects_the_natural_gradient_step_at_the_mean():
    """With ``search.gradient`` the first member of a CMA-ES generation is the mean moved
    along -C g (C = identity at the start: along the minimax descent direction, scaled to
    unit-box coordinates); without it no member is (almost surely) on that line."""
    config = config_from_dict({**TINY, "targets": ["pid"]})
    cos = {}
    for gradient in (True, False):
        ctx = pipeline.Context(config, "pid", 0, None, lambda s: None)
        space = ctx.space
        width = space.log_upper - space.log_lower
        x0 = space.encode()
        cmaes.cma_search(ctx, x0, 0.1, 4, 0, 10**9, "s", max_generations=1, gradient=gradient)
        first = (np.asarray(ctx.visited[0][1]) - x0) / width
        assert ("global-search-gradient" in ctx.budget.runs) == gradient
        d = cmaes.gradient_direction(ctx, x0, 0) * width  # same (seed, step): same copies
        cos[gradient] = first @ d / (np.linalg.norm(first) * np.linalg.norm(d))
    assert cos[True] > 0.999 and abs(cos[False]) < 0.99


def test_realism_scenarios_join_the_benchmark_with_common_noise():
    """``[benchmark] realism``: every benchmark run again under each effect level (noisy ones
    per seed, run r on noise stream r); a neutral realism case equals the nominal run, and a
    delayed one does not."""
    config = config_from_dict(
        {**TINY, "targets": ["pid"], "benchmark": {**TINY["benchmark"], "realism": ["rig"]}}
    )
    ctx = pipeline.Context(config, "pid", 0, None, lambda s: None)
    nominal = [c for c in ctx.cases if not c.realism]
    rig = [c for c in ctx.cases if c.realism]
    assert len(nominal) == 3 and len(rig) == 3  # one seed
    assert [dict(c.realism)["stream"] for c in rig] == [0, 1, 2]
    assert all("realistic rig" in c.label for c in rig)
    seeds = config_from_dict(
        {"benchmark": {"realism": ["gauge_noise", "delay_samples"], "realism_seeds": 2}}
    )
    cases = benchmark_cases(seeds.benchmark.mass_ratios, True)
    extra = realism_cases(cases, ["gauge_noise", "delay_samples"], 2)
    assert len(extra) == 6 * (3 * 2 + 3)  # noise levels x seeds + delay levels (no noise)
    space = GainSpace.default("pid")
    model = Model(substeps=2, x64=True)
    neutral = tuple(c._replace(realism=(("seed", 3), ("stream", 1))) for c in CASES)
    delayed = tuple(c._replace(realism=(("delay_samples", 5),)) for c in CASES)
    m = [
        evaluate(space, space.encode()[None], cs, model, duration=SHORT)
        for cs in (CASES, neutral, delayed)
    ]
    # (to rounding: the nominal path folds the paper plant in as constants)
    np.testing.assert_allclose(m[1].iae, m[0].iae, rtol=1e-12)
    assert np.all(np.abs(m[2].iae - m[0].iae) > 1e-6)
    with pytest.raises(ConfigError, match="realism"):
        config_from_dict({"benchmark": {"realism": ["wind"]}})


@pytest.mark.parametrize("stop_at", [2, 4])  # in the polish; after the global search
def test_resume_gives_the_same_result_as_an_uninterrupted_run(tiny_methods, tmp_path, stop_at):
    config, grad, _ = tiny_methods
    calls = {"n": 0}

    def stop_after_saves():
        calls["n"] += 1
        return calls["n"] == stop_at

    with pytest.raises(TuningInterrupted):
        run_tuning(
            config,
            str(tmp_path),
            log=lambda s: None,
            should_stop=stop_after_saves,
            write_report=False,
        )
    checkpoint = tmp_path / checkpoint_name("sm-adrc-bl")
    with open(checkpoint) as f:
        json.load(f)  # the checkpoint is plain JSON
    res = run_tuning(config, str(tmp_path), resume=True, log=lambda s: None)["sm-adrc-bl"]
    assert res["gains"] == grad["gains"] and res["runs"] == grad["runs"]
    with open(tmp_path / "tuned_sm-adrc-bl.json") as f:
        saved = json.load(f)
    assert saved["gains"]["eps"] == grad["gains"]["eps"]
    assert (tmp_path / "report.md").exists() and not checkpoint.exists()
    # resumed again, the finished target is kept (a result with other settings would not be)
    lines = []
    again = run_tuning(config, str(tmp_path), resume=True, log=lines.append, write_report=False)
    assert again["sm-adrc-bl"] == saved and any("done (from" in s for s in lines)


CONTINUED = {**TINY, "continuation": {"eps": [1e-3, 1e-2], "starts": 2}}


@pytest.fixture(scope="module")
def continued():
    """sm-adrc's tiny pipeline, and sm-adrc-bl continuing it (given its result)."""
    config = config_from_dict({**CONTINUED, "targets": ["sm-adrc", "sm-adrc-bl"]})
    exact = pipeline.run_method(config, "sm-adrc", "gradient", seed=0, log=lambda s: None)
    bl = pipeline.run_method(
        config, "sm-adrc-bl", "gradient", seed=0, log=lambda s: None, exact=exact
    )
    return config, exact, bl


def test_the_boundary_layer_target_continues_the_exact_sign_pipeline(continued):
    """``[continuation]``: sm-adrc-bl's runs are sm-adrc's (stage by stage) plus the lift (the
    exact pipeline's 2 best judged gain sets x 2 eps, margin-scored in full), the refine and
    its own final pick; its candidates are those lifted sets and the refine's steps."""
    config, exact, bl = continued
    assert pipeline.continues_from(config, "sm-adrc-bl") == "sm-adrc"
    assert pipeline.continues_from(config, "sm-adrc") is None
    assert bl["continued_from"] == "sm-adrc" and exact["continued_from"] is None
    runs = bl["budget"]["runs"]
    for stage, n in exact["budget"]["runs"].items():
        assert runs[f"sm-adrc {stage}"] == n
    per_set = 3 * (1 + 1) + 3 * 2  # benchmark + 1 jittered copy at S=2; judge runs S=4, 8
    assert runs["lift"] == 2 * 2 * per_set
    own = {k: v for k, v in runs.items() if not k.startswith("sm-adrc ")}
    assert set(own) == {"lift", "refine-gradient", "refine-line-search", "judge"}
    assert bl["runs"] == exact["runs"] + sum(own.values()) == bl["budget"]["total_runs"]
    assert bl["wall_s"] > exact["wall_s"]
    assert "polish" not in runs and "screen" not in runs  # no pipeline of its own
    # the lifted sets: the exact gains with eps from the ladder, then refined
    pool = sorted(exact["pool"], key=lambda j: j["score"])[:2]
    lifted = {(tuple(j["theta"]), e) for j in pool for e in (1e-3, 1e-2)}
    space = config.gains["sm-adrc-bl"]
    for j in bl["pool"]:
        theta, eps = tuple(j["theta"][:-1]), j["gains"]["eps"]
        near = min(
            max(np.max(np.abs(np.subtract(theta, t))), abs(np.log(eps / e))) for t, e in lifted
        )
        assert near < 0.1  # the refine's steps are small (radius 0.02, then at most 1.5x)
    assert set(bl["gains"]) == set(space.names)
    assert bl["curve"][0]["label"].startswith("sm-adrc: ")  # the exact pipeline's curve first
    with pytest.raises(ConfigError, match=r"\[continuation\] eps must lie in"):
        config_from_dict({"continuation": {"eps": [5.0]}})
    with pytest.raises(ConfigError, match=r"\[continuation\] eps needs eps free"):
        config_from_dict({"gains": {"sm-adrc-bl": {"free": ["wc", "wo"]}}})


def test_a_continued_target_alone_runs_the_exact_pipeline_first_and_resumes(continued, tmp_path):
    """sm-adrc-bl tuned without sm-adrc runs sm-adrc's pipeline itself (its state inside the
    checkpoint: a stop within it resumes) and gives the result of the continuation given
    sm-adrc's result; run with sm-adrc (listed after it), it waits for and reuses it."""
    _, exact, bl = continued
    alone = config_from_dict({**CONTINUED, "targets": ["sm-adrc-bl"]})
    calls = {"n": 0}

    def stop_in_the_exact_pipeline():
        calls["n"] += 1
        return calls["n"] == 2

    with pytest.raises(TuningInterrupted):
        run_tuning(
            alone,
            str(tmp_path / "a"),
            log=lambda s: None,
            should_stop=stop_in_the_exact_pipeline,
            write_report=False,
        )
    with open(tmp_path / "a" / checkpoint_name("sm-adrc-bl")) as f:
        assert "exact" in json.load(f)["state"]  # stopped inside sm-adrc's pipeline
    res = run_tuning(alone, str(tmp_path / "a"), resume=True, log=lambda s: None)["sm-adrc-bl"]
    assert res["gains"] == bl["gains"] and res["budget"]["runs"] == bl["budget"]["runs"]
    both = config_from_dict({**CONTINUED, "targets": ["sm-adrc-bl", "sm-adrc"]})
    lines = []
    res = run_tuning(both, str(tmp_path / "b"), log=lines.append, write_report=False)
    assert list(res) == ["sm-adrc-bl", "sm-adrc"]
    assert res["sm-adrc"]["gains"] == exact["gains"]
    assert res["sm-adrc-bl"]["gains"] == bl["gains"] and res["sm-adrc-bl"]["runs"] == bl["runs"]
    assert any("continues sm-adrc's finished pipeline" in s for s in lines)
    assert not any("first the sm-adrc pipeline" in s for s in lines)


def test_compare_continues_from_the_exact_sign_result_of_the_same_seed(continued, tmp_path):
    """`run_compare` with sm-adrc-bl listed first runs sm-adrc first and hands its gradient
    result to sm-adrc-bl's (the continuation's numbers); the baselines get the total; a
    rerun reuses every result."""
    from flexarm_jax.tuning.compare import run_compare
    from flexarm_jax.tuning.pipeline import METHODS
    from flexarm_jax.tuning.report import METHOD_LABELS

    _, exact, bl = continued
    config = config_from_dict({**CONTINUED, "targets": ["sm-adrc-bl", "sm-adrc"]})
    lines = []
    res = run_compare(config, str(tmp_path), seeds=(0,), log=lines.append)
    assert lines.index("== sm-adrc seed 0: gradient pipeline") < lines.index(
        "== sm-adrc-bl seed 0: gradient pipeline"
    )
    assert not any("first the sm-adrc pipeline" in s for s in lines)
    grad = res["sm-adrc-bl"]["gradient"][0]
    assert grad["gains"] == bl["gains"] and grad["budget"]["runs"] == bl["budget"]["runs"]
    assert res["sm-adrc"]["gradient"][0]["gains"] == exact["gains"]
    for m in ("random", "cma"):
        assert res["sm-adrc-bl"][m][0]["given_runs"] == bl["runs"]
    again = []
    run_compare(config, str(tmp_path), seeds=(0,), log=again.append)
    assert not any(s.startswith("==") for s in again)
    # another ladder: sm-adrc's results are kept, sm-adrc-bl's pipeline (and so, at its new
    # run count, its baselines) is redone
    ladder = config_from_dict(
        {**CONTINUED, "targets": config.targets, "continuation": {"eps": [1e-3], "starts": 2}}
    )
    third = []
    res = run_compare(ladder, str(tmp_path), seeds=(0,), log=third.append)
    redone = [s for s in third if s.startswith("==") and "redoing" not in s]
    assert redone == [f"== sm-adrc-bl seed 0: {METHOD_LABELS[m]}" for m in METHODS]
    assert res["sm-adrc"]["gradient"][0]["gains"] == exact["gains"]
    assert res["sm-adrc-bl"]["gradient"][0]["budget"]["runs"]["lift"] == (
        bl["budget"]["runs"]["lift"] // 2
    )


def test_a_target_s_result_depends_only_on_the_settings_it_reads():
    """`settings_of`: [continuation] counts for a boundary-layer target only; of [gains] only
    the target's own and, for a boundary-layer target, its exact-sign target's."""
    from flexarm_jax.tuning.run import _same_settings, settings_of

    base = config_from_dict({})
    other = config_from_dict(
        {"continuation": {"eps": [1e-3]}, "gains": {"pid": {"initial": {"kp": 2.0}}}}
    )
    saved = base.to_dict()
    for target, same in [
        ("pid", False),
        ("pid-dob", True),
        ("sm-adrc", True),
        ("sm-adrc-bl", False),
    ]:
        assert _same_settings(saved, other, target=target) is same, target
    assert not _same_settings(saved, other)  # without a target every setting counts
    assert set(settings_of(saved, "sm-adrc-bl")["gains"]) == {"sm-adrc", "sm-adrc-bl"}
    assert "continuation" not in settings_of(saved, "adrc")
    exact_gains = config_from_dict({"gains": {"sm-adrc": {"initial": {"eta": 3.0}}}})
    assert not _same_settings(saved, exact_gains, target="sm-adrc-bl")


@pytest.mark.slow  # 30-35 s (two spawned workers compile their programs): `pytest -m slow`
def test_targets_side_by_side_give_the_results_of_one_after_the_other(tiny_methods, tmp_path):
    """``jobs`` = 2: each target in its own spawned process (JAX set up as here, the caller's
    mesh size) computes what the in-process run computes, to the bit; on resume the finished
    targets are kept, also with another list of targets."""
    config, grad, _ = tiny_methods
    both = config_from_dict({**TINY, "targets": ["pid", "sm-adrc-bl"], "continuation": {"eps": []}})
    lines = []
    res = run_tuning(both, str(tmp_path), log=lines.append, write_report=False, jobs=2)
    assert list(res) == ["pid", "sm-adrc-bl"]
    bl = res["sm-adrc-bl"]
    assert bl["gains"] == grad["gains"] and bl["runs"] == grad["runs"]
    assert bl["judge"]["worst_iae"] == grad["judge"]["worst_iae"]
    assert bl["polish_history"] == grad["polish_history"]
    pid = res["pid"]
    assert set(pid["gains"]) == {"kp", "ki", "kd"} and pid["runs"] == sum(
        pid["budget"]["runs"].values()
    )
    assert not list(tmp_path.glob("checkpoint_*"))
    again = run_tuning(config, str(tmp_path), resume=True, log=lines.append, write_report=False)
    assert again["sm-adrc-bl"] == bl  # made in a run of two targets, kept for one


@pytest.mark.slow  # 40-60 s (spawned workers compile their programs): `pytest -m slow`
def test_side_by_side_a_continued_target_waits_for_the_one_it_continues(continued, tmp_path):
    """``jobs`` = 2 with sm-adrc-bl listed first: its worker starts only once sm-adrc's has
    finished, reuses its result and computes what the in-process continuation computes."""
    _, exact, bl = continued
    both = config_from_dict({**CONTINUED, "targets": ["sm-adrc-bl", "sm-adrc"]})
    lines = []
    res = run_tuning(both, str(tmp_path), log=lines.append, write_report=False, jobs=2)
    assert res["sm-adrc"]["gains"] == exact["gains"]
    assert res["sm-adrc-bl"]["gains"] == bl["gains"]
    assert res["sm-adrc-bl"]["budget"]["runs"] == bl["budget"]["runs"]
    with open(tmp_path / "tuned_sm-adrc-bl.json") as f:
        assert json.load(f)["judge"]["worst_iae"] == bl["judge"]["worst_iae"]


def test_a_failed_worker_is_reported_by_target_and_a_bad_checkpoint_before_any_work(tmp_path):
    """Workers that fail (here: a corrupt checkpoint state) end the run with `TuningFailed`
    naming each failed target, and the target still waiting never starts (3 targets, 2 at a
    time); a checkpoint of other settings is refused before any worker starts."""
    config = config_from_dict({**TINY, "targets": ["pid", "adrc", "pid-dob"]})
    for target in ("pid", "adrc"):
        ckpt = {
            "config": config.to_dict(),
            "provenance": provenance(),
            "target": target,
            "state": {"kept": [], "x": 1},
        }
        (tmp_path / checkpoint_name(target)).write_text(json.dumps(ckpt))
    with pytest.raises(TuningFailed) as failed:
        run_tuning(config, str(tmp_path), resume=True, log=lambda s: None, jobs=2)
    assert "pid (exit code 1)" in str(failed.value) and "adrc (exit code 1)" in str(failed.value)
    assert "pid-dob" not in str(failed.value) and not (tmp_path / "tuned_pid-dob.json").exists()
    (tmp_path / checkpoint_name("adrc")).write_text(
        json.dumps({"config": {"other": 1}, "target": "adrc", "state": {}})
    )
    for jobs in (1, 2):
        with pytest.raises(ConfigError, match=r"adrc\.json was made with different settings"):
            run_tuning(config, str(tmp_path), resume=True, log=lambda s: None, jobs=jobs)


def test_results_and_checkpoints_of_other_code_or_settings_are_not_reused(tmp_path):
    """A finished result counts only if made with these settings by this code (the package's
    sources and the library versions: `provenance`); a checkpoint of other code is refused."""
    config = config_from_dict({**TINY, "targets": ["pid"]})
    here = provenance()
    assert set(here) == {"sources", "jax", "jaxlib", "numpy", "cma"} and len(here["sources"]) == 16
    path = tmp_path / "tuned_pid.json"
    for prov, settings, kept in [
        (here, config.to_dict(), True),
        ({**here, "sources": "0" * 16}, config.to_dict(), False),  # other code
        ({**here, "jax": "0.0.1"}, config.to_dict(), False),  # another JAX
        (None, config.to_dict(), False),  # from before results recorded their provenance
        (here, {**config.to_dict(), "seed": 7}, False),  # other settings
    ]:
        path.write_text(json.dumps({"gains": {}, "settings": settings, "provenance": prov}))
        assert (finished_result(config, str(tmp_path), "pid") is not None) is kept, prov
    ckpt = {"config": config.to_dict(), "target": "pid", "state": {}}
    (tmp_path / checkpoint_name("pid")).write_text(
        json.dumps({**ckpt, "provenance": {**here, "sources": "0" * 16}})
    )
    with pytest.raises(ConfigError, match=r"made by other code or libraries \(sources 0+ -> "):
        run_tuning(config, str(tmp_path), resume=True, log=lambda s: None)


def test_compare_redoes_stale_results_and_the_baselines_given_their_runs(monkeypatch, tmp_path):
    """`run_compare` reuses a result file only if made with the same settings (bar the seed
    list) by the same code; a redone gradient pipeline redoes its seed's baselines (they get
    its run count); the page reads only current results."""
    from flexarm_jax.tuning import compare

    calls, bump = [], {"runs": 0}

    def fake_run_method(config, target, method, seed, total_runs=None, **kw):
        calls.append((method, seed, total_runs))
        runs = 100 + seed + bump["runs"] if method == "gradient" else total_runs
        return {"target": target, "method": method, "seed": seed, "runs": runs}

    monkeypatch.setattr(compare, "run_method", fake_run_method)
    config = config_from_dict({**TINY, "targets": ["pid"]})
    out = str(tmp_path)
    compare.run_compare(config, out, (0, 1), log=lambda s: None)
    assert calls == [
        ("gradient", 0, None),
        ("random", 0, 100),
        ("cma", 0, 100),
        ("gradient", 1, None),
        ("random", 1, 101),
        ("cma", 1, 101),
    ]
    calls.clear()
    other_seed = config_from_dict({**TINY, "targets": ["pid", "adrc"], "seed": 1})
    got = compare.run_compare(other_seed, out, (1,), log=lambda s: None)
    # pid's seed-1 results are kept (the seed list and targets differ, nothing else): only
    # adrc runs
    assert calls == [("gradient", 1, None), ("random", 1, 101), ("cma", 1, 101)]
    assert len(got["pid"]["gradient"]) == 1 and got["adrc"]["cma"][0]["target"] == "adrc"
    calls.clear()

    def make_stale(seed):
        stale = tmp_path / f"gradient_pid_seed{seed}.json"
        r = json.loads(stale.read_text())
        stale.write_text(json.dumps({**r, "provenance": {**r["provenance"], "sources": "0" * 16}}))

    make_stale(0)
    assert compare.load_results(out, (0, 1), config)["pid"]["gradient"] == [
        json.loads((tmp_path / "gradient_pid_seed1.json").read_text())
    ]
    lines, bump["runs"] = [], 5  # the redone pipeline uses other runs: its baselines follow
    compare.run_compare(config, out, (0, 1), log=lines.append)
    assert calls == [("gradient", 0, None), ("random", 0, 105), ("cma", 0, 105)]
    assert any("made by other code" in s and "redoing" in s for s in lines)
    assert any("given 100 runs, the gradient pipeline used 105; redoing" in s for s in lines)
    assert len(compare.load_results(out, (0, 1), config)["pid"]["cma"]) == 2
    calls.clear()
    make_stale(1)
    bump["runs"] = 0  # redone with the same runs: its baselines stand
    compare.run_compare(config, out, (0, 1), log=lambda s: None)
    assert calls == [("gradient", 1, None)]


def test_the_sources_hash_follows_the_python_files_only(tmp_path):
    from flexarm_jax.tuning.provenance import sources_hash

    (tmp_path / "sub").mkdir()
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    first = sources_hash(str(tmp_path))
    assert len(first) == 16 and sources_hash(str(tmp_path)) == first
    (tmp_path / "__pycache__").mkdir()
    (tmp_path / "__pycache__" / "a.cpython-311.pyc").write_bytes(b"\0\1")
    (tmp_path / "notes.txt").write_text("not code")
    assert sources_hash(str(tmp_path)) == first
    (tmp_path / "sub" / "b.py").write_text("y = 3\n")  # an edit
    edited = sources_hash(str(tmp_path))
    assert edited != first
    (tmp_path / "sub" / "b.py").rename(tmp_path / "sub" / "c.py")  # a rename
    assert sources_hash(str(tmp_path)) not in (first, edited)


def test_the_provenance_hashes_the_modules_the_tuner_imports_and_no_others(tmp_path):
    """`tuner_sources`: the tuning subpackage, the entry points and what they import
    (relative, absolute, inside functions, packages' __init__ on the way); an edit elsewhere
    leaves the hash, and so the stored results, as they were."""
    from flexarm_jax.tuning.provenance import sources_hash, tuner_sources

    root = tmp_path / "flexarm_jax"
    for d in ("tuning", "sub"):
        (root / d).mkdir(parents=True)
    files = {
        "__init__.py": "from .core import f\n",
        "tune_cli.py": "from .cli import main\n",  # an entry point: its imports do not count
        "cli.py": "from .sweep import s\n",
        "sweep.py": "s = 1\n",
        "core.py": "def f():\n    from .helper import g\n    return g\n",
        "helper.py": "g = 2\n",
        "unused.py": "u = 3\n",
        "sub/__init__.py": "",
        "sub/leaf.py": "z = 4\n",
        "tuning/__init__.py": "",
        "tuning/run.py": "import numpy\nfrom ..core import f\nimport flexarm_jax.sub.leaf\n",
    }
    for rel, text in files.items():
        (root / rel).write_text(text)
    got = tuner_sources(str(root))
    expected = ["__init__.py", "core.py", "helper.py", "sub/__init__.py", "sub/leaf.py"]
    assert got == sorted([*expected, "tune_cli.py", "tuning/__init__.py", "tuning/run.py"])
    first = sources_hash(str(root), got)
    for rel in ("cli.py", "sweep.py", "unused.py"):
        (root / rel).write_text("# edited\n")
        assert sources_hash(str(root), tuner_sources(str(root))) == first, rel
    (root / "helper.py").write_text("g = 5\n")
    assert sources_hash(str(root), tuner_sources(str(root))) != first
    # the real package: the simulator counts, the sweep, the CLI and the plots do not
    real = tuner_sources(os.path.dirname(fj.__file__))
    assert {"simulate.py", "batch.py", "tuning/pipeline.py", "tune_cli.py"} <= set(real)
    assert not {"sweep.py", "cli.py", "plotting.py", "stress.py"} & set(real)


def test_a_worker_ignores_stop_signals_once_its_work_is_over(monkeypatch, tmp_path):
    """After its target is done or has failed, a worker ignores SIGTERM and Ctrl-C: the parent
    stops the other workers with SIGTERM, and one arriving during the interpreter's shutdown
    (which restores the default handlers) killed a worker that had already ended (CI)."""
    import multiprocessing
    import signal

    import jax

    from flexarm_jax.tuning import run

    def fails(*args, **kwargs):
        raise RuntimeError("target failed")

    monkeypatch.setattr(run, "tune_target", fails)
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        with pytest.raises(RuntimeError, match="target failed"):
            run._worker(
                config_from_dict(TINY),
                "pid",
                str(tmp_path),
                False,
                {},
                jax.device_count(),
                1,
                multiprocessing.Event(),
            )
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"screen": {"candidates": 0}}, "[screen] candidates must be an integer in [1"),
        ({"polish": {"sigma": -1.0}}, "[polish] sigma must be a number in [0"),
        ({"judge": {"substeps": [50, "x"]}}, "[judge] substeps must be"),
        ({"targets": ["pid", "lqr"]}, "targets: each must be one of"),
        ({"gains": {"sm-adrc": {"free": ["eps"]}}}, "unknown gain 'eps'"),
        ({"gains": {"pid": {"bounds": {"kp": [2.0, 1.0]}}}}, "bounds.kp must be [lo, hi]"),
        ({"gains": {"sm-adrc": {"ratios": {"lam": "x"}}}}, "ratios: unknown gain 'x'"),
        ({"gains": {"sm-adrc": {"ratios": {"lam": 2}}}}, 'ratios must be a table gain = "'),
        (
            {"gains": {"sm-adrc": {"ratios": {"lam": "wo", "wo": "wc"}}}},
            "both gains must be free, and wo not itself a ratio",
        ),
        ({"gains": {"sm-adrc": {"ratios": {"bhat": "wo"}}}}, "no box for the product; give"),
        ({"verify": {}}, "unknown key 'verify'"),
        ({"benchmark": {"plant": "two-mode"}}, "[benchmark] plant must be one of flexible-link"),
    ],
)
def test_bad_configs_give_clear_errors(data, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("(", r"\(")):
        config_from_dict(data)


def test_default_toml_matches_the_defaults():
    assert load_config(os.path.join(ROOT, "optimize", "default.toml")).to_dict() == (
        load_config().to_dict()
    )


def test_script_reports_a_bad_config_in_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[polish]\nsteps = -3\n")
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, "optimize", "tune_gains.py"), "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "[polish] steps" in out.stderr


def test_cli_tune_has_the_script_options():
    out = subprocess.run(
        [sys.executable, "-m", "flexarm_jax.cli", "tune", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0
    for opt in (
        "--target",
        "--steps",
        "--candidates",
        "--resume",
        "--compare",
        "--devices",
        "--jobs",
    ):
        assert opt in out.stdout


def test_no_recompilation_between_steps_of_different_batch_sizes():
    """Stage sizes vary (active candidates, racing): batch lengths are bucketed, so the jitted
    evaluation compiles once per bucket, and gains never recompile."""
    from flexarm_jax.tuning.evaluate import _flat_fn

    space = GainSpace.default("pid")
    model = Model(substeps=1)
    cases = (Case("tracking", 0.7), Case("tracking", 2.0))
    rng = np.random.default_rng(0)
    sizes = []
    for n_sets in (3, 4, 3):  # 6 and 8 runs: one bucket of 8
        thetas = space.encode()[None] + 0.1 * rng.standard_normal((n_sets, space.dim))
        evaluate(space, thetas, cases, model, duration=0.0731)
        # the key `evaluate` uses (metrics None: every field)
        sizes.append(_flat_fn(space, model, None, True, None)._cache_size())
    assert sizes[0] == sizes[1] == sizes[2] >= 1


def test_batch_buckets_pad_little_and_take_few_sizes():
    """`bucket`: at least n, at most 25 % padding above 256 runs (powers of two below), four
    lengths per octave; equal chunks: chunked runs match one batch, in same-size chunks."""
    from flexarm_jax.tuning.evaluate import _flat_fn, bucket

    sizes = [bucket(n) for n in range(1, 20000)]
    assert all(s >= n for n, s in zip(range(1, 20000), sizes, strict=True))
    assert all(s == 8 or s == 1 << (s - 1).bit_length() for s in sizes[:256])
    assert max(s / n for n, s in zip(range(257, 20000), sizes[256:], strict=True)) <= 1.25
    assert sorted(set(s for s in sizes if 1024 < s <= 2048)) == [1280, 1536, 1792, 2048]
    assert sizes == sorted(sizes) and bucket(1152) == 1280 and bucket(288) == 320

    space = GainSpace.default("pid-dob")  # a jitted function of this test's own
    model = Model(substeps=1)
    cases = (Case("tracking", 0.7), Case("tracking", 2.0), Case("varying-mass"))
    thetas = space.encode()[None] + 0.1 * np.random.default_rng(1).standard_normal((7, 4))
    whole = evaluate(space, thetas, cases, model, duration=0.0731)
    before = _flat_fn(space, model, None, True, None)._cache_size()
    parts = evaluate(space, thetas, cases, model, duration=0.0731, chunk=8)  # 21 = 3 x 7 runs
    assert _flat_fn(space, model, None, True, None)._cache_size() == before + 1  # one chunk size
    np.testing.assert_allclose(parts.iae, whole.iae, rtol=1e-12)


def test_small_float64_batches_share_one_program_and_padding_changes_no_value():
    """Float64 batches of up to `X64_MIN_RUNS` runs (the race's and the judge's) compile once;
    a run's values do not depend on how many runs pad its batch (to the bit)."""
    from flexarm_jax.tuning.evaluate import X64_MIN_RUNS, _flat_fn

    space = GainSpace.default("adrc")
    model = Model(substeps=2, x64=True)
    cases = (Case("tracking", 0.7), Case("tracking", 2.0), Case("varying-mass"))
    thetas = space.encode()[None] + 0.1 * np.random.default_rng(2).standard_normal((50, 3))
    sizes, first = [], []
    for n_sets in (1, 4, 20, 50):  # 3, 12 and 60 runs: one batch of X64_MIN_RUNS; 150: 256
        m = evaluate(space, thetas[:n_sets], cases, model, duration=0.0731)
        sizes.append(_flat_fn(space, model, None, True, None)._cache_size())
        first.append(m.iae[0])
    assert 3 * 20 <= X64_MIN_RUNS < 3 * 50 and sizes[0] == sizes[1] == sizes[2] == sizes[3] - 1
    assert len({f.tobytes() for f in first}) == 1


def test_polish_steps_share_one_compiled_gradient(tiny_methods):
    from flexarm_jax.tuning.polish import _loss_and_grad_fn

    config, grad, _ = tiny_methods
    assert len(grad["polish_history"]) == 2
    model = Model(law="smooth", friction="exact", substeps=2, vmax=10.0)
    # two batch shapes: the polish's and the final polish's 2 starts (all three steps) and the
    # global search's one mean (both generations); a recompilation per step would make it 5
    fn = _loss_and_grad_fn(config.gains["sm-adrc-bl"], model, None, config.polish.mode)
    assert fn._cache_size() == 2


def test_surrogate_sign_simulates_the_exact_law_with_a_tanh_gradient():
    import jax

    scen = fj.Scenario(duration=1.5)
    exact = fj.simulate(fj.SMADRC(), None, scen, 1.0, config=SimConfig(vmax=10.0))
    sur = fj.SMADRC(sign="surrogate", eps=0.05)
    out = fj.simulate(sur, None, scen, 1.0, config=SimConfig(vmax=10.0))
    np.testing.assert_allclose(float(out.metrics.iae), float(exact.metrics.iae), rtol=1e-12)

    def iae(wc, ctrl):
        gains = fj.SMADRCGains(wc=wc)
        cfg = SimConfig(vmax=10.0, friction="smooth")
        return fj.simulate(ctrl, gains, scen, 1.0, config=cfg).metrics.iae

    g_sur = float(jax.grad(iae)(5.0, sur))
    g_exact = float(jax.grad(iae)(5.0, fj.SMADRC()))
    assert np.isfinite(g_sur) and g_sur != g_exact  # the exact sign's derivative is 0 a.e.


def test_polish_gradient_model_follows_its_sign_setting_and_floors_thin_layers():
    """[polish] sign = "surrogate" simulates the exact law (its loss is the deployed law's
    bounded IAE; a "smooth" model's is not), and a boundary-layer target's gradient model
    runs tanh(s / sqrt(eps^2 + [polish] eps^2)): at eps = 1e-4 rad/s it is the deployed law
    at sqrt(1e-8 + 1e-4), not at 1e-4."""
    cfg = load_config(overrides={"polish": {"copies": 1, "substeps": 2, "friction": "exact"}})
    kw = {"seed": 0, "step": 0, "vmax": 10.0, "duration": SHORT, "mesh": None}
    deployed = Model(substeps=2, vmax=10.0)

    def loss(space, theta, polish):
        mean, _ = smoothed_gradients(space, theta[None], CASES, polish, budget=Budget(), **kw)
        return mean[0]

    def bounded_iae(space, theta):
        return evaluate(space, theta[None], CASES, deployed, duration=SHORT).iae_bounded[0]

    sm = GainSpace.default("sm-adrc")
    theta = sm.encode()
    surrogate = loss(sm, theta, dataclasses.replace(cfg.polish, sign="surrogate"))
    np.testing.assert_allclose(surrogate, bounded_iae(sm, theta), rtol=1e-9)
    smooth = loss(sm, theta, cfg.polish)
    assert not np.allclose(smooth, surrogate, rtol=1e-6)

    bl = GainSpace.default("sm-adrc-bl")
    thin = bl.encode({**bl.gains_dict(bl.encode()), "eps": 1e-4})
    floored = bl.encode({**bl.gains_dict(bl.encode()), "eps": float(np.hypot(1e-4, 0.01))})
    got = loss(bl, thin, cfg.polish)
    np.testing.assert_allclose(got, bounded_iae(bl, floored), rtol=1e-9)
    assert not np.allclose(got, bounded_iae(bl, thin), rtol=1e-6)


def test_compare_verdicts_follow_the_medians_and_the_spread():
    from flexarm_jax.tuning.compare import verdict_table

    def runs(*scores):
        return [{"judge": {"score": s}} for s in scores]

    results = {
        "pid": {"gradient": runs(1.0, 1.05, 1.08), "random": runs(2.0, 0.9, 3.0), "cma": runs(0.5)},
        "adrc": {"gradient": runs(1.0, 2.0, 1.5), "random": runs(1.4), "cma": runs(1.6)},
    }
    pid, adrc = verdict_table(results).splitlines()[2:]
    assert pid.split("|")[2:5] == [
        " yes (1.05 vs 2) ",
        " **no** (1.05 vs 0.5) ",
        " yes (8.0%) ",
    ]
    assert adrc.split("|")[2:5] == [
        " **no** (1.5 vs 1.4) ",
        " yes (1.5 vs 1.6) ",
        " **no** (100.0%) ",
    ]


def test_compare_runs_the_seeds_from_the_first_seed(monkeypatch, tmp_path):
    """`--compare --seed S --seeds N` (or `seed = S` in the config) runs seeds S .. S+N-1."""
    from flexarm_jax import tune_cli
    from flexarm_jax.tuning import compare

    seen = {}
    monkeypatch.setattr(
        compare, "run_compare", lambda config, out, seeds, **kw: seen.setdefault("s", seeds)
    )
    monkeypatch.setattr(
        compare, "write_compare_docs", lambda r, md, fig, cmd: seen.update(cmd=cmd) or []
    )
    argv = ["--compare", "--seed", "3", "--seeds", "2", "--out", str(tmp_path)]
    assert tune_cli.main([*argv, "--doc", str(tmp_path / "t.md")]) == 0
    assert seen["s"] == (3, 4) and seen["cmd"].endswith("--compare --seed 3 --seeds 2")
    # the page shows the seeds asked for, not every result file in the folder
    for seed in (3, 4, 9):
        with open(tmp_path / f"gradient_pid_seed{seed}.json", "w") as f:
            json.dump({"target": "pid", "method": "gradient", "seed": seed}, f)
    assert [r["seed"] for r in compare.load_results(str(tmp_path), (3, 4))["pid"]["gradient"]] == [
        3,
        4,
    ]
    assert len(compare.load_results(str(tmp_path))["pid"]["gradient"]) == 3


def test_judge_optimum_counts_its_runs_and_never_ends_above_its_start():
    """CMA-ES on the judge (`tuning.optimum`, the reference of docs/tuning_optimum.md): the
    given gains are evaluated first, so the lowest found is at most their judged score; the
    runs are exactly generations x popsize judge evaluations plus the finalists'."""
    from flexarm_jax.tuning.optimum import (
        OptimumSettings,
        evaluations_runs,
        judge_optimum,
        optimum_markdown,
    )

    config = config_from_dict({**TINY, "targets": ["pid"]})
    settings = OptimumSettings(starts=2, generations=2, popsize=4, finalists=2)
    x0 = config.gains["pid"].encode({"kp": 30.0, "ki": 20.0, "kd": 0.3})
    res = judge_optimum(config, "pid", settings, x0=x0, log=lambda s: None)
    n_cases = len(pipeline.Context(config, "pid", 0, None, lambda s: None).cases)
    assert [r["start"] for r in res["starts"]] == ["given gains", "random 1"]
    for r in res["starts"]:
        assert r["evaluations"] == 2 * 4
        assert r["runs"] == evaluations_runs(config, settings, n_cases)
    assert res["given"]["passed"]
    assert res["best"]["score"] <= res["given"]["score"]
    assert res["best"]["score"] == min(r["score"] for r in res["starts"])
    md = optimum_markdown([res])
    assert "| PID | given gains |" in md and "| PID | random 1 |" in md
    with pytest.raises(ValueError, match="optimum starts must be an integer >= 1"):
        OptimumSettings(starts=0)


def _tiny_judge_files(tmp_path, gains):
    """(a TOML file of a short benchmark and a small judge, a picks folder holding
    tuned_pid.json with ``gains``) for the judge scripts."""
    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        "[benchmark]\nduration = 2.5\nmass_ratios = [0.5, 4.0]\n"
        "[judge]\nsubsteps = [4, 8]\ngrid_points = 3\ngrid_substeps = 4\n"
    )
    picks = tmp_path / "picks"
    picks.mkdir()
    (picks / "tuned_pid.json").write_text(json.dumps({"gains": gains}))
    return cfg, picks


def test_judge_optimum_script_writes_its_page(tmp_path):
    """optimize/judge_optimum.py (`make tune-optimum`): settings from a TOML file, the given
    gains from a picks folder, one JSON per target (a rerun reuses it) and the page."""
    gains = {"kp": 30.0, "ki": 20.0, "kd": 0.3}
    cfg, picks = _tiny_judge_files(tmp_path, gains)
    out, doc = tmp_path / "out", tmp_path / "optimum.md"
    cmd = [sys.executable, os.path.join(ROOT, "optimize", "judge_optimum.py")]
    cmd += ["--config", str(cfg), "--target", "pid", "--starts", "1", "--generations", "1"]
    cmd += ["--popsize", "2", "--picks", str(picks), "--out", str(out), "--doc", str(doc)]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    res = json.loads((out / "optimum_pid.json").read_text())
    assert res["starts"][0]["start"] == "given gains" and res["given"]["passed"]
    assert res["given"]["gains"] == pytest.approx({**gains})
    page = doc.read_text()
    assert "| PID | given gains |" in page and "--generations 1" in page
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "done (from" in again.stdout
    # a result made by other code (or with other settings or given gains) is not reused
    made = res["made_with"]
    stale = {**res, "made_with": {**made, "provenance": {**made["provenance"], "jax": "0.0.1"}}}
    (out / "optimum_pid.json").write_text(json.dumps(stale))
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0 and "done (from" not in rerun.stdout, rerun.stdout
    assert "was made with other settings, given gains or code: running it again" in rerun.stdout
    assert json.loads((out / "optimum_pid.json").read_text())["made_with"] == made
    bad = subprocess.run([*cmd[:2], "--starts", "0"], capture_output=True, text=True)
    assert bad.returncode == 2 and "optimum starts must be an integer >= 1" in bad.stderr


def test_grid_check_bounds_the_judged_scores_of_its_points(tmp_path):
    """optimize/judge_grid.py (`make tune-grid`): every grid point runs at the judge's first
    substep count; the lowest of those is at most the judged score of the finalists (the
    judge takes the worse over its counts), the next level is one step wide around the best
    judged, and bad settings are a clear error."""
    cfg, picks = _tiny_judge_files(tmp_path, {"kp": 30.0, "ki": 20.0})
    doc = tmp_path / "grid.md"
    cmd = [sys.executable, os.path.join(ROOT, "optimize", "judge_grid.py"), "--config", str(cfg)]
    cmd += ["--points", "3", "--half-width", "0.2", "--picks", str(picks)]
    cmd += ["--optimum", str(tmp_path / "none"), "--doc", str(doc)]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    page = doc.read_text()
    assert "the tuner's pick" in page and "| 1 | 27 | 0.2 | 0.2 |" in page and "| 2 | 27 |" in page

    from flexarm_jax.tuning.grid import grid_check

    config = load_config(str(cfg), {"targets": ["pid"]})
    ctx = pipeline.Context(config, "pid", 0, None, lambda s: None)
    centre = ctx.space.encode({"kp": 30.0, "ki": 20.0})
    (level,) = grid_check(ctx, centre, points=2, half_width=0.1, levels=1, finalists=2)
    assert level["points"] == 8 and level["step"] == pytest.approx(0.2)
    assert level["lower_bound"] <= level["score"] + 1e-12
    # the bound is the grid's lowest worst IAE at S = 4, float64: the corners evaluated here
    corners = centre + 0.1 * np.array(list(itertools.product([-1, 1], repeat=3)))
    m = evaluate(
        ctx.space, corners, ctx.cases, Model(substeps=4, x64=True, vmax=10.0), duration=2.5
    )
    assert level["lower_bound"] == pytest.approx(worst_score(m).min(), rel=1e-12)
    bad = subprocess.run([*cmd[:4], "--points", "1"], capture_output=True, text=True)
    assert bad.returncode == 2 and "grid needs points >= 2" in bad.stderr


def test_box_bound_finds_the_grids_exact_minimum_while_pruning(tmp_path):
    """`grid.box_bound` (`make tune-grid --box N`): its branch and bound runs only part of
    the box grid in full, yet its lowest worst IAE and the count of points under a value are
    those of running every point on every run; the page's table is written by the script."""
    from flexarm_jax.tuning.grid import _grid_minimum, box_bound

    cfg, picks = _tiny_judge_files(tmp_path, {"kp": 30.0, "ki": 20.0})
    config = load_config(str(cfg), {"targets": ["pid"]})
    ctx = pipeline.Context(config, "pid", 0, None, lambda s: None)
    sp, model = ctx.space, Model(substeps=4, x64=True, vmax=10.0)
    axes = [np.linspace(lo, hi, 4) for lo, hi in zip(sp.log_lower, sp.log_upper, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, sp.dim)
    full = worst_score(evaluate(sp, grid, ctx.cases, model, duration=2.5))
    # bounded by tracking at 4 m0 (a weak bound here: 4 points must be run in full), and by
    # the varying-mass run (the default)
    for first in (ctx.cases[1:2], None):
        lower, worst, done = _grid_minimum(ctx, grid, model, Budget(), chunk=1, first=first)
        assert done < len(grid)  # pruned: not every point was run in full
        assert worst.min() == pytest.approx(full.min(), rel=1e-12)
        run = np.isfinite(worst)
        assert np.allclose(worst[run], full[run], rtol=1e-12)
        assert np.all(lower <= full + 1e-12)  # the bounding run's IAE is at most the worst
        assert np.all(lower[~run] >= full.min())  # no pruned point could be the lowest
        assert np.all(run[lower < full.min()])  # and every point that could was run in full
    # with ``keep``, every point at most it is run in full: its count is exact
    below = float(np.sort(full)[5])
    _, worst, done = _grid_minimum(ctx, grid, model, Budget(), chunk=1, keep=below)
    assert np.sum(worst <= below) == np.sum(full <= below) == 6 and done < len(grid)
    # basin grids of 3 points per gain are box points again (one step either side): the
    # count is of distinct points
    r = box_bound(ctx, points=4, below=below, basins=2, basin_points=3, log=lambda s: None)
    assert r["box_lowest"] == pytest.approx(full.min(), rel=1e-12) and r["points"] == 64
    assert r["n_below"] == 6 and r["lowest"] == pytest.approx(r["box_lowest"], rel=1e-12)
    # the judge takes the worse over S = 4 and 8 (and the grid): never below the S = 4 lowest
    assert r["score"] >= r["lowest"] - 1e-12 and r["judged_below"] <= r["judged_passed"]
    assert r["judged"] >= min(r["n_below"], r["judged_max"])
    # knife_edge: a passing gain set on copies that equal the plant (spread 0) and under a
    # negligible gain error passes everywhere; gains far past the stability edge fail all
    from flexarm_jax.tuning.grid import knife_edge

    flat = load_config(str(cfg), {"targets": ["pid"], "margin": {"spread": 0.0}})
    ctx0 = pipeline.Context(flat, "pid", 0, None, lambda s: None)
    judged = judge(sp, grid, ctx.cases, config.judge, budget=Budget(), **ctx.kw)
    ok = next(j for j in judged if j["passed"])
    bad = sp.encode({"kp": 200.0, "ki": 500.0, "kd": 1e-3})
    a, b = knife_edge(ctx0, [ok["theta"], bad], copy_seeds=2, gain_error=1e-9)
    assert a["copy_seeds_diverged"] == 0 and a["gain_error_failed"] == 0.0
    assert all(b["models"].values()) and b["copy_seeds_diverged"] == 2
    assert b["gain_error_failed"] == 1.0 and b["margin_passed_seeds"] == 0
    doc = tmp_path / "grid.md"
    pick = {"gains": {"kp": 30.0, "ki": 20.0, "kd": 0.26}, "judge": {"score": 0.5}}
    (picks / "tuned_pid.json").write_text(json.dumps(pick))
    cmd = [sys.executable, os.path.join(ROOT, "optimize", "judge_grid.py"), "--config", str(cfg)]
    cmd += ["--points", "2", "--half-width", "0.1", "--levels", "1", "--picks", str(picks)]
    cmd += ["--optimum", str(tmp_path / "none"), "--doc", str(doc), "--box", "3"]
    cmd += ["--basins", "1", "--basin-points", "2", "--below", "1", "--knife-edge", "2"]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    page = doc.read_text()
    assert "| whole box | - | - | 27 |" in page and "at most 1 at S = 4: **" in page
    assert "| diverges at S = 4, float32 | diverges at S = 20, float64 |" in page
    assert "| the tuner's pick: kp = 30, ki = 20, kd = 0.26 | 0.5 |" in page
    assert "diverges at S = 10, float32 | copy seeds diverging (of 6) | seeds whose" in page
