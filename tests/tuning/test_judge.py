"""The judge (`tuning.judge`): float64 at both substep counts, the grid, gain errors."""

import numpy as np

import flexarm_jax as fj
from flexarm_jax.params import SimConfig
from flexarm_jax.tuning import Budget, Case, GainSpace, Model, config_from_dict, evaluate, judge
from flexarm_jax.tuning.evaluate import DIVERGED_PENALTY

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
