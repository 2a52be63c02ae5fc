"""Sharding: the batch axis split over 2 forced CPU devices, and over 2 processes
(jax.distributed on localhost), gives the same results as one device.

The device count is fixed when JAX starts, so these checks run in small subprocesses
(short horizons); the main pytest process keeps its single device.
"""

import json
import os
import socket
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from flexarm_jax import sharding
from flexarm_jax.scenarios import make_scenario
from flexarm_jax.sweep import SweepResult, sweep_grid

TIMEOUT = 240


def _env(n_devices=None):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    key = "--xla_force_host_platform_device_count"
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith(key)]
    if n_devices:
        flags.append(f"{key}={n_devices}")
    env["XLA_FLAGS"] = " ".join(flags)
    return env


TWO_DEVICES = textwrap.dedent(
    """
    import json
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from flexarm_jax import sharding
    from flexarm_jax.controllers import make_controller
    from flexarm_jax.scenarios import make_scenario
    from flexarm_jax.sweep import evaluate_points, sweep_grid

    sc = make_scenario("tracking", duration=2.0)
    out = {"devices": jax.device_count()}
    masses = np.geomspace(0.05, 25.0, 13)  # 13 x 3 = 39 points: 2 chunks of 2 x 16, padded
    for name, options in (("adrc", {}), ("sm-adrc", {"sign": "exact"})):
        ctrl = make_controller(name, **options)
        a = sweep_grid(ctrl, None, sc, masses, ["wc=3:8:3"], chunk_size=16, mesh="auto")
        b = sweep_grid(ctrl, None, sc, masses, ["wc=3:8:3"], chunk_size=16, mesh=None)
        out[name] = {
            # same runs, same flags; values equal to floating-point rounding (the sharded
            # program is compiled separately and may fuse differently: last-bit differences)
            "equal": all(
                np.array_equal(a.metrics[k], b.metrics[k])
                if a.metrics[k].dtype == bool
                else np.allclose(a.metrics[k], b.metrics[k], rtol=1e-6, atol=1e-9)
                for k in a.metrics
            ),
            "sharded": a.info["devices"], "unsharded": b.info["devices"],
            "diverged": int(a.metrics["diverged"].sum()), "chunks": a.info["chunks"],
        }
    one = evaluate_points("pid", None, sc, masses, mesh=1)
    two = evaluate_points("pid", None, sc, masses, mesh=2)
    out["evaluate_points_equal"] = all(
        np.array_equal(one[k], two[k])
        if one[k].dtype == bool
        else np.allclose(one[k], two[k], rtol=1e-6, atol=1e-9)
        for k in one
    )
    from flexarm_jax.tuning.config import load_config
    from flexarm_jax.tuning.evaluate import Budget, Case
    from flexarm_jax.tuning.pipeline import polish_settings
    from flexarm_jax.tuning.polish import smoothed_gradients
    from flexarm_jax.tuning.targets import GainSpace

    # the polish's forward-mode gradient (tangents over the whole batch) under shard_map
    space, pcfg = GainSpace.default("pid"), polish_settings(load_config())
    theta = np.stack([space.encode(), space.encode() + 0.1])
    cases = (Case("tracking", 0.5), Case("tracking", 4.0), Case("varying-mass"))
    grads = [
        smoothed_gradients(space, theta, cases, pcfg, np.random.default_rng(0), vmax=10.0,
                           duration=1.0, mesh=m, budget=Budget(), stage="polish")
        for m in (None, sharding.resolve_mesh("auto"))
    ]
    out["polish_equal"] = all(
        np.allclose(a, b, rtol=1e-9, atol=1e-12) for a, b in zip(*grads)
    )
    mesh = sharding.batch_mesh()
    f = sharding.batch_jit(lambda shared, b: b * shared, mesh)
    y = f(np.float64(2.0), sharding.put_batched(np.arange(32.0), mesh))
    out["output_devices"] = len(y.sharding.device_set)
    out["shard_shapes"] = [list(s.data.shape) for s in y.addressable_shards]
    out["values_ok"] = bool(np.array_equal(sharding.to_host(y), 2 * np.arange(32.0)))
    print("RESULT " + json.dumps(out))
    """
)


def _result(proc):
    assert proc.returncode == 0, proc.stdout + proc.stderr
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def _on_two_devices(code: str) -> dict:
    """The RESULT dict that ``code`` prints, run in a process with 2 XLA CPU devices."""
    proc = subprocess.run(
        [sys.executable, "-c", code], env=_env(2), capture_output=True, text=True, timeout=TIMEOUT
    )
    return _result(proc)


def test_sharded_equals_unsharded_on_two_cpu_devices():
    out = _on_two_devices(TWO_DEVICES)
    assert out["devices"] == 2
    for name in ("adrc", "sm-adrc"):
        r = out[name]
        assert r["equal"], r
        assert r["sharded"]["sharded"] and r["sharded"]["n_devices"] == 2
        assert not r["unsharded"]["sharded"] and r["chunks"] == 2
    assert out["adrc"]["diverged"] > 0  # diverged runs are sharded like the others
    assert out["evaluate_points_equal"]
    assert out["output_devices"] == 2 and out["shard_shapes"] == [[16], [16]]
    assert out["values_ok"]
    assert out["polish_equal"]


