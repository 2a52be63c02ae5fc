"""`make tune`'s runner (`tuning.run`): outputs, checkpoints and resume, targets side by side,
reuse of finished results, failures, and the command line."""

import json
import multiprocessing
import os
import signal
import subprocess
import sys

import jax
import pytest
from conftest import quiet, tiny

from flexarm_jax import tune_runner as runner
from flexarm_jax.tune_report import write_tune_report
from flexarm_jax.tune_runner import (
    TuningFailed,
    TuningInterrupted,
    checkpoint_name,
    finished_result,
    provenance,
    run_tuning,
    same_settings,
    settings_of,
)
from flexarm_jax.tuning import ConfigError, config_from_dict

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TWO = tiny(targets=["pid", "sm-adrc-bl"])


BOTH = tiny(targets=["pid", "sm-adrc-bl", "sm-adrc"])


@pytest.fixture(scope="module")
def side_by_side(tmp_path_factory):
    """pid, sm-adrc-bl and sm-adrc tuned two at a time (``jobs`` = 2), each target in its own
    spawned process: sm-adrc-bl, listed before sm-adrc, waits for that target's worker and
    continues its result."""
    out = tmp_path_factory.mktemp("both")
    return out, run_tuning(BOTH, str(out), log=quiet, jobs=2)


def test_outputs_are_the_results_a_report_and_no_checkpoints(side_by_side):
    out, res = side_by_side
    assert list(res) == ["pid", "sm-adrc-bl", "sm-adrc"]
    for target, r in res.items():
        with open(out / f"tuned_{target}.json") as f:
            saved = json.load(f)
        assert saved["gains"] == r["gains"] and saved["settings"] == BOTH.to_dict()
        assert saved["provenance"] == provenance()
    assert not list(out.glob("checkpoint_*"))
    # sm-adrc-bl continued sm-adrc's finished result: its nested runs are that target's runs
    runs = res["sm-adrc-bl"]["budget"]["runs"]
    exact = {k.removeprefix("sm-adrc "): v for k, v in runs.items() if k.startswith("sm-adrc ")}
    assert exact == res["sm-adrc"]["budget"]["runs"]
    assert os.path.getmtime(out / "tuned_sm-adrc.json") <= os.path.getmtime(
        out / "tuned_sm-adrc-bl.json"
    )
    files = write_tune_report(str(out), res)
    assert {"report.md", "iae_vs_mass.png"} <= set(files)
    report = (out / "report.md").read_text()
    assert "| PID |" in report and "| SM-ADRC (boundary layer) |" in report


@pytest.mark.parametrize("stop_at", [2, 6])
def test_a_stopped_run_resumes_to_the_same_result(side_by_side, tmp_path, stop_at):
    """Stopped after a checkpoint (in pid's stages, or in sm-adrc's pipeline nested in
    sm-adrc-bl's state), ``resume`` finishes in this process, one target after the other, to
    the bit of the uninterrupted side-by-side results, and keeps the finished targets."""
    _, both = side_by_side
    whole = {t: both[t] for t in TWO.targets}
    saves = {"n": 0}

    def stop():
        saves["n"] += 1
        return saves["n"] == stop_at

    with pytest.raises(TuningInterrupted):
        run_tuning(TWO, str(tmp_path), log=quiet, should_stop=stop)
    (ckpt,) = tmp_path.glob("checkpoint_*")
    json.loads(ckpt.read_text())  # plain JSON
    res = run_tuning(TWO, str(tmp_path), resume=True, log=quiet)
    for target in whole:
        assert res[target]["gains"] == whole[target]["gains"]
        assert res[target]["judge"]["worst_iae"] == whole[target]["judge"]["worst_iae"]
        assert res[target]["budget"]["runs"] == whole[target]["budget"]["runs"]
    lines = []
    run_tuning(TWO, str(tmp_path), resume=True, log=lines.append)
    assert sum("done (from" in s for s in lines) == 2


