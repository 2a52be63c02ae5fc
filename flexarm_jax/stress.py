"""`flexarm stress`: which gains survive realistic sensors, delay and plant mismatch (SPEC 11).

For each controller and gain set (the paper gains and the tuned gains of ``results/tune``), the
worst IAE over the SPEC 10 benchmark (`tracking` at mass ratios 0.1, 0.3, 1, 4, 18 and
`varying-mass`; 10 V, exact friction, exact sign, float64; the worse of S = 50 and S = 100)
under each SPEC 11 effect alone at each of its stress levels and under the combined realistic
rig (`realism.RIG`), plus the nominal model for reference. All the runs of one controller and
substep count are one batched, device-sharded simulation (the plant, its noise key, the
scenario, the mass ratio and the gains are all per-run leaves), computed in fixed-size chunks
with a progress line after each.

Noise: run r of the benchmark with seed s draws stream r of seed s, the same for every
controller and gain set (common random numbers); with ``seeds`` > 1 the worst seed counts.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import sharding
from .controllers import CONTROLLERS, make_controller
from .errors import ValidationError
from .params import SimConfig
from .realism import EFFECTS, RIG, Variant, realism_variants, realistic_plant, stack_plants
from .scenarios import stack_scenarios
from .simulate import _simulate

STRESS_CONTROLLERS = ("pid", "pid-dob", "adrc", "sm-adrc")
DEFAULT_TUNED_DIR = os.path.join("results", "tune")
BENCHMARK_MASS_RATIOS = (0.1, 0.3, 1.0, 4.0, 18.0)
BENCHMARK_VMAX = 10.0  # V, SPEC 10
JUDGE_SUBSTEPS = (50, 100)
CHUNK = 128  # runs per compiled chunk (a multiple of 16 and of the device count)


class GainSet(NamedTuple):
    controller: str
    label: str  # "paper" or "tuned"
    gains: dict
    source: str


class BenchmarkRun(NamedTuple):
    scenario: str
    mass_ratio: float

    @property
    def label(self) -> str:
        if self.scenario == "tracking":
            return f"tracking m={self.mass_ratio:g}"
        return self.scenario


def benchmark_runs() -> list[BenchmarkRun]:
    """SPEC 10: `tracking` at each benchmark mass ratio, then `varying-mass`."""
    return [BenchmarkRun("tracking", m) for m in BENCHMARK_MASS_RATIOS] + [
        BenchmarkRun("varying-mass", 1.0)
    ]


def parse_substeps(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        values = ()
    if not values or any(v < 1 for v in values):
        raise ValidationError(
            f"--substeps must be a comma-separated list of integers >= 1; got {text!r}"
        )
    return tuple(dict.fromkeys(values))


def load_gain_sets(controllers: Sequence[str], tuned_dir: str | None) -> list[GainSet]:
    """The paper gains of each controller and, from ``tuned_dir/tuned_<name>.json`` (its
    ``"gains"`` dict) where that file exists, the tuned gains."""
    out = []
    for name in controllers:
        name = name.strip()
        if name not in CONTROLLERS:
            raise ValidationError(f"--controllers: {name!r} is not one of {', '.join(CONTROLLERS)}")
        ctrl = make_controller(name)
        out.append(GainSet(name, "paper", ctrl.default_gains()._asdict(), "SPEC 1"))
        if tuned_dir is None:
            continue
        if not os.path.isdir(tuned_dir):
            raise ValidationError(f"--tuned: {tuned_dir!r} is not a directory")
        path = os.path.join(tuned_dir, f"tuned_{name}.json")
        if not os.path.exists(path):
            continue
        try:
            with open(path) as f:
                gains = json.load(f)["gains"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValidationError(f"--tuned: {path} has no readable 'gains' dict ({exc})") from None
        known = {k: float(v) for k, v in gains.items() if k in ctrl.gain_names}
        gains = ctrl.make_gains(known)
        ctrl.check_gains(gains, 1e-3)
        out.append(GainSet(name, "tuned", gains._asdict(), path))
    return out


def _has_noise(variant: Variant) -> bool:
    return float(variant.options.get("gauge_noise", 0.0)) > 0


def _plan(variants, seeds, runs):
    """(plant entries, index): one plant per (variant, seed, run); deterministic variants
    need only the first seed."""
    plants, index = [], []
    for vi, v in enumerate(variants):
        for s in seeds if _has_noise(v) else seeds[:1]:
            for ri, _ in enumerate(runs):
                plants.append(realistic_plant(seed=s, stream=ri, **v.options))
                index.append((vi, s, ri))
    return plants, index


def _chunk_fn(config: SimConfig, mesh):
    def run(shared, batched):
        (controller,) = shared
        gains, scen, ratio, plant = batched

        def one(g, sc, m, pl):
            return _simulate(controller, g, sc, m, pl, config, False).metrics

        return jax.vmap(one)(gains, scen, ratio, plant)

    return sharding.batch_jit(run, mesh)


def _evaluate(controller, gains_rows, scen, ratios, plants, config, mesh, log, label):
    """Metrics (iae, diverged; NumPy, shape (N,)) of N runs, in chunks of `CHUNK`."""
    n = len(ratios)
    n_dev = sharding.mesh_size(mesh)
    size = sharding.round_up(min(CHUNK, n), 16 * n_dev)
    fn = _chunk_fn(config, mesh)
    dtype = jax.dtypes.canonicalize_dtype(jnp.float64)
    shared = sharding.put_replicated(sharding.host_leaves((controller,)), mesh)
    iae, diverged = np.empty(n), np.empty(n, bool)
    t0 = time.perf_counter()
    for start in range(0, n, size):
        stop = min(start + size, n)
        idx = np.arange(start, start + size)
        idx[stop - start :] = stop - 1  # pad by repeating the last run

        def take(x, idx=idx):
            arr = np.asarray(x)[idx]
            return arr.astype(dtype) if arr.dtype.kind == "f" else arr

        batched = (
            jax.tree.map(take, gains_rows),
            jax.tree.map(take, scen),
            take(ratios),
            jax.tree.map(take, plants),
        )
        out = sharding.to_host(fn(shared, sharding.put_batched(batched, mesh)))
        iae[start:stop] = out.iae[: stop - start]
        diverged[start:stop] = out.diverged[: stop - start]
        elapsed = time.perf_counter() - t0
        eta = elapsed / stop * (n - stop)
        log(f"stress: {label}: {stop}/{n} runs, {elapsed:.0f} s, ETA {eta:.0f} s")
    return iae, diverged


def run_stress(
    gain_sets: Sequence[GainSet],
    *,
    effects: Sequence[str] = (*EFFECTS, "rig"),
    seeds: Sequence[int] = (0,),
    substeps: Sequence[int] = JUDGE_SUBSTEPS,
    duration: float = 15.0,
    float64: bool = True,
    mesh="auto",
    log: Callable[[str], None] = print,
    tuned_dir: str | None = None,
) -> dict:
    """The stress result (plain JSON-able dict): settings, and one row per controller, gain
    set, effect and level with its worst IAE (over the benchmark runs, seeds and substep
    counts), whether any run diverged, and which."""
    if not gain_sets:
        raise ValidationError("stress needs at least one controller")
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise ValidationError("stress needs at least one seed")
    variants = realism_variants(effects)
    runs = benchmark_runs()
    t_start = time.perf_counter()
    ctx = jax.enable_x64(True) if float64 else _nullcontext()
    rows = []
    n_runs = 0
    with ctx:
        mesh = sharding.resolve_mesh(mesh)
        plants, index = _plan(variants, seeds, runs)
        stacked = stack_plants(plants)
        scen_all = stack_scenarios([r.scenario for r in runs], duration)
        by_controller: dict[str, list[GainSet]] = {}
        for gs in gain_sets:
            by_controller.setdefault(gs.controller, []).append(gs)
        for name, sets in by_controller.items():
            controller = make_controller(name)
            n_p = len(plants)
            # run layout: gain set-major, then plant entry (variant, seed, run)
            set_idx = np.repeat(np.arange(len(sets)), n_p)
            plant_idx = np.tile(np.arange(n_p), len(sets))
            run_idx = np.array([index[p][2] for p in plant_idx], int)
            gains_rows = {
                k: np.array([sets[i].gains[k] for i in set_idx], float)
                for k in controller.gain_names
            }
            gains_rows = controller.gains_type(**gains_rows)
            scen = jax.tree.map(lambda x, r=run_idx: np.asarray(x)[r], scen_all)
            ratios = np.array([runs[r].mass_ratio for r in run_idx], float)
            plant_rows = jax.tree.map(lambda x, p=plant_idx: np.asarray(x)[p], stacked)
            per_s = {}
            for s in substeps:
                config = SimConfig(substeps=s, friction="exact", vmax=BENCHMARK_VMAX)
                label = f"{name} S={s}"
                per_s[s] = _evaluate(
                    controller, gains_rows, scen, ratios, plant_rows, config, mesh, log, label
                )
                n_runs += len(ratios)
            rows.extend(_rows(name, sets, variants, index, runs, set_idx, plant_idx, per_s))
    wall = time.perf_counter() - t_start
    return {
        "settings": {
            "benchmark": [r.label for r in runs],
            "vmax": BENCHMARK_VMAX,
            "friction": "exact",
            "sign": "exact",
            "substeps": list(substeps),
            "float64": bool(float64),
            "duration": duration,
            "seeds": seeds,
            "effects": list(effects),
            "rig": dict(RIG),
            "tuned_dir": tuned_dir,
            "gain_sets": [gs._asdict() for gs in gain_sets],
            "judge": bool(float64 and tuple(substeps) == JUDGE_SUBSTEPS and duration == 15.0),
        },
        "rows": rows,
        "runs": n_runs,
        "wall_s": wall,
        "devices": sharding.describe(mesh),
    }


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _rows(name, sets, variants, index, runs, set_idx, plant_idx, per_s):
    rows = []
    for si, gs in enumerate(sets):
        for vi, v in enumerate(variants):
            sel = np.flatnonzero((set_idx == si) & np.array([index[p][0] == vi for p in plant_idx]))
            worst_per_s, bad = {}, []
            for s, (iae, div) in per_s.items():
                worst_per_s[str(s)] = float(np.max(iae[sel]))
                for j in sel[div[sel]]:
                    _, seed, r = index[plant_idx[j]]
                    bad.append(f"{runs[r].label} (S={s}, seed {seed})")
            rows.append(
                {
                    "controller": name,
                    "gain_set": gs.label,
                    "effect": v.effect,
                    "level": v.level,
                    "label": v.label,
                    "options": {k: float(x) for k, x in v.options.items()},
                    "worst_iae": max(worst_per_s.values()),
                    "worst_iae_per_substeps": worst_per_s,
                    "diverged": bool(bad),
                    "diverged_runs": bad,
                }
            )
    return rows


# ------------------------------------------------------------------------------ reporting
def controller_label(name: str) -> str:
    return CONTROLLERS[name].label or name


def _cell(row) -> str:
    if row is None:
        return "-"
    if row["diverged"]:
        return f"**DIV** ({len(row['diverged_runs'])})"
    return f"{row['worst_iae']:.3g}"


def _columns(result):
    """(effect, level, label) of every setting, in run order."""
    seen = {}
    for r in result["rows"]:
        seen.setdefault((r["effect"], r["level"]), r["label"])
    return [(e, lv, lab) for (e, lv), lab in seen.items()]


def _short(effect, level) -> str:
    if effect == "nominal":
        return "nominal"
    if effect == "rig":
        return "rig"
    names = {
        "encoder_counts": "enc",
        "gauge_noise": "noise",
        "delay_samples": "delay",
        "stiffness_scale": "c x",
        "inertia_scale": "J x",
        "friction_scale": "Fc x",
    }
    return f"{names[effect]} {level:g}"


def stress_table(result) -> str:
    """Markdown: one row per controller and gain set, one column per effect level."""
    cols = _columns(result)
    lookup = {(r["controller"], r["gain_set"], r["effect"], r["level"]): r for r in result["rows"]}
    sets = list(dict.fromkeys((r["controller"], r["gain_set"]) for r in result["rows"]))
    head = "| controller | gains | " + " | ".join(_short(e, lv) for e, lv, _ in cols) + " |"
    lines = [head, "|---|---|" + "---:|" * len(cols)]
    for c, g in sets:
        cells = [_cell(lookup.get((c, g, e, lv))) for e, lv, _ in cols]
        lines.append(f"| {controller_label(c)} | {g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def survival(result) -> dict:
    """Per (controller, gain set): the settings it diverges under, and whether it survives
    every single effect at every level and the rig."""
    out = {}
    for r in result["rows"]:
        key = f"{r['controller']}/{r['gain_set']}"
        entry = out.setdefault(key, {"failed": [], "rig": None, "nominal": None})
        if r["effect"] == "rig":
            entry["rig"] = not r["diverged"]
        if r["effect"] == "nominal":
            entry["nominal"] = r["worst_iae"]
        if r["diverged"]:
            entry["failed"].append(_short(r["effect"], r["level"]))
    for entry in out.values():
        entry["survives_all"] = not entry["failed"]
    return out


def survival_text(result) -> str:
    lines = []
    for key, s in survival(result).items():
        c, g = key.split("/")
        who = f"{controller_label(c)}, {g} gains"
        if s["survives_all"]:
            lines.append(f"- {who}: survives every setting (no run diverges).")
            continue
        rig = "survives" if s["rig"] else "does not survive" if s["rig"] is not None else "-"
        lines.append(f"- {who}: diverges under {', '.join(s['failed'])}; {rig} the realistic rig.")
    return "\n".join(lines)


def finite(x) -> bool:
    return x is not None and math.isfinite(x)


def plot_stress(result, path):
    from .stress_report import plot_stress as _plot

    return _plot(result, path)


def write_doc(result, path, plot, command):
    from .stress_report import write_doc as _write

    return _write(result, path, plot, command)
