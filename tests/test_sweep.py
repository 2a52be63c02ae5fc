"""Sweeps: grid points equal single runs, chunking does not change results, files, CLI, errors.

Short horizons (2 s: the reference starts at 1 s, so ADRC at 0.05 m0 already diverges) keep
compile time dominant; compiled functions are shared through module-level scenarios.
"""

import io
import json

import numpy as np
import pytest

from flexarm_jax import cli
from flexarm_jax.controllers import make_controller
from flexarm_jax.params import PAPER_CONFIG, REALISTIC_CONFIG, SimConfig
from flexarm_jax.scenarios import make_scenario
from flexarm_jax.simulate import Metrics, simulate
from flexarm_jax.sweep import (
    Progress,
    SweepResult,
    evaluate_points,
    grid_axis,
    make_cases,
    parse_grid,
    run_sweep,
    sweep_grid,
    sweep_rows,
)

SC = make_scenario("tracking", duration=2.0)
MASSES = np.array([0.05, 0.3, 1.0, 4.0])


def _assert_metrics_close(sweep_value: dict, single: Metrics, where):
    # float64: scalar and vmapped machine code differ in the last bits; exact Coulomb friction
    # (stick/slip switching) lifts that to ~1e-9 relative in max |V|. A wrong gain, mass or
    # preset shows up at the percent level.
    for name in Metrics._fields:
        a, b = np.asarray(sweep_value[name]), np.asarray(getattr(single, name))
        if a.dtype == bool:
            assert bool(a) == bool(b), (name, where)
        else:
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9, err_msg=f"{name} at {where}")


# SM-ADRC at 0.05 m0 with the 10 V limit is a chaotic bang-bang regime in which the 1e-16
# differences between the scalar and the vmapped machine code grow to percent level within
# 0.2 s (the sweep still equals the core's own vmapped `simulate_batch` there), so that case
# is compared at the stable masses only.
CASES = [
    ("adrc", {}, PAPER_CONFIG, ["wc=3:8:2", "wo=30:60:2:log"], MASSES),
    (
        "sm-adrc",
        {"sign": "smooth", "eps": 0.05},
        REALISTIC_CONFIG,
        ["bhat=30:80:2", "lam=0:0.1:2"],
        MASSES[1:],
    ),
    ("pid", {}, PAPER_CONFIG, ["kp=0.8:1.6:2", "kd=0.1:0.4:2"], MASSES),
    # plant substeps: the sweep's substep loop is not unrolled (O13), simulate's is
    ("pid-dob", {}, SimConfig(substeps=7, vmax=10.0), ["kp=0.8:1.6:2", "wq=20:60:2"], MASSES),
]


@pytest.mark.parametrize(
    "name, options, config, grid, masses", CASES, ids=[f"{c[0]}-S{c[2].substeps}" for c in CASES]
)
def test_grid_points_equal_single_runs(name, options, config, grid, masses):
    ctrl = make_controller(name, **options)
    res = sweep_grid(ctrl, None, SC, masses, grid, config=config, chunk_size=8, mesh=None)
    assert res.shape == (len(masses), 2, 2)
    assert res.axis_names == ("mass_ratio", *(g.split("=")[0] for g in grid))
    m = res.case_metrics(0)
    for flat in range(int(np.prod(res.shape))):
        idx = np.unravel_index(flat, res.shape)
        gains = res.gains_at(0, flat)
        single = simulate(ctrl, gains, SC, float(masses[idx[0]]), config=config).metrics
        _assert_metrics_close({k: v[idx] for k, v in m.items()}, single, (name, gains, idx))
    if name == "adrc":  # the paper gains are unstable at 0.05 m0: divergence is data, not NaN
        assert m["diverged"][0].all() and np.all(m["t_diverged"][0] > 1.0)
        assert not m["diverged"][2:].any() and np.all(m["t_diverged"][2:] == -1.0)
        assert all(np.all(np.isfinite(v)) for v in m.values())


