"""`flexarm reproduce`: the claim logic on hand-made tables, the batched runs against
`simulate`, the trace-derived metrics, and the command end to end on a short horizon."""

import copy
import dataclasses
import json
import os

import matplotlib.image as mpimg
import numpy as np
import pytest

import flexarm_jax as fj
from flexarm_jax import cli
from flexarm_jax import reproduce as rp

# ------------------------------------------------------------------ hand-made metric tables


def _m(iae=0.1, iae_6_7=0.001, max_abs_error=0.03, diverged=False, **kw):
    m = {
        "iae": iae,
        "iae_6_7": iae_6_7,
        "max_abs_error": max_abs_error,
        "max_abs_voltage": 2.0,
        "diverged": diverged,
        "t_diverged": 2.0 if diverged else None,
        "tv_error": 0.2,
        "kappa_max": 2.0,
        "kappa_steady": 1e-4,
        "u_hf_rms_steady": 1e-11,
        "voltage_hf_rms_steady": 1e-11,
        "max_dev_from_nominal": 0.0,
    }
    if diverged:
        m.update(kappa_steady=None, u_hf_rms_steady=None, max_dev_from_nominal=None)
    m.update(kw)
    return m


def _article_table():
    """Every claim of the article holds exactly as it states it."""
    art = rp.ARTICLE_TABLE3
    scale = 1e-3
    nominal = {
        c: _m(iae=art["iae"][c] * scale, iae_6_7=art["iae_6_7"][c] * scale)
        for c in rp.CONTROLLER_ORDER
    }
    sine = {c: _m(max_abs_error=rp.ARTICLE_SINE_MAX_ERROR[c]) for c in rp.CONTROLLER_ORDER}
    low = {c: _m(max_dev_from_nominal=0.01) for c in rp.CONTROLLER_ORDER}
    low["adrc"] = _m(diverged=True, iae=0.5)
    high = {c: _m(max_dev_from_nominal=0.01) for c in rp.CONTROLLER_ORDER}
    varying = {
        "pid": _m(iae=0.3),
        "pid-dob": _m(iae=0.4),
        "adrc": _m(iae=0.2, diverged=True),
        "sm-adrc": _m(iae=0.1),
    }
    return {
        "tracking": {"1": nominal, "0.1": low, "4": high},
        "sine": {"1": sine},
        "varying-mass": {"1": varying},
    }


def _contrary_table():
    """Every check of every claim fails."""
    t = _article_table()
    nominal = t["tracking"]["1"]
    for c, v in {"pid": 0.1, "pid-dob": 0.2, "adrc": 0.15, "sm-adrc": 0.3}.items():
        nominal[c].update(iae=v, iae_6_7=v / 100)
    for c, v in {"pid": 0.01, "pid-dob": 0.02, "adrc": 0.015, "sm-adrc": 0.03}.items():
        t["sine"]["1"][c]["max_abs_error"] = v
    t["tracking"]["0.1"]["adrc"] = _m()
    t["tracking"]["0.1"]["sm-adrc"] = _m(diverged=True)
    t["tracking"]["4"]["sm-adrc"] = _m(diverged=True)
    t["varying-mass"]["1"]["adrc"] = _m(iae=0.2, tv_error=0.2)
    t["varying-mass"]["1"]["sm-adrc"] = _m(diverged=True, iae=0.01)
    nominal["sm-adrc"].update(kappa_steady=1.0, u_hf_rms_steady=1e-4)
    return t


def _verdicts(table, **criteria):
    return rp.verdict_codes(rp.judge_claims(table, rp.Criteria(**criteria)))


def test_claims_all_reproduced_on_the_articles_own_numbers():
    claims = rp.judge_claims(_article_table())
    assert [c["id"] for c in claims] == [1, 2, 3, 4, 5]
    for c in claims:
        assert c["verdict"] == rp.REPRODUCED, (c["id"], c["checks"])
        assert all(ch["passed"] for ch in c["checks"])
        assert c["article"] == rp.CLAIM_TEXT[c["id"]] and c["measured"]


