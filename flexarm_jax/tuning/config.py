"""Settings of a robust tuning run, with TOML loading and validation.

Every setting has a default (the SPEC 10 benchmark, `make tune`'s budget); a TOML file given
with ``--config`` overrides any subset. Unknown keys, wrong types and out-of-range values raise
`ConfigError` naming the key (``[section] key``) and the allowed values.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import tomllib

from ..controllers import CONTROLLERS, GAIN_RANGES, make_controller

AGGREGATIONS = ("mean", "max", "softmax", "cvar")
SEARCH_FRICTION = ("smooth", "exact", "off")
SEARCH_SIGNS = ("smooth", "surrogate")

# Default search box for each gain (absolute values; log-space optimisation keeps them > 0).
DEFAULT_BOUNDS = {
    "kp": (0.01, 50.0),
    "ki": (0.01, 200.0),
    "kd": (1e-3, 10.0),
    "wq": (1.0, 400.0),
    "wc": (0.1, 60.0),
    "wo": (1.0, 400.0),
    "bhat": (0.5, 2000.0),
    "eta": (0.05, 100.0),
    "lam": (1e-5, 1.0),
    "lam2": (1e-5, 1.0),
    "kappa0": (1e-4, 100.0),
}
# Gains that the default SM-ADRC law (eq. 24) does not use: frozen unless asked for.
UNUSED_BY_DEFAULT = {"sm-adrc": ("lam2", "kappa0")}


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
    sine: bool = _f(False, kind="bool", doc="also the sine-disturbance scenario at ratio 1")
    vmax: float = _f(10.0, 0.0, 1e6, lo_open=True, doc="voltage limit, V")
    substeps: int = _f(5, 1, 1000, kind="int", doc="plant substeps per 1 ms while tuning")


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
    """Per-run loss = iae_bounded + weights x penalties; runs aggregated per gain set."""

    aggregation: str = _f("softmax", kind="str", choices=AGGREGATIONS)
    temperature: float = _f(0.005, 0.0, 1e3, lo_open=True, doc="soft-max temperature, rad s")
    cvar_alpha: float = _f(0.34, 0.0, 1.0, lo_open=True, doc="CVaR: worst fraction of runs")
    rms_voltage: float = _f(0.0, 0.0, 1e3, doc="weight of RMS voltage, rad s / V")
    time_saturated: float = _f(0.0, 0.0, 1e3, doc="weight of time at the limit, rad s / s")
    tv_u: float = _f(0.0, 0.0, 1e3, doc="weight of total variation of u, rad s / rad")
    error_bound: float = _f(10.0, 0.0, 1e3, lo_open=True, doc="B of B tanh(|e|/B), rad")


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """Multi-start Adam on log-gains with the smoothed model."""

    steps: int = _f(80, 1, 100000, kind="int")
    starts: int = _f(8, 1, 4096, kind="int")
    learning_rate: float = _f(0.2, 0.0, 10.0, lo_open=True, doc="Adam step, log-gain units")
    final_learning_rate: float = _f(0.02, 0.0, 10.0, lo_open=True)
    clip_norm: float = _f(1.0, 0.0, 1e6, lo_open=True, doc="gradient clipping (global norm)")
    eps_start: float = _f(0.1, 0.0, 1e3, lo_open=True, doc="tanh width at step 0, rad/s")
    eps_end: float = _f(1e-3, 0.0, 1e3, lo_open=True, doc="tanh width at the last step")
    eps_stages: int = _f(8, 1, 100000, kind="int", doc="eps is constant within each stage")
    friction: str = _f("smooth", kind="str", choices=SEARCH_FRICTION)
    sign: str = _f("smooth", kind="str", choices=SEARCH_SIGNS, doc="SM-ADRC sign while searching")
    init_spread: float = _f(0.5, 0.0, 5.0, doc="std of random starts around the initial gains, log")
    eval_every: int = _f(10, 1, 100000, kind="int", doc="steps between exact evaluations")
    reject_tol: float = _f(0.1, 0.0, 1e6, doc="reject a step if the loss rises by this fraction")
    reject_divergence: bool = _f(False, kind="bool", doc="reject a step that makes a run diverge")
    max_step_scale: float = _f(
        1.0, 1.0, 1e3, doc="step factor grows x1.25 per accepted step to this"
    )
    screen: int = _f(64, 0, 100000, kind="int", doc="candidates scored to pick the starts; 0: none")
    pool: int = _f(8, 1, 4096, kind="int", doc="best gain sets re-scored in float64 at the end")


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """Gradient-free baseline (CMA-ES, pycma) on the exact objective, same number of runs."""

    enabled: bool = _f(True, kind="bool")
    popsize: int = _f(8, 2, 4096, kind="int")
    sigma0: float = _f(0.5, 0.0, 10.0, lo_open=True, doc="initial step, log-gain units")


@dataclasses.dataclass(frozen=True)
class VerifyConfig:
    """Exact float64 re-simulation of the final gains."""

    substeps: int = _f(10, 1, 1000, kind="int")
    grid_points: int = _f(64, 2, 100000, kind="int")
    grid_min: float = _f(0.1, 0.0, 1e3, lo_open=True)
    grid_max: float = _f(18.0, 0.0, 1e3, lo_open=True)


@dataclasses.dataclass(frozen=True)
class GainConfig:
    """Per controller: which gains are tuned, their box, and initial/frozen values."""

    free: tuple
    bounds: dict
    initial: dict


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    seed: int = _f(0, 0, 2**31 - 1, kind="int")
    controllers: tuple = _f(tuple(CONTROLLERS), kind="strs", choices=tuple(CONTROLLERS))
    benchmark: BenchmarkConfig = dataclasses.field(default_factory=BenchmarkConfig)
    objective: ObjectiveConfig = dataclasses.field(default_factory=ObjectiveConfig)
    search: SearchConfig = dataclasses.field(default_factory=SearchConfig)
    baseline: BaselineConfig = dataclasses.field(default_factory=BaselineConfig)
    verify: VerifyConfig = dataclasses.field(default_factory=VerifyConfig)
    gains: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.verify.grid_max < self.verify.grid_min:
            raise ConfigError(
                f"[verify] grid_max must be >= grid_min ({self.verify.grid_min:g}); "
                f"got {self.verify.grid_max:g}"
            )
        if not self.controllers:
            raise ConfigError("controllers must name at least one of " + ", ".join(CONTROLLERS))
        if not self.benchmark.mass_ratios and not self.benchmark.varying_mass:
            raise ConfigError("[benchmark] needs at least one mass ratio or varying_mass = true")
        full = {c: gain_config(c, self.gains.get(c)) for c in CONTROLLERS}
        object.__setattr__(self, "gains", full)

    def to_dict(self) -> dict:
        """Plain JSON-able settings (stored in results and checkpoints)."""
        out = {"seed": self.seed, "controllers": list(self.controllers)}
        for name in ("benchmark", "objective", "search", "baseline", "verify"):
            out[name] = {
                k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(getattr(self, name)).items()
            }
        out["gains"] = {
            c: {
                "free": list(g.free),
                "bounds": {k: list(v) for k, v in g.bounds.items()},
                "initial": dict(g.initial),
            }
            for c, g in self.gains.items()
        }
        return out


# ------------------------------------------------------------------------------ validation
def _check_value(where, key, value, meta):
    kind, choices = meta["kind"], meta["choices"]
    lo, hi, lo_open = meta["lo"], meta["hi"], meta["lo_open"]

    def rng():
        if lo is None:
            return ""
        return f" in {'(' if lo_open else '['}{lo:g}, {hi:g}]"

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


def gain_config(controller: str, data: dict | None = None) -> GainConfig:
    """Validated per-controller gain settings (``[gains.<controller>]``)."""
    where = f"[gains.{controller}]"
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a table; got {data!r}")
    unknown = sorted(set(data) - {"free", "bounds", "initial"})
    if unknown:
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; allowed: free, bounds, initial")
    names = make_controller(controller).gain_names
    defaults = dict(make_controller(controller).default_gains()._asdict())

    def check_names(key, items):
        for n in items:
            if n not in names:
                raise ConfigError(f"{where} {key}: unknown gain {n!r}; allowed: {', '.join(names)}")

    initial = dict(defaults)
    raw_initial = data.get("initial", {})
    if not isinstance(raw_initial, dict):
        raise ConfigError(f"{where} initial must be a table name = value; got {raw_initial!r}")
    check_names("initial", raw_initial)
    for n, v in raw_initial.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
            raise ConfigError(f"{where} initial.{n} must be a finite number > 0; got {v!r}")
        initial[n] = float(v)

    unused = UNUSED_BY_DEFAULT.get(controller, ())
    free = data.get("free", [n for n in names if n not in unused])
    if not isinstance(free, list | tuple) or not free:
        raise ConfigError(f"{where} free must be a non-empty list of gain names; got {free!r}")
    check_names("free", free)
    if len(set(free)) != len(free):
        raise ConfigError(f"{where} free must not repeat a gain; got {list(free)!r}")
    free = tuple(n for n in names if n in free)  # canonical order

    bounds = {n: DEFAULT_BOUNDS[n] for n in free}
    raw_bounds = data.get("bounds", {})
    if not isinstance(raw_bounds, dict):
        raise ConfigError(f"{where} bounds must be a table name = [lo, hi]; got {raw_bounds!r}")
    check_names("bounds", raw_bounds)
    for n, b in raw_bounds.items():
        ok = (
            isinstance(b, list | tuple)
            and len(b) == 2
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in b)
            and all(math.isfinite(x) for x in b)
            and 0 < b[0] < b[1]
        )
        if not ok:
            raise ConfigError(f"{where} bounds.{n} must be [lo, hi] with 0 < lo < hi; got {b!r}")
        if n in free:
            bounds[n] = (float(b[0]), float(b[1]))
    for n in free:
        lo, _ = GAIN_RANGES.get(n, (0.0, False))
        if bounds[n][0] < lo:
            raise ConfigError(f"{where} bounds.{n}: lower bound must be >= {lo:g}")
    return GainConfig(free=free, bounds=bounds, initial=initial)


SECTIONS = {
    "benchmark": BenchmarkConfig,
    "objective": ObjectiveConfig,
    "search": SearchConfig,
    "baseline": BaselineConfig,
    "verify": VerifyConfig,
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
    for key in ("seed", "controllers"):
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
            if c not in CONTROLLERS:
                raise ConfigError(
                    f"[gains]: unknown controller {c!r}; allowed: {', '.join(CONTROLLERS)}"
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
