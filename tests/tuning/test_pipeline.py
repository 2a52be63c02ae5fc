"""The pipeline (`tuning.pipeline`): stages driven by one loop, run accounting, random
streams, the continuation of a boundary-layer target and PID+DOB's start from PID."""

import json

import numpy as np
import pytest
from conftest import PER_SET, quiet, tiny

from flexarm_jax.tuning import PIPELINE, Run, TuneState, finish, run_stages, stream, tune
from flexarm_jax.tuning.pipeline import (
    CONTINUATION,
    STARTS_FROM,
    STREAMS,
    continuation,
    continues_from,
)


def test_streams_are_independent_and_drawn_from_the_one_seed():
    draws = {(n, c): stream(0, n, c).random(4).tolist() for n in STREAMS for c in (None, 0, 1)}
    assert len({tuple(v) for v in draws.values()}) == len(draws)  # all different
    assert stream(0, "polish", 3).random(4).tolist() == stream(0, "polish", 3).random(4).tolist()
    assert stream(1, "polish", 3).random(4).tolist() != draws.get(("polish", 3), [])
    spawned = np.random.SeedSequence(7).spawn(len(STREAMS))[STREAMS.index("search")].spawn(3)[2]
    assert (
        stream(7, "search", 2).random(3).tolist()
        == np.random.default_rng(spawned).random(3).tolist()
    )
    with pytest.raises(ValueError):
        stream(0, "nonsense")


def test_the_run_accounting_adds_up_stage_by_stage(continued):
    """Every run is counted once, in the stage that ran it; each stage's count follows from
    the settings (racing lets the judge's runs vary between the coarse and full counts)."""
    config, exact, _ = continued
    runs = exact["budget"]["runs"]
    assert exact["runs"] == exact["budget"]["total_runs"] == sum(runs.values())
    n = 3  # benchmark runs
    assert runs["screen"] == 40 * 1 + 20 * 2  # the varying-mass run of all; the rest: the best half
    assert runs["margin"] == 6 * 2 * n + 6 * 2 * n  # kept x coarse runs + kept x judge's runs
    coarse = 2 * n  # benchmark + one jittered copy
    assert runs["polish-gradient"] == 2 * 2 * 2 * coarse  # steps x starts x copies x runs
    assert 2 * 2 * 4 * coarse <= runs["polish-line-search"] <= 2 * 2 * 4 * PER_SET
    assert config.search.runs <= runs["global-search"] <= config.search.runs + 2 * 4 * PER_SET
    assert runs["refine-gradient"] == 1 * 2 * 2 * coarse  # one step of the search's 2 starts
    assert runs["judge"] == 2 * (n * 2 + 3)  # pool x (runs x substep counts + grid)
    assert exact["curve"][-2]["label"] == "refine (1 steps)"
    assert exact["curve"][-1]["label"] == "final pick"
    assert set(exact["gains"]) == {"wc", "wo", "bhat", "eta", "lam", "lam2", "kappa0"}
    assert exact["judge"]["score"] == min(j["score"] for j in exact["pool"])
    assert len(exact["polish_history"]) == 2 and "requirements" in exact


def test_the_boundary_layer_target_continues_the_exact_sign_pipeline(continued):
    """sm-adrc-bl's runs are sm-adrc's (stage by stage) plus the lift (the exact pipeline's 2
    best judged gain sets x 2 eps, margin-scored in full), the refine and its own final pick."""
    config, exact, bl = continued
    assert continues_from("sm-adrc-bl") == "sm-adrc"
    assert continues_from("sm-adrc") is None
    assert bl["continued_from"] == "sm-adrc" and exact["continued_from"] is None
    runs = bl["budget"]["runs"]
    for stage, n in exact["budget"]["runs"].items():
        assert runs[f"sm-adrc {stage}"] == n
    assert runs["lift"] == 2 * 2 * PER_SET
    own = {k: v for k, v in runs.items() if not k.startswith("sm-adrc ")}
    assert set(own) == {"lift", "refine-gradient", "refine-line-search", "judge"}
    assert bl["runs"] == exact["runs"] + sum(own.values()) == bl["budget"]["total_runs"]
    assert bl["wall_s"] > exact["wall_s"]
    pool = sorted(exact["pool"], key=lambda j: j["score"])[:2]
    lifted = {(tuple(j["theta"]), e) for j in pool for e in (1e-3, 1e-2)}
    for j in bl["pool"]:
        theta, eps = tuple(j["theta"][:-1]), j["gains"]["eps"]
        near = min(
            max(np.max(np.abs(np.subtract(theta, t))), abs(np.log(eps / e))) for t, e in lifted
        )
        assert near < 0.1  # the refine's steps are small (radius 0.02, then at most 1.5x)
    assert set(bl["gains"]) == set(config.gains["sm-adrc-bl"].names)
    assert bl["curve"][0]["label"].startswith("sm-adrc: ")


