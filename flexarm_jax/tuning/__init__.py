"""Robust gain tuning by gradient (with a CMA-ES baseline) and exact re-verification.

* `config`: settings, TOML loading and validation (`load_config`, `TuneConfig`).
* `problem`: the benchmark as one vmapped batch, log-gain space, robust objective.
* `gradient`: multi-start Adam through the smoothed closed loop (`init_search`, `run_search`).
* `baseline`: CMA-ES on the exact objective with the same number of runs.
* `verify`: float64 exact re-simulation on the benchmark and a fine mass grid.
* `run`: the whole job with checkpoints (`run_tuning`); `report`: report.md and figures.
"""

from .config import ConfigError, TuneConfig, config_from_dict, load_config
from .gradient import SearchState, eps_schedule, init_search, run_search
from .problem import (
    GainSpace,
    Problem,
    ScenarioEntry,
    ScenarioSet,
    SurrogateSignSMADRC,
    aggregate,
    benchmark_entries,
    make_scenario_set,
    sample_losses,
)
from .run import TuningInterrupted, build_problem, run_tuning
from .verify import VerifySettings, verify_gain_sets, verify_gains

__all__ = [
    "ConfigError",
    "GainSpace",
    "Problem",
    "ScenarioEntry",
    "ScenarioSet",
    "SearchState",
    "SurrogateSignSMADRC",
    "TuneConfig",
    "TuningInterrupted",
    "VerifySettings",
    "aggregate",
    "benchmark_entries",
    "build_problem",
    "config_from_dict",
    "eps_schedule",
    "init_search",
    "load_config",
    "make_scenario_set",
    "run_search",
    "run_tuning",
    "sample_losses",
    "verify_gain_sets",
    "verify_gains",
]
