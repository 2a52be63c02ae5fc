"""Static simulation settings (`SimConfig`) and the two presets.

`SimConfig` is static configuration (mode switches and sizes): changing it recompiles. The
physical parameters (`PlantParams`, a pytree of floats that can be traced, vmapped and
differentiated) are defined in `plant.py` and re-exported here with the paper plant.
"""

from __future__ import annotations

import dataclasses
import math

from .errors import ValidationError
from .plant import PAPER_PLANT, PlantParams, nominal_omega0

__all__ = [
    "FRICTION_MODES",
    "INNER_LOOPS",
    "PAPER_CONFIG",
    "PAPER_PLANT",
    "REALISTIC_CONFIG",
    "SIGNAL_MODES",
    "PlantParams",
    "SimConfig",
    "nominal_omega0",
]

FRICTION_MODES = ("exact", "smooth", "off")
INNER_LOOPS = ("pd", "ideal")
SIGNAL_MODES = ("recurrence", "exact")
DIVERGENCE_CHECKS = ("auto", "outputs", "state")


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static settings of one simulation (hashable; part of the jit cache key).

    Attributes:
      ts: control sample time Ts, s.
      substeps: plant substeps S per control period (h = Ts / S).
      friction: Coulomb friction model: "exact" (stick/slip), "smooth" (tanh), "off".
      vmax: motor voltage limit in V, or None for no limit (paper preset).
      inner_loop: "pd" (docs/model.md#inner-loop) or "ideal" (gearbox angle follows u exactly;
        motor not simulated).
      divergence_threshold: |e| in rad above which a run is flagged diverged.
      error_bound: B in rad of the bounded error B tanh(|e|/B) used by `iae_bounded`.
      signals: how the tip mass and disturbance are sampled at the substeps of a period:
        "recurrence" (default; cheap recurrences between the period's edges, equal to the
        exact values to rounding when mass-profile knots lie on the sample grid) or "exact"
        (each signal evaluated at every substep time; ~10x slower at 50 substeps).
      checkpoint: reverse-mode gradients store the loop state once per 100 control periods
        and recompute those periods in the backward pass (`jax.checkpoint` on chunks of the
        scan) instead of storing every period's intermediate values: stored state grows as
        n_steps / 100 plus one chunk, and it is faster on CPU (the recomputed chunk's
        intermediates stay in cache). `simulate_batch` then also gives each run its own copy
        of shared gains (their cotangents are summed over the batch once, after the loop;
        docs/performance.md, O11). No effect on the values (to rounding).
      forward_only: do not freeze the state at its last good value after a divergence (the
        metrics are gated by the divergence flag and come out the same; the state of a
        diverged run may then overflow, so gradients through such a run can be NaN). Faster;
        for sweeps, never for gradients. Traces always freeze.
      substep_unroll: substeps per iteration of the substep loop (`lax.scan`'s ``unroll``);
        the same arithmetic, so the values agree to rounding (XLA fuses differently). 5 is
        the faster for the traced model of `simulate_batch` and the tuner's batches; the
        sweep engine, whose plant and scenario are compiled in, runs 1, which is faster there
        (docs/performance.md, O13).
      divergence_check: what a sample's divergence test reads besides |e| > threshold:
        "outputs" (e, u, V and kappa non-finite, or the total variation of u overflowing:
        docs/model.md#metrics; u, V and kappa keep every metric finite), "state" (also every
        leaf of the loop state) or "auto" (default: "outputs" for ``forward_only`` runs, whose
        state after a divergence is unused, "state" for traces and gradients, whose frozen
        state must be finite). The same runs diverge in the
        benchmark; XLA may fuse the two differently, so metrics can differ at rounding
        (docs/performance.md, O15). The tuner's score batches use "state".
    """

    ts: float = 1e-3
    substeps: int = 1
    friction: str = "exact"
    vmax: float | None = None
    inner_loop: str = "pd"
    divergence_threshold: float = 10.0
    error_bound: float = 10.0
    signals: str = "recurrence"
    checkpoint: bool = False
    forward_only: bool = False
    substep_unroll: int = 5
    divergence_check: str = "auto"

    def __post_init__(self):
        _check_positive("ts", self.ts, "a sample time in s, > 0")
        if (
            not isinstance(self.substeps, int)
            or isinstance(self.substeps, bool)
            or self.substeps < 1
        ):
            raise ValidationError(f"substeps must be an integer >= 1, got {self.substeps!r}")
        unroll = self.substep_unroll
        if not isinstance(unroll, int) or isinstance(unroll, bool) or unroll < 1:
            raise ValidationError(f"substep_unroll must be an integer >= 1, got {unroll!r}")
        if self.friction not in FRICTION_MODES:
            raise ValidationError(
                f"friction must be one of {', '.join(FRICTION_MODES)}; got {self.friction!r}"
            )
        if self.inner_loop not in INNER_LOOPS:
            raise ValidationError(
                f"inner_loop must be one of {', '.join(INNER_LOOPS)}; got {self.inner_loop!r}"
            )
        if self.signals not in SIGNAL_MODES:
            raise ValidationError(
                f"signals must be one of {', '.join(SIGNAL_MODES)}; got {self.signals!r}"
            )
        if self.divergence_check not in DIVERGENCE_CHECKS:
            raise ValidationError(
                f"divergence_check must be one of {', '.join(DIVERGENCE_CHECKS)}; "
                f"got {self.divergence_check!r}"
            )
        if self.vmax is not None:
            _check_positive("vmax", self.vmax, "a voltage limit in V, > 0, or None")
        _check_positive("divergence_threshold", self.divergence_threshold, "an error in rad, > 0")
        _check_positive("error_bound", self.error_bound, "an error in rad, > 0")


def _check_positive(name, value, what):
    try:
        ok = math.isfinite(float(value)) and float(value) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValidationError(f"{name} must be finite and > 0 ({what}); got {value!r}")


PAPER_CONFIG = SimConfig()
REALISTIC_CONFIG = SimConfig(vmax=10.0)
