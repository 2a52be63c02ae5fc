"""The comparison at equal runs (optimize/studies/compare.py, `make tune-compare`): which
results it runs, reuses and redoes, the page it writes, its command line."""

import contextlib
import io
import json

import compare
import pytest
from conftest import PER_SET, TINY_TOML, quiet, tiny
from helpers import without_history

from flexarm_jax.provenance import provenance
from flexarm_jax.tuning import config_from_dict


def run_main(argv) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = compare.main([str(a) for a in argv])
    return code, out.getvalue()


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """The script on pid, seed 0, at tiny settings: (argv, results folder, page, log)."""
    base = tmp_path_factory.mktemp("compare")
    (base / "tiny.toml").write_text(TINY_TOML)
    out, doc = base / "out", base / "docs" / "results.md"
    argv = ["--config", base / "tiny.toml", "--target", "pid", "--seed", 0, "--seeds", 1]
    argv += ["--out", out, "--doc", doc]
    code, log = run_main(argv)
    assert code == 0, log
    return argv, out, doc, log


def load(path):
    return json.loads(path.read_text())


def test_the_pipeline_runs_first_and_the_baselines_get_its_runs(compared):
    _, out, _, log = compared
    grad, rnd, cma = (load(out / f"{m}_pid_seed0.json") for m in compare.METHODS)
    heads = [s for s in log.splitlines() if s.startswith("==")]
    assert heads == [
        "== pid seed 0: gradient pipeline",
        "== pid seed 0: random search",
        "== pid seed 0: CMA-ES",
    ]
    config = tiny(targets=["pid"])
    assert grad["given_runs"] is None and grad["method"] == "gradient"
    for r in (grad, rnd, cma):
        assert r["settings"] == config.to_dict() and r["provenance"] == provenance()
    for r in (rnd, cma):
        assert r["given_runs"] == grad["runs"] and r["study_sources"] == compare.study_sources()
        assert grad["runs"] - PER_SET < r["runs"] <= grad["runs"]
        assert r["runs"] == sum(r["budget"]["runs"].values())


def test_the_page_shows_the_results_medians_runs_and_verdicts(compared):
    _, out, doc, _ = compared
    page = doc.read_text()
    grad, rnd, cma = (load(out / f"{m}_pid_seed0.json") for m in compare.METHODS)
    for label, r in (("gradient pipeline", grad), ("random search", rnd), ("CMA-ES", cma)):
        s = r["judge"]["score"]
        assert (
            f"| PID | {label} | 1 | {s:.4g} [{s:.4g}, {s:.4g}] | 0% | 1/1 | {r['runs']} |" in page
        )
    g, r_, c = (r["judge"]["score"] for r in (grad, rnd, cma))
    yes = {True: "yes", False: "**no**"}
    assert (
        f"| PID | {yes[g <= r_]} ({g:.4g} vs {r_:.4g}) | {yes[g <= c]} ({g:.4g} vs {c:.4g}) |"
        in page
    )
    assert "![judged IAE vs runs](figures/results_judged_vs_runs.png)" in page
    assert (doc.parent / "figures" / "results_judged_vs_runs.png").read_bytes()[:4] == b"\x89PNG"
    assert "Command: `python optimize/studies/compare.py --config " in page
    assert "benchmark.md#the-judge" in page
    assert without_history(page)


def test_a_rerun_reuses_every_result_and_rewrites_the_page(compared):
    argv, out, doc, _ = compared
    before = {p.name: p.read_text() for p in out.iterdir()}
    doc.unlink()
    code, log = run_main(argv)
    assert code == 0 and not [s for s in log.splitlines() if s.startswith("==")]
    assert {p.name: p.read_text() for p in out.iterdir()} == before
    assert "| PID | CMA-ES | 1 |" in doc.read_text()


@pytest.fixture
def fake_methods(monkeypatch):
    """compare.run_method replaced: a gradient result has 100 + seed + bump runs, a baseline
    the runs it is given; ``calls`` lists (method, target, seed, total_runs, its source's
    (target, seed, runs))."""
    state = {"calls": [], "bump": 0}

    def fake(config, target, method, seed, *, total_runs=None, source=None, mesh=None, log=print):
        given = None if source is None else (source["target"], source["seed"], source["runs"])
        state["calls"].append((method, target, seed, total_runs, given))
        runs = 100 + seed + state["bump"] if method == "gradient" else total_runs
        return {"target": target, "method": method, "seed": seed, "runs": runs}

    monkeypatch.setattr(compare, "run_method", fake)
    return state


