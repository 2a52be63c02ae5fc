"""Vectorised robustness sweeps: tip-mass ratio x gain grids x scenarios x controllers.

A sweep is a list of *cases* (controller with its static options such as the sign law, a
scenario, a `SimConfig` preset) times a Cartesian grid of *points* (mass ratios first, then any
gains). Every case is evaluated in fixed-size chunks of points, so memory stays bounded at any
sweep size: one compiled function per case and chunk shape, the last chunk padded by repeating
its last point. Each chunk is one vmapped `jax.lax.scan` simulation, sharded along the batch
axis over all visible devices (see `flexarm_jax.sharding`), and the next chunk is dispatched
before the previous one is fetched so the devices do not wait for the host.

Main entry points:
  - `sweep_grid` (one case) and `run_sweep` (several cases) return a `SweepResult` (metric
    arrays of shape ``(n_cases, n_mass, n_gain1, ...)``, saved as .npz, .csv or .json);
  - `evaluate_points` evaluates an arbitrary list of (gains, mass ratio) points;
  - the progress bar lives in `flexarm_jax.progress`, the result arrays and their file output
    in `flexarm_jax.sweep_result` (both re-exported here);
  - `sweep_metrics` / `sweep_rows`: a plain batch over mass ratios (thin wrappers of
    `evaluate_points`; ``flexarm sweep`` uses `run_sweep`).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping, Sequence
from functools import lru_cache
from typing import Any, NamedTuple

import jax
import numpy as np

from . import sharding
from .batch import Constant, batched_runs
from .controllers import CONTROLLERS, check_gain, make_controller
from .errors import ValidationError
from .params import PAPER_CONFIG, PAPER_PLANT, REALISTIC_CONFIG, PlantParams, SimConfig
from .progress import Progress as Progress  # re-exported
from .progress import make_progress
from .scenarios import Scenario, make_scenario
from .simulate import Metrics, check_mass_ratio, metrics_to_dict
from .sweep_result import CASE_FIELDS as CASE_FIELDS  # re-exported
from .sweep_result import MASS_AXIS, SweepResult

GRID_SYNTAX = "NAME=LO:HI:COUNT[:log]"
PRESETS = {"paper": PAPER_CONFIG, "realistic": REALISTIC_CONFIG}
# Runs per compiled chunk over all devices: 8192 per device on 2 cores, where XLA:CPU's
# per-kernel cost is best amortised (docs/performance.md: runs/s vs batch size).
DEFAULT_CHUNK = 16384
# Per-device chunk lengths are padded to a multiple of this, so that every run goes through the
# same vectorised machine code: results then do not depend on the chunk size or device count
# (XLA's scalar remainder loops round differently in the last bits).
PAD_MULTIPLE = 16
# The sweep needs no traces and no derivatives: it compiles the plant and the scenario in as
# constants (`batch.Constant`, O4 in docs/performance.md) and runs with
# `SimConfig.forward_only` (O8; the same metrics).
CONSTANT_MODEL = True
# Gains that no grid axis sweeps are compiled in too (O12): XLA folds wc**2, wo**3, 1 / bhat
# and the like once instead of every period (a sweep compiles once per gain set; the tuner,
# whose gains differ run by run, does not come here).
CONSTANT_GAINS = True
# With the plant and scenario compiled in, the substep loop runs one substep per iteration
# (`SimConfig.substep_unroll`, O13): XLA:CPU then runs fewer kernels a substep than in a body
# of 5 unrolled substeps, which is faster (docs/performance.md, O13, measures S = 10 and 100);
# the traced model of the tuner's batches keeps 5. None: the config's.
SUBSTEP_UNROLL: int | None = 1
# The periods run as three scans split at the 6-7 s window of iae_6_7 (O14), so that metric
# is summed only inside it (`batch.batched_runs`'s ``window_scans``).
WINDOW_SCANS = True


def float_dtype():
    return np.dtype(jax.dtypes.canonicalize_dtype(np.float64))


# ----------------------------------------------------------------------------------- grids
class GridAxis(NamedTuple):
    """One axis of a sweep grid: a gain name (or ``"mass_ratio"``) and its values."""

    name: str
    values: np.ndarray


def grid_axis(name: str, lo: float, hi: float, count: int, log: bool = False) -> GridAxis:
    """``count`` values from ``lo`` to ``hi`` (inclusive), linear or log-spaced."""
    what = f"grid {name}"
    for label, v in (("LO", lo), ("HI", hi)):
        if not (isinstance(v, int | float) and math.isfinite(v)):
            raise ValidationError(f"{what}: {label} must be a finite number; got {v!r}")
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValidationError(f"{what}: COUNT must be an integer >= 1; got {count!r}")
    if hi < lo:
        raise ValidationError(f"{what}: HI must be >= LO; got LO={lo:g} > HI={hi:g}")
    if log and lo <= 0:
        raise ValidationError(f"{what}: a log-spaced grid needs LO > 0; got LO={lo:g}")
    values = np.geomspace(lo, hi, count) if log else np.linspace(lo, hi, count)
    if count == 1:
        values = np.array([float(lo)])
    return GridAxis(name, values)


def parse_grid(text: str) -> GridAxis:
    """Parse ``NAME=LO:HI:COUNT[:log]`` (e.g. ``wc=1:20:16`` or ``mass_ratio=0.05:25:512:log``)."""
    name, sep, spec = text.partition("=")
    name = name.strip()
    parts = [p.strip() for p in spec.split(":")] if sep else []
    if not name or len(parts) not in (3, 4) or (len(parts) == 4 and parts[3] not in ("log", "lin")):
        raise ValidationError(f"--grid must be {GRID_SYNTAX} (e.g. wc=1:20:16:log); got {text!r}")
    try:
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise ValidationError(f"--grid {name}: LO and HI must be numbers; got {text!r}") from None
    try:
        count = int(parts[2])
    except ValueError:
        raise ValidationError(
            f"--grid {name}: COUNT must be an integer >= 1; got {parts[2]!r}"
        ) from None
    return grid_axis(name, lo, hi, count, log=len(parts) == 4 and parts[3] == "log")


def _as_axes(grid) -> list[GridAxis]:
    """Grid given as GridAxis items, ``NAME=LO:HI:COUNT[:log]`` strings or a name->values map."""
    if grid is None:
        return []
    items = grid.items() if isinstance(grid, Mapping) else grid
    axes = []
    for item in items:
        if isinstance(item, str):
            axis = parse_grid(item)
        else:
            name, values = item
            arr = np.asarray(values, dtype=float).ravel()
            if arr.size == 0:
                raise ValidationError(f"grid {name}: needs at least one value")
            axis = GridAxis(str(name), arr)
        if not np.all(np.isfinite(axis.values)):
            raise ValidationError(f"grid {axis.name}: values must be finite")
        if axis.name in (a.name for a in axes):
            raise ValidationError(f"grid {axis.name}: given more than once")
        axes.append(axis)
    return axes


# ----------------------------------------------------------------------------------- cases
@dataclasses.dataclass(frozen=True)
class SweepCase:
    """One static configuration of a sweep: controller (with options), gains, scenario, preset.

    ``gains`` are the base gains; grid axes override some of them point by point.
    """

    controller: Any
    gains: Any
    scenario: Scenario
    config: SimConfig = PAPER_CONFIG
    plant: PlantParams = PAPER_PLANT
    preset: str = "paper"

    @property
    def sign(self) -> str:
        """The sign law for SM-ADRC ("exact"/"smooth"), "-" for controllers without one."""
        return getattr(self.controller, "sign", "-")

    @property
    def label(self) -> str:
        name = self.controller.name + (f"[{self.sign}]" if self.sign != "-" else "")
        return f"{name}/{self.scenario.name}/{self.preset}"

    def describe(self) -> dict:
        return {
            "controller": self.controller.name,
            "sign": self.sign,
            "scenario": self.scenario.name,
            "preset": self.preset,
            "label": self.label,
            "gains": {k: float(v) for k, v in self.gains._asdict().items()},
            "vmax": self.config.vmax,
            "friction": self.config.friction,
            "duration": self.scenario.duration,
        }


def make_case(
    controller="sm-adrc",
    gains=None,
    scenario="tracking",
    *,
    plant: PlantParams = PAPER_PLANT,
    config: SimConfig = PAPER_CONFIG,
    preset: str | None = None,
) -> SweepCase:
    """A `SweepCase` from names or objects (gains: None = paper gains, or a mapping)."""
    if isinstance(controller, str):
        controller = make_controller(controller)
    gains = controller.default_gains() if gains is None else controller.make_gains(gains)
    if isinstance(scenario, str):
        scenario = make_scenario(scenario)
    controller.check_gains(gains, config.ts)
    if preset is None:
        preset = next((k for k, v in PRESETS.items() if v == config), "custom")
    return SweepCase(controller, gains, scenario, config, plant, preset)


def make_cases(
    controllers: Sequence[str] = ("sm-adrc",),
    scenarios: Sequence[str] = ("tracking",),
    *,
    signs: Sequence[str] = ("exact",),
    presets: Sequence[str] | Mapping[str, SimConfig] = ("paper",),
    gains: Mapping[str, Mapping] | None = None,
    sm_options: Mapping | None = None,
    plant: PlantParams = PAPER_PLANT,
    duration: float = 15.0,
) -> list[SweepCase]:
    """The product controllers x signs (SM-ADRC only) x scenarios x presets.

    Args:
      controllers, scenarios: names; signs: SM-ADRC sign laws ("exact", "smooth").
      presets: names in `PRESETS` ("paper": no voltage limit, "realistic": 10 V) or a mapping
        label -> `SimConfig`.
      gains: optional mapping controller name -> gain mapping (others: paper gains).
      sm_options: SM-ADRC options other than the sign (eps, gain_law, surface).
    """
    if isinstance(presets, Mapping):
        preset_items = list(presets.items())
    else:
        unknown = [p for p in presets if p not in PRESETS]
        if unknown:
            raise ValidationError(f"preset must be one of {', '.join(PRESETS)}; got {unknown[0]!r}")
        preset_items = [(p, PRESETS[p]) for p in presets]
    gains = dict(gains or {})
    for name in gains:
        if name not in controllers:
            raise ValidationError(f"gains given for controller {name!r} which is not swept")
    cases = []
    for name in controllers:
        options = [{}]
        cls = CONTROLLERS.get(name)
        if cls is not None and cls.has_switching_law:
            fields = {f.name for f in dataclasses.fields(cls)}
            declared = {k: v for k, v in (sm_options or {}).items() if k in fields}
            options = [dict(declared, sign=s) for s in signs]
        for opts in options:
            ctrl = make_controller(name, **opts)
            for sc in scenarios:
                scenario = make_scenario(sc, duration=duration)
                for label, config in preset_items:
                    cases.append(
                        make_case(
                            ctrl,
                            gains.get(name),
                            scenario,
                            plant=plant,
                            config=config,
                            preset=label,
                        )
                    )
    if not cases:
        raise ValidationError("a sweep needs at least one controller, scenario and preset")
    return cases


# ------------------------------------------------------------------------------- the engine
@lru_cache(maxsize=64)
def _evaluator(
    config: SimConfig,
    mesh,
    model: Constant | None = None,
    metrics=None,
    gains_in_model: bool = False,
    substep_unroll: int | None = None,
    window_scans: bool = True,
):
    """The jitted (and, with a mesh, sharded) chunk evaluation for one static config (and,
    with ``model``, one constant (scenario, plant), or with ``gains_in_model`` one constant
    (scenario, plant, gains)): ``fn(shared, (gains, mass))``, or ``fn(shared, mass)`` when
    the model holds the gains; with ``metrics``, only those `Metrics` fields
    (`batch.batched_runs`)."""
    # no gradients, no traces: the state need not be frozen after a divergence (O8); with the
    # plant and scenario compiled in, ``substep_unroll`` substeps per loop iteration (O13)
    config = dataclasses.replace(config, forward_only=True)
    if model is not None and substep_unroll is not None:
        config = dataclasses.replace(config, substep_unroll=substep_unroll)

    def assemble(shared, row):
        if model is None:
            controller, scenario, plant = shared
            gains, mass = row
        elif gains_in_model:  # O12: the unswept gains compiled in as well
            (controller,), (scenario, plant, gains), mass = shared, model.value(), row
        else:  # scenario and plant compiled in as constants (O4: faster, equal to rounding)
            (controller,), (scenario, plant), (gains, mass) = shared, model.value(), row
        return controller, gains, scenario, mass, plant

    return batched_runs(assemble, config, mesh, metrics=metrics, window_scans=window_scans)


@dataclasses.dataclass
class _Timer:
    runs: int = 0
    wall: float = 0.0
    first_chunk_s: list = dataclasses.field(default_factory=list)
    steady_runs: int = 0
    steady_s: float = 0.0
    chunks: int = 0


def _evaluate_case(
    case: SweepCase,
    n_points: int,
    point_fn: Callable,
    *,
    chunk_size,
    mesh,
    progress=None,
    done_before=0,
    timer: _Timer | None = None,
    metrics=None,
    gains_shared: bool = False,
) -> dict:
    """Metrics (NumPy, shape (n_points,)) of ``point_fn(indices) -> (gains, mass_ratios)``.

    ``gains_shared``: every point has ``case.gains`` (nothing swept but the mass): they are
    compiled in with the model (`CONSTANT_GAINS`) and ``point_fn``'s gains are not used."""
    n_dev = sharding.mesh_size(mesh)
    size = sharding.round_up(min(chunk_size, n_points), PAD_MULTIPLE * n_dev)
    model = None
    if CONSTANT_MODEL and CONSTANT_GAINS and gains_shared:
        model = Constant.of((case.scenario, case.plant, case.gains))
        if model is not None:  # the gains as floats, as the traced path has them
            model = Constant((case.scenario, case.plant, jax.tree.map(float, case.gains)))
    constant_gains = model is not None  # None: something is being traced
    if CONSTANT_MODEL and model is None:
        model = Constant.of((case.scenario, case.plant))
    evaluator = _evaluator(
        case.config, mesh, model, metrics, constant_gains, SUBSTEP_UNROLL, WINDOW_SCANS
    )
    traced = (case.controller,) if model else (case.controller, case.scenario, case.plant)
    shared = sharding.put_replicated(sharding.host_leaves(traced), mesh)
    out: dict[str, np.ndarray] = {}
    timer = timer if timer is not None else _Timer()
    t_case = time.perf_counter()
    t_prev = t_case
    pending = None
    first = True

    def collect(item):
        nonlocal t_prev, first
        start, stop, result = item
        host = sharding.to_host(result)
        now = time.perf_counter()
        n = stop - start
        for name, value in host._asdict().items():
            if value is None:  # not in ``metrics``
                continue
            if name not in out:
                out[name] = np.empty(n_points, dtype=value.dtype)
            out[name][start:stop] = value[:n]
        if first:
            timer.first_chunk_s.append(now - t_prev)
            first = False
        else:
            timer.steady_runs += n
            timer.steady_s += now - t_prev
        timer.chunks += 1
        t_prev = now
        if progress is not None:
            progress.update(done_before + stop)

    for start in range(0, n_points, size):
        stop = min(start + size, n_points)
        idx = np.arange(start, start + size)
        idx[stop - start :] = stop - 1  # pad by repeating the last point
        gains, mass = point_fn(idx)
        row = np.asarray(mass) if constant_gains else (gains, np.asarray(mass))
        batched = sharding.put_batched(row, mesh)
        result = evaluator(shared, batched)  # dispatched asynchronously
        if pending is not None:
            collect(pending)
        pending = (start, stop, result)
    collect(pending)
    timer.runs += n_points
    timer.wall += time.perf_counter() - t_case
    return out