def test_pid_dob_starts_from_the_pid_pipeline_with_a_slow_dob():
    """pid-dob continues pid: pid's 2 best judged gain sets x 4 DOB bandwidths wq, scored in
    full (here without a search and a refine, so the pick is one of them as lifted)."""
    config = tiny(targets=["pid", "pid-dob"], search={"runs": 0}, refine={"steps": 0})
    assert continuation(config, "pid-dob") == ("pid", "wq", (0.1, 0.2, 0.4, 0.8), STARTS_FROM)
    assert continues_from("pid-dob-df") is None and continuation(config, "pid") is None
    pid = tune(config, "pid", seed=0, log=quiet)
    dob = tune(config, "pid-dob", seed=0, log=quiet, source=pid)
    assert dob["continued_from"] == "pid"
    runs = dob["budget"]["runs"]
    assert runs["lift"] == 2 * 4 * PER_SET
    assert {k: v for k, v in runs.items() if k.startswith("pid ")} == {
        f"pid {k}": v for k, v in pid["budget"]["runs"].items()
    }
    pool = sorted(pid["pool"], key=lambda j: j["score"])[:2]
    lifted = [{**j["gains"], "wq": wq} for j in pool for wq in (0.1, 0.2, 0.4, 0.8)]
    for j in dob["pool"]:
        assert any(all(np.isclose(j["gains"][k], g[k]) for k in g) for g in lifted), j["gains"]


def test_a_stopped_run_resumes_from_its_state_to_the_same_result(continued):
    """The loop saves the state after every stage call; a run continued from any saved state
    (through JSON) ends where the uninterrupted one ends."""
    config, exact, _ = continued
    saved = []
    run = Run(config, "sm-adrc", 0, log=quiet, save=lambda s: saved.append(json.dumps(s.to_json())))
    whole = finish(run, run_stages(run, PIPELINE, TuneState()))
    assert whole["gains"] == exact["gains"] and whole["runs"] == exact["runs"]
    names = [json.loads(s)["done"] for s in saved]
    assert names[0] == ["screen"] and names[-1][-1] == "refine"
    for k in (1, 3):  # after the margin stage; within the polish
        state = TuneState.from_json(json.loads(saved[k]))
        again = tune(config, "sm-adrc", seed=0, log=quiet, state=state)
        assert (
            again["gains"] == exact["gains"] and again["budget"]["runs"] == exact["budget"]["runs"]
        )
        assert again["polish_history"] == exact["polish_history"]


def test_a_boundary_layer_target_alone_runs_its_exact_pipeline_nested_and_resumes(continued):
    """Without the exact-sign result, sm-adrc-bl runs that pipeline inside its own state (a
    stop within it resumes) and ends with the result of the continuation given it."""
    config, _, bl = continued
    saved = []
    run = Run(
        config, "sm-adrc-bl", 0, log=quiet, save=lambda s: saved.append(json.dumps(s.to_json()))
    )
    whole = finish(run, run_stages(run, CONTINUATION, TuneState()))
    assert whole["gains"] == bl["gains"] and whole["budget"]["runs"] == bl["budget"]["runs"]
    states = [json.loads(s) for s in saved]
    nested = next(s for s in states if s["nested"] and "polish" in s["nested"]["done"])
    resumed = tune(config, "sm-adrc-bl", seed=0, log=quiet, state=TuneState.from_json(nested))
    assert resumed["gains"] == bl["gains"] and resumed["budget"]["runs"] == bl["budget"]["runs"]


def test_another_seed_gives_other_candidates_and_the_same_seed_the_same_ones():
    stages = {"polish": {"steps": 0}, "search": {"runs": 0}, "refine": {"steps": 0}}
    config = tiny(targets=["pid"], **stages)
    a, b, c = (tune(config, "pid", seed=s, log=quiet) for s in (0, 0, 1))
    assert a["pool"] == b["pool"] and a["pool"] != c["pool"]
    assert a["budget"]["runs"].keys() == {"screen", "margin", "judge"}
    # tuned without requirements, the pick is checked against the default ones for the report
    # (`[requirements] report`), off the budget: the same pick, runs and random streams
    assert a["requirements"] is None
    checked = tiny(targets=["pid"], requirements={"report": True}, **stages)
    reported = tune(checked, "pid", seed=0, log=quiet)
    assert reported["gains"] == a["gains"]
    assert reported["budget"]["runs"] == a["budget"]["runs"]
    record = reported["requirements"]
    assert len(record["cases"]) == 6 and record["gain_errors"][0]["size"] == 0.01
    assert record["deployable"] == (
        reported["judge"]["passed"]
        and all(c["holds"] for c in record["cases"])
        and not any(g["diverged"] for g in record["gain_errors"])
    )
