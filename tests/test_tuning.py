"""Robust gain tuning (flexarm_jax.tuning, optimize/tune_gains.py).

Short horizons, few runs and one substep keep the compile and run times small; the test
session runs in float64 (conftest).
"""

from __future__ import annotations

import json
import math
import os
import pickle
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from flexarm_jax.simulate import simulate_batch
from flexarm_jax.tuning import gradient as G
from flexarm_jax.tuning.config import ConfigError, ObjectiveConfig, config_from_dict, load_config
from flexarm_jax.tuning.problem import (
    GainSpace,
    Problem,
    ScenarioEntry,
    aggregate,
    batch_metrics,
    exact_fn,
    search_model,
    update_pool,
)
from flexarm_jax.tuning.run import TuningInterrupted, run_tuning

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A 2.5 s horizon covers the start of the move (t = 1 s) and the first mass change of the
# varying-mass profile (t = 2 s).
DURATION = 2.5
ENTRIES = (
    ScenarioEntry("tracking", 0.5),
    ScenarioEntry("tracking", 4.0),
    ScenarioEntry("varying-mass", 1.0),
)


def make_problem(
    controller,
    *,
    entries=ENTRIES,
    duration=DURATION,
    vmax=10.0,
    objective=None,
    friction="smooth",
    sign="smooth",
    gains=None,
):
    config = config_from_dict({"gains": {controller: gains or {}}})
    return Problem(
        controller=controller,
        space=GainSpace.from_config(controller, config.gains[controller]),
        entries=entries,
        duration=duration,
        vmax=vmax,
        objective=objective or ObjectiveConfig(),
        friction=friction,
        sign=sign,
        substeps=1,
    )


# ----------------------------------------------------------------------------- objective
def test_scenario_set_reproduces_the_core_scenarios():
    """The common-structure batch gives the same metrics as simulate_batch on the real ones."""
    problem = make_problem("pid")
    scen = problem.scenario_set()
    theta = problem.space.encode()[None, :]
    ctrl, cfg = search_model("pid", 0.1, "exact", 10.0, 1)
    m = batch_metrics(ctrl, problem.space.full_vector(jnp.asarray(theta)), scen, problem.plant, cfg)
    ref_t = simulate_batch(
        "pid", None, make_scenario_set_name("tracking"), [0.5, 4.0], config=cfg
    ).metrics
    ref_v = simulate_batch(
        "pid", None, make_scenario_set_name("varying-mass"), [1.0], config=cfg
    ).metrics
    for field in ("iae", "max_abs_error", "rms_voltage"):
        got = np.asarray(getattr(m, field))[0]
        want = np.concatenate(
            [np.asarray(getattr(ref_t, field)), np.asarray(getattr(ref_v, field))]
        )
        np.testing.assert_allclose(got, want, rtol=1e-12)  # same signals, other XLA program
    assert np.all(np.asarray(ref_t.iae) > 1e-3)  # the move has started: a real comparison
    assert float(ref_v.iae[0]) != pytest.approx(float(ref_t.iae[0]), rel=1e-3)  # mass varies


def make_scenario_set_name(name):
    from flexarm_jax.scenarios import make_scenario

    return make_scenario(name, duration=DURATION)


def test_aggregations():
    losses = jnp.array([[1.0, 2.0, 4.0, 3.0]])
    agg = {
        a: float(
            aggregate(losses, ObjectiveConfig(aggregation=a, temperature=0.5, cvar_alpha=0.5))[0]
        )
        for a in ("mean", "max", "softmax", "cvar")
    }
    assert agg["mean"] == pytest.approx(2.5)
    assert agg["max"] == 4.0
    assert agg["cvar"] == pytest.approx(3.5)  # mean of the worst half
    assert agg["mean"] < agg["softmax"] < agg["max"]
    cold = float(aggregate(losses, ObjectiveConfig(aggregation="softmax", temperature=1e-3))[0])
    assert cold == pytest.approx(4.0 - 1e-3 * math.log(4), abs=1e-6)


