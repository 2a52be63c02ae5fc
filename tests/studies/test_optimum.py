"""CMA-ES on the judge itself (optimize/studies/optimum.py and judge_optimum.py, `make
tune-optimum`): its run count, its guarantee never to end above its start, the script's page
and reuse."""

import contextlib
import io
import json

import judge_optimum
import numpy as np
import pytest
from conftest import quiet, tiny
from helpers import without_history
from optimum import OptimumSettings, evaluations_runs, optimum_markdown
from optimum import judge_optimum as optimum_of

from flexarm_jax.tuning import Run

CONFIG = tiny(targets=["pid"])
SETTINGS = OptimumSettings(starts=2, generations=2, popsize=4, finalists=2)
GIVEN = {"kp": 30.0, "ki": 20.0, "kd": 0.3}


@pytest.fixture(scope="module")
def optimum():
    return optimum_of(CONFIG, "pid", SETTINGS, x0=CONFIG.gains["pid"].encode(GIVEN), log=quiet)


def test_it_counts_its_runs_and_never_ends_above_its_start(optimum):
    """Each start ends with its start point among the gain sets judged in full, so its
    result is at most its start's judged score; the runs are exactly generations x popsize
    judge evaluations without the grid plus the finalists' with it."""
    res = optimum
    n_cases = len(Run(CONFIG, "pid", 0, log=quiet).cases)
    assert [r["start"] for r in res["starts"]] == ["given gains", "random 1"]
    for r in res["starts"]:
        assert r["evaluations"] == 2 * 4
        assert r["runs"] == evaluations_runs(CONFIG, SETTINGS, n_cases)
        assert r["score"] <= r["start_score"]
    assert res["given"]["passed"] and res["given"]["gains"] == pytest.approx(GIVEN)
    assert res["starts"][0]["start_score"] == pytest.approx(res["given"]["score"], rel=1e-12)
    assert res["best"]["score"] <= res["given"]["score"]
    assert res["best"] == min(res["starts"], key=lambda r: r["score"])
    md = optimum_markdown([res])
    assert "| PID | given gains |" in md and "| PID | random 1 |" in md
    ratio = res["given"]["score"] / res["best"]["score"]
    assert f"| PID | {res['best']['score']:.5g} | {res['given']['score']:.5g} | {ratio:.3f} |" in md


def test_the_start_is_always_judged_in_full():
    """From a poor start (the box's upper corner): with one finalist the result is the start
    itself, whatever CMA-ES found; with two, a visited gain set that beats it."""
    space = CONFIG.gains["pid"]
    x0 = space.log_upper.copy()
    got = {}
    for finalists in (1, 2):
        settings = OptimumSettings(starts=1, generations=1, popsize=4, finalists=finalists)
        res = optimum_of(CONFIG, "pid", settings, x0=x0, log=quiet)
        (got[finalists],) = res["starts"]
        assert got[finalists]["start_score"] == pytest.approx(res["given"]["score"], rel=1e-12)
    assert np.allclose(space.encode(got[1]["gains"]), x0)
    assert got[1]["score"] == got[1]["start_score"] == got[2]["start_score"]
    assert got[2]["score"] < got[2]["start_score"]


@pytest.mark.parametrize(
    ("over", "message"),
    [
        ({"starts": 0}, "optimum starts must be an integer >= 1"),
        ({"finalists": 1.5}, "optimum finalists must be an integer >= 1"),
        ({"sigma0": 0.0}, r"optimum sigma0 must be in \(0, 1\]"),
    ],
)
def test_bad_settings_are_errors(over, message):
    with pytest.raises(ValueError, match=message):
        OptimumSettings(**over)


def run_script(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = judge_optimum.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def test_the_script_writes_its_page_and_reuses_its_results(tmp_path, tiny_toml):
    """Settings from a TOML file, the given gains from a picks folder, one JSON per target
    (a rerun reuses it unless made with other settings, given gains or code) and the page."""
    picks, out, doc = tmp_path / "picks", tmp_path / "out", tmp_path / "optimum.md"
    picks.mkdir()
    (picks / "tuned_pid.json").write_text(json.dumps({"gains": GIVEN}))
    argv = ["--config", tiny_toml, "--target", "pid", "--starts", 1, "--generations", 1]
    argv += ["--popsize", 2, "--picks", picks, "--out", out, "--doc", doc]
    code, log, err = run_script(argv)
    assert code == 0, err
    res = json.loads((out / "optimum_pid.json").read_text())
    assert res["starts"][0]["start"] == "given gains" and res["given"]["passed"]
    assert res["given"]["gains"] == pytest.approx(GIVEN)
    page = doc.read_text()
    assert "| PID | given gains |" in page and "--generations 1" in page
    assert "the worse of S = 4 and S = 8" in page and "3-ratio grid" in page
    assert without_history(page)
    code, log, _ = run_script(argv)
    assert code == 0 and "[pid] done (from" in log
    made = res["made_with"]
    (out / "optimum_pid.json").write_text(
        json.dumps({**res, "made_with": {**made, "study_sources": "0" * 16}})
    )
    code, log, _ = run_script(argv)
    assert code == 0 and "done (from" not in log
    assert "was made with other settings, given gains or code: running it again" in log
    assert json.loads((out / "optimum_pid.json").read_text())["made_with"] == made


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--starts", "0"], "--starts must be an integer >= 1; got '0'"),
        (["--popsize", "1"], "--popsize must be an integer >= 2"),
        (["--duration", "-1"], "--duration must be finite and > 0"),
        (["--target", "nope"], "invalid choice: 'nope'"),
    ],
)
def test_bad_options_are_one_line_errors(argv, message):
    code, _, err = run_script(argv)
    assert code == 2 and err.startswith("judge_optimum.py: error: ") and err.count("\n") == 1
    assert message in err
