"""Test configuration: float64 for numerical checks (as diffrax's tests do)."""

import os
import sys

from flexarm_jax import host  # imports JAX; its backend starts below

# XLA:CPU's multi-output fusion, as every command sets it (`host.use_all_cores`): the tests run
# the engine the product runs. tests/test_host.py checks the fallback without it.
if host.MULTI_OUTPUT_FUSION not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {host.FUSION_FLAG}".strip()

import tempfile

import jax

jax.config.update("jax_enable_x64", True)
# A compilation cache of this test session's own (empty at its start, shared by its workers):
# the processes the tests spawn (the tuner's workers take the parent's JAX settings) load the
# programs this process has compiled instead of compiling them again.
run = os.environ.get("PYTEST_XDIST_TESTRUNUID", str(os.getpid()))
cache = os.path.join(tempfile.gettempdir(), f"flexarm-tests-{run}")
host.use_compile_cache(cache)
# ... and every process the tests start (commands, notebook kernels) uses it too, through the
# environment variables JAX reads its settings from
os.environ.setdefault(host.CACHE_DIR_ENV, cache)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", str(host.CACHE_MIN_COMPILE_S))
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(host.CACHE_MAX_BYTES))
# Start the backend now, with the devices of the environment: in-process CLI calls (which set
# one XLA CPU device per core only before the backend starts) then cannot change the device
# count of the tests that follow them in this worker.
jax.devices()

sys.path.insert(0, os.path.dirname(__file__))
