"""The tuning problem: a scenario set as one vmapped batch, log-gain space, robust objective.

* `ScenarioSet` stacks every (scenario, mass ratio) pair of a benchmark along one axis, so the
  whole set runs as one `vmap` (the SPEC 7 scenarios are brought to a common pytree structure:
  pulse + sine disturbance with a zero amplitude where unused, log-linear mass profile with a
  constant profile for fixed masses; the signals are numerically identical).
* `GainSpace` maps a vector theta of log-gains (the free gains only) to the controller's gains;
  frozen gains keep their initial values; `project` clips theta to the box.
* `Objective` turns per-run metrics into one loss per gain set: per-run loss
  ``iae_bounded + w_rms rms_voltage + w_sat time_saturated + w_tv tv_u`` (rad s), aggregated by
  mean, max, soft-max ``T log(mean(exp(l / T)))`` or CVaR (mean of the worst ``alpha`` fraction).
  ``iae_bounded`` is finite for diverged runs (B counted for every sample after the
  divergence), so the loss and its gradient stay finite for unstable gains.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..controllers import SMADRC, SMADRCGains, _eso_update, make_controller
from ..params import PAPER_PLANT, PlantParams, SimConfig
from ..scenarios import (
    VARYING_MASS_TIMES,
    ConstantSignal,
    LogLinearMassProfile,
    PulseDisturbance,
    Scenario,
    SineDisturbance,
    SumSignal,
    make_scenario,
)
from ..simulate import Metrics, _simulate
from .config import AGGREGATIONS, GainConfig, ObjectiveConfig


# --------------------------------------------------------------------------- scenario set
class ScenarioEntry(NamedTuple):
    """One run of a benchmark: SPEC 7 scenario name and tip-mass ratio (x m0)."""

    scenario: str
    mass_ratio: float

    @property
    def label(self) -> str:
        if self.scenario == "tracking":
            return f"tracking m={self.mass_ratio:g}"
        if self.mass_ratio == 1.0:
            return self.scenario
        return f"{self.scenario} m={self.mass_ratio:g}"


class ScenarioSet(NamedTuple):
    """B runs as one batch: a Scenario pytree whose leaves have a leading axis B, and ratios."""

    scenario: Scenario
    mass_ratios: jax.Array

    @property
    def size(self) -> int:
        return int(self.mass_ratios.shape[0])


def benchmark_entries(mass_ratios=(0.1, 0.3, 1.0, 4.0, 18.0), varying_mass=True, sine=False):
    """SPEC 10: `tracking` at each ratio, then `varying-mass` (and optionally `sine`)."""
    entries = [ScenarioEntry("tracking", float(m)) for m in mass_ratios]
    if varying_mass:
        entries.append(ScenarioEntry("varying-mass", 1.0))
    if sine:
        entries.append(ScenarioEntry("sine", 1.0))
    return tuple(entries)


def uniform_scenario(name: str, duration: float) -> Scenario:
    """`make_scenario(name)` rewritten with the common pytree structure (same signals)."""
    base = make_scenario(name, duration=duration)
    dist = base.disturbance
    if isinstance(dist, PulseDisturbance):
        dist = SumSignal(dist, SineDisturbance(amplitude=0.0))
    elif isinstance(dist, SineDisturbance):
        dist = SumSignal(PulseDisturbance(amplitude=0.0), dist)
    else:  # pragma: no cover - guards future scenarios
        raise ValueError(f"scenario {name!r}: disturbance {type(dist).__name__} not supported")
    mass = base.mass_profile
    times = np.asarray(VARYING_MASS_TIMES, dtype=float)
    if isinstance(mass, ConstantSignal):
        mass = LogLinearMassProfile(times, np.full(times.shape, math.log(float(mass.value))))
    elif isinstance(mass, LogLinearMassProfile):
        if np.shape(mass.times) != times.shape:  # pragma: no cover
            raise ValueError(f"scenario {name!r}: mass profile needs {times.size} knots")
        mass = LogLinearMassProfile(np.asarray(mass.times), np.asarray(mass.log_ratios))
    else:  # pragma: no cover
        raise ValueError(f"scenario {name!r}: mass profile {type(mass).__name__} not supported")
    ref = jax.tree.map(np.asarray, base.reference)
    dist = jax.tree.map(np.asarray, dist)
    return Scenario(ref, dist, mass, duration=duration, name="benchmark")


def make_scenario_set(entries, duration: float = 15.0) -> ScenarioSet:
    """Stack the entries' scenarios into one batch (arrays in the current default precision)."""
    if not entries:
        raise ValueError("a scenario set needs at least one entry")
    scenarios = [uniform_scenario(e.scenario, duration) for e in entries]
    stacked = jax.tree.map(
        lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs])), *scenarios
    )
    ratios = jnp.asarray(np.array([e.mass_ratio for e in entries], dtype=float))
    return ScenarioSet(stacked, ratios)


