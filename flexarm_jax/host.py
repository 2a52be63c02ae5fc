"""XLA settings for the host, set in ``XLA_FLAGS`` before JAX starts its backend.

`use_all_cores` is what every command (`flexarm sweep / tune / stress / reproduce`,
``make tune``, the benchmarks) calls first:

- one XLA CPU device per core (``--xla_force_host_platform_device_count``), so a batch is
  split over the cores (`sharding`);
- XLA:CPU's multi-output fusion (``xla_cpu_use_multi_output_fusion``, a backend option):
  sibling outputs of one loop body are computed in one kernel instead of each output's
  kernel recomputing what they share. The engine then materialises nothing by hand
  (`simulate._region`). It pays most at few substeps (docs/performance.md, O9, measures S = 1
  and S = 100);
- XLA's copy insertion with region analysis (``xla_cpu_copy_insertion_use_region_analysis``):
  fewer copies of the loop state inside the loop body (2 instead of 3 full-batch copies a
  period in the sweep engine), the same arithmetic (metrics equal bit for bit; O16 in
  docs/performance.md);
- JAX's persistent compilation cache (`use_compile_cache`): compiled programs are kept on
  disk (``~/.cache/flexarm-jax/xla``, or ``$XDG_CACHE_HOME/flexarm-jax/xla``), so the second
  ``flexarm sweep`` (or tune, stress, reproduce) with the same model, batch and flags starts
  without compiling (docs/performance.md measures a cold and a warm whole-process sweep).
  JAX keys each entry by the program, the jax/jaxlib version and the XLA flags; it locks
  writes between processes and keeps at most 1 GiB (least recently used go first).

Library users get the same by calling ``flexarm_jax.host.use_all_cores()`` before their first
JAX computation (or by setting the flags themselves); without them the engine falls back to
its own regions (O3), with equal metrics to rounding.

``FLEXARM_XLA_FUSION=0`` in the environment keeps the fusion off (and the copy analysis with
it: the two are the flags of one measured setting), ``FLEXARM_COMPILE_CACHE=0``
the disk cache (a cache directory of your own, ``JAX_COMPILATION_CACHE_DIR`` or JAX's config,
is kept as it is). XLA:CPU 0.10's multi-output fusion aborts the process ("Check failed:
GetNumDims() == other.GetNumResults()") on a vmapped dynamic index into an array in the loop
state; the shipped plants avoid that (the delay buffer uses one-hot masks), a plant or
controller of your own might not.
"""

from __future__ import annotations

import importlib.util
import os
import sys

DEVICE_COUNT_FLAG = "--xla_force_host_platform_device_count"
MULTI_OUTPUT_FUSION = "xla_cpu_use_multi_output_fusion"
_EXTRA_OPTIONS_FLAG = "--xla_backend_extra_options"
FUSION_FLAG = f"{_EXTRA_OPTIONS_FLAG}={MULTI_OUTPUT_FUSION}"
_COPY_ANALYSIS = "--xla_cpu_copy_insertion_use_region_analysis"
COPY_ANALYSIS_FLAG = f"{_COPY_ANALYSIS}=true"
_ACCELERATOR_PLUGINS = ("jax_cuda12_plugin", "jax_cuda13_plugin", "jax_rocm60_plugin", "libtpu")


def backend_started() -> bool:
    """Whether JAX has started its backend (XLA_FLAGS is read then, and only then)."""
    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge

    started = getattr(xla_bridge, "backends_are_initialized", None)
    return bool(started()) if started is not None else True


def _runs_on_cpu() -> bool:
    platforms = os.environ.get("JAX_PLATFORMS", "")
    if platforms:
        return platforms.split(",")[0].strip() == "cpu"
    return not any(importlib.util.find_spec(name) for name in _ACCELERATOR_PLUGINS)


CACHE_DIR_ENV = "JAX_COMPILATION_CACHE_DIR"
# JAX caches only programs that took at least this long to compile (its default, 1 s, would
# skip the sweep's ~0.5 s chunk program)
CACHE_MIN_COMPILE_S = 0.1
CACHE_MAX_BYTES = 1 << 30  # least recently used programs go beyond 1 GiB (make tune: ~7 MB)


def default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "flexarm-jax", "xla")


def use_compile_cache(path: str | None = None):
    """Turn on JAX's persistent compilation cache in ``path`` (default `default_cache_dir`),
    caching programs that took at least `CACHE_MIN_COMPILE_S` to compile, at most
    `CACHE_MAX_BYTES` in all; nothing with ``FLEXARM_COMPILE_CACHE=0``, without the
    ``filelock`` package, or when a cache directory is already set. Takes effect if called
    before the process's first compilation."""
    if os.environ.get("FLEXARM_COMPILE_CACHE", "1") == "0":
        return
    import jax

    if os.environ.get(CACHE_DIR_ENV) or jax.config.jax_compilation_cache_dir:
        return
    # Only with filelock (a dependency), which JAX needs to lock writes and evict. Every writer
    # of the folder must evict: JAX's eviction reads each entry's access-time file, which a
    # writer without a size bound does not write (its later writes then fail with a warning).
    if not importlib.util.find_spec("filelock"):
        return
    jax.config.update("jax_compilation_cache_dir", path or default_cache_dir())
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)


def use_all_cores(n: int | None = None, *, fusion: bool = True, compile_cache: bool = True):
    """Set one XLA CPU device per core (or ``n``; ``n = 1``: a single device) and, with
    ``fusion`` (and no ``FLEXARM_XLA_FUSION=0``) and when JAX will run on the CPU, XLA:CPU's
    multi-output fusion and copy insertion with region analysis; with ``compile_cache``,
    `use_compile_cache`. Only before JAX's backend starts (afterwards, e.g. on a second call in
    one process, nothing changes); flags already in ``XLA_FLAGS`` are kept as they are."""
    if backend_started():
        return
    if compile_cache:
        use_compile_cache()
    flags = os.environ.get("XLA_FLAGS", "").split()
    if not any(f.startswith(DEVICE_COUNT_FLAG) for f in flags):
        n = n or max(1, min(os.cpu_count() or 1, 8))
        flags.append(f"{DEVICE_COUNT_FLAG}={n}")
    fusion = fusion and os.environ.get("FLEXARM_XLA_FUSION", "1") != "0"
    if fusion and _runs_on_cpu():
        if not any(f.startswith(_EXTRA_OPTIONS_FLAG) for f in flags):
            flags.append(FUSION_FLAG)
        if not any(f.startswith(_COPY_ANALYSIS) for f in flags):
            flags.append(COPY_ANALYSIS_FLAG)
    os.environ["XLA_FLAGS"] = " ".join(flags)


def multi_output_fusion() -> bool:
    """Whether XLA:CPU's multi-output fusion was requested in ``XLA_FLAGS`` (read when a
    program is traced; the flags take effect when the backend starts)."""
    for flag in os.environ.get("XLA_FLAGS", "").split():
        if flag.startswith(_EXTRA_OPTIONS_FLAG + "="):
            options = flag.split("=", 1)[1].split(",")
            if any(o.split("=", 1)[0] == MULTI_OUTPUT_FUSION for o in options):
                return True
    return False