def test_chunked_equals_unchunked_bitwise():
    # exact sign law: chattering, the most rounding-sensitive case
    ratios = np.geomspace(0.05, 25.0, 37)
    one = evaluate_points("sm-adrc", None, SC, ratios, chunk_size=10**6, mesh=None)
    for chunk in (1, 16, 20):
        many = evaluate_points("sm-adrc", None, SC, ratios, chunk_size=chunk, mesh=None)
        for k in one:
            np.testing.assert_array_equal(many[k], one[k], err_msg=f"{k}, chunk {chunk}")


def test_chunked_grid_equals_unchunked():
    grid = ["wc=2:9:3", "wo=20:60:3"]
    a = sweep_grid("adrc", None, SC, MASSES, grid, chunk_size=16, mesh=None)
    b = sweep_grid("adrc", None, SC, MASSES, grid, chunk_size=4096, mesh=None)
    assert a.info["chunks"] == 3 and b.info["chunks"] == 1
    for k in a.metrics:
        np.testing.assert_array_equal(a.metrics[k], b.metrics[k])


def test_batched_gains_points():
    gains = {"wc": np.array([3.0, 5.0, 7.0]), "wo": np.array([30.0, 40.0, 50.0])}
    ratios = np.array([0.3, 1.0, 4.0])
    out = evaluate_points("adrc", gains, SC, ratios, gains_batched=True, chunk_size=2, mesh=None)
    for i in range(3):
        single = simulate("adrc", {"wc": gains["wc"][i], "wo": gains["wo"][i]}, SC, ratios[i])
        _assert_metrics_close({k: v[i] for k, v in out.items()}, single.metrics, i)


def test_unswept_gains_compiled_in_equal_traced_gains():
    # O12: gains nothing sweeps are compiled in as constants (one program per gain set); the
    # same points with the gains as traced per-run values give the same metrics to rounding
    from flexarm_jax import sweep

    ratios = np.array([0.3, 1.0, 4.0])
    gains = {"wc": 6.5, "wo": 45.0, "bhat": 70.0}
    sweep._evaluator.cache_clear()
    const = evaluate_points("adrc", gains, SC, ratios, mesh=None)
    const_again = evaluate_points("adrc", dict(gains), SC, ratios, mesh=None)
    assert sweep._evaluator.cache_info().currsize == 1  # equal gains: the same program
    traced = evaluate_points("adrc", gains, SC, ratios, gains_batched=True, mesh=None)
    assert sweep._evaluator.cache_info().currsize == 2
    other = evaluate_points("adrc", {**gains, "wc": 4.0}, SC, ratios, mesh=None)
    assert sweep._evaluator.cache_info().currsize == 3  # other gains: another constant
    assert np.all(const["iae"] > 1e-4)
    for k in const:
        np.testing.assert_array_equal(const[k], const_again[k], err_msg=k)
        if const[k].dtype == bool:
            np.testing.assert_array_equal(const[k], traced[k], err_msg=k)
        else:  # float64; constant folding changes the last bits only
            np.testing.assert_allclose(const[k], traced[k], rtol=1e-9, atol=1e-12, err_msg=k)
    assert not np.allclose(other["iae"], const["iae"], rtol=1e-3)
    for i in range(3):  # and they are the gains asked for, not the defaults
        single = simulate("adrc", gains, SC, ratios[i]).metrics
        _assert_metrics_close({k: v[i] for k, v in const.items()}, single, i)


def test_cases_product_and_per_case_values():
    cases = make_cases(
        ("pid", "sm-adrc"), signs=("exact", "smooth"), presets=("paper", "realistic"), duration=2.0
    )
    labels = [c.label for c in cases]
    assert labels == [
        "pid/tracking/paper",
        "pid/tracking/realistic",
        "sm-adrc[exact]/tracking/paper",
        "sm-adrc[exact]/tracking/realistic",
        "sm-adrc[smooth]/tracking/paper",
        "sm-adrc[smooth]/tracking/realistic",
    ]
    res = run_sweep(cases, [0.3, 1.0], chunk_size=16, mesh=None)
    assert res.metrics["iae"].shape == (6, 2)
    i = res.case_index(controller="sm-adrc", sign="smooth", preset="realistic")
    single = simulate(
        make_controller("sm-adrc", sign="smooth"), None, SC, 1.0, config=REALISTIC_CONFIG
    ).metrics
    _assert_metrics_close({k: v[i, 1] for k, v in res.metrics.items()}, single, "smooth/realistic")
    # the voltage limit acts: realistic max |V| <= 10 V, paper exact sign chatters far above it
    assert np.all(res.metrics["max_abs_voltage"][1::2] <= 10.0 + 1e-9)
    assert res.metrics["max_abs_voltage"][2].max() > 10.0


