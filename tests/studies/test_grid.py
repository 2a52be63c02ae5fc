"""Gain grids under the judge (optimize/studies/grid.py and judge_grid.py, `make tune-grid`):
the bound a grid gives, the exactness of the box grid's branch and bound, the knife-edge
checks and the page."""

import contextlib
import io
import itertools
import json

import judge_grid
import numpy as np
import pytest
from conftest import quiet, tiny
from grid import box_bound, grid_check, grid_minimum, knife_edge
from helpers import without_history

from flexarm_jax.tuning import Budget, Model, Run, evaluate, worst_score

CONFIG = tiny(targets=["pid"])
RUN = Run(CONFIG, "pid", 0, log=quiet)
MODEL = Model(substeps=4, x64=True, vmax=10.0)  # the judge's first substep count
CENTRE = RUN.space.encode({"kp": 30.0, "ki": 20.0})


def worst(thetas):
    """Every gain set's worst IAE on every benchmark run at the judge's first count."""
    return worst_score(evaluate(RUN.space, thetas, RUN.cases, MODEL, duration=2.5))


@pytest.fixture(scope="module")
def box():
    """A 4-point-per-gain box grid and the worst IAE of each of its points on every run."""
    sp = RUN.space
    axes = [np.linspace(lo, hi, 4) for lo, hi in zip(sp.log_lower, sp.log_upper, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, sp.dim)
    return grid, worst(grid)


def test_a_grid_bounds_the_judged_scores_of_its_points():
    """Every point runs at the judge's first substep count; the lowest of those is at most
    the finalists' judged score (the judge takes the worse over its counts), and the next
    level is one step wide around the best judged point."""
    (level,) = grid_check(RUN, CENTRE, points=2, half_width=0.1, levels=1, finalists=2)
    assert level["points"] == 8 and level["step"] == pytest.approx(0.2)
    assert level["lower_bound"] <= level["score"] + 1e-12
    corners = CENTRE + 0.1 * np.array(list(itertools.product([-1, 1], repeat=3)))
    assert level["lower_bound"] == pytest.approx(worst(corners).min(), rel=1e-12)
    a, b = grid_check(RUN, CENTRE, points=2, half_width=0.1, levels=2, finalists=2)
    assert a == {**level, "wall_s": a["wall_s"]} and b["half_width"] == pytest.approx(0.2)
    assert b["lower_bound"] <= b["score"] + 1e-12
    with pytest.raises(ValueError, match="grid needs points >= 2"):
        grid_check(RUN, CENTRE, points=1, half_width=0.1)


@pytest.mark.parametrize("first", ["tracking m=4", None])
def test_the_branch_and_bound_finds_the_grid_s_exact_minimum_while_pruning(box, first):
    """Bounded by tracking at 4 m0 (a weak bound) or by the varying-mass run (the default):
    only part of the grid is run in full, yet the minimum and every point that could be
    below it are those of running every point on every run."""
    grid, full = box
    cases = [c for c in RUN.cases if c.label == first] or None
    lower, got, done = grid_minimum(RUN, grid, MODEL, Budget(), chunk=1, first=cases)
    assert done < len(grid)  # pruned
    assert got.min() == pytest.approx(full.min(), rel=1e-12)
    run_in_full = np.isfinite(got)
    assert run_in_full.sum() == done
    assert np.allclose(got[run_in_full], full[run_in_full], rtol=1e-12)
    assert np.all(lower <= full + 1e-12)  # the bounding run's IAE is at most the worst
    assert np.all(lower[~run_in_full] >= full.min())  # no pruned point could be the lowest
    assert np.all(run_in_full[lower < full.min()])


def test_every_point_at_most_keep_is_run_in_full_and_the_box_counts_are_exact(box):
    grid, full = box
    below = float(np.sort(full)[5])
    _, got, done = grid_minimum(RUN, grid, MODEL, Budget(), chunk=1, keep=below)
    assert np.sum(got <= below) == np.sum(full <= below) == 6 and done < len(grid)
    # basin grids of 3 points per gain are box points again (one step either side): the
    # count is of distinct points
    r = box_bound(RUN, points=4, below=below, basins=2, basin_points=3, log=quiet)
    assert r["box_lowest"] == pytest.approx(full.min(), rel=1e-12) and r["points"] == 64
    assert r["n_below"] == 6 and r["lowest"] == pytest.approx(r["box_lowest"], rel=1e-12)
    assert 1 <= len(r["basins"]) <= 2 and r["first"] == ["varying-mass"]
    # the judge takes the worse over S = 4 and 8 (and the grid): never below the S = 4 lowest
    assert r["score"] >= r["lowest"] - 1e-12 and r["judged_below"] <= r["judged_passed"]
    assert r["judged"] >= min(r["n_below"], r["judged_max"])
    assert all(s["score"] <= below for s in r["judged_below_sets"])
    with pytest.raises(ValueError, match="box grid needs points >= 2"):
        box_bound(RUN, points=1)


def test_knife_edge_tells_a_robust_gain_set_from_one_past_the_edge():
    """On copies that equal the plant (spread 0) and under a negligible gain error a passing
    gain set passes everywhere; gains far past the stability edge fail everything."""
    flat = Run(tiny(targets=["pid"], margin={"spread": 0.0}), "pid", 0, log=quiet)
    bad = RUN.space.encode({"kp": 200.0, "ki": 500.0, "kd": 1e-3})
    ok, past = flat.judge(np.array([CENTRE, bad]), Budget())
    assert ok["passed"] and not past["passed"]
    a, b = knife_edge(flat, [CENTRE, bad], copy_seeds=2, gain_error=1e-9)
    assert a["copy_seeds_diverged"] == 0 and a["gain_error_failed"] == 0.0
    assert a["margin_passed_seeds"] == 2
    assert all(b["models"].values()) and b["copy_seeds_diverged"] == 2
    assert b["gain_error_failed"] == 1.0 and b["margin_passed_seeds"] == 0
    assert list(a["models"]) == [
        "S = 4, float32",
        "S = 20, float64",
        "S = 10, float64",
        "S = 2, float32",
    ]


def run_script(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = judge_grid.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def test_the_script_writes_the_grid_and_box_tables(tmp_path, tiny_toml):
    picks, doc = tmp_path / "picks", tmp_path / "grid.md"
    picks.mkdir()
    pick = {"gains": {"kp": 30.0, "ki": 20.0, "kd": 0.26}, "judge": {"score": 0.5}}
    (picks / "tuned_pid.json").write_text(json.dumps(pick))
    argv = ["--config", tiny_toml, "--picks", picks, "--optimum", tmp_path / "none"]
    argv += ["--doc", doc, "--points", 3, "--half-width", 0.2]
    code, _, err = run_script(argv)
    assert code == 0, err
    page = doc.read_text()
    assert "Centre: the tuner's pick" in page and "| 1 | 27 | 0.2 | 0.2 |" in page
    assert "| 2 | 27 |" in page and "the 3-ratio grid's" in page
    argv[-3:] = [2, "--half-width", 0.1]
    argv += ["--levels", 1, "--box", 3, "--basins", 1, "--basin-points", 2, "--below", 1]
    code, _, err = run_script([*argv, "--knife-edge", 2])
    assert code == 0, err
    page = doc.read_text()
    assert "| whole box | - | - | 27 |" in page and "at most 1 at S = 4: **" in page
    assert "pass the bounding run (varying-mass) at S = 4" in page
    assert "| diverges at S = 4, float32 | diverges at S = 20, float64 |" in page
    assert "| the tuner's pick: kp = 30, ki = 20, kd = 0.26 | 0.5 |" in page
    assert "diverges at S = 2, float32 | copy seeds diverging (of 6) | seeds whose" in page
    assert "Command: `python optimize/studies/judge_grid.py --config " in page
    assert without_history(page)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--points", "1"], "--points must be an integer >= 2; got '1'"),
        (["--half-width", "0"], "--half-width must be finite and > 0"),
        (["--basin-points", "1"], "--basin-points must be an integer >= 2"),
        (["--points", "200"], "a grid of 200^3 = 8000000 points is over 1000000"),
        (["--target", "nope"], "invalid choice: 'nope'"),
    ],
)
def test_bad_options_are_one_line_errors(tmp_path, tiny_toml, argv, message):
    argv = ["--config", tiny_toml, "--doc", tmp_path / "g.md", *argv]
    code, _, err = run_script([*argv, "--picks", tmp_path, "--optimum", tmp_path])
    assert code == 2 and err.startswith("judge_grid.py: error: ") and err.count("\n") == 1
    assert message in err
