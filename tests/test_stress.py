"""`flexarm stress`: rows cross-checked against independent `simulate` calls; CLI, files, doc."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

import flexarm_jax as fj
from flexarm_jax import cli, stress, stress_report
from flexarm_jax.errors import ValidationError
from flexarm_jax.modal import ModalLink
from flexarm_jax.realism import realistic_plant

DURATION = 1.5  # s: the start of the move


def _direct_worst(name, gains, options, seeds, substeps):
    """Worst IAE and divergence over the benchmark runs, one `simulate` call per run."""
    worst, diverged = -np.inf, False
    for s in substeps:
        config = fj.SimConfig(substeps=s, vmax=stress.BENCHMARK_VMAX, friction="exact")
        for seed in seeds:
            for r, run in enumerate(stress.benchmark_runs()):
                plant = realistic_plant(seed=seed, stream=r, **options)
                scenario = fj.make_scenario(run.scenario, duration=DURATION)
                m = fj.simulate(name, gains, scenario, run.mass_ratio, plant=plant, config=config)
                worst = max(worst, float(m.metrics.iae))
                diverged |= bool(m.metrics.diverged)
    return worst, diverged


def test_several_tuned_folders_give_one_labelled_gain_set_each(tmp_path):
    for folder, wc in (("tune", 3.0), ("tune-rig", 2.0)):
        (tmp_path / folder).mkdir()
        gains = {"wc": wc, "wo": 120.0, "bhat": 80.0}
        (tmp_path / folder / "tuned_adrc.json").write_text(json.dumps({"gains": gains}))
    pid_df = {"kp": 2.0, "ki": 3.0, "kd": 0.2, "derivative_filter": 40.0}
    (tmp_path / "tune-rig" / "tuned_pid-df.json").write_text(json.dumps({"gains": pid_df}))
    dirs = [str(tmp_path / "tune"), str(tmp_path / "tune-rig")]
    sets = stress.load_gain_sets(["adrc", "pid"], dirs)
    assert [(g.controller, g.label) for g in sets] == [
        ("adrc", "paper"),
        ("adrc", "tuned"),
        ("adrc", "tuned (tune-rig)"),
        ("pid", "paper"),
        ("pid", "tuned (tune-rig)+df"),  # the pid-df target: gains and filter tuned together
    ]
    assert [g.gains["wc"] for g in sets[1:3]] == [3.0, 2.0]
    assert sets[4].options == (("derivative_filter", 40.0),) and sets[4].gains["kd"] == 0.2
    # --derivative-filter adds a filtered copy of unfiltered PID sets only: a tuned filter stays
    labels = [g.label for g in stress.with_derivative_filter(sets, 50.0) if g.controller == "pid"]
    assert labels == ["paper", "tuned (tune-rig)+df", "paper+Df50"]
    with pytest.raises(ValidationError, match="--tuned"):
        stress.load_gain_sets(["adrc"], [str(tmp_path / "missing")])


def test_stress_rows_equal_independent_simulations(tmp_path):
    tuned = {"wc": 3.0, "wo": 120.0, "bhat": 80.0}
    (tmp_path / "tuned_adrc.json").write_text(json.dumps({"gains": tuned, "free": ["wc"]}))
    sets = stress.load_gain_sets(["adrc"], str(tmp_path))
    assert [g.label for g in sets] == ["paper", "tuned"] and sets[1].gains["wo"] == 120.0
    lines = []
    result = stress.run_stress(
        sets,
        effects=("gauge_noise", "delay_samples", "stiffness_scale", "rig"),
        seeds=(0, 1),
        substeps=(1, 2),
        duration=DURATION,
        log=lines.append,
        mesh=None,
    )
    assert lines and all(line.startswith("stress: adrc S=") for line in lines)
    rows = result["rows"]
    assert len(rows) == 2 * (1 + 3 + 3 + 4 + 1)
    assert not result["settings"]["judge"]
    checked = 0
    for row in rows:
        if row["effect"] not in ("nominal", "gauge_noise", "rig", "delay_samples"):
            continue
        if row["effect"] == "delay_samples" and row["level"] != 2:
            continue
        gains = dict(zip(sets[0].gains, sets[0].gains.values(), strict=True))
        if row["gain_set"] == "tuned":
            gains = sets[1].gains
        seeds = (0, 1) if row["options"].get("gauge_noise", 0) > 0 else (0,)
        worst, div = _direct_worst("adrc", gains, row["options"], seeds, (1, 2))
        assert row["worst_iae"] == pytest.approx(worst, rel=1e-9), row["label"]
        assert row["diverged"] == div, row["label"]
        assert bool(row["diverged_runs"]) == div
        checked += 1
    assert checked == 2 * 6
    # the effects really act: noise and delay change the worst IAE of the paper gains
    paper = {(r["effect"], r["level"]): r for r in rows if r["gain_set"] == "paper"}
    assert paper[("gauge_noise", 0.01)]["worst_iae"] != paper[("nominal", None)]["worst_iae"]
    table = stress.stress_table(result)
    assert table.count("\n") == 3 and "| ADRC | tuned |" in table
    text = stress.survival_text(result).splitlines()
    assert len(text) == 2 and text[1].startswith("- ADRC, tuned gains: ")
    summary = stress.survival(result)
    assert set(summary) == {"adrc/paper", "adrc/tuned"}
    for key, s in summary.items():
        failed = [r for r in rows if f"{r['controller']}/{r['gain_set']}" == key and r["diverged"]]
        assert s["survives_all"] == (not failed)


def test_the_modal_column_equals_independent_simulations_on_the_modal_link(tmp_path):
    """Paper SM-ADRC over 1.8 s: the nominal runs hold, the modal link's diverge at 0.1 m0
    (beams 0.015 and 0.05 kg, at about 1.6-1.8 s); a slower tuned set (wc 3) too."""
    duration = 1.8
    slow = {"wc": 3.0, "wo": 40.0, "bhat": 56.94}
    (tmp_path / "tuned_sm-adrc.json").write_text(json.dumps({"gains": slow}))
    sets = stress.load_gain_sets(["sm-adrc"], str(tmp_path))
    lines = []
    result = stress.run_stress(
        sets, effects=("modal",), substeps=(1, 2), duration=duration, log=lines.append, mesh=None
    )
    assert any(line.startswith("stress: sm-adrc S=1 (modal link)") for line in lines)
    assert result["settings"]["modal"] == {
        "beam_masses": [0.015, 0.05, 0.11],
        "modes": 2,
        "modal_damping": 0.0,
    }
    rows = result["rows"]
    assert [(r["gain_set"], r["effect"], r["level"]) for r in rows] == [
        (g, e, lv)
        for g in ("paper", "tuned")
        for e, lv in [("nominal", None)] + [("modal", b) for b in (0.015, 0.05, 0.11)]
    ]
    for row in rows:
        gains = sets[0].gains if row["gain_set"] == "paper" else sets[1].gains
        if row["effect"] == "modal":
            assert row["plant"] == "modal" and row["options"] == {}
            assert row["plant_options"] == {
                "beam_mass": row["level"],
                "modes": 2,
                "modal_damping": 0,
            }
            plant = ModalLink(beam_mass=row["level"], modes=2, modal_damping=0.0)
        else:
            assert row["plant"] == "flexible-link"
            plant = fj.PAPER_PLANT
        worst, diverged, rms = -np.inf, [], 0.0
        for s in (1, 2):
            config = fj.SimConfig(substeps=s, vmax=stress.BENCHMARK_VMAX, friction="exact")
            for run in stress.benchmark_runs():
                scenario = fj.make_scenario(run.scenario, duration=duration)
                m = fj.simulate(
                    "sm-adrc", gains, scenario, run.mass_ratio, plant=plant, config=config
                )
                worst = max(worst, float(m.metrics.iae))
                rms = max(rms, float(m.metrics.rms_voltage))
                if bool(m.metrics.diverged):
                    diverged.append(f"{run.label} (S={s}, seed 0)")
        assert row["worst_iae"] == pytest.approx(worst, rel=1e-9), row["label"]
        assert row["diverged_runs"] == diverged, row["label"]
        assert row["worst_rms_voltage"] == pytest.approx(rms, rel=1e-9), row["label"]
        if row["effect"] == "nominal":
            nominal_rms = 0.0 if diverged else rms  # a diverged nominal is no reference
        assert row["limit_cycle"] == (not diverged and rms > max(5.0, 2 * nominal_rms))
    paper = {r["level"]: r for r in rows[:4]}
    assert not paper[None]["diverged"] and paper[0.015]["diverged"] and paper[0.05]["diverged"]
    assert paper[0.05]["diverged_runs"] == [
        "tracking m=0.1 (S=1, seed 0)",
        "tracking m=0.1 (S=2, seed 0)",
    ]
    summary = stress.survival(result)
    assert summary["sm-adrc/paper"]["modal"] is False
    assert summary["sm-adrc/paper"]["failed"] == ["modal 0.015", "modal 0.05"]
    table = stress.stress_table(result)
    assert table.splitlines()[0].endswith("| nominal | modal 0.015 | modal 0.05 | modal 0.11 |")
    text = stress.survival_text(result).splitlines()[0]
    assert "Survives the modal link (no divergence, no limit cycle): no." in text
    # a setting with no divergence but the voltage at its limit is marked
    lim = {**rows[3], "limit_cycle": True}
    assert stress.stress_table({"rows": [lim]}).endswith(f"| {lim['worst_iae']:.3g} lim |")
    held = [{**r, "diverged": False, "limit_cycle": False} for r in rows[:4]]
    assert stress.survival({"rows": held})["sm-adrc/paper"]["modal"] is True
    assert stress.survival({"rows": [*held[:3], lim]})["sm-adrc/paper"]["modal"] is False
    breaking = stress.breaking_table(result)
    assert "| modal link (beam mass, kg) |" in breaking.splitlines()[0]
    assert "| SM-ADRC | paper | 0/12 | 0.015, 0.05 |" in breaking
    plot = tmp_path / "modal.png"
    stress_report.plot_stress(result, str(plot))
    assert plot.stat().st_size > 1000
    section = stress_report.generated_section(result, str(plot), "flexarm stress", str(tmp_path))
    assert "| modal m_b | the modal link (`--plant modal --modes 2" in section
    assert "beam masses 0.015, 0.05, 0.11 kg" in section and table in section


def test_stress_cli_writes_json_figure_and_doc(tmp_path, capsys):
    out, doc = tmp_path / "s.json", tmp_path / "realism.md"
    doc.write_text(
        "# Title\n\nhand-written intro\n\n"
        + stress.DOC_MARKERS[0]
        + "\nold\n"
        + stress.DOC_MARKERS[1]
        + "\n\nhand-written outro\n"
    )
    argv = [
        "stress",
        "--out",
        str(out),
        "--controllers",
        "pid",
        "--effects",
        "delay_samples",
        "--substeps",
        "1",
        "--duration",
        str(DURATION),
        "--doc",
        str(doc),
        "--devices",
        "1",
        "--tuned",
        str(tmp_path),
    ]
    assert cli.main(argv) == 0
    printed = capsys.readouterr()
    assert "| PID | paper |" in printed.out
    assert "stress: pid S=1" in printed.err
    result = json.loads(out.read_text())
    assert [r["effect"] for r in result["rows"]] == ["nominal"] + ["delay_samples"] * 3
    assert all(np.isfinite(r["worst_iae"]) for r in result["rows"])
    assert os.path.getsize(tmp_path / "s.png") > 1000
    text = doc.read_text()
    assert "hand-written intro" in text and "hand-written outro" in text and "old" not in text
    assert stress.stress_table(result) in text
    assert "Command: `flexarm stress --out " in text


def test_stress_bad_input():
    with pytest.raises(ValidationError, match="--controllers"):
        stress.load_gain_sets(["lqr"], None)
    with pytest.raises(ValidationError, match="--substeps"):
        stress.parse_substeps("50,x")
    with pytest.raises(ValidationError, match=r"effect must be one of .*rig, modal"):
        stress.run_stress(stress.load_gain_sets(["pid"], None), effects=("wind",))
    assert cli.main(["stress", "--out", "x.txt"]) == 2
    with pytest.raises(ValidationError, match="--derivative-filter"):
        stress.with_derivative_filter([], -1.0)
    sets = stress.with_derivative_filter(
        stress.load_gain_sets(["pid", "adrc", "pid-dob"], None), 40
    )
    assert [(g.controller, g.label) for g in sets][3:] == [
        ("pid", "paper+Df40"),
        ("pid-dob", "paper+Df40"),
    ]
    assert sets[3].options == (("derivative_filter", 40.0),)


def _row(effect, level, n_div, c="pid", g="paper"):
    return {
        "controller": c,
        "gain_set": g,
        "effect": effect,
        "level": level,
        "n_diverged": n_div,
        "n_runs": 12,
        "worst_iae": 1.0,
        "diverged": n_div > 0,
        "label": effect,
    }


def test_breaking_levels_are_the_settings_worse_than_nominal_mildest_first():
    rows = [
        _row("nominal", None, 2),
        _row("encoder_counts", 1024, 5),
        _row("encoder_counts", 16384, 2),
        _row("encoder_counts", 4096, 3),
        _row("stiffness_scale", 0.9, 2),
        _row("stiffness_scale", 1.1, 4),
        _row("stiffness_scale", 1.03, 3),
        _row("rig", None, 2),
    ]
    levels = stress.breaking_levels({"rows": rows})[("pid", "paper")]
    assert levels == {"encoder_counts": [4096, 1024], "stiffness_scale": [1.03, 1.1], "rig": False}
    table = stress.breaking_table({"rows": rows})
    assert "| PID | paper | 2/12 | 4096, 1024 | 1.03, 1.1 | - |" in table
