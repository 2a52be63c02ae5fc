"""The margin score (`tuning.margin`): the worst of the coarse copies and the judge's runs."""

import numpy as np
from conftest import CASES, SHORT

from flexarm_jax.tuning import Budget, GainSpace, Model, config_from_dict, evaluate
from flexarm_jax.tuning.evaluate import worst_score
from flexarm_jax.tuning.margin import MarginObjective

KW = {"vmax": 10.0, "duration": SHORT, "mesh": None}


def objective(space, copies=1):
    cfg = config_from_dict({"margin": {"copies": copies, "substeps": 2}}).margin
    rng = np.random.default_rng(0)
    return MarginObjective(space, CASES, cfg, judge_substeps=(4, 8), rng=rng, **KW)


def test_the_margin_score_is_the_worst_of_its_parts_and_never_below_the_judged():
    space = GainSpace.default("pid")
    obj = objective(space)
    thetas = np.stack([space.encode(), space.encode({"kp": 5.0, "ki": 1.0, "kd": 0.3})])
    budget = Budget()
    s = obj(thetas, budget, "margin")
    n = len(CASES)
    assert budget.total == 2 * obj.runs_per_set == obj.stage_runs(2) == 2 * (2 * n + 2 * n)
    coarse = evaluate(space, thetas, obj.coarse, Model(substeps=2), duration=SHORT)
    parts = [worst_score(coarse, obj.weights)]
    for sub in (4, 8):
        judged = evaluate(space, thetas, CASES, Model(substeps=sub, x64=True), duration=SHORT)
        parts.append(worst_score(judged))
    np.testing.assert_allclose(s, np.max(parts, axis=0), rtol=1e-6)
    assert np.all(s >= parts[1]) and np.all(s >= parts[2])
    assert obj.weights.tolist() == [1.0] * n + [0.5] * n  # the copies count x COPY_WEIGHT


def test_racing_runs_the_judges_runs_only_below_the_threshold():
    """With a threshold, a gain set whose coarse score is already above it keeps that score
    (a lower bound, still above the threshold): the others score exactly as without racing."""
    space = GainSpace.default("pid")
    obj = objective(space)
    thetas = np.stack([space.encode(), space.encode({"kp": 5.0, "ki": 1.0, "kd": 0.3})] * 2)
    full = obj(thetas, Budget(), "x")
    budget = Budget()
    raced = obj(thetas, budget, "x", threshold=np.array([np.inf, np.inf, 0.0, 0.0]))
    np.testing.assert_array_equal(raced[:2], full[:2])
    assert np.all(raced[2:] <= full[2:]) and np.all(raced[2:] >= 0.0)
    n = len(CASES)
    assert budget.total == 4 * 2 * n + 2 * 2 * n  # coarse for all, the judge's for two
    top = Budget()
    obj(thetas, top, "x", top=1)
    assert top.total == 4 * 2 * n + 1 * 2 * n