@pytest.mark.parametrize("controller", ["adrc", "sm-adrc"])
def test_objective_gradient_matches_central_differences(controller):
    """d objective / d log-gains by reverse mode through the loop equals central differences."""
    objective = ObjectiveConfig(aggregation="softmax", temperature=0.05)
    # No voltage limit (its kinks would spoil finite differences); smooth friction and sign.
    problem = make_problem(
        controller,
        entries=ENTRIES[:2],
        vmax=1e4,
        objective=objective,
        gains={"initial": {"bhat": 100.0}},
    )
    scen = problem.scenario_set()
    eps = 0.05
    theta = jnp.asarray(problem.space.encode())

    def f(th):
        return problem.smooth_losses(th, eps, scen)[0]

    grad = jax.grad(lambda th: f(th[None])[0])(theta)
    h = 1e-5
    eye = np.eye(theta.size)
    plus_minus = jnp.concatenate([theta + h * eye, theta - h * eye])
    values = np.asarray(f(plus_minus))
    fd = (values[: theta.size] - values[theta.size :]) / (2 * h)
    np.testing.assert_allclose(np.asarray(grad), fd, rtol=2e-4, atol=1e-9)
    assert np.all(np.abs(fd) > 1e-7)  # every gain matters: a real check


def test_unstable_gains_give_finite_loss_and_gradient():
    """A diverging run gives a large, finite loss and finite gradients, and is flagged."""
    problem = make_problem("adrc", entries=ENTRIES[:2], objective=ObjectiveConfig("max"))
    scen = problem.scenario_set()
    good = problem.space.encode()
    bad = problem.space.encode({"wc": 60.0, "wo": 5.0, "bhat": 0.5})
    thetas = jnp.asarray(np.stack([good, bad]))
    losses, metrics = problem.smooth_losses(thetas, 0.01, scen)
    assert bool(np.all(np.asarray(metrics.diverged)[1]))
    assert not bool(np.any(np.asarray(metrics.diverged)[0]))
    losses = np.asarray(losses)
    assert np.all(np.isfinite(losses)) and losses[1] > 10 * losses[0]
    grad = jax.grad(lambda th: problem.smooth_losses(th, 0.01, scen)[0].sum())(thetas)
    assert np.all(np.isfinite(np.asarray(grad)))


def test_non_finite_step_is_skipped_per_start():
    """A start whose candidate gives a non-finite loss returns to its last good point (with a
    halved step); the other start is not affected."""
    problem = make_problem("pid", entries=ENTRIES[:1])
    config = load_config(overrides={"search": {"starts": 2, "steps": 3, "screen": 0}}).search
    state = G.init_search(problem, config, seed=0)
    good = state.theta.copy()
    state.theta = good.copy()
    state.theta[1, 0] = np.nan  # as if the last update had produced a NaN
    G.run_search(problem, config, state, stop_after=1)
    assert state.skipped.tolist() == [0, 1]
    assert state.scale.tolist() == [1.0, 0.5]
    np.testing.assert_array_equal(state.theta[1], good[1])  # back at its anchor
    assert np.all(np.isfinite(state.theta)) and not np.array_equal(state.theta[0], good[0])
    assert math.isfinite(state.best_value)


def test_surrogate_sign_simulates_the_exact_law():
    """sign='surrogate' simulates the exact sign law (up to rounding: another XLA program) and
    has a finite, non-zero gradient (the smooth law would differ by far more)."""
    problem = make_problem("sm-adrc", entries=ENTRIES[:2], friction="exact", sign="surrogate")
    scen = problem.scenario_set()
    theta = jnp.asarray(problem.space.encode({"bhat": 300.0, "wo": 100.0}))[None]
    sur, m_sur = problem.smooth_losses(theta, 0.01, scen)
    ex, m_ex = problem.exact_losses(theta, scen)
    np.testing.assert_allclose(np.asarray(m_sur.iae), np.asarray(m_ex.iae), rtol=1e-12)
    assert float(sur[0]) == pytest.approx(float(ex[0]), rel=1e-12)
    smooth = make_problem("sm-adrc", entries=ENTRIES[:2], friction="exact")
    tanh_loss = float(smooth.smooth_losses(theta, 0.01, scen)[0][0])
    assert abs(tanh_loss - float(ex[0])) > 1e-6 * float(ex[0])
    grad = jax.grad(lambda th: problem.smooth_losses(th, 0.01, scen)[0].sum())(theta)
    assert np.all(np.isfinite(np.asarray(grad))) and np.any(np.asarray(grad) != 0)