def test_a_stale_result_is_redone_with_its_seed_s_baselines(fake_methods, tmp_path):
    """A result is reused only if made with the same settings (bar the seed list and the
    targets) by the same code; a redone gradient result redoes its seed's baselines when its
    run count changed; the page reads only the current results."""
    calls, out = fake_methods["calls"], str(tmp_path)
    config = tiny(targets=["pid"])
    compare.run_compare(config, out, (0, 1), log=quiet)
    assert calls == [
        ("gradient", "pid", 0, None, None),
        ("random", "pid", 0, 100, None),
        ("cma", "pid", 0, 100, None),
        ("gradient", "pid", 1, None, None),
        ("random", "pid", 1, 101, None),
        ("cma", "pid", 1, 101, None),
    ]
    calls.clear()
    # pid's seed-1 results are kept (only the targets and the first seed differ)
    got = compare.run_compare(tiny(targets=["pid", "adrc"], seed=1), out, (1,), log=quiet)
    assert calls == [
        ("gradient", "adrc", 1, None, None),
        ("random", "adrc", 1, 101, None),
        ("cma", "adrc", 1, 101, None),
    ]
    assert [len(got[t]["cma"]) for t in ("pid", "adrc")] == [1, 1]
    calls.clear()

    def edit(name, **change):
        path = tmp_path / name
        path.write_text(json.dumps({**json.loads(path.read_text()), **change}))

    other_code = {**provenance(), "sources": "0" * 16}
    edit("gradient_pid_seed0.json", provenance=other_code)
    assert [r["seed"] for r in compare.load_results(config, out, (0, 1))["pid"]["gradient"]] == [1]
    lines, fake_methods["bump"] = [], 5  # the redone pipeline uses other runs: its baselines too
    compare.run_compare(config, out, (0, 1), log=lines.append)
    assert calls == [
        ("gradient", "pid", 0, None, None),
        ("random", "pid", 0, 105, None),
        ("cma", "pid", 0, 105, None),
    ]
    assert any("made by other code" in s and s.endswith("redoing") for s in lines)
    assert "== pid seed 0: CMA-ES: given 100 runs, the gradient pipeline used 105; redoing" in lines
    calls.clear()
    edit("gradient_pid_seed1.json", provenance=other_code)
    fake_methods["bump"] = 0  # redone with the same runs: its baselines stand
    compare.run_compare(config, out, (0, 1), log=quiet)
    assert calls == [("gradient", "pid", 1, None, None)]
    calls.clear()
    edit("cma_pid_seed1.json", study_sources="0" * 16)  # other baseline code: only it
    lines = []
    compare.run_compare(config, out, (0, 1), log=lines.append)
    assert calls == [("cma", "pid", 1, 101, None)]
    assert "== pid seed 1: CMA-ES: made by other baseline code; redoing" in lines
    calls.clear()
    compare.run_compare(tiny(targets=["pid"], judge={"pool": 3}), out, (1,), log=quiet)
    assert [c[0] for c in calls] == ["gradient", "random", "cma"]  # other settings: all


def test_a_boundary_layer_target_continues_its_exact_sign_result_of_the_same_seed(
    fake_methods, tmp_path
):
    calls, out = fake_methods["calls"], str(tmp_path)
    config = tiny(targets=["sm-adrc-bl", "sm-adrc"])
    res = compare.run_compare(config, out, (0, 1), log=quiet)
    assert [c[:3] for c in calls[:3]] == [(m, "sm-adrc", 0) for m in compare.METHODS]
    bl = [c for c in calls if c[1] == "sm-adrc-bl" and c[0] == "gradient"]
    assert bl == [
        ("gradient", "sm-adrc-bl", 0, None, ("sm-adrc", 0, 100)),
        ("gradient", "sm-adrc-bl", 1, None, ("sm-adrc", 1, 101)),
    ]
    assert list(res) == ["sm-adrc", "sm-adrc-bl"]
    calls.clear()
    (tmp_path / "gradient_sm-adrc-bl_seed1.json").unlink()
    compare.run_compare(tiny(targets=["sm-adrc-bl"]), out, (1,), log=quiet)
    assert calls == [("gradient", "sm-adrc-bl", 1, None, ("sm-adrc", 1, 101))]  # from its file


def scored(*scores, runs=10, undeployable=()):
    """Results tuned under the default requirements, deployable but the seeds listed."""
    settings = {"requirements": config_from_dict({}).to_dict()["requirements"]}
    return [
        {
            "judge": {"score": s, "passed": s < 100},
            "requirements": None if i in undeployable else {"deployable": s < 100},
            "settings": settings,
            "gains": {"kp": 1.0},
            "free": ["kp"],
            "runs": runs,
            "wall_s": 1.0,
            "seed": i,
        }
        for i, s in enumerate(scores)
    ]


