"""Settings of a tuning run: the sections of `default.toml`, validated.

The defaults live in one place, the package's ``default.toml`` (``optimize/default.toml`` is
the same file); a TOML file given with ``--config`` overrides any subset. Unknown keys, wrong
types and out-of-range values raise `ConfigError` naming the key (``[section] key``) and what
is allowed.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import math
import tomllib
from typing import Any

from ..controllers import GAIN_RANGES
from ..plant import PLANTS, make_plant
from ..realism import EFFECTS as REALISM_EFFECTS
from ..realism import check_base
from ..settings import ConfigError, check_value, section, setting
from .targets import EPS, GainSpace, split_target, target_names

REALISM_CHOICES = (*REALISM_EFFECTS, "rig")


@dataclasses.dataclass(frozen=True)
class BenchmarkConfig:
    """The runs a gain set is scored on: `tracking` at each mass ratio, plus `varying-mass`."""

    duration: float = setting("float", 0.0, 600.0, lo_open=True)
    mass_ratios: tuple = setting("floats", 1e-3, 1e3, lo_open=True)
    varying_mass: bool = setting("bool")
    vmax: float = setting("float", 0.0, 1e6, lo_open=True)
    realism: tuple = setting("strs", choices=REALISM_CHOICES)
    realism_seeds: int = setting("int", 1, 64)
    plant: str = setting("str", choices=lambda: tuple(PLANTS))  # plants registered later count


@dataclasses.dataclass(frozen=True)
class ScreenConfig:
    candidates: int = setting("int", 1, 10**7)
    substeps: int = setting("int", 1, 1000)
    second_round: float = setting("float", 0.0, 1.0, lo_open=True)
    keep: int = setting("int", 1, 100000)


@dataclasses.dataclass(frozen=True)
class MarginConfig:
    copies: int = setting("int", 0, 1000)
    spread: float = setting("float", 0.0, 0.9)
    substeps: int = setting("int", 1, 1000)


@dataclasses.dataclass(frozen=True)
class PolishConfig:
    starts: int = setting("int", 1, 4096)
    steps: int = setting("int", 0, 100000)
    copies: int = setting("int", 1, 4096)
    sigma: float = setting("float", 0.0, 2.0)
    eps: float = setting("float", 0.0, 10.0, lo_open=True)
    radius: float = setting("float", 0.0, 5.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    runs: int = setting("int", 0, 10**9)
    starts: int = setting("int", 1, 64)
    popsize: int = setting("int", 2, 4096)
    sigma0: float = setting("float", 0.0, 10.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    steps: int = setting("int", 0, 100000)
    radius: float = setting("float", 0.0, 5.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class ContinuationConfig:
    eps: tuple = setting("floats", 0.0, 10.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class RequirementsConfig:
    """What a deployable gain set holds (docs/benchmark.md#deployability-requirements); an
    empty list (or gain_error = 0) turns an item off."""

    loop_gain: tuple = setting("floats", 0.0, 100.0, lo_open=True)
    loop_delay: tuple = setting("ints", 1, 100)
    delay_samples: tuple = setting("ints", 1, 100)
    stiffness: tuple = setting("floats", 0.0, 10.0, lo_open=True)
    gain_error: float = setting("float", 0.0, 0.5)
    modal: tuple = setting("floats", 0.0, 10.0)
    safety: float = setting("float", 0.0, 1.0)
    report: bool = setting("bool")

    @property
    def active(self) -> bool:
        cases = self.loop_gain or self.loop_delay or self.delay_samples or self.stiffness
        return bool(cases or self.modal)

    @property
    def any(self) -> bool:
        return self.active or self.gain_error > 0


@dataclasses.dataclass(frozen=True)
class JudgeConfig:
    pool: int = setting("int", 1, 4096)
    substeps: tuple = setting("ints", 1, 10000)
    grid_points: int = setting("int", 0, 100000)


SECTIONS = {
    "benchmark": BenchmarkConfig,
    "screen": ScreenConfig,
    "margin": MarginConfig,
    "polish": PolishConfig,
    "search": SearchConfig,
    "refine": RefineConfig,
    "continuation": ContinuationConfig,
    "judge": JudgeConfig,
    "requirements": RequirementsConfig,
}
TOP_LEVEL = {
    "seed": {"kind": "int", "lo": 0, "hi": 2**31 - 1, "lo_open": False, "choices": None},
    "targets": {"kind": "strs", "lo": None, "hi": None, "lo_open": False, "choices": target_names},
}


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    seed: int
    targets: tuple
    benchmark: BenchmarkConfig
    screen: ScreenConfig
    margin: MarginConfig
    polish: PolishConfig
    search: SearchConfig
    refine: RefineConfig
    continuation: ContinuationConfig
    judge: JudgeConfig
    requirements: RequirementsConfig
    gains: dict  # target -> GainSpace (every target, defaults where not given)

    def __post_init__(self):
        if not self.targets:
            raise ConfigError("targets must name at least one of " + ", ".join(target_names()))
        if not self.benchmark.mass_ratios and not self.benchmark.varying_mass:
            raise ConfigError("[benchmark] needs at least one mass ratio or varying_mass = true")
        if self.benchmark.realism or self.requirements.active:
            try:  # the realism options wrap plants with the article's motor and link fields
                check_base(make_plant(self.benchmark.plant))
            except ValueError as exc:
                raise ConfigError(f"[benchmark] plant: {exc}") from None
        if not self.judge.substeps:
            raise ConfigError("[judge] substeps must list at least one substep count")
        modal = self.requirements.modal
        if modal and not (len(modal) == 2 and modal[0] > 0 and modal[1] in (1, 2, 3, 4)):
            raise ConfigError(
                "[requirements] modal must be [] (off) or [beam mass > 0 kg, modes 1-4]; "
                f"got {list(modal)!r}"
            )
        if not self.continuation.eps:
            raise ConfigError("[continuation] eps must list at least one layer width")
        for t in self.targets:
            space = self.gains[t]
            if not split_target(t)[1]:
                continue
            if EPS not in space.free:
                raise ConfigError(f"[gains.{t}] free must include {EPS} (the tuned layer width)")
            lo, hi = space.lower[space.free.index(EPS)], space.upper[space.free.index(EPS)]
            bad = [e for e in self.continuation.eps if not lo <= e <= hi]
            if bad:
                raise ConfigError(
                    f"[continuation] eps must lie in {t}'s eps box [{lo:g}, {hi:g}]; got {bad[0]:g}"
                )

    @property
    def grid_range(self) -> tuple[float, float]:
        """The judge's mass-ratio grid: the benchmark's range of tip-mass ratios."""
        ratios = self.benchmark.mass_ratios or (1.0,)
        return min(ratios), max(ratios)

    def to_dict(self) -> dict:
        """Plain JSON-able settings (stored in results and checkpoints)."""
        out: dict[str, Any] = {"seed": self.seed, "targets": list(self.targets)}
        for name in SECTIONS:
            out[name] = {
                k: list(v) if isinstance(v, tuple) else v
                for k, v in dataclasses.asdict(getattr(self, name)).items()
            }
        out["gains"] = {t: g.to_dict() for t, g in self.gains.items()}
        return out


def gain_space(target: str, data: dict | None = None) -> GainSpace:
    """Validated per-target gain settings (``[gains.<target>]``: free, bounds, initial,
    ratios)."""
    where = f"[gains.{target}]"
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a table; got {data!r}")
    unknown = sorted(set(data) - {"free", "bounds", "initial", "ratios"})
    if unknown:
        raise ConfigError(
            f"{where}: unknown key {unknown[0]!r}; allowed: free, bounds, initial, ratios"
        )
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
        if b[0] < GAIN_RANGES.get(n, (0.0, False))[0]:
            raise ConfigError(f"{where} bounds.{n}: lower bound must be >= {GAIN_RANGES[n][0]:g}")
    ratios = data.get("ratios")
    if ratios is not None:
        if not isinstance(ratios, dict) or not all(isinstance(o, str) for o in ratios.values()):
            raise ConfigError(
                f'{where} ratios must be a table gain = "other gain" ({{}}: none); got {ratios!r}'
            )
        check_names("ratios", [*ratios, *ratios.values()])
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


@functools.cache
def default_settings() -> dict:
    """The defaults: the package's default.toml, parsed."""
    text = importlib.resources.files(__package__).joinpath("default.toml").read_text()
    return tomllib.loads(text)


def config_from_dict(data: dict[str, Any]) -> TuneConfig:
    """A validated `TuneConfig` from a (TOML-shaped) dict; missing keys take the defaults."""
    if not isinstance(data, dict):
        raise ConfigError(f"config must be a table; got {data!r}")
    allowed = (*TOP_LEVEL, *SECTIONS, "gains")
    unknown = sorted(set(data) - set(allowed))
    if unknown:
        raise ConfigError(f"config: unknown key {unknown[0]!r}; allowed: {', '.join(allowed)}")
    merged = dict(default_settings())
    for key, value in data.items():
        section_keys = key in SECTIONS and isinstance(value, dict)
        merged[key] = {**merged[key], **value} if section_keys else value
    kwargs = {k: check_value("config", k, merged[k], meta) for k, meta in TOP_LEVEL.items()}
    kwargs |= {k: section(cls, merged[k], f"[{k}]") for k, cls in SECTIONS.items()}
    gains = merged.get("gains", {})
    if not isinstance(gains, dict):
        raise ConfigError(f"[gains] must be a table of targets; got {gains!r}")
    unknown = sorted(set(gains) - set(target_names()))
    if unknown:
        raise ConfigError(
            f"[gains]: unknown target {unknown[0]!r}; allowed: {', '.join(target_names())}"
        )
    kwargs["gains"] = {t: gain_space(t, gains.get(t)) for t in target_names()}
    return TuneConfig(**kwargs)


NO_REQUIREMENTS = {"gain_error": 0.0} | {
    k: [] for k in ("loop_gain", "loop_delay", "delay_samples", "stiffness", "modal")
}


def requirements_at_level(level: float) -> dict:
    """The ``[requirements]`` of the one-parameter ladder: at level l, loop gain x[1/(1+l),
    1+l], loop delay ceil(2 l) samples, stiffness +-10 l %, and one sample of voltage delay
    and 1 % gain errors at every l > 0; l = 1 is the default set, l = 0 the ideal model."""
    if not (isinstance(level, int | float) and math.isfinite(level) and level >= 0):
        raise ConfigError(f"requirement level must be a finite number >= 0; got {level!r}")
    if level == 0:
        return dict(NO_REQUIREMENTS)
    return {
        "loop_gain": [1.0 / (1.0 + level), 1.0 + level],
        "loop_delay": [math.ceil(2 * level)],
        "delay_samples": [1],
        "stiffness": [1.0 - 0.1 * level, 1.0 + 0.1 * level],
        "gain_error": 0.01,
    }


def load_config(path: str | None = None, overrides: dict | None = None) -> TuneConfig:
    """Defaults, then the TOML file (if any), then ``overrides`` ({"polish": {"steps": 5}})."""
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
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    return config_from_dict(data)
