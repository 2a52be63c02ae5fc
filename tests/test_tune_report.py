"""make tune's report (`tune_report`): the judged table, the requirement cases, the price of
robustness, from hand-made results."""

from flexarm_jax.tune_report import price_table, requirements_table, tune_table


def result(score, passed=True, deployable=True, broken=(), diverged_patterns=0):
    cases = [
        {
            "requirement": "loop gain x2 at u",
            "holds": "loop gain x2 at u" not in broken,
            "iae_ratio": 1.5,
            "rms_ratio": 1.2,
            "diverged": [],
        },
        {
            "requirement": "true link stiffness x0.9",
            "holds": "true link stiffness x0.9" not in broken,
            "iae_ratio": 3.4,
            "rms_ratio": 1.1,
            "diverged": ["tracking m=0.1 (S=50)"] if broken else [],
        },
    ]
    judge = {
        "passed": passed,
        "worst_iae": score,
        "score": score if passed else score + 100,
        "diverged": [],
        "grid_diverged": [],
        "worst_iae_per_substeps": {"50": score, "100": score},
        "grid_mass_ratios": [0.1, 1.0, 18.0],
    }
    return {
        "judge": judge,
        "runs": 1000,
        "wall_s": 12.0,
        "gains": {"kp": 2.0},
        "free": ["kp"],
        "requirements": {
            "deployable": deployable,
            "cases": cases,
            "gain_errors": [{"size": 0.01, "patterns": 8, "diverged": diverged_patterns}],
        },
    }


def test_the_report_shows_each_case_and_the_price_of_robustness():
    tuned = {"pid": result(0.56)}
    ideal = {
        "pid": result(
            0.041, deployable=False, broken=("true link stiffness x0.9",), diverged_patterns=5
        )
    }
    table = tune_table(tuned)
    assert "| PID | 0.56 | 0.56 | 0.56 | no divergence | 1000 | 12 | kp = 2 |" in table
    assert "S = 50 | S = 100 | grid (3 ratios)" in table
    req = requirements_table(tuned)
    assert "| PID | **yes** | x1.50 / x1.20 | x3.40 / x1.10 | 1 %: 0 / 8 |" in req
    broken = requirements_table(ideal)
    assert "diverges **breaks**" in broken and "| PID | no |" in broken
    price = price_table(tuned, ideal)
    row = next(line for line in price.splitlines() if line.startswith("| PID"))
    assert "0.041" in row and "0.56" in row and "13.7" in row
    assert "no (true link stiffness x0.9, 1 % gain errors)" in row
    assert price_table(tuned, {}) == ""