def test_a_failed_worker_is_reported_by_target_and_a_bad_checkpoint_before_any_work(tmp_path):
    """Workers that fail (here: a corrupt checkpoint state) end the run with `TuningFailed`
    naming each failed target, and the target still waiting never starts (3 targets, 2 at a
    time); a checkpoint of other settings is refused before any worker starts."""
    config = tiny(targets=["pid", "adrc", "pid-dob"])
    for target in ("pid", "adrc"):
        ckpt = {"config": config.to_dict(), "provenance": provenance(), "target": target}
        (tmp_path / checkpoint_name(target)).write_text(json.dumps({**ckpt, "state": {"x": 1}}))
    with pytest.raises(TuningFailed) as failed:
        run_tuning(config, str(tmp_path), resume=True, log=quiet, jobs=2)
    assert "pid (exit code 1)" in str(failed.value) and "adrc (exit code 1)" in str(failed.value)
    assert "pid-dob" not in str(failed.value) and not (tmp_path / "tuned_pid-dob.json").exists()
    (tmp_path / checkpoint_name("adrc")).write_text(
        json.dumps({"config": {"other": 1}, "target": "adrc", "state": {}})
    )
    for jobs in (1, 2):
        with pytest.raises(ConfigError, match=r"adrc\.json was made with different settings"):
            run_tuning(config, str(tmp_path), resume=True, log=quiet, jobs=jobs)


def test_results_and_checkpoints_of_other_code_or_settings_are_not_reused(tmp_path):
    config = tiny(targets=["pid"])
    here = provenance()
    assert set(here) == {"sources", "jax", "jaxlib", "numpy", "cma"} and len(here["sources"]) == 16
    path = tmp_path / "tuned_pid.json"
    for prov, settings, kept in [
        (here, config.to_dict(), True),
        ({**here, "sources": "0" * 16}, config.to_dict(), False),  # other code
        ({**here, "jax": "0.0.1"}, config.to_dict(), False),  # another JAX
        (None, config.to_dict(), False),  # no provenance
        (here, {**config.to_dict(), "seed": 7}, False),  # other settings
    ]:
        path.write_text(json.dumps({"gains": {}, "settings": settings, "provenance": prov}))
        assert (finished_result(config, str(tmp_path), "pid") is not None) is kept, prov
    ckpt = {"config": config.to_dict(), "target": "pid", "state": {}}
    (tmp_path / checkpoint_name("pid")).write_text(
        json.dumps({**ckpt, "provenance": {**here, "sources": "0" * 16}})
    )
    with pytest.raises(ConfigError, match=r"made by other code or libraries \(sources 0+ -> "):
        run_tuning(config, str(tmp_path), resume=True, log=quiet)


def test_a_targets_result_depends_only_on_the_settings_it_reads():
    """[continuation] counts for a boundary-layer target only; of [gains] only the target's
    own and those of the target it continues (a boundary-layer target's exact-sign target,
    PID+DOB's PID)."""
    base = config_from_dict({})
    other = config_from_dict(
        {"continuation": {"eps": [1e-3]}, "gains": {"pid": {"initial": {"kp": 2.0}}}}
    )
    saved = base.to_dict()
    for target, same in [
        ("pid", False),
        ("pid-dob", False),
        ("adrc", True),
        ("sm-adrc", True),
        ("sm-adrc-bl", False),
    ]:
        assert same_settings(saved, other, target=target) is same, target
    assert not same_settings(saved, other)  # without a target every setting counts
    assert set(settings_of(saved, "sm-adrc-bl")["gains"]) == {"sm-adrc", "sm-adrc-bl"}
    assert set(settings_of(saved, "pid-dob")["gains"]) == {"pid", "pid-dob"}
    assert "continuation" not in settings_of(saved, "adrc")


def test_a_worker_ignores_stop_signals_once_its_work_is_over(monkeypatch, tmp_path):
    """After its target is done or has failed, a worker ignores SIGTERM and Ctrl-C: a stop sent
    to the others must not kill one whose interpreter is shutting down."""

    def fails(*args, **kwargs):
        raise RuntimeError("target failed")

    monkeypatch.setattr(runner, "tune_target", fails)
    saved = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        with pytest.raises(RuntimeError, match="target failed"):
            runner.run_worker(
                tiny(),
                "pid",
                str(tmp_path),
                False,
                {},
                jax.device_count(),
                1,
                multiprocessing.Event(),
            )
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


def test_the_script_reports_a_bad_config_in_one_line_and_has_the_cli_options(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[polish]\nsteps = -3\n")
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, "optimize", "tune_gains.py"), "--config", str(bad)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "[polish] steps" in out.stderr
    import argparse

    from flexarm_jax.tune_cli import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    text = parser.format_help()
    for option in ("--target", "--steps", "--candidates", "--resume", "--devices", "--jobs"):
        assert option in text