def test_claims_none_reproduced_when_every_check_fails():
    claims = rp.judge_claims(_contrary_table())
    for c in claims:
        assert c["verdict"] == rp.NOT_REPRODUCED, (c["id"], c["checks"])
        assert not any(ch["passed"] for ch in c["checks"])


def test_sm_adrc_diverging_at_low_mass_makes_claim_3_partly():
    t = _article_table()
    t["tracking"]["0.1"]["sm-adrc"] = _m(diverged=True, iae=0.02)
    claims = {c["id"]: c for c in rp.judge_claims(t)}
    assert claims[3]["verdict"] == rp.PARTLY
    failed = [ch["name"] for ch in claims[3]["checks"] if not ch["passed"]]
    assert failed == [
        "SM-ADRC stable at 0.1 m0",
        "SM-ADRC nearly unchanged at 0.1 m0 (tip within 0.05 rad of the nominal-mass run)",
    ]
    # the diverged run also breaks the kappa check of claim 5, nothing else changes
    assert claims[5]["verdict"] == rp.PARTLY
    assert {c: claims[c]["verdict"] for c in (1, 2, 4)} == dict.fromkeys((1, 2, 4), rp.REPRODUCED)


def test_a_diverged_run_ranks_last_even_with_a_small_partial_iae():
    t = _article_table()
    t["tracking"]["1"]["sm-adrc"] = _m(diverged=True, iae=1e-6, iae_6_7=1e-9)
    checks = rp.judge_claims(t)[0]["checks"]
    assert [ch["passed"] for ch in checks] == [False, False, False, False]


def test_ratio_tolerance_and_ties():
    t = _article_table()
    t["tracking"]["1"]["adrc"]["iae"] *= 1.2  # ratio 3.86 vs 3.22: +20 %
    assert _verdicts(t)[1] == rp.REPRODUCED
    assert _verdicts(t, ratio_tolerance=0.1)[1] == rp.PARTLY
    t = _article_table()
    nominal = t["tracking"]["1"]
    nominal["pid-dob"]["iae_6_7"] = nominal["sm-adrc"]["iae_6_7"]  # a tie is not "lowest"
    checks = rp.judge_claims(t)[0]["checks"]
    assert [ch["passed"] for ch in checks] == [True, False, True, True]


def test_rejection_factor_and_chattering_criteria():
    t = _article_table()
    t["sine"]["1"]["pid-dob"]["max_abs_error"] = 0.015  # 1.5x SM-ADRC's, ranking unchanged
    claim2 = rp.judge_claims(t)[1]
    assert claim2["verdict"] == rp.PARTLY
    assert [ch["passed"] for ch in claim2["checks"]] == [True, False, True]
    assert _verdicts(t, rejection_factor=1.4)[2] == rp.REPRODUCED
    t = _article_table()
    t["tracking"]["1"]["sm-adrc"]["u_hf_rms_steady"] = 1e-5
    assert _verdicts(t)[5] == rp.PARTLY
    assert _verdicts(t, chatter_rms=1e-4)[5] == rp.REPRODUCED


def test_adrc_oscillation_without_divergence_counts():
    t = _article_table()
    t["varying-mass"]["1"]["adrc"] = _m(iae=0.5, tv_error=0.2)  # same TV as nominal
    assert _verdicts(t)[4] == rp.PARTLY
    t["varying-mass"]["1"]["adrc"]["tv_error"] = 0.5  # 2.5x its nominal 0.2
    assert _verdicts(t)[4] == rp.REPRODUCED


def test_missing_run_is_a_clear_error():
    t = _article_table()
    del t["tracking"]["4"]
    with pytest.raises(ValueError, match="tracking/4/sm-adrc"):
        rp.judge_claims(t)


def test_judge_claims_is_pure():
    t = _contrary_table()
    before = copy.deepcopy(t)
    assert rp.judge_claims(t) == rp.judge_claims(t)
    assert t == before


# --------------------------------------------------------------------- derived metrics