# ------------------------------------------------------------------------------ gain space
@dataclasses.dataclass(frozen=True)
class GainSpace:
    """Log-gain parameterisation of one controller's gains.

    theta[i] = log(gain of ``free[i]``), boxed to [log lower[i], log upper[i]]; the other gains
    are frozen at ``initial``.
    """

    controller: str
    names: tuple
    free: tuple
    initial: tuple
    lower: tuple
    upper: tuple

    @classmethod
    def from_config(cls, controller: str, gains: GainConfig) -> GainSpace:
        names = make_controller(controller).gain_names
        return cls(
            controller=controller,
            names=tuple(names),
            free=tuple(gains.free),
            initial=tuple(float(gains.initial[n]) for n in names),
            lower=tuple(float(gains.bounds[n][0]) for n in gains.free),
            upper=tuple(float(gains.bounds[n][1]) for n in gains.free),
        )

    @property
    def dim(self) -> int:
        return len(self.free)

    @property
    def log_lower(self) -> np.ndarray:
        return np.log(np.asarray(self.lower))

    @property
    def log_upper(self) -> np.ndarray:
        return np.log(np.asarray(self.upper))

    def encode(self, gains: dict | None = None) -> np.ndarray:
        """theta (float64 NumPy) of a gains mapping (default: the initial gains), clipped."""
        values = dict(zip(self.names, self.initial, strict=True))
        values.update(gains or {})
        theta = np.log(np.array([float(values[n]) for n in self.free]))
        return self.project_np(theta)

    def project_np(self, theta):
        return np.clip(theta, self.log_lower, self.log_upper)

    def project(self, theta):
        """Clip theta (..., dim) to the box (traceable)."""
        return jnp.clip(theta, jnp.asarray(self.log_lower), jnp.asarray(self.log_upper))

    def full_vector(self, theta):
        """All gains in `names` order, shape (..., len(names)), from theta (..., dim)."""
        theta = jnp.asarray(theta)
        batch = theta.shape[:-1]
        cols = []
        for i, n in enumerate(self.names):
            if n in self.free:
                cols.append(jnp.exp(theta[..., self.free.index(n)]))
            else:
                cols.append(jnp.full(batch, self.initial[i], dtype=theta.dtype))
        return jnp.stack(cols, axis=-1)

    def gains_dict(self, theta) -> dict:
        """Plain-Python gains of one theta vector."""
        values = dict(zip(self.names, self.initial, strict=True))
        for i, n in enumerate(self.free):
            values[n] = float(np.exp(float(np.asarray(theta)[i])))
        return values


# ------------------------------------------------------------------------------- objective
def sample_losses(metrics: Metrics, objective: ObjectiveConfig):
    """Per-run loss in rad s: bounded IAE plus the weighted penalties (same shape as metrics)."""
    loss = metrics.iae_bounded
    if objective.rms_voltage:
        loss = loss + objective.rms_voltage * metrics.rms_voltage
    if objective.time_saturated:
        loss = loss + objective.time_saturated * metrics.time_saturated
    if objective.tv_u:
        loss = loss + objective.tv_u * metrics.tv_u
    return loss


