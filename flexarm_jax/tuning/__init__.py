"""Robust gain tuning: the gradient pipeline and the judge (docs/tuning.md).

Modules, in the order a run uses them:

* `config`: the settings (defaults in ``default.toml``), validated.
* `targets`: what is tuned (each controller; ``<name>-bl`` for a switching law with eps
  tuned), its log-gain box and the tuning registry.
* `evaluate`: P gain sets x R runs as one sharded batch, with run accounting (`Budget`).
* `screen`: scrambled Sobol candidates on the exact law.
* `margin`: the robustness score every later stage ranks by.
* `polish`: smoothed forward-mode gradients, minimax steps, line search on the exact score.
* `search`: CMA-ES searches side by side from the best distinct gain sets.
* `judge`: float64, exact laws, the worse of S = 50 and 100, the mass-ratio grid.
* `pipeline`: the stages as functions of (run, state, random stream), driven by one loop
  that checkpoints (`tune`); `run`: `make tune` over every target; `report`: markdown and
  figures; `provenance`: which code and libraries made a stored result.
"""

from .config import ConfigError, TuneConfig, config_from_dict, load_config
from .evaluate import Budget, Case, Model, benchmark_cases, evaluate, worst_score
from .judge import judge
from .pipeline import PIPELINE, Run, TuneState, finish, run_stages, stream, tune
from .targets import GainSpace, target_names

__all__ = [
    "PIPELINE",
    "Budget",
    "Case",
    "ConfigError",
    "GainSpace",
    "Model",
    "Run",
    "TuneConfig",
    "TuneState",
    "benchmark_cases",
    "config_from_dict",
    "evaluate",
    "finish",
    "judge",
    "load_config",
    "run_stages",
    "stream",
    "target_names",
    "tune",
    "worst_score",
]