SIDE_BY_SIDE = textwrap.dedent(
    """
    import json
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from flexarm_jax import sharding
    from flexarm_jax.tuning.evaluate import (
        SCORE_METRICS, Budget, Model, benchmark_cases, device_groups, evaluate, evaluate_models
    )
    from flexarm_jax.tuning.targets import GainSpace

    mesh = sharding.resolve_mesh("auto")
    space = GainSpace.default("sm-adrc")
    cases = benchmark_cases()
    thetas = space.encode()[None] + 0.2 * np.random.default_rng(3).standard_normal((3, 5))
    models = [Model(substeps=s, x64=True) for s in (3, 6)]
    kw = {"duration": 1.5, "mesh": mesh, "metrics": SCORE_METRICS}
    budget = Budget()
    side = evaluate_models(space, thetas, cases, models, budget=budget, stage="x", **kw)
    alone = [evaluate(space, thetas, cases, m, **kw) for m in models]
    groups = device_groups(mesh, 2)
    many = evaluate_models(space, np.repeat(thetas, 20, axis=0), cases, models, **kw)
    out = {
        "groups": [[d.id for d in g.devices.flat] for g in groups],
        "none": [device_groups(mesh, 3) is None, device_groups(None, 2) is None],
        "equal": all(
            np.array_equal(a.iae, b.iae) and np.array_equal(a.diverged, b.diverged)
            for a, b in zip(side, alone)
        ),
        "differ": bool(not np.array_equal(side[0].iae, side[1].iae)),
        "runs": budget.runs["x"],
        "many_equal": bool(np.array_equal(many[1].iae[::20], side[1].iae)),
    }
    print("RESULT " + json.dumps(out))
    """
)


def test_tuner_runs_the_judge_substeps_side_by_side_with_equal_values():
    """`evaluate_models` on 2 devices: S = 3 on one, S = 6 on the other at once, the values of
    one after the other on both; above `SIDE_BY_SIDE_RUNS` runs, both on both devices."""
    out = _on_two_devices(SIDE_BY_SIDE)
    assert out["groups"] == [[0], [1]] and out["none"] == [True, True]
    assert out["equal"] and out["differ"] and out["many_equal"]
    assert out["runs"] == 2 * 3 * 6


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_jax_distributed_cli(tmp_path):
    """The documented multi-host path: every process runs the same `flexarm sweep`."""
    port = _free_port()
    out = tmp_path / "mp.npz"
    args = [
        "sweep",
        "--controller",
        "adrc",
        "--duration",
        "2",
        "--x64",
        "--grid",
        "wc=3:8:3",
        "--mass-ratio-range",
        "0.05",
        "25",
        "5",
        "--chunk-size",
        "16",
        "--no-progress",
        "--coordinator",
        f"127.0.0.1:{port}",
        "--num-processes",
        "2",
        "--out",
        str(out),
    ]
    code = "import sys; from flexarm_jax.cli import main; sys.exit(main(sys.argv[1:]))"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, *args, "--process-id", str(i)],
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    results = []
    try:
        for p in procs:
            results.append(p.communicate(timeout=TIMEOUT))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, (so, se) in zip(procs, results, strict=True):
        assert p.returncode == 0, so + se[-3000:]
    summary = json.loads(results[0][0])
    assert summary["devices"]["n_processes"] == 2 and summary["devices"]["n_devices"] == 2
    assert results[1][0].strip() == ""  # only process 0 writes and prints
    got = SweepResult.from_npz(str(out))
    ref = sweep_grid(
        "adrc",
        None,
        make_scenario("tracking", duration=2.0),
        np.geomspace(0.05, 25, 5),
        ["wc=3:8:3"],
        chunk_size=16,
        mesh=None,
    )
    for k in ref.metrics:  # equal to rounding: the sharded program fuses differently
        if ref.metrics[k].dtype == bool:
            np.testing.assert_array_equal(got.metrics[k], ref.metrics[k])
        else:
            np.testing.assert_allclose(got.metrics[k], ref.metrics[k], rtol=1e-6, atol=1e-9)


def test_mesh_helpers_single_device():
    assert jax.device_count() == 1  # the main test process is not affected by the subprocesses
    assert sharding.resolve_mesh("auto") is None
    assert sharding.resolve_mesh(None) is None
    assert sharding.mesh_size(sharding.resolve_mesh(1)) == 1
    assert sharding.round_up(17, 16) == 32 and sharding.round_up(16, 16) == 16
    with pytest.raises(ValueError, match="devices must be between 1 and the 1 visible"):
        sharding.batch_mesh(3)
    with pytest.raises(ValueError, match="mesh must be 'auto'"):
        sharding.resolve_mesh("all")
    mesh = sharding.batch_mesh()
    assert sharding.describe(mesh)["n_devices"] == 1
    y = sharding.batch_jit(lambda s, b: b + s, mesh)(np.float64(1.0), np.zeros(3))
    np.testing.assert_array_equal(sharding.to_host(y), np.ones(3))
