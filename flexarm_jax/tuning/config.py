"""Settings of a robust tuning run, with TOML loading and validation.

Every setting has a default (the SPEC 10 benchmark, `make tune`'s budget); a TOML file given
with ``--config`` overrides any subset. Unknown keys, wrong types and out-of-range values raise
`ConfigError` naming the key (``[section] key``) and the allowed values.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from typing import Any

from ..controllers import GAIN_RANGES
from ..plant import PLANTS
from ..realism import EFFECTS as REALISM_EFFECTS
from .targets import EPS, GainSpace, default_targets, split_target, target_names

REALISM_CHOICES = (*REALISM_EFFECTS, "rig")


class ConfigError(ValueError):
    """A bad setting: the message names the key and the allowed range."""


def _f(default, lo=None, hi=None, *, lo_open=False, kind="float", choices=None, doc=""):
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "kind": kind, "choices": choices, "doc": doc}
    if isinstance(default, list | tuple | dict):
        value = default
        return dataclasses.field(default_factory=lambda: value, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


@dataclasses.dataclass(frozen=True)
class BenchmarkConfig:
    """The scenario set (SPEC 10): `tracking` at each mass ratio, plus `varying-mass`."""

    duration: float = _f(15.0, 0.0, 600.0, lo_open=True, doc="scenario length, s")
    mass_ratios: tuple = _f((0.1, 0.3, 1.0, 4.0, 18.0), 1e-3, 1e3, lo_open=True, kind="floats")
    varying_mass: bool = _f(True, kind="bool")
    vmax: float = _f(10.0, 0.0, 1e6, lo_open=True, doc="voltage limit, V")
    realism: tuple = _f(
        (),
        kind="strs",
        choices=REALISM_CHOICES,
        doc="SPEC 11 effects added as scenarios (each at its stress levels; rig: combined)",
    )
    realism_seeds: int = _f(1, 1, 64, kind="int", doc="noise seeds of the noisy realism runs")
    plant: str = _f(
        "flexible-link",
        kind="str",
        choices=lambda: tuple(PLANTS),  # plants registered after import count too
        doc="the plant (`plant.PLANTS` name) at its default parameters",
    )


@dataclasses.dataclass(frozen=True)
class ScreenConfig:
    """Global stage: scrambled Sobol candidates in the log box, exact law, two rounds."""

    candidates: int = _f(10000, 1, 10**7, kind="int", doc="candidates screened (incl. initial)")
    substeps: int = _f(2, 1, 1000, kind="int", doc="plant substeps while screening")
    first_round: str = _f(
        "varying-mass",
        kind="str",
        choices=("hard", "varying-mass"),
        doc="round 1's runs: tracking at the extreme ratios + varying-mass, or varying-mass alone",
    )
    second_round: float = _f(0.1, 0.0, 1.0, lo_open=True, doc="fraction re-scored on all runs")
    keep: int = _f(128, 1, 100000, kind="int", doc="best distinct candidates passed on")


@dataclasses.dataclass(frozen=True)
class MarginConfig:
    """Robustness score: benchmark + jittered copies at S = 10, the judge's benchmark runs."""

    copies: int = _f(2, 0, 1000, kind="int", doc="jittered copies of the benchmark")
    spread: float = _f(0.1, 0.0, 0.9, doc="jitter of mass, c, J, Coulomb friction (fraction)")
    gain_spread: float = _f(0.0, 0.0, 0.5, doc="log-gain error (std) of the copies' free gains")
    copy_weight: float = _f(0.5, 0.0, 1.0, doc="weight of the copies' IAE in the score")
    substeps: int = _f(10, 1, 1000, kind="int", doc="substeps of the benchmark + copies")
    top: int = _f(32, 1, 100000, kind="int", doc="margin stage: best by coarse score judged")
    seed: int = _f(
        -1, -1, 2**31 - 1, kind="int", doc="seed of the copies' jitter (-1: the run's seed)"
    )
    race_copies: bool = _f(
        False, kind="bool", doc="with a threshold, copies only for sets whose benchmark is below"
    )


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """Global search: CMA-ES from the best gain sets so far (after the polish by default)."""

    generations: int = _f(200, 0, 100000, kind="int", doc="at most (0: none)")
    runs: int = _f(
        36000,
        0,
        10**9,
        kind="int",
        doc="run budget: stop after the round that reaches it (0: generations alone)",
    )
    starts: int = _f(
        4, 1, 64, kind="int", doc="searches from the best distinct gain sets, run side by side"
    )
    halve_every: int = _f(
        8, 0, 100000, kind="int", doc="every N rounds the worse half of the searches stop"
    )
    popsize: int = _f(16, 2, 4096, kind="int")
    sigma0: float = _f(0.1, 0.0, 10.0, lo_open=True, doc="initial step / box width")
    order: str = _f(
        "after-polish",
        kind="str",
        choices=("after-polish", "before-polish"),
        doc="CMA-ES before the gradient polish, or after it (from the polished best)",
    )
    gradient: bool = _f(
        False,
        kind="bool",
        doc="inject the smoothed minimax gradient step at the mean into every generation",
    )


