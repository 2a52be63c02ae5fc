"""Deployability requirements (`tuning.requirements`): the cases, the constrained score, the
final check in the judge's model, and the pipeline tuning under them."""

import numpy as np
import pytest
from conftest import SHORT, quiet, tiny
from helpers import compilations

from flexarm_jax.tuning import Budget, Case, GainSpace, Model, config_from_dict, evaluate, tune
from flexarm_jax.tuning.config import ConfigError, requirements_at_level
from flexarm_jax.tuning.evaluate import worst_parts
from flexarm_jax.tuning.requirements import (
    INFEASIBLE,
    METRICS,
    RequirementObjective,
    deployability,
    gain_error_offsets,
    requirement_cases,
    violation,
)

KW = {"vmax": 10.0, "duration": SHORT, "mesh": None}
BENCH = (Case("tracking", 0.5), Case("tracking", 4.0), Case("varying-mass"))
# the ideal-model PID optimum (`flexarm tune --requirements none`, seed 0): on the edge
KNIFE_EDGE = {"kp": 24.72, "ki": 27.99, "kd": 0.3311}
SLOW = {"kp": 3.12, "ki": 0.09067, "kd": 0.01453}  # a deployable PID set


def test_the_default_cases_in_race_order_with_the_safety_in_their_ratios():
    req = config_from_dict({}).requirements
    stated = [(r.item, r.value) for r in requirement_cases(req)]
    assert stated == [
        ("loop_delay", 2),
        ("stiffness", 0.9),
        ("stiffness", 1.1),
        ("loop_gain", 0.5),
        ("loop_gain", 2.0),
        ("delay_samples", 1),
    ]
    assert all(r.limit == 1.0 for r in requirement_cases(req))
    margin = requirement_cases(req, 0.1)
    assert [(r.item, r.value) for r in margin] == stated
    assert all(r.limit == pytest.approx(1 / 1.1) for r in margin)
    case = requirement_cases(req)[0].apply(BENCH[0])
    sizes = (("max_delay", 1), ("max_loop_delay", 2))
    assert case.realism == (("loop_delay", 2), *sizes)
    assert case.realism_label == "loop delay 2 samples at u"
    stiffer = requirement_cases(req)[1].apply(BENCH[0]).realism
    assert stiffer == (*sizes, ("stiffness_scale", 0.9))


def test_the_ladder_of_requirement_levels():
    assert config_from_dict({"requirements": requirements_at_level(1.0)}).requirements == (
        config_from_dict({}).requirements
    )
    half = requirements_at_level(0.5)
    assert half["loop_gain"] == [1 / 1.5, 1.5] and half["loop_delay"] == [1]
    assert half["stiffness"] == [0.95, 1.05] and half["gain_error"] == 0.01
    assert requirements_at_level(1.5)["loop_delay"] == [3]
    none = config_from_dict({"requirements": requirements_at_level(0)}).requirements
    assert not none.active and not none.any
    with pytest.raises(ConfigError, match="level must be a finite number >= 0"):
        requirements_at_level(-1)
    with pytest.raises(ConfigError, match=r"\[requirements\] loop_delay must be an integer"):
        config_from_dict({"requirements": {"loop_delay": [1.5]}})


def test_a_case_holds_when_it_stays_within_its_ratios():
    class M:  # metrics of 3 gain sets on 2 runs
        iae = np.array([[1.0, 2.9], [1.0, 3.3], [0.1, 0.2]])
        rms_voltage = np.array([[1.0, 1.9], [1.0, 1.0], [0.1, 5.0]])
        diverged = np.array([[False, False], [False, False], [True, False]])

    v = violation(M, nominal_iae=np.ones(3), nominal_rms=np.ones(3))
    assert v[0] == 0.0  # 2.9 <= 3 x 1 and 1.9 <= 2 x 1
    assert v[1] == pytest.approx(3.3 / 3 - 1)
    assert v[2] >= 10.0  # a diverged run
    rms = violation(M, nominal_iae=np.full(3, 10.0), nominal_rms=np.full(3, 0.5))
    assert rms[0] == pytest.approx(1.9 / 1.0 - 1)


