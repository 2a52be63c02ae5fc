"""Realism options (docs/benchmark.md#realism-options): encoder quantisation, gauge noise, delay,
plant mismatch, batches for the tuner and the derivative filter."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import metrics_close, metrics_equal

import flexarm_jax as fj
from flexarm_jax import cli
from flexarm_jax.errors import ValidationError
from flexarm_jax.plant import Measurement, PlantState
from flexarm_jax.realism import (
    EFFECTS,
    RIG,
    RealisticPlant,
    realism_plants,
    realism_variants,
    realistic_plant,
    split_runs,
    stack_plants,
)

SHORT = fj.make_scenario("tracking", duration=3.0)
CONTROLLERS = ("pid", "pid-dob", "adrc", "sm-adrc")


def _state(thm=0.3, tht=0.005):
    f = jnp.float64
    return realistic_plant().init()._replace(plant=PlantState(f(thm), f(0.2), f(tht), f(0.0)))


# ------------------------------------------------------------------------------- sensors
@pytest.mark.parametrize("counts", [1024, 4096, 16384])
def test_quantiser_returns_multiples_of_one_count(counts):
    plant = realistic_plant(encoder_counts=counts)
    delta = 2 * math.pi / counts
    x = jnp.asarray(np.random.default_rng(0).uniform(-200, 200, 1000))
    q = np.asarray(plant.quantise(x))
    steps = q / delta
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)
    assert np.all(np.abs(q - np.asarray(x)) <= delta / 2 * (1 + 1e-12))
    assert len(np.unique(np.round(steps))) > 900  # not a constant
    meas = plant.measure(_state(thm=0.3))
    assert float(meas.thm) / delta == pytest.approx(round(0.3 / delta), abs=1e-9)
    # the tip angle is reconstructed from the quantised motor angle
    n, c = plant.base.gear_ratio, plant.base.link_stiffness
    assert float(meas.tip_angle) == pytest.approx(
        float(meas.thm) / n - float(meas.coupling_torque) / c, abs=1e-15
    )


def test_encoder_speed_is_the_backward_difference_of_quantised_angles():
    """The inner loop of the realistic plant gets exactly the voltage the nominal inner loop
    computes from the quantised angle and the speed (q_k - q_{k-1}) / Ts (0 at k = 0)."""
    plant = realistic_plant(encoder_counts=1024)
    base, config, ts = plant.base, fj.SimConfig(), 1e-3
    state, inner, inner_b = plant.init(), plant.init_inner(), base.init_inner()
    seen = []
    for k, th in enumerate([0.0, 0.0101, 0.0305, 0.031, 0.09]):
        state = state._replace(plant=state.plant._replace(thm=jnp.float64(th)))
        meas = plant.measure(state)
        hold, v, _, inner = plant.actuate(config, inner, meas, jnp.float64(0.01), ts)
        state = state._replace(sample=hold.sample, thm_prev=hold.thm_prev)
        seen.append(float(meas.thm))
        wm = 0.0 if k == 0 else (seen[k] - seen[k - 1]) / ts
        m = Measurement(meas.thm, jnp.float64(wm), meas.coupling_torque, meas.tip_angle)
        v_ref, _, _, inner_b = base.actuate(config, inner_b, m, jnp.float64(0.01), ts)
        assert float(v) == float(v_ref)
    assert len(set(np.diff(seen))) > 2  # the speeds differ from sample to sample


def _noise(plant, n=20000):
    state = _state()
    samples = jnp.arange(n, dtype=jnp.int32)
    ideal = realistic_plant().measure(state).coupling_torque
    coup = jax.vmap(lambda k: plant.measure(state._replace(sample=k)).coupling_torque)(samples)
    return np.asarray(coup - ideal)


@pytest.mark.parametrize("sigma", [1e-4, 1e-2])
def test_gauge_noise_has_the_requested_standard_deviation(sigma):
    noise = _noise(realistic_plant(gauge_noise=sigma, seed=3))
    assert np.std(noise) == pytest.approx(sigma, rel=0.03)  # 20000 samples: 0.5 % s.e.
    assert abs(np.mean(noise)) < 4 * sigma / math.sqrt(noise.size)
    # white: no correlation between neighbouring samples
    assert abs(np.corrcoef(noise[:-1], noise[1:])[0, 1]) < 0.03


def test_noise_is_equal_for_equal_seeds_and_differs_for_different_ones():
    a = _noise(realistic_plant(gauge_noise=1e-3, seed=7), 500)
    b = _noise(realistic_plant(gauge_noise=1e-3, seed=7), 500)
    c = _noise(realistic_plant(gauge_noise=1e-3, seed=8), 500)
    d = _noise(realistic_plant(gauge_noise=1e-3, seed=7, stream=1), 500)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c) and not np.allclose(a, d)
    # in the closed loop: equal seeds, equal runs; other seeds, other runs
    runs = [
        fj.simulate("adrc", None, SHORT, plant=realistic_plant(gauge_noise=1e-3, seed=s)).metrics
        for s in (1, 1, 2)
    ]
    assert metrics_equal(runs[0], runs[1])
    assert float(runs[0].iae) != float(runs[2].iae)


def test_split_runs_gives_each_run_its_own_stream_and_equal_noise_across_gains():
    plants = split_runs(realistic_plant(gauge_noise=1e-3, seed=5), 3)
    assert np.asarray(plants.stream).tolist() == [0, 1, 2]
    gains = fj.ADRCGains()
    res = fj.simulate_batch(
        "adrc", gains, SHORT, [1.0], plant=plants, plants_batched=True
    ).metrics.iae
    assert len(set(np.asarray(res).tolist())) == 3  # three different noise streams
    one = fj.simulate(
        "adrc", gains, SHORT, plant=realistic_plant(gauge_noise=1e-3, seed=5, stream=2)
    ).metrics.iae
    assert float(res[2]) == pytest.approx(float(one), rel=1e-12)


# --------------------------------------------------------------------------------- delay
@pytest.mark.parametrize("delay", [1, 2, 5])
def test_delay_shifts_the_applied_voltage_by_exactly_d_samples(delay):
    """Same measurements and commands: the delayed actuator applies, at sample k, exactly what
    the undelayed one applies at k - D (hold, voltage and voltage before the limit), 0 before."""
    config = fj.SimConfig(vmax=10.0)
    rng = np.random.default_rng(delay)
    n = 40
    thm, coup, u = (jnp.asarray(rng.normal(0, s, n)) for s in (1.0, 0.01, 0.05))
    u = u * 20.0  # some samples hit the 10 V limit

    def run(plant):
        inner, state = plant.init_inner(), plant.init()
        out = []
        for k in range(n):
            st = state._replace(plant=state.plant._replace(thm=thm[k], tht=coup[k]))
            meas = plant.measure(st)
            hold, v, v_raw, inner = plant.actuate(config, inner, meas, u[k], 1e-3)
            state = state._replace(sample=hold.sample, thm_prev=hold.thm_prev)
            out.append((float(hold.base), float(v), float(v_raw)))
        return np.array(out)

    ref = run(realistic_plant())
    got = run(realistic_plant(delay_samples=delay))
    assert np.abs(ref[:, 2]).max() > 10.0  # the limit was active
    np.testing.assert_array_equal(got[:delay], 0.0)
    np.testing.assert_array_equal(got[delay:], ref[: n - delay])
    # a larger buffer than needed changes nothing
    np.testing.assert_array_equal(run(realistic_plant(delay_samples=delay, max_delay=7)), got)


def test_delay_in_the_closed_loop():
    """At rest both runs are equal until the first non-zero voltage (sample k0); the delayed
    run applies that very voltage D samples later and nothing before."""
    plain = fj.simulate("pid", None, SHORT, trace=True)
    late = fj.simulate("pid", None, SHORT, plant=realistic_plant(delay_samples=3), trace=True)
    v, v0 = np.asarray(late.trace.voltage), np.asarray(plain.trace.voltage)
    k0 = int(np.flatnonzero(v0)[0])
    assert 900 < k0 < 1100  # the move starts at 1 s
    np.testing.assert_array_equal(v[: k0 + 3], 0.0)
    assert v[k0 + 3] == v0[k0]
    assert not metrics_equal(plain.metrics, late.metrics)


# ------------------------------------------------------------------------------ mismatch
def _free_vibration_frequency(scale):
    """Ideal inner loop held at u = 0 (zero PID gains); the impact pulse (6.0-6.1 s) starts a
    free vibration of the link whose angular frequency is estimated from the zero crossings."""
    gains = fj.PIDGains(kp=0.0, ki=0.0, kd=0.0)
    config = fj.SimConfig(inner_loop="ideal", friction="off")
    plant = realistic_plant(stiffness_scale=scale)
    tr = fj.simulate("pid", gains, "tracking", plant=plant, config=config, trace=True).trace
    t, y = np.asarray(tr.t), np.asarray(tr.theta_t)
    sel = t > 6.2
    t, y = t[sel], y[sel]
    i = np.flatnonzero(np.sign(y[:-1]) * np.sign(y[1:]) < 0)
    tz = t[i] - y[i] * (t[i + 1] - t[i]) / (y[i + 1] - y[i])
    assert len(tz) > 15
    return math.pi * (len(tz) - 1) / (tz[-1] - tz[0])


def test_stiffness_scale_changes_the_free_vibration_frequency_by_its_square_root():
    w1 = _free_vibration_frequency(1.0)
    assert w1 == pytest.approx(fj.nominal_omega0(), rel=1e-3)
    for scale in (0.9, 1.1):
        assert _free_vibration_frequency(scale) / w1 == pytest.approx(math.sqrt(scale), rel=2e-4)


def test_mismatch_changes_the_true_plant_only():
    plant = realistic_plant(stiffness_scale=1.1, inertia_scale=0.8, friction_scale=2.0)
    true, nom = plant.true_plant(), plant.base
    assert float(true.link_stiffness) == pytest.approx(1.1 * nom.link_stiffness)
    assert float(true.motor_inertia) == pytest.approx(0.8 * nom.motor_inertia)
    assert float(true.coulomb_friction) == pytest.approx(2.0 * nom.coulomb_friction)
    # the gauge sees the true stiffness; the tip angle is reconstructed with the nominal one
    meas = plant.measure(_state(thm=0.5, tht=0.004))
    defl = 0.5 / nom.gear_ratio - 0.004
    assert float(meas.coupling_torque) == pytest.approx(1.1 * nom.link_stiffness * defl)
    assert float(meas.tip_angle) == pytest.approx(0.5 / nom.gear_ratio - 1.1 * defl)
    for name in ("inertia_scale", "friction_scale", "stiffness_scale"):
        res = fj.simulate("adrc", None, SHORT, plant=realistic_plant(**{name: 1.2})).metrics
        assert float(res.iae) != float(fj.simulate("adrc", None, SHORT).metrics.iae), name


# ------------------------------------------------------------------------------- neutral
# two controllers here, the other two in tests/test_modal.py's neutral check on the modal link
@pytest.mark.parametrize("name", ["pid-dob", "sm-adrc"])
def test_neutral_options_reproduce_the_nominal_metrics_exactly(name):
    config = fj.SimConfig(substeps=3, vmax=10.0)
    scenario = fj.make_scenario("varying-mass", duration=4.0)
    ref = fj.simulate(name, None, scenario, 0.3, config=config).metrics
    loop_neutral = realistic_plant(loop_gain=1.0, loop_delay=0, max_loop_delay=4)  # buffer on
    for plant in (realistic_plant(), realistic_plant(max_delay=5, seed=9), loop_neutral):
        assert metrics_equal(
            fj.simulate(name, None, scenario, 0.3, plant=plant, config=config).metrics, ref
        )
    ratios = [0.1, 1.0, 18.0]
    batch = fj.simulate_batch(name, None, scenario, ratios, config=config).metrics
    shared = realistic_plant(max_delay=2)
    got = fj.simulate_batch(name, None, scenario, ratios, plant=shared, config=config).metrics
    assert metrics_close(got, batch)
    # per-run plants: compare with per-run nominal plants (a batched plant leaf by itself moves
    # XLA's vector code by an ulp against a shared one, which the chaotic m = 0.1 run amplifies)
    nominal = jax.tree.map(lambda *x: np.stack(x), *[fj.PAPER_PLANT] * 3)
    stacked = stack_plants([realistic_plant(max_delay=2)] * 3)
    kw = {"plants_batched": True, "config": config}
    ref = fj.simulate_batch(name, None, scenario, ratios, plant=nominal, **kw).metrics
    got = fj.simulate_batch(name, None, scenario, ratios, plant=stacked, **kw).metrics
    assert metrics_close(got, ref)


def test_cli_neutral_options_give_the_nominal_json(capsys):
    base = ["simulate", "--controller", "adrc", "--duration", "2", "--x64"]
    neutral = [
        "--encoder-counts",
        "0",
        "--gauge-noise",
        "0",
        "--delay-samples",
        "0",
        "--stiffness-scale",
        "1",
        "--inertia-scale",
        "1",
        "--friction-scale",
        "1",
        "--loop-gain",
        "1",
        "--loop-delay",
        "0",
        "--seed",
        "4",
    ]
    outs = []
    for extra in (
        [],
        neutral,
        ["--delay-samples", "2"],
        ["--loop-gain", "2"],
        ["--loop-delay", "2"],
    ):
        assert cli.main(base + extra) == 0
        outs.append(json.loads(capsys.readouterr().out))
    assert outs[0] == outs[1]
    for out in outs[2:]:
        assert set(out) == set(outs[0]) and out["iae"] != outs[0]["iae"]


def test_cli_options_on_sweep_and_grad(capsys):
    common = ["--controller", "pid", "--duration", "1.5", "--gauge-noise", "1e-3", "--seed", "2"]
    assert cli.main(["grad", *common]) == 0
    g = json.loads(capsys.readouterr().out)
    assert cli.main(["simulate", *common]) == 0
    s = json.loads(capsys.readouterr().out)
    assert g["iae"] == pytest.approx(s["iae"], rel=1e-12)
    assert (
        cli.main(["sweep", *common, "--mass-ratios", "1", "--no-progress", "--devices", "1"]) == 0
    )
    rows = json.loads(capsys.readouterr().out)
    assert rows[0]["iae"] == pytest.approx(s["iae"], rel=1e-9)


# ------------------------------------------------------------------------------ gradient
def test_gradient_through_a_noisy_run_matches_finite_differences_at_fixed_noise():
    controller = fj.ADRC()
    config = fj.SimConfig(friction="smooth")
    plant = realistic_plant(gauge_noise=1e-3, stiffness_scale=0.97, delay_samples=1, seed=11)

    @jax.jit
    def f(gains):
        return fj.simulate(controller, gains, SHORT, plant=plant, config=config).metrics.iae

    gains = controller.default_gains()
    grad = jax.grad(f)(gains)
    nominal_grad = jax.grad(lambda g: fj.simulate(controller, g, SHORT, config=config).metrics.iae)(
        gains
    )
    for name in gains._fields:
        g0 = getattr(gains, name)
        h = 1e-6 * abs(g0)
        fd = (
            float(f(gains._replace(**{name: g0 + h}))) - float(f(gains._replace(**{name: g0 - h})))
        ) / (2 * h)
        ad = float(getattr(grad, name))
        assert abs(ad) > 0
        assert abs(ad - fd) <= 1e-4 * abs(fd), (name, ad, fd)
        assert ad != float(getattr(nominal_grad, name))  # the noise is really in the run


def test_gradient_with_respect_to_a_traced_realism_parameter():
    config = fj.SimConfig(friction="smooth")

    def f(scale):
        plant = realistic_plant(gauge_noise=1e-3, seed=1)
        plant = dataclasses.replace(plant, stiffness_scale=scale)
        return fj.simulate("adrc", None, SHORT, plant=plant, config=config).metrics.iae

    s0, h = 0.95, 1e-6
    ad = float(jax.grad(f)(jnp.float64(s0)))
    fd = (float(f(s0 + h)) - float(f(s0 - h))) / (2 * h)
    assert ad == pytest.approx(fd, rel=1e-4)


# ---------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "options,words",
    [
        ({"encoder_counts": -1}, ("encoder_counts", "--encoder-counts", ">= 0")),
        ({"encoder_counts": 10.5}, ("encoder_counts", "integer")),
        ({"gauge_noise": -1e-3}, ("gauge_noise", ">= 0")),
        ({"gauge_noise": float("nan")}, ("gauge_noise", "finite")),
        ({"delay_samples": 101}, ("delay_samples", "0 .. 100")),
        ({"delay_samples": -1}, ("delay_samples", "0 .. 100")),
        ({"stiffness_scale": 0.0}, ("stiffness_scale", "> 0")),
        ({"inertia_scale": -2.0}, ("inertia_scale", "> 0")),
        ({"friction_scale": float("inf")}, ("friction_scale", "finite")),
        ({"seed": -3}, ("seed", "2**32")),
        ({"loop_gain": 0.0}, ("loop_gain", "--loop-gain", "> 0")),
        ({"loop_gain": -2.0}, ("loop_gain", "> 0")),
        ({"loop_gain": float("nan")}, ("loop_gain", "finite")),
        ({"loop_gain": float("inf")}, ("loop_gain", "finite")),
        ({"loop_delay": -1}, ("loop_delay", "--loop-delay", "0 .. 100")),
        ({"loop_delay": 101}, ("loop_delay", "0 .. 100")),
        ({"loop_delay": 2.5}, ("loop_delay", "integer")),
        ({"loop_delay": 3, "max_loop_delay": 2}, ("loop_delay", "max_loop_delay = 2")),
        ({"max_loop_delay": 101}, ("max_loop_delay", "0 .. 100")),
    ],
)
def test_bad_options_name_the_field_and_its_range(options, words):
    with pytest.raises(ValidationError) as info:
        realistic_plant(**options)
    for w in words:
        assert w in str(info.value)


def test_bad_cli_options_exit_2_with_one_line(capsys):
    for argv in (
        ["simulate", "--delay-samples", "-1"],
        ["simulate", "--encoder-counts", "12.5"],
        ["grad", "--gauge-noise", "-1"],
        ["sweep", "--stiffness-scale", "0"],
        ["simulate", "--plant", "flexible-link", "--seed", "x"],
        ["simulate", "--loop-gain", "0"],
        ["grad", "--loop-gain", "nan"],
        ["sweep", "--loop-delay", "1.5"],
        ["simulate", "--loop-delay", "101"],
    ):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("flexarm: error:") and "\n" not in err


def test_delay_above_the_buffer_is_rejected():
    plant = dataclasses.replace(realistic_plant(delay_samples=2), max_delay=1)
    with pytest.raises(ValidationError, match="max_delay"):
        fj.simulate("pid", None, SHORT, plant=plant)
    plant = dataclasses.replace(realistic_plant(loop_delay=2), max_loop_delay=1)
    with pytest.raises(ValidationError, match="loop_delay must be <= max_loop_delay = 1"):
        fj.simulate("pid", None, SHORT, plant=plant)


# --------------------------------------------------------------------- for the tuner
def test_realism_plants_lists_every_variant_seed_and_run():
    plants, index = realism_plants(("gauge_noise", "delay_samples", "rig"), seeds=(0, 1), runs=6)
    variants = realism_variants(("gauge_noise", "delay_samples", "rig"))
    assert [v.effect for v in variants] == ["nominal"] + ["gauge_noise"] * 3 + [
        "delay_samples"
    ] * 3 + ["rig"]
    n = len(variants) * 2 * 6
    assert len(index) == n
    assert all(np.shape(x)[0] == n for x in jax.tree.leaves(plants))
    assert isinstance(plants, RealisticPlant) and plants.max_delay == 5
    v, s, r = index[-1]
    assert (v.effect, s, r) == ("rig", 1, 5)
    assert float(plants.gauge_noise[-1]) == RIG["gauge_noise"]
    assert int(plants.stream[-1]) == 5 and int(plants.seed[-1]) == 1
    assert int(plants.delay_samples[-1]) == RIG["delay_samples"]
    assert set(RIG) == {"encoder_counts", "gauge_noise", "delay_samples"}
    assert all(e.levels for e in EFFECTS.values())
    with pytest.raises(ValidationError, match="effect must be one of"):
        realism_variants(("latency",))


# ------------------------------------------------------------ remedy: derivative filter
def test_pid_derivative_filter_is_a_first_order_low_pass_of_the_difference():
    """A ramp error e = k Ts: raw difference 1 from k = 1 on; the filtered one 1 - p^k with
    p = 1 / (1 + Ts wd) (backward Euler of wd / (s + wd))."""
    wd, ts = 80.0, 1e-3
    gains = fj.PIDGains(kp=0.0, ki=0.0, kd=1.0)
    for cls in (fj.PID, fj.PIDDOB):
        ctrl = cls(derivative_filter=wd)
        g = gains if cls is fj.PID else fj.PIDDOBGains(kp=0.0, ki=0.0, kd=1.0)
        state = ctrl.init(g)
        p = 1.0 / (1.0 + ts * wd)
        for k in range(30):
            r = (k * ts, 0.0, 0.0)
            u, state, _ = ctrl.step(g, state, jnp.float64(0.0), r, ts)
            pid = state if cls is fj.PID else state.pid
            assert float(pid.d_filt) == pytest.approx(
                1.0 - p**k if k else 0.0, rel=1e-12, abs=1e-15
            )
        if cls is fj.PID:
            assert float(u) == pytest.approx(1.0 - p**29, rel=1e-12)
    raw = fj.PID()
    state = raw.init(gains)
    for k in range(3):
        u, state, _ = raw.step(gains, state, jnp.float64(0.0), (k * ts, 0.0, 0.0), ts)
    assert float(u) == pytest.approx(1.0, rel=1e-12)  # wd = 0: the raw difference


def test_derivative_filter_cuts_the_encoder_chatter_at_equal_iae():
    plant = realistic_plant(encoder_counts=4096)
    raw = fj.simulate(fj.PID(), None, "tracking", plant=plant).metrics
    filt = fj.simulate(fj.PID(derivative_filter=50.0), None, "tracking", plant=plant).metrics
    assert float(filt.rms_voltage) < 0.1 * float(raw.rms_voltage)
    assert float(filt.tv_u) < 0.1 * float(raw.tv_u)
    assert float(filt.iae) == pytest.approx(float(raw.iae), rel=0.01)


def test_derivative_filter_is_differentiable_and_validated(capsys):
    config = fj.SimConfig(friction="smooth")

    def f(wd):
        ctrl = fj.PID(derivative_filter=wd)
        plant = realistic_plant(gauge_noise=1e-4, seed=2)
        return fj.simulate(ctrl, None, SHORT, plant=plant, config=config).metrics.iae

    ad = float(jax.grad(f)(jnp.float64(100.0)))
    h = 1e-4
    fd = (float(f(100.0 + h)) - float(f(100.0 - h))) / (2 * h)
    assert ad != 0 and ad == pytest.approx(fd, rel=1e-4)
    with pytest.raises(ValidationError, match="derivative_filter"):
        fj.simulate(fj.PIDDOB(derivative_filter=-1.0), None, SHORT)
    assert cli.main(["simulate", "--controller", "pid", "--derivative-filter", "-5"]) == 2
    assert "derivative_filter" in capsys.readouterr().err


def test_sweep_with_controller_lists_takes_the_derivative_filter(capsys):
    argv = [
        "sweep",
        "--controllers",
        "pid,adrc",
        "--duration",
        "1.5",
        "--encoder-counts",
        "4096",
        "--mass-ratios",
        "1",
        "--no-progress",
        "--devices",
        "1",
    ]
    out = []
    for extra in ([], ["--derivative-filter", "50"]):
        assert cli.main(argv + extra) == 0
        out.append(json.loads(capsys.readouterr().out))
    by = [{r["controller"]: r for r in rows} for rows in out]
    assert by[1]["pid"]["tv_u"] < 0.5 * by[0]["pid"]["tv_u"]
    assert by[1]["adrc"]["iae"] == by[0]["adrc"]["iae"]  # ADRC has no such option