# the polish's gradient: a jvp of the batch per free gain (tangents gain-major), jacfwd inside
# the per-run vmap (tangents run-major), checkpointed reverse mode (tuning.polish)
POLISH_MODES = ("forward", "forward-per-run", "reverse")


@dataclasses.dataclass(frozen=True)
class PolishConfig:
    """Gradient stage: smoothed gradients, log-sum-exp minimax steps, exact line search."""

    starts: int = _f(16, 1, 4096, kind="int", doc="candidates polished at a time")
    queue: int = _f(16, 0, 4096, kind="int", doc="further distinct starts for restarts")
    steps: int = _f(8, 0, 100000, kind="int")
    halve_every: int = _f(
        2, 0, 100000, kind="int", doc="every this many steps the worse half stops (0: never)"
    )
    copies: int = _f(2, 1, 4096, kind="int", doc="perturbed copies per gradient")
    sigma: float = _f(0.03, 0.0, 2.0, doc="gain jitter of the copies, log units")
    mass_spread: float = _f(0.0, 0.0, 0.9, doc="extra mass jitter of the copies (fraction)")
    eps: float = _f(0.01, 0.0, 10.0, lo_open=True, doc="tanh width of the smoothed sign, rad/s")
    temperature_start: float = _f(0.1, 0.0, 10.0, lo_open=True, doc="LSE T / mean loss")
    temperature_end: float = _f(0.02, 0.0, 10.0, lo_open=True)
    radius: float = _f(0.3, 0.0, 5.0, lo_open=True, doc="initial step, log units")
    min_radius: float = _f(0.005, 0.0, 5.0, lo_open=True)
    shrink: float = _f(0.5, 0.0, 1.0, lo_open=True, doc="radius factor after a failed step")
    trials: int = _f(2, 1, 64, kind="int", doc="step lengths (LP and LSE step each) per step")
    start_spacing: float = _f(0.2, 0.0, 10.0, doc="min log-gain distance between the starts")
    substeps: int = _f(10, 1, 1000, kind="int", doc="plant substeps of the gradient model")
    friction: str = _f("exact", kind="str", choices=("exact", "smooth"), doc="gradient model")
    sign: str = _f("smooth", kind="str", choices=("smooth", "surrogate"), doc="gradient model")
    mode: str = _f(
        "forward",
        kind="str",
        choices=POLISH_MODES,
        doc="a tangent per gain over the batch, jacfwd per run, or reverse (checkpointed)",
    )


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Final gradient polish: the `PolishConfig` steps, small, from the global search's best
    distinct gain sets (the other [polish] settings apply)."""

    steps: int = _f(4, 0, 100000, kind="int", doc="0: none")
    starts: int = _f(4, 1, 4096, kind="int", doc="best distinct gain sets, radius apart")
    radius: float = _f(0.02, 0.0, 5.0, lo_open=True, doc="initial step, log units")
    sigma: float = _f(0.005, 0.0, 2.0, doc="gain jitter of the copies, log units")


@dataclasses.dataclass(frozen=True)
class ContinuationConfig:
    """A boundary-layer target tuned as a continuation of its exact-sign target: the exact-sign
    pipeline (its runs counted), its judged pool lifted onto a ladder of layer widths eps
    (margin-scored), then the [refine] with every gain and eps free under the tanh law."""

    eps: tuple = _f(
        (1e-4, 1.4e-4, 2e-4, 3e-4, 5e-4, 7e-4, 1e-3, 2e-3),
        0.0,
        10.0,
        lo_open=True,
        kind="floats",
        doc="eps ladder, rad/s (empty: the boundary-layer target runs the pipeline on its own)",
    )
    starts: int = _f(8, 1, 4096, kind="int", doc="best judged exact-sign gain sets lifted")


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """CMA-ES (pycma) on the margin score, at the gradient pipeline's runs."""

    popsize: int = _f(16, 2, 4096, kind="int")
    sigma0: float = _f(0.3, 0.0, 10.0, lo_open=True, doc="initial step / box width")


