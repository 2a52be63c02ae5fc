"""The reference studies' tests: optimize/studies on the import path, and tiny settings (a
2.5 s benchmark of two mass ratios and the varying-mass run, a judge at S = 4 and 8 with a
3-ratio grid) in which every stage runs in seconds."""

import os
import sys

import pytest
from helpers import TINY_TUNING, tiny_tuning

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
STUDIES = os.path.join(ROOT, "optimize", "studies")
sys.path.insert(0, STUDIES)

TINY = TINY_TUNING
# the same as a TOML file, for the scripts
TINY_TOML = """
[benchmark]
duration = 2.5
mass_ratios = [0.5, 4.0]
[screen]
candidates = 40
keep = 6
second_round = 0.5
substeps = 1
[margin]
copies = 1
substeps = 2
[polish]
starts = 2
steps = 2
copies = 2
[search]
runs = 60
starts = 2
popsize = 4
[refine]
steps = 1
[continuation]
eps = [1e-3, 1e-2]
[judge]
pool = 2
substeps = [4, 8]
grid_points = 3
[requirements]
loop_gain = []
loop_delay = []
delay_samples = []
stiffness = []
gain_error = 0.0
report = false
"""
# runs of one fully margin-scored gain set: the benchmark (3 runs) and one jittered copy at
# S = 2, and the benchmark at the judge's S = 4 and S = 8
PER_SET = 3 * (1 + 1) + 3 * 2


def quiet(message):
    pass


tiny = tiny_tuning


@pytest.fixture
def tiny_toml(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY_TOML)
    return path