def _broadcast_gains(gains, n, overrides: Mapping[str, np.ndarray] | None = None):
    dtype = float_dtype()
    overrides = overrides or {}
    return type(gains)(
        **{
            k: np.asarray(overrides[k], dtype) if k in overrides else np.full(n, float(v), dtype)
            for k, v in gains._asdict().items()
        }
    )


def _check_grid_gain(case: SweepCase, axis: GridAxis):
    names = case.controller.gain_names
    if axis.name not in names:
        raise ValidationError(
            f"grid {axis.name}: not a gain of controller {case.controller.name}; "
            f"allowed: {MASS_AXIS}, {', '.join(names)}"
        )
    try:
        check_gain(axis.name, axis.values)
        values = np.asarray(axis.values, float)
        case.controller.check_gains(case.gains._replace(**{axis.name: values}), case.config.ts)
    except ValueError as exc:
        raise ValidationError(f"grid {axis.name}: {exc}") from None


def _timing_info(timer: _Timer, mesh, chunk_size) -> dict:
    steady = timer.steady_runs / timer.steady_s if timer.steady_s > 0 else None
    return {
        "runs": timer.runs,
        "wall_s": timer.wall,
        "runs_per_s": timer.runs / timer.wall if timer.wall > 0 else None,
        "first_chunk_s": timer.first_chunk_s,
        "steady_runs_per_s": steady,
        "chunk_size": chunk_size,
        "chunks": timer.chunks,
        "devices": sharding.describe(mesh),
        "dtype": str(float_dtype()),
    }


