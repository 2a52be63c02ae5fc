"""XLA host settings (`flexarm_jax.host`): the flags every command sets, and the engine's two
paths (XLA:CPU multi-output fusion on: no hand-made regions; off: `lax.cond` regions), which
give the same metrics to rounding."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np

from flexarm_jax import host

PROGRAM = textwrap.dedent(
    """
    import json, os, re
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    import flexarm_jax as fj
    from flexarm_jax import host
    from flexarm_jax.params import SimConfig

    config = SimConfig(substeps=4, forward_only=os.environ.get("FORWARD_ONLY") == "1")
    masses = np.geomspace(0.2, 18.0, 5)
    args = ("sm-adrc", None, fj.make_scenario("tracking", duration=2.0), masses)
    res = fj.simulate_batch(*args, config=config)
    hlo = jax.jit(lambda m: fj.simulate_batch(*args[:3], m, config=config).metrics.iae).lower(
        masses).compile().as_text()
    print("RESULT " + json.dumps({
        "fusion": host.multi_output_fusion(),
        "conditionals": len(re.findall(r" conditional\\(", hlo)),
        "copies": len(re.findall(r" copy\\(", hlo)),
        "metrics": {k: np.asarray(v, float).tolist() for k, v in res.metrics._asdict().items()},
    }))
    """
)


def _run(flags, forward_only=False):
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu", XLA_FLAGS=" ".join(flags), FORWARD_ONLY=str(int(forward_only)))
    proc = subprocess.run(
        [sys.executable, "-c", PROGRAM], env=env, capture_output=True, text=True, timeout=240
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def test_engine_with_and_without_multi_output_fusion_gives_equal_metrics():
    fused = _run([host.FUSION_FLAG])
    regions = _run([])
    assert fused["fusion"] and not regions["fusion"]
    # the fallback materialises its period update and check as always-taken conditionals
    assert fused["conditionals"] == 0 and regions["conditionals"] >= 2
    for key, a in fused["metrics"].items():
        np.testing.assert_allclose(a, regions["metrics"][key], rtol=1e-9, atol=1e-12, err_msg=key)


def test_copy_insertion_with_region_analysis_removes_copies_and_changes_no_bit():
    """O16: the flag `use_all_cores` adds next to the fusion leaves fewer copies in the
    compiled program (a forward-only batch, as the sweeps run) and every metric bit for bit the
    same as with the fusion alone."""
    fused = _run([host.FUSION_FLAG], forward_only=True)
    analysed = _run([host.FUSION_FLAG, host.COPY_ANALYSIS_FLAG], forward_only=True)
    assert analysed["copies"] < fused["copies"]
    assert analysed["metrics"] == fused["metrics"]


def test_use_all_cores_sets_its_flags_once_and_keeps_the_users(monkeypatch):
    monkeypatch.setenv("FLEXARM_COMPILE_CACHE", "0")  # this test process keeps no disk cache
    monkeypatch.setattr(host, "backend_started", lambda: False)
    monkeypatch.setattr(host, "_runs_on_cpu", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "")
    host.use_all_cores(3)
    flags = os.environ["XLA_FLAGS"].split()
    assert flags == [f"{host.DEVICE_COUNT_FLAG}=3", host.FUSION_FLAG, host.COPY_ANALYSIS_FLAG]
    assert host.multi_output_fusion()
    host.use_all_cores(5)  # a second call changes nothing
    assert os.environ["XLA_FLAGS"].split() == flags
    # the user's own device count and backend options win; fusion=False leaves it off
    monkeypatch.setenv("XLA_FLAGS", f"{host.DEVICE_COUNT_FLAG}=1 --xla_backend_extra_options=a=1")
    host.use_all_cores()
    assert os.environ["XLA_FLAGS"].split()[0] == f"{host.DEVICE_COUNT_FLAG}=1"
    assert not host.multi_output_fusion()
    # and so does their own copy-analysis setting
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_copy_insertion_use_region_analysis=false")
    host.use_all_cores(2)
    assert host.COPY_ANALYSIS_FLAG not in os.environ["XLA_FLAGS"].split()
    assert "--xla_cpu_copy_insertion_use_region_analysis=false" in os.environ["XLA_FLAGS"]
    monkeypatch.setenv("XLA_FLAGS", "")
    host.use_all_cores(2, fusion=False)
    assert not host.multi_output_fusion()
    monkeypatch.setenv("XLA_FLAGS", "")
    monkeypatch.setenv("FLEXARM_XLA_FUSION", "0")
    host.use_all_cores(2)
    assert os.environ["XLA_FLAGS"] == f"{host.DEVICE_COUNT_FLAG}=2"
    monkeypatch.delenv("FLEXARM_XLA_FUSION")
    # once the backend runs, the flags can no longer change
    monkeypatch.setattr(host, "backend_started", lambda: True)
    monkeypatch.setenv("XLA_FLAGS", "")
    host.use_all_cores(4)
    assert os.environ["XLA_FLAGS"] == ""


def test_no_fusion_option_where_jax_runs_on_an_accelerator(monkeypatch):
    monkeypatch.setenv("FLEXARM_COMPILE_CACHE", "0")
    monkeypatch.setattr(host, "backend_started", lambda: False)
    monkeypatch.setenv("JAX_PLATFORMS", "cuda")
    monkeypatch.setenv("XLA_FLAGS", "")
    host.use_all_cores(2)
    assert os.environ["XLA_FLAGS"] == f"{host.DEVICE_COUNT_FLAG}=2"


def test_commands_keep_compiled_programs_on_disk_with_equal_results(tmp_path):
    """`host.use_compile_cache` (set by every command): the first `flexarm sweep` writes its
    compiled chunk program under $XDG_CACHE_HOME/flexarm-jax/xla, the second reads it and
    gets bitwise the same metrics; FLEXARM_COMPILE_CACHE=0 and a cache directory of the
    user's own are respected."""
    cmd = [sys.executable, "-m", "flexarm_jax.cli", "sweep", "--controller", "pid"]
    cmd += ["--scenario", "tracking", "--mass-ratio-range", "0.5", "4", "8"]
    cmd += ["--duration", "1.5", "--no-progress", "--devices", "1"]
    base = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "FLEXARM_"))}

    def sweep(name, **env):
        out = tmp_path / f"{name}.npz"
        proc = subprocess.run(
            [*cmd, "--out", str(out)],
            env={**base, "JAX_PLATFORMS": "cpu", **env},
            capture_output=True,
            text=True,
            timeout=240,
        )
        assert proc.returncode == 0, proc.stderr
        with np.load(out) as f:
            return {k: f[k] for k in f.files if k.startswith("metric_")}

    xdg = tmp_path / "xdg"
    cache = xdg / "flexarm-jax" / "xla"
    off = sweep("off", XDG_CACHE_HOME=str(xdg), FLEXARM_COMPILE_CACHE="0")
    assert not cache.exists()
    cold = sweep("cold", XDG_CACHE_HOME=str(xdg))

    def programs(folder):
        return sorted(p.name for p in folder.iterdir() if p.name.endswith("-cache"))

    entries = programs(cache)
    assert entries and all(name.startswith("jit_") for name in entries)
    warm = sweep("warm", XDG_CACHE_HOME=str(xdg))
    assert programs(cache) == entries  # read, nothing new compiled
    own = tmp_path / "own"
    mine = {
        "JAX_COMPILATION_CACHE_DIR": str(own),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    }
    sweep("own", XDG_CACHE_HOME=str(xdg), **mine)
    assert any(own.iterdir())
    for key, value in off.items():
        np.testing.assert_array_equal(cold[key], value, err_msg=key)
        np.testing.assert_array_equal(warm[key], value, err_msg=key)
