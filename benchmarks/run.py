"""flexarm-jax performance benchmarks (``make bench`` or ``python benchmarks/run.py``).

One process, one run, one model and scenario: ``tracking``, SM-ADRC with the exact sign, paper
preset (exact friction, no voltage limit, Ts = 1 ms, 15 s = 15000 steps), tip-mass ratios
geomspace(0.2, 18, B). It measures, in float32 and then float64:

* the JAX simulator as shipped (`flexarm_jax.simulate` / `simulate_batch`): compile time, one
  15 s run, vmapped batches of 1, 64, 1024, 16384, 65536 mass ratios;
* an optimised variant (`simulate_fast`, below) that reuses the core's `one_period` and applies
  the optimisations documented in docs/performance.md, each also measured on its own;
* the same model as a NumPy loop vectorised over the batch and as a numba `prange` loop
  (benchmarks/numpy_loop.py, benchmarks/numba_loop.py), checked against JAX in float64;
* python-control's `input_output_response` on one run (benchmarks/baseline_control.py);
* `value_and_grad` of the mean IAE over 64 and 1024 masses, with the plain scan,
  `jax.checkpoint` on the scan body, and a nested (sqrt N) checkpointed scan: time, XLA's
  buffer assignment and the measured peak resident memory;
* a profile of the compiled step (ops and kernels per scan iteration, before/after fusion);
* a trace count showing that changing gains or masses does not recompile.

Results go to docs/performance.md (tables, machine, command) and results/bench.json. Timings
are the minimum over repeats; all ratios are measured within this one run (the machine is
shared and noisy). ``--quick`` runs a small smoke version (short horizon, small batches) and
writes to results/ instead of docs/.
"""

from __future__ import annotations

import os
import sys

# Expose each CPU core as a JAX host device (used by the sharded variant only); must be set
# before jax is imported. The shipped simulator runs on device 0 as usual.
N_HOST_DEVICES = os.cpu_count() or 1
if "jax" not in sys.modules and "xla_force_host_platform_device_count" not in os.environ.get(
    "XLA_FLAGS", ""
):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + f" --xla_force_host_platform_device_count={N_HOST_DEVICES}"
    ).strip()

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import datetime  # noqa: E402
import functools  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import re  # noqa: E402
import shlex  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402
from typing import Any, NamedTuple  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy_loop  # noqa: E402

from flexarm_jax.controllers import SMADRC  # noqa: E402
from flexarm_jax.params import PAPER_CONFIG, PAPER_PLANT, SimConfig  # noqa: E402
from flexarm_jax.scenarios import ConstantSignal, Scenario, make_scenario  # noqa: E402

core = importlib.import_module("flexarm_jax.simulate")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MASS_RANGE = (0.2, 18.0)
TOL = 1e-9


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def masses_for(batch: int, dtype) -> np.ndarray:
    """The benchmark's tip-mass ratios: geomspace(0.2, 18, B) (every run stable)."""
    return np.geomspace(*MASS_RANGE, batch).astype(dtype)


# ------------------------------------------------------------------ optimised variant
class FastOptions(NamedTuple):
    """Static switches of `simulate_fast` and its jitted wrappers (docs/performance.md, O1-O7).

    carry_index (O1): carry the step index k in the scan carry instead of scanning over an
      index array (keeps the while loop's state small: XLA:CPU then runs it much faster).
    tabulate (O2): evaluate reference and disturbance on the whole time grid once, before the
      scan, and look samples up by index inside it.
    materialise (O3): 0, 1 or 2 regions computed on their own (a `lax.cond` that is always
      taken on CPU, an optimization barrier elsewhere) so that XLA cannot re-fuse and
      duplicate them into each of the ~20 consumers of their results: 1 = the one-period
      update, 2 = also the error and divergence check.
    static_model (O4): plant parameters and scenario are compile-time constants (changing them
      recompiles; gains and masses stay traced), so XLA folds the loop-invariant scalars.
    remat (O7): "none", "body" (`jax.checkpoint` on the scan body) or "nested" (scan of
      checkpointed scans of about sqrt(N) steps: reverse-pass memory O(sqrt N)).
    """

    carry_index: bool = True
    tabulate: bool = False
    materialise: int = 2
    static_model: bool = True
    remat: str = "none"


CORE_LIKE = FastOptions(carry_index=False, tabulate=False, materialise=0, static_model=False)
FAST = FastOptions()
CHUNK_ABLATION = 4096
# At large batches only these ablation rows are run (each costs a 15 s x B simulation).
LARGE_BATCH_ABLATION = (
    "core (as shipped)",
    "O1+O3+O4",
    "O1+O3+O4 + O5 shard over host devices",
    f"O1+O3+O4+O5 + O6 chunks of {CHUNK_ABLATION}",
)
# Predicted effect of each optimisation, written from the profile before it was measured.
PREDICTED = {
    "O1 carry the step index": "B=1: 3-4x (per-iteration loop overhead); B=1024: ~1x",
    "O2 tabulate signals": "-15% ops/step (the quintic is re-evaluated in ~20 fusions), ~-10% time",
    "O3 materialise 2 regions": "ops/step 2260 -> ~450 (duplication ~1); B=1024: 2-3x; B=1: ~1x",
    "O4 static plant and scenario": "-10 scalar kernels/step (loop-invariant, not hoisted): -20%",
    "O1+O3": "product of O1 and O3",
    "O1+O3+O4": "product of O1, O3, O4",
    "O1+O2+O3+O4": "as O1+O3+O4 minus 15% ops",
    "O1+O3+O4 + O5 shard over host devices": "B=1024: up to 2x (CPU time = wall: one core idle)",
    f"O1+O3+O4+O5 + O6 chunks of {CHUNK_ABLATION}": (
        "B>=16384: up to 2x if the ~30 live (B,) arrays overflow L2"
    ),
}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class TableSignal:
    """Samples of a signal at t = i / rate, looked up at round(t rate) (values: (M,) or (M, c))."""

    values: Any
    rate: float = dataclasses.field(metadata={"static": True})
    columns: int = dataclasses.field(default=0, metadata={"static": True})

    def __call__(self, t):
        i = jnp.clip(jnp.round(t * self.rate).astype(jnp.int32), 0, self.values.shape[0] - 1)
        row = jax.lax.dynamic_index_in_dim(self.values, i, keepdims=False)
        return tuple(row[j] for j in range(self.columns)) if self.columns else row


def tabulate_scenario(scenario: Scenario, config: SimConfig) -> Scenario:
    """The scenario with its signals sampled on the simulation's own time grid.

    Times are computed exactly as the core computes them, (k S + j) / (S / Ts), so the looked-up
    samples are the values the core would compute inside the loop.
    """
    dtype = core._float_dtype()
    n, s = scenario.n_steps(config.ts), config.substeps
    rate_k, rate_sub = 1.0 / config.ts, s / config.ts
    t_k = jnp.arange(n + 1, dtype=jnp.int32).astype(dtype) / rate_k
    t_sub = jnp.arange(n * s, dtype=jnp.int32).astype(dtype) / rate_sub
    ref = jnp.stack(jax.vmap(scenario.reference)(t_k), axis=-1)
    mass = scenario.mass_profile
    if not isinstance(mass, ConstantSignal):
        mass = TableSignal(jax.vmap(mass)(t_sub), rate_sub)
    return dataclasses.replace(
        scenario,
        reference=TableSignal(ref, rate_k, 3),
        disturbance=TableSignal(jax.vmap(scenario.disturbance)(t_sub), rate_sub),
        mass_profile=mass,
    )


