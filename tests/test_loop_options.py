"""The loop gain and delay at u (docs/benchmark.md#deployability-requirements): what the inner
loop receives, their neutral values, batches of mixed settings and the command-line options."""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import metrics_close

import flexarm_jax as fj
from flexarm_jax import cli
from flexarm_jax.cli_common import wrap_plant
from flexarm_jax.plant import Measurement
from flexarm_jax.realism import (
    RealisticPlant,
    realistic_plant,
    stack_plants,
)

SHORT = fj.make_scenario("tracking", duration=3.0)


# ------------------------------------------------------------ loop gain and delay at u
@pytest.mark.parametrize("gain, delay", [(2.0, 0), (0.5, 3), (1.7, 1)])
def test_the_inner_loop_receives_k_times_u_from_d_periods_earlier(gain, delay):
    """Same measurements and commands u_k: the actuator with loop gain K and delay D applies
    exactly what the nominal inner loop applies when fed K u_{k-D} (0 for k < D)."""
    config = fj.SimConfig(vmax=10.0)
    rng = np.random.default_rng(7)
    n = 30
    thm, tht, u = (rng.normal(0, s, n) for s in (1.0, 0.01, 0.5))
    received = [gain * u[k - delay] if k >= delay else 0.0 for k in range(n)]
    plant = realistic_plant(loop_gain=gain, loop_delay=delay)
    inner, inner_nominal, state = plant.init_inner(), plant.base.init_inner(), plant.init()
    got, want = [], []
    for k in range(n):
        st = state._replace(plant=state.plant._replace(thm=jnp.float64(thm[k]), tht=tht[k]))
        meas = plant.measure(st)
        hold, v, v_raw, inner = plant.actuate(config, inner, meas, jnp.float64(u[k]), 1e-3)
        state = state._replace(sample=hold.sample, thm_prev=hold.thm_prev)
        m = Measurement(meas.thm, meas.wm, meas.coupling_torque, meas.tip_angle)
        v_ref, _, v_raw_ref, inner_nominal = plant.base.actuate(
            config, inner_nominal, m, jnp.float64(received[k]), 1e-3
        )
        got.append((float(hold.base), float(v), float(v_raw)))
        want.append((float(v_ref), float(v_ref), float(v_raw_ref)))
    got, want = np.array(got), np.array(want)
    assert np.abs(want[:, 2]).max() > 10.0  # the limit was active
    np.testing.assert_array_equal(got, want)
    if delay:  # the received input is not u itself
        assert not np.array_equal(got, _actuated(realistic_plant(loop_gain=gain), thm, tht, u))


def _actuated(plant, thm, tht, u):
    config = fj.SimConfig(vmax=10.0)
    inner, state, out = plant.init_inner(), plant.init(), []
    for k in range(len(u)):
        st = state._replace(plant=state.plant._replace(thm=jnp.float64(thm[k]), tht=tht[k]))
        hold, v, v_raw, inner = plant.actuate(config, inner, plant.measure(st), u[k], 1e-3)
        state = state._replace(sample=hold.sample, thm_prev=hold.thm_prev)
        out.append((float(hold.base), float(v), float(v_raw)))
    return np.array(out)


@pytest.mark.parametrize("gain", [0.5, 2.0])
def test_a_loop_gain_on_pid_equals_pid_with_its_gains_scaled(gain):
    """PID is linear in its gains: with the errors equal, PID(K kp, K ki, K kd) commands K u.
    So a loop gain K on the plant gives the run of the nominal plant under the scaled gains:
    the same errors and voltages, while the controller's own u (the trace) is 1/K of it."""
    config = fj.SimConfig(substeps=2, friction="smooth", vmax=0.3)
    g = fj.PIDGains()
    scaled = fj.PIDGains(kp=gain * g.kp, ki=gain * g.ki, kd=gain * g.kd)
    plant = realistic_plant(loop_gain=gain)
    a = fj.simulate("pid", g, SHORT, plant=plant, config=config, trace=True)
    b = fj.simulate("pid", scaled, SHORT, config=config, trace=True)
    for name in ("iae", "max_abs_error", "max_abs_voltage", "rms_voltage", "time_saturated"):
        x, y = float(getattr(a.metrics, name)), float(getattr(b.metrics, name))
        assert x == pytest.approx(y, rel=1e-9, abs=1e-15), name
    assert float(b.metrics.time_saturated) > 0.01  # the limit was active
    assert float(a.metrics.tv_u) == pytest.approx(float(b.metrics.tv_u) / gain, rel=1e-9)
    np.testing.assert_allclose(np.asarray(a.trace.error), np.asarray(b.trace.error), 1e-9, 1e-13)
    np.testing.assert_allclose(gain * np.asarray(a.trace.u), np.asarray(b.trace.u), 1e-9, 1e-13)


