"""The judge (`tuning.judge`): float64 at both substep counts, the grid, gain errors."""

import numpy as np
import pytest

import flexarm_jax as fj
from flexarm_jax.params import SimConfig
from flexarm_jax.tuning import Budget, Case, GainSpace, Model, config_from_dict, evaluate, judge
from flexarm_jax.tuning.evaluate import DIVERGED_PENALTY
from flexarm_jax.tuning.judge import SENSITIVITY_SAMPLES, gain_sensitivity

KW = {"vmax": 10.0, "mesh": None, "grid_range": (0.5, 4.0)}


def test_judge_uses_float64_at_both_substep_counts_and_its_grid():
    space = GainSpace.default("pid")
    cfg = config_from_dict({"judge": {"substeps": [50, 100], "grid_points": 3}}).judge
    budget = Budget()
    out = judge(
        space,
        space.encode()[None],
        (Case("tracking", 1.0),),
        cfg,
        duration=1.5,
        budget=budget,
        **KW,
    )[0]
    assert budget.total == 1 * 2 + 3
    assert set(out["worst_iae_per_substeps"]) == {"50", "100"}
    for s in (50, 100):
        ref = fj.simulate(
            "pid", None, fj.Scenario(duration=1.5), 1.0, config=SimConfig(substeps=s, vmax=10.0)
        )
        np.testing.assert_allclose(
            out["worst_iae_per_substeps"][str(s)], float(ref.metrics.iae), rtol=1e-12
        )
    assert out["worst_iae_per_substeps"]["50"] != out["worst_iae_per_substeps"]["100"]
    np.testing.assert_allclose(out["grid_mass_ratios"], np.geomspace(0.5, 4.0, 3))
    ref = fj.simulate(
        "pid", None, fj.Scenario(duration=1.5), 4.0, config=SimConfig(substeps=50, vmax=10.0)
    )
    np.testing.assert_allclose(out["grid_iae"][-1], float(ref.metrics.iae), rtol=1e-12)
    assert out["passed"] and out["score"] == out["worst_iae"]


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
    cfg = config_from_dict({"judge": {"grid_points": 0}}).judge
    out = judge(space, theta, cases, cfg, duration=3.0, budget=Budget(), **KW)[0]
    assert not out["passed"] and out["score"] >= DIVERGED_PENALTY
    assert any("S=50" in d for d in out["diverged"])


def test_gain_sensitivity_is_the_judge_on_perturbed_copies():
    """The report of the picked gains under gain errors, against `judge` on the same copies."""
    space = GainSpace.default("pid")
    theta = space.encode({"kp": 30.07, "ki": 18.34, "kd": 0.2169})
    cases = (Case("tracking", 0.5), Case("tracking", 4.0))
    over = {"substeps": [4, 8], "grid_points": 0, "sensitivity": [1e-9, 0.3]}
    cfg = config_from_dict({"judge": over}).judge
    kw = {"vmax": 10.0, "duration": 2.5, "mesh": None}
    tiny, wide = gain_sensitivity(space, theta, cases, cfg, np.random.default_rng(3), **kw)
    ref = judge(space, theta[None], cases, cfg, budget=Budget(), grid_range=(1, 1), **kw)[0]
    assert tiny["diverged_fraction"] == 0.0 and tiny["samples"] == SENSITIVITY_SAMPLES
    np.testing.assert_allclose(tiny["median"], ref["worst_iae"], rtol=1e-6)
    rng = np.random.default_rng(3)
    rng.standard_normal((SENSITIVITY_SAMPLES, space.dim))  # the first size's draws
    copies = space.clip(theta + 0.3 * rng.standard_normal((SENSITIVITY_SAMPLES, space.dim)))
    judged = judge(space, copies, cases, cfg, budget=Budget(), grid_range=(1, 1), **kw)
    ok = [j["worst_iae"] for j in judged if j["passed"]]
    assert wide["diverged_fraction"] == pytest.approx(1.0 - len(ok) / SENSITIVITY_SAMPLES)
    np.testing.assert_allclose(wide["median"], np.median(ok), rtol=1e-12)
    assert wide["p10"] < wide["p90"]
