"""Shared settings of the tuner's tests: a tiny configuration in which every stage runs."""

import pytest
from helpers import TINY_TUNING, tiny_tuning

from flexarm_jax.tuning import Case, tune

SHORT = 2.5  # s: covers the start of the move (1 s) and the first mass change (2 s)
CASES = (Case("tracking", 0.5), Case("tracking", 4.0), Case("varying-mass"))

TINY = TINY_TUNING
# runs of one fully margin-scored gain set: the benchmark (3 runs) and one jittered copy at
# S = 2, and the benchmark at the judge's S = 4 and S = 8
PER_SET = 3 * (1 + 1) + 3 * 2


def quiet(message):
    pass


tiny = tiny_tuning


@pytest.fixture(scope="session")
def continued():
    """sm-adrc's tiny pipeline, and sm-adrc-bl continuing it (given its result)."""
    config = tiny(targets=["sm-adrc", "sm-adrc-bl"])
    exact = tune(config, "sm-adrc", seed=0, log=quiet)
    bl = tune(config, "sm-adrc-bl", seed=0, log=quiet, source=exact)
    return config, exact, bl
