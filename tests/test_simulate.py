"""Closed-loop simulation: agreement with the independent NumPy implementation, substep
convergence, vmap vs loop, divergence handling, scenarios and time stamps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import compilations
from reference_numpy import simulate_reference

import flexarm_jax as fj
from flexarm_jax.errors import ValidationError
from flexarm_jax.scenarios import (
    FunctionReference,
    PulseDisturbance,
    QuinticReference,
    SampledReference,
    SampledSignal,
    Scenario,
)
from flexarm_jax.simulate import sample_time

NAMES = ("pid", "pid-dob", "adrc", "sm-adrc")


def _jax_run(name, scenario="tracking", mass_ratio=1.0, controller=None, **config):
    ctrl = controller or fj.make_controller(name)
    return fj.simulate(ctrl, None, scenario, mass_ratio, config=fj.SimConfig(**config), trace=True)


@pytest.mark.parametrize("name", ["pid", "pid-dob", "adrc"])
@pytest.mark.parametrize("scenario", ["tracking", "sine", "varying-mass"])
def test_traces_match_numpy_reference(name, scenario):
    """Linear controllers: tip-angle traces agree with the NumPy loop to 1e-8 rad."""
    mass_ratio = 1.0 if scenario != "varying-mass" else 0.5
    res = _jax_run(name, scenario, mass_ratio)
    ref = simulate_reference(name, {}, scenario, mass_ratio)
    if ref["diverged"]:  # both must agree on the divergence sample and on the good samples
        assert bool(res.metrics.diverged)
        assert float(res.metrics.t_diverged) == pytest.approx(ref["t_diverged"])
    n = len(ref["theta_t"])
    np.testing.assert_allclose(np.asarray(res.trace.theta_t)[:n], ref["theta_t"], atol=1e-8, rtol=0)
    np.testing.assert_allclose(
        np.asarray(res.trace.voltage)[:n], ref["voltage"], atol=1e-5, rtol=1e-6
    )
    assert float(res.metrics.iae) == pytest.approx(ref["iae"], rel=1e-7)
    assert float(res.metrics.iae_6_7) == pytest.approx(ref["iae_6_7"], rel=1e-6, abs=1e-12)


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"substeps": 4},
        {"vmax": 10.0},
        {"friction": "smooth"},
        {"friction": "off"},
    ],
)
def test_options_match_numpy_reference(options):
    res = _jax_run("pid-dob", "tracking", 2.0, **options)
    ref = simulate_reference("pid-dob", {}, "tracking", 2.0, **options)
    np.testing.assert_allclose(np.asarray(res.trace.theta_t), ref["theta_t"], atol=1e-8, rtol=0)


@pytest.mark.parametrize("unroll", [1, 3, 7])
def test_substep_unroll_keeps_the_numpy_reference(unroll):
    """The substep loop unrolled by 1, 3 (7 = 2 x 3 + 1: a remainder) or all 7 substeps
    (`SimConfig.substep_unroll`; the sweep engine runs 1) computes the same trajectory."""
    res = _jax_run("pid-dob", "varying-mass", 0.5, substeps=7, vmax=10.0, substep_unroll=unroll)
    ref = simulate_reference("pid-dob", {}, "varying-mass", 0.5, substeps=7, vmax=10.0)
    np.testing.assert_allclose(np.asarray(res.trace.theta_t), ref["theta_t"], atol=1e-8, rtol=0)


@pytest.mark.parametrize(
    "controller",
    [
        fj.SMADRC(),
        fj.SMADRC(sign="smooth", eps=0.05),
        fj.SMADRC(gain_law="eq31"),
        fj.SMADRC(gain_law="constant"),
        fj.SMADRC(surface="e1_plus_eta_e2", sign="smooth"),
    ],
)
def test_sm_adrc_matches_numpy_reference(controller):
    """SM-ADRC: IAE within 0.5 % (the exact sign makes traces sensitive to rounding)."""
    res = _jax_run("sm-adrc", "tracking", 1.0, controller=controller)
    ref = simulate_reference(
        "sm-adrc",
        {},
        "tracking",
        1.0,
        sign=controller.sign,
        eps=controller.eps,
        gain_law=controller.gain_law,
        surface=controller.surface,
    )
    assert not ref["diverged"] and not bool(res.metrics.diverged)
    assert float(res.metrics.iae) == pytest.approx(ref["iae"], rel=5e-3)
    assert float(res.metrics.max_abs_error) == pytest.approx(ref["max_abs_error"], rel=5e-3)


@pytest.mark.parametrize("name", NAMES)
def test_substep_convergence(name):
    """S = 1 and S = 20 plant substeps per 1 ms period: IAE within 0.5 %."""
    iae1 = float(_jax_run(name, substeps=1).metrics.iae)
    iae20 = float(_jax_run(name, substeps=20).metrics.iae)
    assert iae20 == pytest.approx(iae1, rel=5e-3)


SHORT = fj.make_scenario("tracking", duration=3.0)


def test_vmap_over_masses_equals_loop():
    ratios = np.array([0.3, 1.0, 4.0, 18.0])
    batch = fj.simulate_batch("adrc", None, SHORT, ratios).metrics
    for i, r in enumerate(ratios):
        single = fj.simulate("adrc", None, SHORT, r).metrics
        for name in fj.Metrics._fields:  # every metric, iae_bounded (the tuning loss) included
            np.testing.assert_allclose(
                getattr(batch, name)[i], getattr(single, name), rtol=1e-10, err_msg=name
            )


def test_vmap_over_gains_equals_loop():
    wc = np.array([3.0, 5.0, 8.0])
    gains = fj.SMADRCGains(wc=wc, wo=np.array([30.0, 40.0, 60.0]))
    gains = gains._replace(
        **{k: np.full(3, v) for k, v in fj.SMADRCGains()._asdict().items() if k not in ("wc", "wo")}
    )
    ratios = np.array([1.0, 2.0, 0.5])
    batch = fj.simulate_batch("sm-adrc", gains, SHORT, ratios, gains_batched=True).metrics
    for i in range(3):
        g = fj.SMADRCGains(*(float(x[i]) for x in gains))
        single = fj.simulate("sm-adrc", g, SHORT, ratios[i]).metrics
        for name in fj.Metrics._fields:
            np.testing.assert_allclose(
                getattr(batch, name)[i], getattr(single, name), rtol=1e-10, err_msg=name
            )


def test_batched_runs_equals_a_loop_of_simulate_with_and_without_a_mesh():
    """`batched_runs`, the one batched evaluation: run i assembled from (shared, row i); a
    constant the assembler closes over, a traced shared value and per-run rows."""
    from flexarm_jax.batch import batched_runs
    from flexarm_jax.sharding import resolve_mesh
    from flexarm_jax.simulate import resolve_model

    ctrl, base, _ = resolve_model("pid", None, SHORT)
    kp = np.array([0.6, 1.0, 1.4, 2.0])
    ratios = np.array([0.3, 1.0, 4.0, 18.0])
    cfg = fj.SimConfig(substeps=2, vmax=10.0)

    def assemble(shared, row):
        (scale,) = shared  # traced, shared by every run
        k, m = row
        return ctrl, base._replace(kp=k * scale), SHORT, m, fj.PAPER_PLANT

    rows = (jnp.asarray(kp), jnp.asarray(ratios))
    for mesh in (None, resolve_mesh("auto")):
        out = batched_runs(assemble, cfg, mesh)((jnp.asarray(0.5),), rows)
        for i in range(4):
            single = fj.simulate(
                "pid", base._replace(kp=0.5 * kp[i]), SHORT, ratios[i], config=cfg
            ).metrics
            for name in fj.Metrics._fields:  # the plant compiled in folds: equal to rounding
                np.testing.assert_allclose(
                    getattr(out, name)[i], getattr(single, name), rtol=1e-8, err_msg=name
                )
    traced = batched_runs(assemble, cfg, None, trace=True)((jnp.asarray(0.5),), rows)
    assert traced.trace.theta_t.shape == (4, SHORT.n_steps(cfg.ts))
    # a metrics selection returns those fields, equal to the full program's, the rest None
    full = batched_runs(assemble, cfg, None)((jnp.asarray(0.5),), rows)
    some = batched_runs(assemble, cfg, None, metrics=("iae", "diverged"))((jnp.asarray(0.5),), rows)
    assert some.max_abs_voltage is None and some.iae_bounded is None
    np.testing.assert_allclose(some.iae, full.iae, rtol=1e-12)
    np.testing.assert_array_equal(some.diverged, full.diverged)
    with pytest.raises(ValueError, match="metrics must be a non-empty subset of iae"):
        batched_runs(assemble, cfg, None, metrics=("iae", "overshoot"))


def test_adrc_diverges_at_light_payload_with_finite_metrics():
    res = _jax_run("adrc", "tracking", 0.1)
    m = res.metrics
    assert bool(m.diverged)
    assert 0.0 < float(m.t_diverged) < 15.0
    for name in m._fields:
        assert np.isfinite(np.asarray(getattr(m, name))).all(), name
    valid = np.asarray(res.trace.valid)
    k = int(np.argmin(valid))
    assert not valid[k:].any() and valid[:k].all()
    assert float(res.trace.t[k]) == pytest.approx(float(m.t_diverged))
    assert np.isfinite(np.asarray(res.trace.theta_t)).all()
    # iae_bounded counts the bound B for every sample from the divergence on
    assert float(m.iae_bounded) >= (15.0 - float(m.t_diverged)) * 10.0 - 1e-6


def test_divergent_run_does_not_spoil_a_batch():
    batch = fj.simulate_batch("adrc", None, "tracking", np.array([0.1, 1.0])).metrics
    assert bool(batch.diverged[0]) and not bool(batch.diverged[1])
    assert np.isfinite(np.asarray(batch.iae)).all()
    assert float(batch.iae[1]) == pytest.approx(float(fj.simulate("adrc").metrics.iae), rel=1e-12)
    assert float(batch.t_diverged[1]) == -1.0


def test_grad_through_divergent_run_is_finite():
    def loss(g):
        return fj.simulate("adrc", g, SHORT, 0.1).metrics.iae_bounded

    g = jax.grad(loss)(fj.ADRCGains())
    assert all(np.isfinite(float(x)) for x in g)


def test_sample_times_from_integers():
    k = jnp.arange(16000, dtype=jnp.int32)
    t = np.asarray(sample_time(k, 1e-3))
    assert t[6000] == 6.0 and t[15000] == 15.0
    np.testing.assert_allclose(t, np.arange(16000) * 1e-3, rtol=0, atol=1e-12)
    tt = np.asarray(sample_time(jnp.int32(7), 1e-3, 4, 3))
    assert tt == pytest.approx(7.75e-3, abs=1e-15)


def test_quintic_reference_derivatives():
    ref = QuinticReference()
    by_autodiff = FunctionReference(lambda t: ref(t)[0])
    for t in (0.5, 1.3, 2.0, 2.7, 8.9, 9.99, 12.0):
        np.testing.assert_allclose(ref(jnp.asarray(t)), by_autodiff(jnp.asarray(t)), atol=1e-9)
    assert float(ref(jnp.asarray(5.0))[0]) == 0.5 and float(ref(jnp.asarray(11.0))[0]) == 0.0


def test_varying_mass_profile_is_log_linear():
    prof = fj.make_scenario("varying-mass").mass_profile
    assert float(prof(jnp.asarray(2.25))) == pytest.approx(np.sqrt(0.1))
    assert float(prof(jnp.asarray(7.0))) == pytest.approx(18.0)
    assert float(prof(jnp.asarray(20.0))) == pytest.approx(0.1)


def test_user_supplied_sampled_signals_match_builtin():
    t = np.linspace(0.0, 15.0, 30001)
    q = QuinticReference()
    r = np.asarray(q(jnp.asarray(t))[0])
    pulse = np.asarray(PulseDisturbance()(jnp.asarray(t)))
    sampled = Scenario(
        reference=SampledReference.from_samples(t, r),
        disturbance=SampledSignal.from_samples(t, pulse),
        name="sampled",
    )
    a = float(fj.simulate("pid", None, sampled).metrics.iae)
    b = float(fj.simulate("pid", None, "tracking").metrics.iae)
    assert a == pytest.approx(b, rel=1e-2)
    with pytest.raises(ValueError, match="strictly increasing"):
        SampledSignal.from_samples([0.0, 0.0, 1.0], [1.0, 2.0, 3.0])


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="mass_ratio must be finite and > 0"):
        fj.simulate("pid", mass_ratio=0.0)
    with pytest.raises(ValueError, match="mass_ratios must be finite and > 0"):
        fj.simulate_batch("pid", mass_ratios=[1.0, float("nan")])
    with pytest.raises(ValueError, match="scenario must be one of tracking, sine, varying-mass"):
        fj.simulate("pid", scenario="ramp")
    with pytest.raises(ValueError, match="substeps must be an integer >= 1"):
        fj.SimConfig(substeps=0)
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match="substep_unroll must be an integer >= 1"):
            fj.SimConfig(substep_unroll=bad)
    with pytest.raises(ValueError, match="friction must be one of exact, smooth, off"):
        fj.SimConfig(friction="viscous")
    with pytest.raises(ValueError, match="vmax must be finite and > 0"):
        fj.SimConfig(vmax=-1.0)
    with pytest.raises(ValueError, match="duration must be a finite time"):
        fj.make_scenario("tracking", duration=0.0)


@pytest.mark.parametrize(
    "name, scenario, config",
    [
        ("sm-adrc", "tracking", fj.SimConfig()),
        ("adrc", "varying-mass", fj.SimConfig(substeps=5, vmax=10.0)),
        ("pid-dob", "sine", fj.SimConfig(friction="smooth")),
    ],
)
def test_constant_model_gives_the_metrics_of_the_traced_model(name, scenario, config):
    masses = np.geomspace(0.2, 18.0, 8)
    sc = fj.make_scenario(scenario, 1.5)
    ref = fj.simulate_batch(name, None, sc, masses, config=config).metrics
    got = fj.simulate_batch(name, None, sc, masses, config=config, constant_model=True).metrics
    # a new but equal scenario reuses the compiled program
    compiled = compilations()
    again = fj.simulate_batch(
        name, None, fj.make_scenario(scenario, 1.5), masses, config=config, constant_model=True
    ).metrics
    assert compilations() == compiled
    for field in fj.Metrics._fields:
        a, b, c = (np.asarray(getattr(m, field)) for m in (got, ref, again))
        np.testing.assert_array_equal(a, c, err_msg=field)
        if a.dtype == bool:
            np.testing.assert_array_equal(a, b, err_msg=field)
        else:  # float64; constant folding changes the last bits only
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12, err_msg=field)
    # another plant is another constant: new program, other results
    other = fj.simulate_batch(
        name,
        None,
        sc,
        masses,
        config=config,
        constant_model=True,
        plant=fj.PlantParams(gear_ratio=60.0),
    ).metrics
    assert compilations() > compiled
    assert not np.allclose(np.asarray(other.iae), np.asarray(ref.iae), rtol=1e-6)


def test_constant_model_with_batched_gains_and_under_a_trace():
    masses = np.array([0.5, 1.0, 2.0])
    gains = {"wc": np.array([4.0, 5.0, 6.0])}
    sc = fj.make_scenario("tracking", 2.0)
    ref = fj.simulate_batch("adrc", gains, sc, masses, gains_batched=True).metrics
    got = fj.simulate_batch(
        "adrc", gains, sc, masses, gains_batched=True, constant_model=True
    ).metrics
    assert np.all(np.asarray(ref.iae) > 1e-4) and np.ptp(np.asarray(ref.iae)) > 1e-6
    np.testing.assert_allclose(np.asarray(got.iae), np.asarray(ref.iae), rtol=1e-9)

    def loss(gear_ratio):  # a traced plant cannot be a constant: the flag is ignored
        plant = fj.PlantParams(gear_ratio=gear_ratio)
        res = fj.simulate_batch("adrc", None, sc, masses, plant=plant, constant_model=True)
        return jnp.mean(res.metrics.iae)

    g = jax.grad(loss)(50.0)
    assert np.isfinite(g) and g != 0.0


def test_forward_only_gives_the_same_metrics_bitwise_also_after_a_divergence():
    """forward_only (O8) and the divergence test on the outputs alone (O15: its default
    there) give the metrics of the frozen, state-checked loop, bit for bit, diverged runs
    (with and without a voltage limit) included."""
    import dataclasses

    masses = np.array([0.05, 0.08, 0.3, 1.0, 4.0])  # ADRC diverges at the smallest masses
    sc = fj.make_scenario("tracking", 3.0)
    for config in (fj.SimConfig(), fj.SimConfig(substeps=3, vmax=10.0)):
        ref = fj.simulate_batch("adrc", None, sc, masses, config=config).metrics
        assert np.asarray(ref.diverged)[:2].all() and not np.asarray(ref.diverged)[2:].any()
        for check in ("auto", "outputs", "state"):
            fast = dataclasses.replace(config, forward_only=True, divergence_check=check)
            got = fj.simulate_batch("adrc", None, sc, masses, config=fast).metrics
            for field in fj.Metrics._fields:
                np.testing.assert_array_equal(
                    np.asarray(getattr(got, field)),
                    np.asarray(getattr(ref, field)),
                    err_msg=f"{field}, divergence_check={check}",
                )
    # traces always freeze the state after the divergence
    traced = fj.simulate("adrc", None, sc, 0.05, config=fast, trace=True).trace
    valid = np.asarray(traced.valid)
    assert not valid.all() and np.all(np.diff(np.asarray(traced.theta_t)[~valid]) == 0)


def test_divergence_check_is_validated():
    with pytest.raises(ValidationError, match="divergence_check must be one of auto, outputs"):
        fj.SimConfig(divergence_check="none")


def test_window_scans_give_the_metrics_of_one_scan():
    """O14: the periods as three scans split at the 6-7 s window (`batched_runs`' default when
    iae_6_7 is read) give every metric of one scan: window cut, whole or empty, diverged runs
    (ADRC at mass ratio 0.05) included, with and without a forward-only loop."""
    import dataclasses

    from flexarm_jax.simulate import run_closed_loop

    run = jax.jit(run_closed_loop, static_argnums=(5, 6, 7))
    ctrl = fj.make_controller("adrc")
    gains = ctrl.default_gains()
    for duration, window in ((3.0, 0.0), (6.5, 0.5), (8.0, 1.0)):
        sc = fj.make_scenario("tracking", duration)
        for config in (fj.SimConfig(), dataclasses.replace(fj.SimConfig(), forward_only=True)):
            for mass in (0.05, 1.0):
                args = (ctrl, gains, sc, mass, fj.PAPER_PLANT, config, False)
                one, three = run(*args, False).metrics, run(*args, True).metrics
                for field in fj.Metrics._fields:
                    np.testing.assert_allclose(
                        np.asarray(getattr(three, field)),
                        np.asarray(getattr(one, field)),
                        rtol=1e-12,
                        atol=0,
                        err_msg=f"{field}, {duration} s, mass {mass}",
                    )
                if mass == 1.0:  # stable: the window's IAE is there iff the window is
                    assert bool(window) == (float(three.iae_6_7) > 0.0)
                    assert float(three.iae_6_7) <= window * float(three.max_abs_error) + 1e-15


def test_all_finite_agrees_with_a_check_per_leaf():
    """O14's one-sum finiteness check against np.isfinite leaf by leaf: infinities and NaNs in
    any leaf, shape or dtype; huge finite values (whose plain sum would overflow) stay finite."""
    from flexarm_jax.simulate import all_finite

    rng = np.random.default_rng(0)
    specials = (np.inf, -np.inf, np.nan, 1e308, -1e308, 0.0)
    checked = jax.jit(all_finite)
    for _ in range(200):
        tree = {
            "a": rng.normal(size=3),
            "b": (rng.normal(), rng.normal(size=(2, 2))),
            "n": np.int32(rng.integers(-5, 5)),
            "f": np.asarray(rng.normal(), np.float32),
        }
        leaves, treedef = jax.tree.flatten(tree)
        leaves = [np.asarray(x) for x in leaves]
        for _ in range(rng.integers(0, 3)):  # 0-2 special values in random places
            i = rng.integers(len(leaves))
            if np.issubdtype(leaves[i].dtype, np.floating):
                x = np.array(leaves[i], dtype=float, copy=True)
                x.flat[rng.integers(x.size)] = rng.choice(specials)
                with np.errstate(over="ignore"):  # 1e308 as float32 is inf
                    leaves[i] = x.astype(leaves[i].dtype)
        tree = jax.tree.unflatten(treedef, leaves)
        expected = all(np.all(np.isfinite(np.asarray(x, float))) for x in leaves)
        assert bool(all_finite(tree)) == expected == bool(checked(tree)), tree
    huge = {"x": np.array([1e308, 1e308]), "y": np.float32(3e38), "z": (np.float32(3e38),)}
    assert bool(all_finite(huge)) and bool(checked(huge))
    assert not bool(checked({"x": np.array([1.0, np.inf]), "y": np.float32(-np.inf)}))
