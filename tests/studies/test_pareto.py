"""The price-of-robustness page (optimize/studies/pareto.py) from hand-made results: what
binds a pick, which picks count at their level, the table's winners and the figure."""

import pareto
import pytest

from flexarm_jax.tuning.requirements import IAE_RATIO, RMS_RATIO


def case(name, iae_ratio, rms_ratio, diverged=False):
    return {
        "requirement": name,
        "iae_ratio": iae_ratio,
        "rms_ratio": rms_ratio,
        "diverged": diverged,
    }


def result(score, *, passed=True, deployable=True, cases=(), runs=1000, requirements=True):
    req = {"deployable": deployable, "cases": list(cases)} if requirements else None
    return {
        "judge": {"passed": passed, "score": score},
        "requirements": req,
        "seed": 0,
        "runs": runs,
    }


def test_the_binding_case_is_the_one_nearest_its_limit():
    # loads: 2.7 / 3 = 0.9 (IAE) against 1.9 / 2 = 0.95 (RMS): the RMS-bound case binds
    cases = [
        case("stiffness x0.9", 0.9 * IAE_RATIO, 1.0),
        case("loop gain x2", 1.0, 0.95 * RMS_RATIO),
    ]
    assert pareto.binding(result(1.0, cases=cases)) == "loop gain x2 (IAE x1.00, RMS x1.90)"
    cases.append(case("delay 1", 1.1, 1.1, diverged=True))  # a divergence outweighs any ratio
    assert pareto.binding(result(1.0, cases=cases)).startswith("delay 1 ")
    assert pareto.binding(result(1.0, cases=[])) == "-"
    assert pareto.binding(result(1.0, requirements=False)) == "no deployable pick"


def test_a_pick_counts_if_it_passed_and_above_level_zero_if_it_is_deployable():
    ideal = result(0.04, requirements=False)
    assert pareto.deployable(ideal, 0) and not pareto.deployable(ideal, 0.5)
    assert not pareto.deployable(result(0.3, deployable=False), 0.5)
    assert not pareto.deployable(result(0.3, passed=False), 0)
    assert pareto.score_cell(result(0.2869, deployable=False), 0.5) == "0.2869 (not deployable)"
    assert pareto.score_cell(result(0.2869, passed=False), 0.5) == "FAIL"
    assert pareto.score_cell(result(0.2869), 0.5) == "0.2869"


def test_the_page_names_the_lowest_deployable_pick_of_each_level(tmp_path):
    binds = [case("stiffness x1.1", 2.5, 1.2)]
    results = {
        0.0: {"pid": result(0.0428, requirements=False), "pid-dob": result(0.0430, runs=3000)},
        # PID is lower but not deployable: PID+DOB wins the level
        0.5: {
            "pid": result(0.2869, deployable=False, cases=binds),
            "pid-dob": result(0.2841, cases=binds),
        },
        1.0: {"pid": result(0.5792, cases=binds), "sm-adrc-bl": result(1.481, passed=False)},
    }
    md = tmp_path / "docs" / "pareto.md"
    files = pareto.write_page(results, str(md), "python optimize/studies/pareto.py")
    assert files == [str(md), str(tmp_path / "docs" / "figures" / "pareto.png")]
    assert (tmp_path / "docs" / "figures" / "pareto.png").stat().st_size > 0
    text = md.read_text()
    assert "| level | PID | PID+DOB | SM-ADRC (boundary layer) | lowest |" in text
    assert "| 0 | 0.0428 | 0.043 | - | PID |" in text
    assert "| 0.5 | 0.2869 (not deployable) | 0.2841 | - | PID+DOB |" in text
    assert "| 1 | 0.5792 | - | FAIL | PID |" in text
    assert "- **Level 0** (the ideal model): PID (0.0428 rad s)." in text
    assert "- **Level 0.5**: PID+DOB (0.2841 rad s), bound by stiffness x1.1 (IAE x2.50" in text
    assert "runs per target and level: 0: 2000, 0.5: 1000, 1: 1000" in text


@pytest.mark.parametrize("levels", ["", "0,-1", "0,nan"])
def test_bad_levels_are_refused_before_any_tuning(levels, capsys):
    assert pareto.main(["--levels", levels]) == 2
    assert "--levels" in capsys.readouterr().err
