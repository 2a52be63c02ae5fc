"""Measurement helpers of the benchmarks: timing, memory, machine description, and a profile
of XLA's compiled program (operations and kernels per scan iteration)."""

from __future__ import annotations

import importlib
import math
import os
import platform
import re
import time

import jax
import numpy as np

MASS_RANGE = (0.2, 18.0)


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def masses_for(batch: int, dtype) -> np.ndarray:
    """The benchmark's tip-mass ratios: geomspace(0.2, 18, B) (every run stable)."""
    return np.geomspace(*MASS_RANGE, batch).astype(dtype)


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


def _strip(obj):
    """JSON-friendly copy without private keys and arrays."""
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, list | tuple):
        return [_strip(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def xla_buffers_mib(compiled):
    """Argument + output + temporary buffers of a compiled executable (MiB), or None."""
    mem = compiled.memory_analysis()
    if mem is None:
        return None
    total = mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes
    return total / 2**20