def _materialised(fn, k, *args):
    """fn(*args), computed as its own region so that XLA does not duplicate it into consumers."""
    if jax.default_backend() == "cpu":
        shapes = jax.eval_shape(fn, *args)

        def never(*_):
            return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

        return jax.lax.cond(k >= 0, fn, never, *args)
    return jax.lax.optimization_barrier(fn(*args))


def _metrics_body(controller, gains, scenario, mass_ratio, plant, config, materialise):
    """The core's scan body (one period plus metric accumulation), optionally materialised."""
    ts = config.ts
    k_lo, k_hi = core._window_bounds(ts, 6.0, 7.0)
    bound = config.error_bound

    def body(carry, k):
        loop, acc = carry

        def period(lp):
            return core.one_period(controller, gains, scenario, mass_ratio, plant, config, lp, k)

        new_loop, out = _materialised(period, k, loop) if materialise else period(loop)
        k1 = k + 1

        def check(new_loop, out, diverged, u_prev):
            t1 = core.sample_time(k1, ts)
            r1 = scenario.reference(t1)[0]
            e = r1 - new_loop.plant.tht
            leaves = jax.tree.leaves(new_loop)
            finite = jnp.all(jnp.array([jnp.all(jnp.isfinite(x)) for x in leaves]))
            bad = ~finite | ~(jnp.abs(e) <= config.divergence_threshold)
            good = ~diverged & ~bad
            newly = ~diverged & bad
            ae = jnp.abs(jnp.where(good, e, 0.0))
            u = jnp.where(good, out["u"], u_prev)
            v = jnp.where(good, out["voltage"], 0.0)
            saturated = (
                jnp.zeros((), bool)
                if config.vmax is None
                else jnp.abs(out["voltage_raw"]) >= config.vmax
            )
            return t1, bad, good, newly, ae, u, v, saturated

        args = (new_loop, out, acc.diverged, acc.u_prev)
        flags = _materialised(check, k, *args) if materialise >= 2 else check(*args)
        t1, bad, good, newly, ae, u, v, saturated = flags
        in_window = (k1 >= k_lo) & (k1 <= k_hi)
        acc = core._Acc(
            iae=acc.iae + ts * ae,
            iae_6_7=acc.iae_6_7 + jnp.where(in_window, ts * ae, 0.0),
            max_e=jnp.maximum(acc.max_e, ae),
            max_v=jnp.maximum(acc.max_v, jnp.abs(v)),
            sum_v2=acc.sum_v2 + v**2,
            n_good=acc.n_good + good,
            tv_u=acc.tv_u + jnp.where(good & (k > 0), jnp.abs(u - acc.u_prev), 0.0),
            u_prev=u,
            kappa=jnp.where(good, out["kappa"], acc.kappa),
            diverged=acc.diverged | bad,
            t_div=jnp.where(newly, t1, acc.t_div),
            iae_bounded=acc.iae_bounded + ts * jnp.where(good, bound * jnp.tanh(ae / bound), bound),
            t_sat=acc.t_sat + jnp.where(good & saturated, ts, 0.0),
        )
        loop = jax.tree.map(lambda a, b: jnp.where(good, a, b), new_loop, loop)
        return (loop, acc), None

    return body


def _run_steps(body, carry, n_steps, opts: FastOptions):
    """Drive ``body(carry, k)`` for k = 0..n_steps-1 as the options say; returns the carry."""
    if opts.remat == "body":
        body = jax.checkpoint(body)
    if opts.carry_index:

        def scan(c, n):
            def step(ck, _):
                c, k = ck
                return (body(c, k)[0], k + 1), None

            return jax.lax.scan(step, c, None, length=n)[0]

        state = (carry, jnp.zeros((), jnp.int32))
    else:

        def scan(c, n):
            c, k0 = c
            ks = k0 + jnp.arange(n, dtype=jnp.int32)
            return jax.lax.scan(body, c, ks)[0], k0 + n

        state = (carry, jnp.zeros((), jnp.int32))
    if opts.remat != "nested":
        return scan(state, n_steps)[0]
    inner = max(1, round(math.sqrt(n_steps)))
    outer, rest = divmod(n_steps, inner)
    chunk = jax.checkpoint(lambda c, _: (scan(c, inner), None))
    state, _ = jax.lax.scan(chunk, state, None, length=outer)
    if rest:
        state = scan(state, rest)
    return state[0]


def simulate_fast(controller, gains, scenario, mass_ratio, plant, config, opts=FAST):
    """Same model and metrics as `flexarm_jax.simulate._simulate` (trace off), optimised."""
    dtype = core._float_dtype()
    mass_ratio = jnp.asarray(mass_ratio, dtype)
    if opts.tabulate:
        scenario = tabulate_scenario(scenario, config)
    zero = jnp.zeros((), dtype)
    acc0 = core._Acc(*(zero,) * 8, zero, jnp.zeros((), bool), jnp.asarray(-1.0, dtype), zero, zero)
    loop0 = core.initial_loop_state(controller, gains)
    body = _metrics_body(controller, gains, scenario, mass_ratio, plant, config, opts.materialise)
    _, acc = _run_steps(body, (loop0, acc0), scenario.n_steps(config.ts), opts)
    return core.Metrics(
        iae=acc.iae,
        iae_6_7=acc.iae_6_7,
        max_abs_error=acc.max_e,
        max_abs_voltage=acc.max_v,
        rms_voltage=jnp.sqrt(acc.sum_v2 / jnp.maximum(acc.n_good, 1.0)),
        tv_u=acc.tv_u,
        kappa_final=acc.kappa,
        diverged=acc.diverged,
        t_diverged=acc.t_div,
        iae_bounded=acc.iae_bounded,
        time_saturated=acc.t_sat,
    )


def fast_single(controller, config, opts=FAST):
    """Jitted single run: f(gains, scenario, mass_ratio, plant) -> Metrics."""

    def run(g, s, m, p):
        return simulate_fast(controller, g, s, m, p, config, opts)

    return jax.jit(run, static_argnums=(1, 3) if opts.static_model else ())


