"""flexarm-jax: differentiable JAX simulator of a single-link flexible arm in closed loop."""

from .batch import simulate_batch
from .controllers import (
    ADRC,
    CONTROLLERS,
    PID,
    PIDDOB,
    SMADRC,
    ADRCGains,
    PIDDOBGains,
    PIDGains,
    SMADRCGains,
    make_controller,
)
from .modal import ModalLink
from .params import (
    PAPER_CONFIG,
    PAPER_PLANT,
    REALISTIC_CONFIG,
    PlantParams,
    SimConfig,
    nominal_omega0,
)
from .scenarios import (
    SCENARIOS,
    FunctionReference,
    FunctionSignal,
    LogLinearMassProfile,
    QuinticReference,
    SampledReference,
    SampledSignal,
    Scenario,
    make_scenario,
)
from .simulate import (
    METRIC_NAMES,
    Metrics,
    SimResult,
    Trace,
    metrics_to_dict,
    simulate,
)

__version__ = "0.2.0"

__all__ = [
    "ADRC",
    "CONTROLLERS",
    "METRIC_NAMES",
    "PAPER_CONFIG",
    "PAPER_PLANT",
    "PID",
    "PIDDOB",
    "REALISTIC_CONFIG",
    "SCENARIOS",
    "SMADRC",
    "ADRCGains",
    "FunctionReference",
    "FunctionSignal",
    "LogLinearMassProfile",
    "Metrics",
    "ModalLink",
    "PIDDOBGains",
    "PIDGains",
    "PlantParams",
    "QuinticReference",
    "SMADRCGains",
    "SampledReference",
    "SampledSignal",
    "Scenario",
    "SimConfig",
    "SimResult",
    "Trace",
    "make_controller",
    "make_scenario",
    "metrics_to_dict",
    "nominal_omega0",
    "simulate",
    "simulate_batch",
]