# ------------------------------------------------------------------------------ public API
def run_sweep(
    cases: Sequence[SweepCase] | SweepCase,
    mass_ratios=None,
    grid=None,
    *,
    chunk_size: int = DEFAULT_CHUNK,
    mesh="auto",
    progress=None,
) -> SweepResult:
    """Evaluate every case over the grid mass_ratios x grid[0] x grid[1] x ...

    Args:
      cases: `SweepCase` objects (see `make_cases`).
      mass_ratios: tip mass / m0 values; None: the grid's ``mass_ratio`` axis, else [1.0].
      grid: gain axes (`GridAxis`, ``"NAME=LO:HI:COUNT[:log]"`` strings, or name -> values);
        every name must be a gain of every case's controller (or ``mass_ratio``).
      chunk_size: runs per compiled chunk, over all devices (bounds memory); rounded up to a
        multiple of `PAD_MULTIPLE` x the number of devices. Results do not depend on it.
      mesh: "auto" (all devices if several), None (one device), a device count or a `Mesh`.
      progress: True for a bar with ETA on stderr, a `Progress`-like object, or a callable
        ``fn(done, total)``.
    """
    cases = [cases] if isinstance(cases, SweepCase) else list(cases)
    if not cases:
        raise ValidationError("cases must not be empty")
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValidationError(f"chunk_size must be an integer >= 1; got {chunk_size!r}")
    axes = _as_axes(grid)
    mass_axes = [a for a in axes if a.name == MASS_AXIS]
    gain_axes = [a for a in axes if a.name != MASS_AXIS]
    if mass_axes and mass_ratios is not None:
        raise ValidationError(
            "give the mass ratios either as mass_ratios or as a mass_ratio grid axis"
        )
    if mass_axes:
        ratios = mass_axes[0].values
    else:
        ratios = np.atleast_1d(np.asarray(1.0 if mass_ratios is None else mass_ratios, float))
    if ratios.ndim != 1:
        raise ValidationError(f"mass_ratios must be 1-D; got shape {ratios.shape}")
    check_mass_ratio(ratios, "mass_ratios")
    for case in cases:
        for axis in gain_axes:
            _check_grid_gain(case, axis)
    all_axes = {MASS_AXIS: ratios, **{a.name: a.values for a in gain_axes}}
    shape = tuple(len(v) for v in all_axes.values())
    n_points = int(np.prod(shape))
    mesh = sharding.resolve_mesh(mesh)
    bar = make_progress(progress, n_points * len(cases))
    timer = _Timer()
    per_case = []
    dtype = float_dtype()
    for c, case in enumerate(cases):

        def point_fn(idx, case=case):
            sub = np.unravel_index(idx, shape)
            over = {a.name: a.values[s] for a, s in zip(gain_axes, sub[1:], strict=True)}
            return _broadcast_gains(case.gains, idx.size, over), ratios[sub[0]].astype(dtype)

        out = _evaluate_case(
            case,
            n_points,
            point_fn,
            chunk_size=chunk_size,
            mesh=mesh,
            progress=bar,
            done_before=c * n_points,
            timer=timer,
            gains_shared=not gain_axes,
        )
        per_case.append({k: v.reshape(shape) for k, v in out.items()})
    if bar is not None:
        bar.close()
    metrics = {k: np.stack([p[k] for p in per_case]) for k in Metrics._fields}
    info = _timing_info(timer, mesh, chunk_size)
    return SweepResult([c.describe() for c in cases], all_axes, metrics, info)