@dataclasses.dataclass(frozen=True)
class JudgeConfig:
    """SPEC 10 judge: float64, exact laws, worse of two substep counts, plus a mass grid."""

    pool: int = _f(8, 1, 4096, kind="int", doc="best distinct candidates judged")
    substeps: tuple = _f((50, 100), 1, 10000, kind="ints")
    grid_points: int = _f(64, 0, 100000, kind="int")
    grid_substeps: int = _f(50, 1, 10000, kind="int")
    grid_min: float = _f(0.1, 0.0, 1e3, lo_open=True)
    grid_max: float = _f(18.0, 0.0, 1e3, lo_open=True)
    sensitivity: tuple = _f(
        (0.003, 0.01, 0.03),
        0.0,
        1.0,
        lo_open=True,
        kind="floats",
        doc="log-gain error sizes of the picked gains' sensitivity report (after the pick)",
    )
    sensitivity_samples: int = _f(32, 0, 4096, kind="int", doc="perturbed gain sets per size")


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    seed: int = _f(0, 0, 2**31 - 1, kind="int")
    targets: tuple = _f(default_targets(), kind="strs", choices=target_names)
    benchmark: BenchmarkConfig = dataclasses.field(default_factory=BenchmarkConfig)
    screen: ScreenConfig = dataclasses.field(default_factory=ScreenConfig)
    margin: MarginConfig = dataclasses.field(default_factory=MarginConfig)
    search: SearchConfig = dataclasses.field(default_factory=SearchConfig)
    polish: PolishConfig = dataclasses.field(default_factory=PolishConfig)
    refine: RefineConfig = dataclasses.field(default_factory=RefineConfig)
    continuation: ContinuationConfig = dataclasses.field(default_factory=ContinuationConfig)
    baseline: BaselineConfig = dataclasses.field(default_factory=BaselineConfig)
    judge: JudgeConfig = dataclasses.field(default_factory=JudgeConfig)
    gains: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.judge.grid_max < self.judge.grid_min:
            raise ConfigError(
                f"[judge] grid_max must be >= grid_min ({self.judge.grid_min:g}); "
                f"got {self.judge.grid_max:g}"
            )
        if not self.targets:
            raise ConfigError("targets must name at least one of " + ", ".join(target_names()))
        if not self.benchmark.mass_ratios and not self.benchmark.varying_mass:
            raise ConfigError("[benchmark] needs at least one mass ratio or varying_mass = true")
        if self.benchmark.realism and self.benchmark.plant != "flexible-link":
            raise ConfigError(
                '[benchmark] realism needs plant = "flexible-link" (the SPEC 11 rig wraps '
                f"the article's plant); got plant = {self.benchmark.plant!r}"
            )
        if not self.judge.substeps:
            raise ConfigError("[judge] substeps must list at least one substep count")
        full = {t: gain_space(t, self.gains.get(t)) for t in target_names()}
        object.__setattr__(self, "gains", full)
        for t in self.targets if self.continuation.eps else ():
            if not split_target(t)[1]:
                continue
            space = full[t]
            if EPS not in space.free:
                raise ConfigError(
                    f"[continuation] eps needs {EPS} free in [gains.{t}] (or eps = [] to tune "
                    f"{t} on its own)"
                )
            lo, hi = space.lower[space.free.index(EPS)], space.upper[space.free.index(EPS)]
            bad = [e for e in self.continuation.eps if not lo <= e <= hi]
            if bad:
                raise ConfigError(
                    f"[continuation] eps must lie in {t}'s eps box [{lo:g}, {hi:g}]; got {bad[0]:g}"
                )

    def to_dict(self) -> dict:
        """Plain JSON-able settings (stored in results and checkpoints)."""
        out = {"seed": self.seed, "targets": list(self.targets)}
        for name in SECTIONS:
            out[name] = {
                k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(getattr(self, name)).items()
            }
        out["gains"] = {
            t: {
                "free": list(g.free),
                "bounds": {n: [lo, hi] for n, lo, hi in zip(g.free, g.lower, g.upper, strict=True)},
                "initial": dict(zip(g.names, g.initial, strict=True)),
                "ratios": dict(g.ratios),
            }
            for t, g in self.gains.items()
        }
        return out