def fast_batch(controller, config, opts=FAST, n_devices=1, chunk=None):
    """Jitted batch over mass ratios, sharded over ``n_devices`` host devices (O5), each device
    running its share in chunks of ``chunk`` runs (O6; None: all at once).

    f(gains, scenario, masses, plant) -> Metrics; len(masses) must be a multiple of
    n_devices * chunk (use `pad_batch`). With ``opts.static_model`` scenario and plant are
    static arguments (hashable; a new value compiles a new version).
    """

    def local(g, m, s, p):
        one = jax.vmap(lambda mm: simulate_fast(controller, g, s, mm, p, config, opts))
        b = m.shape[0]
        if chunk is None or b <= chunk:
            return one(m)
        out = jax.lax.map(one, m.reshape(b // chunk, chunk))
        return jax.tree.map(lambda x: x.reshape(b), out)

    mesh = Mesh(np.array(jax.devices()[:n_devices]), ("b",)) if n_devices > 1 else None

    def run(g, s, m, p):
        if mesh is None:
            return local(g, m, s, p)
        if opts.static_model:
            f = jax.shard_map(
                lambda g, m: local(g, m, s, p),
                mesh=mesh,
                in_specs=(P(), P("b")),
                out_specs=P("b"),
                check_vma=False,
            )
            return f(g, m)
        f = jax.shard_map(
            local, mesh=mesh, in_specs=(P(), P("b"), P(), P()), out_specs=P("b"), check_vma=False
        )
        return f(g, m, s, p)

    return jax.jit(run, static_argnums=(1, 3) if opts.static_model else ())


def compiled_call(f, opts, g, s, m, p):
    """Compile f for these arguments; returns (zero-argument callable, lowered, compiled)."""
    low = f.lower(g, s, m, p)
    comp = low.compile()
    if opts is not None and opts.static_model:
        return (lambda: comp(g, m)), low, comp
    return (lambda: comp(g, s, m, p)), low, comp


def pad_batch(masses, multiple):
    """Pad with the last value to a multiple of ``multiple``; returns (padded, original size)."""
    b = len(masses)
    size = -(-b // multiple) * multiple
    return np.concatenate([masses, np.full(size - b, masses[-1], masses.dtype)]), b


# ------------------------------------------------------------------ measurement helpers
def timed(fn, *args, repeats=3, warm=True):
    """(min wall s, CPU s of that run, result) over ``repeats`` calls (after one warm-up)."""
    if warm:
        jax.block_until_ready(fn(*args))
    best = (math.inf, math.inf, None)
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if wall < best[0]:
            best = (wall, cpu, out)
    return best


def interleaved(calls, rounds, warm=True):
    """{name: (min wall s, CPU s of that call, result)} timing the calls in turn, ``rounds``
    times, so that all of them see the same background load."""
    if warm:
        for fn in calls.values():
            jax.block_until_ready(fn())
    best = {name: (math.inf, math.inf, None) for name in calls}
    for _ in range(rounds):
        for name, fn in calls.items():
            c0, t0 = time.process_time(), time.perf_counter()
            out = jax.block_until_ready(fn())
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            if wall < best[name][0]:
                best[name] = (wall, cpu, out)
    return best


def _vm_kib(field):
    try:
        with open("/proc/self/status") as f:
            return int(re.search(rf"{field}:\s+(\d+)", f.read()).group(1))
    except (OSError, AttributeError):
        return None


def peak_rss_increase(fn, *args):
    """Peak resident memory (MiB) above the current RSS while running fn(*args), or None.

    Uses Linux's /proc/self/clear_refs to reset the high-water mark before the call.
    """
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
    except OSError:
        return None
    before = _vm_kib("VmRSS")
    jax.block_until_ready(fn(*args))
    peak = _vm_kib("VmHWM")
    if before is None or peak is None:
        return None
    return max(0, peak - before) / 1024


def machine_description() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            m = re.search(r"model name\s*:\s*(.+)", f.read())
            cpu = m.group(1).strip() if m else cpu
    except OSError:
        pass
    mem = _vm_total_gib()
    versions = {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
    }
    for mod in ("jaxlib", "numba", "control"):
        try:
            versions[mod] = importlib.import_module(mod).__version__
        except ImportError:
            versions[mod] = "not installed"
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gib": mem,
        "os": platform.platform(),
        "jax_devices": [str(d) for d in jax.devices()],
        "versions": versions,
        "load_average_start": _load(),
    }


def _load():
    """1, 5 and 15 minute load averages (other jobs on the machine), or None."""
    return [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None


def _vm_total_gib():
    try:
        with open("/proc/meminfo") as f:
            return round(int(re.search(r"MemTotal:\s+(\d+)", f.read()).group(1)) / 2**20, 1)
    except (OSError, AttributeError):
        return None


# ------------------------------------------------------------------ HLO profile
_TRIVIAL = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "copy"}


def _parse_hlo(text):
    comps, cur = {}, None
    for line in text.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            cur = m.group(1)
            comps[cur] = []
            continue
        if line.startswith("}"):
            cur = None
        elif cur is not None:
            m = re.match(r"^\s*(?:ROOT )?%?([\w.\-]+) = .+? ([a-z][a-z\-]*)\(", line)
            if m:
                comps[cur].append((m.group(2), line))
    return comps


def _callees(line):
    out = {}
    for key in ("calls", "body", "condition", "to_apply"):
        m = re.search(key + r"=%?([\w.\-]+)", line)
        if m:
            out[key] = m.group(1)
    m = re.search(r"branch_computations=\{([^}]*)\}", line)
    if m:
        out["branches"] = [b.strip().lstrip("%") for b in m.group(1).split(",")]
    return out


def _count(comps, name, memo, in_fusion=False):
    """(elementwise ops, kernels) executed by one call of computation ``name``."""
    key = (name, in_fusion)
    if key in memo:
        return memo[key]
    ops = kernels = 0
    for op, line in comps.get(name, []):
        callees = _callees(line)
        if op == "fusion":
            o, _ = _count(comps, callees["calls"], memo, True)
            ops, kernels = ops + o, kernels + 1
        elif op == "call":
            o, k = _count(comps, callees["to_apply"], memo, in_fusion)
            ops, kernels = ops + o, kernels + k
        elif op == "conditional":
            counts = [_count(comps, b, memo, in_fusion) for b in callees.get("branches", [])]
            if counts:
                o, k = max(counts)
                ops, kernels = ops + o, kernels + k
        elif op == "while":
            pass
        elif op not in _TRIVIAL:
            ops += 1
            kernels += 0 if in_fusion else 1
    memo[key] = (ops, kernels)
    return ops, kernels


def scan_loops(hlo_text):
    """[(ops, kernels)] per iteration of every while loop in the module (largest first)."""
    comps = _parse_hlo(hlo_text)
    memo, loops = {}, []
    for instrs in comps.values():
        for op, line in instrs:
            if op == "while":
                loops.append(_count(comps, _callees(line)["body"], memo))
    return sorted(set(loops), reverse=True)


def scan_profile(hlo_text):
    """Per scan iteration of the innermost loop(s): ops executed and kernels launched."""
    comps = _parse_hlo(hlo_text)
    memo, loops = {}, []
    for instrs in comps.values():
        for op, line in instrs:
            if op == "while":
                body = _callees(line)["body"]
                ops, kernels = _count(comps, body, memo)
                loops.append({"ops": ops, "kernels": kernels})
    if not loops:
        return {"ops": None, "kernels": None}
    return max(loops, key=lambda d: d["ops"])


def profile(lowered, compiled=None):
    """(profile, compiled): ops per step before XLA's optimisation and after fusion, kernels
    per step, and the compiled executable."""
    before = scan_profile(lowered.as_text(dialect="hlo"))
    compiled = compiled or lowered.compile()
    after = scan_profile(compiled.as_text())
    prof = {
        "ops_unoptimised": before["ops"],
        "ops_fused": after["ops"],
        "kernels": after["kernels"],
        "duplication": (after["ops"] / before["ops"]) if before["ops"] else None,
    }
    return prof, compiled


# ------------------------------------------------------------------ the benchmark
@dataclasses.dataclass
class Bench:
    args: argparse.Namespace
    results: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        self.controller = SMADRC(sign="exact")
        self.scenario = make_scenario("tracking", self.args.duration)
        self.config = PAPER_CONFIG
        self.plant = PAPER_PLANT
        self.n_steps = self.scenario.n_steps(self.config.ts)

    # -- helpers
    def gains(self, dtype):
        return jax.tree.map(lambda x: jnp.asarray(x, dtype), self.controller.default_gains())

    def problem(self, dtype, scenario=None, config=None):
        return numpy_loop.prepare(
            self.controller,
            None,
            scenario or self.scenario,
            plant=self.plant,
            config=config or self.config,
            dtype=dtype,
        )

    # -- sections
    def compile_times(self, dtype):
        c, g, s, p, cfg = self.controller, self.gains(dtype), self.scenario, self.plant, self.config
        out = {}
        m1 = jnp.asarray(1.0, dtype)
        t0 = time.perf_counter()
        low = core._simulate_jit.lower(c, g, s, m1, p, config=cfg, trace=False)
        t1 = time.perf_counter()
        low.compile()
        t2 = time.perf_counter()
        out["core_single"] = {"trace_lower_s": t1 - t0, "compile_s": t2 - t1}
        m = jnp.asarray(masses_for(1024, dtype))
        t0 = time.perf_counter()
        low = core._batch_mass.lower(c, g, s, m, p, cfg, False)
        t1 = time.perf_counter()
        low.compile()
        t2 = time.perf_counter()
        out["core_batch_1024"] = {"trace_lower_s": t1 - t0, "compile_s": t2 - t1}
        f = fast_batch(c, cfg, FAST, self.args.devices, self.args.chunk)
        mp, _ = pad_batch(masses_for(1024, dtype), self.args.devices * (self.args.chunk or 1))
        t0 = time.perf_counter()
        low = f.lower(g, s, jnp.asarray(mp), p)
        t1 = time.perf_counter()
        low.compile()
        t2 = time.perf_counter()
        out["fast_batch_1024"] = {"trace_lower_s": t1 - t0, "compile_s": t2 - t1}
        for v in out.values():
            v["total_s"] = v["trace_lower_s"] + v["compile_s"]
        log("compile: " + ", ".join(f"{k} {v['total_s']:.2f} s" for k, v in out.items()))
        return out

    def recompile_check(self, dtype):
        """Trace counts: the shipped jit caches and a counted wrapper around `_simulate`."""
        c, s = self.controller, make_scenario("tracking", 0.05)
        before = (core._simulate_jit._cache_size(), core._batch_mass._cache_size())
        for gains, mass in (({"wc": 5.0}, 1.0), ({"wc": 6.0, "eta": 4.0}, 0.5), (None, 3.0)):
            core.simulate(c, gains, s, mass)
            core.simulate_batch(c, gains, s, [mass, 2.0 * mass])
        after = (core._simulate_jit._cache_size(), core._batch_mass._cache_size())
        traces = []

        def counted(g, m):
            traces.append(1)
            return core._simulate(c, g, s, m, self.plant, self.config, False).metrics.iae

        f = jax.jit(counted)
        for scale in (1.0, 1.1, 0.7):
            g = jax.tree.map(lambda x, sc=scale: jnp.asarray(x * sc, dtype), c.default_gains())
            f(g, jnp.asarray(scale, dtype)).block_until_ready()
        out = {
            "simulate_new_entries": after[0] - before[0],
            "simulate_batch_new_entries": after[1] - before[1],
            "counted_traces_for_3_gain_mass_sets": len(traces),
        }
        log(f"recompilation check: {out}")
        return out

    def forward(self, dtype, batches, numpy_max, label):
        """Core, optimised, numba and NumPy on each batch size; returns rows."""
        import numba_loop

        c, g, s, p, cfg = self.controller, self.gains(dtype), self.scenario, self.plant, self.config
        rows = []
        prob = self.problem(dtype)
        numba_loop.set_threads(self.args.threads)
        t0 = time.perf_counter()
        numba_loop.simulate_numba(self.problem(dtype, make_scenario("tracking", 0.01)), [1.0])
        numba_compile = time.perf_counter() - t0
        log(f"{label}: numba kernel compiled in {numba_compile:.2f} s")
        single_fast = fast_single(c, cfg)
        for b in batches:
            reps = 5 if b * self.n_steps <= 2e7 else 1
            m = masses_for(b, dtype)
            row = {"batch": b, "steps": self.n_steps}
            if b == 1:
                mj = jnp.asarray(m[0])
                core_call = functools.partial(core.simulate, c, g, s, mj)
                fast_call, _, _ = compiled_call(single_fast, FAST, g, s, mj, p)
            else:
                mj = jnp.asarray(m)
                comp = core._batch_mass.lower(c, g, s, mj, p, cfg, False).compile()
                core_call = functools.partial(comp, c, g, s, mj, p)
                chunk = self.args.chunk
                mp, _ = pad_batch(m, self.args.devices * (chunk if chunk and b > chunk else 1))
                f = fast_batch(c, cfg, FAST, self.args.devices, chunk)
                fast_call, _, _ = compiled_call(f, FAST, g, s, jnp.asarray(mp), p)
            calls = {"core": core_call, "fast": fast_call}
            if b <= min(self.args.numba_max, numpy_max):
                calls["numba"] = functools.partial(numba_loop.simulate_numba, prob, m)
            # Interleaved rounds (core, optimised, numba, core, ...), minimum of each: they
            # see the same background load.
            best = interleaved(calls, reps, warm=reps > 1)
            res, fast_res = best["core"][2], best["fast"][2]
            nb = best["numba"][2] if "numba" in best else None
            row["numba"] = None
            for impl in best:
                row[impl] = {"wall_s": best[impl][0], "cpu_s": best[impl][1]}
            if nb is not None:
                row["numba"]["threads"] = self.args.threads
            if b == 1:
                core_metrics = None
                core_iae = np.asarray(res.metrics.iae).reshape(1)
                fast_iae = np.asarray(fast_res.iae).reshape(1)
            else:
                core_metrics = res.metrics
                core_iae = np.asarray(res.metrics.iae)
                fast_iae = np.asarray(fast_res.iae)[:b]
                row["fast"]["padded_to"] = len(mp)
            n_div = int(np.sum(np.asarray(res.metrics.diverged)))
            row["diverged"] = n_div
            if b <= numpy_max:
                w, cpu, npy = timed(numpy_loop.simulate_numpy, prob, m, repeats=1, warm=False)
                row["numpy"] = {"wall_s": w, "cpu_s": cpu}
            else:
                npy = None
                row["numpy"] = None
            rel = np.abs(fast_iae - core_iae) / np.abs(core_iae)
            row["fast_vs_core_max_rel_iae"] = float(np.max(rel))
            row["fast_vs_core_median_rel_iae"] = float(np.median(rel))
            row["_metrics"] = {"core": core_metrics, "numba": nb, "numpy": npy}
            for impl in ("core", "fast", "numba", "numpy"):
                if row[impl]:
                    row[impl]["steps_per_s"] = b * self.n_steps / row[impl]["wall_s"]
            log(
                f"{label} B={b}: "
                + ", ".join(
                    f"{impl} {row[impl]['wall_s']:.3f} s" if row[impl] else f"{impl} not run"
                    for impl in ("core", "fast", "numba", "numpy")
                )
            )
            rows.append(row)
        return {"numba_compile_s": numba_compile, "rows": rows}

    def ablation(self, dtype, batches):
        """Each optimisation on its own and cumulatively; ops/kernels per step and time."""
        c, g, s, p, cfg = self.controller, self.gains(dtype), self.scenario, self.plant, self.config
        unopt = FastOptions(False, False, 0, False)
        steps = [
            ("core (as shipped)", None, 1, None),
            ("O1 carry the step index", unopt._replace(carry_index=True), 1, None),
            ("O2 tabulate signals", unopt._replace(tabulate=True), 1, None),
            ("O3 materialise 2 regions", unopt._replace(materialise=2), 1, None),
            ("O4 static plant and scenario", unopt._replace(static_model=True), 1, None),
            ("O1+O3", FAST._replace(static_model=False), 1, None),
            ("O1+O3+O4", FAST, 1, None),
            ("O1+O2+O3+O4", FAST._replace(tabulate=True), 1, None),
            ("O1+O3+O4 + O5 shard over host devices", FAST, self.args.devices, None),
            (
                f"O1+O3+O4+O5 + O6 chunks of {CHUNK_ABLATION}",
                FAST,
                self.args.devices,
                CHUNK_ABLATION,
            ),
        ]
        out = []
        for b in batches:
            m = jnp.asarray(masses_for(b, dtype))
            reps = 3 if b * self.n_steps <= 2e7 else 1
            for name, opts, nd, chunk in steps:
                if (chunk and b <= chunk * nd) or (b > 1024 and name not in LARGE_BATCH_ABLATION):
                    continue
                if opts is None:
                    prof, comp = profile(core._batch_mass.lower(c, g, s, m, p, cfg, False))
                    w, cpu, _ = timed(comp, c, g, s, m, p, repeats=reps)
                else:
                    mp, _ = pad_batch(np.asarray(m), nd * (chunk or 1))
                    mp = jnp.asarray(mp)
                    f = fast_batch(c, cfg, opts, nd, chunk)
                    call, low, comp = compiled_call(f, opts, g, s, mp, p)
                    prof = profile(low, comp)[0] if nd == 1 else {}
                    w, cpu, _ = timed(call, repeats=reps)
                out.append({"batch": b, "variant": name, "wall_s": w, "cpu_s": cpu, **prof})
                log(f"ablation B={b} {name}: {w:.3f} s (cpu {cpu:.3f}) {prof}")
        return out

    def grad_variants(self):
        """(name, loss(gains, masses)) pairs: the mean IAE over the batch, several ways."""
        c, s, p, cfg = self.controller, self.scenario, self.plant, self.config

        def core_loss(gains, m):
            return jnp.mean(core.simulate_batch(c, gains, s, m, plant=p, config=cfg).metrics.iae)

        def fast_loss(opts):
            def loss(gains, m):
                met = jax.vmap(lambda mm: simulate_fast(c, gains, s, mm, p, cfg, opts))(m)
                return jnp.mean(met.iae)

            return loss

        return [
            ("core, plain scan", core_loss),
            ("core-like, checkpoint(body)", fast_loss(CORE_LIKE._replace(remat="body"))),
            ("core-like, nested sqrt(N)", fast_loss(CORE_LIKE._replace(remat="nested"))),
            ("optimised O1+O3+O4, plain scan", fast_loss(FAST)),
            ("optimised O1+O3+O4, nested sqrt(N)", fast_loss(FAST._replace(remat="nested"))),
        ]

    def compile_grad(self, loss, dtype, batch):
        g, m = self.gains(dtype), jnp.asarray(masses_for(batch, dtype))
        t0 = time.perf_counter()
        vg = jax.jit(jax.value_and_grad(loss)).lower(g, m).compile()
        return vg, g, m, time.perf_counter() - t0

    def gradients(self, dtype, batches):
        """value_and_grad of the mean IAE w.r.t. all gains: time, memory, compile time."""
        rows = []
        for b in batches:
            for name, loss in self.grad_variants():
                vg, g, m, t_compile = self.compile_grad(loss, dtype, b)
                fwd = jax.jit(loss).lower(g, m).compile()
                mem = vg.memory_analysis()
                xla_mib = None
                if mem is not None:
                    xla_mib = (
                        mem.temp_size_in_bytes
                        + mem.argument_size_in_bytes
                        + mem.output_size_in_bytes
                    ) / 2**20
                reps = 3 if b <= 64 else 2
                tf, _, _ = timed(fwd, g, m, repeats=reps)
                tg, _, (val, grad) = timed(vg, g, m, repeats=reps)
                rss = self.memory_probe(name, b, dtype) if dtype == np.float32 else None
                gvec = np.array([float(x) for x in grad])
                loops = scan_loops(vg.as_text())
                row = {
                    "batch": b,
                    "variant": name,
                    "forward_s": tf,
                    "value_and_grad_s": tg,
                    "ratio": tg / tf,
                    "compile_s": t_compile,
                    "xla_buffers_mib": xla_mib,
                    "peak_rss_increase_mib": rss,
                    "loss": float(val),
                    "grad_finite": bool(np.all(np.isfinite(gvec))),
                    "grad_max_abs": float(np.max(np.abs(gvec))),
                    "loops_ops_kernels": loops,
                }
                rows.append(row)
                log(
                    f"grad B={b} {name}: fwd {tf:.3f} s, vg {tg:.3f} s (x{tg / tf:.2f}), "
                    f"XLA {xla_mib:.1f} MiB, peak RSS +{rss if rss is None else round(rss, 1)} MiB"
                )
        return rows

    def memory_probe(self, name, batch, dtype):
        """Peak RSS increase (MiB) of the first value_and_grad call, in a fresh process."""
        cmd = [
            sys.executable,
            os.path.abspath(__file__),
            "--duration",
            str(self.args.duration),
            "--memprobe",
            f"{name}|{batch}|{np.dtype(dtype).name}",
        ]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=True)
            return json.loads(proc.stdout.strip().splitlines()[-1])["peak_rss_increase_mib"]
        except (subprocess.SubprocessError, OSError, ValueError, IndexError, KeyError) as err:
            log(f"memory probe failed for {name}, B={batch}: {err}")
            return None

    def agreement(self, fwd64):
        """NumPy and numba against JAX (float64), three horizons/configurations."""
        import numba_loop

        c, p = self.controller, self.plant
        b = self.args.agree_batch
        m = masses_for(b, np.float64)
        checks = []
        cases = [
            ("3 s, exact friction, exact sign", 3.0, SimConfig()),
            ("15 s, friction off, exact sign", self.args.duration, SimConfig(friction="off")),
        ]
        for name, dur, cfg in cases:
            sc = make_scenario("tracking", min(dur, self.args.duration))
            prob = self.problem(np.float64, sc, cfg)
            jx = core.simulate_batch(c, None, sc, m, plant=p, config=cfg).metrics
            nb = numba_loop.simulate_numba(prob, m)
            npy = numpy_loop.simulate_numpy(prob, m)
            checks.append({"case": name, "batch": b, **_compare(jx, nb, npy)})
        # Full horizon, the benchmark model: reuse the float64 forward results.
        row = next((r for r in fwd64["rows"] if r["batch"] == b), None)
        if row is not None and row["_metrics"]["core"] is not None:
            jx, nb, npy = (row["_metrics"][k] for k in ("core", "numba", "numpy"))
            res = {"case": "15 s, exact friction, exact sign (benchmark model)", "batch": b}
            res.update(_compare(jx, nb, npy))
            m_ulp = np.nextafter(m, np.inf)
            jx2 = core.simulate_batch(c, None, self.scenario, m_ulp, plant=p).metrics
            res["jax_self_1ulp"] = _rel_stats(np.asarray(jx2.iae), np.asarray(jx.iae))
            checks.append(res)
        for ch in checks:
            log(f"agreement {ch['case']}: {json.dumps(_strip(ch))}")
        return checks

    def baseline(self):
        import baseline_control

        if not baseline_control.available():
            log("python-control not installed: baseline skipped (pip install control)")
            return None
        prob = self.problem(np.float64)
        w, cpu, out = timed(
            lambda: baseline_control.simulate_control(prob, 1.0), repeats=1, warm=False
        )
        ref = core.simulate(self.controller, None, self.scenario, 1.0).metrics
        res = {
            "wall_s": w,
            "cpu_s": cpu,
            "steps_per_s": self.n_steps / w,
            "iae": out["iae"],
            "jax_iae": float(ref.iae),
            "rel_diff_iae": abs(out["iae"] - float(ref.iae)) / float(ref.iae),
        }
        log(f"python-control input_output_response, 1 run: {w:.2f} s, {res}")
        return res


def run_memprobe(args):
    """Child process of `Bench.memory_probe`: compile, then measure the first call."""
    name, batch, dtype = args.memprobe.split("|")
    jax.config.update("jax_enable_x64", dtype == "float64")
    bench = Bench(args)
    loss = dict(bench.grad_variants())[name]
    vg, g, m, _ = bench.compile_grad(loss, np.dtype(dtype).type, int(batch))
    print(json.dumps({"peak_rss_increase_mib": peak_rss_increase(vg, g, m)}), flush=True)


def _rel_stats(a, b):
    rel = np.abs(np.asarray(a, float) - np.asarray(b, float)) / np.maximum(np.abs(b), 1e-300)
    return {
        "median_rel": float(np.median(rel)),
        "max_rel": float(np.max(rel)),
        "fraction_within_1e-9": float(np.mean(rel <= TOL)),
    }


def _compare(jx, nb, npy):
    """Max |a - b| / max(|b|, 1) over all metrics and runs, and IAE statistics."""
    out = {}
    for label, other in (("numba", nb), ("numpy", npy)):
        if other is None:
            continue
        worst, worst_name = 0.0, None
        for name in numpy_loop.METRICS:
            a = np.asarray(other[name], float)
            ref = np.asarray(getattr(jx, name), float)
            d = float(np.max(np.abs(a - ref) / np.maximum(np.abs(ref), 1.0)))
            if d > worst:
                worst, worst_name = d, name
        out[f"{label}_vs_jax_max_dev"] = worst
        out[f"{label}_vs_jax_worst_metric"] = worst_name
        out[f"{label}_vs_jax_iae"] = _rel_stats(other["iae"], np.asarray(jx.iae))
        out[f"{label}_vs_jax_pass_1e-9"] = worst <= TOL
    if nb is not None and npy is not None:
        out["numba_vs_numpy_max_dev"] = float(
            max(
                np.max(np.abs(np.asarray(nb[k], float) - np.asarray(npy[k], float)))
                / max(1.0, float(np.max(np.abs(np.asarray(npy[k], float)))))
                for k in numpy_loop.METRICS
            )
        )
    return out


def _strip(obj):
    """JSON-friendly copy without private keys and arrays."""
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, list | tuple):
        return [_strip(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# ------------------------------------------------------------------ report
def _fmt(x, digits=3):
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if x == 0:
        return "0"
    if abs(x) >= 1e5 or abs(x) < 1e-3:
        return f"{x:.2e}"
    return f"{x:.{digits}g}"


def forward_table(fwd):
    lines = [
        "| batch B | JAX core s | JAX optimised s | numba s | NumPy s | core/numba | "
        "core/NumPy | optimised/numba | optimised/NumPy | optimised/numba CPU time | "
        "core steps/s | optimised steps/s | numba steps/s | NumPy steps/s |",
        "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in fwd["rows"]:
        co, fa, nb, npy = r["core"], r["fast"], r["numba"], r["numpy"]
        lines.append(
            "| "
            + " | ".join(
                [
                    str(r["batch"]),
                    _fmt(co["wall_s"]),
                    _fmt(fa["wall_s"]),
                    _fmt(nb["wall_s"]) if nb else "not run",
                    _fmt(npy["wall_s"]) if npy else "not run",
                    _fmt(co["wall_s"] / nb["wall_s"]) if nb else "-",
                    _fmt(co["wall_s"] / npy["wall_s"]) if npy else "-",
                    _fmt(fa["wall_s"] / nb["wall_s"]) if nb else "-",
                    _fmt(fa["wall_s"] / npy["wall_s"]) if npy else "-",
                    _fmt(fa["cpu_s"] / nb["cpu_s"]) if nb else "-",
                    _fmt(co["steps_per_s"]),
                    _fmt(fa["steps_per_s"]),
                    _fmt(nb["steps_per_s"]) if nb else "-",
                    _fmt(npy["steps_per_s"]) if npy else "-",
                ]
            )
            + " |"
        )
    return "\n".join(lines)


def grad_table(rows):
    lines = [
        "| B | variant | forward s | value_and_grad s | grad/forward | compile s | "
        "XLA buffers MiB | peak RSS increase MiB | loss | max abs gradient | "
        "scan loops: ops / kernels per step |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['batch']} | {r['variant']} | {_fmt(r['forward_s'])} | "
            f"{_fmt(r['value_and_grad_s'])} | {_fmt(r['ratio'])} | {_fmt(r['compile_s'])} | "
            f"{_fmt(r['xla_buffers_mib'])} | {_fmt(r['peak_rss_increase_mib'])} | "
            f"{r['loss']:.6g} | {_fmt(r['grad_max_abs']) if r['grad_finite'] else 'non-finite'} | "
            + ", ".join(f"{o}/{k}" for o, k in r["loops_ops_kernels"] if o > 20)
            + " |"
        )
    return "\n".join(lines)


def ablation_table(rows):
    lines = [
        "| B | variant | predicted | wall s | CPU s | speed-up vs core (wall) | "
        "ops/step unoptimised | ops/step after fusion | duplication | kernels/step |",
        "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    base = {}
    for r in rows:
        if r["variant"].startswith("core"):
            base[r["batch"]] = r["wall_s"]
        lines.append(
            f"| {r['batch']} | {r['variant']} | {PREDICTED.get(r['variant'], '-')} | "
            f"{_fmt(r['wall_s'])} | {_fmt(r['cpu_s'])} | "
            f"{_fmt(base[r['batch']] / r['wall_s'])} | {_fmt(r.get('ops_unoptimised'))} | "
            f"{_fmt(r.get('ops_fused'))} | {_fmt(r.get('duplication'))} | "
            f"{_fmt(r.get('kernels'))} |"
        )
    return "\n".join(lines)


def agreement_table(checks):
    lines = [
        "| case | B | numba vs JAX max dev | NumPy vs JAX max dev | pass 1e-9 (numba, NumPy) | "
        "IAE rel. dev. median / max (numba) | runs within 1e-9 (numba) | "
        "JAX vs JAX with masses +1 ulp: IAE median / max, within 1e-9 | numba vs NumPy |",
        "|---|---:|---:|---:|---|---|---:|---|---:|",
    ]
    for ch in checks:
        st = ch.get("numba_vs_jax_iae", {})
        self_ = ch.get("jax_self_1ulp")
        lines.append(
            f"| {ch['case']} | {ch['batch']} | {_fmt(ch.get('numba_vs_jax_max_dev'))} | "
            f"{_fmt(ch.get('numpy_vs_jax_max_dev'))} | "
            f"{_fmt(ch.get('numba_vs_jax_pass_1e-9'))}, {_fmt(ch.get('numpy_vs_jax_pass_1e-9'))} | "
            f"{_fmt(st.get('median_rel'))} / {_fmt(st.get('max_rel'))} | "
            f"{_fmt(st.get('fraction_within_1e-9'))} | "
            + (
                f"{_fmt(self_['median_rel'])} / {_fmt(self_['max_rel'])}, "
                f"{_fmt(self_['fraction_within_1e-9'])}"
                if self_
                else "-"
            )
            + f" | {_fmt(ch.get('numba_vs_numpy_max_dev'))} |"
        )
    return "\n".join(lines)


def targets(res):
    """The issue's targets (float32, after compilation), evaluated on this run."""
    out = []
    f32 = res.get("float32", {})
    row = next((r for r in f32.get("forward", {}).get("rows", []) if r["batch"] == 1024), None)
    if row:
        for impl in ("core", "fast"):
            ratio = row["numba"]["wall_s"] / row[impl]["wall_s"]
            cpu_ratio = row["numba"]["cpu_s"] / row[impl]["cpu_s"]
            out.append(
                (
                    f"1024-mass batch >= 2x faster than numba ({row['numba']['threads']} threads), "
                    f"{'shipped' if impl == 'core' else 'optimised'}",
                    f"{ratio:.2f}x wall (CPU time {cpu_ratio:.2f}x)",
                    ratio >= 2.0,
                )
            )
    for r in f32.get("gradients", []):
        if r["batch"] == 1024 and r["variant"] in (
            "core, plain scan",
            "optimised O1+O3+O4, nested sqrt(N)",
        ):
            out.append(
                (
                    f"value_and_grad(1024) <= 4x forward: {r['variant']}",
                    f"{r['ratio']:.2f}x",
                    r["ratio"] <= 4.0,
                )
            )
            mem = max(r["xla_buffers_mib"] or 0, r["peak_rss_increase_mib"] or 0)
            out.append(
                (f"gradient peak memory <= 2 GiB: {r['variant']}", f"{mem:.0f} MiB", mem <= 2048)
            )
    comp = f32.get("compile", {})
    if comp:
        worst = max(v["total_s"] for v in comp.values())
        out.append(("compile time <= 5 s (trace + lower + compile)", f"{worst:.2f} s", worst <= 5))
    rc = f32.get("recompile")
    if rc:
        ok = (
            rc["simulate_new_entries"] == 1
            and rc["simulate_batch_new_entries"] == 1
            and rc["counted_traces_for_3_gain_mass_sets"] == 1
        )
        out.append(("no recompilation when only gains or masses change", json.dumps(rc), ok))
    return out


def write_report(res, path):
    m = res["machine"]
    lines = [
        "# Performance\n\n",
        "",
        "## Results of the last run",
        "",
        "Measured by `benchmarks/run.py` (`make bench`); every number below comes from one run",
        "of it, in one process. Model: `tracking`, SM-ADRC with the exact sign, paper preset",
        f"(exact friction, no voltage limit, Ts = 1 ms), {res['duration']} s = {res['n_steps']}",
        "steps per run, tip-mass ratios geomspace(0.2, 18, B) (all stable). Times are wall-clock",
        "minima over repeats, after compilation; ratios are time ratios from the same run",
        "(< 1: the first is faster).",
        "",
        "## Machine and command",
        "",
        f"- command: `{res['command']}`",
        f"- date: {res['date']}; run took {res['total_s']:.0f} s",
        f"- CPU: {m['cpu']}, {m['cores']} cores, {m['memory_gib']} GiB RAM; {m['os']}",
        f"- versions: {', '.join(f'{k} {v}' for k, v in m['versions'].items())}",
        f"- JAX devices: {', '.join(m['jax_devices'])} (host devices split per core, used only by",
        "  the sharded variant)",
        f"- load average at start / end: {m['load_average_start']} / {res.get('load_end')} (the",
        "  machine is shared with other jobs; see the CPU-time columns of the ablation)",
        "",
    ]
    for key, title in (("float32", "float32"), ("float64", "float64")):
        sec = res.get(key)
        if not sec:
            continue
        lines += [f"## Forward runs, {title}", ""]
        lines.append(forward_table(sec["forward"]))
        lines += [
            "",
            f"numba kernel compile time: {sec['forward']['numba_compile_s']:.2f} s; "
            f"numba threads: {res['threads']}. `optimised` = O1 + O3 + O4 (+ O5 for batches: "
            f"sharded over {res['devices']} host devices; chunks: {res['chunk']}). "
            "Relative IAE difference optimised vs shipped, median / max over the batch "
            "(rounding differences amplified by the exact sign and stick-slip over 15 s; see "
            "the agreement section): "
            + ", ".join(
                f"B={r['batch']}: {_fmt(r['fast_vs_core_median_rel_iae'])} / "
                f"{_fmt(r['fast_vs_core_max_rel_iae'])}"
                for r in sec["forward"]["rows"]
            )
            + ".",
            "",
        ]
        if sec.get("compile"):
            lines += ["Compile times (s):", ""]
            lines += ["| function | trace + lower | compile | total |", "|---|---:|---:|---:|"]
            for k, v in sec["compile"].items():
                lines.append(
                    f"| {k} | {_fmt(v['trace_lower_s'])} | {_fmt(v['compile_s'])} | "
                    f"{_fmt(v['total_s'])} |"
                )
            lines.append("")
        if sec.get("gradients"):
            lines += [
                f"## Gradients, {title}: `value_and_grad` of the mean IAE w.r.t. the gains",
                "",
            ]
            lines.append(grad_table(sec["gradients"]))
            lines += [
                "",
                "XLA buffers = argument + output + temporary buffers of the compiled executable",
                "(its buffer assignment, the memory it allocates); peak RSS increase = the",
                "process's measured high-water mark during the call minus its RSS before it.",
                "",
            ]
        if sec.get("ablation"):
            lines += [f"## Profile and optimisations, {title}", ""]
            lines.append(ablation_table(sec["ablation"]))
            lines.append("")
    if res.get("agreement"):
        lines += ["## Agreement of the NumPy and numba loops with JAX (float64)", ""]
        lines.append(agreement_table(res["agreement"]))
        lines += [
            "",
            "max dev = max over runs and metrics of |a - b| / max(|b|, 1); pass = max dev <= 1e-9.",
            "",
        ]
    if res.get("baseline"):
        b = res["baseline"]
        single = next(
            (
                r
                for r in res.get("float64", {}).get("forward", {}).get("rows", [])
                if r["batch"] == 1
            ),
            None,
        )
        lines += [
            "## Baseline: python-control `input_output_response` (float64, one run, m = m0)",
            "",
            f"- {b['wall_s']:.2f} s per 15 s run ({_fmt(b['steps_per_s'])} steps/s); IAE "
            f"{b['iae']:.10g} vs JAX {b['jax_iae']:.10g} (rel. diff {_fmt(b['rel_diff_iae'])})",
        ]
        if single:
            lines.append(
                f"- JAX core single run (float64) {single['core']['wall_s']:.3f} s: "
                f"python-control / JAX = {b['wall_s'] / single['core']['wall_s']:.0f}x slower"
            )
        lines.append("")
    if res.get("targets"):
        lines += ["## Targets (float32, after compilation)", "", "| target | measured | met |"]
        lines.append("|---|---|---|")
        for name, val, ok in res["targets"]:
            lines.append(f"| {name} | {val} | {'yes' if ok else 'NO'} |")
        lines.append("")
    generated = "\n".join(lines[2:]).strip()
    text = None
    if os.path.exists(path):
        with open(path) as f:
            old = f.read()
        if BEGIN in old and END in old:
            head, rest = old.split(BEGIN, 1)
            text = head + BEGIN + "\n" + generated + "\n" + END + rest.split(END, 1)[1]
    if text is None:
        text = "\n".join(lines[:2]) + BEGIN + "\n" + generated + "\n" + END + "\n"
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


# docs/performance.md keeps its hand-written text; only the part between these markers is
# rewritten by each run.
BEGIN = "<!-- BEGIN GENERATED by benchmarks/run.py: do not edit by hand -->"
END = "<!-- END GENERATED -->"


# ------------------------------------------------------------------ main
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small smoke run (written to results/)")
    p.add_argument("--duration", type=float, default=None, help="scenario length in s (15)")
    p.add_argument("--batches", default=None, help="comma-separated batch sizes")
    p.add_argument("--f64-batches", default=None, help="float64 batch sizes")
    p.add_argument("--grad-batches", default=None, help="gradient batch sizes (64,1024)")
    p.add_argument("--numpy-max", type=int, default=None, help="largest batch for the NumPy loop")
    p.add_argument("--numba-max", type=int, default=None, help="largest batch for the numba loop")
    p.add_argument(
        "--f64-loops-max", type=int, default=None, help="largest float64 batch for NumPy/numba"
    )
    p.add_argument("--threads", type=int, default=N_HOST_DEVICES, help="numba threads")
    p.add_argument("--devices", type=int, default=N_HOST_DEVICES, help="host devices to shard on")
    p.add_argument(
        "--chunk",
        type=int,
        default=0,
        help="runs per chunk per device in the optimised batch (0: none)",
    )
    p.add_argument("--agree-batch", type=int, default=None, help="batch of the agreement checks")
    p.add_argument("--skip-f64", action="store_true")
    p.add_argument("--out", default=None, help="markdown report path")
    p.add_argument("--json", default=None, help="JSON results path")
    p.add_argument("--memprobe", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    q = args.quick

    def ints(text, default):
        if text is None:
            return default
        try:
            vals = [int(x) for x in text.split(",") if x.strip()]
        except ValueError:
            p.error(f"batch sizes must be comma-separated integers >= 1; got {text!r}")
        if not vals or min(vals) < 1:
            p.error(f"batch sizes must be comma-separated integers >= 1; got {text!r}")
        return vals

    args.duration = args.duration or (1.5 if q else 15.0)
    if not (math.isfinite(args.duration) and args.duration > 0):
        p.error(f"--duration must be a time in s, > 0; got {args.duration}")
    args.batches = ints(args.batches, [1, 64, 256] if q else [1, 64, 1024, 16384, 65536])
    args.f64_batches = ints(args.f64_batches, [1, 64, 256] if q else [1, 64, 1024, 16384])
    args.grad_batches = ints(args.grad_batches, [16, 64] if q else [64, 1024])
    args.numpy_max = args.numpy_max or (256 if q else 16384)
    args.numba_max = args.numba_max or (256 if q else 16384)
    args.f64_loops_max = args.f64_loops_max or (256 if q else 1024)
    args.agree_batch = args.agree_batch or (64 if q else 1024)
    if args.devices < 1 or args.devices > len(jax.devices()):
        p.error(f"--devices must be between 1 and {len(jax.devices())}; got {args.devices}")
    if args.threads < 1 or args.chunk < 0:
        p.error("--threads must be >= 1 and --chunk >= 0")
    args.chunk = args.chunk or None
    args.out = args.out or os.path.join(ROOT, "results" if q else "docs", "performance.md")
    args.json = args.json or os.path.join(
        ROOT, "results", "bench_quick.json" if q else "bench.json"
    )
    return args


def main(argv=None):
    args = parse_args(argv)
    if args.memprobe:
        run_memprobe(args)
        return
    t_start = time.perf_counter()
    res = {
        "command": " ".join(
            ["python benchmarks/run.py", *(shlex.quote(a) for a in (argv or sys.argv[1:]))]
        ),
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": machine_description(),
        "duration": args.duration,
        "threads": args.threads,
        "devices": args.devices,
        "chunk": args.chunk,
    }
    log(f"machine: {res['machine']}")
    for dtype_name in ("float32", "float64"):
        if dtype_name == "float64" and args.skip_f64:
            continue
        jax.config.update("jax_enable_x64", dtype_name == "float64")
        dtype = np.float32 if dtype_name == "float32" else np.float64
        bench = Bench(args)
        res["n_steps"] = bench.n_steps
        sec = {}
        log(f"=== {dtype_name} ===")
        sec["compile"] = bench.compile_times(dtype)
        sec["recompile"] = bench.recompile_check(dtype)
        batches = args.batches if dtype_name == "float32" else args.f64_batches
        loops_max = args.numpy_max if dtype_name == "float32" else args.f64_loops_max
        sec["forward"] = bench.forward(dtype, batches, loops_max, dtype_name)
        sec["gradients"] = bench.gradients(dtype, args.grad_batches)
        if dtype_name == "float32":
            abl = [b for b in (1, 1024 if not args.quick else 256) if b in batches or b == 1]
            big = [b for b in batches if b > 1024]
            sec["ablation"] = bench.ablation(dtype, abl + big[:1])
        else:
            res["agreement"] = bench.agreement(sec["forward"])
            res["baseline"] = bench.baseline()
        res[dtype_name] = sec
    jax.config.update("jax_enable_x64", False)
    res["targets"] = targets(res)
    res["load_end"] = _load()
    res["total_s"] = time.perf_counter() - t_start
    write_report(res, args.out)
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
        json.dump(_strip(res), f, indent=1, default=str)
    for name, val, ok in res["targets"]:
        log(f"target {'met' if ok else 'NOT met'}: {name}: {val}")
    log(f"wrote {args.out} and {args.json} in {res['total_s']:.0f} s")


if __name__ == "__main__":
    main()
