"""The run layout (cases, variants, jobs) and the batched runs: every job sharing a
`SimConfig` is one vmapped scan of a `MultiController` on `scenarios.stack_scenarios`."""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

from .article import ARTICLE_TABLE3, CONTROLLER_ORDER, article_ratios

# --------------------------------------------------------------------------- run layout
CASES = (
    ("tracking", 1.0),
    ("tracking", 0.1),
    ("tracking", 4.0),
    ("sine", 1.0),
    ("varying-mass", 1.0),
)
CONTROLLER_RUNS = (
    ("pid", "none"),
    ("pid-dob", "none"),
    ("adrc", "none"),
    ("sm-adrc", "exact"),
    ("sm-adrc", "smooth"),
)
SIGN_LAWS = ("exact", "smooth")
PRESET_NAMES = ("paper", "realistic")
PRESET_VMAX = {"paper": None, "realistic": 10.0}
STEADY_WINDOW = 2.0  # s: the last STEADY_WINDOW seconds of a run are its "steady state"


def mass_key(ratio: float) -> str:
    return f"{ratio:g}"


@dataclasses.dataclass(frozen=True)
class Variant:
    """One set of modelling assumptions (docs/model.md marks each assumed choice); baseline = the
    defaults.

    ``affects``: the controllers whose runs change under it (the others reuse the baseline).
    """

    name: str
    label: str
    gear_ratio: float = 50.0
    surface: str = "eta_e1_plus_e2"
    wq: float = 40.0
    inner_loop: str = "pd"
    substeps: int = 1
    ts: float = 1e-3
    affects: tuple[str, ...] = CONTROLLER_ORDER


VARIANTS = (
    Variant("baseline", "defaults: n = 50, s = eta e1 + e2, wq = 40 rad/s, PD inner loop, S = 1"),
    Variant("n20", "gear ratio n = 20", gear_ratio=20.0),
    Variant("n100", "gear ratio n = 100", gear_ratio=100.0),
    Variant(
        "surface-text",
        "surface s = e1 + eta e2 (the article's text)",
        surface="e1_plus_eta_e2",
        affects=("sm-adrc",),
    ),
    Variant("wq20", "DOB filter wq = 20 rad/s", wq=20.0, affects=("pid-dob",)),
    Variant("wq80", "DOB filter wq = 80 rad/s", wq=80.0, affects=("pid-dob",)),
    Variant("ideal-inner", "ideal inner loop (gearbox angle = u)", inner_loop="ideal"),
    Variant("substeps10", "S = 10 plant substeps per period", substeps=10),
    Variant("ts0.1ms", "Ts = 0.1 ms (near continuous time)", ts=1e-4),
)
VARIANT_NAMES = tuple(v.name for v in VARIANTS)


class Job(NamedTuple):
    preset: str
    variant: Variant
    controller: str
    sign: str
    scenario: str
    mass_ratio: float


def make_jobs(presets: Sequence[str], variants: Sequence[Variant]) -> list[Job]:
    """Every run: preset x variant x (controller, sign law) affected x case of `CASES`."""
    jobs = []
    for preset in presets:
        for variant in variants:
            for controller, sign in CONTROLLER_RUNS:
                if controller not in variant.affects:
                    continue
                for scenario, ratio in CASES:
                    jobs.append(Job(preset, variant, controller, sign, scenario, ratio))
    return jobs


# Every (controller, sign law, surface) the runs need; one `MultiController` holds them all.
MEMBERS = (
    ("pid", "none", None),
    ("pid-dob", "none", None),
    ("adrc", "none", None),
    ("sm-adrc", "exact", "eta_e1_plus_e2"),
    ("sm-adrc", "smooth", "eta_e1_plus_e2"),
    ("sm-adrc", "exact", "e1_plus_eta_e2"),
    ("sm-adrc", "smooth", "e1_plus_eta_e2"),
)


def member_of(job: Job) -> tuple:
    """The `MEMBERS` entry (controller, sign law, surface) a job runs."""
    surface = job.variant.surface if job.controller == "sm-adrc" else None
    return (job.controller, job.sign, surface)


def _group_key(job: Job):
    """The static part of a run (one compiled function): preset and the SimConfig fields."""
    v = job.variant
    return (job.preset, v.inner_loop, v.substeps, v.ts)