def test_the_verdicts_and_the_table_follow_the_medians_and_the_spread():
    results = {
        "pid": {
            "gradient": scored(1.0, 1.05, 1.08),
            "random": scored(2.0, 0.9, 3.0),
            "cma": scored(0.5),
        },
        "adrc": {"gradient": scored(1.0, 2.0, 1.5), "random": scored(1.4), "cma": scored(1.6)},
        "pid-dob": {"gradient": scored(0.5, 0.5), "random": scored(0.4, 0.6), "cma": []},
    }
    pid, adrc, tie = compare.verdict_table(results).splitlines()[2:]
    assert tie == "| PID+DOB | yes (0.5 vs 0.5) | - | yes (0.0%) |"  # at most: a tie passes
    assert pid.split("|")[2:5] == [" yes (1.05 vs 2) ", " **no** (1.05 vs 0.5) ", " yes (8.0%) "]
    assert adrc.split("|")[2:5] == [
        " **no** (1.5 vs 1.4) ",
        " yes (1.5 vs 1.6) ",
        " **no** (100.0%) ",
    ]
    results["pid"]["random"] = scored(2.0, 100.9, 3.0)  # a failed seed counts with its penalty
    table = compare.comparison_table(results)
    assert "| PID | random search | 3 | 3 [2, 100.9] | - (a seed failed) | 2/3 | 10 | 1 |" in table
    assert "| PID | gradient pipeline | 3 | 1.05 [1, 1.08] | 8% | 3/3 | 10 | 1 |" in table
    assert " yes (1.05 vs 3) " in compare.verdict_table(results)
    # a pick that passed the judge but is not deployable counts as failed
    results["pid"]["cma"] = scored(0.5, 0.7, 0.9, undeployable=(0,))
    table = compare.comparison_table(results)
    assert "| PID | CMA-ES | 3 | 0.9 [0.7, 100.5] | - (a seed failed) | 2/3 | 10 | 1 |" in table
    assert " **no** (1.05 vs 0.9) " in compare.verdict_table(results)  # the median with it
    results["pid"]["gradient"] = scored(1.0, 1.05, undeployable=(1,))
    rows = compare.gains_table(results).splitlines()
    assert (
        rows[2].startswith("| PID | 0 | 1 | ") and "| PID | 1 | 1.05 (not deployable) |" in rows[3]
    )


def test_the_seeds_run_from_the_first_seed_and_the_page_shows_only_those(
    monkeypatch, tmp_path, tiny_toml
):
    seen = {}

    def fake_run(config, out, seeds, **kw):
        seen["seeds"] = seeds
        return compare.load_results(config, out, seeds)

    monkeypatch.setattr(compare, "run_compare", fake_run)
    monkeypatch.setattr(compare, "write_compare_docs", lambda r, md, cmd, cfg: [md])
    config = tiny(targets=["pid"])
    for seed in (3, 4, 9):
        r = {"target": "pid", "method": "gradient", "seed": seed, "runs": 5}
        r |= {"settings": config.to_dict(), "provenance": provenance()}
        (tmp_path / f"gradient_pid_seed{seed}.json").write_text(json.dumps(r))
    argv = ["--config", tiny_toml, "--out", tmp_path, "--doc", tmp_path / "t.md"]
    assert run_main([*argv, "--seed", 3, "--seeds", 2])[0] == 0 and seen["seeds"] == (3, 4)
    got = compare.load_results(config, str(tmp_path), (3, 4))
    assert [r["seed"] for r in got["pid"]["gradient"]] == [3, 4] and got["pid"]["cma"] == []
    five = tmp_path / "five.toml"
    five.write_text(tiny_toml.read_text().replace("[benchmark]", "seed = 5\n[benchmark]"))
    argv[1] = five
    assert run_main(argv)[0] == 0 and seen["seeds"] == (5, 6, 7)  # the config's seed; 3 seeds


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--seeds", "0"], "--seeds must be an integer >= 1; got '0'"),
        (["--seed", "-1"], "--seed must be an integer >= 0"),
        (["--target", "nope"], "argument --target: invalid choice: 'nope'"),
        (["--config", "no/such.toml"], "--config: no such file 'no/such.toml'"),
        (["--devices", "0"], "--devices must be an integer >= 1"),
    ],
)
def test_bad_options_are_one_line_errors(capsys, argv, message):
    assert compare.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("compare.py: error: ") and err.count("\n") == 1 and message in err
