"""Shared settings of the tuner's tests: a tiny configuration in which every stage runs."""

import pytest

from flexarm_jax.tuning import Case, config_from_dict, tune
from flexarm_jax.tuning.config import NO_REQUIREMENTS

SHORT = 2.5  # s: covers the start of the move (1 s) and the first mass change (2 s)
CASES = (Case("tracking", 0.5), Case("tracking", 4.0), Case("varying-mass"))

TINY = {
    "benchmark": {"duration": SHORT, "mass_ratios": [0.5, 4.0]},
    "screen": {"candidates": 40, "keep": 6, "second_round": 0.5, "substeps": 1},
    "margin": {"copies": 1, "substeps": 2},
    "polish": {"starts": 2, "steps": 2, "copies": 2},
    "search": {"runs": 60, "starts": 2, "popsize": 4},
    "refine": {"steps": 1},
    "continuation": {"eps": [1e-3, 1e-2]},
    "judge": {"pool": 2, "substeps": [4, 8], "grid_points": 3},
    "requirements": NO_REQUIREMENTS,  # the ideal-model pipeline (test_requirements: with them)
}
# runs of one fully margin-scored gain set: the benchmark (3 runs) and one jittered copy at
# S = 2, and the benchmark at the judge's S = 4 and S = 8
PER_SET = 3 * (1 + 1) + 3 * 2


def quiet(message):
    pass


def tiny(**over):
    """The tiny configuration with some sections or keys replaced."""
    data = dict(TINY)
    for key, value in over.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    return config_from_dict(data)


@pytest.fixture(scope="session")
def continued():
    """sm-adrc's tiny pipeline, and sm-adrc-bl continuing it (given its result)."""
    config = tiny(targets=["sm-adrc", "sm-adrc-bl"])
    exact = tune(config, "sm-adrc", seed=0, log=quiet)
    bl = tune(config, "sm-adrc-bl", seed=0, log=quiet, exact=exact)
    return config, exact, bl
