"""Controllers: closed-form poles, static equilibria, options and gain validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import continuous_poles, one_period_jacobian

import flexarm_jax as fj
from flexarm_jax.controllers import ESOState, eso_update
from flexarm_jax.scenarios import ConstantSignal, FunctionReference, Scenario


@pytest.mark.parametrize("wo", [10.0, 40.0, 120.0])
def test_eso_poles_at_minus_wo(wo):
    """The ESO error dynamics z(k+1) = (I + Ts A) z: A has the triple pole -wo."""
    ts = 1e-3
    gains = fj.ADRCGains(wo=wo)

    def f(z):
        new = eso_update(gains, ESOState(*z), 0.0, 0.0, ts)
        return jnp.stack(new)

    a_cont = (np.asarray(jax.jacfwd(f)(jnp.zeros(3))) - np.eye(3)) / ts
    np.testing.assert_allclose(np.poly(a_cont), [1.0, 3 * wo, 3 * wo**2, wo**3], rtol=1e-9)
    np.testing.assert_allclose(np.linalg.eigvals(a_cont), -wo, rtol=1e-3)


@pytest.mark.parametrize("mass_ratio", [0.5, 1.0, 4.0])
def test_pid_characteristic_polynomial(mass_ratio):
    """PID on the ideal link: s^3 + kd w0^2 s^2 + w0^2 (1 + kp) s + ki w0^2 (Ts -> 0)."""
    ts = 1e-5
    gains = fj.PIDGains()
    config = fj.SimConfig(ts=ts, friction="off", inner_loop="ideal")
    poles = continuous_poles(one_period_jacobian(fj.PID(), gains, mass_ratio, config), ts)
    slow = sorted(poles, key=abs)[:3]
    w0sq = fj.PAPER_PLANT.omega0_squared(mass_ratio)
    expected = np.roots([1.0, gains.kd * w0sq, w0sq * (1 + gains.kp), gains.ki * w0sq])
    for p in expected:
        assert min(abs(np.array(slow) - p)) < 1e-3 * abs(p)


def test_adrc_linearisation_unstable_at_light_payload():
    """ADRC with the paper gains at 0.1 m0: a complex pair near +11 +/- 92j (ideal inner loop)."""
    config = fj.SimConfig(friction="off", inner_loop="ideal")
    poles = continuous_poles(one_period_jacobian(fj.ADRC(), fj.ADRCGains(), 0.1, config), 1e-3)
    worst = poles[np.argmax(poles.real)]
    assert 5.0 < worst.real < 20.0 and 80.0 < abs(worst.imag) < 100.0
    nominal = continuous_poles(one_period_jacobian(fj.ADRC(), fj.ADRCGains(), 1.0, config), 1e-3)
    assert np.all(nominal.real < 0)


@pytest.mark.parametrize("controller", [fj.ADRC(), fj.SMADRC(sign="smooth")])
def test_adrc_rejects_constant_load_exactly(controller):
    """Static equilibrium: with a constant tip load d0 the ESO integrates it out, tht -> 0 and
    the gearbox angle -> d0 (thm / n - tht - d0 = 0)."""
    d0 = 0.02
    scenario = Scenario(
        reference=FunctionReference(lambda t: 0.0 * t),
        disturbance=ConstantSignal(d0),
        duration=8.0,
        name="load",
    )
    config = fj.SimConfig(friction="off", inner_loop="ideal")
    tr = fj.simulate(controller, None, scenario, 1.0, config=config, trace=True).trace
    assert abs(float(tr.theta_t[-1])) < 1e-6
    assert float(tr.theta_m[-1]) == pytest.approx(d0, rel=1e-4)


def test_pid_integral_rejects_constant_load():
    d0 = 0.02
    scenario = Scenario(
        reference=FunctionReference(lambda t: 0.0 * t),
        disturbance=ConstantSignal(d0),
        duration=20.0,
        name="load",
    )
    config = fj.SimConfig(friction="off", inner_loop="ideal")
    tr = fj.simulate(fj.PID(), None, scenario, 1.0, config=config, trace=True).trace
    assert abs(float(tr.theta_t[-1])) < 1e-4 * d0 * 100
    assert float(tr.theta_m[-1]) == pytest.approx(d0, rel=1e-2)


def test_gain_validation_names_field_and_range():
    with pytest.raises(
        ValueError, match=r"unknown gain 'wc' for controller pid; allowed: kp, ki, kd"
    ):
        fj.PID().make_gains({"wc": 1.0})
    with pytest.raises(ValueError, match=r"gain wo must be > 0"):
        fj.ADRC().make_gains(wo=0.0)
    with pytest.raises(ValueError, match=r"gain lam must be >= 0"):
        fj.SMADRC().make_gains(lam=-1.0)
    with pytest.raises(ValueError, match=r"gain kp must be finite"):
        fj.PID().make_gains(kp=float("inf"))
    assert fj.SMADRC().make_gains(wc=7.0) == fj.SMADRCGains(wc=7.0)


def test_controller_option_validation():
    with pytest.raises(ValueError, match="sign must be one of exact, smooth"):
        fj.SMADRC(sign="tanh")
    with pytest.raises(ValueError, match="gain_law must be one of"):
        fj.SMADRC(gain_law="eq99")
    with pytest.raises(ValueError, match="eps must be finite and > 0"):
        fj.SMADRC(eps=0.0)
    with pytest.raises(ValueError, match="controller must be one of pid, pid-dob, adrc, sm-adrc"):
        fj.make_controller("lqr")


def test_sm_term_sign_and_surface():
    """u = (u0 - z3 - kappa sgn(s)) / bhat, with s = eta e1 + e2 or e1 + eta e2."""
    g = fj.SMADRCGains()
    z = ESOState(jnp.asarray(0.1), jnp.asarray(-0.2), jnp.asarray(0.3))
    ref = (jnp.asarray(0.05), jnp.asarray(0.0), jnp.asarray(1.0))
    y = 0.12
    u0 = g.wc**2 * (0.05 - 0.1) + 2 * g.wc * (0.0 + 0.2)
    kappa = g.lam * abs(g.wo**3 * (y - 0.1)) + abs(u0) + abs(g.eta * (-0.2) - 1.0)
    for surface, s in (("eta_e1_plus_e2", 5 * 0.05 - 0.2), ("e1_plus_eta_e2", 0.05 + 5 * -0.2)):
        u, _, info = fj.SMADRC(surface=surface).step(g, z, y, ref, 1e-3)
        assert float(info["kappa"]) == pytest.approx(kappa)
        assert float(info["s"]) == pytest.approx(s)
        assert float(u) == pytest.approx((u0 - 0.3 - kappa * np.sign(s)) / g.bhat)
    _, _, info = fj.SMADRC(gain_law="eq31").step(g, z, y, ref, 1e-3)
    assert float(info["kappa"]) == pytest.approx(g.lam2 * 0.3 + abs(u0) + abs(g.eta * -0.2 - 1.0))
    _, _, info = fj.SMADRC(gain_law="constant").step(g._replace(kappa0=2.5), z, y, ref, 1e-3)
    assert float(info["kappa"]) == 2.5
