"""Batch evaluation (`tuning.evaluate`): the tuner's runs against `simulate`, batch sizes,
compilations, realism runs and the score of a diverged run."""

import numpy as np
import pytest
from conftest import CASES, SHORT
from helpers import compilations

import flexarm_jax as fj
from flexarm_jax.params import PlantParams, SimConfig
from flexarm_jax.tuning import Budget, Case, GainSpace, Model, benchmark_cases, evaluate
from flexarm_jax.tuning.evaluate import (
    MIN_RUNS,
    bucket,
    distinct_best,
    jittered_cases,
    realism_cases,
    worst_score,
)


def test_evaluate_equals_simulate_with_plant_scales_and_boundary_layer_law():
    """The tuner's batch path against the public `simulate` (an independent code path)."""
    space = GainSpace.default("sm-adrc-bl")
    theta = space.encode({"wc": 4.0, "eps": 0.05})
    cases = (Case("tracking", 0.7, stiffness=1.1, inertia=0.9, friction=1.05), Case("varying-mass"))
    budget = Budget()
    m = evaluate(space, theta[None], cases, Model(substeps=3), duration=SHORT, budget=budget)
    assert budget.total == 2 and budget.runs == {"eval": 2}
    base = PlantParams()
    plant = PlantParams(
        link_stiffness=1.1 * base.link_stiffness,
        motor_inertia=0.9 * base.motor_inertia,
        coulomb_friction=1.05 * base.coulomb_friction,
    )
    gains = {k: v for k, v in space.gains_dict(theta).items() if k != "eps"}
    ctrl = fj.SMADRC(sign="smooth", eps=0.05)
    cfg = SimConfig(substeps=3, vmax=10.0)
    ref = [
        fj.simulate(ctrl, gains, fj.Scenario(duration=SHORT), 0.7, plant=plant, config=cfg),
        fj.simulate(ctrl, gains, fj.make_scenario("varying-mass", SHORT), 1.0, config=cfg),
    ]
    np.testing.assert_allclose(m.iae[0], [float(r.metrics.iae) for r in ref], rtol=1e-10)


def test_signal_recurrences_equal_exact_evaluation_at_every_substep():
    """The tuner's runs sample the mass profile and disturbance by recurrences ("recurrence",
    the default): equal to evaluating them at every substep time."""
    for name in ("sine", "varying-mass"):
        out = [
            fj.simulate(
                "pid",
                None,
                fj.make_scenario(name, 4.0),
                1.0,
                config=SimConfig(substeps=20, vmax=10.0, signals=mode),
            ).metrics.iae
            for mode in ("recurrence", "exact")
        ]
        np.testing.assert_allclose(float(out[0]), float(out[1]), rtol=1e-12)


def test_batch_buckets_pad_little_and_take_few_sizes():
    """`bucket`: at least n, at most 25 % padding above 256 runs (powers of two below), four
    lengths per octave; chunked runs match one batch, and batches of one bucket share one
    program (new gains compile nothing)."""
    sizes = [bucket(n) for n in range(1, 20000)]
    assert all(s >= n for n, s in zip(range(1, 20000), sizes, strict=True))
    assert all(s == 8 or s == 1 << (s - 1).bit_length() for s in sizes[:256])
    assert max(s / n for n, s in zip(range(257, 20000), sizes[256:], strict=True)) <= 1.25
    assert sorted(set(s for s in sizes if 1024 < s <= 2048)) == [1280, 1536, 1792, 2048]
    assert sizes == sorted(sizes) and bucket(1152) == 1280 and bucket(288) == 320

    space = GainSpace.default("pid-dob")
    model = Model(substeps=1)
    cases = (Case("tracking", 0.7), Case("tracking", 2.0), Case("varying-mass"))
    rng = np.random.default_rng(1)
    thetas = space.encode()[None] + 0.1 * rng.standard_normal((7, 4))
    whole = evaluate(space, thetas, cases, model, duration=0.0731)  # 21 runs: a batch of 32
    parts = evaluate(space, thetas, cases, model, duration=0.0731, chunk=8)  # 3 x 7 runs
    np.testing.assert_allclose(parts.iae, whole.iae, rtol=1e-12)
    before = compilations()
    for n_sets in (8, 9, 10):  # 24, 27 and 30 runs: the bucket of 32 again
        evaluate(
            space,
            thetas[:1] + 0.01 * rng.standard_normal((n_sets, 4)),
            cases,
            model,
            duration=0.0731,
        )
    assert compilations() == before