def test_the_constrained_score_equals_each_case_run_on_its_own():
    """The raced batch (every gain set, case after case, in two tiers) gives what the cases
    give run one gain set at a time; a gain set that breaks a case ranks after every one that
    holds."""
    config = config_from_dict({"margin": {"substeps": 2}, "judge": {"substeps": [4]}})
    space = GainSpace.default("pid")
    obj = RequirementObjective(space, BENCH, config, **KW)
    limits = [r.limit for r in obj.requirements]
    thetas = np.stack([space.encode(SLOW), space.encode(KNIFE_EDGE), space.encode()])
    got = obj(thetas, Budget(), "x")

    def broken(theta, model, n_iae, n_rms):  # the first case broken stops the race
        for cases, limit in zip(obj.cases, limits, strict=True):
            m = evaluate(space, theta[None], cases, model, metrics=METRICS, duration=SHORT)
            v = float(violation(m, n_iae, np.array([n_rms]), limit)[0])
            if v:
                return v
        return 0.0

    coarse, fine = Model(substeps=2, vmax=10.0), Model(substeps=4, vmax=10.0)
    for i, theta in enumerate(thetas):
        nominal = evaluate(space, theta[None], BENCH, coarse, metrics=METRICS, duration=SHORT)
        n_iae, n_div = worst_parts(nominal)
        if n_div[0]:  # no case runs for a gain set that diverges on the benchmark
            assert got[i] == pytest.approx(n_iae[0] + INFEASIBLE, rel=1e-9)
            continue
        first = broken(theta, coarse, n_iae, np.max(nominal.rms_voltage))
        if first:
            assert got[i] == pytest.approx(INFEASIBLE + first, rel=1e-9)
            continue
        judged = evaluate(
            space,
            theta[None],
            BENCH,
            Model(substeps=4, x64=True, vmax=10.0),
            metrics=METRICS,
            duration=SHORT,
        )
        j_iae = worst_parts(judged)[0]
        second = broken(theta, fine, j_iae, np.max(judged.rms_voltage))
        if second:
            assert got[i] == pytest.approx(INFEASIBLE + second, rel=1e-6)
        else:
            assert got[i] == pytest.approx(max(n_iae[0], j_iae[0]), rel=1e-6)
    assert got[0] < INFEASIBLE <= got[1]  # the slow set holds, the knife edge does not


def test_the_requirement_cases_share_one_program_with_the_values_of_their_own_buffers():
    """Every case's delay buffers are sized for the largest delays of the set: the cases
    compile once, and each run equals the same case with buffers of its own size."""
    config = config_from_dict({})
    space, model = GainSpace.default("pid"), Model(substeps=1)
    theta, kw = space.encode(SLOW)[None], {"metrics": METRICS, "duration": 1.5}
    reqs = requirement_cases(config.requirements)
    assert {r.buffers for r in reqs} == {(("max_delay", 1), ("max_loop_delay", 2))}
    shared = [evaluate(space, theta, tuple(r.apply(c) for c in BENCH), model, **kw) for r in reqs]
    before = compilations()
    own = [
        evaluate(space, theta, tuple(r._replace(buffers=()).apply(c) for c in BENCH), model, **kw)
        for r in reqs
    ]
    assert compilations() - before == 3  # the buffers of their own: 3 programs, not 1
    for a, b in zip(shared, own, strict=True):
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True) if x is not None)
    assert not np.array_equal(shared[0].iae, shared[1].iae)  # the cases differ


def test_gain_error_patterns_are_every_sign_of_every_free_gain():
    space = GainSpace.default("sm-adrc")
    offsets = gain_error_offsets(space, 0.01)
    assert offsets.shape == (2**space.dim, space.dim)
    assert len({tuple(np.sign(o)) for o in offsets}) == 2**space.dim
    np.testing.assert_allclose(np.exp(offsets), 1.0 + 0.01 * np.sign(offsets), rtol=1e-12)