class MultiGains(NamedTuple):
    """Gains of a `MultiController`: which member drives the plant, and every member's gains."""

    index: Any
    members: tuple


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MultiController:
    """Several controllers in one pytree; the traced ``gains.index`` picks the one applied.

    Every member steps each period (its cost is a few scalar operations), the selected member's
    u and kappa are returned unchanged, and the states of the members not selected are reset to
    zero every period, so they stay finite and never touch the plant. Runs of different
    controllers thus share one compiled, vmapped simulation (the index is a batched leaf).
    """

    members: tuple

    name = "multi"

    def init(self, gains: MultiGains):
        return tuple(c.init(g) for c, g in zip(self.members, gains.members, strict=True))

    def step(self, gains: MultiGains, state, y, reference, ts):
        import jax.numpy as jnp

        us, kappas, states = [], [], []
        for i, (c, g, s) in enumerate(zip(self.members, gains.members, state, strict=True)):
            u, new, info = c.step(g, s, y, reference, ts)
            on = gains.index == i
            us.append(u)
            kappas.append(info["kappa"])
            states.append(jax.tree.map(lambda a, on=on: jnp.where(on, a, jnp.zeros_like(a)), new))
        index = jnp.asarray(gains.index, jnp.int32)
        u = jax.lax.select_n(index, *us)
        kappa = jax.lax.select_n(index, *kappas)
        return u, tuple(states), {"kappa": kappa}


def make_multi_controller(members: Sequence[tuple], eps: float) -> MultiController:
    """A `MultiController` of ``members`` (entries of `MEMBERS`; SM-ADRC with tanh width eps)."""
    from ..controllers import make_controller

    built = []
    for controller, sign, surface in members:
        options = {"sign": sign, "eps": eps, "surface": surface} if sign != "none" else {}
        built.append(make_controller(controller, **options))
    return MultiController(tuple(built))


@functools.lru_cache(maxsize=32)
def _batch_simulate(config, shared, varying: tuple, mesh=None):
    """One jitted, vmapped simulation per model and scenario layout (`batch.batched_runs`,
    traced): ``shared`` (a `batch.Constant` of what every run's scenario shares) is compiled
    in as constants, the scenario leaves ``varying`` are per run (`scenarios.split_stacked`);
    with a ``mesh`` the batch is split over its devices. Called as ``run(controller, (gains,
    values, masses, plants))``, every leaf of the second argument with a leading batch axis."""
    from ..batch import batched_runs
    from ..scenarios import join_stacked

    template = shared.value()

    def assemble(controller, row):
        gains, values, mass_ratio, plant = row
        return controller, gains, join_stacked(template, varying, values), mass_ratio, plant

    return batched_runs(assemble, config, mesh, trace=True)


MAX_SAMPLES_PER_CALL = 4_000_000  # batch x samples per vmapped call (bounds the trace memory)


def _stack(items):
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)


