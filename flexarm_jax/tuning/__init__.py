"""Robust gain tuning: the gradient pipeline, its baselines, and the SPEC 10 judge.

Stages, each a module of functions over explicit state, with the configuration flowing one
way (`config.TuneConfig` -> `pipeline.run_method`):

* `targets`: what is tuned (each controller; ``<name>-bl`` for a switching law with eps
  tuned) and its log-gain box.
* `evaluate`: P gain sets x R runs as one sharded batch, with run accounting (`Budget`).
* `screen`: scrambled Sobol candidates on the exact law (global stage).
* `margin`: the robustness score (S = 10 and 50, jittered plant copies) every stage ranks by.
* `polish`: smoothed forward-mode gradients, log-sum-exp minimax steps, exact line search.
* `cmaes.parallel_cma`: the global search, CMA-ES searches side by side from the best
  distinct gain sets
  (`cmaes.cma_search`: the CMA-ES baseline).
* `pipeline._refine`: the final gradient polish (the `polish` steps, small) of its best.
* `judge`: float64, exact laws, worse of S = 50 and 100, 64-ratio grid (SPEC 10).
* `pipeline`: the methods (gradient, random, cma) at equal runs; `run`: `make tune`;
  `compare`: `make tune-compare`; `report`: markdown and figures; `provenance`: which code
  and libraries made a stored result (a result of other ones is not reused).
* references, not tuning methods: `optimum` (CMA-ES on the judge itself, `make tune-optimum`)
  and `grid` (exhaustive grids and knife-edge checks, `make tune-grid`).
"""

from .config import ConfigError, TuneConfig, config_from_dict, load_config
from .evaluate import Budget, Case, Model, benchmark_cases, evaluate, worst_score
from .judge import judge
from .pipeline import METHODS, run_method
from .targets import GainSpace, target_names

__all__ = [
    "METHODS",
    "Budget",
    "Case",
    "ConfigError",
    "GainSpace",
    "Model",
    "TuneConfig",
    "benchmark_cases",
    "config_from_dict",
    "evaluate",
    "judge",
    "load_config",
    "run_method",
    "target_names",
    "worst_score",
]