# ------------------------------------------------------------------------------ validation
def _check_value(where, key, value, meta):
    kind, choices = meta["kind"], meta["choices"]
    if callable(choices):  # e.g. the targets: controllers registered after import count too
        choices = choices()
    lo, hi, lo_open = meta["lo"], meta["hi"], meta["lo_open"]

    def rng():
        if lo is None:
            return ""
        show = (lambda x: f"{x:d}") if kind == "int" else (lambda x: f"{x:g}")
        return f" in {'(' if lo_open else '['}{show(lo)}, {show(hi)}]"

    def number(v, integer):
        ok_type = isinstance(v, int) if integer else isinstance(v, int | float)
        if isinstance(v, bool) or not ok_type or not math.isfinite(v):
            what = "an integer" if integer else "a finite number"
            raise ConfigError(f"{where} {key} must be {what}{rng()}; got {v!r}")
        if lo is not None and (v < lo or v > hi or (lo_open and v == lo)):
            what = "an integer" if integer else "a number"
            raise ConfigError(f"{where} {key} must be {what}{rng()}; got {v!r}")
        return int(v) if integer else float(v)

    if kind == "float":
        return number(value, False)
    if kind == "int":
        return number(value, True)
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{where} {key} must be true or false; got {value!r}")
        return value
    if kind == "str":
        if value not in choices:
            raise ConfigError(f"{where} {key} must be one of {', '.join(choices)}; got {value!r}")
        return value
    if kind == "floats":
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} {key} must be a list of numbers{rng()}; got {value!r}")
        return tuple(number(v, False) for v in value)
    if kind == "ints":
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} {key} must be a list of integers{rng()}; got {value!r}")
        return tuple(number(v, True) for v in value)
    if kind == "strs":
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where} {key} must be a list from {', '.join(choices)}")
        for v in value:
            if v not in choices:
                raise ConfigError(
                    f"{where} {key}: each must be one of {', '.join(choices)}; got {v!r}"
                )
        if len(set(value)) != len(value):
            raise ConfigError(f"{where} {key} must not repeat an entry; got {list(value)!r}")
        return tuple(value)
    raise AssertionError(kind)


def _section(cls, data, where):
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a table; got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; allowed: {', '.join(fields)}")
    values = {k: _check_value(where, k, v, fields[k].metadata) for k, v in data.items()}
    return cls(**values)


