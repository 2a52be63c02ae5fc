"""Batch-wide evaluation of gain sets on a set of runs, with run accounting.

Every stage of the tuner (screen, margin, polish, judge) and every baseline scores gain sets
through `evaluate`: P gain sets x R runs become one flat batch (in chunks), sharded over the
devices, jitted once per (target, model, chunk size). A run is one closed-loop simulation of
the whole horizon; `Budget` counts them per stage, so that methods compare at equal runs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from ..batch import batched_runs
from ..params import PAPER_PLANT, PlantParams, SimConfig
from ..plant import make_plant
from ..scenarios import stack_scenarios
from ..sharding import BATCH_AXIS, mesh_size, round_up
from ..simulate import Metrics
from .targets import GainSpace, build_controller

# Added to the worst IAE of a gain set with a diverged run: it ranks after every passing set.
DIVERGED_PENALTY = 100.0


class Case(NamedTuple):
    """One run: a scenario at a tip-mass ratio, on a plant whose stiffness c, motor inertia J
    and Coulomb friction are scaled (1 = nominal; the inner loop sees the same plant), with
    optional realism: ``realism`` is a sorted tuple of (option, value) pairs of
    `realism.realistic_plant` (sensors, delay, mismatch of the true plant, noise seed and
    stream; docs/benchmark.md#realism-options); empty = ideal sensors, no delay, the plant the
    controllers know. ``plant`` names a registered plant (`plant.PLANTS`) at its default
    parameters; a scale of a parameter the plant does not have is ignored. ``gain_offset``:
    added to the free log-gains of every gain set run on this case (a gain error; empty =
    none)."""

    scenario: str
    mass_ratio: float = 1.0
    stiffness: float = 1.0
    inertia: float = 1.0
    friction: float = 1.0
    realism: tuple = ()
    realism_label: str = ""
    plant: str = PlantParams.name
    gain_offset: tuple = ()
    plant_options: tuple = ()  # sorted (parameter, value) pairs of the plant (e.g. beam_mass)

    @property
    def label(self) -> str:
        base = f"tracking m={self.mass_ratio:g}" if self.scenario == "tracking" else self.scenario
        if self.scenario != "tracking" and self.mass_ratio != 1.0:
            base += f" x{self.mass_ratio:.3g}"
        scales = (self.stiffness, self.inertia, self.friction)
        if scales != (1.0, 1.0, 1.0):
            base += " (c x{:.3g}, J x{:.3g}, Fc x{:.3g})".format(*scales)
        if self.realism or self.plant_options:
            base += f" [{self.realism_label or 'realism'}]"
        if any(self.gain_offset):
            base += f" (gains x{np.exp(np.max(np.abs(self.gain_offset))):.3g} at most)"
        return base

    @property
    def nominal(self) -> bool:
        """The article's plant, unscaled, without realism (compiled in as a constant)."""
        plain = not self.realism and not self.plant_options
        return self[2:5] == (1.0, 1.0, 1.0) and plain and self.plant == PlantParams.name


def benchmark_cases(
    mass_ratios=(0.1, 0.3, 1.0, 4.0, 18.0), varying_mass=True, plant=PlantParams.name
):
    """The benchmark (docs/benchmark.md#the-robust-benchmark): `tracking` at each mass ratio,
    then `varying-mass` (on ``plant``)."""
    cases = [Case("tracking", float(m), plant=plant) for m in mass_ratios]
    if varying_mass:
        cases.append(Case("varying-mass", plant=plant))
    return tuple(cases)


def jittered_cases(cases, copies: int, spread: float, rng: np.random.Generator):
    """``copies`` jittered copies of each case: mass ratio, c, J and Coulomb friction each
    scaled by an independent factor uniform in [1 - spread, 1 + spread], drawn once from
    ``rng`` (every gain set meets the same copies: common random numbers); realism is kept."""
    out = []
    for _ in range(copies):
        for c in cases:
            f = 1.0 + spread * rng.uniform(-1.0, 1.0, 4)
            out.append(
                c._replace(
                    mass_ratio=c.mass_ratio * f[0], stiffness=f[1], inertia=f[2], friction=f[3]
                )
            )
    return tuple(out)


def gain_offsets(cases, dim: int) -> np.ndarray:
    """(R, dim) log-gain offsets of the cases (zeros where a case has none)."""
    return np.array([c.gain_offset or (0.0,) * dim for c in cases], float).reshape(-1, dim)


def realism_cases(cases, effects, seeds: int):
    """The realism scenarios of ``effects`` (`realism.EFFECTS` names, each at every
    stress level, or "rig": the combined realistic rig) for each benchmark case and each of
    ``seeds`` noise seeds: case r of seed s draws noise stream r of seed s, the same for every
    gain set (common random numbers)."""
    from ..realism import realism_variants

    out = []
    for v in realism_variants(tuple(effects), nominal=False):
        noisy = any(k == "gauge_noise" and x for k, x in v.options.items())
        for s in range(seeds if noisy else 1):
            for r, c in enumerate(cases):
                opts = {**v.options, "seed": s, "stream": r}
                label = v.label + (f", seed {s}" if noisy and seeds > 1 else "")
                out.append(c._replace(realism=tuple(sorted(opts.items())), realism_label=label))
    return tuple(out)


def grid_cases(lo=0.1, hi=18.0, n=64, plant=PlantParams.name):
    return tuple(Case("tracking", float(m), plant=plant) for m in np.geomspace(lo, hi, n))


@dataclasses.dataclass(frozen=True)
class Model:
    """How runs are simulated (static: part of the jit key).

    law: "deployed" (exact sign, or the boundary-layer target's own tanh) or "smooth" (tanh
    with a width passed at call time); friction: "exact" or "smooth"; substeps S per 1 ms;
    x64: float64; vmax: voltage limit, V; signals: `SimConfig.signals`.
    """

    law: str = "deployed"
    friction: str = "exact"
    substeps: int = 10
    x64: bool = False
    vmax: float = 10.0
    signals: str = "recurrence"

    def sim_config(self) -> SimConfig:
        # divergence_check "state": the same divergences as the forward-only default
        # "outputs", but XLA fuses the two differently, and the searches follow float32
        # rounding into other basins: the tuner's results are defined with "state"
        return SimConfig(
            friction=self.friction,
            vmax=self.vmax,
            substeps=self.substeps,
            signals=self.signals,
            divergence_check="state",
        )


class Budget:
    """Runs simulated, per stage, and wall time per stage."""

    def __init__(self, runs=None, wall=None):
        self.runs = dict(runs or {})
        self.wall = dict(wall or {})

    def add(self, stage: str, runs: int, wall: float = 0.0):
        self.runs[stage] = self.runs.get(stage, 0) + int(runs)
        self.wall[stage] = self.wall.get(stage, 0.0) + float(wall)

    @property
    def total(self) -> int:
        return int(sum(self.runs.values()))

    def to_dict(self) -> dict:
        return {"runs": dict(self.runs), "wall_s": dict(self.wall), "total_runs": self.total}


def case_arrays(cases, duration: float):
    """(scenario pytree (R,), mass ratios (R,), plant with leaves (R,)) as NumPy: the
    registered plant the cases name with their ``plant_options``, c, J and Coulomb friction
    scaled where it has them, or with realism a stacked `realism.RealisticPlant` around it."""
    names = {(c.plant, c.plant_options) for c in cases}
    if len(names) != 1:
        raise ValueError(f"cases of one batch must share one plant; got {sorted(names)}")
    name, options = names.pop()
    plant = (
        PAPER_PLANT
        if (name, options) == (PlantParams.name, ())
        else make_plant(name, **dict(options))
    )
    scen = stack_scenarios([c.scenario for c in cases], duration)
    ratios = np.array([c.mass_ratio for c in cases], float)
    scale = {
        "link_stiffness": np.array([c.stiffness for c in cases], float),
        "motor_inertia": np.array([c.inertia for c in cases], float),
        "coulomb_friction": np.array([c.friction for c in cases], float),
    }
    stacked = jax.tree.map(lambda v: np.full(len(cases), float(v)), plant)
    stacked = dataclasses.replace(
        stacked, **{k: getattr(stacked, k) * s for k, s in scale.items() if hasattr(plant, k)}
    )
    if not any(c.realism for c in cases):
        return scen, ratios, stacked
    from ..realism import check_base, realistic_plant, stack_plants

    check_base(plant)  # any plant with the article's motor and link fields
    plants = [
        realistic_plant(jax.tree.map(lambda v, i=i: float(v[i]), stacked), **dict(c.realism))
        for i, c in enumerate(cases)
    ]
    return scen, ratios, stack_plants(plants)


@contextlib.contextmanager
def precision(x64: bool):
    if x64:
        with jax.enable_x64(True):
            yield
    else:
        yield


# What the search stages and the judge read of a run (`worst_score`, `judge`): XLA drops the
# other metrics' bookkeeping from the loop (`batch.batched_runs`).
SCORE_METRICS = ("iae", "diverged")
CHUNK = 4096  # runs per jitted call at most (`evaluate`)
# A batch (e.g. the race's and the judge's) is padded to at least this many runs: such small
# batches are bound by the period loop's latency, not by arithmetic, so smaller sizes would
# only add programs to compile.
MIN_RUNS = 64
SMOOTH_EPS = 0.01  # tanh width of a "smooth" law model when none is given, rad/s


@functools.lru_cache(maxsize=64)
def _flat_fn(space: GainSpace, model: Model, mesh, nominal_plant: bool, metrics=None):
    """Jitted (smooth_eps, (theta (N, d), scenario (N,), ratio (N,), plant (N,))) -> Metrics
    (forward only: no gradients through it), with only the fields in ``metrics`` (None: all).

    With ``nominal_plant`` the plant argument is ignored and the paper plant is a compile-time
    constant (its derived coefficients fold away: about 1.5x faster than a per-run plant).
    """

    def assemble(shared, row):
        (smooth_eps,) = shared
        th, sc, m, pl = row
        ctrl, gains = build_controller(space.target, space.full_vector(th), model.law, smooth_eps)
        return ctrl, gains, sc, m, PAPER_PLANT if nominal_plant else pl

    config = dataclasses.replace(model.sim_config(), forward_only=True)
    return batched_runs(assemble, config, mesh, metrics=metrics)


def evaluate(
    space: GainSpace,
    thetas,
    cases,
    model: Model,
    *,
    duration: float = 15.0,
    mesh=None,
    budget: Budget | None = None,
    stage: str = "eval",
    chunk: int = CHUNK,
    smooth_eps: float = SMOOTH_EPS,
    progress=None,
    metrics: tuple[str, ...] | None = None,
) -> Metrics:
    """Metrics (NumPy, shape (P, R)) of P gain sets (theta rows) on every case; with
    ``metrics`` (e.g. `SCORE_METRICS`) only those fields, the others None.

    The P x R runs are simulated in equal chunks of at most ``chunk`` runs, each padded to its
    `bucket` (at least `MIN_RUNS`; rounded to the device count; a run's values
    do not depend on the padding); ``progress(done, total)`` is called after each chunk;
    ``budget`` counts the runs.
    """
    t0 = time.perf_counter()
    finish = _start(
        space, thetas, cases, model, duration, mesh, chunk, smooth_eps, metrics, progress
    )
    out = finish()
    if budget is not None:
        budget.add(stage, np.atleast_2d(thetas).shape[0] * len(cases), time.perf_counter() - t0)
    return out


# `evaluate_models`: at most this many runs per model run side by side (a small batch is bound
# by the period loop's latency, not by arithmetic, so two models on their own devices each
# take about the time of one)
SIDE_BY_SIDE_RUNS = 256


@functools.lru_cache(maxsize=8)
def device_groups(mesh, n_groups: int) -> tuple | None:
    """``n_groups`` meshes over disjoint shares of ``mesh``'s devices (device i in group
    i mod n_groups), or None with fewer devices than groups."""
    if mesh is None or n_groups < 2 or mesh_size(mesh) < n_groups:
        return None
    devices = np.asarray(mesh.devices).reshape(-1)
    return tuple(Mesh(devices[j::n_groups], (BATCH_AXIS,)) for j in range(n_groups))


def evaluate_models(
    space: GainSpace,
    thetas,
    cases,
    models,
    *,
    duration: float = 15.0,
    mesh=None,
    budget: Budget | None = None,
    stage: str = "eval",
    metrics: tuple[str, ...] | None = None,
) -> list[Metrics]:
    """`evaluate` of the same gain sets and runs under each of ``models`` (the judge's S = 50
    and S = 100). When the batch is small (at most `SIDE_BY_SIDE_RUNS` runs) and the mesh has
    a device per model, each model runs on its own share of the devices (`device_groups`),
    all dispatched before any result is read: side by side instead of one after the other,
    with the same values (each run's arithmetic does not depend on the devices)."""
    n = np.atleast_2d(thetas).shape[0] * len(cases)
    groups = device_groups(mesh, len(models)) if n <= SIDE_BY_SIDE_RUNS else None
    if groups is None:
        kw = {"duration": duration, "mesh": mesh, "budget": budget, "stage": stage}
        return [evaluate(space, thetas, cases, m, metrics=metrics, **kw) for m in models]
    t0 = time.perf_counter()
    pending = [
        _start(space, thetas, cases, m, duration, g, CHUNK, SMOOTH_EPS, metrics, None)
        for m, g in zip(models, groups, strict=True)
    ]
    out = [finish() for finish in pending]
    if budget is not None:
        wall = (time.perf_counter() - t0) / len(models)
        for _ in models:
            budget.add(stage, n, wall)
    return out


def _start(space, thetas, cases, model, duration, mesh, chunk, smooth_eps, metrics, progress):
    """Dispatch `evaluate`'s chunks (JAX runs them asynchronously; with ``progress``, each
    chunk is waited for and reported) and return ``finish() -> Metrics`` (NumPy, (P, R))."""
    thetas = np.atleast_2d(np.asarray(thetas, float))
    n_sets, n_cases = thetas.shape[0], len(cases)
    scen, ratios, plant = case_arrays(cases, duration)
    n = n_sets * n_cases
    with precision(model.x64):
        dtype = jax.dtypes.canonicalize_dtype(jnp.float64)
        nominal = all(c.nominal for c in cases)
        fn = _flat_fn(space, model, mesh, nominal, None if metrics is None else tuple(metrics))
        # equal chunks of at most ``chunk`` runs (10 000 runs: 3 x 3584, not 3 x 4096)
        runs = max(bucket(-(-n // -(-n // chunk))), MIN_RUNS)
        size = round_up(min(chunk, runs), mesh_size(mesh))
        set_idx = np.repeat(np.arange(n_sets), n_cases)
        case_idx = np.tile(np.arange(n_cases), n_sets)
        offsets = space.from_log_gains(gain_offsets(cases, thetas.shape[1]))  # (R, d) theta
        parts = []
        for start in range(0, n, size):
            idx = np.arange(start, min(start + size, n))
            pad = np.concatenate([idx, np.full(size - idx.size, idx[-1])])
            batched = jax.tree.map(
                lambda x: as_float(x, dtype),
                (
                    thetas[set_idx[pad]] + offsets[case_idx[pad]],
                    jax.tree.map(lambda leaf, p=pad: leaf[case_idx[p]], scen),
                    ratios[case_idx[pad]],
                    jax.tree.map(lambda leaf, p=pad: leaf[case_idx[p]], plant),
                ),
            )
            parts.append((fn((jnp.asarray(smooth_eps, dtype),), batched), idx.size))
            if progress is not None:
                parts[-1] = (jax.tree.map(np.asarray, parts[-1][0]), idx.size)
                progress(min(start + size, n), n)

    def finish() -> Metrics:
        host = [jax.tree.map(lambda x, k=k: np.asarray(x)[:k], out) for out, k in parts]
        return jax.tree.map(lambda *xs: np.concatenate(xs).reshape(n_sets, n_cases), *host)

    return finish


def as_float(x, dtype):
    """A JAX array of ``x``: floating leaves in ``dtype``; integer leaves (realism's seeds,
    streams, delays) keep their type."""
    x = np.asarray(x)
    return jnp.asarray(x, dtype) if x.dtype.kind == "f" else jnp.asarray(x)


def bucket(n: int) -> int:
    """Batch length for n runs, so that the few sizes that occur compile once each however the
    stage sizes vary: the next power of two up to 256 (at least 8), then the next multiple of
    an eighth of the next power of two (four lengths per octave: 320, 384, 448, 512, 640, ...),
    so a padded batch wastes at most 25 % of its runs (a power-of-two ladder: up to 50 %; a
    generation of 4 searches, 1152 runs, ran in 2048)."""
    n = max(int(n), 8)
    top = 1 << (n - 1).bit_length()
    if top <= 256:
        return top
    step = top // 8
    return -(-n // step) * step


def worst_score(metrics: Metrics, weights=None) -> np.ndarray:
    """(P,) worst (weighted) IAE over the runs, + DIVERGED_PENALTY if any run diverged."""
    worst, diverged = worst_parts(metrics, weights)
    return worst + DIVERGED_PENALTY * diverged


def worst_parts(metrics: Metrics, weights=None):
    """(P,) worst (weighted) IAE over the runs and (P,) whether any run diverged: the two
    parts of `worst_score`, which combine over disjoint sets of runs by max and or."""
    iae = np.where(np.isfinite(metrics.iae), metrics.iae, DIVERGED_PENALTY)
    if weights is not None:
        iae = iae * np.asarray(weights)
    return np.max(iae, axis=-1), np.any(metrics.diverged, axis=-1)


def distinct_best(thetas, scores, k: int, spacing: float = 0.01):
    """Indices of the ``k`` best rows, skipping rows within ``spacing`` (log units, max norm) of
    a better kept row."""
    order = np.argsort(np.where(np.isfinite(scores), scores, np.inf), kind="stable")
    kept: list[int] = []
    for i in order:
        if all(np.max(np.abs(thetas[i] - thetas[j])) >= spacing for j in kept):
            kept.append(int(i))
            if len(kept) == k:
                break
    return np.array(kept, int)


def fmt(v: float) -> str:
    if not math.isfinite(v):
        return "inf"
    if v >= DIVERGED_PENALTY:
        return f"FAIL({v - DIVERGED_PENALTY:.4g})"
    return f"{v:.4g}"