def _trace(u, t=None, valid=None, theta=None):
    n = len(u)
    t = np.arange(1, n + 1) * 1e-3 if t is None else t
    return {
        "t": t,
        "u": np.asarray(u, float),
        "voltage": np.asarray(u, float) * 10,
        "kappa": np.linspace(1.0, 0.0, n),
        "error": np.zeros(n),
        "theta_t": np.zeros(n) if theta is None else theta,
        "valid": np.ones(n, bool) if valid is None else valid,
    }


def test_high_frequency_rms_separates_chattering_from_smooth_motion():
    k = np.arange(2000)
    alternating = 1e-4 * (-1.0) ** k
    assert rp.high_frequency_rms(alternating, 1e-3) == pytest.approx(1e-4, rel=0.05)
    slow = 0.1 * np.sin(2 * np.pi * 3.0 * k * 1e-3) + 0.01 * k * 1e-3
    assert rp.high_frequency_rms(slow, 1e-3) < 1e-6
    assert rp.high_frequency_rms(slow + alternating, 1e-3) == pytest.approx(1e-4, rel=0.05)


def test_derived_metrics_steady_window_and_divergence():
    n = 3000
    chatter = 1e-4 * (-1.0) ** np.arange(n)
    d = rp.derived_metrics(_trace(chatter))
    assert d["u_hf_rms_steady"] == pytest.approx(1e-4, rel=0.05)
    assert d["voltage_hf_rms_steady"] == pytest.approx(1e-3, rel=0.05)
    assert d["kappa_max"] == pytest.approx(1.0)
    # the steady window is the last 2 s of 3: kappa there falls from 2/3 to 0, mean 1/3
    assert d["kappa_steady"] == pytest.approx(1.0 / 3.0, rel=0.01)
    valid = np.ones(n, bool)
    valid[2500:] = False
    d = rp.derived_metrics(_trace(chatter, valid=valid), nominal=_trace(chatter))
    assert d["kappa_steady"] is None and d["u_hf_rms_steady"] is None
    assert d["max_dev_from_nominal"] is None
    theta = np.zeros(n)
    theta[100] = 0.02
    d = rp.derived_metrics(_trace(chatter, theta=theta), nominal=_trace(chatter))
    assert d["max_dev_from_nominal"] == pytest.approx(0.02)


# ------------------------------------------------------------- batched runs vs simulate


def test_batched_runs_match_simulate_with_make_scenario():
    """The one-pytree scenarios, the MultiController, batched gains and plants reproduce the
    plain `simulate` runs of the core library."""
    duration = 6.5  # covers the mass steps (2-2.5, 5-5.5 s) and the impact at 6 s
    base = rp.VARIANTS[0]
    n20wq20 = rp.Variant("t", "test", gear_ratio=20.0, wq=20.0)
    text = rp.VARIANTS[rp.VARIANT_NAMES.index("surface-text")]
    jobs = [
        rp.Job("paper", n20wq20, "pid-dob", "none", "tracking", 4.0),
        rp.Job("paper", base, "sm-adrc", "exact", "varying-mass", 1.0),
        rp.Job("paper", text, "sm-adrc", "smooth", "sine", 1.0),
        rp.Job("paper", base, "adrc", "none", "tracking", 0.1),
        rp.Job("paper", base, "pid", "none", "sine", 1.0),
    ]
    got = rp.run_group(jobs, duration, eps=0.01)
    for job, (metrics, trace) in zip(jobs, got, strict=True):
        options = {}
        if job.controller == "sm-adrc":
            options = {"sign": job.sign, "eps": 0.01, "surface": job.variant.surface}
        controller = fj.make_controller(job.controller, **options)
        gains = controller.make_gains({"wq": job.variant.wq} if job.controller == "pid-dob" else {})
        ref = fj.simulate(
            controller,
            gains,
            fj.make_scenario(job.scenario, duration),
            job.mass_ratio,
            plant=fj.PlantParams(gear_ratio=job.variant.gear_ratio),
            config=fj.PAPER_CONFIG,
            trace=True,
        )
        want = fj.metrics_to_dict(ref.metrics)
        assert metrics["diverged"] == want["diverged"], job
        assert metrics["t_diverged"] == want["t_diverged"], job
        # Stable runs agree to rounding. A diverging run amplifies the last-bit differences of
        # XLA's fusion choices (vmapped vs not) on its way out, so it is compared more loosely
        # and its trace only up to 1 s before the divergence.
        rel = 1e-4 if want["diverged"] else 1e-9
        for key in ("iae", "iae_6_7", "max_abs_error", "max_abs_voltage", "tv_u", "kappa_final"):
            assert metrics[key] == pytest.approx(want[key], rel=rel, abs=1e-12), (job, key)
        keep = np.asarray(ref.trace.t) < (want["t_diverged"] or np.inf) - 1.0
        np.testing.assert_allclose(
            trace["theta_t"][keep], np.asarray(ref.trace.theta_t)[keep], rtol=0, atol=1e-10
        )
        np.testing.assert_allclose(
            trace["mass_ratio"], np.asarray(ref.trace.mass_ratio), rtol=1e-13
        )
    assert got[3][0]["diverged"]  # ADRC at 0.1 m0 diverges (the article's claim 3)