def test_the_knife_edge_optimum_of_the_ideal_model_is_not_deployable():
    """Full-length runs in the judge's model (S = 50): the ideal-model PID optimum breaks a
    stated case; the slow set holds every case and its gain errors."""
    config = config_from_dict({"judge": {"substeps": [50]}})
    space = GainSpace.default("pid")
    bench = (Case("tracking", 0.1), Case("tracking", 1.0))
    kw = {"vmax": 10.0, "duration": 15.0, "mesh": None, "budget": Budget()}
    edge = deployability(space, space.encode(KNIFE_EDGE), bench, config, {"passed": True}, **kw)
    slow = deployability(space, space.encode(SLOW), bench, config, {"passed": True}, **kw)
    assert not edge["deployable"] and not all(c["holds"] for c in edge["cases"])
    assert slow["deployable"] and all(c["holds"] for c in slow["cases"])
    assert [g["diverged"] for g in slow["gain_errors"]] == [0, 0]
    assert [g["patterns"] for g in slow["gain_errors"]] == [8, 8]
    assert {c["requirement"] for c in slow["cases"]} >= {
        "loop gain x2 at u",
        "true link stiffness x0.9",
    }
    worst = max(c["iae_ratio"] for c in slow["cases"])
    assert 1.0 < worst <= 3.0 and slow["nominal_iae"] > 0


def test_the_pipeline_tunes_under_the_requirements_and_records_them():
    """One case of each kind of plant wrapper (the loop options, the computation delay, a
    stiffness error) and the gain errors: every stage runs under them."""
    config = tiny(
        targets=["pid"],
        requirements={
            "loop_gain": [2.0],
            "loop_delay": [2],
            "delay_samples": [1],
            "stiffness": [1.1],
            "gain_error": 0.01,
        },
    )
    r = tune(config, "pid", seed=0, log=quiet)
    req = r["requirements"]
    assert req is not None and req["deployable"] and r["judge"]["passed"]
    assert len(req["cases"]) == 4 and all(c["holds"] for c in req["cases"])
    assert r["budget"]["runs"]["requirements"] > 0
    assert r["runs"] == sum(r["budget"]["runs"].values())


def test_the_modal_link_as_an_optional_requirement():
    """``[requirements] modal = [beam mass, modes]``: the benchmark again on the modal link,
    raced last, scored as the other cases; off by default; bad values name the key."""
    assert not config_from_dict({}).requirements.modal
    config = config_from_dict(
        {
            "requirements": {**requirements_at_level(0), "modal": [0.05, 2]},
            "margin": {"substeps": 2},
            "judge": {"substeps": [4]},
        }
    )
    (r,) = requirement_cases(config.requirements)
    assert (r.item, r.value, r.modes) == ("modal", 0.05, 2) and "modal link" in r.label
    case = r.apply(BENCH[0])
    assert case.plant == "modal" and dict(case.plant_options) == {"beam_mass": 0.05, "modes": 2}
    space = GainSpace.default("pid")
    obj = RequirementObjective(space, BENCH, config, **KW)
    assert obj.coarse == BENCH  # the modal runs are no gradient runs (another plant)
    theta = space.encode(SLOW)[None]
    score = obj(theta, Budget(), "x")
    model = Model(substeps=2, vmax=10.0)
    nominal = evaluate(space, theta, BENCH, model, metrics=METRICS, duration=SHORT)
    modal = evaluate(space, theta, obj.cases[0], model, metrics=METRICS, duration=SHORT)
    v = violation(modal, worst_parts(nominal)[0], np.array([nominal.rms_voltage.max()]), r.limit)
    assert (score[0] >= INFEASIBLE) == (v[0] > 0)
    for bad in ([0.05], [0.05, 7], [-1.0, 2]):
        with pytest.raises(ConfigError, match=r"\[requirements\] modal must be"):
            config_from_dict({"requirements": {"modal": bad}})