def test_a_loop_delay_in_the_closed_loop():
    """At rest both runs are equal until the first non-zero command u (sample k0); the inner
    loop of the delayed run receives it D periods later: its first voltage is the undelayed
    run's first voltage, at k0 + D, and its controller's u equals the undelayed one at least
    until the tip first moves (after period k0 + D)."""
    delay = 4
    plain = fj.simulate("adrc", None, SHORT, trace=True).trace
    late = fj.simulate("adrc", None, SHORT, plant=realistic_plant(loop_delay=delay), trace=True)
    u0, v0 = np.asarray(plain.u), np.asarray(plain.voltage)
    u, v = np.asarray(late.trace.u), np.asarray(late.trace.voltage)
    k0 = int(np.flatnonzero(u0)[0])
    assert 900 < k0 < 1100 and int(np.flatnonzero(v0)[0]) == k0  # the move starts at 1 s
    np.testing.assert_array_equal(v[: k0 + delay], 0.0)
    assert v[k0 + delay] == v0[k0]
    np.testing.assert_array_equal(u[: k0 + delay + 1], u0[: k0 + delay + 1])
    assert np.max(np.abs(u - u0)) > 1e-3 * np.max(np.abs(u0))  # then the runs differ


def test_mixed_loop_gains_and_delays_in_one_batch_equal_single_runs():
    settings = [(1.0, 0), (0.5, 0), (2.0, 3), (1.0, 1), (1.5, 2)]
    plants = [realistic_plant(loop_gain=k, loop_delay=d, max_loop_delay=3) for k, d in settings]
    batch = fj.simulate_batch(
        "adrc", None, SHORT, [1.0], plant=stack_plants(plants), plants_batched=True
    ).metrics
    iae = np.asarray(batch.iae)
    assert len(set(iae.tolist())) == len(settings)  # every setting changes the run
    for i, plant in enumerate(plants):
        one = fj.simulate("adrc", None, SHORT, plant=plant).metrics
        assert metrics_close(jax.tree.map(lambda x, i=i: x[i], batch), one)
    nominal = fj.simulate("adrc", None, SHORT).metrics
    assert float(iae[0]) == pytest.approx(float(nominal.iae), rel=1e-12)


def test_loop_options_wrap_the_plant_and_reach_every_command(capsys):
    assert wrap_plant(fj.PAPER_PLANT, argparse.Namespace(loop_gain=1.0)) is fj.PAPER_PLANT
    wrapped = wrap_plant(fj.PAPER_PLANT, argparse.Namespace(loop_gain=2.0, loop_delay=3))
    assert isinstance(wrapped, RealisticPlant)
    assert float(wrapped.loop_gain) == 2.0 and int(wrapped.loop_delay) == 3
    assert wrapped.max_loop_delay == 3
    options = ["--controller", "pid", "--duration", "1.5", "--loop-gain", "0.7"]
    options += ["--loop-delay", "2"]
    ref = fj.simulate(
        "pid",
        None,
        fj.make_scenario("tracking", 1.5),
        plant=realistic_plant(loop_gain=0.7, loop_delay=2),
    ).metrics
    for argv in (
        ["simulate", "--x64", *options],
        ["grad", "--x64", *options],
        ["sweep", "--x64", *options, "--mass-ratios", "1", "--no-progress", "--devices", "1"],
    ):
        assert cli.main(argv) == 0
        out = json.loads(capsys.readouterr().out)
        iae = (out[0] if isinstance(out, list) else out)["iae"]
        assert iae == pytest.approx(float(ref.iae), rel=1e-9), argv[0]
    assert cli.main(["simulate", "--loop-gain", "-1"]) == 2
    err = capsys.readouterr().err
    assert "--loop-gain" in err and "> 0" in err
    assert cli.main(["simulate", "--loop-delay", "200"]) == 2
    assert "--loop-delay" in capsys.readouterr().err