def aggregate(losses, objective: ObjectiveConfig):
    """Aggregate the last axis (the runs of one gain set) into one loss."""
    how = objective.aggregation
    n = losses.shape[-1]
    if how == "mean":
        return jnp.mean(losses, axis=-1)
    if how == "max":
        return jnp.max(losses, axis=-1)
    if how == "softmax":
        t = objective.temperature
        return t * (jax.nn.logsumexp(losses / t, axis=-1) - math.log(n))
    if how == "cvar":
        k = max(1, math.ceil(objective.cvar_alpha * n - 1e-9))
        return jnp.mean(jnp.sort(losses, axis=-1)[..., n - k :], axis=-1)
    raise ValueError(f"aggregation must be one of {', '.join(AGGREGATIONS)}; got {how!r}")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SurrogateSignSMADRC:
    """SM-ADRC whose simulation uses the exact sign, differentiated as if it were tanh(s/eps).

    Forward: u of the exact law (``u_exact + (u_tanh - stop_gradient(u_tanh))`` adds an exact
    zero; XLA may still round the compiled program differently, ~1e-16 relative).
    Derivatives: those of the tanh law along the exact trajectory (a straight-through /
    surrogate gradient). ``eps`` (rad/s) is traced.
    """

    eps: Any = 0.01
    gain_law: str = dataclasses.field(default="eq24", metadata={"static": True})
    surface: str = dataclasses.field(default="eta_e1_plus_e2", metadata={"static": True})
    name = "sm-adrc"
    gains_type = SMADRCGains

    def _law(self, sign):
        return SMADRC(eps=self.eps, sign=sign, gain_law=self.gain_law, surface=self.surface)

    def init(self, gains):
        return self._law("exact").init(gains)

    def step(self, gains, state, y, reference, ts):
        u_exact, _, info = self._law("exact").step(gains, state, y, reference, ts)
        u_tanh, _, _ = self._law("smooth").step(gains, state, y, reference, ts)
        u = jax.lax.stop_gradient(u_exact) + (u_tanh - jax.lax.stop_gradient(u_tanh))
        return u, _eso_update(gains, state, y, u, ts), info


def search_model(
    controller: str, eps, friction: str, vmax: float, substeps: int = 1, sign: str = "smooth"
):
    """(controller, SimConfig) of the search model.

    SM-ADRC's sign is tanh(s/eps) (``sign="smooth"``) or the exact sign with the tanh
    derivative (``sign="surrogate"``); ``friction`` is the Coulomb model used while searching.
    """
    ctrl = make_controller(controller)
    if controller == "sm-adrc":
        if sign == "surrogate":
            ctrl = SurrogateSignSMADRC(eps=eps, gain_law=ctrl.gain_law, surface=ctrl.surface)
        else:
            ctrl = dataclasses.replace(ctrl, sign="smooth", eps=eps)
    return ctrl, SimConfig(friction=friction, vmax=vmax, substeps=substeps)


def exact_model(controller: str, vmax: float, substeps: int = 1):
    """(controller, SimConfig) of the scored model: exact sign, exact stick/slip friction."""
    return make_controller(controller), SimConfig(friction="exact", vmax=vmax, substeps=substeps)


def batch_metrics(
    controller, gain_vectors, scenarios: ScenarioSet, plant: PlantParams, config
) -> Metrics:
    """Metrics of every (gain set, run) pair, shape (P, B), as one flat vmapped batch.

    ``gain_vectors`` has shape (P, n_gains) in the controller's gain order.
    """
    n_sets = gain_vectors.shape[0]
    n_runs = scenarios.size
    gains = jnp.repeat(gain_vectors, n_runs, axis=0)
    scen = jax.tree.map(lambda x: jnp.tile(x, (n_sets,) + (1,) * (x.ndim - 1)), scenarios.scenario)
    ratios = jnp.tile(scenarios.mass_ratios, n_sets)
    gtype = controller.gains_type

    def one(g, s, m):
        return _simulate(controller, gtype(*g), s, m, plant, config, False).metrics

    metrics = jax.vmap(one)(gains, scen, ratios)
    return jax.tree.map(lambda x: x.reshape((n_sets, n_runs, *x.shape[1:])), metrics)


def over_devices(fn, mesh, n_batched: int):
    """Jit ``fn`` and, with a device mesh, split its first ``n_batched`` arguments (and all
    outputs) along their leading axis over the devices (`jax.shard_map`; the remaining
    arguments are replicated). Falls back to one device when the leading size does not divide.
    Every gain set is independent, so no device waits for another.
    """
    plain = jax.jit(fn)
    if mesh is None or mesh.size < 2:
        return plain
    from jax.sharding import PartitionSpec

    axis = mesh.axis_names[0]

    def specs(n_args):
        return tuple(
            PartitionSpec(axis) if i < n_batched else PartitionSpec() for i in range(n_args)
        )

    cache = {}

    def call(*args):
        if args[0].shape[0] % mesh.size:
            return plain(*args)
        if len(args) not in cache:
            cache[len(args)] = jax.jit(
                jax.shard_map(
                    fn,
                    mesh=mesh,
                    in_specs=specs(len(args)),
                    out_specs=PartitionSpec(axis),
                    check_vma=False,
                )
            )
        return cache[len(args)](*args)

    return call


