"""The benchmark page's logic (benchmarks/report.py) on a hand-made result: the targets are
judged from the measured rows, a short horizon never counts as met, and the page and plot are
written. The measurements themselves are benchmarks, not tests."""

import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(__file__)), "benchmarks"))

import report


def _speed(wall, batch):
    return {
        "wall_s": wall,
        "cpu_s": wall,
        "runs_per_s": batch / wall,
        "iae_vs_simulate_batch": {"median": 0.0, "max": 1e-6},
    }


def _tuner_rows(reverse_s, per_run_s=1.04):
    rows = []
    for target in ("pid", "sm-adrc"):
        row = {"target": target, "gains": 3, "runs": 576, "substeps": 10, "mean_loss": 0.1}
        for mode, wall in (
            ("forward", 1.0),
            ("forward-per-run", per_run_s),
            ("reverse", reverse_s),
        ):
            rows.append(
                dict(row, mode=mode, wall_s=wall, runs_per_s=576 / wall, default=mode == "forward")
            )
    return rows


def _result(duration=15.0, sweep_s=2.0, reverse_s=2.0, per_run_s=1.04):
    b = 65536
    forward = [
        {
            "batch": b,
            "simulate_batch": _speed(8.0, b),
            "constant model": _speed(4.0, b),
            "sweep engine": _speed(2.0, b),  # 32768 runs/s
            "numba": _speed(60.0, b),
        }
    ]
    substeps = [
        {
            "substeps": s,
            "batch": 4096,
            "simulate_batch": _speed(w, 4096),
            "sweep engine": _speed(w / 2, 4096),
        }
        for s, w in ((1, 0.2), (50, 4.0))  # S = 50: 2048 runs/s
    ]
    grad = {"batch": 1024, "forward_s": 1.0, "compile_s": 1.0, "loss": 0.2, "grad_max_abs": 1.0}
    gradients = [
        dict(grad, variant="reverse", grad_s=6.0, ratio=6.0, xla_buffers_mib=850.0),
        dict(grad, variant="forward mode (jacfwd)", grad_s=3.5, ratio=3.5, xla_buffers_mib=2.0),
        dict(grad, variant="reverse, checkpointed", grad_s=4.0, ratio=4.0, xla_buffers_mib=9.0),
        # the ablation of O11 (not shipped): fastest here, but never the target's row
        dict(grad, variant=report.NO_O11, grad_s=3.0, ratio=3.0, xla_buffers_mib=9.0),
    ]
    return {
        "command": "python benchmarks/run.py",
        "date": "2026-01-01T00:00:00",
        "machine": {
            "cpu": "cpu",
            "cores": 2,
            "memory_gib": 1,
            "os": "os",
            "versions": {},
            "jax_devices": ["cpu:0", "cpu:1"],
            "load_average_start": [0, 0, 0],
        },
        "duration": duration,
        "n_steps": round(duration * 1000),
        "threads": 2,
        "devices": 2,
        "total_s": 1.0,
        "forward": forward,
        "ablation": [
            {"variant": v, "batch": 4096, "wall_s": w, "cpu_s": w, "runs_per_s": 4096 / w}
            for v, w in (("simulate_batch", 1.0), ("constant model", 0.8), ("sweep engine", 0.4))
        ],
        "substeps": substeps,
        "unroll": [
            {
                "substeps": 50,
                "batch": 4096,
                "unrolled_runs_per_s": 2000.0,
                "not_unrolled_runs_per_s": 3000.0,
                "speedup": 1.5,
                "cpu_ratio": 1.4,
                "iae_rel_diff": {"median": 1e-5, "max": 0.1},
            }
        ],
        "window": [
            {
                "substeps": 1,
                "batch": 4096,
                "one_scan_runs_per_s": 2.5e4,
                "three_scans_runs_per_s": 2.75e4,
                "speedup": 1.1,
                "cpu_ratio": 1.09,
                "iae_6_7_max_abs_diff": 0.0,
            }
        ],
        "check": [
            {
                "variant": "sweep engine",
                "substeps": 1,
                "batch": 4096,
                "state_runs_per_s": 2.5e4,
                "outputs_runs_per_s": 2.9e4,
                "speedup": 1.16,
                "cpu_ratio": 1.15,
                "stable_iae_rel_diff": {"median": 2e-5, "p99": 3e-3, "max": 4.5},
                "diverged": 400,
                "diverged_flags_differ": 0,
            }
        ],
        "gradients": gradients,
        "tuner_gradients": _tuner_rows(reverse_s, per_run_s),
        "sweep": {
            "runs": b,
            "command": "flexarm sweep",
            "sweep_process_s": [sweep_s] * 3,
            "numba_s": [60.0] * 3,
            "numba_threads": 2,
            "sweep_devices": 2,
            "sweep_steady_runs_per_s": 4e4,
            "ratio": 60.0 / sweep_s,
            "startup_s": [1.25, 1.5],
            "ml_dtypes": "0.6.0",
            "sweep_cold_s": sweep_s + 1.0,
            "numba_after_cold_s": 61.0,
            "ratio_cold": 61.0 / (sweep_s + 1.0),
        },
        "recompile": {"simulate_new_entries": 1, "batch_new_entries": 1},
    }