def gain_space(target: str, data: dict | None = None) -> GainSpace:
    """Validated per-target gain settings (``[gains.<target>]``: free, bounds, initial,
    ratios)."""
    where = f"[gains.{target}]"
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a table; got {data!r}")
    allowed = ("free", "bounds", "initial", "ratios")
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; allowed: {', '.join(allowed)}")
    names = GainSpace.default(target).names

    def check_names(key, items):
        for n in items:
            if n not in names:
                raise ConfigError(f"{where} {key}: unknown gain {n!r}; allowed: {', '.join(names)}")

    initial = data.get("initial", {})
    if not isinstance(initial, dict):
        raise ConfigError(f"{where} initial must be a table name = value; got {initial!r}")
    check_names("initial", initial)
    for n, v in initial.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
            raise ConfigError(f"{where} initial.{n} must be a finite number > 0; got {v!r}")
    free = data.get("free")
    if free is not None:
        if not isinstance(free, list | tuple) or not free:
            raise ConfigError(f"{where} free must be a non-empty list of gain names; got {free!r}")
        check_names("free", free)
        if len(set(free)) != len(free):
            raise ConfigError(f"{where} free must not repeat a gain; got {list(free)!r}")
    bounds = data.get("bounds", {})
    if not isinstance(bounds, dict):
        raise ConfigError(f"{where} bounds must be a table name = [lo, hi]; got {bounds!r}")
    check_names("bounds", bounds)
    for n, b in bounds.items():
        ok = (
            isinstance(b, list | tuple)
            and len(b) == 2
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in b)
            and all(math.isfinite(x) for x in b)
            and 0 < b[0] < b[1]
        )
        if not ok:
            raise ConfigError(f"{where} bounds.{n} must be [lo, hi] with 0 < lo < hi; got {b!r}")
        lo, _ = GAIN_RANGES.get(n, (0.0, False))
        if b[0] < lo:
            raise ConfigError(f"{where} bounds.{n}: lower bound must be >= {lo:g}")
    ratios = data.get("ratios")
    if ratios is not None:
        if not isinstance(ratios, dict) or not all(isinstance(o, str) for o in ratios.values()):
            raise ConfigError(
                f'{where} ratios must be a table gain = "other gain" ({{}}: none); got {ratios!r}'
            )
        check_names("ratios", ratios)
        check_names("ratios", ratios.values())
    try:
        return GainSpace.default(
            target,
            free=free,
            bounds={n: (float(b[0]), float(b[1])) for n, b in bounds.items()},
            initial={n: float(v) for n, v in initial.items()},
            ratios=None if ratios is None else dict(ratios),
        )
    except ValueError as exc:  # a ratio's gains (`GainSpace.default`)
        raise ConfigError(f"{where} {exc}") from None


SECTIONS = {
    "benchmark": BenchmarkConfig,
    "screen": ScreenConfig,
    "margin": MarginConfig,
    "search": SearchConfig,
    "polish": PolishConfig,
    "refine": RefineConfig,
    "continuation": ContinuationConfig,
    "baseline": BaselineConfig,
    "judge": JudgeConfig,
}


def config_from_dict(data: dict[str, Any]) -> TuneConfig:
    """A validated `TuneConfig` from a (TOML-shaped) dict; missing keys take the defaults."""
    if not isinstance(data, dict):
        raise ConfigError(f"config must be a table; got {data!r}")
    top = {f.name: f for f in dataclasses.fields(TuneConfig)}
    unknown = sorted(set(data) - set(top))
    if unknown:
        raise ConfigError(f"config: unknown key {unknown[0]!r}; allowed: {', '.join(top)}")
    kwargs = {}
    for key in ("seed", "targets"):
        if key in data:
            kwargs[key] = _check_value("config", key, data[key], top[key].metadata)
    for key, cls in SECTIONS.items():
        if key in data:
            kwargs[key] = _section(cls, data[key], f"[{key}]")
    if "gains" in data:
        gains = data["gains"]
        if not isinstance(gains, dict):
            raise ConfigError(f"[gains] must be a table of controllers; got {gains!r}")
        for c in gains:
            if c not in target_names():
                raise ConfigError(
                    f"[gains]: unknown target {c!r}; allowed: {', '.join(target_names())}"
                )
        kwargs["gains"] = dict(gains)
    return TuneConfig(**kwargs)


def load_config(path: str | None = None, overrides: dict | None = None) -> TuneConfig:
    """Defaults, then the TOML file (if any), then ``overrides`` ({"search": {"steps": 5}, ...})."""
    data: dict = {}
    if path is not None:
        try:
            with open(path, "rb") as f:
                data = tomllib.load(f)
        except FileNotFoundError:
            raise ConfigError(f"--config: no such file {path!r}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"--config {path}: not valid TOML ({exc})") from None
    for key, value in (overrides or {}).items():
        if isinstance(value, dict):
            data[key] = {**data.get(key, {}), **value}
        else:
            data[key] = value
    return config_from_dict(data)
