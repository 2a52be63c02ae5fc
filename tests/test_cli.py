"""The `flexarm` command line: output contracts and one-line errors for bad input."""

import csv
import json
import os
import subprocess
import sys

import pytest

from flexarm_jax.cli import main
from flexarm_jax.cli_common import TRACE_COLUMNS
from flexarm_jax.simulate import METRIC_NAMES

FLEXARM = [sys.executable, "-m", "flexarm_jax.cli"]


def _run(args):
    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    return subprocess.run(FLEXARM + args, capture_output=True, text=True, env=env, timeout=300)


def test_simulate_json_and_trace_float32(tmp_path):
    """End to end in a fresh process (float32 default): one JSON object and the trace CSV."""
    trace = tmp_path / "trace.csv"
    proc = _run(["simulate", "--controller", "pid", "--duration", "2", "--trace", str(trace)])
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    for key in ("controller", "scenario", "mass_ratio", "gains", *METRIC_NAMES):
        assert key in out, key
    assert out["gains"] == {"kp": 1.3, "ki": 6.02, "kd": 0.26}
    assert out["diverged"] is False and out["t_diverged"] is None
    with open(trace) as f:
        rows = list(csv.reader(f))
    assert tuple(rows[0]) == TRACE_COLUMNS
    assert len(rows) == 1 + 2000
    assert float(rows[1][0]) == pytest.approx(1e-3) and float(rows[-1][0]) == pytest.approx(2.0)


def test_simulate_in_process_matches_library(capsys):
    assert main(["simulate", "--controller", "adrc", "--mass-ratio", "0.1", "--duration", "4"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["diverged"] is True and 0 < out["t_diverged"] < 4
    import flexarm_jax as fj

    ref = fj.simulate("adrc", None, fj.make_scenario("tracking", 4.0), 0.1).metrics
    assert out["iae"] == pytest.approx(float(ref.iae), rel=1e-12)


def test_sweep_csv_and_json(tmp_path, capsys):
    path = tmp_path / "sweep.csv"
    args = [
        "sweep",
        "--controller",
        "adrc",
        "--duration",
        "3",
        "--mass-ratio-range",
        "0.1",
        "10",
        "3",
    ]
    assert main([*args, "--out", str(path)]) == 0
    with open(path) as f:
        rows = list(csv.DictReader(f))
    assert [float(r["mass_ratio"]) for r in rows] == pytest.approx([0.1, 1.0, 10.0])
    assert set(METRIC_NAMES) <= set(rows[0])
    capsys.readouterr()
    assert (
        main(["sweep", "--controller", "adrc", "--duration", "3", "--mass-ratios", "0.1,1,10"]) == 0
    )
    rows_json = json.loads(capsys.readouterr().out)
    assert [r["iae"] for r in rows_json] == pytest.approx([float(r["iae"]) for r in rows])
    assert rows_json[0]["diverged"] is True and rows_json[1]["diverged"] is False


def test_grad_json(capsys):
    args = [
        "grad",
        "--controller",
        "sm-adrc",
        "--sign",
        "smooth",
        "--duration",
        "2",
        "--gains",
        "wc=6",
    ]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["grad"]) == {"wc", "wo", "bhat", "eta", "lam", "lam2", "kappa0"}
    assert out["gains"]["wc"] == 6.0 and out["iae"] > 0 and out["grad"]["wc"] != 0


@pytest.mark.parametrize(
    "args,message",
    [
        (["simulate", "--mass-ratio", "0"], "--mass-ratio must be finite and > 0"),
        (["simulate", "--mass-ratio", "-2"], "--mass-ratio must be finite and > 0"),
        (["simulate", "--mass-ratio", "inf"], "--mass-ratio must be finite and > 0"),
        (["simulate", "--substeps", "0"], "--substeps must be an integer >= 1"),
        (["simulate", "--controller", "lqr"], "invalid choice: 'lqr'"),
        (["simulate", "--scenario", "ramp"], "invalid choice: 'ramp'"),
        (["simulate", "--gains", "zeta=1"], "unknown gain 'zeta' for controller sm-adrc"),
        (
            ["simulate", "--controller", "pid", "--gains", "wo=3"],
            "unknown gain 'wo' for controller pid",
        ),
        (["simulate", "--gains", "wc=nan"], "gain wc must be finite"),
        (["simulate", "--gains", "wc=abc"], "gain wc must be a number"),
        (["simulate", "--gains", "wc"], "expected name=value"),
        (["simulate", "--gains", "bhat=-1"], "gain bhat must be > 0"),
        (["simulate", "--vmax", "0"], "--vmax must be finite and > 0"),
        (["sweep", "--mass-ratio-range", "1", "10", "0"], "COUNT must be an integer >= 1"),
        (["sweep", "--mass-ratio-range", "10", "1", "3"], "HI must be >= LO"),
        (["sweep", "--mass-ratios", "1,-1"], "--mass-ratios must be finite and > 0"),
        (["grad", "--eps", "-1"], "--eps must be finite and > 0"),
    ],
)
def test_bad_input_one_clear_line(args, message, capsys):
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("flexarm: error:"), err
    assert message in err


def test_bad_input_exit_code_without_traceback():
    proc = _run(["simulate", "--mass-ratio", "-1"])
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1


def test_dob_bandwidth_out_of_range_is_a_user_error(capsys):
    assert main(["simulate", "--controller", "pid-dob", "--gains", "wq=1007"]) == 2
    err = capsys.readouterr().err
    assert "allowed 0 < wq < 1/Ts = 1000 rad/s" in err and err.count("\n") == 1


def test_internal_value_error_is_not_reported_as_a_user_error(monkeypatch):
    """Only validation errors exit with status 2; a bug propagates with its traceback."""
    import importlib

    engine = importlib.import_module("flexarm_jax.simulate")  # the module, not the function

    def broken(*args, **kwargs):
        raise ValueError("internal: something is wrong")

    monkeypatch.setattr(engine, "simulate", broken)
    with pytest.raises(ValueError, match="internal: something is wrong"):
        main(["simulate"])


def test_sweep_uses_every_core_by_default_with_results_equal_to_one_device(tmp_path):
    import numpy as np

    env = {k: v for k, v in os.environ.items() if k not in ("JAX_ENABLE_X64", "XLA_FLAGS")}
    base = ["sweep", "--controller", "sm-adrc", "--mass-ratio-range", "0.1", "18", "16"]
    base += ["--duration", "1.5", "--no-progress"]
    outs = {}
    for label, extra in (("all", []), ("one", ["--devices", "1"])):
        path = tmp_path / f"{label}.json"
        proc = subprocess.run(
            FLEXARM + base + ["--out", str(path)] + extra,
            capture_output=True,
            text=True,
            env=env,
            timeout=300,
        )
        assert proc.returncode == 0, proc.stderr
        outs[label] = (
            json.loads(proc.stdout)["devices"]["n_devices"],
            json.loads(path.read_text()),
        )
    assert outs["one"][0] == 1
    assert outs["all"][0] == max(1, min(os.cpu_count() or 1, 8))
    rows_all, rows_one = outs["all"][1], outs["one"][1]
    assert len(rows_all) == len(rows_one) == 16
    for a, b in zip(rows_all, rows_one, strict=True):
        assert a["diverged"] == b["diverged"]
        for key in ("mass_ratio", "iae", "iae_6_7", "max_abs_error", "tv_u", "iae_bounded"):
            np.testing.assert_allclose(a[key], b[key], rtol=1e-5, atol=1e-9, err_msg=key)