def test_pool_keeps_the_best_distinct_gain_sets():
    pool = update_pool(
        [], [[0.0, 0.0], [0.005, 0.0], [1.0, 1.0], [2.0, 2.0]], [3.0, 1.0, 2.0, math.nan], 2
    )
    assert pool == [(1.0, (0.005, 0.0), None), (2.0, (1.0, 1.0), None)]  # (0, 0): neighbour
    pool = update_pool(pool, [[3.0, 3.0]], [0.5], 2, tag=7)
    assert [(v, tag) for v, _, tag in pool] == [(0.5, 7), (1.0, None)]


# --------------------------------------------------------------------------- optimisation
def test_short_optimisation_lowers_the_objective_from_the_paper_gains():
    problem = make_problem("pid", entries=ENTRIES[:2], objective=ObjectiveConfig("max"))
    config = load_config(
        overrides={"search": {"starts": 2, "steps": 10, "screen": 0, "eval_every": 5}}
    ).search
    state = G.init_search(problem, config, seed=0)
    scen = problem.scenario_set()
    paper = float(exact_fn(problem)(jnp.asarray(problem.space.encode())[None], scen)[0])
    G.run_search(problem, config, state)
    assert state.history["eval_loss"][0][0] == pytest.approx(paper)  # start 0 = paper gains
    assert state.best_value < 0.8 * paper
    # the kept best really has that exact objective
    again = float(exact_fn(problem)(jnp.asarray(state.best_theta)[None], scen)[0])
    assert again == pytest.approx(state.best_value, rel=1e-12)


# ------------------------------------------------------------------------ resume / script
TINY = {
    "controllers": ["pid"],
    "benchmark": {"duration": 2.0, "mass_ratios": [1.0, 4.0], "varying_mass": False, "substeps": 1},
    "search": {"steps": 6, "starts": 2, "screen": 4, "eval_every": 2},
    "baseline": {"popsize": 2},
    "verify": {"substeps": 1, "grid_points": 3},
}


class StopAfter:
    """should_stop that turns true at its n-th call."""

    def __init__(self, n):
        self.n, self.calls = n, 0

    def __call__(self):
        self.calls += 1
        return self.calls >= self.n


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("straight")
    results = run_tuning(
        load_config(overrides=TINY), str(out), log=lambda s: None, write_report=False
    )
    return out, results


def test_resume_gives_the_same_result_as_an_uninterrupted_run(uninterrupted, tmp_path):
    _, straight = uninterrupted
    config = load_config(overrides=TINY)
    with pytest.raises(TuningInterrupted):  # stopped in the gradient search
        run_tuning(
            config, str(tmp_path), log=lambda s: None, should_stop=StopAfter(3), write_report=False
        )
    ckpt = tmp_path / "checkpoint.pkl"
    with open(ckpt, "rb") as f:
        assert pickle.load(f)["current"]["search"].step == 2
    with pytest.raises(TuningInterrupted):  # stopped again, now inside CMA-ES
        run_tuning(
            config,
            str(tmp_path),
            resume=True,
            log=lambda s: None,
            should_stop=StopAfter(6),
            write_report=False,
        )
    with open(ckpt, "rb") as f:
        cur = pickle.load(f)["current"]
    assert cur["phase"] == "baseline" and 0 < cur["cma"].generation
    resumed = run_tuning(config, str(tmp_path), resume=True, log=lambda s: None, write_report=False)
    a, b = straight["pid"], resumed["pid"]
    assert a["gains"] == b["gains"]
    assert a["baseline"]["gains"] == b["baseline"]["gains"]
    assert a["history"] == b["history"]
    assert a["search"]["runs"] == b["search"]["runs"] >= b["baseline"]["runs"]
    assert not ckpt.exists()  # removed after a complete run
    on_disk = json.loads((tmp_path / "tuned_pid.json").read_text())
    assert on_disk["controller"] == "pid" and on_disk["gains"] == b["gains"]


def test_result_file_and_report(uninterrupted):
    out, results = uninterrupted
    r = json.loads((out / "tuned_pid.json").read_text())
    assert set(r["gains"]) == {"kp", "ki", "kd"}
    assert r["search"]["runs"] >= r["baseline"]["runs"] > 0
    ver = r["verification"]
    assert set(ver) == {"paper", "tuned", "baseline"}
    assert len(ver["tuned"]["exact"]) == 2 and len(ver["tuned"]["grid"]["iae"]) == 3
    assert ver["tuned"]["worst_iae"] == max(m["iae"] for m in ver["tuned"]["exact"])
    from flexarm_jax.tuning.report import write_report

    files = write_report(str(out), results, load_config(overrides=TINY))
    for name in files:
        assert (out / name).stat().st_size > 0
    text = (out / "report.md").read_text()
    assert "| PID |" in text and "CMA-ES" in text