def test_batched_substep_runs_sample_the_mass_like_simulate():
    """At S = 10 (the substep samplers of the disturbance and the mass) the batched runs on
    `scenarios.stack_scenarios` agree with `simulate` on `make_scenario` to rounding."""
    duration = 3.0  # across the mass steps at 2-2.5 s
    variant = rp.VARIANTS[rp.VARIANT_NAMES.index("substeps10")]
    jobs = [
        rp.Job("paper", variant, "pid", "none", "varying-mass", 1.0),
        rp.Job("paper", variant, "pid", "none", "sine", 1.0),
    ]
    got = rp.run_group(jobs, duration, eps=0.01)
    config = dataclasses.replace(fj.PAPER_CONFIG, substeps=10)
    for job, (metrics, trace) in zip(jobs, got, strict=True):
        controller = fj.make_controller("pid")
        ref = fj.simulate(
            controller,
            controller.make_gains({}),
            fj.make_scenario(job.scenario, duration),
            1.0,
            config=config,
            trace=True,
        )
        want = fj.metrics_to_dict(ref.metrics)
        for key in ("iae", "max_abs_error", "max_abs_voltage", "tv_u"):
            assert metrics[key] == pytest.approx(want[key], rel=1e-12), (job.scenario, key)
        np.testing.assert_allclose(
            trace["mass_ratio"], np.asarray(ref.trace.mass_ratio), rtol=1e-14
        )
        np.testing.assert_allclose(
            trace["theta_t"], np.asarray(ref.trace.theta_t), rtol=0, atol=1e-12
        )


# ---------------------------------------------------------------------------- end to end