def run_group(
    jobs: Sequence[Job], duration: float, eps: float, mesh=None
) -> list[tuple[dict, dict]]:
    """Run jobs sharing one static model as vmapped batches; (metrics, trace) per job.

    One `MultiController` holds the controllers the jobs use, so the whole group is one
    compiled function. Metrics are `metrics_to_dict` of the run (the trace-derived values are
    added by `run_all`); the trace is a dict of NumPy arrays. With a `Mesh` of several devices
    (`flexarm_jax.sharding`), each batch is split over them (results equal to rounding).
    """
    from .. import sharding
    from ..batch import Constant
    from ..params import PlantParams, SimConfig
    from ..scenarios import split_stacked, stack_scenarios
    from ..simulate import metrics_to_dict

    n_dev = sharding.mesh_size(mesh)

    preset, inner_loop, substeps, ts = _group_key(jobs[0])
    if any(_group_key(j) != _group_key(jobs[0]) for j in jobs):
        raise ValueError("run_group: every job must share preset, inner loop, substeps and ts")
    config = SimConfig(ts=ts, substeps=substeps, vmax=PRESET_VMAX[preset], inner_loop=inner_loop)
    members = [m for m in MEMBERS if any(member_of(j) == m for j in jobs)]
    controller = make_multi_controller(members, eps)
    n_steps = round(duration / ts)
    size = max(1, min(len(jobs), MAX_SAMPLES_PER_CALL // max(n_steps, 1)))
    size = sharding.round_up(size, n_dev)  # every device gets the same share
    dtype = np.dtype(jax.dtypes.canonicalize_dtype(np.float64))
    out = []
    for start in range(0, len(jobs), size):
        chunk = list(jobs[start : start + size])
        n_real = len(chunk)
        chunk += [chunk[-1]] * (size - n_real)  # pad: one compiled shape per group
        gains, plants = [], []
        for job in chunk:
            member_gains = tuple(
                c.make_gains({"wq": job.variant.wq} if c.name == "pid-dob" else {})
                for c in controller.members
            )
            member_gains = jax.tree.map(lambda x: np.asarray(x, dtype), member_gains)
            gains.append(MultiGains(np.int32(members.index(member_of(job))), member_gains))
            plants.append(PlantParams(gear_ratio=job.variant.gear_ratio))
        # the built-in scenarios in their one batched shape (as the tuner and stress use them);
        # what the chunk's runs share is compiled in, so XLA folds its arithmetic
        scenarios = stack_scenarios([job.scenario for job in chunk], duration)
        shared, varying, values = split_stacked(scenarios)
        shared = Constant(shared)  # leaves in the current float precision
        values = tuple(np.asarray(v, dtype) for v in values)
        masses = np.array([job.mass_ratio for job in chunk], dtype)
        plants = jax.tree.map(lambda x: x.astype(dtype), _stack(plants))
        batched = (_stack(gains), values, masses, plants)
        if n_dev > 1:
            run = _batch_simulate(config, shared, varying, mesh)
            on_devices = sharding.put_replicated(sharding.host_leaves(controller), mesh)
            res = sharding.to_host(run(on_devices, sharding.put_batched(batched, mesh)))
        else:
            res = jax.device_get(_batch_simulate(config, shared, varying)(controller, batched))
        for i in range(n_real):
            metrics = metrics_to_dict(res.metrics, i)
            trace = {k: np.asarray(getattr(res.trace, k)[i]) for k in res.trace._fields}
            out.append((metrics, trace))
    return out


CHATTER_CUTOFF_HZ = 20.0  # Hz: 5x the fastest link mode (3.8 Hz at 0.1 m0)


def high_frequency_rms(x: np.ndarray, ts: float, cutoff_hz: float = CHATTER_CUTOFF_HZ) -> float:
    """RMS of the part of x above ``cutoff_hz`` (linear trend removed, Hann window), x's unit."""
    x = np.asarray(x, float)
    n = x.size
    if n < 4:
        return 0.0
    k = np.arange(n)
    x = x - np.polyval(np.polyfit(k, x, 1), k)
    w = np.hanning(n)
    spectrum = np.fft.rfft(x * w)
    f = np.fft.rfftfreq(n, ts)
    weight = np.full(f.size, 2.0)  # one-sided spectrum: interior bins count twice ...
    weight[0] = 1.0
    if n % 2 == 0:
        weight[-1] = 1.0  # ... DC and the Nyquist bin once (Parseval)
    high = f > cutoff_hz
    power = np.sum(weight[high] * np.abs(spectrum[high]) ** 2) / (n * np.sum(w**2))
    return float(np.sqrt(power))


def derived_metrics(trace: Mapping[str, np.ndarray], nominal: Mapping | None = None) -> dict:
    """Values the claims need that `Metrics` does not carry, from one run's trace.

    ``tv_error`` (rad): total variation of e over the valid samples (an oscillation measure).
    ``kappa_max``: peak SM gain; ``kappa_steady``: its mean over the last STEADY_WINDOW s.
    ``u_hf_rms_steady`` (rad) and ``voltage_hf_rms_steady`` (V): RMS of u and of the motor
    voltage above CHATTER_CUTOFF_HZ over that window (chattering; ~1e-12 for a smooth law).
    ``u_tv_steady`` (rad): total variation of u over the window.
    ``max_dev_from_nominal`` (rad): max |tip(m) - tip(nominal m)| when a nominal trace is
    given. Steady-state values and deviations are None for a diverged run.
    """
    valid = np.asarray(trace["valid"], bool)
    stable = bool(valid.all())
    e = np.asarray(trace["error"])[valid]
    out = {"tv_error": float(np.sum(np.abs(np.diff(e)))) if e.size > 1 else 0.0}
    kappa = np.asarray(trace["kappa"])[valid]
    out["kappa_max"] = float(np.max(kappa)) if kappa.size else 0.0
    t = np.asarray(trace["t"])
    steady = t > t[-1] - STEADY_WINDOW - 1e-9 if t.size else np.zeros(0, bool)
    if stable and steady.sum() >= 4:
        ts = float(t[1] - t[0])
        u = np.asarray(trace["u"])[steady]
        out["kappa_steady"] = float(np.mean(np.asarray(trace["kappa"])[steady]))
        out["u_tv_steady"] = float(np.sum(np.abs(np.diff(u))))
        out["u_hf_rms_steady"] = high_frequency_rms(u, ts)
        out["voltage_hf_rms_steady"] = high_frequency_rms(np.asarray(trace["voltage"])[steady], ts)
    else:
        out.update(
            kappa_steady=None, u_tv_steady=None, u_hf_rms_steady=None, voltage_hf_rms_steady=None
        )
    if nominal is not None:
        nom_valid = np.asarray(nominal["valid"], bool)
        if stable and nom_valid.all():
            dev = np.abs(np.asarray(trace["theta_t"]) - np.asarray(nominal["theta_t"]))
            out["max_dev_from_nominal"] = float(np.max(dev)) if dev.size else 0.0
        else:
            out["max_dev_from_nominal"] = None
    return out


TRACE_KEEP = ("t", "ref", "theta_t", "u", "voltage", "kappa", "error", "mass_ratio", "valid")


def run_all(
    presets: Sequence[str],
    variants: Sequence[Variant],
    duration: float,
    eps: float,
    log=None,
    mesh=None,
) -> tuple[dict, dict]:
    """Every job, one vmapped batch per static model (split over ``mesh``'s devices if
    given); returns (runs, baseline traces).

    ``runs[variant][preset][scenario][mass_key][controller][sign] -> metrics``;
    ``traces[(preset, scenario, mass_key, controller, sign)] -> trace`` (baseline only).
    """
    jobs = make_jobs(presets, variants)
    groups: dict = {}
    for job in jobs:
        groups.setdefault(_group_key(job), []).append(job)
    runs: dict = {}
    traces: dict = {}
    for gi, (key, group) in enumerate(groups.items(), 1):
        t0 = time.perf_counter()
        results = run_group(group, duration, eps, mesh)
        nominal = {}
        for job, (_, trace) in zip(group, results, strict=True):
            if job.scenario == "tracking" and job.mass_ratio == 1.0:
                nominal[(job.preset, job.variant.name, job.controller, job.sign)] = trace
        for job, (metrics, trace) in zip(group, results, strict=True):
            nom = None
            if job.scenario == "tracking":
                nom = nominal.get((job.preset, job.variant.name, job.controller, job.sign))
            metrics.update(derived_metrics(trace, nom))
            metrics["mass_ratio"] = job.mass_ratio
            node = runs.setdefault(job.variant.name, {}).setdefault(job.preset, {})
            node = node.setdefault(job.scenario, {}).setdefault(mass_key(job.mass_ratio), {})
            node.setdefault(job.controller, {})[job.sign] = metrics
            if job.variant.name == "baseline":
                tkey = (
                    job.preset,
                    job.scenario,
                    mass_key(job.mass_ratio),
                    job.controller,
                    job.sign,
                )
                traces[tkey] = {k: trace[k] for k in TRACE_KEEP}
        if log:
            preset, inner, sub, ts = key
            log(
                f"[{gi}/{len(groups)}] preset={preset} inner loop={inner} S={sub} Ts={ts:g} s: "
                f"{len(group)} runs in {time.perf_counter() - t0:.1f} s"
            )
    return runs, traces


def claims_table(runs: Mapping, variant: str, preset: str, sign: str) -> dict:
    """The `judge_claims` input for one variant/preset/sign law (unaffected controllers reuse
    the baseline runs)."""
    table: dict = {}
    for scenario, ratio in CASES:
        mk = mass_key(ratio)
        row = table.setdefault(scenario, {}).setdefault(mk, {})
        for controller in CONTROLLER_ORDER:
            s = sign if controller == "sm-adrc" else "none"
            node = runs.get(variant, {}).get(preset, {}).get(scenario, {}).get(mk, {})
            if controller not in node:
                node = runs["baseline"][preset][scenario][mk]
            row[controller] = node[controller][s]
    return table


def table3(runs: Mapping, preset: str, sign: str) -> dict:
    """IAE over 0-15 s and 6-7 s per controller with the ratio to SM-ADRC and the article's."""
    out = {}
    base = runs["baseline"][preset]["tracking"]["1"]
    ms = {c: base[c][sign if c == "sm-adrc" else "none"] for c in CONTROLLER_ORDER}
    for metric in ("iae", "iae_6_7"):
        art = article_ratios(metric)
        sm = ms["sm-adrc"][metric]
        for c in CONTROLLER_ORDER:
            row = out.setdefault(c, {})
            row[metric] = ms[c][metric]
            row[f"{metric}_ratio"] = ms[c][metric] / sm if sm > 0 else None
            row[f"{metric}_article"] = ARTICLE_TABLE3[metric][c]
            row[f"{metric}_article_ratio"] = art[c]
            row["diverged"] = ms[c]["diverged"]
    return out