def test_files_roundtrip(tmp_path):
    res = sweep_grid("adrc", None, SC, MASSES, ["wc=3:8:2"], chunk_size=16, mesh=None)
    path = str(tmp_path / "s.npz")
    res.save(path)
    back = SweepResult.from_npz(path)
    assert back.axis_names == res.axis_names and back.cases == res.cases
    for k in res.metrics:
        np.testing.assert_array_equal(back.metrics[k], res.metrics[k])
    res.save(str(tmp_path / "s.csv"))
    lines = (tmp_path / "s.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert header[:2] == ["mass_ratio", "wc"] and set(Metrics._fields) <= set(header)
    assert len(lines) == 1 + 8
    first = dict(zip(header, lines[1].split(","), strict=True))  # mass 0.05, wc 3: diverged
    assert first["diverged"] == "True" and float(first["t_diverged"]) > 1.0
    last = dict(zip(header, lines[-1].split(","), strict=True))
    assert last["diverged"] == "False" and last["t_diverged"] == ""
    res.save(str(tmp_path / "s.json"))
    rows = json.loads((tmp_path / "s.json").read_text())
    assert rows == res.rows() and len(rows) == 8
    with pytest.raises(ValueError, match=r"\.npz, \.csv or \.json"):
        res.save(str(tmp_path / "s.txt"))


def test_parse_grid_and_errors():
    a = parse_grid("wc=1:100:3:log")
    assert a.name == "wc"
    np.testing.assert_allclose(a.values, [1.0, 10.0, 100.0])
    np.testing.assert_allclose(parse_grid("lam=0:0.2:3").values, [0.0, 0.1, 0.2])
    assert parse_grid("kp=2:2:1").values.tolist() == [2.0]
    for bad, msg in [
        ("wc", "NAME=LO:HI:COUNT"),
        ("wc=1:2", "NAME=LO:HI:COUNT"),
        ("wc=1:2:3:cubic", "NAME=LO:HI:COUNT"),
        ("wc=a:2:3", "LO and HI must be numbers"),
        ("wc=1:2:x", "COUNT must be an integer"),
        ("wc=1:2:0", "COUNT must be an integer >= 1"),
        ("wc=3:2:4", "HI must be >= LO"),
        ("wc=0:2:4:log", "LO > 0"),
    ]:
        with pytest.raises(ValueError, match=msg):
            parse_grid(bad)
    with pytest.raises(ValueError, match="finite"):
        grid_axis("wc", 1.0, float("inf"), 3)


def test_sweep_input_errors():
    with pytest.raises(ValueError, match="grid kp: not a gain of controller adrc; allowed"):
        sweep_grid("adrc", None, SC, MASSES, ["kp=1:2:2"])
    with pytest.raises(ValueError, match="grid wc: gain wc must be > 0"):
        sweep_grid("adrc", None, SC, MASSES, ["wc=-1:2:2"])
    with pytest.raises(ValueError, match="mass_ratios must be finite and > 0"):
        sweep_grid("adrc", None, SC, [1.0, -2.0])
    with pytest.raises(ValueError, match="either as mass_ratios or as a mass_ratio grid"):
        sweep_grid("adrc", None, SC, MASSES, ["mass_ratio=1:2:2"])
    with pytest.raises(ValueError, match="given more than once"):
        sweep_grid("adrc", None, SC, MASSES, ["wc=1:2:2", "wc=3:4:2"])
    with pytest.raises(ValueError, match="chunk_size must be an integer >= 1"):
        sweep_grid("adrc", None, SC, MASSES, chunk_size=0)
    with pytest.raises(ValueError, match="preset must be one of paper, realistic"):
        make_cases(("pid",), presets=("lab",))
    with pytest.raises(ValueError, match="unknown gain 'wc' for controller pid"):
        make_cases(("pid",), gains={"pid": {"wc": 1.0}})


def test_progress_bar_and_callback():
    stream = io.StringIO()
    bar = Progress(100, stream=stream, label="test", log_interval=0.0)
    bar.update(10)
    bar.update(60)
    bar.update(100)
    text = stream.getvalue()
    assert "test [" in text and "100/100 runs" in text and "ETA" in text and "runs/s" in text
    seen = []
    run_sweep(
        make_cases(("adrc",), duration=2.0),
        MASSES,
        chunk_size=2,
        mesh=None,
        progress=lambda done, total: seen.append((done, total)),
    )
    assert seen[-1] == (4, 4) and len(seen) == 1  # one padded chunk of 16 runs


def test_sweep_rows_legacy():
    rows = sweep_rows("adrc", None, SC, [0.05, 1.0], chunk_size=1)
    assert [r["mass_ratio"] for r in rows] == [0.05, 1.0]
    assert rows[0]["diverged"] is True and rows[1]["t_diverged"] is None
    assert set(Metrics._fields) <= set(rows[0])


def test_cli_sweep_grid_npz_and_plot(tmp_path, capsys):
    out, fig = tmp_path / "g.npz", tmp_path / "g.png"
    argv = [
        "sweep",
        "--controller",
        "adrc",
        "--duration",
        "2",
        "--grid",
        "wc=3:8:2",
        "--grid",
        "wo=30:60:2:log",
        "--mass-ratios",
        "0.05,1",
        "--out",
        str(out),
        "--plot",
        str(fig),
        "--no-progress",
    ]
    assert cli.main(argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["runs"] == 8 and summary["axes"] == {"mass_ratio": 2, "wc": 2, "wo": 2}
    assert summary["diverged"] == 4  # every gain pair diverges at 0.05 m0
    res = SweepResult.from_npz(str(out))
    assert res.shape == (2, 2, 2) and fig.stat().st_size > 10_000


def test_cli_sweep_cases_csv_and_mass_grid(tmp_path, capsys):
    out = tmp_path / "c.csv"
    argv = [
        "sweep",
        "--controllers",
        "pid,adrc",
        "--presets",
        "paper,realistic",
        "--duration",
        "2",
        "--grid",
        "mass_ratio=0.1:10:3:log",
        "--out",
        str(out),
        "--no-progress",
        "--plot",
        str(tmp_path / "m.png"),
    ]
    assert cli.main(argv) == 0
    assert (tmp_path / "m.png").stat().st_size > 10_000  # metrics vs mass, 4 cases
    summary = json.loads(capsys.readouterr().out)
    assert summary["cases"] == [
        "pid/tracking/paper",
        "pid/tracking/realistic",
        "adrc/tracking/paper",
        "adrc/tracking/realistic",
    ]
    lines = out.read_text().splitlines()
    assert lines[0].startswith("controller,sign,scenario,preset,mass_ratio,iae")
    assert len(lines) == 1 + 4 * 3


def test_cli_sweep_rows_on_stdout(capsys):
    assert cli.main(["sweep", "--controller", "adrc", "--duration", "2", "--no-progress"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert len(rows) == 1 and rows[0]["mass_ratio"] == 1.0 and rows[0]["t_diverged"] is None


@pytest.mark.parametrize(
    "argv, msg",
    [
        (["--grid", "wc=1:2"], "--grid must be NAME=LO:HI:COUNT"),
        (["--grid", "kp=1:2:2"], "grid kp: not a gain of controller sm-adrc"),
        (["--out", "x.txt"], "--out must end in .npz, .csv or .json"),
        (["--grid", "mass_ratio=1:2:2", "--mass-ratio", "2"], "either as --grid mass_ratio"),
        (["--controllers", "pid,lqr"], "--controllers: 'lqr' is not one of"),
        (["--presets", "realistic", "--vmax", "5"], "either --vmax or --presets"),
        (["--grid", "wc=1:2:2", "--plot", "x.png"], "--plot needs 0 gain grids"),
        (["--controllers", "pid,adrc", "--gains", "wc=3"], "unknown gain 'wc' for controller pid"),
    ],
)
def test_cli_sweep_errors(argv, msg, capsys):
    assert cli.main(["sweep", "--duration", "2", "--no-progress", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("flexarm: error:") and msg in err and len(err.strip().splitlines()) == 1