def test_resume_refuses_a_checkpoint_with_other_settings(tmp_path):
    config = load_config(overrides=TINY)
    with pytest.raises(TuningInterrupted):
        run_tuning(
            config, str(tmp_path), log=lambda s: None, should_stop=StopAfter(2), write_report=False
        )
    other = load_config(overrides={**TINY, "seed": 5})
    with pytest.raises(ConfigError, match="first difference: seed"):
        run_tuning(other, str(tmp_path), resume=True, log=lambda s: None, write_report=False)


# ------------------------------------------------------------------------------- configs
@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"serach": {}}, "unknown key 'serach'"),
        ({"search": {"stpes": 3}}, r"\[search\]: unknown key 'stpes'"),
        ({"search": {"steps": 0}}, r"\[search\] steps must be an integer in \[1, 100000\]"),
        ({"search": {"steps": 2.5}}, r"\[search\] steps must be an integer"),
        ({"search": {"learning_rate": -1.0}}, r"learning_rate must be a number in \(0, 10\]"),
        ({"objective": {"aggregation": "median"}}, "aggregation must be one of mean, max"),
        ({"benchmark": {"mass_ratios": [1.0, -2.0]}}, "mass_ratios must be a number"),
        ({"benchmark": {"varying_mass": "yes"}}, "varying_mass must be true or false"),
        ({"controllers": ["pid", "lqr"]}, "each must be one of pid, pid-dob, adrc, sm-adrc"),
        ({"gains": {"pid": {"free": ["kp", "wc"]}}}, r"\[gains.pid\] free: unknown gain 'wc'"),
        ({"gains": {"adrc": {"bounds": {"wo": [50.0, 10.0]}}}}, "bounds.wo must be"),
        ({"gains": {"lqr": {}}}, "unknown controller 'lqr'"),
        ({"verify": {"grid_min": 5.0, "grid_max": 1.0}}, "grid_max must be >= grid_min"),
    ],
)
def test_bad_configs_give_clear_errors(data, message):
    with pytest.raises(ConfigError, match=message):
        config_from_dict(data)


def test_bad_toml_files(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(str(tmp_path / "missing.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text("[search\nsteps = 3\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(str(bad))
    good = tmp_path / "good.toml"
    good.write_text('seed = 3\n[search]\nsteps = 7\n[gains.pid]\nfree = ["kp", "kd"]\n')
    cfg = load_config(str(good), {"search": {"starts": 3}})
    assert (cfg.seed, cfg.search.steps, cfg.search.starts) == (3, 7, 3)
    assert cfg.gains["pid"].free == ("kp", "kd")
    assert cfg.gains["sm-adrc"].free == ("wc", "wo", "bhat", "eta", "lam")


def test_default_toml_matches_the_defaults():
    cfg = load_config(os.path.join(ROOT, "optimize", "default.toml"))
    assert cfg.to_dict() == load_config().to_dict()


def test_script_reports_a_bad_config_in_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[search]\nsteps = -3\n")
    proc = subprocess.run(
        [
            sys.executable,
            os.path.join(ROOT, "optimize", "tune_gains.py"),
            "--config",
            str(bad),
            "--out",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "tune_gains.py: error: [search] steps must be an integer in [1, 100000]; got -3"
    ]


def test_frozen_gains_keep_their_values():
    problem = make_problem("sm-adrc", gains={"free": ["wc", "wo"], "initial": {"eta": 2.0}})
    assert problem.space.free == ("wc", "wo")
    vec = np.asarray(problem.space.full_vector(jnp.asarray([np.log(3.0), np.log(50.0)])))
    names = problem.space.names
    assert vec[names.index("wc")] == pytest.approx(3.0)
    assert vec[names.index("eta")] == 2.0 and vec[names.index("bhat")] == 56.94
    assert problem.space.encode({"wc": 1e6})[0] == pytest.approx(np.log(60.0))  # clipped