@pytest.mark.parametrize("x64", [True, False])
def test_small_batches_share_one_program_and_padding_changes_no_value(x64):
    """Batches of up to `MIN_RUNS` runs (the race's and the judge's) compile once;
    a run's values do not depend on how many runs pad its batch (to the bit)."""
    space = GainSpace.default("adrc")
    model = Model(substeps=2, x64=x64)
    cases = (Case("tracking", 0.7), Case("tracking", 2.0), Case("varying-mass"))
    thetas = space.encode()[None] + 0.1 * np.random.default_rng(2).standard_normal((20, 3))
    first = [evaluate(space, thetas[:1], cases, model, duration=0.0731).iae[0]]
    before = compilations()
    for n_sets in (4, 20):  # 12 and 60 runs: the batch of MIN_RUNS again
        first.append(evaluate(space, thetas[:n_sets], cases, model, duration=0.0731).iae[0])
    assert 3 * 20 <= MIN_RUNS and compilations() == before
    assert len({f.tobytes() for f in first}) == 1


def test_diverged_gain_sets_rank_after_every_passing_one_with_finite_scores():
    space = GainSpace.default("pid")
    tuned = space.encode({"kp": 30.07, "ki": 18.34, "kd": 0.2169})
    m = evaluate(
        space,
        np.stack([space.encode(), tuned]),
        (Case("tracking", 18.0),),
        Model(substeps=1),
        duration=15.0,
    )
    s = worst_score(m)
    assert m.diverged[0, 0] and not m.diverged[1, 0]  # the paper PID diverges at 18 m0, 10 V
    assert np.all(np.isfinite(s)) and s[0] > s[1]


def test_jittered_copies_are_drawn_once_from_their_stream():
    """Every gain set meets the same copies (common random numbers); each factor lies in
    [1 - spread, 1 + spread]; realism is kept."""
    copies = jittered_cases(CASES, 2, 0.1, np.random.default_rng(3))
    assert copies == jittered_cases(CASES, 2, 0.1, np.random.default_rng(3))
    assert copies != jittered_cases(CASES, 2, 0.1, np.random.default_rng(4))
    assert len(copies) == 6 and len(set(copies)) == 6
    for i, c in enumerate(copies):
        base = CASES[i % 3]
        factors = (c.mass_ratio / base.mass_ratio, c.stiffness, c.inertia, c.friction)
        assert all(0.9 <= f <= 1.1 for f in factors) and c.scenario == base.scenario


def test_realism_runs_join_the_benchmark_with_common_noise():
    """``[benchmark] realism``: every benchmark run again under each effect level (noisy ones
    per seed, run r on noise stream r); a neutral realism case equals the nominal run, and a
    delayed one does not."""
    cases = benchmark_cases((0.5, 4.0), True)
    rig = realism_cases(cases, ["rig"], 1)
    assert [dict(c.realism)["stream"] for c in rig] == [0, 1, 2]
    assert all("realistic rig" in c.label for c in rig)
    extra = realism_cases(benchmark_cases(), ["gauge_noise", "delay_samples"], 2)
    assert len(extra) == 6 * (3 * 2 + 3)  # noise levels x seeds + delay levels (no noise)
    space = GainSpace.default("pid")
    model = Model(substeps=2, x64=True)
    neutral = tuple(c._replace(realism=(("seed", 3), ("stream", 1))) for c in CASES)
    delayed = tuple(c._replace(realism=(("delay_samples", 5),)) for c in CASES)
    m = [
        evaluate(space, space.encode()[None], cs, model, duration=SHORT)
        for cs in (CASES, neutral, delayed)
    ]
    # (to rounding: the nominal path folds the paper plant in as constants)
    np.testing.assert_allclose(m[1].iae, m[0].iae, rtol=1e-12)
    assert np.all(np.abs(m[2].iae - m[0].iae) > 1e-6)


def test_distinct_best_skips_near_copies_of_better_rows():
    thetas = np.array([[0.0, 0.0], [0.05, 0.0], [1.0, 0.0], [0.0, 0.3]])
    scores = np.array([1.0, 0.5, 2.0, np.nan])
    assert distinct_best(thetas, scores, 3, spacing=0.1).tolist() == [1, 2, 3]
    assert distinct_best(thetas, scores, 2, spacing=0.01).tolist() == [1, 0]
    with pytest.raises(IndexError):
        distinct_best(thetas, scores, 1)[1]
