"""Plant: free vibration frequency, Coulomb friction stick/slip, sensors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import flexarm_jax as fj
from flexarm_jax.plant import PlantState, coulomb_step, measure, plant_substep
from flexarm_jax.scenarios import ConstantSignal, FunctionReference, Scenario

# A motor held at zero (ideal inner loop, u = 0) and a constant tip load d0: the tip then swings
# about -d0 with amplitude d0, a free vibration at omega0 = sqrt(c / (m L^2)).
HELD = fj.SimConfig(inner_loop="ideal", friction="off")
ZERO_PID = fj.PIDGains(kp=0.0, ki=0.0, kd=0.0)


@pytest.mark.parametrize("mass_ratio", [0.1, 1.0, 18.0])
def test_free_vibration_period(mass_ratio):
    d0 = 0.01
    scenario = Scenario(
        reference=FunctionReference(lambda t: 0.0 * t),
        disturbance=ConstantSignal(d0),
        duration=10.0,
        name="free",
    )
    tr = fj.simulate(fj.PID(), ZERO_PID, scenario, mass_ratio, config=HELD, trace=True).trace
    x = np.asarray(tr.theta_t) + d0
    t = np.asarray(tr.t)
    up = np.nonzero((x[:-1] < 0) & (x[1:] >= 0))[0]
    crossings = t[up] - x[up] * (t[up + 1] - t[up]) / (x[up + 1] - x[up])
    period = np.mean(np.diff(crossings))
    omega0 = np.sqrt(fj.PAPER_PLANT.omega0_squared(mass_ratio))
    assert len(crossings) >= 3
    assert period == pytest.approx(2 * np.pi / omega0, rel=1e-3)
    assert np.max(np.abs(x)) == pytest.approx(d0, rel=0.02)  # undamped: amplitude kept


def _run_motor(voltage, steps, wm0=0.0, deflection=0.0, friction="exact"):
    """Motor speeds over `steps` periods with the link deflection thm/n - tht held constant."""
    plant, config = fj.PAPER_PLANT, fj.SimConfig(friction=friction)
    z = jnp.zeros(())

    def body(s, _):
        s = plant_substep(plant, config, s, voltage, 0.0, 0.0, 1e-3)
        return s._replace(tht=s.thm / plant.gear_ratio - deflection, wt=z), s.wm

    _, wm = jax.lax.scan(body, PlantState(z, z + wm0, z - deflection, z), None, length=steps)
    return np.asarray(wm)


def test_friction_stick_below_breakaway():
    p = fj.PAPER_PLANT
    v_break = p.coulomb_friction / p.motor_constant  # 0.57 V
    for v in (0.0, 0.3 * v_break, 0.999 * v_break, -0.999 * v_break):
        assert np.all(_run_motor(v, 500) == 0.0)  # exactly at rest, every step
    # with a coupling torque: |k V - coup / n| < Gamma still sticks, even though k V > Gamma
    deflection = 0.5  # coup = c * 0.5 > 0 opposes forward motion by coup / n
    coup_over_n = p.link_stiffness * deflection / p.gear_ratio
    v_hold = (p.coulomb_friction + 0.99 * coup_over_n) / p.motor_constant
    assert v_hold > v_break
    assert np.all(_run_motor(v_hold, 500, deflection=deflection) == 0.0)
    v_go = (p.coulomb_friction + 1.01 * coup_over_n) / p.motor_constant
    assert np.all(_run_motor(v_go, 50, deflection=deflection) > 0)


def test_friction_breakaway_and_steady_speed():
    p = fj.PAPER_PLANT
    v = 2.0 * p.coulomb_friction / p.motor_constant
    wm = _run_motor(v, 3000)
    assert wm[0] > 0 and np.all(np.diff(wm) >= -1e-12)
    # steady state of J dw = k V - v w - Gamma: w = (k V - Gamma) / v
    assert wm[-1] == pytest.approx(
        (p.motor_constant * v - p.coulomb_friction) / p.viscous_friction, rel=1e-3
    )


def test_friction_no_chattering_when_stopping():
    wm = _run_motor(0.0, 300, wm0=20.0)
    assert np.all(wm >= 0.0)  # never reverses
    assert np.all(np.diff(wm) <= 0.0)  # monotone deceleration
    stop = np.argmax(wm == 0.0)
    assert stop > 0 and np.all(wm[stop:] == 0.0)  # stays exactly at rest
    # without Coulomb friction the speed decays but never reaches zero
    assert np.all(_run_motor(0.0, 300, wm0=20.0, friction="off") > 0)


def test_smooth_friction_approaches_exact_away_from_zero():
    lam = 1.7
    wf = jnp.array([-50.0, -10.0, 10.0, 50.0])
    exact = coulomb_step(wf, lam, "exact")
    smooth = coulomb_step(wf, lam, "smooth")
    np.testing.assert_allclose(smooth, exact, atol=1e-3)
    assert coulomb_step(jnp.array(0.5), lam, "exact") == 0.0
    assert coulomb_step(jnp.array(0.5), lam, "off") == 0.5
    assert np.isfinite(jax.grad(lambda w: coulomb_step(w, lam, "smooth"))(0.0))


def test_strain_gauge_tip_angle():
    s = PlantState(jnp.asarray(10.0), jnp.asarray(1.0), jnp.asarray(0.15), jnp.asarray(0.0))
    m = measure(fj.PAPER_PLANT, s)
    assert float(m.tip_angle) == pytest.approx(0.15, abs=1e-12)
    assert float(m.coupling_torque) == pytest.approx(1.395 * (10.0 / 50.0 - 0.15))