def _png_size(path):
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n", path
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def test_reproduce_end_to_end_short_horizon(tmp_path, capsys):
    out = tmp_path / "rep"
    rc = cli.main(["reproduce", "--out", str(out), "--duration", "1.0", "--variants", "n20"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    summary = json.loads(captured.out)
    assert summary["report"] == str(out / "report.md")
    assert "[reproduce]" in captured.err  # progress on stderr

    data = json.loads((out / "results.json").read_text())
    for key in ("meta", "criteria", "runs", "table3", "claims", "verdicts", "checks", "variants"):
        assert key in data
    assert data["meta"]["duration"] == 1.0 and data["meta"]["presets"] == ["paper", "realistic"]
    assert set(data["verdicts"]) == {"baseline", "n20"}
    assert set(data["sensitivity_runs"]) == {"n20"}
    for preset in ("paper", "realistic"):
        for scenario, ratio in rp.CASES:
            node = data["runs"][preset][scenario][rp.mass_key(ratio)]
            for controller, sign in rp.CONTROLLER_RUNS:
                m = node[controller][sign]
                for field in (*fj.METRIC_NAMES, "tv_error", "kappa_steady", "u_hf_rms_steady"):
                    assert field in m, (preset, scenario, controller, sign, field)
        for sign in rp.SIGN_LAWS:
            assert set(data["table3"][preset][sign]) == set(rp.CONTROLLER_ORDER)
            assert [c["id"] for c in data["claims"][preset][sign]] == [1, 2, 3, 4, 5]
            for variant in ("baseline", "n20"):
                verdicts = data["verdicts"][variant][preset][sign]
                assert set(verdicts) == {"1", "2", "3", "4", "5"}
                assert set(verdicts.values()) <= {rp.REPRODUCED, rp.PARTLY, rp.NOT_REPRODUCED}

    report = (out / "report.md").read_text()
    for heading in ("## Verdicts", "## Table 3 analogue", "## Claims in detail", "## Sensitivity"):
        assert heading in report
    expected = {
        f"{name}_{preset}.png"
        for preset in ("paper", "realistic")
        for name in (
            "fig3_tracking",
            "fig4_sine",
            "fig5_6_mass_ratios",
            "fig7_8_varying_mass",
            "fig9_kappa",
            "actuation",
        )
    }
    assert set(os.listdir(out / "figures")) == expected
    for name in expected:
        path = out / "figures" / name
        assert f"(figures/{name})" in report
        width, height = _png_size(path)
        assert 600 <= width <= 2000 and 400 <= height <= 2000, (name, width, height)
        assert 5_000 < path.stat().st_size < 600_000, name
        image = mpimg.imread(path)
        assert image.shape[:2] == (height, width) and image.std() > 0.01, name


def test_reproduce_report_name_and_bad_input(tmp_path, capsys):
    assert cli.main(["reproduce", "--out", str(tmp_path), "--variants", "bogus"]) == 2
    assert "--variants" in capsys.readouterr().err
    assert cli.main(["reproduce", "--out", str(tmp_path), "--duration", "0.01"]) == 2
    assert "--duration must be >= 0.1 s" in capsys.readouterr().err
    assert cli.main(["reproduce", "--out", str(tmp_path), "--preset", "none"]) == 2
    assert rp.report_file_name("docs") == "reproduction.md"
    assert rp.report_file_name("./docs/") == "reproduction.md"
    assert rp.report_file_name("results/reproduce") == "report.md"
    assert rp.report_file_name("docs", "other.md") == "other.md"
    with pytest.raises(ValueError, match="--report-name"):
        rp.report_file_name("x", "../evil.md")
    assert rp.parse_variants("none") == rp.VARIANTS[:1]
    assert [v.name for v in rp.parse_variants("wq80,n20")] == ["baseline", "n20", "wq80"]


def _leaves(node, path=()):
    """(path, metrics dict) for every run in a results.json ``runs`` tree."""
    if isinstance(node, dict) and "iae" in node:
        yield path, node
        return
    for key, child in node.items():
        yield from _leaves(child, (*path, key))


def test_reproduce_uses_every_core_by_default_with_results_equal_to_one_device(tmp_path):
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("JAX_ENABLE_X64", "XLA_FLAGS")}
    base = [sys.executable, "-m", "flexarm_jax.cli", "reproduce", "--duration", "0.5"]
    base += ["--variants", "none", "--preset", "paper"]
    outs = {}
    for label, extra in (("all", []), ("one", ["--devices", "1"])):
        out = tmp_path / label
        proc = subprocess.run(
            [*base, "--out", str(out), *extra], capture_output=True, text=True, env=env, timeout=300
        )
        assert proc.returncode == 0, proc.stderr
        summary = json.loads(proc.stdout)
        results = json.loads((out / "results.json").read_text())
        assert results["meta"]["devices"] == summary["devices"]
        outs[label] = (summary["devices"]["n_devices"], results)
    assert outs["one"][0] == 1
    assert outs["all"][0] == max(1, min(os.cpu_count() or 1, 8))
    runs_all = dict(_leaves(outs["all"][1]["runs"]))
    runs_one = dict(_leaves(outs["one"][1]["runs"]))
    assert runs_all.keys() == runs_one.keys() and len(runs_all) == 25
    for path, a in runs_all.items():
        b = runs_one[path]
        assert a["diverged"] == b["diverged"], path
        for key in ("iae", "iae_6_7", "max_abs_error", "tv_u", "kappa_max", "tv_error"):
            np.testing.assert_allclose(a[key], b[key], rtol=1e-6, atol=1e-12, err_msg=str(path))
    assert outs["all"][1]["verdicts"] == outs["one"][1]["verdicts"]