def test_targets_are_judged_from_the_rows():
    met = {name.split(":")[0]: ok for name, _, ok in report.targets(_result())}
    assert met["steady forward, S = 1, all cores"] is True
    assert met["steady forward, S = 50, all cores"] is False
    assert any(ok for name, ok in met.items() if name.startswith("whole-process"))
    grad = [(n, v, ok) for n, v, ok in report.targets(_result()) if "gradient" in n]
    assert grad[0][2] and "forward mode" in grad[0][0] and grad[0][1] == "3.50x"
    assert met[report.TUNER_MODE_TARGET] is True  # forward-per-run 4 % slower: a tie
    for slower in ({"reverse_s": 0.5}, {"per_run_s": 0.9}):
        wrong = {n: ok for n, _, ok in report.targets(_result(**slower))}
        assert wrong[report.TUNER_MODE_TARGET] is False
    slow = {n.split(":")[0]: ok for n, _, ok in report.targets(_result(sweep_s=20.0))}
    assert not any(ok for name, ok in slow.items() if name.startswith("whole-process"))


def test_a_short_horizon_never_meets_a_target():
    for name, _, ok in report.targets(_result(duration=1.5)):
        if "recompilation" not in name:
            assert not ok and "1.5 s runs" in name


def test_page_and_plot_are_written(tmp_path):
    res = _result()
    fig = tmp_path / "figures" / "performance.png"
    report.plot(res, str(fig))
    page = tmp_path / "performance.md"
    report.write_page(res, str(page), str(fig))
    text = page.read_text()
    assert fig.stat().st_size > 1000 and "](figures/performance.png)" in text
    assert "do not edit by hand" in text and "| 65536 |" in text
    assert "| pid | 3 | forward | 576 | 10 |" in text
    assert "1.25, 1.50 s, with ml_dtypes 0.6.0" in text
    assert "empty compile cache (the first sweep: compiles, writes the cache): 3.00 s" in text
    assert "(20.33x)" in text and "compile cache warm" in text
    assert "speed-up 1.25x" in text and "speed-up 2.00x" in text  # ablation rows, in order
    o13 = next(r for r in report.effects(res) if r[0].startswith("O13"))
    assert o13[1] == "sweep engine, B = 4096, S = 50" and o13[2].startswith("speed-up 1.50x")
    assert "2e+03 -> 3e+03 runs/s" in o13[2]
    o14 = next(r for r in report.effects(res) if r[0].startswith("O14"))
    assert o14[1] == "sweep engine, all metrics, B = 4096, S = 1"
    assert o14[2].startswith("speed-up 1.10x") and "2.5e+04 -> 2.75e+04 runs/s" in o14[2]
    o15 = next(r for r in report.effects(res) if r[0].startswith("O15"))
    assert o15[1] == "sweep engine, B = 4096, S = 1"
    assert o15[2].startswith("speed-up 1.16x") and "2.5e+04 -> 2.9e+04 runs/s" in o15[2]
    assert "median 2e-05, 99 % 0.003, max 4.5; 400 runs diverged, 0 divergence" in o15[2]
    o11 = next(r for r in report.effects(res) if r[0].startswith("O11"))
    assert o11[2] == "speed-up 0.75x (gradient / forward 3.00x -> 4.00x)"
    assert not any(r[0].startswith("gradient: " + report.NO_O11) for r in report.effects(res))