@dataclasses.dataclass(frozen=True)
class Problem:
    """Everything that defines the objective of one controller (static; hashable)."""

    controller: str
    space: GainSpace
    entries: tuple
    duration: float
    vmax: float
    objective: ObjectiveConfig
    friction: str = "smooth"
    sign: str = "smooth"
    substeps: int = 10
    plant: PlantParams = PAPER_PLANT

    @property
    def search_is_exact(self) -> bool:
        """True when the search model simulates the exact model (only its gradient differs)."""
        exact_sign = self.controller != "sm-adrc" or self.sign == "surrogate"
        return exact_sign and self.friction == "exact"

    def scenario_set(self) -> ScenarioSet:
        return make_scenario_set(self.entries, self.duration)

    @property
    def runs_per_set(self) -> int:
        return len(self.entries)

    def _config(self, config: SimConfig) -> SimConfig:
        return dataclasses.replace(config, error_bound=self.objective.error_bound)

    def smooth_losses(self, theta, eps, scenarios: ScenarioSet):
        """(loss per gain set (P,), metrics (P, B)) of the smoothed model at tanh width eps."""
        ctrl, cfg = search_model(
            self.controller, eps, self.friction, self.vmax, self.substeps, sign=self.sign
        )
        m = batch_metrics(
            ctrl, self.space.full_vector(theta), scenarios, self.plant, self._config(cfg)
        )
        return aggregate(sample_losses(m, self.objective), self.objective), m

    def exact_losses(self, theta, scenarios: ScenarioSet):
        """(loss per gain set (P,), metrics (P, B)) of the exact model."""
        ctrl, cfg = exact_model(self.controller, self.vmax, self.substeps)
        m = batch_metrics(
            ctrl, self.space.full_vector(theta), scenarios, self.plant, self._config(cfg)
        )
        return aggregate(sample_losses(m, self.objective), self.objective), m


@functools.lru_cache(maxsize=64)
def exact_fn(problem: Problem, mesh=None):
    """Jitted theta (P, dim), scenarios -> exact objective (P,) (one compile per shape)."""

    def exact(theta, scenarios):
        return problem.exact_losses(theta, scenarios)[0]

    return over_devices(exact, mesh, 1)


def objective_fn(problem: Problem, scenarios: ScenarioSet, exact: bool = False):
    """theta (dim,) [, eps] -> scalar objective; convenience for gradient checks."""
    if exact:
        return lambda theta: problem.exact_losses(theta[None], scenarios)[0][0]
    return lambda theta, eps: problem.smooth_losses(theta[None], eps, scenarios)[0][0]


POOL_SPACING = 0.01  # log-gain distance (max over gains) below which two gain sets are "the same"


def update_pool(pool: list, thetas, values, size: int, tag=None, spacing: float = POOL_SPACING):
    """The ``size`` best (value, theta, tag) entries of ``pool`` plus the new ones, kept apart.

    Two entries closer than ``spacing`` in every log-gain (about 1 %) count as one (the better
    is kept), so the pool holds distinct candidates. ``tag`` records where the new ones come
    from (a step or generation). Non-finite values are ignored. Entries are plain Python
    (float, tuple of floats, tag): they pickle and compare exactly.
    """
    entries = [(float(v), tuple(t), g) for v, t, g in pool]
    for theta, value in zip(
        np.asarray(thetas, dtype=float), np.asarray(values, dtype=float), strict=True
    ):
        if math.isfinite(value):
            entries.append((float(value), tuple(float(x) for x in theta), tag))
    entries.sort(key=lambda e: e[0])
    kept: list = []
    for entry in entries:
        t = np.asarray(entry[1])
        if all(np.max(np.abs(t - np.asarray(k[1]))) >= spacing for k in kept):
            kept.append(entry)
            if len(kept) == size:
                break
    return kept