def sweep_grid(
    controller="sm-adrc",
    gains=None,
    scenario="tracking",
    mass_ratios=None,
    grid=None,
    *,
    plant: PlantParams = PAPER_PLANT,
    config: SimConfig = PAPER_CONFIG,
    chunk_size: int = DEFAULT_CHUNK,
    mesh="auto",
    progress=None,
) -> SweepResult:
    """`run_sweep` for one controller / scenario / config (names or objects)."""
    case = make_case(controller, gains, scenario, plant=plant, config=config)
    return run_sweep(case, mass_ratios, grid, chunk_size=chunk_size, mesh=mesh, progress=progress)


def evaluate_points(
    controller,
    gains,
    scenario,
    mass_ratios,
    *,
    gains_batched: bool = False,
    plant: PlantParams = PAPER_PLANT,
    config: SimConfig = PAPER_CONFIG,
    chunk_size: int = DEFAULT_CHUNK,
    mesh="auto",
    progress=None,
    return_info: bool = False,
    metrics: tuple[str, ...] | None = None,
):
    """Metrics (dict of NumPy arrays, shape (B,)) of B independent runs.

    Run i uses ``mass_ratios[i]`` and, with ``gains_batched``, gains whose every leaf has a
    leading axis B (``gains[.][i]``); otherwise the same gains for every run. With
    ``metrics`` (names of `Metrics` fields) only those are computed and returned (faster:
    the others' bookkeeping leaves the loop).
    """
    case = make_case(
        controller, None if gains_batched else gains, scenario, plant=plant, config=config
    )
    ratios = np.atleast_1d(np.asarray(mass_ratios, dtype=float))
    if ratios.ndim != 1:
        raise ValidationError(f"mass_ratios must be 1-D; got shape {ratios.shape}")
    check_mass_ratio(ratios, "mass_ratios")
    n = ratios.size
    if gains_batched:
        if isinstance(gains, Mapping):
            gains = case.controller.gains_type(**{**case.gains._asdict(), **gains})
        table = {}
        for k, v in gains._asdict().items():
            arr = np.broadcast_to(np.asarray(v, dtype=float), (n,))
            check_gain(k, arr)
            table[k] = arr
    if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ValidationError(f"chunk_size must be an integer >= 1; got {chunk_size!r}")
    mesh = sharding.resolve_mesh(mesh)
    dtype = float_dtype()

    def point_fn(idx):
        over = {k: v[idx] for k, v in table.items()} if gains_batched else None
        return _broadcast_gains(case.gains, idx.size, over), ratios[idx].astype(dtype)

    bar = make_progress(progress, n)
    timer = _Timer()
    out = _evaluate_case(
        case,
        n,
        point_fn,
        chunk_size=chunk_size,
        mesh=mesh,
        progress=bar,
        timer=timer,
        metrics=None if metrics is None else tuple(metrics),
        gains_shared=not gains_batched,
    )
    if bar is not None:
        bar.close()
    if return_info:
        return out, _timing_info(timer, mesh, chunk_size)
    return out


def sweep_metrics(
    controller,
    gains,
    scenario,
    mass_ratios,
    *,
    plant=PAPER_PLANT,
    config=PAPER_CONFIG,
    chunk_size=DEFAULT_CHUNK,
    mesh="auto",
    progress=None,
):
    """Metrics (NumPy arrays of shape (B,)) of a batch over mass ratios, in chunks."""
    return evaluate_points(
        controller,
        gains,
        scenario,
        mass_ratios,
        plant=plant,
        config=config,
        chunk_size=chunk_size,
        mesh=mesh,
        progress=progress,
    )


def sweep_rows(controller, gains, scenario, mass_ratios, **kwargs) -> list[dict]:
    """One dict per run: ``mass_ratio`` plus every metric (t_diverged None for stable runs)."""
    metrics = sweep_metrics(controller, gains, scenario, mass_ratios, **kwargs)
    ratios = np.atleast_1d(np.asarray(mass_ratios, dtype=float))
    rows = []
    for i, r in enumerate(ratios):
        row = {"mass_ratio": float(r)}
        row.update(metrics_to_dict(Metrics(**{k: v[i] for k, v in metrics.items()})))
        rows.append(row)
    return rows
